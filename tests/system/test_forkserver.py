"""The fork server: agents forked from one pre-loaded interpreter behave as started ones do
(argv, environment, stdout, stderr, exit codes, process group) and die with their launcher."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarm_runtime.supervise.forkserver import ForkedProcess, ForkServer, ForkServerError
from swarm_runtime.supervise.launcher import AgentStarter, process_group, start_fork_server
from tests.system.conftest import ROOT, outliving, still_running

ENTRIES = "tests.system.forked_entries"
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "FORKED_MARKER": "from the request"}


@pytest.fixture
def server() -> Iterator[ForkServer]:
    with process_group() as group:
        server = start_fork_server(group, ENV, preload=[ENTRIES])
        try:
            yield server
        finally:
            server.close()


def read_lines(process: ForkedProcess, count: int, timeout: float = 30.0) -> list[str]:
    assert process.stdout is not None
    lines: list[str] = []
    buffer = b""
    deadline = time.monotonic() + timeout
    while len(lines) < count and time.monotonic() < deadline:
        chunk = os.read(process.stdout.fileno(), 4096)
        if not chunk:
            break
        buffer += chunk
        *done, buffer = buffer.split(b"\n")
        lines += [line.decode() for line in done]
    return lines


def test_a_forked_child_has_its_argv_environment_pipes_group_and_exit_code(
    server: ForkServer, tmp_path: Path
) -> None:
    log = (tmp_path / "child.log").open("wb")
    child = server.spawn(["7", "x"], ENV, stderr=log, entry=f"{ENTRIES}:report", title="agent --id 7")
    ready, facts_line = read_lines(child, 2)
    assert ready == "READY"
    facts = json.loads(facts_line)
    assert facts["argv"] == ["7", "x"] and facts["marker"] == "from the request"
    server_pid = server.server.pid
    # its lifeline watches the server, its parent; its own process group, as start_new_session gives
    assert facts["parent"] == server_pid and facts["parent_recorded"] == str(server_pid)
    assert facts["own_group"] and facts["cmdline"] == "agent --id 7"
    assert child.wait(timeout=30) == 7 and child.poll() == 7
    log.close()
    assert (tmp_path / "child.log").read_text() == "this goes to stderr\n"


def test_death_by_signal_and_argparse_exits_read_as_a_started_process_gives_them(
    server: ForkServer, tmp_path: Path
) -> None:
    sleeper = server.spawn(["600"], ENV, stderr=None, entry=f"{ENTRIES}:sleep")
    assert read_lines(sleeper, 1) == ["READY"]
    with pytest.raises(subprocess.TimeoutExpired):
        sleeper.wait(timeout=0.2)
    assert sleeper.poll() is None
    sleeper.terminate()
    assert sleeper.wait(timeout=30) == -signal.SIGTERM
    usage = server.spawn([], ENV, stderr=None, entry=f"{ENTRIES}:fail_usage")
    assert usage.wait(timeout=30) == 2
    log = (tmp_path / "why.log").open("wb")
    why = server.spawn(["no model here"], ENV, stderr=log, entry=f"{ENTRIES}:fail_usage")
    assert why.wait(timeout=30) == 1
    log.close()
    assert (tmp_path / "why.log").read_text() == "no model here\n"


def test_an_unknown_entry_is_refused_and_the_server_goes_on_serving(
    server: ForkServer,
) -> None:
    with pytest.raises(ForkServerError, match="refused"):
        server.spawn([], ENV, stderr=None, entry="tests.system.forked_entries:no_such_function")
    with pytest.raises(ForkServerError, match="refused"):
        server.spawn([], ENV, stderr=None, entry="no_such_module:main")
    assert server.spawn(["0"], ENV, stderr=None, entry=f"{ENTRIES}:report").wait(timeout=30) == 0


def test_children_of_a_killed_server_end_and_read_as_killed(server: ForkServer) -> None:
    child = server.spawn([], ENV, stderr=None, entry=f"{ENTRIES}:sleep_with_lifeline")
    assert read_lines(child, 1) == ["READY"]
    os.kill(server.server.pid, signal.SIGKILL)  # the server: no exit report can come now
    assert child.wait(timeout=15) == -signal.SIGKILL
    assert still_running({child.pid}) == set()


LAUNCHER = """
import os, sys
from swarm_runtime.supervise.launcher import ProcessGroup, start_fork_server
group = ProcessGroup()
server = start_fork_server(group, dict(os.environ), preload=["tests.system.forked_entries"])
children = [server.spawn(["600"], dict(os.environ), None, entry="tests.system.forked_entries:sleep")
            for _ in range(3)]
print(" ".join(str(p) for p in [server.server.pid, *(c.pid for c in children)]), flush=True)
sys.stdin.read()
"""


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_forked_children_and_the_server_die_with_their_launcher(sig: int) -> None:
    launcher = subprocess.Popen(
        [sys.executable, "-c", LAUNCHER],
        cwd=ROOT,
        env=ENV,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        assert launcher.stdout is not None
        pids = {int(p) for p in launcher.stdout.readline().split()}
        assert len(pids) == 4 and still_running(pids) == pids
        os.kill(launcher.pid, sig)
        launcher.wait(timeout=10)
        assert outliving(pids, within=15.0) == set()
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
            launcher.wait(timeout=10)


def test_a_forked_agent_fails_as_a_started_one_does(tmp_path: Path) -> None:
    """The same bad arguments through both paths: the same exit code and the same message."""
    args = ["--config", str(tmp_path / "missing.yaml"), "--id", "0", "--connect", "tcp/127.0.0.1:9"]
    outcomes = {}
    for spawn in (True, False):
        with process_group() as group:
            starter = AgentStarter(group, window=4, timeout=60.0, spawn=spawn)
            starter.add("agent 0", args, tmp_path / f"agent_spawn_{spawn}.log", ENV)
            while not starter.done:
                starter.advance(0.2)
            (agent,) = [c for c in group.children if c.name == "agent 0"]
            assert isinstance(agent.process, ForkedProcess) != spawn
            code = agent.process.wait(timeout=30)
        outcomes[spawn] = (code, (tmp_path / f"agent_spawn_{spawn}.log").read_text())
    assert outcomes[True] == outcomes[False]
    assert outcomes[True][0] != 0 and "missing.yaml" in outcomes[True][1]
