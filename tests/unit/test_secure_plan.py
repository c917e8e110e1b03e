"""`swarm deploy plan` without a network: which host maps are valid, what each identity may send."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import zenoh
from pydantic import ValidationError

from swarm_runtime.comm.keys import CoordinatorKeys, RunKeys
from swarm_runtime.deploy.plan import HostMap, count_denials, role_rules, write_plan

SWARM = {"name": "a", "address": "10.0.0.1", "sim": True, "agents": [0, 1, 2]}


def host_map(*hosts: dict[str, Any], agents: int = 3, **fields: Any) -> HostMap:
    return HostMap.model_validate({"run_id": "r", "agents": agents, "hosts": list(hosts), **fields})


def may(rules: list[dict[str, Any]], message: str, key: str, flow: str = "ingress") -> bool:
    """Whether ``rules`` let their identity send ``message`` on ``key`` into its router (ingress),
    or be sent it (egress)."""
    return any(
        rule["permission"] == "allow"
        and flow in rule["flows"]
        and message in rule["messages"]
        and any(zenoh.KeyExpr(granted).includes(zenoh.KeyExpr(key)) for granted in rule["key_exprs"])
        for rule in rules
    )


def test_a_swarm_a_training_run_or_both_are_valid_maps() -> None:
    assert host_map(SWARM).hub_host.name == "a"
    training = host_map(
        {"name": "t", "address": "10.0.0.3", "coordinator": True},
        {"name": "w", "address": "10.0.0.4", "workers": ["w0", "w1"]},
        agents=0,
    )
    assert training.hub_host.name == "t"  # the coordinator's host, when no sim runs
    assert set(training.identities()) == {"router-t", "router-w", "coordinator", "worker-w0", "worker-w1"}
    both = host_map(SWARM, {"name": "t", "address": "10.0.0.3", "coordinator": True, "workers": ["w0"]})
    assert both.hub_host.name == "a"  # the sim's, when there is one
    assert both.processes(both.hosts[1]) == ["coordinator", "worker-w0"]


@pytest.mark.parametrize(
    ("hosts", "agents", "wanted"),
    [
        ([{**SWARM, "agents": [0, 1]}], 3, "exactly one host"),
        ([{**SWARM, "sim": False}], 3, "exactly one host that runs the sim"),
        ([{"name": "a", "address": "x", "sim": True}], 0, "needs agents"),
        ([{"name": "a", "address": "x", "coordinator": True}], 0, "needs workers"),
        ([{"name": "a", "address": "x", "workers": ["w0"]}], 0, "runs the coordinator"),
        ([{"name": "a", "address": "x", "coordinator": True, "workers": ["w0", "w0"]}], 0, "unique"),
        ([{"name": "a", "address": "x", "coordinator": True, "workers": ["a/b"]}], 0, "worker id"),
        ([{"name": "a", "address": "x"}], 0, "nothing to deploy"),
    ],
)
def test_an_inconsistent_map_is_refused_with_the_reason(
    hosts: list[dict[str, Any]], agents: int, wanted: str
) -> None:
    with pytest.raises(ValidationError, match=wanted):
        host_map(*hosts, agents=agents)


def test_an_agent_may_send_only_as_itself() -> None:
    keys, rules = RunKeys("r"), role_rules("r", "agent", "3")
    for own in (keys.action(3), keys.aggregate(3), keys.report(3), keys.ack(3)):
        assert may(rules, "put", own)
    for other in (keys.action(4), keys.aggregate(4), keys.stop, keys.reset, keys.end, keys.observation(3)):
        assert not may(rules, "put", other)
    assert may(rules, "liveliness_token", keys.alive_agent(3))
    assert not may(rules, "liveliness_token", keys.alive_agent(4))
    assert not may(rules, "liveliness_token", keys.alive_sim)
    assert not may(rules, "declare_queryable", keys.weights(1))
    assert may(rules, "declare_subscriber", keys.aggregates)  # it listens to everyone


def test_only_the_sim_steers_a_swarm_and_only_the_coordinator_hands_out_jobs() -> None:
    keys, coord = RunKeys("r"), CoordinatorKeys("r")
    sim = role_rules("r", "sim")
    for key in (keys.observation(4), keys.stop, keys.reset, keys.end):
        assert may(sim, "put", key)
    assert not may(sim, "put", keys.action(0)) and not may(sim, "put", coord.job("w0"))
    coordinator = role_rules("r", "coordinator")
    assert may(coordinator, "put", coord.job("w0")) and may(coordinator, "reply", coord.weights(2))
    assert not may(coordinator, "put", keys.stop) and not may(coordinator, "put", coord.result("w0"))
    assert not may(coordinator, "liveliness_token", coord.worker("w0"))


def test_whoever_serves_a_key_is_sent_the_queries_on_it_and_no_one_else() -> None:
    keys, coord = RunKeys("r"), CoordinatorKeys("r")
    assert may(role_rules("r", "sim"), "query", keys.weights(3), flow="egress")
    assert may(role_rules("r", "coordinator"), "query", coord.weights(3), flow="egress")
    assert may(role_rules("r", "worker", "w0"), "query", coord.info("w0"), flow="egress")
    assert not may(role_rules("r", "worker", "w0"), "query", coord.info("w1"), flow="egress")
    assert not may(role_rules("r", "agent", "0"), "query", keys.weights(3), flow="egress")


def test_a_worker_acts_only_within_its_own_swarm_and_registration() -> None:
    coord, rules = CoordinatorKeys("r"), role_rules("r", "worker", "w0")
    own, other = RunKeys("r", "w0"), RunKeys("r", "w1")
    assert may(rules, "put", own.stop) and may(rules, "put", own.action(2))
    assert may(rules, "liveliness_token", own.alive_sim) and may(rules, "reply", own.weights(1))
    assert may(rules, "put", coord.result("w0")) and may(rules, "liveliness_token", coord.worker("w0"))
    assert may(rules, "reply", coord.info("w0"))
    for key in (other.stop, other.action(2), coord.result("w1"), coord.job("w0"), RunKeys("r").stop):
        assert not may(rules, "put", key)
    assert not may(rules, "liveliness_token", coord.worker("w1"))
    assert not may(rules, "reply", coord.weights(1))


def test_with_daemons_each_host_speaks_only_as_itself_and_only_the_launcher_launches(tmp_path: Path) -> None:
    from swarm_runtime.comm.auth import host_key, read_key_file
    from swarm_runtime.comm.keys import HostKeys

    hosts = host_map(
        {**SWARM, "agents": [0, 1]}, {"name": "b", "address": "10.0.0.2", "agents": [2]}, daemons=True
    )
    assert hosts.processes(hosts.hosts[0])[-2:] == ["host-a", "launcher"]  # the launcher at the hub
    assert hosts.processes(hosts.hosts[1]) == ["agent-2", "host-b"]
    a, b = HostKeys("a"), HostKeys("b")
    daemon = role_rules("r", "host", "b")
    assert may(daemon, "put", b.events) and may(daemon, "liveliness_token", b.alive)
    assert may(daemon, "reply", b.info) and may(daemon, "reply", b.result("r"))
    for key in (a.events, b.launch, b.stop, a.launch):
        assert not may(daemon, "put", key)
    assert not may(daemon, "liveliness_token", a.alive) and not may(daemon, "reply", b.model("r"))
    assert may(daemon, "put", b.launch, flow="egress")  # it is sent its launches …
    assert not may(daemon, "put", a.launch, flow="egress")  # … and not another host's
    launcher = role_rules("r", "launcher")
    for key in (a.launch, b.stop):
        assert may(launcher, "put", key)
    assert may(launcher, "reply", a.model("r")) and may(launcher, "liveliness_token", b.launcher("r"))
    assert not may(launcher, "put", a.events) and not may(launcher, "put", RunKeys("r").stop)
    for process in ("sim", "agent"):
        assert not may(role_rules("r", process, "0" if process == "agent" else None), "put", a.launch)
    write_plan(hosts, tmp_path / "plan")
    root = read_key_file(tmp_path / "plan" / "a" / "launcher.msgkey")
    for name in ("a", "b"):
        own = read_key_file(tmp_path / "plan" / name / f"host-{name}.msgkey")
        assert own.hex() == host_key(root, name).hex()
    assert not (tmp_path / "plan" / "b" / "launcher.msgkey").exists()  # the launcher's key stays at the hub
    plain = host_map(SWARM)
    assert not any(i.startswith("host-") or i == "launcher" for i in plain.identities())
    # a router hears the daemons' keys only where it carries a daemon's or the launcher's traffic
    assert may(role_rules("r", "router", None, [("host", "b")]), "put", b.launch, flow="egress")
    assert not may(role_rules("r", "router", None, [("agent", "2")]), "put", b.launch, flow="egress")


def test_the_plan_writes_routers_that_reconnect_within_the_lease(tmp_path: Path) -> None:
    hosts = host_map(
        {**SWARM, "agents": [0]},
        {"name": "b", "address": "10.0.0.2", "agents": [1, 2]},
        lease_ms=1000,
    )
    summary = write_plan(hosts, tmp_path)
    assert summary["hosts"]["b"] == {"router": "tls/10.0.0.2:7447", "processes": ["agent-1", "agent-2"]}
    hub = json.loads((tmp_path / "a" / "router.json5").read_text())
    spoke = json.loads((tmp_path / "b" / "router.json5").read_text())
    assert hub["connect"]["endpoints"] == [] and spoke["connect"]["endpoints"] == ["tls/10.0.0.1:7447"]
    assert spoke["connect"]["timeout_ms"] == -1  # keeps trying: a partition heals by itself
    assert spoke["transport"]["link"]["tx"]["lease"] == 1000
    agent = json.loads((tmp_path / "b" / "agent-1.json5").read_text())
    assert agent["connect"]["endpoints"] == ["tls/10.0.0.2:7447"]  # its own host's router
    assert agent["transport"]["auth"]["usrpwd"]["user"] == "agent-1"
    assert not (tmp_path / "b" / "sim.json5").exists() and (tmp_path / "a" / "sim.json5").exists()
    assert (tmp_path / "b" / "agent-1.key").stat().st_mode & 0o077 == 0  # keys private to their owner
    subjects = {s["id"] for s in hub["access_control"]["subjects"]}
    assert subjects == {"router-a", "router-b", "sim", "agent-0", "agent-1", "agent-2"}


def test_denials_are_counted_per_identity_message_and_key_not_the_routers_evaluations() -> None:
    subject = "fdc3 on Interface(lo)+CertCommonName(agent-3)+Username(agent-3)+Transport(Tls)+fdc3"
    head = "\x1b[2m2026-12-16T14:23:57Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-1 ThreadId(09) access_control: "

    def verdict(outcome: str, what: str, key: str, flow: str = "ingress", who: str = subject) -> str:
        return f"{head}{who} is {outcome} to {what} ({flow}) on {key}\n"

    stop, act, token = "swarm/r/ctl/stop", "swarm/r/data/act/4", "swarm/r/ctl/alive/agent/9"
    log = (
        # a subscriber declared on STOP: the router evaluates every message type there once
        f"{head}ACL (ingress): caching permissions for `{stop}` ...\n"
        + verdict("authorized", "Declare/Undeclare Subscriber", stop)
        + verdict("unauthorized", "Put", stop)
        + verdict("unauthorized", "Put", stop, flow="egress")
        # real attempts: two forged actions, one STOP, a token refused from the cache
        + verdict("unauthorized", "Put", act) * 2
        + verdict("unauthorized", "Put", stop)
        + f"{head}ACL (ingress): caching permissions for `{token}` ...\n"
        + verdict("unauthorized", "Liveliness Token", token)
        + verdict("unauthorized", "Liveliness Token", token, who="Using cached result: fdc3")
        + verdict("unauthorized", "Liveliness Query", "swarm/r/x", flow="egress")
        + verdict("authorized", "Put", "swarm/r/data/act/3")
        + "READY zid=1\n"
    )
    assert count_denials(log) == {
        ("agent-3", "Put", act): 2,
        ("agent-3", "Put", stop): 1,
        ("agent-3", "Liveliness Token", token): 1,
    }


def test_swarm_deploy_denials_prints_the_counts_and_says_when_nothing_was_logged(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from swarm_runtime.cli import main

    log = tmp_path / "router.log"
    log.write_text(
        "x ThreadId(02) access_control: ab on Interface(lo)+CertCommonName(agent-1)+Username(agent-1)+ab "
        "is unauthorized to Put (ingress) on swarm/r/ctl/stop\n"
    )
    assert main(["deploy", "denials", str(log), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows == [{"identity": "agent-1", "message": "Put", "key": "swarm/r/ctl/stop", "count": 1}]
    log.write_text("READY zid=1\n")
    assert main(["deploy", "denials", str(log)]) == 0
    assert "RUST_LOG=" in capsys.readouterr().out


def test_the_deploy_examples_agree_with_each_other() -> None:
    """The example run config is one the example plan's access control lets through."""
    from swarm_runtime.config import load_yaml_config
    from swarm_runtime.deploy.plan import HostMap
    from swarm_runtime.run_config import RunConfig

    root = Path(__file__).resolve().parents[2] / "deploy"
    hosts = load_yaml_config(root / "hosts.example.yaml", HostMap)
    run = load_yaml_config(root / "run.example.yaml", RunConfig)
    assert (run.run_id, run.agents) == (hosts.run_id, hosts.agents)


def test_the_workers_example_is_a_host_map_that_workers_on_hosts_take() -> None:
    from swarm_runtime.config import load_yaml_config
    from swarm_runtime.deploy.plan import HostMap
    from swarm_runtime.nodes.host_launcher import placements_of

    root = Path(__file__).resolve().parents[2] / "deploy"
    hosts = load_yaml_config(root / "workers.example.yaml", HostMap)
    assert [p.workers for p in placements_of(hosts)] == [("a0",), ("b0", "b1")]
    assert hosts.run_id == "study-1" and hosts.agents == 0


def test_a_host_map_with_a_run_section_is_a_launch_file(tmp_path: Path) -> None:
    from swarm_runtime.deploy.plan import HostMap

    hosts = [{"name": "a", "address": "127.0.0.1", "sim": True, "agents": [0, 1]}]
    launch = HostMap.model_validate(
        {"run_id": "r", "agents": 2, "hosts": hosts, "run": {"model": "m.safetensors"}}
    )
    config = launch.run_config(tmp_path)
    assert config is not None
    assert (config.run_id, config.agents, config.task, config.mode.value) == ("r", 2, "flocking", "lockstep")
    assert config.model == str(tmp_path / "m.safetensors")  # relative to the file's folder
    assert HostMap.model_validate({"run_id": "r", "agents": 2, "hosts": hosts}).run_config() is None
    for run, said in [
        ({"model": "m", "run_id": "x"}, "takes its run_id and agents from it"),
        ({"model": "m", "agents": 3}, "takes its run_id and agents from it"),
        ({"model": "m", "steps": 0}, "greater than or equal to 1"),
        ({"steps": 5}, "model"),
    ]:
        with pytest.raises(ValueError, match=said):
            HostMap.model_validate({"run_id": "r", "agents": 2, "hosts": hosts, "run": run})


def test_the_launch_example_is_a_launch_file_of_the_shipped_model() -> None:
    from swarm_runtime.config import load_yaml_config
    from swarm_runtime.deploy.plan import HostMap

    root = Path(__file__).resolve().parents[2] / "deploy"
    config = load_yaml_config(root / "launch.example.yaml", HostMap).run_config(root)
    assert config is not None and Path(config.model).is_file() and (config.agents, config.steps) == (6, 500)
