"""Children die with their parent, even when the parent gets SIGKILL and cannot clean up.

The launcher puts its pid in ``SWARM_PARENT_PID`` for every child it starts; each child
(router, simulation server, agent) calls :func:`watch_parent` at start. A daemon thread then
checks twice a second whether the process is still the launcher's child (its parent pid
changes when the launcher dies and the child is re-parented) and, if not, sends itself SIGTERM,
which runs the process's normal shutdown; should that not end it within ``grace`` seconds, it
exits hard. A parent-death signal (prctl PR_SET_PDEATHSIG) is not used: it fires when the
*thread* that started the child exits, and launchers start runs from worker threads.
"""

from __future__ import annotations

import os
import signal
import threading
import time

ENV = "SWARM_PARENT_PID"
"""Environment variable holding the launcher's pid."""


def child_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's environment) with this process recorded as the parent."""
    out = dict(os.environ if env is None else env)
    out[ENV] = str(os.getpid())
    return out


def watch_parent(interval: float = 0.5, grace: float = 3.0) -> bool:
    """Start the watchdog if a launcher recorded itself; returns whether one was started."""
    recorded = os.environ.get(ENV)
    if not recorded or not recorded.isdigit():
        return False
    watch_pid(int(recorded), interval, grace)
    return True


def watch_pid(parent: int, interval: float = 0.5, grace: float = 3.0) -> None:
    """The watchdog of :func:`watch_parent` for a known parent pid (a worker pool's processes)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace)
        os._exit(128 + signal.SIGTERM)  # the normal shutdown did not finish: leave anyway

    threading.Thread(target=watch, name="parent watchdog", daemon=True).start()
