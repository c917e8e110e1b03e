"""A run secured by `swarm deploy plan`: mutual TLS, one credential per process, access control."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest
import zenoh

from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import ActionMsg, StopMsg, encode, encode_fields
from swarm_runtime.comm.secure import HostMap, write_plan
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, open_session
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.runtime import exit_codes
from swarm_runtime.runtime.launcher import ProcessGroup, free_port, wait_for_line
from tests.system.conftest import ROOT, run_config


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
    config = run_config(model_file, agents=3, steps=300, run_id="secure", step_timeout_s=3.0)
    run_yaml = tmp_path / "run.yaml"
    run_yaml.write_text(dump_yaml_config(config))
    out = tmp_path / "run"
    env = {"PYTHONPATH": str(ROOT)}
    group = ProcessGroup()
    try:
        router = group.start(
            "router",
            [
                sys.executable,
                "-m",
                "swarm_runtime.cli",
                "router",
                "--zenoh-config",
                str(plan / "a" / "router.json5"),
            ],
            stdout=-1,
            env=env,
            log_path=tmp_path / "router.log",
        )
        wait_for_line(router, b"READY", 30)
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
