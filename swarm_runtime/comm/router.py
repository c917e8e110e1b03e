"""A Zenoh router in a Python session (no zenohd binary): ``swarm router --listen …``.

It prints ``READY <endpoints>`` on stdout once listening, then routes until
SIGTERM or SIGINT, and closes its session on the way out.

``python -m swarm_runtime.comm.router`` is the same router without the ``swarm`` command's
imports: a launcher starts one per run, and it is ready in a fraction of the time.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType

from swarm_runtime import exit_codes
from swarm_runtime.comm.session import (
    ZenohOptions,
    ZenohSetupError,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)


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


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m swarm_runtime.comm.router [--listen E] [--connect E] [--zenoh-config F]``: the
    flags of ``swarm router``; a malformed endpoint is exit code 2, named on stderr."""
    parser = argparse.ArgumentParser(prog="python -m swarm_runtime.comm.router", description=__doc__)
    add_zenoh_arguments(parser, default_mode="router")
    args = parser.parse_args(argv)
    try:
        return run_router(options_from_args(args))
    except ZenohSetupError as exc:
        print(f"router: error: {exc}", file=sys.stderr)
        return exit_codes.BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
