"""``swarm eval`` and ``swarm train`` with ``--hosts``: a coordinator's workers started on ``swarm
host`` daemons (on loopback). An evaluation on two hosts' workers equals the local one; a host
lost mid-evaluation is named and its jobs go to the other host; a host without the launcher's key
is named with exit 3 and nothing is left running; a training's DAgger rollouts on two hosts'
swarm workers give the model a local coordinated training gives; under a secured plan with
daemons, an evaluation on its workers equals the local one."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key
from swarm_runtime.supervise.launcher import free_port
from tests.system.conftest import ROOT, descendants, outliving, same_evaluation, still_running
from tests.system.test_coordinator import TINY_TRAINING
from tests.system.test_hosts import planned_daemons, start_daemon, two_daemons

SWARM = [sys.executable, "-m", "swarm_runtime.cli"]
HOSTMAP = """run_id: host-workers
hosts:
  - name: a
    address: 127.0.0.1
    coordinator: true
    workers: [a0]
  - name: b
    address: 127.0.0.1
    workers: [b0, b1]
"""


@dataclass
class WorkerHosts:
    folder: Path
    port: int
    daemons: dict[str, subprocess.Popen[bytes]]

    def flags(self) -> list[str]:
        return ["--collector", "zenoh", "--workers", "0", "--hosts", str(self.folder / "hosts.yaml"),
                "--listen", f"tcp/127.0.0.1:{self.port}", "--launcher-key", str(self.folder / "launcher.key"),
                "--hosts-timeout", "30"]  # fmt: skip

    def processes(self) -> set[int]:
        """Every process the daemons started (their workers and the workers' sims and agents)."""
        return set().union(*(descendants(d.pid) for d in self.daemons.values()))


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[WorkerHosts]:
    with two_daemons(tmp_path, HOSTMAP, within=20) as (port, daemons):
        yield WorkerHosts(tmp_path, port, daemons)


def evaluation(model: Path, trajectories: int = 6) -> list[str]:
    return [*SWARM, "eval", "flocking", "--model", f"m={model}", "--agents", "3", "--agents", "5",
            "--delayed", "--set", "duration=0.5", "--trajectories", str(trajectories),
            "--no-measure"]  # fmt: skip


def local_evaluation(model: Path, out: Path, trajectories: int = 6) -> None:
    from swarm_runtime.cli import main

    argv = evaluation(model, trajectories)[len(SWARM) :]  # in this process: no interpreter to start
    assert main([*argv, "--quiet", "--out", str(out)]) == exit_codes.OK


@pytest.mark.slow  # CI time: the lost-host case below runs the same evaluation to the same records
def test_an_evaluation_on_two_hosts_workers_equals_the_local_one(
    hosts: WorkerHosts, model_file: Path
) -> None:
    out = hosts.folder / "hosted"
    done = subprocess.run([*evaluation(model_file), *hosts.flags(), "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == exit_codes.OK, done.stderr[-3000:]
    assert "hosts: a (" in done.stderr and "starts workers b0, b1" in done.stderr
    joined = {w for w in ("a0", "b0", "b1") if f"worker {w} joined (computations" in done.stderr}
    assert joined == {"a0", "b0", "b1"}, done.stderr[-3000:]
    # stopped when the evaluation was done, each named with its code and why
    assert "[b] worker b1 exited 143: terminated (SIGTERM) (the coordinator is done)" in done.stderr
    assert "READY worker b0" in (out / "coordinator" / "hosts" / "b_worker_b0.log").read_text()
    local_evaluation(model_file, hosts.folder / "local")
    same_evaluation(hosts.folder / "local", out)
    assert outliving(hosts.processes(), within=20) == set()
    assert all(d.poll() is None for d in hosts.daemons.values())  # they wait for the next launch


def test_a_host_lost_mid_evaluation_is_named_and_its_jobs_go_to_the_other(
    hosts: WorkerHosts, model_file: Path
) -> None:
    out = hosts.folder / "hosted"
    command = [*evaluation(model_file, trajectories=20), *hosts.flags(), "--out", str(out)]
    run = subprocess.Popen(command, cwd=ROOT, stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(run.stderr or ()), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while not all(any(f"worker {w} joined" in line for line in lines) for w in ("a0", "b0", "b1")):
            assert time.monotonic() < deadline and run.poll() is None, "".join(lines)
            time.sleep(0.05)
        b_processes = descendants(hosts.daemons["b"].pid)
        os.killpg(hosts.daemons["b"].pid, signal.SIGKILL)  # the host, its workers with it
        assert run.wait(timeout=300) == exit_codes.OK, "".join(lines)[-3000:]
        reader.join(timeout=10)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
    err = "".join(lines)
    assert "hosts: host b was lost; its workers' jobs go to the other workers" in err
    assert "coordinator: worker b0 lost" in err and "coordinator: worker b1 lost" in err
    assert outliving(b_processes, within=20) == set(), "host b's workers outlived it"
    local_evaluation(model_file, hosts.folder / "local", trajectories=20)
    same_evaluation(hosts.folder / "local", out)


@pytest.mark.slow  # the default suite's time: test_hosts.py refuses a daemon with another key by default
def test_a_host_without_the_launchers_key_is_named_and_nothing_keeps_running(
    hosts: WorkerHosts, model_file: Path
) -> None:
    os.killpg(hosts.daemons["b"].pid, signal.SIGTERM)
    hosts.daemons["b"].wait(timeout=30)
    hosts.daemons["b"] = start_daemon(hosts.folder, hosts.port, "b", Key.generate())  # not the launcher's
    flags = hosts.flags()
    flags[flags.index("--hosts-timeout") + 1] = "5"
    done = subprocess.run([*evaluation(model_file), *flags, "--quiet", "--out", str(hosts.folder / "out")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == exit_codes.NOT_READY, done.stderr[-2000:]
    assert "swarm eval: error: host b did not answer with its key within 5 s" in done.stderr
    # host a had started its worker before b was asked: stopped again, and b started nothing
    assert "[a] worker a0 exited 143" in done.stderr
    assert outliving(hosts.processes(), within=20) == set()
    assert still_running({d.pid for d in hosts.daemons.values()}) == {d.pid for d in hosts.daemons.values()}


@pytest.mark.slow  # CI time; the swarm workers' launch differs from the compute workers' in its agents
def test_a_training_on_two_hosts_swarm_workers_gives_the_local_coordinated_model(
    hosts: WorkerHosts, tmp_path: Path
) -> None:
    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_TRAINING)
    train = [*SWARM, "train", "flocking", "--config", str(config), "--quiet"]
    hosted = subprocess.run([*train, *hosts.flags(), "--out", str(tmp_path / "hosted")],
                            cwd=ROOT, capture_output=True, text=True, timeout=400)  # fmt: skip
    assert hosted.returncode == exit_codes.OK, hosted.stderr[-3000:]
    assert "[b] worker b0 exited 143" in hosted.stderr
    # each host ran its workers' swarms: a sim and three agents per worker
    assert len(list((tmp_path / "work_b" / "host-workers" / "logs" / "b1").glob("agent_*.log"))) == 3
    local = subprocess.run([*train, "--collector", "zenoh", "--workers", "1", "--out",
                            str(tmp_path / "local")], cwd=ROOT, capture_output=True, text=True,
                           timeout=400)  # fmt: skip
    assert local.returncode == exit_codes.OK, local.stderr[-3000:]
    a, b = (
        load_file(tmp_path / "hosted" / "model.safetensors"),
        load_file(tmp_path / "local" / "model.safetensors"),
    )
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.slow  # CI time, as test_secured: TLS handshakes for two routers and their clients
def test_an_evaluation_on_a_secured_plans_workers_equals_the_local_one(
    tmp_path: Path, model_file: Path
) -> None:
    """``--hosts PLAN``: the coordinator and the launcher log in with their own credentials, each
    worker with its own (the routers take no client without a certificate of the plan, so a
    worker that joined holds its own); nothing is handed over the network, and the records are
    the local ones."""
    from swarm_runtime.deploy.plan import HostMap

    ports = [free_port(), free_port()]
    hostmap = HostMap.model_validate(
        {"run_id": "secured-workers", "daemons": True, "hosts": [
            {"name": "a", "address": "127.0.0.1", "port": ports[0], "coordinator": True, "workers": ["a0"]},
            {"name": "b", "address": "127.0.0.1", "port": ports[1], "workers": ["b0"]}]}
    )  # fmt: skip
    plan = tmp_path / "plan"
    daemons = planned_daemons(hostmap, plan, tmp_path)
    try:
        out = tmp_path / "secured"
        done = subprocess.run(
            [*evaluation(model_file), "--collector", "zenoh", "--workers", "0", "--hosts", str(plan),
             "--hosts-timeout", "60", "--out", str(out)],
            cwd=ROOT, capture_output=True, text=True, timeout=400,
        )  # fmt: skip
        assert done.returncode == exit_codes.OK, done.stderr[-3000:]
        assert "worker b0 joined (computations" in done.stderr and "[b] worker b0 exited 143" in done.stderr
    finally:
        everything = set().union(*(descendants(d.pid) | {d.pid} for d in daemons.values()))
        for daemon in daemons.values():
            if daemon.poll() is None:
                os.killpg(daemon.pid, signal.SIGTERM)
                daemon.wait(timeout=30)
        assert outliving(everything, within=20) == set()
    local_evaluation(model_file, tmp_path / "local")
    same_evaluation(tmp_path / "local", out)
