"""An agent process's episodes without a network: RESET, weights check, certificate, END."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest

from swarm_runtime.comm.blobs import sha256
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import (
    EpisodeAckMsg,
    EpisodeEndMsg,
    ReportMsg,
    ResetMsg,
    StopMsg,
    decode,
    encode,
)
from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.model.weights import random_weights
from swarm_runtime.nodes.agent import AgentNode
from swarm_runtime.nodes.inbox import Delivery
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.stability.certificate import certify
from swarm_runtime.tasks.flocking import paper_architecture
from tests.unit.fake_session import RecordingSession


@pytest.fixture
def weights_file(tmp_path: Path) -> Path:
    path = tmp_path / "model.safetensors"
    random_weights(paper_architecture(), seed=1, gain=1.0).save(path)
    return path


def node_and_outbox(
    model: Path, clock: list[float] | None = None, **options: object
) -> tuple[AgentNode, dict[str, list[bytes]]]:
    """Agent 2 of run "ep", its control traffic kept in the outbox; on ``clock`` when given
    (``options``: more of AgentNode's)."""
    if clock is not None:
        options["clock"] = lambda: clock[0]
    node = AgentNode(RunKeys("ep", "w0"), 2, ZenohOptions(), local_model=model, **options)  # type: ignore[arg-type]
    outbox: dict[str, list[bytes]] = {"ack": [], "report": [], "act": []}
    node.outlets = {kind: outbox[kind].append for kind in outbox}
    return node, outbox


NONCE = "0f" * 16


def reset(
    model: Path,
    episode: int,
    agents: int = 4,
    step: int = 0,
    rejoining: tuple[int, ...] = (),
    receivers: list[list[int]] | None = None,
    nonce: str = NONCE,
    **changes: object,
) -> bytes:
    config = RunConfig(
        run_id="ep",
        task="flocking",
        agents=agents,
        model="pushed",
        mode=RunMode.LOCKSTEP,
        steps=50,
        **changes,
    )
    return encode(
        ResetMsg(
            episode=episode,
            config=config.model_dump(mode="json"),
            weights_version=1,
            weights_sha256=sha256(model.read_bytes()),
            nonce=nonce,
            step=step,
            rejoining=list(rejoining),
            receivers=receivers,
        )
    )


def deliver(node: AgentNode, kind: str, payload: bytes) -> None:
    node.handle(Delivery(EventKind(kind), f"swarm/ep/worker/w0/ctl/{kind}", payload, 0.0))


def test_a_reset_builds_a_fresh_core_and_acknowledges_with_the_certificate(weights_file: Path) -> None:
    node, outbox = node_and_outbox(weights_file)
    deliver(node, "reset", reset(weights_file, episode=0))
    assert node.core is not None and node.core.episode == 0 and node.episode == 0
    (ack,) = [decode(p, EpisodeAckMsg) for p in outbox["ack"]]
    cert = certify(node.core.weights)
    assert (ack.agent, ack.episode, ack.refused, ack.diss) == (2, 0, None, cert.diss)
    assert ack.diss_values == pytest.approx([layer.diss for layer in cert.layers])
    first = node.core
    # the sim repeats a RESET for an agent that rejoins: a no-op for one already in the episode
    deliver(node, "reset", reset(weights_file, episode=0))
    assert node.core is first and len(outbox["ack"]) == 1
    assert node.node_counters.counts["resets_repeated"] == 1


def test_the_next_episode_starts_from_zero_state_and_reports_the_last(weights_file: Path) -> None:
    node, outbox = node_and_outbox(weights_file)
    deliver(node, "reset", reset(weights_file, episode=0))
    assert node.core is not None
    node.core.controller.step_packed(np.ones(10), np.ones((0, node.core.controller.packed_size)), np.ones(0))
    assert np.abs(node.core.controller.outgoing_packed()).max() > 0
    deliver(node, "end", encode(EpisodeEndMsg(episode=0, nonce=NONCE)))
    assert node.core is None
    (report,) = [decode(p, ReportMsg) for p in outbox["report"]]
    assert (report.agent, report.episode) == (2, 0)
    deliver(node, "reset", reset(weights_file, episode=1))
    assert node.core is not None and node.core.episode == 1
    assert np.all(node.core.controller.outgoing_packed() == 0)  # GGNN state reset
    # an older episode's RESET (a stale or forged one) changes nothing
    deliver(node, "reset", reset(weights_file, episode=0))
    assert node.core.episode == 1 and node.node_counters.counts["resets_stale"] == 1
    # an END for another episode ends nothing
    deliver(node, "end", encode(EpisodeEndMsg(episode=0, nonce=NONCE)))
    assert node.core is not None


def test_an_agent_outside_a_smaller_team_sits_the_episode_out(weights_file: Path) -> None:
    node, outbox = node_and_outbox(weights_file)
    deliver(node, "reset", reset(weights_file, episode=0, agents=2))  # agents 0, 1: not agent 2
    assert node.core is None and node.episode == 0 and outbox["ack"] == []


def test_require_diss_refuses_an_uncertified_model_and_says_why(weights_file: Path) -> None:
    node, outbox = node_and_outbox(weights_file)
    assert not certify(node.local_weights).diss  # type: ignore[arg-type]
    deliver(node, "reset", reset(weights_file, episode=0, require_diss=True))
    assert node.core is None
    (ack,) = [decode(p, EpisodeAckMsg) for p in outbox["ack"]]
    assert ack.refused is not None and "not certified δISS" in ack.refused and not ack.diss


def test_a_reset_for_another_run_or_with_a_bad_config_is_invalid(weights_file: Path) -> None:
    node, outbox = node_and_outbox(weights_file)
    payload = reset(weights_file, episode=0)
    other = payload.replace(b"\xa2ep", b"\xa2xx")  # the run id inside the config
    deliver(node, "reset", other)
    raw = decode(payload, ResetMsg)
    broken = encode(msgspec.structs.replace(raw, config={**raw.config, "agents": 0}))
    deliver(node, "reset", broken)
    assert node.core is None and node.node_counters.counts["invalid"] == 2 and outbox["ack"] == []


def test_after_a_reset_only_the_episodes_nonce_stops_or_ends(weights_file: Path) -> None:
    from swarm_runtime.comm.messages import StopMsg

    node, _ = node_and_outbox(weights_file)
    assert node.valid_stop(encode(StopMsg(reason="before any episode")))  # nothing to protect yet
    deliver(node, "reset", reset(weights_file, episode=0))
    assert not node.valid_stop(encode(StopMsg(reason="forged")))
    assert not node.valid_stop(encode(StopMsg(reason="forged", nonce="1" * 32)))
    assert node.node_counters.counts["stops_refused"] == 0  # counted in the episode's counters
    assert node.counters.counts["stops_refused"] == 2
    assert node.valid_stop(encode(StopMsg(reason="the sim's", nonce=NONCE)))
    deliver(node, "end", encode(EpisodeEndMsg(episode=0, nonce="1" * 32)))
    assert node.core is not None and node.node_counters.counts["ends_refused"] == 1


def test_a_repeated_reset_resyncs_only_the_agents_it_names(weights_file: Path) -> None:
    from swarm_runtime.comm.messages import ObservationMsg, encode_fields

    node, _ = node_and_outbox(weights_file)
    sent: list[object] = []
    node.send = sent.extend
    deliver(node, "reset", reset(weights_file, episode=0))
    core = node.core
    assert core is not None
    obs = encode_fields(
        ObservationMsg, step=9, features=[0.0] * 10, neighbours=[], distances=[], sent_at=0.0, nonce=NONCE
    )
    core.on_observation(obs, 0.0)  # it missed 0..8
    assert core.pending is None
    deliver(node, "reset", reset(weights_file, episode=0, step=9, rejoining=(0, 1)))  # not agent 2
    assert core.pending is None and node.node_counters.counts["resets_repeated"] == 1
    deliver(node, "reset", reset(weights_file, episode=0, step=9, rejoining=(2,)))
    assert core.pending is not None and core.pending.obs.step == 9 and sent  # its aggregate went out
    assert node.node_counters.counts["resyncs"] == 1
    # the sim offers the resume every step until the agent acts: a repeat skips nothing
    deliver(node, "reset", reset(weights_file, episode=0, step=10, rejoining=(2,)))
    assert node.node_counters.counts["resyncs"] == 1 and node.node_counters.counts["resyncs_repeated"] == 1
    assert core.pending is not None and core.pending.obs.step == 9  # the step under way goes on
    # an offer while the last one is unused (no observation taken since) repeats it too
    deliver(node, "reset", reset(weights_file, episode=0, step=30, rejoining=(2,)))
    assert node.node_counters.counts["resyncs"] == 1 and node.node_counters.counts["resyncs_repeated"] == 2


def alive_sim(live: bool) -> Delivery:
    return Delivery(EventKind.SIM_ALIVE, "swarm/ep/worker/w0/ctl/alive/sim", b"", 0.0, live=live)


def test_a_sim_out_of_reach_for_less_than_the_grace_is_waited_for(weights_file: Path) -> None:
    clock = [1000.0]
    node, _ = node_and_outbox(weights_file, clock)
    node.sim_loss_grace_s = 3.0
    assert node.handle(alive_sim(True)) is None
    deliver(node, "reset", reset(weights_file, episode=0))  # in an episode: the short grace
    assert node.handle(alive_sim(False)) is None  # no STOP follows: out of reach, not ended
    assert node.sim_missing_since == 1000.0
    clock[0] += 3.0
    assert not node.sim_gone()  # at the grace: still waited for
    assert node.handle(alive_sim(True)) is None
    assert node.sim_missing_since is None and node.node_counters.counts["sim_reconnected"] == 1
    # gone again, and this time for longer than the grace
    node.handle(alive_sim(False))
    clock[0] += 3.01
    assert node.sim_gone()


def test_before_its_first_reset_an_agent_waits_its_ready_timeout_for_a_vanished_sim(
    weights_file: Path,
) -> None:
    clock = [1000.0]
    node, _ = node_and_outbox(weights_file, clock)
    node.sim_loss_grace_s, node.ready_timeout_s = 3.0, 60.0
    node.handle(alive_sim(True))
    node.handle(alive_sim(False))
    clock[0] += 3.01
    assert not node.sim_gone()  # the short grace is over, but no episode has begun
    clock[0] += 60.0 - 3.01
    assert not node.sim_gone()  # at the ready timeout: still waited for
    clock[0] += 0.01
    assert node.sim_gone()


def test_a_sim_that_ends_with_stop_ends_the_agent_at_once(weights_file: Path) -> None:
    node, _ = node_and_outbox(weights_file)
    node.handle(alive_sim(True))
    stop = encode(StopMsg(reason="done"))
    node.inbox.put(Delivery(EventKind.STOP, "swarm/ep/worker/w0/ctl/stop", stop, 0.0))
    assert node.handle(alive_sim(False)) == 0


def test_an_agent_that_sits_an_episode_out_stops_hearing_the_teams_aggregates(weights_file: Path) -> None:
    node, outbox = node_and_outbox(weights_file)  # agent 2
    session = RecordingSession()
    node.session = session  # type: ignore[assignment]
    node.hear_aggregates(False)  # as the agent starts: the team's broadcast aggregates
    assert session.live == [node.keys.aggregates]
    deliver(node, "reset", reset(weights_file, episode=0, agents=2))  # a team of 0 and 1
    assert session.live == [] and outbox["ack"] == []
    assert node.node_counters.counts["episodes_sat_out"] == 1
    deliver(node, "reset", reset(weights_file, episode=1, agents=4))  # it takes part again
    assert session.live == [node.keys.aggregates] and len(outbox["ack"]) == 1
    deliver(node, "reset", reset(weights_file, episode=2, agents=4))  # and stays subscribed once
    assert session.live == [node.keys.aggregates]
    # an addressed episode hears only what is addressed to it, and a broadcast one the team again
    deliver(node, "reset", reset(weights_file, episode=3, agents=4, aggregate_routing="addressed"))
    assert session.live == [node.keys.aggregates_to(2)]
    deliver(node, "reset", reset(weights_file, episode=4, agents=4))
    assert session.live == [node.keys.aggregates]


FIRST_RECEIVERS = [[1, 2], [0], [0, 3], [2]]
"""Per agent of a team of 4, whom its step-0 aggregates go to (agent 2: agents 0 and 3)."""


def test_an_addressed_reset_declares_the_first_receivers_publishers_before_the_ack(
    weights_file: Path,
) -> None:
    node, _outbox = node_and_outbox(weights_file)  # agent 2
    session = RecordingSession()
    node.session = session  # type: ignore[assignment]
    declared_at_ack: list[list[str]] = []
    node.outlets["ack"] = lambda payload: declared_at_ack.append(list(session.live))
    deliver(node, "reset", reset(weights_file, 0, receivers=FIRST_RECEIVERS, aggregate_routing="addressed"))
    first = [node.keys.aggregate_to(2, 0), node.keys.aggregate_to(2, 3)]
    (at_ack,) = declared_at_ack
    assert [key for key in at_ack if key in first] == first
    # the first observation's candidates are those: sending to them declares nothing new
    node.aggregate_publisher(3, lossless=True)
    assert len(session.live) == len(at_ack)
    # a later RESET (the next episode) declares only the receivers it adds
    deliver(
        node,
        "reset",
        reset(weights_file, 1, receivers=[[1], [0], [3, 1], [2]], aggregate_routing="addressed"),
    )
    assert set(session.live) - set(at_ack) == {node.keys.aggregate_to(2, 1)}


@pytest.mark.parametrize(
    ("receivers", "routing", "why"),
    [
        ([[1], [0], [0, 2], [2]], "addressed", "names itself"),
        ([[1], [0], [0, 4], [2]], "addressed", "outside the team"),
        ([[1], [0], [3, 3], [2]], "addressed", "repeated"),
        ([[1], [0], [0, 3]], "addressed", "one row short"),
        (FIRST_RECEIVERS, "broadcast", "under broadcast routing"),
    ],
)
def test_a_reset_with_malformed_first_receivers_is_invalid(
    weights_file: Path, receivers: list[list[int]], routing: str, why: str
) -> None:
    node, outbox = node_and_outbox(weights_file)  # agent 2
    node.session = RecordingSession()  # type: ignore[assignment]
    deliver(node, "reset", reset(weights_file, 0, receivers=receivers, aggregate_routing=routing))
    assert node.core is None and node.episode == -1 and outbox["ack"] == [], why
    assert node.node_counters.counts["invalid_receivers"] == 1, why
    # the same RESET with a valid table (or none) starts the episode
    valid = FIRST_RECEIVERS if routing == "addressed" else None
    deliver(node, "reset", reset(weights_file, 0, receivers=valid, aggregate_routing=routing))
    assert node.core is not None and len(outbox["ack"]) == 1, why


def test_a_reset_without_first_receivers_declares_publishers_on_first_use(weights_file: Path) -> None:
    node, outbox = node_and_outbox(weights_file)
    session = RecordingSession()
    node.session = session  # type: ignore[assignment]
    deliver(node, "reset", reset(weights_file, 0, aggregate_routing="addressed"))
    assert node.core is not None and len(outbox["ack"]) == 1
    assert session.live == [node.keys.aggregates_to(2)]  # its subscription, no publisher yet
