"""Two hosts emulated by network namespaces: a swarm secured by `swarm deploy plan`, and an
evaluation on two hosts' `swarm host` daemons.

Each test creates two namespaces joined by a veth pair (addresses inside them only); the swarm
tests start a router per namespace, the sim and agents 0-2 on host A, agents 3-5 on host B; the
evaluation test a daemon per namespace, the evaluation's coordinator on host A. All of it is
removed, also on failure. Needs root (``ip netns``); skipped with the reason elsewhere. Run alone with
``sudo .venv/bin/python -m pytest tests/system/test_two_hosts.py``.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from swarm_runtime import exit_codes
from swarm_runtime.cli import main as swarm_main
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.deploy.plan import DENIAL_LOG, HostMap, count_denials, write_plan
from swarm_runtime.run_config import RunConfig
from swarm_runtime.supervise.launcher import ProcessGroup, drain_stdout, wait_for_line
from tests.system.conftest import ROOT, run_config, same_evaluation
from tests.system.netns_client import FORGED_TOKEN_AGENT
from tests.system.test_runtime import centralized_delayed_rollout

PORT = 7447  # inside the test's own namespaces: nothing else listens there
NEAR, FAR = [0, 1, 2], [3, 4, 5]


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


@dataclass
class Hosts:
    """Two namespaces ``a`` and ``b``: their names, addresses and the veth end in ``a``."""

    ns: dict[str, str]
    address: dict[str, str]
    link_a: str

    def partition(self, seconds: float) -> None:
        """Take the link down for ``seconds`` (the experiment's stimulus, not a wait for an event)."""
        assert _ip("-n", self.ns["a"], "link", "set", self.link_a, "down").returncode == 0
        try:
            time.sleep(seconds)
        finally:
            assert _ip("-n", self.ns["a"], "link", "set", self.link_a, "up").returncode == 0


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    if sys.platform != "linux" or os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("emulating two hosts needs Linux, root and iproute2's ip (ip netns)")
    tag = secrets.token_hex(3)
    ns = {"a": f"swarm-a-{tag}", "b": f"swarm-b-{tag}"}
    subnet = f"10.213.{secrets.randbelow(256)}"
    address = {"a": f"{subnet}.1", "b": f"{subnet}.2"}
    link = {"a": f"swa{tag}", "b": f"swb{tag}"}
    created = []
    try:
        for side in ("a", "b"):
            made = _ip("netns", "add", ns[side])
            if made.returncode != 0:
                pytest.skip(f"cannot create a network namespace here: {made.stderr.strip()}")
            created.append(ns[side])
        commands = [
            ["link", "add", link["a"], "netns", ns["a"], "type", "veth",
             "peer", "name", link["b"], "netns", ns["b"]],
            *[["-n", ns[s], "addr", "add", f"{address[s]}/24", "dev", link[s]] for s in ("a", "b")],
            *[["-n", ns[s], "link", "set", dev, "up"] for s in ("a", "b") for dev in ("lo", link[s])],
        ]  # fmt: skip
        for command in commands:
            done = _ip(*command)
            assert done.returncode == 0, f"ip {' '.join(command)}: {done.stderr}"
        yield Hosts(ns, address, link["a"])
    finally:
        for name in created:
            left = _ip("netns", "pids", name).stdout.split()
            _ip("netns", "del", name)
            assert not left, f"processes left in {name}: {left}"
        remaining = _ip("netns", "list").stdout
        assert not any(name in remaining for name in created), remaining


class Deployment:
    """The planned processes of one run across the two namespaces."""

    def __init__(self, hosts: Hosts, folder: Path, config: RunConfig) -> None:
        self.hosts, self.folder, self.config = hosts, folder, config
        self.plan = folder / "plan"
        host_map = HostMap.model_validate(
            {
                "run_id": config.run_id,
                "agents": config.agents,
                "lease_ms": 1000,  # a partition of 2 s outlives it: routes and tokens go, then return
                "hosts": [
                    {"name": "a", "address": hosts.address["a"], "port": PORT, "sim": True, "agents": NEAR},
                    {"name": "b", "address": hosts.address["b"], "port": PORT, "agents": FAR},
                ],
            }
        )
        write_plan(host_map, self.plan)
        self.run_yaml = folder / "run.yaml"
        self.run_yaml.write_text(dump_yaml_config(config))
        self.out = folder / "run"
        self.env = {**os.environ, "PYTHONPATH": str(ROOT), "RUST_LOG": DENIAL_LOG}
        self.group = ProcessGroup()

    def endpoint(self, side: str) -> str:
        return f"tls/{self.hosts.address[side]}:{PORT}"

    def start(self, name: str, side: str, argv: list[str]) -> subprocess.Popen[bytes]:
        child = self.group.start(
            name,
            ["ip", "netns", "exec", self.hosts.ns[side], sys.executable, *argv],
            log_path=self.folder / f"{name.replace(' ', '_')}.log",
            stdout=subprocess.PIPE if name.startswith("router") else None,
            env=self.env,
        )
        if name.startswith("router"):
            wait_for_line(child, b"READY", 30)
            drain_stdout(child)  # its log (RUST_LOG) must not fill the pipe and stall it
        return child.process

    def client(self, side: str, *args: str, timeout: float = 120) -> int:
        """Run the test's own client inside host ``side``; its exit code."""
        argv = ["ip", "netns", "exec", self.hosts.ns[side], sys.executable, "-m", "tests.system.netns_client"]
        return subprocess.run([*argv, *args], env=self.env, timeout=timeout).returncode

    def start_routers(self) -> None:
        for side in ("a", "b"):
            self.start(f"router {side}", side, ["-m", "swarm_runtime.cli", "router", "--zenoh-config",
                                                 str(self.plan / side / "router.json5")])  # fmt: skip

    def start_swarm(self) -> subprocess.Popen[bytes]:
        common = ["--config", str(self.run_yaml)]
        sim = self.start("sim", "a", ["-m", "sim_server", *common, "--out", str(self.out),
                                      "--zenoh-config", str(self.plan / "a" / "sim.json5")])  # fmt: skip
        for i in range(self.config.agents):
            side = "a" if i in NEAR else "b"
            credentials = str(self.plan / side / f"agent-{i}.json5")
            self.start(f"agent {i}", side, ["-m", "agent", *common, "--id", str(i),
                                            "--zenoh-config", credentials])  # fmt: skip
        return sim

    def rejoined(self, agents: list[int], timeout: float) -> int:
        """Wait until the sim's log says each of ``agents`` rejoined; the last step one did."""
        log, deadline = self.folder / "sim.log", time.monotonic() + timeout
        while True:
            text = log.read_text(errors="replace") if log.exists() else ""
            steps = {int(m[1]): int(m[2]) for m in re.finditer(r"agent (\d+) rejoined at step (\d+)", text)}
            if set(agents) <= set(steps):
                return max(steps[i] for i in agents)
            assert time.monotonic() < deadline, f"not every one of {agents} rejoined: {steps}"
            time.sleep(0.2)

    def agent_codes(self) -> list[int]:
        return [c.process.wait(timeout=30) for c in self.group.children if c.name.startswith("agent")]

    def results(self) -> tuple[dict, dict]:  # type: ignore[type-arg]
        metrics = json.loads((self.out / "metrics.json").read_text())
        messages = json.loads((self.out / "messages.json").read_text())
        return metrics, messages

    def close(self) -> None:
        self.group.shutdown(grace=3.0, last=[c for c in self.group.children if c.name.startswith("router")])
        assert not self.group.alive(), "a child survived shutdown"


@pytest.fixture
def deployment(
    hosts: Hosts, tmp_path: Path, model_file: Path, request: pytest.FixtureRequest
) -> Iterator[Deployment]:
    config = run_config(model_file, **request.param)
    planned = Deployment(hosts, tmp_path, config)
    try:
        yield planned
    finally:
        planned.close()


@pytest.mark.parametrize(
    "deployment", [{"agents": 6, "steps": 150, "run_id": "two-hosts", "step_timeout_s": 3.0}], indirect=True
)
def test_a_run_across_two_hosts_equals_the_centralized_model_and_its_acl_holds(
    deployment: Deployment,
) -> None:
    deployment.start_routers()
    # a client without the deployment's credentials is refused, on either host
    assert deployment.client("b", "refused", deployment.endpoint("b")) == 0
    assert deployment.client("a", "refused", deployment.endpoint("a")) == 0
    sim = deployment.start_swarm()
    # agent 3's own credentials, on host B: forge agent 4's action, STOP, a token not its own
    agent_3 = str(deployment.plan / "b" / "agent-3.json5")
    assert deployment.client("b", "forge", agent_3, deployment.config.run_id, "3", "4", "20") == 0
    assert sim.wait(timeout=180) == exit_codes.OK
    assert deployment.agent_codes() == [exit_codes.OK] * 6
    metrics, messages = deployment.results()
    assert metrics["status"] == "finished" and metrics["agents_lost"] == {}
    assert messages["agents_reported"] == 6
    # lockstep across the two hosts is the centralized model, forgeries or not
    reference = centralized_delayed_rollout(deployment.config, Path(deployment.config.model))
    data = np.load(deployment.out / "trajectory.npz")
    np.testing.assert_allclose(data["actions"], reference.actions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(data["state.positions"], reference.states.positions, rtol=0, atol=1e-9)
    # what the ACL grants arrives (and is refused by the sim as malformed) ...
    assert messages["sim"]["invalid_not_msgpack"] == 20
    # ... what it does not grant was stopped by host B's router, counted there, and reached no one
    keys = RunKeys(deployment.config.run_id)
    denied = count_denials((deployment.folder / "router_b.log").read_text(errors="replace"))
    assert swarm_main(["deploy", "denials", str(deployment.folder / "router_b.log")]) == 0
    assert denied[("agent-3", "Put", keys.action(4))] == 20
    assert denied[("agent-3", "Put", keys.stop)] == 20
    assert denied[("agent-3", "Liveliness Token", keys.alive_agent(FORGED_TOKEN_AGENT))] >= 1
    assert messages["sim"].get("unknown_agent_tokens", 0) == 0
    assert messages["sim"].get("invalid_sender_mismatch", 0) == 0
    assert all(a.get("stops_refused", 0) == 0 for a in messages["per_agent"].values())


@pytest.mark.parametrize(
    "deployment",
    [
        {
            "agents": 6,
            # Open-ended, ended by the test once the far agents have acted again for a while: a
            # fixed length had to outlast the partition and the reconnection on any machine (with
            # 450 steps the run ended before the far host came back; 3000 took 43 s).
            "steps": 1_000_000,
            "run_id": "partition",
            "step_timeout_s": 0.5,
            "neighbour_timeout_s": 0.5,
            "sim_loss_grace_s": 15.0,  # the far agents outwait the partition (docs/deploy.md)
        }
    ],
    indirect=True,
)
def test_a_partition_between_the_hosts_loses_and_rejoins_only_the_far_agents(deployment: Deployment) -> None:
    deployment.start_routers()
    sim = deployment.start_swarm()
    watcher = str(deployment.plan / "a" / "agent-0.json5")
    assert deployment.client("a", "watch", watcher, deployment.config.run_id, "50") == 0
    deployment.hosts.partition(2.0)
    back_at = deployment.rejoined(FAR, timeout=120)
    # the far agents act again for a while, then the run is ended: the sim writes what it simulated
    assert deployment.client("a", "watch", watcher, deployment.config.run_id, str(back_at + 100)) == 0
    sim.send_signal(signal.SIGTERM)
    assert sim.wait(timeout=60) == exit_codes.TERMINATED
    assert deployment.agent_codes() == [exit_codes.OK] * 6  # each got the STOP
    metrics, messages = deployment.results()
    assert metrics["status"] == "interrupted"
    assert set(metrics["agents_lost"]) == {str(i) for i in FAR}  # the far host, and only it
    assert set(metrics["agents_rejoined"]) == {str(i) for i in FAR}
    for i in FAR:
        lost, back = metrics["agents_lost"][str(i)], metrics["agents_rejoined"][str(i)]
        assert 50 <= lost < back < metrics["last_step"]
        # it outwaited the partition, was told the step to resume at, and acted on from there
        report = messages["per_agent"][str(i)]
        assert report["sim_reconnected"] == 1 and report["resyncs"] == 1
        assert report["actions_sent"] >= metrics["last_step"] - back
    assert all("resyncs" not in messages["per_agent"][str(i)] for i in NEAR)
    assert messages["agents_reported"] == 6


@pytest.mark.slow  # CI time: the same evaluation on loopback daemons runs by default (test_host_workers)
def test_an_evaluation_split_over_two_hosts_workers_equals_the_local_one(
    hosts: Hosts, tmp_path: Path, model_file: Path
) -> None:
    from swarm_runtime.comm.auth import Key, host_key, write_key_file

    launcher = Key.generate()
    write_key_file(tmp_path / "launcher.key", launcher)
    hub = f"tcp/{hosts.address['a']}:{PORT}"
    (tmp_path / "hosts.yaml").write_text(
        f"run_id: eval-two-hosts\nhosts:\n"
        f"  - {{name: a, address: {hosts.address['a']}, coordinator: true, workers: [a0]}}\n"
        f"  - {{name: b, address: {hosts.address['b']}, workers: [b0, b1]}}\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    group = ProcessGroup()
    evaluation = ["-m", "swarm_runtime.cli", "eval", "flocking", "--model", f"m={model_file}",
                  "--agents", "3", "--agents", "5", "--delayed", "--set", "duration=0.5",
                  "--trajectories", "6", "--no-measure", "--quiet"]  # fmt: skip
    try:
        for side in ("a", "b"):
            write_key_file(tmp_path / f"{side}.key", host_key(launcher, side))
            group.start(
                f"host {side}",
                ["ip", "netns", "exec", hosts.ns[side], sys.executable, "-m", "swarm_runtime.cli", "host",
                 "--name", side, "--connect", hub, "--key-file", str(tmp_path / f"{side}.key"),
                 "--workdir", str(tmp_path / f"work_{side}")],
                log_path=tmp_path / f"host_{side}.log", env=env,
            )  # fmt: skip
        done = subprocess.run(
            ["ip", "netns", "exec", hosts.ns["a"], sys.executable, *evaluation, "--collector", "zenoh",
             "--workers", "0", "--listen", hub, "--hosts", str(tmp_path / "hosts.yaml"), "--launcher-key",
             str(tmp_path / "launcher.key"), "--out", str(tmp_path / "split")],
            env=env, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert done.returncode == exit_codes.OK, done.stderr[-3000:]
        assert "[b] worker b1 exited 143" in done.stderr  # host b's workers ran, and were stopped
    finally:
        group.shutdown(grace=5.0)
        assert not group.alive(), "a daemon survived shutdown"
    local = subprocess.run([sys.executable, *evaluation, "--out", str(tmp_path / "local")], env=env,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert local.returncode == exit_codes.OK, local.stderr[-2000:]
    same_evaluation(tmp_path / "split", tmp_path / "local")
