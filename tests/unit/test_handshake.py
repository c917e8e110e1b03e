"""The episode handshake against forgery, without a network: the sim's acks and reports, the
agent's RESETs, and both ends of a keyed run (comm/auth.py)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key, TeamKeys, open_broadcast
from swarm_runtime.comm.blobs import sha256
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import (
    ActionMsg,
    DecodeError,
    EpisodeAckMsg,
    ObservationMsg,
    ReportMsg,
    ResetMsg,
    StopMsg,
    decode,
    encode,
    encode_fields,
)
from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.model.weights import random_weights
from swarm_runtime.nodes.agent import AgentNode
from swarm_runtime.nodes.inbox import Delivery
from swarm_runtime.nodes.sim import SimCore
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.protocol.sim_episode import ForgedTraffic
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.tasks.flocking import paper_architecture
from tests.unit.test_agent_episodes import NONCE, deliver, node_and_outbox, reset
from tests.unit.test_sim_silent import scripted_core

RUN = "hs"
KEYS = RunKeys(RUN)


@pytest.fixture
def model(tmp_path: Path) -> Path:
    path = tmp_path / "m.safetensors"
    random_weights(paper_architecture(), seed=0).save(path)
    return path


def make_sim(tmp_path: Path, model: Path, key: Key | None = None) -> tuple[SimCore, list[bytes]]:
    config = RunConfig(
        run_id=RUN, task="flocking", agents=2, model=str(model), mode=RunMode.LOCKSTEP, ready_timeout_s=1.0
    )
    sim, _, published = scripted_core(config, key=key)
    return sim, published


def ack(agent: int, nonce: str, digest: str, token: str = "1" * 32, **changes: Any) -> bytes:
    fields: dict[str, Any] = {
        "episode": 0,
        "agent": agent,
        "weights_version": 0,
        "weights_sha256": digest,
        "diss": True,
        "diss_values": [0.5],
        "token": token,
        "nonce": nonce,
        **changes,
    }
    return encode(EpisodeAckMsg(**fields))


def deliver_ack(sim: SimCore, agent: int, payload: bytes) -> None:
    sim.handle(Delivery(EventKind.ACK, KEYS.ack(agent), payload, 0.0))


def sent_reset(sim: SimCore, published: list[bytes], digest: str) -> ResetMsg:
    assert sim.reset_agents(0, digest) is not None  # nobody acked in the scripted inbox
    return decode(published[-1], ResetMsg)


def test_an_ack_counts_only_after_the_reset_with_its_nonce_and_weights(tmp_path: Path, model: Path) -> None:
    sim, published = make_sim(tmp_path, model)
    digest = sha256(model.read_bytes())
    guessed = "2" * 32
    deliver_ack(sim, 0, ack(0, guessed, digest))  # before any RESET: a forgery laid in wait
    assert sim.episode.acks == {} and sim.counters.counts["acks_unexpected"] == 1
    nonce = sent_reset(sim, published, digest).nonce
    deliver_ack(sim, 0, ack(0, guessed, digest))  # the RESET is out, but this is not its nonce
    deliver_ack(sim, 0, ack(0, nonce, digest, episode=1))  # another episode
    deliver_ack(sim, 0, ack(0, nonce, "f" * 64))  # other weights than those served
    deliver_ack(sim, 0, ack(0, nonce, digest, weights_version=3))
    assert sim.episode.acks == {}
    assert sim.counters.counts["acks_unexpected"] == 3
    assert sim.counters.counts["invalid_wrong_weights"] == 2
    deliver_ack(sim, 0, ack(0, nonce, digest))
    assert set(sim.episode.acks) == {0} and sim.collector.tokens == {0: "1" * 32}
    deliver_ack(sim, 0, ack(0, nonce, digest))  # the same ack again: a duplicate, harmless
    assert sim.counters.counts["acks_duplicate"] == 1


def test_an_agent_whose_token_a_forger_flapped_before_its_ack_is_live_once_it_acks(
    tmp_path: Path, model: Path
) -> None:
    """A forger's token for agent 1 counted it ready before it ran, and the forger's undeclare
    (unconfirmed: no token was left) took it off the live set; its own token reaches the sim
    only after its ack. Left off, it would miss step 0's observation, which a clean run sends."""
    sim, published = make_sim(tmp_path, model)
    digest = sha256(model.read_bytes())

    def token(agent: int, live: bool) -> None:
        sim.handle(Delivery(EventKind.AGENT_ALIVE, KEYS.alive_agent(agent), b"", 0.0, live=live))

    token(0, True)
    token(1, True)  # the forger's
    token(1, False)  # the forger's undeclare, before agent 1 declared its own
    assert sim.alive == {0}
    nonce = sent_reset(sim, published, digest).nonce
    deliver_ack(sim, 1, ack(1, "2" * 32, digest))  # a guessed nonce proves nothing
    assert sim.alive == {0}
    deliver_ack(sim, 1, ack(1, nonce, digest))
    deliver_ack(sim, 0, ack(0, nonce, digest))
    assert sim.alive == {0, 1} and sim.ever_alive == {0, 1}
    token(0, False)  # a token that goes after the ack is still a loss
    assert sim.alive == {1}


def test_two_different_acks_of_one_agent_or_a_conflict_it_reports_end_the_run_as_forged(
    tmp_path: Path, model: Path
) -> None:
    sim, published = make_sim(tmp_path, model)
    digest = sha256(model.read_bytes())
    nonce = sent_reset(sim, published, digest).nonce
    deliver_ack(sim, 1, ack(1, nonce, digest))
    with pytest.raises(ForgedTraffic, match="two different acks from agent 1"):
        deliver_ack(sim, 1, ack(1, nonce, digest, token="3" * 32))  # an eavesdropper's race
    with pytest.raises(ForgedTraffic, match="agent 0 was sent two different RESETs"):
        deliver_ack(sim, 0, ack(0, nonce, digest, refused="two", conflict=True))
    assert sim.collector.tokens == {1: "1" * 32}  # the first stays; nothing else was taken
    # a restarted agent acknowledges once more, with a new token; a third is forgery again
    sim.episode.rejoined[1] = 5
    deliver_ack(sim, 1, ack(1, nonce, digest, token="4" * 32))
    assert sim.collector.tokens[1] == "4" * 32
    with pytest.raises(ForgedTraffic):
        deliver_ack(sim, 1, ack(1, nonce, digest, token="5" * 32))
    assert exit_codes.describe(exit_codes.FORGED).startswith("forged")


def report(agent: int, nonce: str, **changes: Any) -> bytes:
    fields: dict[str, Any] = {"agent": agent, "counters": {"x": 1}, "latency_ms": [1.0], "nonce": nonce}
    return encode(ReportMsg(**{**fields, **changes}))


def test_reports_count_once_per_agent_after_stop_with_the_nonce_and_two_void_each_other(
    tmp_path: Path, model: Path
) -> None:
    sim, published = make_sim(tmp_path, model)
    nonce = sent_reset(sim, published, sha256(model.read_bytes())).nonce

    def send(agent: int, payload: bytes) -> None:
        sim.handle(Delivery(EventKind.REPORT, KEYS.report(agent), payload, 0.0))

    send(0, report(0, nonce))  # before END or STOP: no agent reports yet
    assert sim.episode.reports == {} and sim.counters.counts["reports_unexpected"] == 1
    sim.send_stop("finished")
    send(0, report(0, "9" * 32))  # another episode's nonce
    assert sim.episode.reports == {} and sim.counters.counts["reports_unexpected"] == 2
    send(0, report(0, nonce))
    send(0, report(0, nonce))
    assert set(sim.episode.reports) == {0} and sim.counters.counts["reports_duplicate"] == 1
    send(1, report(1, nonce))
    send(1, report(1, nonce, counters={"x": 10**6}))  # a forger's, after the genuine one
    send(1, report(1, nonce))  # and neither comes back
    assert set(sim.episode.reports) == {0} and sim.episode.report_conflicts == {1}
    assert sim.counters.counts["reports_conflicting"] == 3


def test_reports_with_latencies_json_cannot_hold_are_invalid() -> None:
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"agent": 0, "counters": {}, "latency_ms": [1e308]}, ReportMsg)
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"agent": 0, "counters": {"x": 2**60}, "latency_ms": []}, ReportMsg)
    from swarm_runtime.files import strict_json

    assert json.loads(strict_json({"a": [float("inf"), 1.0, float("nan")]})) == {"a": [None, 1.0, None]}


# ---------------------------------------------------------------- the agent's RESETs
def test_resets_must_follow_one_another(model: Path) -> None:
    node, _ = node_and_outbox(model)
    deliver(node, "reset", reset(model, episode=2**40))  # would make every genuine one stale
    deliver(node, "reset", reset(model, episode=1))  # a process that starts gets episode 0 first
    assert node.core is None and node.episode == -1
    assert node.node_counters.counts["resets_out_of_sequence"] == 2
    deliver(node, "reset", reset(model, episode=0))
    assert node.core is not None and node.episode == 0
    deliver(node, "reset", reset(model, episode=2, nonce="a" * 32))  # one skipped
    assert node.episode == 0 and node.node_counters.counts["resets_out_of_sequence"] == 3


def test_a_restarted_process_joins_the_episode_the_sim_resumes_it_in(model: Path) -> None:
    node, outbox = node_and_outbox(model)
    deliver(node, "reset", reset(model, episode=4, step=30, rejoining=(1,)))  # not this agent
    assert node.episode == -1
    deliver(node, "reset", reset(model, episode=4, step=30, rejoining=(2,)))
    assert node.core is not None and node.episode == 4 and len(outbox["ack"]) == 1


def test_a_second_different_reset_for_the_episode_runs_neither_and_tells_both(model: Path) -> None:
    node, outbox = node_and_outbox(model)
    deliver(node, "reset", reset(model, episode=0))
    (first,) = [decode(p, EpisodeAckMsg) for p in outbox["ack"]]
    assert first.nonce == NONCE and not first.conflict
    other = "b" * 32
    deliver(node, "reset", reset(model, episode=0, nonce=other, seed=99))  # a forged configuration
    assert node.core is None and node.node_counters.counts["resets_conflicting"] == 1
    conflicts = [decode(p, EpisodeAckMsg) for p in outbox["ack"][1:]]
    assert {a.nonce for a in conflicts} == {NONCE, other} and all(a.conflict for a in conflicts)
    deliver(node, "reset", reset(model, episode=0, nonce=other))  # repeated: nothing new
    assert len(outbox["ack"]) == 3
    # either sim's STOP still ends the agent
    assert node.valid_stop(encode(StopMsg(reason="the sim's", nonce=other)))


def bf16_model_bytes() -> bytes:
    """A model file whose first tensor is declared bfloat16 (two bytes per value, as safetensors
    wants): a dtype NumPy cannot read."""
    from safetensors.numpy import save

    weights = random_weights(paper_architecture(), seed=0)
    blob = weights.to_bytes()
    header_length = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + header_length])
    name = next(k for k in header if k != "__metadata__")
    entry = header[name]
    count = 1
    for size in entry["shape"]:
        count *= size
    tensors = {k: v for k, v in weights.tensors.items() if k != name}
    plain = save({k: v.astype("<f4") for k, v in tensors.items()}, metadata=header["__metadata__"])
    plain_header = json.loads(plain[8 : 8 + int.from_bytes(plain[:8], "little")])
    end = max(v["data_offsets"][1] for k, v in plain_header.items() if k != "__metadata__")
    plain_header[name] = {"dtype": "BF16", "shape": entry["shape"], "data_offsets": [end, end + 2 * count]}
    encoded = json.dumps(plain_header).encode()
    data = plain[8 + int.from_bytes(plain[:8], "little") :] + b"\0" * (2 * count)
    return len(encoded).to_bytes(8, "little") + encoded + data


def test_weights_of_a_dtype_numpy_cannot_read_are_refused_with_the_reason(tmp_path: Path) -> None:
    from swarm_runtime.model.weights import ModelFileError, load_weights, weights_from_bytes

    forged = bf16_model_bytes()
    with pytest.raises(ModelFileError, match="is 'BF16'"):
        weights_from_bytes(forged, "served weights")
    path = tmp_path / "bf16.safetensors"
    path.write_bytes(forged)
    with pytest.raises(ModelFileError, match="is 'BF16'"):
        load_weights(path)


def test_an_agent_refuses_served_weights_it_cannot_read_and_says_why(model: Path) -> None:
    served: list[tuple[int, str]] = []

    def fetch(version: int, digest: str) -> bytes:
        served.append((version, digest))
        return bf16_model_bytes()

    node, outbox = node_and_outbox(model, fetch_weights=fetch)
    node.weights_cache.clear()  # the RESET names weights it must fetch
    deliver(node, "reset", reset(model, episode=0))
    (refusal,) = [decode(p, EpisodeAckMsg) for p in outbox["ack"]]
    assert node.core is None and refusal.refused is not None and "BF16" in refusal.refused
    assert served == [(1, sha256(model.read_bytes()))]  # the version and hash the RESET named


# ---------------------------------------------------------------- a keyed run
def keyed_node(model: Path, key: Key) -> tuple[AgentNode, dict[str, list[bytes]]]:
    node, outbox = node_and_outbox(model)
    node.key = key
    return node, outbox


def test_a_keyed_agent_takes_only_its_sims_tagged_messages_and_tags_its_own(model: Path) -> None:
    run_key = Key.generate()
    team = TeamKeys(run_key)
    node, outbox = keyed_node(model, team.agent(2))
    keys = node.keys
    plain = reset(model, episode=0)
    deliver(node, "reset", plain)  # untagged: anyone's
    deliver(node, "reset", TeamKeys(Key.generate()).broadcast(keys.reset, plain, 4))  # another run's key
    deliver(node, "reset", team.broadcast(keys.reset, plain, 2))  # tagged for agents 0 and 1 only
    deliver(node, "reset", team.broadcast(keys.end, plain, 4))  # tagged for another key
    assert node.core is None and node.node_counters.counts["invalid_unauthenticated"] == 4
    deliver(node, "reset", team.broadcast(keys.reset, plain, 4))
    assert node.core is not None
    (sealed_ack,) = outbox["ack"]
    ack = decode(team.agent(2).open(keys.ack(2), sealed_ack), EpisodeAckMsg)
    assert ack.nonce == NONCE
    with pytest.raises(DecodeError):
        decode(sealed_ack, EpisodeAckMsg)  # not readable as a plain message either
    stop = encode(StopMsg(reason="forged", nonce=NONCE))  # an eavesdropper knows the nonce
    assert not node.valid_stop(stop)
    assert not node.valid_stop(team.agent(2).seal(keys.stop, stop))  # unicast-tagged, wrong form
    assert node.valid_stop(team.broadcast(keys.stop, stop, 4))


def test_a_keyed_sim_takes_acks_actions_and_reports_only_with_their_agents_tags(
    tmp_path: Path, model: Path
) -> None:
    run_key = Key.generate()
    team = TeamKeys(run_key)
    sim, published = make_sim(tmp_path, model, key=run_key)
    digest = sha256(model.read_bytes())
    assert sim.reset_agents(0, digest) is not None
    nonce = decode(open_broadcast(team.agent(0), 0, KEYS.reset, published[-1]), ResetMsg).nonce
    genuine = ack(0, nonce, digest)
    deliver_ack(sim, 0, genuine)  # untagged: an eavesdropper's copy
    deliver_ack(sim, 0, team.agent(1).seal(KEYS.ack(0), genuine))  # agent 1's tag on agent 0's key
    deliver_ack(sim, 0, Key.generate().seal(KEYS.ack(0), genuine))
    assert sim.episode.acks == {} and sim.counters.counts["invalid_unauthenticated"] == 3
    deliver_ack(sim, 0, team.agent(0).seal(KEYS.ack(0), genuine))
    assert set(sim.episode.acks) == {0}
    # a forger's ack for agent 1 fails; the genuine one that follows is taken (no conflict)
    deliver_ack(sim, 1, ack(1, nonce, digest, token="6" * 32))
    deliver_ack(sim, 1, team.agent(1).seal(KEYS.ack(1), ack(1, nonce, digest)))
    assert sim.collector.tokens == {0: "1" * 32, 1: "1" * 32}
    # actions
    sim.collector.begin(0, {0: np.array([], dtype=np.int64)})
    fields = {"step": 0, "agent": 0, "action": [1.0, 1.0], "heard": 0, "expected": 0, "ages": []}
    action = encode_fields(ActionMsg, **fields, token="1" * 32)
    sim.collector.on_action(KEYS.action(0), action)
    sim.collector.on_action(KEYS.action(0), team.agent(1).seal(KEYS.action(0), action))
    assert sim.collector.actions == {}
    sim.collector.on_action(KEYS.action(0), team.agent(0).seal(KEYS.action(0), action))
    assert set(sim.collector.actions) == {0}


def test_a_keyed_sim_tags_observations_for_their_agent_and_broadcasts_for_each(
    tmp_path: Path, model: Path
) -> None:
    run_key = Key.generate()
    team = TeamKeys(run_key)
    sim, published = make_sim(tmp_path, model, key=run_key)
    assert sim.reset_agents(0, sha256(model.read_bytes())) is not None
    for agent in (0, 1):
        body = open_broadcast(team.agent(agent), agent, KEYS.reset, published[-1])
        assert decode(body, ResetMsg).nonce == sim.episode.nonce
    with pytest.raises(Exception, match="unauthenticated"):
        open_broadcast(team.agent(0), 1, KEYS.reset, published[-1])  # agent 1's tag, agent 0's key
    obs = encode_fields(
        ObservationMsg, step=0, features=[0.0] * 10, neighbours=[], distances=[], sent_at=0.0, nonce="c" * 32
    )
    sealed = team.agent(1).seal(KEYS.observation(1), obs)
    node, _ = keyed_node(model, team.agent(1))
    assert node.from_sim(KEYS.observation(1), sealed, broadcast=False) == obs
    with pytest.raises(Exception, match="unauthenticated"):
        node.from_sim(KEYS.observation(1), obs, broadcast=False)


# ---------------------------------------------------------------- keys and registrations
def test_an_agent_id_in_a_key_has_one_spelling() -> None:
    assert KEYS.agent_of_token(KEYS.alive_agent(3)) == 3
    assert KEYS.agent_of_token(KEYS.alive_agent(0)) == 0
    for forged in ("alive/agent/03", "alive/agent/+3", "alive/agent/٣", "alive/agent/3x", "alive/agent/"):
        assert KEYS.agent_of_token(f"{KEYS.prefix}/ctl/{forged}") is None, forged
    assert KEYS.agent_of_token("swarm/other/ctl/alive/agent/3") is None  # another run's token
    assert RunKeys.last_index("x/act/10") == 10 and RunKeys.last_index("x/act/010") is None
    assert RunKeys.aggregate_sender("x/agg/01") is None and RunKeys.aggregate_sender("x/agg/1") == 1


class _Reply:
    def __init__(self, payload: bytes) -> None:
        self.ok = type("Sample", (), {"payload": type("P", (), {"to_bytes": lambda self: payload})()})()


def test_two_workers_answering_under_one_id_are_refused_and_named() -> None:
    from swarm_runtime.comm.messages import WorkerInfoMsg
    from swarm_runtime.nodes.coordinator import Coordinator

    coordinator = Coordinator("reg", ZenohOptions(), progress=False)
    key_expr = coordinator.keys.info("w")
    own = coordinator.worker_key("w")
    asked: list[str] = []

    def info(host: str, pid: int, nonce: str | None = None) -> bytes:
        return encode(WorkerInfoMsg(worker="w", nonce=nonce or asked[-1], agents_max=4, host=host, pid=pid))

    def get(self: object, key: str, payload: bytes, timeout: float) -> list[_Reply]:
        asked.append(payload.decode())
        return [_Reply(make()) for make in replies]

    replies: list[Callable[[], bytes]] = []
    coordinator.session = type("S", (), {"get": get})()  # type: ignore[assignment]
    replies[:] = [lambda: info("a", 1)]  # untagged: not worker w's
    assert coordinator.worker_info("w") is None
    assert coordinator.counters.counts["invalid_unauthenticated"] == 1
    replies[:] = [lambda: own.seal(key_expr, info("a", 1))] * 2
    found = coordinator.worker_info("w")  # the same answer twice (two routes): one worker
    assert found is not None and found.pid == 1
    # each query carries a fresh nonce, and an answer counts only with the one it was asked with
    assert len(asked) == 2 and len(set(asked)) == 2 and all(len(n) == 32 for n in asked)
    recorded = own.seal(key_expr, info("a", 1, nonce=asked[-1]))
    replies[:] = [lambda: recorded]  # the worker's own tagged answer, replayed to the next query
    assert coordinator.worker_info("w") is None
    assert coordinator.counters.counts["worker_info_stale"] == 1
    replies[:] = [lambda: own.seal(key_expr, info("a", 1)), lambda: own.seal(key_expr, info("b", 2))]
    assert coordinator.worker_info("w") is None
    assert "host a pid 1; host b pid 2" in coordinator.refused_workers["w"]
    assert coordinator.counters.counts["workers_duplicate"] == 1
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert(
            {"worker": "w", "nonce": "n", "agents_max": 10**9, "host": "h", "pid": 1}, WorkerInfoMsg
        )
