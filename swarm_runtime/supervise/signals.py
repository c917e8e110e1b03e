"""SIGTERM as an exception, and waits that signals interrupt: every process leaves its main loop
through its ``finally`` blocks."""

from __future__ import annotations

import contextlib
import signal
import subprocess
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from types import FrameType
from typing import Any, Protocol, TypeVar

T = TypeVar("T")


class Terminated(BaseException):
    """SIGTERM arrived: leave the main loop through the ``finally`` blocks.

    A BaseException, as KeyboardInterrupt is: an ``except Exception`` that turns a library's
    errors into one message (a bad Zenoh setting, a picture that failed) must not swallow it."""


def raise_terminated(signum: int, frame: FrameType | None) -> None:
    """The SIGTERM handler of the launcher, the sim, the agents and the workers."""
    # The first SIGTERM starts the shutdown; a second (a launcher's, after a user's) must not
    # interrupt it halfway.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated


SIGNAL_POLL_S = 0.2
"""How often a main thread that waits on other threads or a child wakes to run its signal handlers."""


# Python runs signal handlers in the main thread only, at its next bytecode. The kernel may
# deliver a process's signal to any of its threads; then a main thread asleep in a wait without
# a timeout (a lock, a waitpid) is never woken, and Ctrl-C or SIGTERM waits for the work to end.
def as_they_finish(futures: Iterable[Future[T]]) -> Iterator[Future[T]]:
    """``concurrent.futures.as_completed`` that signals interrupt, whichever thread they were
    delivered to: each future once, as it finishes."""
    pending = set(futures)
    while pending:
        done, pending = wait(pending, timeout=SIGNAL_POLL_S, return_when=FIRST_COMPLETED)
        yield from done


def wait_first_failure(futures: Sequence[Future[Any]]) -> None:
    """Return once every future is done; the first one that failed raises its exception.

    Signals interrupt the wait, whichever thread they were delivered to."""
    for future in as_they_finish(futures):
        future.result()


class Child(Protocol):
    """A child process as Popen and the fork server's processes both are."""

    def wait(self, timeout: float | None = None) -> int: ...


def wait_child(process: Child) -> int:
    """``process.wait()`` that signals interrupt, whichever thread they were delivered to."""
    while True:
        with contextlib.suppress(subprocess.TimeoutExpired):
            return process.wait(timeout=SIGNAL_POLL_S)
