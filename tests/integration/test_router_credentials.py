"""A host's router credential is worth no more than its host's processes: at the hub it may put
only what those processes may put (they are what it forwards), nothing of the sim's or of
another host's agents."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from swarm_runtime.comm.auth import TeamKeys, read_key_file
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.session import ZenohOptions, open_session
from swarm_runtime.deploy.plan import HostMap, write_plan
from swarm_runtime.supervise.launcher import ProcessGroup, free_port, start_router
from tests.system.conftest import ROOT

RUN = "split"


def plan_two_hosts(tmp_path: Path) -> tuple[Path, int]:
    hub_port = free_port()
    hosts = HostMap.model_validate(
        {
            "run_id": RUN,
            "agents": 3,
            "hosts": [
                {"name": "a", "address": "127.0.0.1", "port": hub_port, "sim": True, "agents": [0]},
                {"name": "b", "address": "127.0.0.1", "port": free_port(), "agents": [1, 2]},
            ],
        }
    )
    plan = tmp_path / "plan"
    write_plan(hosts, plan)
    return plan, hub_port


def test_a_host_folder_holds_only_its_own_credentials_and_keys(tmp_path: Path) -> None:
    plan, _ = plan_two_hosts(tmp_path)
    a = {p.name for p in (plan / "a").iterdir()}
    b = {p.name for p in (plan / "b").iterdir()}
    assert {"sim.json5", "sim.msgkey", "agent-0.msgkey", "router-a.key"} <= a
    assert {"agent-1.msgkey", "agent-2.msgkey", "router-b.key"} <= b
    assert not {n for n in b if n.startswith(("sim", "agent-0", "router-a"))}
    assert not {n for n in a if n.startswith(("agent-1", "agent-2", "router-b."))}

    def users(host: str) -> set[str]:
        return {line.split(":")[0] for line in (plan / host / "credentials.txt").read_text().splitlines()}

    # each router checks its own processes' passwords; the hub also the routers that connect to it
    assert users("a") == {"sim", "agent-0", "router-b"}
    assert users("b") == {"agent-1", "agent-2"}
    # the message keys form the tree of comm/auth.py: each agent's derives from the sim's run key
    team = TeamKeys(read_key_file(plan / "a" / "sim.msgkey"))
    for host, agent in (("a", 0), ("b", 1), ("b", 2)):
        assert read_key_file(plan / host / f"agent-{agent}.msgkey").hex() == team.agent(agent).hex()
    assert (plan / "b" / "agent-1.msgkey").stat().st_mode & 0o077 == 0


def router_b_as_client(plan: Path, hub_port: int, tmp_path: Path) -> Path:
    """A client config made of host b's router credential (its certificate, key and password)."""
    router = json.loads((plan / "b" / "router.json5").read_text())
    tls = router["transport"]["link"]["tls"]
    client = {
        "mode": "client",
        "connect": {"endpoints": [f"tls/127.0.0.1:{hub_port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": tls["root_ca_certificate"],
                    "enable_mtls": True,
                    "verify_name_on_connect": False,
                    "connect_certificate": tls["connect_certificate"],
                    "connect_private_key": tls["connect_private_key"],
                }
            },
            "auth": {"usrpwd": {k: router["transport"]["auth"]["usrpwd"][k] for k in ("user", "password")}},
        },
    }
    path = tmp_path / "stolen.json5"
    path.write_text(json.dumps(client))
    return path


@pytest.mark.timeout(120)
def test_a_spoke_routers_credential_puts_at_the_hub_only_what_its_hosts_processes_may(
    tmp_path: Path,
) -> None:
    plan, hub_port = plan_two_hosts(tmp_path)
    keys = RunKeys(RUN)
    forbidden = [keys.stop, keys.reset, keys.end, keys.observation(1), keys.action(0), keys.ack(0)]
    forwarded = keys.action(1)  # agent 1 runs on host b: its router forwards its actions
    heard: dict[str, int] = {}
    arrived = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        heard[key] = heard.get(key, 0) + 1
        if key == forwarded:
            arrived.set()

    group = ProcessGroup()
    try:
        start_router(
            group,
            f"tls/127.0.0.1:{hub_port}",
            env={"PYTHONPATH": str(ROOT)},
            log_path=tmp_path / "hub.log",
            zenoh_config=plan / "a" / "router.json5",
        )
        # the sim's own session at the hub listens to everything of the run
        with open_session(ZenohOptions(config_file=plan / "a" / "sim.json5")) as sim:
            subscriber = sim.declare_subscriber(f"{keys.prefix}/**", on_sample)
            with open_session(
                ZenohOptions(config_file=router_b_as_client(plan, hub_port, tmp_path))
            ) as thief:
                block = zenoh.CongestionControl.BLOCK
                deadline = time.monotonic() + 30
                while not arrived.is_set():
                    assert time.monotonic() < deadline, "the control put never arrived"
                    for key in forbidden:
                        thief.put(key, b"forged", congestion_control=block)
                    thief.put(forwarded, b"control", congestion_control=block)
                    arrived.wait(0.5)
                # Once more, now that the route exists; the control sent after them on the same
                # link arrives after anything of theirs that the hub let through.
                arrived.clear()
                for key in forbidden:
                    thief.put(key, b"forged", congestion_control=block)
                thief.put(forwarded, b"control", congestion_control=block)
                assert arrived.wait(30), "the last control put never arrived"
            subscriber.undeclare()
    finally:
        group.shutdown(grace=3.0)
    assert heard.get(forwarded, 0) >= 2
    assert {k: n for k, n in heard.items() if k in forbidden} == {}
