"""Signals end a process's waits, whichever thread the kernel delivered them to, and SIGTERM's
exception is never taken for a library's error.

The kernel may hand a process's signal to any of its threads; Python runs the handler in the main
thread only, at its next bytecode. A main thread asleep in a wait without a timeout then sleeps
through Ctrl-C (CI saw a runtime sweep ignore it: both runs went on, and the test timed out).
``signal.pthread_kill`` delivers the signal to a thread of the test's choosing, so the case the
kernel produces now and then happens every time here.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path

import pytest

from swarm_runtime import exit_codes
from swarm_runtime.comm import session as zenoh_session
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, build_config
from swarm_runtime.nodes import sim as sim_node
from swarm_runtime.supervise.signals import (
    SIGNAL_POLL_S,
    Terminated,
    as_they_finish,
    raise_terminated,
    wait_child,
    wait_first_failure,
)
from tests.unit.test_sim_silent import flocking_config

FALLBACK_S = 10.0
"""When the helper thread ends a wait that slept through the signal: far beyond the second the
test allows, well within its timeout."""


def _signal_from_another_thread(
    sig: int, fallback: Callable[[], object]
) -> tuple[threading.Event, threading.Event]:
    """A thread that, a moment after the returned ``waiting`` event is set (just before the
    wait, inside the block that expects the exception, so a slow machine cannot raise it
    anywhere else), delivers ``sig`` to itself, not to the main thread. Unless the returned
    ``finished`` event is set within FALLBACK_S, it then ends the wait itself with
    ``fallback``, so that a wait that slept through the signal fails the test, not hangs it."""
    waiting, finished = threading.Event(), threading.Event()

    def deliver() -> None:
        waiting.wait(FALLBACK_S)
        time.sleep(0.2)
        signal.pthread_kill(threading.get_ident(), sig)
        if not finished.wait(FALLBACK_S):
            fallback()

    threading.Thread(target=deliver, daemon=True).start()
    return waiting, finished


@pytest.mark.parametrize(
    "waits",
    [wait_first_failure, lambda futures: list(as_they_finish(futures))],
    ids=["wait_first_failure", "as_they_finish"],
)
def test_ctrl_c_delivered_to_another_thread_ends_the_wait_for_futures(
    waits: Callable[[list[Future[None]]], object],
) -> None:
    never: Future[None] = Future()
    # Python's own Ctrl-C handler, whatever the runner (mutmut's stats run, say) left installed
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    waiting, finished = _signal_from_another_thread(signal.SIGINT, lambda: never.set_result(None))
    started = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            waiting.set()
            waits([never])
        assert time.monotonic() - started < FALLBACK_S / 2  # woken by the signal, not by the fallback
    finally:
        signal.signal(signal.SIGINT, previous)
        finished.set()


def test_the_wait_for_futures_returns_when_all_are_done_and_raises_the_first_failure() -> None:
    finished: Future[int] = Future()
    finished.set_result(1)
    wait_first_failure([finished])  # all done: returns
    failed: Future[int] = Future()
    failed.set_exception(ValueError("run exited 1"))
    running: Future[int] = Future()  # never finishes: a failure does not wait for the others
    with pytest.raises(ValueError, match="run exited 1"):
        wait_first_failure([running, failed])
    late: Future[int] = Future()
    threading.Timer(3 * SIGNAL_POLL_S, late.set_result, (2,)).start()
    wait_first_failure([finished, late])  # waits past several polls for the last one
    assert late.done()


def test_as_they_finish_hands_out_each_future_once_as_it_finishes() -> None:
    first, second = Future[int](), Future[int]()
    threading.Timer(0.5, second.set_result, (2,)).start()
    first.set_result(1)
    assert [f.result() for f in as_they_finish([first, second])] == [1, 2]  # waits for the late one
    assert list(as_they_finish([])) == []


def test_sigterm_delivered_to_another_thread_ends_the_wait_for_a_child() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    waiting, finished = _signal_from_another_thread(signal.SIGTERM, child.kill)
    started = time.monotonic()
    try:
        with pytest.raises(Terminated):
            waiting.set()
            wait_child(child)
        assert time.monotonic() - started < FALLBACK_S / 2  # woken by the signal, not by the fallback
    finally:
        signal.signal(signal.SIGTERM, previous)
        finished.set()
        child.kill()
        child.wait()
    quick = subprocess.Popen([sys.executable, "-c", "raise SystemExit(7)"])
    assert wait_child(quick) == 7  # and an exit is its code


def test_sigterm_while_zenoh_reads_its_settings_is_not_a_bad_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    def terminated(options: ZenohOptions) -> None:
        raise Terminated

    def broken(options: ZenohOptions) -> None:
        raise RuntimeError("ZError: invalid endpoint")

    monkeypatch.setattr(zenoh_session, "_build_config", terminated)
    with pytest.raises(Terminated):
        build_config(ZenohOptions())
    monkeypatch.setattr(zenoh_session, "_build_config", broken)  # the case that differs
    with pytest.raises(ZenohSetupError, match="bad Zenoh settings: ZError: invalid endpoint"):
        build_config(ZenohOptions())


@pytest.mark.parametrize(
    ("raised", "code"), [(Terminated, exit_codes.TERMINATED), (KeyboardInterrupt, exit_codes.INTERRUPTED)]
)
def test_a_sim_stopped_before_its_episode_exits_with_the_signals_code(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, raised: type[BaseException], code: int
) -> None:
    opened: list[ZenohOptions] = []

    def open_session(options: ZenohOptions, *args: object) -> None:
        opened.append(options)
        raise raised  # as a signal arriving while the session opens

    monkeypatch.setattr(sim_node, "open_session", open_session)
    server = sim_node.SimServer(flocking_config(tmp_path), ZenohOptions(), tmp_path / "run")
    previous = signal.getsignal(signal.SIGTERM)
    assert server.run() == code
    assert len(opened) == 1  # it got as far as opening the session
    assert signal.getsignal(signal.SIGTERM) == previous  # and put the handler back
    assert not (tmp_path / "run" / "metrics.json").exists()  # nothing simulated: no results
