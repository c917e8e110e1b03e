"""The launcher's own decisions, on throwaway child processes (no network)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from swarm_runtime import exit_codes
from swarm_runtime.supervise.launcher import (
    AgentStarter,
    StartProgress,
    _report_exited_agents,
    process_group,
    start_window,
)


def test_the_launcher_names_each_failed_agent_once_and_not_those_that_stopped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with process_group() as group:
        failed = group.start("agent 3", [sys.executable, "-c", f"raise SystemExit({exit_codes.PEER_LOST})"])
        stopped = group.start("agent 4", [sys.executable, "-c", "pass"])
        sim = group.start("sim", [sys.executable, "-c", "raise SystemExit(1)"])
        for child in (failed, stopped, sim):
            child.process.wait(timeout=30)
        reported: set[str] = set()
        _report_exited_agents(group, tmp_path, reported)
        _report_exited_agents(group, tmp_path, reported)
    lines = capsys.readouterr().err.splitlines()
    assert lines == [
        f"swarm run: agent 3 exited with code 4 while the run goes on "
        f"(the simulation server disappeared); its log: {tmp_path / 'agent_3.log'}"
    ]
    assert reported == {"agent 3"}


CHILD = """
import pathlib, sys, time
go = pathlib.Path(sys.argv[1])
print("starting", flush=True)
while not go.exists():
    time.sleep(0.01)
if sys.argv[2] == "exit":
    raise SystemExit(4)
print("READY agent", flush=True)
time.sleep(120)
"""


def _advance_until(starter: AgentStarter, condition: Callable[[], bool], timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "the condition did not come true in time"
        starter.advance(0.05)


def test_at_most_a_window_of_agents_starts_at_once_and_each_ready_or_exited_one_frees_a_slot(
    tmp_path: Path,
) -> None:
    with process_group() as group:
        starter = AgentStarter(group, window=2, timeout=60.0, program=[sys.executable, "-c", CHILD])
        go = [tmp_path / f"go_{i}" for i in range(4)]
        for i, how in enumerate(["ready", "exit", "ready", "ready"]):
            starter.add(f"agent {i}", [str(go[i]), how], tmp_path / f"a{i}.log", {})
        for _ in range(5):
            starter.advance(0.05)
        assert [c.name for c in group.children] == ["agent 0", "agent 1"]  # the window, no more
        go[0].touch()
        _advance_until(starter, lambda: len(group.children) == 3)
        assert group.children[2].name == "agent 2"
        go[1].touch()  # exits without READY: its slot is free too
        _advance_until(starter, lambda: len(group.children) == 4)
        go[2].touch()
        go[3].touch()
        _advance_until(starter, lambda: starter.done)
        assert starter.started == 4
        assert group.children[1].process.wait(timeout=30) == 4
        assert [c.process.poll() for c in (group.children[0], group.children[2])] == [None, None]
    assert (tmp_path / "a0.log").read_bytes() == b"starting\nREADY agent\n"  # what it printed, kept


def test_an_agent_that_neither_gets_ready_nor_exits_holds_its_slot_only_until_the_timeout(
    tmp_path: Path,
) -> None:
    with process_group() as group:
        starter = AgentStarter(group, window=1, timeout=0.5, program=[sys.executable, "-c", CHILD])
        for i in range(2):
            never = tmp_path / f"never_{i}"
            starter.add(f"agent {i}", [str(never), "ready"], tmp_path / f"a{i}.log", {})
        starter.advance(0.05)
        assert len(group.children) == 1
        began = time.monotonic()
        _advance_until(starter, lambda: len(group.children) == 2)
        assert time.monotonic() - began >= 0.5 - 0.06  # not before its timeout


def test_the_start_window_is_a_few_agents_per_core_and_never_below_a_small_team() -> None:
    assert start_window(2) == 16
    assert start_window(8) == 32


def test_start_progress_speaks_at_most_every_few_seconds_and_once_when_all_have_started() -> None:
    progress = StartProgress(agents=250, began=100.0, every_s=5.0)
    assert progress.update(10, 104.9) is None  # not yet 5 s
    assert progress.update(16, 105.0) == "swarm run: 16 of 250 agents started"
    assert progress.update(40, 109.0) is None
    assert progress.update(48, 110.0) == "swarm run: 48 of 250 agents started"
    assert progress.update(250, 111.0) == "swarm run: all 250 agents started in 11 s"  # at once, not in 5 s
    assert progress.update(250, 200.0) is None  # said once
