"""``swarm eval --workers``: worker processes end with the evaluation, even when it is SIGKILLed."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def children(pid: int) -> set[int]:
    found: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found |= {int(c) for c in (task / "children").read_text().split()}
        except (OSError, ValueError):
            continue
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_sigkill_of_a_parallel_evaluation_leaves_no_worker(tmp_path: Path) -> None:
    command = [
        sys.executable, "-m", "swarm_runtime.cli", "eval", "flocking", "--agents", "20", "--agents", "25",
        "--trajectories", "6", "--workers", "2", "--no-measure", "--quiet", "--out", str(tmp_path / "out"),
    ]  # fmt: skip
    proc = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(workers) < 2:
            workers = {
                c for c in children(proc.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()
            }
            time.sleep(0.1)
        assert len(workers) >= 2, "the pool's workers never started"
        descendants = children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        # A worker still importing torch (seconds on a loaded machine) starts its watchdog after.
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and any(alive(p) for p in descendants):
            time.sleep(0.1)
        assert not [p for p in descendants if alive(p)]
    finally:
        for pid in children(proc.pid) | workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
