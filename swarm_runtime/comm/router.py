"""A Zenoh router in a Python session (no zenohd binary): ``swarm router --listen …``.

It prints ``READY <endpoints>`` on stdout once listening, then routes until
SIGTERM or SIGINT, and closes its session on the way out.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

from swarm_runtime.comm.session import ZenohOptions, open_session


def run_router(options: ZenohOptions) -> int:
    """Serve as a router until SIGTERM/SIGINT; returns 0."""
    if options.mode != "router":
        options = ZenohOptions(
            mode="router", connect=options.connect, listen=options.listen, config_file=options.config_file
        )
    stop = threading.Event()
    from swarm_runtime.supervise.lifeline import watch_parent

    watch_parent()  # started by a launcher: end with it, even if it is killed

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        with open_session(options) as session:
            endpoints = " ".join(options.listen) or "(config file endpoints)"
            print(f"READY {endpoints} zid={session.zid()}", flush=True)
            while not stop.wait(timeout=0.5):
                pass
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
