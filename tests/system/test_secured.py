"""A run secured by `swarm deploy plan`: mutual TLS, one credential per process, access control."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest
import zenoh

from swarm_runtime import exit_codes
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import ActionMsg, StopMsg, encode, encode_fields
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, open_session
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.deploy.plan import HostMap, write_plan
from swarm_runtime.supervise.launcher import ProcessGroup, free_port, start_router
from tests.system.conftest import ROOT, outliving, run_config
from tests.system.test_runtime import _processes_mentioning


@pytest.mark.slow  # CI time; test_two_hosts runs the same checks across two hosts (as root)
def test_a_planned_secured_run_works_and_refuses_what_its_acl_does_not_grant(
    tmp_path: Path, model_file: Path
) -> None:
    port = free_port()
    hosts = HostMap.model_validate(
        {
            "run_id": "secure",
            "agents": 3,
            "hosts": [{"name": "a", "address": "127.0.0.1", "port": port, "sim": True, "agents": [0, 1, 2]}],
        }
    )
    plan = tmp_path / "plan"
    write_plan(hosts, plan)
    endpoint = f"tls/127.0.0.1:{port}"
    # addressed: the ACL must let an agent put its aggregates on the per-receiver keys too
    config = run_config(
        model_file, agents=3, steps=300, run_id="secure", step_timeout_s=3.0, aggregate_routing="addressed"
    )
    run_yaml = tmp_path / "run.yaml"
    run_yaml.write_text(dump_yaml_config(config))
    out = tmp_path / "run"
    env = {"PYTHONPATH": str(ROOT)}
    group = ProcessGroup()
    try:
        start_router(
            group,
            endpoint,
            env=env,
            log_path=tmp_path / "router.log",
            zenoh_config=plan / "a" / "router.json5",
        )
        # a client without the deployment's credentials is refused
        with pytest.raises(ZenohSetupError), open_session(ZenohOptions(connect=(endpoint,))):
            pass
        common = ["--config", str(run_yaml), "--connect", endpoint]
        sim = group.start(
            "sim",
            [sys.executable, "-m", "sim_server", *common, "--out", str(out),
             "--zenoh-config", str(plan / "a" / "sim.json5")],
            env=env,
            log_path=tmp_path / "sim.log",
        )  # fmt: skip
        for i in range(3):
            group.start(
                f"agent {i}",
                [sys.executable, "-m", "agent", *common, "--id", str(i),
                 "--zenoh-config", str(plan / "a" / f"agent-{i}.json5")],
                env=env,
                log_path=tmp_path / f"agent_{i}.log",
            )  # fmt: skip
        keys = RunKeys("secure")
        # agent 0's own credentials: it may put its own action, not agent 1's, and no STOP
        with open_session(ZenohOptions(config_file=plan / "a" / "agent-0.json5")) as session:
            deadline = time.monotonic() + 60
            while not list(session.liveliness().get(keys.alive_sim, timeout=1.0)):
                assert time.monotonic() < deadline, "the sim never came up"
            fields = {"step": 10, "agent": 1, "action": [1.0, 1.0], "heard": 0, "expected": 0, "ages": []}
            block = zenoh.CongestionControl.BLOCK
            for _ in range(20):
                session.put(keys.action(1), encode_fields(ActionMsg, **fields), congestion_control=block)
                session.put(keys.stop, encode(StopMsg(reason="forged")), congestion_control=block)
                # the control: on its own action key its puts do get through (and are refused there)
                session.put(keys.action(0), b"not msgpack", congestion_control=block)
            assert sim.process.wait(timeout=180) == exit_codes.OK
    finally:
        group.shutdown(grace=3.0)
    metrics = json.loads((out / "metrics.json").read_text())
    messages = json.loads((out / "messages.json").read_text())
    assert metrics["status"] == "finished" and metrics["agents_lost"] == {}
    assert messages["agents_reported"] == 3
    assert messages["sim"]["invalid_not_msgpack"] == 20  # what the ACL grants arrives
    # what it does not grant was kept out by the router: nothing reached the sim or the agents
    assert messages["sim"].get("invalid_wrong_token", 0) == 0
    assert messages["sim"].get("invalid_sender_mismatch", 0) == 0
    assert all(a.get("stops_refused", 0) == 0 for a in messages["per_agent"].values())


def test_a_planned_training_run_collects_through_its_acl_and_a_worker_cannot_act_as_another(
    tmp_path: Path, model_file: Path
) -> None:
    from swarm_runtime.comm.auth import read_key_file, with_key
    from swarm_runtime.comm.keys import CoordinatorKeys
    from swarm_runtime.deploy.plan import DENIAL_LOG, count_denials
    from swarm_runtime.model.weights import load_weights
    from swarm_runtime.nodes.coordinator import local_coordinator
    from swarm_runtime.nodes.worker import worker_command
    from swarm_runtime.train.coordinator import CoordinatorCollector
    from tests.system.test_coordinator import assert_started_from, starts, stored_workers

    port, run_id = free_port(), "secure-train"
    hosts = HostMap.model_validate(
        {
            "run_id": run_id,
            "hosts": [
                {
                    "name": "t",
                    "address": "127.0.0.1",
                    "port": port,
                    "coordinator": True,
                    "workers": ["w0", "w1"],
                }
            ],
        }
    )
    plan = tmp_path / "plan"
    write_plan(hosts, plan)
    endpoint = f"tls/127.0.0.1:{port}"
    task, task_config, wanted = starts(0.2, trajectories=3, teams=[3])
    env = {"PYTHONPATH": str(ROOT), "RUST_LOG": DENIAL_LOG}
    coord, w0 = CoordinatorKeys(run_id), RunKeys(run_id, "w0")
    group = ProcessGroup()
    try:
        start_router(
            group,
            endpoint,
            env=env,
            log_path=tmp_path / "router.log",
            zenoh_config=plan / "t" / "router.json5",
        )
        worker = ZenohOptions(config_file=plan / "t" / "worker-w0.json5")
        # the plan's message keys: the worker's own, derived from the coordinator's
        worker_key = read_key_file(plan / "t" / "worker-w0.msgkey")
        group.start(
            "worker w0",
            worker_command(run_id, "w0", worker, 3),
            log_path=tmp_path / "worker.log",
            env=with_key(env, worker_key),
        )
        with local_coordinator(
            run_id,
            workers=0,
            agents_max=3,
            logs=tmp_path / "logs",
            connect=[endpoint],
            zenoh_config=plan / "t" / "coordinator.json5",
            progress=False,
            key=read_key_file(plan / "t" / "coordinator.msgkey"),
        ) as coordinator:
            assert coordinator.wait_for_workers(1, timeout=120) == 1
            # worker w1's credential: no job for w0, no result as w0, nothing into w0's swarm
            with open_session(ZenohOptions(config_file=plan / "t" / "worker-w1.json5")) as session:
                for key in (coord.job("w0"), coord.result("w0"), w0.stop):
                    session.put(key, b"forged", congestion_control=zenoh.CongestionControl.BLOCK)
            collector = CoordinatorCollector(
                coordinator, task, tmp_path / "rollouts", task_config=task_config
            )
            groups = collector.collect(load_weights(model_file), wanted, round_index=1)
    finally:
        group.shutdown(grace=5.0)
    assert_started_from(groups, wanted)
    assert stored_workers(tmp_path / "rollouts" / "round_1") == ["w0"] * sum(g.size for g in wanted)
    denied = count_denials((tmp_path / "router.log").read_text(errors="replace"))
    for key in (coord.job("w0"), coord.result("w0"), w0.stop):
        assert denied[("worker-w1", "Put", key)] == 1, key
    # what the coordinator and the worker did for the round, the ACL granted
    assert not [d for d in denied if d[0] in ("coordinator", "worker-w0")], denied


def test_the_planned_host_launcher_runs_each_hosts_share_and_returns_the_sims_code(
    tmp_path: Path, model_file: Path
) -> None:
    import os
    import shutil
    import subprocess

    ports = [free_port(), free_port()]
    hosts = HostMap.model_validate(
        {
            "run_id": "launched",
            "agents": 3,
            "hosts": [
                {"name": "a", "address": "127.0.0.1", "port": ports[0], "sim": True, "agents": [0]},
                {"name": "b", "address": "127.0.0.1", "port": ports[1], "agents": [1, 2]},
            ],
        }
    )
    plan = tmp_path / "plan"
    write_plan(hosts, plan)
    run_yaml = tmp_path / "run.yaml"
    run_yaml.write_text(dump_yaml_config(run_config(model_file, agents=3, steps=100, run_id="launched")))
    script = ROOT / "deploy" / "launch_planned_host.sh"
    bin_dir = str(Path(sys.executable).parent)
    assert shutil.which("swarm", path=bin_dir) is not None
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "PYTHONPATH": str(ROOT)}
    out = tmp_path / "run"

    def launch(host: str) -> subprocess.Popen[bytes]:
        log = (tmp_path / f"host_{host}.log").open("wb")
        argv = ["bash", str(script), str(plan / host), str(run_yaml), str(out)]
        return subprocess.Popen(argv, stdout=log, stderr=log, env=env, start_new_session=True)

    far = launch("b")
    try:
        near = launch("a")
        try:
            assert near.wait(timeout=120) == exit_codes.OK
        finally:
            if near.poll() is None:
                os.killpg(near.pid, 9)
        assert far.wait(timeout=30) == exit_codes.OK  # its agents left after STOP; it followed
    finally:
        if far.poll() is None:
            os.killpg(far.pid, 9)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "finished" and metrics["agents_lost"] == {}
    assert json.loads((plan / "b" / "host.json").read_text())["processes"] == ["agent-1", "agent-2"]
    assert outliving(set(_processes_mentioning(str(plan))), within=10) == set()
    # SIGKILL of a host's launcher takes its router and agents with it
    far = launch("b")
    deadline = time.monotonic() + 60
    while len(started := set(_processes_mentioning(str(plan / "b")))) < 4:  # launcher, router, 2 agents
        assert time.monotonic() < deadline and far.poll() is None, "host b never started"
        time.sleep(0.2)
    far.kill()
    far.wait(timeout=10)
    assert outliving(started, within=15) == set()
