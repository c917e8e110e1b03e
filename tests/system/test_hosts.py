"""``swarm run --hosts`` on ``swarm host`` daemons, on loopback: one command runs a swarm split over
two hosts exactly as a local run; a host killed mid-run is named with exit 10 and nothing is left
of the run on the other; a host without the launcher's key, and a forged launch, start nothing."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key, host_key, write_key_file
from swarm_runtime.supervise.launcher import free_port
from swarm_runtime.supervise.lifeline import child_environment
from tests.system.conftest import descendants, outliving, still_running

SWARM = [sys.executable, "-m", "swarm_runtime.cli"]
HOSTMAP = """run_id: hosts-test
agents: 4
hosts:
  - name: a
    address: 127.0.0.1
    sim: true
    agents: [0, 1]
  - name: b
    address: 127.0.0.1
    agents: [2, 3]
"""


@dataclass
class Hosts:
    folder: Path
    port: int
    launcher_key: Path
    daemons: dict[str, subprocess.Popen[bytes]]

    def run(self, model: Path, *more: str, out: str = "out") -> list[str]:
        return [*SWARM, "run", "--hosts", str(self.folder / "hosts.yaml"), "--listen",
                f"tcp/127.0.0.1:{self.port}", "--launcher-key", str(self.launcher_key), "--model",
                str(model), "--agents", "4", "--seed", "5", "--hosts-timeout", "30", "--out",
                str(self.folder / out), *more]  # fmt: skip


def start_daemon(folder: Path, port: int, name: str, key: Key) -> subprocess.Popen[bytes]:
    # The daemons watch this test process (child_environment), so they end with it even when it
    # is killed and no teardown runs.
    write_key_file(folder / f"{name}.key", key)
    log = (folder / f"{name}.log").open("wb")
    return subprocess.Popen(
        [*SWARM, "host", "--name", name, "--connect", f"tcp/127.0.0.1:{port}", "--key-file",
         str(folder / f"{name}.key"), "--workdir", str(folder / f"work_{name}")],
        stdout=log, stderr=log, start_new_session=True, env=child_environment(),
    )  # fmt: skip


def planned_daemons(hostmap: Any, plan: Path, folder: Path) -> dict[str, subprocess.Popen[bytes]]:
    """Write the plan of ``hostmap`` (with daemons) into ``plan`` and start each host's
    ``swarm host --plan-dir``, logging to ``folder/HOST.log``."""
    from swarm_runtime.deploy.plan import write_plan

    write_plan(hostmap, plan)
    daemons = {}
    for host in hostmap.hosts:
        log = (folder / f"{host.name}.log").open("wb")
        work = folder / f"work_{host.name}"
        daemons[host.name] = subprocess.Popen(
            [*SWARM, "host", "--plan-dir", str(plan / host.name), "--workdir", str(work)],
            stdout=log, stderr=log, start_new_session=True, env=child_environment(),
        )  # fmt: skip
    return daemons


def running(hosts: Hosts, model: Path, **popen: Any) -> subprocess.Popen[str]:
    """A long ``swarm run --hosts``, returned once every process of it runs (host b's last agent
    said READY)."""
    run = subprocess.Popen(hosts.run(model, "--steps", "100000"), stderr=subprocess.PIPE, text=True, **popen)
    assert run.stderr is not None
    lines: list[str] = []
    deadline = time.monotonic() + 120
    while not any("[b] agent 3: READY" in line for line in lines):
        if time.monotonic() > deadline or run.poll() is not None:
            run.kill()
            run.wait()
            raise AssertionError("".join(lines))
        lines.append(run.stderr.readline())
    return run


@contextlib.contextmanager
def two_daemons(
    folder: Path, hostmap: str, within: float
) -> Iterator[tuple[int, dict[str, subprocess.Popen[bytes]]]]:
    """Daemons a and b for ``hostmap`` (written to ``folder/hosts.yaml``), keyed by a new
    launcher key (``folder/launcher.key``), on a free port: (the port, the daemons by name). A
    test may replace a daemon in the dict. On exit each is ended (SIGTERM, then SIGKILL), and no
    process of theirs may outlive them by ``within`` seconds."""
    launcher = Key.generate()
    write_key_file(folder / "launcher.key", launcher)
    (folder / "hosts.yaml").write_text(hostmap)
    port = free_port()
    daemons = {name: start_daemon(folder, port, name, host_key(launcher, name)) for name in ("a", "b")}
    try:
        yield port, daemons
    finally:
        everything = set().union(*(descendants(d.pid) | {d.pid} for d in daemons.values()))
        for daemon in daemons.values():
            if daemon.poll() is None:
                os.killpg(daemon.pid, signal.SIGTERM)
                try:
                    daemon.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(daemon.pid, signal.SIGKILL)
                    daemon.wait()
        assert outliving(everything, within=within) == set(), "a daemon left processes behind"


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    with two_daemons(tmp_path, HOSTMAP, within=10) as (port, daemons):
        yield Hosts(tmp_path, port, tmp_path / "launcher.key", daemons)


@pytest.mark.slow  # the default suite's time: test_three_hosts runs a swarm over host daemons and checks it
def test_a_run_over_two_hosts_from_one_launch_file_is_the_local_run(hosts: Hosts, model_file: Path) -> None:
    # the launch file: the host map with the run in it (its model relative to the file)
    (hosts.folder / "model.safetensors").write_bytes(model_file.read_bytes())
    launch = hosts.folder / "launch.yaml"
    launch.write_text(HOSTMAP + "run: {model: model.safetensors, seed: 5, steps: 30}\n")
    command = [*SWARM, "run", "--hosts", str(launch), "--listen", f"tcp/127.0.0.1:{hosts.port}",
               "--launcher-key", str(hosts.launcher_key), "--hosts-timeout", "30",
               "--out", str(hosts.folder / "out")]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=240)
    assert done.returncode == exit_codes.OK, done.stderr[-3000:]
    assert "the run is" in done.stderr and "run: section" in done.stderr
    assert "[b] agent 3 exited 0" in done.stderr and "[a] sim exited 0" in done.stderr
    # the summary swarm run prints, of the run folder brought back here
    assert "flocking error J(v)" in done.stdout and f"run folder: {hosts.folder / 'out'}" in done.stdout
    # and every host's process logs, kept here
    logs = hosts.folder / "out" / "logs"
    assert "READY agent 3" in (logs / "b_agent_3.log").read_text()
    assert "exited 0" in (logs / "a_sim.log").read_text()
    local = hosts.folder / "local"
    alone = subprocess.run(
        [*SWARM, "run", "--model", str(model_file), "--agents", "4", "--seed", "5", "--steps", "30",
         "--quiet", "--out", str(local)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert alone.returncode == exit_codes.OK, alone.stderr[-2000:]
    with np.load(hosts.folder / "out" / "trajectory.npz") as split, np.load(local / "trajectory.npz") as one:
        assert set(split.files) == set(one.files)
        for name in split.files:
            if name != "step_seconds":  # wall time
                np.testing.assert_array_equal(split[name], one[name], err_msg=name)


def test_a_host_killed_mid_run_is_named_and_the_others_processes_end(hosts: Hosts, model_file: Path) -> None:
    run = running(hosts, model_file)
    try:
        a_processes = descendants(hosts.daemons["a"].pid)
        b_processes = descendants(hosts.daemons["b"].pid)
        assert len(a_processes) >= 3 and len(b_processes) >= 2  # the sim and two agents; two agents
        os.killpg(hosts.daemons["b"].pid, signal.SIGKILL)  # the host, its agents with it
        assert run.wait(timeout=120) == exit_codes.HOST_LOST
        rest = run.stderr.read()
        assert "host b was lost" in rest
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    deadline = time.monotonic() + 30
    while still_running(a_processes | b_processes) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not still_running(a_processes), "host a kept the run's processes"
    assert not still_running(b_processes), "host b's agents outlived it"
    assert hosts.daemons["a"].poll() is None  # the daemon itself waits for the next launch


def test_a_host_with_another_key_is_refused_and_named_and_runs_nothing(
    hosts: Hosts, model_file: Path
) -> None:
    os.killpg(hosts.daemons["b"].pid, signal.SIGTERM)
    hosts.daemons["b"].wait(timeout=30)
    hosts.daemons["b"] = start_daemon(hosts.folder, hosts.port, "b", Key.generate())  # not the launcher's
    command = hosts.run(model_file, "--steps", "30")
    command[command.index("--hosts-timeout") + 1] = "5"
    done = subprocess.run(command, capture_output=True, text=True, timeout=240)
    assert done.returncode == exit_codes.NOT_READY, done.stderr[-2000:]
    assert "host b did not answer with its key" in done.stderr
    assert "run FAILED" in done.stdout and (hosts.folder / "out" / "logs").is_dir()
    assert descendants(hosts.daemons["b"].pid) == set()


def test_a_forged_or_replayed_launch_starts_nothing(hosts: Hosts, model_file: Path) -> None:
    from swarm_runtime.comm.keys import HostKeys
    from swarm_runtime.comm.messages import HostLaunchMsg, encode
    from swarm_runtime.comm.session import ZenohOptions, open_session
    from swarm_runtime.supervise.launcher import ProcessGroup, start_router

    group = ProcessGroup()
    try:
        start_router(group, f"tcp/127.0.0.1:{hosts.port}")
        keys = HostKeys("a")
        forged = HostLaunchMsg(launch="forged", nonce="0" * 32, config={}, model_sha256="0" * 64, sim=True,
                               agents=[0], secrets=b"")  # fmt: skip
        with open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{hosts.port}",))) as session:
            deadline = time.monotonic() + 60
            while not list(session.liveliness().get(keys.alive, timeout=1.0)):
                assert time.monotonic() < deadline, "host a never connected"
            session.put(keys.launch, encode(forged))  # unsealed
            session.put(keys.launch, Key.generate().seal(keys.launch, encode(forged)))  # another key
            own = host_key(Key.from_hex((hosts.folder / "launcher.key").read_text()), "a")
            session.put(keys.launch, own.seal(keys.launch, encode(forged)))  # its key, a stale nonce
            deadline = time.monotonic() + 30
            log = hosts.folder / "a.log"
            while log.read_text().count("refused") < 3:
                assert time.monotonic() < deadline, log.read_text()
                time.sleep(0.1)
        text = log.read_text()
        assert text.count("refused a launch (unauthenticated)") == 2 and "launch forged: stale" in text
        assert descendants(hosts.daemons["a"].pid) == set()
    finally:
        group.shutdown(grace=2.0)


def test_ctrl_c_to_the_launcher_stops_every_hosts_processes(hosts: Hosts, model_file: Path) -> None:
    run = running(hosts, model_file)
    try:
        started = descendants(hosts.daemons["a"].pid) | descendants(hosts.daemons["b"].pid)
        assert len(started) >= 5
        run.send_signal(signal.SIGINT)
        assert run.wait(timeout=120) == exit_codes.INTERRUPTED
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    deadline = time.monotonic() + 30
    while still_running(started) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not still_running(started), "a host kept the run's processes"
    assert all(d.poll() is None for d in hosts.daemons.values())  # the daemons wait for the next run


def test_a_launcher_killed_mid_run_leaves_no_process_on_the_hosts(hosts: Hosts, model_file: Path) -> None:
    run = running(hosts, model_file, start_new_session=True)
    try:
        started = descendants(hosts.daemons["a"].pid) | descendants(hosts.daemons["b"].pid)
        os.killpg(run.pid, signal.SIGKILL)  # the launcher and its router, with no chance to stop anything
        run.wait(timeout=30)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    deadline = time.monotonic() + 60
    while still_running(started) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not still_running(started), "a host kept the run's processes without its launcher"
    assert all(d.poll() is None for d in hosts.daemons.values())


@pytest.mark.slow  # CI time, as test_secured: TLS handshakes for two routers and eight clients
def test_a_secured_plan_with_daemons_runs_from_one_command_and_its_acl_keeps_hosts_apart(
    tmp_path: Path, model_file: Path
) -> None:
    from swarm_runtime.comm.keys import HostKeys
    from swarm_runtime.comm.session import ZenohOptions, open_session
    from swarm_runtime.deploy.plan import HostMap

    ports = [free_port(), free_port()]
    hostmap = HostMap.model_validate(
        {"run_id": "secured-hosts", "agents": 4, "daemons": True, "hosts": [
            {"name": "a", "address": "127.0.0.1", "port": ports[0], "sim": True, "agents": [0, 1]},
            {"name": "b", "address": "127.0.0.1", "port": ports[1], "agents": [2, 3]}]}
    )  # fmt: skip
    plan = tmp_path / "plan"
    daemons = planned_daemons(hostmap, plan, tmp_path)
    try:
        command = [*SWARM, "run", "--hosts", str(plan), "--model", str(model_file), "--agents", "4",
                   "--seed", "5", "--steps", "30", "--out", str(tmp_path / "out")]  # fmt: skip
        done = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert done.returncode == exit_codes.OK, done.stderr[-3000:]
        assert "[b] agent 2 exited 0" in done.stderr
        # host b's own credential may not launch anything on host a: its router drops the put
        with open_session(ZenohOptions(config_file=plan / "b" / "host-b.json5")) as session:
            session.put(HostKeys("a").launch, b"from host b")
            time.sleep(1.0)  # no event to wait on: a refused put leaves no trace but the router's log
        assert "refused a launch" not in (tmp_path / "a.log").read_text()
    finally:
        for daemon in daemons.values():
            if daemon.poll() is None:
                os.killpg(daemon.pid, signal.SIGTERM)
                daemon.wait(timeout=30)
    local = subprocess.run(
        [*SWARM, "run", "--model", str(model_file), "--agents", "4", "--seed", "5", "--steps", "30",
         "--quiet", "--out", str(tmp_path / "local")],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert local.returncode == exit_codes.OK
    with (
        np.load(tmp_path / "out" / "trajectory.npz") as split,
        np.load(tmp_path / "local" / "trajectory.npz") as one,
    ):
        np.testing.assert_array_equal(split["actions"], one["actions"])
        np.testing.assert_array_equal(split["state.positions"], one["state.positions"])
