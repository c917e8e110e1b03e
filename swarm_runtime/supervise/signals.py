"""SIGTERM as an exception: every process leaves its main loop through its ``finally`` blocks."""

from __future__ import annotations

import signal
from types import FrameType


class Terminated(Exception):
    """SIGTERM arrived: leave the main loop through the ``finally`` blocks."""


def raise_terminated(signum: int, frame: FrameType | None) -> None:
    """The SIGTERM handler of the launcher, the sim, the agents and the workers."""
    # The first SIGTERM starts the shutdown; a second (a launcher's, after a user's) must not
    # interrupt it halfway.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated
