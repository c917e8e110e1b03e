"""Faults a user or the machine inflicts on `swarm run`: no orphan, no silent success, nothing lost."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from swarm_runtime import exit_codes
from tests.system.conftest import ROOT, descendants, still_running

RUN_ID = "faults"


@contextmanager
def swarm_run(
    out: Path, model: Path, *extra: str, agents: int = 3, steps: int = 100_000
) -> Iterator[subprocess.Popen[bytes]]:
    """`swarm run` as a real child process in its own session; killed with its group on exit."""
    argv = [
        sys.executable,
        "-m",
        "swarm_runtime.cli",
        "run",
        "--agents",
        str(agents),
        "--model",
        str(model),
        "--steps",
        str(steps),
        "--out",
        str(out),
        "--run-id",
        RUN_ID,
        "--quiet",
        *extra,
    ]
    proc = subprocess.Popen(
        argv, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def wait_for_swarm(proc: subprocess.Popen[bytes], agents: int, timeout: float = 60.0) -> set[int]:
    """Wait until router, sim and every agent run; returns their pids."""
    deadline = time.monotonic() + timeout
    while True:
        children = descendants(proc.pid)
        if len(children) >= agents + 2 and _all_started(children, agents):
            return children
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the swarm never started"
        time.sleep(0.1)


def _all_started(pids: set[int], agents: int) -> bool:
    lines = []
    for pid in pids:
        try:
            lines.append(Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace"))
        except OSError:
            continue
    return sum("agent" in line for line in lines) >= agents and any("sim_server" in line for line in lines)


def wait_for_steps(out: Path, config_run_id: str, step: int = 20, timeout: float = 60.0) -> None:
    """Until the sim has sent the observations of ``step`` (watched over the run's own router)."""
    from swarm_runtime.comm.keys import RunKeys
    from swarm_runtime.comm.session import ZenohOptions, open_session
    from tests.system.conftest import StepWatcher

    deadline = time.monotonic() + timeout
    while not (out / "endpoint").exists():
        assert time.monotonic() < deadline, "the run never recorded its router"
        time.sleep(0.05)
    endpoint = (out / "endpoint").read_text().strip()
    with open_session(ZenohOptions(connect=(endpoint,))) as session:
        watcher = StepWatcher(session, RunKeys(config_run_id))
        try:
            watcher.wait_for(step, timeout=max(1.0, deadline - time.monotonic()))
        finally:
            watcher.subscriber.undeclare()


def role_of(pid: int) -> str:
    line = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\x00", b" ").decode(errors="replace")
    # swarm router, or the launcher's python -m swarm_runtime.comm.router
    router = " router " in f"{line} " or ".comm.router " in line
    return "router" if router else ("sim" if "sim_server" in line else "agent")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_swarm_run_ends_every_child_and_keeps_what_was_simulated(
    tmp_path: Path, model_file: Path, sig: signal.Signals
) -> None:
    out = tmp_path / "run"
    with swarm_run(out, model_file) as proc:
        children = wait_for_swarm(proc, agents=3)
        wait_for_steps(out, RUN_ID)
        os.kill(proc.pid, sig)
        code = proc.wait(timeout=30)
        assert code == (exit_codes.TERMINATED if sig == signal.SIGTERM else exit_codes.INTERRUPTED)
        assert still_running(children) == set()  # router, sim and agents: nobody left
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted" and 0 < metrics["timing"]["steps"] < 100_000
    # the agents, stopped by the sim, still reported: the run's counters are theirs, not zeros
    messages = json.loads((out / "messages.json").read_text())
    assert messages["agents_reported"] == 3 and messages["agents_total"]["actions_sent"] > 0
    with np.load(out / "trajectory.npz") as data:
        assert data["actions"].shape[1] == metrics["timing"]["steps"] == metrics["last_step"] + 1
    assert not list(out.glob("*.tmp*"))  # every file complete, renamed into place


def test_sigkill_of_swarm_run_leaves_no_child_after_five_seconds(tmp_path: Path, model_file: Path) -> None:
    with swarm_run(tmp_path / "run", model_file) as proc:
        children = wait_for_swarm(proc, agents=3)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5.0
        while still_running(children) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = still_running(children)
        for pid in left:  # never leave them behind, even when the test fails
            os.kill(pid, signal.SIGKILL)
        assert left == set()


@pytest.mark.parametrize(("victim", "expected"), [("router", exit_codes.ROUTER_LOST), ("sim", 128 + 9)])
def test_a_dead_router_or_sim_is_a_failed_run(
    tmp_path: Path, model_file: Path, victim: str, expected: int
) -> None:
    out = tmp_path / "run"
    with swarm_run(out, model_file) as proc:
        children = wait_for_swarm(proc, agents=3)
        wait_for_steps(out, RUN_ID)
        target = next(pid for pid in children if role_of(pid) == victim)
        os.kill(target, signal.SIGKILL)
        assert proc.wait(timeout=60) == expected
        stdout = proc.stdout.read().decode() if proc.stdout else ""
        assert "run FAILED" in stdout
        assert still_running(children) == set()


def test_every_agent_lost_is_a_failed_run_not_a_success(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    from tests.system.conftest import run_config

    config = run_config(model_file, agents=2, steps=400, run_id="all-lost")
    swarm = swarm_factory(config)
    with swarm.watching() as watcher:
        swarm.start_all()
        watcher.wait_for(20, timeout=60)
        swarm.kill_agent(0)
        swarm.kill_agent(1)
        assert swarm.sim.process.wait(timeout=120) == exit_codes.AGENTS_LOST
    metrics = json.loads((swarm.folder / "metrics.json").read_text())
    assert set(metrics["agents_lost"]) == {"0", "1"} and metrics["exit_code"] == exit_codes.AGENTS_LOST


@pytest.mark.slow  # CI time
def test_a_second_run_on_the_same_folder_is_refused(tmp_path: Path, model_file: Path) -> None:
    out = tmp_path / "run"
    again = [
        sys.executable,
        "-m",
        "swarm_runtime.cli",
        "run",
        "--agents",
        "2",
        "--model",
        str(model_file),
        "--steps",
        "5",
        "--out",
        str(out),
        "--quiet",
    ]
    with swarm_run(out, model_file) as first:
        wait_for_swarm(first, agents=3)
        second = subprocess.run(again, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert second.returncode == exit_codes.BAD_INPUT
        assert "in use by another run" in second.stderr and len(second.stderr.strip().splitlines()) == 1
        os.kill(first.pid, signal.SIGINT)
        first.wait(timeout=30)
    refused = subprocess.run(again, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert refused.returncode == exit_codes.BAD_INPUT and "--overwrite" in refused.stderr
    replaced = subprocess.run([*again, "--overwrite"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert replaced.returncode == exit_codes.OK, replaced.stderr
    assert json.loads((out / "metrics.json").read_text())["timing"]["steps"] == 5
