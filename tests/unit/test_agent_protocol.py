"""The agent protocol core on a fake clock: waiting, deadlines, release, ages, normalization, checks."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from swarm_runtime.comm.impairment import ImpairmentConfig, Outages, OutageWindow
from swarm_runtime.comm.messages import (
    ActionMsg,
    AggregateMsg,
    ObservationMsg,
    array_to_bytes,
    decode,
    encode_fields,
)
from swarm_runtime.model.numpy_ggnn import DelayedAgent
from swarm_runtime.model.weights import ModelWeights, random_weights
from swarm_runtime.protocol.agent import AgentProtocol, Send
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.tasks.flocking import paper_architecture

T = 0.01
ME = 0


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def weights() -> ModelWeights:
    return random_weights(paper_architecture(), seed=3)


def make(
    weights: ModelWeights, mode: RunMode = RunMode.LOCKSTEP, episode: int = 0, **changes: object
) -> tuple[AgentProtocol, Clock]:
    fields: dict[str, object] = {
        "run_id": "unit",
        "task": "flocking",
        "agents": 4,
        "model": "unused.safetensors",
        "mode": mode,
        "steps": 50,
        "neighbour_timeout_s": 1.0,
        "realtime_slowdown": 10.0,  # period 100 ms, wait 50 ms
        **changes,
    }
    clock = Clock()
    config = RunConfig(**fields)  # type: ignore[arg-type]
    return AgentProtocol(config, ME, weights, T, 250, clock=clock, episode=episode), clock


def observation(
    step: int, neighbours: list[int], features: np.ndarray | None = None, episode: int = 0
) -> bytes:
    feats = np.linspace(-1, 1, 10) if features is None else features
    return encode_fields(
        ObservationMsg,
        episode=episode,
        step=step,
        features=feats.tolist(),
        neighbours=neighbours,
        distances=[1.0] * len(neighbours),
        sent_at=0.0,
    )


def aggregate(
    sender: int,
    step: int,
    packed: np.ndarray,
    slices: list[slice],
    degree: int = 3,
    episode: int = 0,
    sent_at: float = 0.0,
) -> bytes:
    return encode_fields(
        AggregateMsg,
        episode=episode,
        step=step,
        sender=sender,
        degree=degree,
        taps=[array_to_bytes(packed[sl]) for sl in slices],
        sent_at=sent_at,
    )


def actions(sends: list[Send]) -> list[ActionMsg]:
    return [decode(s.payload, ActionMsg) for s in sends if s.kind == "act"]


def peer_taps(core: AgentProtocol, sender: int) -> np.ndarray:
    # genuine taps lie within ±‖S‖∞^k (tanh outputs shifted k times); ±1 is within for every k
    return np.random.default_rng(sender).uniform(-1.0, 1.0, size=core.controller.packed_size)


def test_lockstep_waits_for_every_usable_aggregate_then_acts(weights: ModelWeights) -> None:
    core, clock = make(weights)
    sends = core.on_observation(observation(0, [1, 2]), clock.now)
    assert [s.kind for s in sends] == ["agg"]  # its own aggregate for step 0 goes out at once
    assert core.poll() == [] and core.awaited() == 2
    core.on_aggregate(
        "swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices), clock.now
    )
    assert core.poll() == [] and core.awaited() == 1
    core.on_aggregate(
        "swarm/unit/data/agg/2", aggregate(2, 0, peer_taps(core, 2), core.controller.signal_slices), clock.now
    )
    sends = core.poll()
    (act,) = actions(sends)
    assert act.step == 0 and act.heard == 2 and act.ages == [0, 0]
    # the aggregate for step 1 follows the action at once (off the next step's critical path)
    assert [s.kind for s in sends] == ["act", "agg"] and sends[1].step == 1


def test_the_deadline_ends_the_wait_and_the_missing_neighbour_is_left_out(weights: ModelWeights) -> None:
    for mode, wait in ((RunMode.LOCKSTEP, 1.0), (RunMode.REALTIME, 0.05)):
        core, clock = make(weights, mode)
        start = clock.now
        core.on_observation(observation(0, [1, 2]), start)
        core.on_aggregate(
            "swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices), start
        )
        assert core.poll() == []
        assert core.wake_at() == pytest.approx(start + wait)
        clock.now = start + wait * 0.99
        assert core.poll() == []  # not before its deadline
        clock.now = start + wait
        (act,) = actions(core.poll())
        assert act.heard == 1 and act.ages == [0, -1]
        assert core.counters.counts["aggregates_missed"] == 1


def test_the_agent_normalizes_by_the_neighbours_it_heard(weights: ModelWeights) -> None:
    drop_three = ImpairmentConfig(outages=Outages(windows=[OutageWindow(robot=3, start_step=0, steps=100)]))
    core, clock = make(weights, impairment=drop_three, max_age_steps=0)
    reference = DelayedAgent(weights)
    by_listed = DelayedAgent(weights)  # what normalizing by all 3 listed neighbours would give
    slices = core.controller.signal_slices
    gaps = []
    for t in range(4):
        features = np.random.default_rng(t).normal(size=10)
        core.on_observation(observation(t, [1, 2, 3], features), clock.now)
        for j in (1, 2, 3):  # agent 3's radio is off: its aggregates arrive but the link drops them
            core.on_aggregate(
                f"swarm/unit/data/agg/{j}", aggregate(j, t, peer_taps(core, j + 10 * t), slices), clock.now
            )
        (act,) = actions(core.poll())
        assert act.heard == 2 and act.expected == 3 and act.ages == [0, 0, -1]
        heard = np.stack([peer_taps(core, j + 10 * t) for j in (1, 2)])
        want = reference.step_packed(features, heard, np.array([3.0, 3.0]))
        np.testing.assert_array_equal(np.array(act.action), want)
        # a zero third row with m = 3 is "−1/3 per heard neighbour": normalizing by the listed ones
        listed = by_listed.step_packed(
            features, np.vstack([heard, np.zeros_like(heard[:1])]), np.full(3, 3.0)
        )
        gaps.append(np.abs(listed - want).max())
    assert max(gaps) > 1e-3
    assert core.counters.counts["aggregates_dropped_outage"] == 4


def test_an_unreleased_aggregate_is_not_heard(weights: ModelWeights) -> None:
    # realtime, period 100 ms, wait 50 ms; the emulated link holds each aggregate 6 ms of the
    # robots' time, 60 ms of wall time at slowdown 10
    core, clock = make(weights, RunMode.REALTIME, impairment=ImpairmentConfig(latency_ms=6))
    start = clock.now
    core.on_observation(observation(0, [1]), start)
    core.on_aggregate(
        "swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices), start
    )
    clock.now = start + 0.049
    assert core.poll() == []
    assert core.wake_at() == pytest.approx(start + 0.05)  # the deadline comes before the release
    clock.now = start + 0.05
    (act,) = actions(core.poll())
    assert act.heard == 0 and act.ages == [-1]  # arrived, but not yet released by the link
    # at the next step it has been released: it serves as an aggregate of age 1
    clock.now = start + 0.1
    core.on_observation(observation(1, [1]), clock.now)
    clock.now = start + 0.15
    (act,) = actions(core.poll())
    assert act.heard == 1 and act.ages == [1]


def test_realtime_acts_as_soon_as_a_release_completes_the_step(weights: ModelWeights) -> None:
    # 2 ms of the robots' time: 20 ms of wall time at slowdown 10
    core, clock = make(weights, RunMode.REALTIME, impairment=ImpairmentConfig(latency_ms=2))
    start = clock.now
    core.on_observation(observation(0, [1]), start)
    core.on_aggregate(
        "swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices), start
    )
    assert core.poll() == [] and core.wake_at() == pytest.approx(start + 0.02)
    clock.now = start + 0.02
    (act,) = actions(core.poll())
    assert act.heard == 1 and act.ages == [0]


def test_lockstep_delay_in_steps_and_the_freshest_within_max_age(weights: ModelWeights) -> None:
    core, clock = make(weights, impairment=ImpairmentConfig(latency_ms=30), max_age_steps=3)
    slices = core.controller.signal_slices
    ages = []
    for t in range(6):
        core.on_observation(observation(t, [1]), clock.now)
        # every aggregate arrives at once on the real network; the emulated link makes it 2 steps late
        core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, t, peer_taps(core, t), slices), clock.now)
        (act,) = actions(core.poll())  # nothing to wait for: it acts at once, deterministically
        ages.append(act.ages[0])
    assert ages == [-1, -1, 2, 2, 2, 2]
    short, clock = make(weights, impairment=ImpairmentConfig(latency_ms=30), max_age_steps=1)
    for t in range(4):
        short.on_observation(observation(t, [1]), clock.now)
        short.on_aggregate("swarm/unit/data/agg/1", aggregate(1, t, peer_taps(short, t), slices), clock.now)
        assert actions(short.poll())[0].ages == [-1]  # 2 steps old is older than max_age 1


def test_lockstep_waits_for_an_older_aggregate_the_link_has_released(weights: ModelWeights) -> None:
    core, clock = make(weights, impairment=ImpairmentConfig(latency_ms=20), max_age_steps=3)
    slices = core.controller.signal_slices
    core.on_observation(observation(0, [1]), clock.now)
    assert actions(core.poll())[0].ages == [-1]
    core.on_observation(observation(1, [1]), clock.now)
    assert core.poll() == [] and core.awaited() == 1  # (1, step 0) is due at step 1 and not here yet
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 0), slices), clock.now)
    assert actions(core.poll())[0].ages == [1]


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda raw: raw["taps"].__setitem__(0, raw["taps"][0][:-8]), "invalid_wrong_shape"),
        (lambda raw: raw["taps"].pop(), "invalid_wrong_shape"),
        (lambda raw: raw.__setitem__("sender", 2), "invalid_sender_mismatch"),
        (lambda raw: raw.__setitem__("sender", 9), "invalid_sender_mismatch"),
    ],
)
def test_malformed_aggregates_are_counted_and_never_used(weights: ModelWeights, mutate, reason: str) -> None:  # type: ignore[no-untyped-def]
    core, clock = make(weights)
    core.on_observation(observation(0, [1]), clock.now)
    raw = msgpack.unpackb(aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices))
    mutate(raw)
    core.on_aggregate("swarm/unit/data/agg/1", msgpack.packb(raw), clock.now)
    assert core.counters.counts[reason] == 1
    assert core.held == {}
    assert core.poll() == [] and core.awaited() == 1


def test_keys_are_checked_against_the_sender_every_time_and_forged_keys_do_not_grow_memory(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights)
    core.on_observation(observation(0, [1]), clock.now)
    genuine = aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices)
    # Agent 1's aggregate on agent 2's key, after agent 2's key has been seen (and remembered).
    core.on_aggregate(
        "swarm/unit/data/agg/2", aggregate(2, 0, peer_taps(core, 2), core.controller.signal_slices), clock.now
    )
    core.on_aggregate("swarm/unit/data/agg/2", genuine, clock.now)
    assert core.counters.counts["invalid_sender_mismatch"] == 1
    for zeros in range(1, 60):  # the same sender under ever new spellings of its key: none is its key
        core.on_aggregate("swarm/unit/data/agg/" + "0" * zeros + "1", genuine, clock.now)
    assert len(core._senders) <= 2 * core.config.agents
    assert core.counters.counts["invalid_sender_mismatch"] == 60
    core.on_aggregate("swarm/unit/data/agg/1", genuine, clock.now)  # on its one key
    assert actions(core.poll())[0].heard == 1  # the genuine aggregate serves


def test_non_finite_taps_are_rejected_when_chosen_and_an_older_one_serves(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=2)
    slices = core.controller.signal_slices
    core.on_observation(observation(0, [1]), clock.now)
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), slices), clock.now)
    assert actions(core.poll())[0].ages == [0]
    core.on_observation(observation(1, [1]), clock.now)
    bad = peer_taps(core, 1)
    bad[3] = np.nan
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 1, bad, slices), clock.now)
    clock.now += 1.0  # lockstep timeout: the NaN one is gone, nothing fresher will come
    (act,) = actions(core.poll())
    assert act.ages == [1] and np.all(np.isfinite(act.action))
    assert core.counters.counts["invalid_not_finite"] == 1


def test_stale_and_repeated_observations_are_ignored(weights: ModelWeights) -> None:
    core, clock = make(weights)
    for t in range(4):
        core.on_observation(observation(t, []), clock.now)
        assert actions(core.poll())[0].step == t
    assert core.on_observation(observation(3, []), clock.now) == []
    assert core.on_observation(observation(1, []), clock.now) == []
    assert core.counters.counts["observations_stale"] == 2
    assert core.on_observation(observation(4, [1, 1]), clock.now) == []
    assert core.counters.counts["invalid_invalid_neighbour"] == 1


def test_a_newer_observation_makes_a_waiting_agent_act_on_the_old_one_first(weights: ModelWeights) -> None:
    core, clock = make(weights)
    core.on_observation(observation(0, [1]), clock.now)
    assert core.poll() == []
    sends = core.on_observation(observation(1, [1]), clock.now)
    assert [a.step for a in actions(sends)] == [0]
    assert core.counters.counts["observations_overrun"] == 1
    assert core.pending is not None and core.pending.obs.step == 1


@pytest.mark.parametrize("comes", [True, False])
def test_a_restarted_peer_is_not_awaited_for_steps_before_it_came_back(
    weights: ModelWeights, comes: bool
) -> None:
    """Its fresh aggregate serves when it comes; its older ones, sent before it restarted, never
    serve, not even once the deadline has passed."""
    core, clock = make(weights, max_age_steps=3)
    slices = core.controller.signal_slices
    for t in range(2):
        core.on_observation(observation(t, [1]), clock.now)
        core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, t, peer_taps(core, t), slices), clock.now)
        core.poll()
    core.on_peer(1, live=False)
    core.on_peer(1, live=True)  # it restarted: it has sent nothing for steps ≤ 1
    core.on_observation(observation(2, [1]), clock.now)
    assert core.poll() == [] and core.awaited() == 1
    if comes:
        core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 2, peer_taps(core, 2), slices), clock.now)
        assert actions(core.poll())[0].ages == [0]
    else:
        clock.now += 1.0  # its step-2 aggregate never comes
        assert actions(core.poll())[0].ages == [-1]  # step 1's was sent before it restarted


def test_lockstep_takes_observations_one_step_after_the_other(weights: ModelWeights) -> None:
    core, clock = make(weights)  # 50 steps: the last is 49
    assert core.on_observation(observation(10**9, []), clock.now) == []
    assert core.counters.counts["invalid_beyond_horizon"] == 1
    assert core.on_observation(observation(50, []), clock.now) == []  # the boundary: one past the last
    assert core.counters.counts["invalid_beyond_horizon"] == 2
    assert core.on_observation(observation(5, []), clock.now) == []  # a skip ahead (a forgery, a stale sim)
    assert core.counters.counts["observations_unexpected_step"] == 1
    core.on_observation(observation(0, []), clock.now)  # the real observations are not made stale
    assert actions(core.poll())[0].step == 0
    core.on_observation(observation(1, []), clock.now)
    assert actions(core.poll())[0].step == 1
    core.on_observation(observation(49, []), clock.now)
    assert core.pending is None and core.counters.counts["observations_unexpected_step"] == 2


def test_a_resync_lets_an_agent_resume_later_once(weights: ModelWeights) -> None:
    core, clock = make(weights)
    core.on_observation(observation(0, []), clock.now)
    actions(core.poll())
    core.on_observation(observation(7, []), clock.now)  # it missed 1..6 (lost and back)
    assert core.pending is None
    # the sim's resync arrives after the observation it announces: the parked one is taken
    sends = core.resync(7)
    assert core.pending is not None and core.pending.obs.step == 7 and sends  # its aggregate for 7
    actions(core.poll())
    assert core.on_observation(observation(12, []), clock.now) == []  # one jump only: strict again
    assert core.pending is None


def test_a_restarted_agent_starts_where_the_sim_says() -> None:
    weights = random_weights(paper_architecture(), seed=3)
    config = RunConfig(run_id="unit", task="flocking", agents=4, model="x", mode=RunMode.LOCKSTEP, steps=50)
    core = AgentProtocol(config, ME, weights, T, 250, clock=Clock(), resume_step=20)
    assert core.on_observation(observation(19, []), 0.0) == [] and core.pending is None
    core.on_observation(observation(23, []), 0.0)  # at or after the announced step
    assert core.pending is not None and core.pending.obs.step == 23


def test_realtime_observations_may_skip_a_bounded_number_of_steps(weights: ModelWeights) -> None:
    from swarm_runtime.protocol.agent import REALTIME_MAX_SKIP

    core, clock = make(weights, RunMode.REALTIME, steps=500)
    core.on_observation(observation(REALTIME_MAX_SKIP, []), clock.now)  # 0 + the largest skip
    assert core.pending is not None
    core.poll()
    clock.now += 1.0
    core.poll()  # acts at its deadline
    assert core.last_step == REALTIME_MAX_SKIP
    core.on_observation(observation(2 * REALTIME_MAX_SKIP + 2, []), clock.now)  # one too far
    assert core.pending is None and core.counters.counts["observations_unexpected_step"] == 1


def test_two_different_aggregates_for_one_sender_and_step_are_both_left_out(weights: ModelWeights) -> None:
    core, clock = make(weights)
    slices = core.controller.signal_slices
    forged = np.full(core.controller.packed_size, 0.5)
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, forged, slices), clock.now)  # early forgery
    genuine = aggregate(1, 0, peer_taps(core, 1), slices)
    core.on_aggregate("swarm/unit/data/agg/1", genuine, clock.now)
    core.on_aggregate("swarm/unit/data/agg/1", genuine, clock.now)  # neither is trusted afterwards
    core.on_aggregate("swarm/unit/data/agg/2", aggregate(2, 0, peer_taps(core, 2), slices), clock.now)
    core.on_aggregate("swarm/unit/data/agg/2", aggregate(2, 0, peer_taps(core, 2), slices), clock.now)
    assert core.counters.counts["aggregates_conflicting"] == 3
    assert core.counters.counts["aggregates_duplicate"] == 1  # an identical repeat is no conflict
    core.on_observation(observation(0, [1, 2]), clock.now)
    (act,) = actions(core.poll())  # no waiting for 1: its step-0 aggregate is void
    assert act.ages == [-1, 0] and act.heard == 1


def test_an_aggregate_beyond_what_a_tanh_state_can_give_is_discarded(weights: ModelWeights) -> None:
    core, clock = make(weights)
    slices = core.controller.signal_slices
    huge = peer_taps(core, 1)
    huge[0] = 1e6  # tap 0 is a tanh output: |value| <= 1
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, huge, slices), clock.now)
    core.on_aggregate("swarm/unit/data/agg/2", aggregate(2, 0, peer_taps(core, 2), slices), clock.now)
    core.on_observation(observation(0, [1, 2]), clock.now)
    (act,) = actions(core.poll())
    assert act.ages == [-1, 0] and core.counters.counts["invalid_out_of_range"] == 1
    # within the bound (tap k may reach ‖S‖∞^k = 2^k for the random-walk Laplacian): kept
    core2, clock2 = make(weights)
    edge = np.zeros(core2.controller.packed_size)
    width = core2.controller.widths[0]
    edge[width : 2 * width] = 2.0  # tap 1 of the first signal at its bound
    core2.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, edge, slices), clock2.now)
    core2.on_observation(observation(0, [1]), clock2.now)
    assert actions(core2.poll())[0].ages == [0]


def test_actions_carry_the_token_of_the_episode(weights: ModelWeights) -> None:
    config = RunConfig(run_id="unit", task="flocking", agents=4, model="x", mode=RunMode.LOCKSTEP, steps=50)
    core = AgentProtocol(config, ME, weights, T, 250, clock=Clock(), token="ab" * 16)
    core.on_observation(observation(0, []), 0.0)
    assert actions(core.poll())[0].token == "ab" * 16


def test_a_live_neighbour_never_heard_is_not_waited_for_after_three_timeouts(weights: ModelWeights) -> None:
    from swarm_runtime.protocol.agent import SILENT_PEER_STEPS

    core, clock = make(weights)  # neighbour_timeout_s 1.0
    slices = core.controller.signal_slices
    for t in range(SILENT_PEER_STEPS):
        core.on_observation(observation(t, [1]), clock.now)
        assert core.poll() == []  # waits for agent 1
        clock.now += 1.01
        assert actions(core.poll())[0].ages == [-1]  # timed out
    assert core.silent_peers == {1} and core.counters.counts["peers_silent"] == 1
    core.on_observation(observation(SILENT_PEER_STEPS, [1]), clock.now)
    assert actions(core.poll())[0].ages == [-1]  # no wait at all now
    # heard again: waited for again
    core.on_aggregate(
        "swarm/unit/data/agg/1", aggregate(1, SILENT_PEER_STEPS + 1, peer_taps(core, 1), slices), clock.now
    )
    assert core.silent_peers == set()
    core.on_observation(observation(SILENT_PEER_STEPS + 1, [1]), clock.now)
    assert actions(core.poll())[0].ages == [0]
    core.on_observation(observation(SILENT_PEER_STEPS + 2, [1]), clock.now)
    assert core.poll() == []  # waits for it again


def test_the_probe_runs_a_shadow_on_the_same_inputs_and_never_steers(weights: ModelWeights) -> None:
    plain, clock = make(weights)
    probed, probe_clock = make(weights, probe=True)
    twin = DelayedAgent(weights)  # the shadow by hand: its own start, the same inputs
    twin.states = [s.copy() for s in probed.shadow.states]  # type: ignore[union-attr]
    assert max(np.abs(s).max() for s in twin.states) > 0.5  # another initial state than zero
    gaps = []
    for step in range(6):
        features = np.linspace(-1, 1, 10) * (1 + 0.1 * step)
        sent = []
        for core, c in ((plain, clock), (probed, probe_clock)):
            core.on_observation(observation(step, [1], features), c.now)
            core.on_aggregate(
                "swarm/unit/data/agg/1",
                aggregate(1, step, peer_taps(core, 1 + step), core.controller.signal_slices),
                c.now,
            )
            sent.append(actions(core.poll())[0])
        expected_action = twin.step_packed(features, peer_taps(probed, 1 + step)[None], np.array([3.0]))
        without, with_probe = sent
        assert without.probe_gap is None
        assert with_probe.action == without.action  # the probe only watches
        gap = max(
            float(np.abs(x - y).max()) for x, y in zip(probed.controller.states, twin.states, strict=True)
        )
        assert with_probe.probe_gap == gap
        assert not np.allclose(expected_action, with_probe.action)  # the shadow acted otherwise
        gaps.append(gap)
    assert gaps[-1] < gaps[0]  # these weights contract on these inputs


def test_the_probe_s_shadow_start_depends_on_the_run_seed_and_the_agent(weights: ModelWeights) -> None:
    a, _ = make(weights, probe=True, seed=1)
    b, _ = make(weights, probe=True, seed=1)
    c, _ = make(weights, probe=True, seed=2)
    assert a.shadow is not None and b.shadow is not None and c.shadow is not None
    assert all(np.array_equal(x, y) for x, y in zip(a.shadow.states, b.shadow.states, strict=True))
    assert not np.array_equal(a.shadow.states[0], c.shadow.states[0])
    assert make(weights)[0].shadow is None


# ---------------------------------------------------------------- addressed routing


def addressed_observation(step: int, neighbours: list[int], candidates: list[int] | None) -> bytes:
    return encode_fields(
        ObservationMsg,
        step=step,
        features=np.linspace(-1, 1, 10).tolist(),
        neighbours=neighbours,
        distances=[1.0] * len(neighbours),
        sent_at=0.0,
        candidates=candidates,
    )


def test_addressed_aggregates_go_to_the_neighbours_then_to_the_candidates(weights: ModelWeights) -> None:
    core, clock = make(weights, aggregate_routing="addressed")
    (first,) = core.on_observation(addressed_observation(0, [1], [1, 3]), clock.now)
    # sent with the observation of its own step: the neighbours it names are exactly its receivers
    assert first.kind == "agg" and first.step == 0 and first.to == (1,)
    core.on_aggregate(
        "swarm/unit/data/agg/1/0",
        aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices),
        clock.now,
    )
    act, following = core.poll()
    assert decode(act.payload, ActionMsg).heard == 1
    # sent after acting, before the next observation: to every agent that can be a neighbour then
    assert following.kind == "agg" and following.step == 1 and following.to == (1, 3)


def test_broadcast_aggregates_name_no_receivers(weights: ModelWeights) -> None:
    core, clock = make(weights, aggregate_routing="broadcast")
    (first,) = core.on_observation(observation(0, [1]), clock.now)
    assert first.to is None


@pytest.mark.parametrize(
    ("routing", "key", "heard"),
    [
        ("addressed", "swarm/unit/data/agg/1/0", True),
        ("addressed", "swarm/unit/data/agg/1/2", False),  # addressed to another agent
        ("addressed", "swarm/unit/data/agg/1", False),  # the other routing's key
        ("broadcast", "swarm/unit/data/agg/1", True),
        ("broadcast", "swarm/unit/data/agg/1/0", False),
    ],
)
def test_an_aggregate_counts_only_on_its_routings_key_for_this_agent(
    weights: ModelWeights, routing: str, key: str, heard: bool
) -> None:
    core, clock = make(weights, aggregate_routing=routing)
    obs = addressed_observation(0, [1], [1]) if routing == "addressed" else observation(0, [1])
    core.on_observation(obs, clock.now)
    core.on_aggregate(key, aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices), clock.now)
    assert core.counters.counts["aggregates_received"] == int(heard)
    assert core.counters.counts["invalid_sender_mismatch"] == int(not heard)


@pytest.mark.parametrize(
    ("routing", "candidates", "reason"),
    [
        ("addressed", None, "invalid_candidates"),
        ("addressed", [1, 1], "invalid_candidates"),
        ("addressed", [ME], "invalid_candidates"),
        ("addressed", [4], "invalid_candidates"),  # the team is 0..3
        ("broadcast", [1], "invalid_candidates"),
        ("addressed", [], None),  # nobody in reach: valid
        ("addressed", [3, 1], None),
    ],
)
def test_the_candidates_of_an_observation_are_checked(
    weights: ModelWeights, routing: str, candidates: list[int] | None, reason: str | None
) -> None:
    core, clock = make(weights, aggregate_routing=routing)
    core.on_observation(addressed_observation(0, [1], candidates), clock.now)
    if reason is None:
        assert core.counters.counts["observations_received"] == 1
    else:
        assert core.counters.counts["observations_received"] == 0 and core.counters.counts[reason] == 1


def test_auto_routing_addresses_only_large_teams() -> None:
    from swarm_runtime.run_config import ADDRESSED_FROM_AGENTS

    base = {"run_id": "u", "task": "flocking", "model": "m", "mode": RunMode.LOCKSTEP}
    assert not RunConfig(**base, agents=ADDRESSED_FROM_AGENTS).addressed  # type: ignore[arg-type]
    assert RunConfig(**base, agents=ADDRESSED_FROM_AGENTS + 1).addressed  # type: ignore[arg-type]
    big = RunConfig(**base, agents=ADDRESSED_FROM_AGENTS + 1, aggregate_routing="broadcast")  # type: ignore[arg-type]
    assert not big.addressed
    small = RunConfig(**base, agents=2, aggregate_routing="addressed")  # type: ignore[arg-type]
    assert small.addressed


def test_the_latency_sample_is_bounded_and_uniform(weights: ModelWeights) -> None:
    """The report's latencies are a reservoir: at most LATENCY_SAMPLES, each latency used kept
    with the same chance (a sample biased toward the first or the last steps would misreport a
    run whose latency drifts)."""
    from swarm_runtime.protocol.agent import LATENCY_SAMPLES

    core, _ = make(weights)
    core._record_latencies([0.001 * k for k in range(LATENCY_SAMPLES)])
    assert core.latencies == pytest.approx([float(k) for k in range(LATENCY_SAMPLES)])  # seconds → ms
    population = 10 * LATENCY_SAMPLES
    for start in range(LATENCY_SAMPLES, population, 9):  # as an agent adds them: a step's worth at a time
        core._record_latencies([0.001 * k for k in range(start, min(start + 9, population))])
    kept = np.array(core.latencies)
    assert len(kept) == LATENCY_SAMPLES
    # Uniform over 0..population ms: each tenth of the range holds about a tenth of the sample.
    share = np.histogram(kept, bins=10, range=(0, population))[0] / LATENCY_SAMPLES
    assert np.all(np.abs(share - 0.1) < 0.03), share


def test_an_aggregate_too_far_ahead_is_refused_so_the_genuine_one_serves_its_step(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights)
    slices = core.controller.signal_slices
    key = "swarm/unit/data/agg/1"
    core.on_observation(observation(0, [1]), clock.now)
    core.on_aggregate(key, aggregate(1, 0, peer_taps(core, 1), slices), clock.now)
    assert actions(core.poll())[0].heard == 1  # acted on step 0
    forged = np.full(core.controller.packed_size, 0.5)
    core.on_aggregate(key, aggregate(1, 3, forged, slices), clock.now)  # 3 ahead: still held
    assert 3 in core.held
    core.on_aggregate(key, aggregate(1, 4, forged, slices), clock.now)  # 4 ahead: refused
    assert 4 not in core.held and core.counters.counts["aggregates_unexpected_step"] == 1
    for t in (1, 2, 3, 4):
        core.on_observation(observation(t, [1]), clock.now)
        core.on_aggregate(key, aggregate(1, t, peer_taps(core, 10 + t), slices), clock.now)
        (act,) = actions(core.poll())
        # step 3's early copy differs from the real one: both are left out and step 2's serves;
        # step 4's was never held, so the real one is used
        assert (act.heard, act.ages) == ((1, [1]) if t == 3 else (1, [0])), t
    assert core.counters.counts["aggregates_conflicting"] == 2  # both copies of step 3


def test_an_aggregate_older_than_max_age_is_not_held(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=1)
    slices = core.controller.signal_slices
    key = "swarm/unit/data/agg/1"
    core.on_observation(observation(0, [1]), clock.now)
    core.on_aggregate(key, aggregate(1, 0, peer_taps(core, 0), slices), clock.now)
    assert actions(core.poll())[0].ages == [0]
    for t in (1, 2):  # neighbour 1's aggregates of steps 1 and 2 miss their deadlines
        core.on_observation(observation(t, [1]), clock.now)
        clock.now += 1.0
        assert actions(core.poll())[0].ages == [1 if t == 1 else -1]  # step 0's is too old for step 2
    # step 3 may combine aggregates of steps 2 and 3: step 2's, late, is held; step 1's is too old
    core.on_aggregate(key, aggregate(1, 2, peer_taps(core, 2), slices), clock.now)
    core.on_aggregate(key, aggregate(1, 1, peer_taps(core, 1), slices), clock.now)
    assert 2 in core.held and 1 not in core.held
    counts = core.counters.counts
    assert (counts["aggregates_late"], counts["aggregates_too_old"]) == (2, 1)
    core.on_observation(observation(3, [1]), clock.now)
    clock.now += 1.0  # step 3's own never comes: at the deadline the late one of step 2 serves
    assert actions(core.poll())[0].ages == [1]


def test_observations_and_aggregates_of_another_episode_are_ignored(weights: ModelWeights) -> None:
    core, clock = make(weights, episode=2)
    slices = core.controller.signal_slices
    key = "swarm/unit/data/agg/1"
    assert core.on_observation(observation(0, [1], episode=1), clock.now) == []
    assert core.pending is None and core.counters.counts["observations_other_episode"] == 1
    assert [s.kind for s in core.on_observation(observation(0, [1], episode=2), clock.now)] == ["agg"]
    core.on_aggregate(key, aggregate(1, 0, peer_taps(core, 1), slices, episode=1), clock.now)
    assert core.held == {} and core.counters.counts["aggregates_other_episode"] == 1
    assert core.poll() == [] and core.awaited() == 1
    core.on_aggregate(key, aggregate(1, 0, peer_taps(core, 1), slices, episode=2), clock.now)
    (act,) = actions(core.poll())
    assert act.heard == 1 and act.episode == 2


def test_realtime_skips_an_observation_older_than_a_period_and_lockstep_does_not(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights, RunMode.REALTIME)  # period 100 ms
    assert core.on_observation(observation(0, []), clock.now - 0.101) == []
    assert core.pending is None and core.counters.counts["observations_expired"] == 1
    assert [s.kind for s in core.on_observation(observation(1, []), clock.now - 0.099)] == ["agg"]
    assert core.pending is not None and core.pending.obs.step == 1
    lockstep, clock = make(weights)
    assert [s.kind for s in lockstep.on_observation(observation(0, []), clock.now - 60.0)] == ["agg"]
    assert "observations_expired" not in lockstep.counters.counts


def test_an_aggregate_from_outside_the_team_is_invalid_even_on_its_own_key(weights: ModelWeights) -> None:
    core, clock = make(weights)  # a team of 4: agents 0-3
    core.on_observation(observation(0, [1]), clock.now)
    taps = peer_taps(core, 4)
    core.on_aggregate(
        "swarm/unit/data/agg/4", aggregate(4, 0, taps, core.controller.signal_slices), clock.now
    )
    assert core.counters.counts["invalid_unknown_sender"] == 1 and core.held == {}


@pytest.mark.parametrize("forged_first", [True, False], ids=["forged first", "genuine first"])
def test_an_out_of_range_aggregate_never_voids_a_genuine_one(
    weights: ModelWeights, forged_first: bool
) -> None:
    core, clock = make(weights)
    slices = core.controller.signal_slices
    core.on_observation(observation(0, [1]), clock.now)
    genuine = aggregate(1, 0, peer_taps(core, 1), slices)
    forged = aggregate(1, 0, np.full(core.controller.packed_size, 1e308), slices)
    for payload in (forged, genuine) if forged_first else (genuine, forged):
        core.on_aggregate("swarm/unit/data/agg/1", payload, clock.now)
    assert core.counters.counts["invalid_out_of_range"] == 1
    assert core.counters.counts["aggregates_conflicting"] == 0
    (act,) = actions(core.poll())
    assert act.heard == 1 and act.ages == [0]  # the genuine one served


def test_two_different_in_range_aggregates_for_one_sender_and_step_still_void_each_other(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights, neighbour_timeout_s=0.01)
    slices = core.controller.signal_slices
    core.on_observation(observation(0, [1]), clock.now)
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), slices), clock.now)
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1) / 2, slices), clock.now)
    assert core.counters.counts["aggregates_conflicting"] == 2
    clock.now += 0.02  # past the neighbour timeout: nothing usable came
    (act,) = actions(core.poll())
    assert act.heard == 0


def test_an_observation_of_another_run_or_episode_nonce_is_refused(weights: ModelWeights) -> None:
    core, clock = make(weights)
    core.nonce = "a" * 32
    core.on_observation(observation(0, []), clock.now)  # no nonce: another run's, or a forgery
    assert core.pending is None and core.counters.counts["observations_other_episode"] == 1
    fields = {"features": [0.0] * 10, "neighbours": [], "distances": [], "sent_at": 0.0}
    core.on_observation(encode_fields(ObservationMsg, step=0, nonce="b" * 32, **fields), clock.now)
    assert core.pending is None and core.counters.counts["observations_other_episode"] == 2
    core.on_observation(encode_fields(ObservationMsg, step=0, nonce="a" * 32, **fields), clock.now)
    assert core.pending is not None


@pytest.mark.parametrize("slowdown", [1.0, 4.0])
def test_an_emulated_delay_is_robot_time_so_the_slowdown_stretches_it(
    weights: ModelWeights, slowdown: float
) -> None:
    """2 ms of emulated latency is released after slowdown × 2 ms of wall time, not before (the
    wait, half of the slowdown × 10 ms period, stretches alike); the latency statistics are in the
    robots' time."""
    core, clock = make(
        weights, RunMode.REALTIME, impairment=ImpairmentConfig(latency_ms=2), realtime_slowdown=slowdown
    )
    start = clock.now
    core.on_observation(observation(0, [1]), start)
    packed = peer_taps(core, 1)
    core.on_aggregate(
        "swarm/unit/data/agg/1", aggregate(1, 0, packed, core.controller.signal_slices, sent_at=start), start
    )
    release = start + 0.002 * slowdown
    assert core.poll() == [] and core.wake_at() == pytest.approx(release)
    clock.now = release - 1e-6
    assert core.poll() == []
    clock.now = release
    (act,) = actions(core.poll())
    assert act.heard == 1 and act.ages == [0]
    assert core.latencies == [pytest.approx(2.0)]  # ms of the robots' time: sent and arrived at once


# ---------------------------------------------------------------- pinned by surviving mutants
def test_only_another_member_of_the_team_can_be_lost_or_back(weights: ModelWeights) -> None:
    core, _ = make(weights)  # agent 0 of 4
    for peer in (ME, 4, 5):  # itself, and ids past the team (4 is the boundary)
        core.on_peer(peer, live=False)
    assert core.dead == set()
    for peer in (1, 3):  # the first and the last other member
        core.on_peer(peer, live=False)
    assert core.dead == {1, 3}
    core.on_peer(3, live=True)
    assert core.dead == {1} and core.alive_since[3] == core.last_step + 1


@pytest.mark.parametrize(
    ("support", "agents"), [("random_walk_laplacian", 4), ("laplacian", 2), ("laplacian", 4)]
)
def test_a_tap_exactly_at_its_bound_is_plausible_and_one_beyond_is_not(
    weights: ModelWeights, support: str, agents: int
) -> None:
    from swarm_runtime.model.support import support_norm_bound
    from swarm_runtime.protocol.agent import TAP_BOUND_TOLERANCE

    config = weights.config.model_copy(update={"support": support, "certificate_max_degree": 24})
    model = ModelWeights(config=config, tensors=weights.tensors)
    core, _ = make(model, agents=agents)
    norm = support_norm_bound(support, agents - 1)  # the largest degree in the team
    taps = norm ** np.arange(config.taps, dtype=np.float64)
    expected = np.concatenate([np.repeat(taps, w) for w in core.controller.widths])
    np.testing.assert_array_equal(
        core._tap_bound, expected * (1.0 + TAP_BOUND_TOLERANCE) + TAP_BOUND_TOLERANCE
    )
    slices = core.controller.signal_slices
    at_bound = [core._tap_bound[s].reshape(-1) for s in slices]
    assert core._plausible(aggregate_msg(1, 0, at_bound))
    beyond = [np.nextafter(a, np.inf) for a in at_bound]
    assert not core._plausible(aggregate_msg(1, 0, beyond))


def aggregate_msg(sender: int, step: int, blocks: list[np.ndarray]) -> AggregateMsg:
    return AggregateMsg(
        step=step, sender=sender, taps=[array_to_bytes(b) for b in blocks], degree=1, sent_at=0.0
    )


def test_a_restart_one_step_in_may_still_jump_to_where_the_sim_is() -> None:
    weights = random_weights(paper_architecture(), seed=3)
    config = RunConfig(run_id="unit", task="flocking", agents=4, model="x", mode=RunMode.LOCKSTEP, steps=50)
    core = AgentProtocol(config, ME, weights, T, 250, clock=Clock(), resume_step=1)
    core.on_observation(observation(3, []), 0.0)  # past the announced step: taken
    assert core.pending is not None and core.pending.obs.step == 3


def test_a_resume_is_new_only_past_the_next_step_and_the_next_observation_counts(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights)
    core.on_observation(observation(0, []), clock.now)
    actions(core.poll())
    assert core.counters.counts["actions_sent"] == 1
    assert not core.resume_is_new(1) and core.resume_is_new(2)  # the next step is no resume
    core.resync(0)  # a resume at a step it already took: it goes on from the next one
    core.on_observation(observation(1, []), clock.now)
    assert core.pending is not None and core.pending.obs.step == 1


def test_the_last_step_sends_no_aggregate_for_a_step_after_it(weights: ModelWeights) -> None:
    core, clock = make(weights, steps=2)  # steps 0 and 1
    core.on_observation(observation(0, []), clock.now)
    assert [s.kind for s in core.poll()] == ["act", "agg"]  # its taps for step 1
    core.on_observation(observation(1, []), clock.now)
    assert [s.kind for s in core.poll()] == ["act"]


def test_every_neighbour_missed_is_counted_and_a_late_one_from_a_stranger_is_named(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights)
    core.on_observation(observation(0, [1, 2]), clock.now)
    clock.now += 1.0  # past the deadline: both missed
    assert actions(core.poll())[0].heard == 0
    assert core.counters.counts["aggregates_missed"] == 2
    slices = core.controller.signal_slices
    core.on_aggregate("swarm/unit/data/agg/3", aggregate(3, 0, peer_taps(core, 3), slices), clock.now)
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), slices), clock.now)
    assert core.counters.counts["aggregates_late"] == 2
    assert core.counters.counts["aggregates_late_not_neighbour"] == 1  # 3 was no neighbour at step 0


def test_an_emulated_drop_is_counted_once_with_its_reason(weights: ModelWeights) -> None:
    core, clock = make(weights, impairment=ImpairmentConfig(drop=1.0))
    core.on_observation(observation(0, [1]), clock.now)
    core.on_aggregate(
        "swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), core.controller.signal_slices), clock.now
    )
    core.poll()
    clock.now += 1.0
    core.poll()
    counts = core.counters.counts
    assert counts["aggregates_dropped_emulated"] == 1
    assert (
        sum(
            v
            for k, v in counts.items()
            if k.startswith("aggregates_dropped_") and k != "aggregates_dropped_emulated"
        )
        == 1
    )


def test_a_lockstep_latency_is_the_wall_time_from_send_to_arrival(weights: ModelWeights) -> None:
    core, clock = make(weights)  # realtime_slowdown 10 does not stretch lockstep's clock
    core.on_observation(observation(0, [1]), clock.now)
    packed = peer_taps(core, 1)
    core.on_aggregate(
        "swarm/unit/data/agg/1",
        aggregate(1, 0, packed, core.controller.signal_slices, sent_at=clock.now - 0.004),
        clock.now,
    )
    actions(core.poll())
    assert core.latencies == [pytest.approx(4.0)]


def test_an_agent_id_outside_the_team_is_refused_at_once(weights: ModelWeights) -> None:
    config = RunConfig(run_id="unit", task="flocking", agents=4, model="x", mode=RunMode.LOCKSTEP, steps=50)
    for agent_id in (-1, 4):  # 4: the boundary, one past the last
        with pytest.raises(ValueError, match=rf"agent id {agent_id} outside 0..3"):
            AgentProtocol(config, agent_id, weights, T, 250, clock=Clock())
    assert AgentProtocol(config, 3, weights, T, 250, clock=Clock()).agent_id == 3


def test_a_dead_neighbour_listed_first_does_not_hide_the_live_ones(weights: ModelWeights) -> None:
    core, clock = make(weights)
    core.on_peer(1, live=False)
    core.on_observation(observation(0, [1, 2]), clock.now)
    assert core.poll() == [] and core.awaited() == 1  # only 2 is waited for
    core.on_aggregate(
        "swarm/unit/data/agg/2", aggregate(2, 0, peer_taps(core, 2), core.controller.signal_slices), clock.now
    )
    (act,) = actions(core.poll())
    assert act.heard == 1 and act.ages == [-1, 0]


def test_realtime_awaits_each_neighbour_whose_fresh_aggregate_has_not_come(weights: ModelWeights) -> None:
    core, clock = make(weights, RunMode.REALTIME)
    core.on_observation(observation(0, [1, 2, 3]), clock.now)
    assert core.poll() == [] and core.awaited() == 3


def test_no_aggregate_older_than_the_largest_age_serves(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=0)
    slices = core.controller.signal_slices
    core.on_observation(observation(0, [1]), clock.now)
    core.on_aggregate("swarm/unit/data/agg/1", aggregate(1, 0, peer_taps(core, 1), slices), clock.now)
    actions(core.poll())
    core.on_observation(observation(1, [1]), clock.now)
    clock.now += 1.0  # step 1's never comes; step 0's is one step old, past max_age 0
    assert actions(core.poll())[0].ages == [-1]


def test_a_peer_that_never_restarted_serves_from_step_zero_beside_one_that_did(weights: ModelWeights) -> None:
    core, clock = make(weights)
    core.on_peer(2, live=False)
    core.on_peer(2, live=True)  # restarted before step 0: alive since step 0
    slices = core.controller.signal_slices
    core.on_observation(observation(0, [1, 2]), clock.now)
    for j in (1, 2):
        core.on_aggregate(f"swarm/unit/data/agg/{j}", aggregate(j, 0, peer_taps(core, j), slices), clock.now)
    assert actions(core.poll())[0].ages == [0, 0]


def test_each_aggregate_used_is_counted_by_its_age_and_strangers_held_for_the_step_are_counted(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights)
    slices = core.controller.signal_slices
    core.on_observation(observation(0, [1, 2]), clock.now)
    for j in (1, 2, 3):  # 3 is no neighbour at step 0 (broadcast routing hears it anyway)
        core.on_aggregate(f"swarm/unit/data/agg/{j}", aggregate(j, 0, peer_taps(core, j), slices), clock.now)
    actions(core.poll())
    assert core.counters.counts["aggregate_age_0"] == 2
    assert core.counters.counts["aggregates_not_neighbour"] == 1


@pytest.mark.parametrize(
    ("routing", "fields", "counter"),
    [
        ("broadcast", {"features": [0.0] * 9}, "invalid_wrong_shape"),  # 9 features, not 10
        ("broadcast", {"distances": [1.0]}, "invalid_wrong_shape"),  # one distance for two neighbours
        ("broadcast", {"candidates": [1, 2]}, "invalid_candidates"),  # candidates under broadcast
        ("addressed", {}, "invalid_candidates"),  # none under addressed routing
        ("addressed", {"candidates": [1, 1]}, "invalid_candidates"),  # repeated
        ("broadcast", {"neighbours": [1, 4], "distances": [1.0, 1.0]}, "invalid_invalid_neighbour"),
    ],
)
def test_each_malformed_observation_is_counted_under_its_own_reason(
    weights: ModelWeights, routing: str, fields: dict[str, object], counter: str
) -> None:
    core, clock = make(weights, aggregate_routing=routing)
    message: dict[str, object] = {
        "episode": 0, "step": 0, "features": np.linspace(-1, 1, 10).tolist(), "neighbours": [1, 2],
        "distances": [1.0, 1.0], "sent_at": 0.0, **fields,
    }  # fmt: skip
    assert core.on_observation(encode_fields(ObservationMsg, **message), clock.now) == []
    assert core.pending is None
    assert core.counters.counts[counter] == 1 and core.counters.counts["invalid"] == 1


def test_each_malformed_aggregate_is_counted_under_its_own_reason(weights: ModelWeights) -> None:
    core, clock = make(weights)
    slices = core.controller.signal_slices
    good = peer_taps(core, 1)
    blobs = [array_to_bytes(good[sl]) for sl in slices]
    cases = [
        ("swarm/unit/data/agg/2", {"sender": 1}, "invalid_sender_mismatch"),
        ("swarm/unit/data/agg/4", {"sender": 4}, "invalid_unknown_sender"),  # a team of 4 has no 4
        ("swarm/unit/data/agg/1", {"taps": blobs[:-1]}, "invalid_wrong_shape"),  # one input short
        ("swarm/unit/data/agg/1", {"taps": [blobs[0][:-8], *blobs[1:]]}, "invalid_wrong_shape"),
    ]
    for key, changes, counter in cases:
        fields: dict[str, object] = {
            "step": 0,
            "sender": 1,
            "degree": 1,
            "taps": blobs,
            "sent_at": 0.0,
            **changes,
        }
        before = core.counters.counts[counter]
        core.on_aggregate(key, encode_fields(AggregateMsg, **fields), clock.now)
        assert core.counters.counts[counter] == before + 1, (key, changes)
    assert core.counters.counts["aggregates_received"] == 0
