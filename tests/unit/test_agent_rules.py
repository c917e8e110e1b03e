"""The agent core's rules that the mutation run showed no test pinned down (benchmarks/mutation.py):
what its aggregates carry, its boundaries, the forgetting of old steps, silent peers, realtime
re-choosing, and the degree-normalized support. Helpers come from test_agent_protocol."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.comm.links import NO_AGGREGATE
from swarm_runtime.comm.messages import AggregateMsg, ObservationMsg, decode, encode_fields
from swarm_runtime.model.numpy_ggnn import DelayedAgent
from swarm_runtime.model.support import SupportKind, support_norm_bound
from swarm_runtime.model.weights import ModelWeights, random_weights
from swarm_runtime.protocol.agent import (
    LATENCY_SAMPLES,
    SILENT_PEER_STEPS,
    TAP_BOUND_TOLERANCE,
    UNEXPECTED_STEPS_AHEAD,
    AgentProtocol,
)
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.tasks.flocking import paper_architecture
from tests.unit.test_agent_protocol import ME, Clock, T, actions, aggregate, make, observation, peer_taps


@pytest.fixture(scope="module")
def weights() -> ModelWeights:
    return random_weights(paper_architecture(), seed=3)


@pytest.fixture(scope="module")
def normalized() -> ModelWeights:
    """A GGNN on the normalized Laplacian: the one support whose shift needs the senders' degrees."""
    config = paper_architecture().model_copy(
        update={"support": SupportKind.NORMALIZED_LAPLACIAN, "certificate_max_degree": 24}
    )
    return random_weights(config, seed=4)


def deliver(
    core: AgentProtocol,
    clock: Clock,
    sender: int,
    step: int,
    taps: np.ndarray | None = None,
    degree: int = 3,
    sent_at: float = 0.0,
) -> None:
    packed = peer_taps(core, sender) if taps is None else taps
    payload = aggregate(sender, step, packed, core.controller.signal_slices, degree=degree, sent_at=sent_at)
    core.on_aggregate(f"swarm/unit/data/agg/{sender}", payload, clock.now)


def timed_out_step(core: AgentProtocol, clock: Clock, step: int, neighbours: list[int]) -> list[int]:
    """A lockstep step whose aggregates never come: past the deadline, the ages it acted with."""
    core.on_observation(observation(step, neighbours), clock.now)
    assert core.poll() == []
    clock.now += 1.01
    return actions(core.poll())[0].ages


# ---------------------------------------------------------------- what an aggregate carries


def test_an_aggregate_carries_the_episode_step_sender_degree_state_and_send_time(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights, episode=3)
    clock.now = 1234.5
    (first,) = core.on_observation(observation(0, [1, 2], episode=3), clock.now)
    msg = decode(first.payload, AggregateMsg)
    assert (msg.episode, msg.step, msg.sender, msg.degree, msg.sent_at) == (3, 0, ME, 2, 1234.5)
    assert first.kind == "agg" and first.step == 0 and first.to is None
    for j in (1, 2):
        deliver(core, clock, j, 0)
    clock.now = 1240.0
    act, following = core.poll()
    assert act.kind == "act" and act.step == 0
    # the aggregate for step 1: this agent's state after step 0 (not zero any more), sent now
    msg = decode(following.payload, AggregateMsg)
    assert (msg.episode, msg.step, msg.sender, msg.degree, msg.sent_at) == (3, 1, ME, 2, 1240.0)
    sent = np.frombuffer(b"".join(msg.taps), dtype="<f8")
    np.testing.assert_array_equal(sent, core.controller.outgoing_packed())
    assert np.abs(sent).max() > 0
    # the observation of step 1 finds its aggregate sent already: not sent twice
    assert core.on_observation(observation(1, [1, 2, 3], episode=3), clock.now) == []


def test_actions_carry_no_token_unless_given_one(weights: ModelWeights) -> None:
    core, clock = make(weights)
    core.on_observation(observation(0, []), clock.now)
    assert actions(core.poll())[0].token == ""


def test_the_senders_degrees_enter_a_degree_normalized_shift(normalized: ModelWeights) -> None:
    features = np.linspace(-1, 1, 10)
    taps = None
    acted = {}
    for degree in (3, 5):
        core, clock = make(normalized)
        taps = peer_taps(core, 1)
        core.on_observation(observation(0, [1], features), clock.now)
        deliver(core, clock, 1, 0, taps, degree=degree)
        acted[degree] = np.array(actions(core.poll())[0].action)
        by_hand = DelayedAgent(normalized).step_packed(features, taps[None], np.array([float(degree)]))
        np.testing.assert_allclose(acted[degree], by_hand, rtol=0, atol=1e-12)
    assert not np.allclose(acted[3], acted[5])


def test_the_probe_s_shadow_starts_in_the_unit_box_and_sees_the_degrees(normalized: ModelWeights) -> None:
    core, clock = make(normalized, probe=True, seed=7)
    assert core.shadow is not None
    start = np.concatenate(core.shadow.states)
    assert start.min() >= -1.0 and start.max() <= 1.0
    assert start.min() < -0.9 and start.max() > 0.9  # drawn over the whole box
    twin = DelayedAgent(normalized)
    twin.states = [s.copy() for s in core.shadow.states]
    features = np.linspace(-1, 1, 10)
    taps = peer_taps(core, 1)
    core.on_observation(observation(0, [1], features), clock.now)
    deliver(core, clock, 1, 0, taps, degree=5)
    actions(core.poll())
    twin.step_packed(features, taps[None], np.array([5.0]))
    for shadow_state, by_hand in zip(core.shadow.states, twin.states, strict=True):
        np.testing.assert_allclose(shadow_state, by_hand, rtol=0, atol=1e-12)


def test_the_warm_up_leaves_the_agent_as_it_started(normalized: ModelWeights) -> None:
    warm, clock = make(normalized)
    warm.warm_up()
    cold, cold_clock = make(normalized)
    sent = []
    for core, c in ((warm, clock), (cold, cold_clock)):
        core.on_observation(observation(0, [1]), c.now)
        deliver(core, c, 1, 0, degree=4)
        sent.append(actions(core.poll())[0].action)
    assert sent[0] == sent[1]


# ---------------------------------------------------------------- boundaries


def test_before_its_first_step_an_agent_holds_aggregates_up_to_the_steps_ahead_bound(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights)
    deliver(core, clock, 1, UNEXPECTED_STEPS_AHEAD - 1)  # last_step is −1: the furthest it takes
    deliver(core, clock, 1, UNEXPECTED_STEPS_AHEAD)
    assert list(core.held) == [UNEXPECTED_STEPS_AHEAD - 1]
    assert core.counters.counts["aggregates_unexpected_step"] == 1


def test_realtime_takes_an_observation_exactly_one_period_old(weights: ModelWeights) -> None:
    core, clock = make(weights, RunMode.REALTIME)
    clock.now = core.period  # arrived at 0.0: exactly one period ago
    assert [s.kind for s in core.on_observation(observation(0, []), 0.0)] == ["agg"]
    assert core.pending is not None and "observations_expired" not in core.counters.counts


def test_nothing_is_awaited_before_an_observation_or_after_acting(weights: ModelWeights) -> None:
    core, clock = make(weights)
    assert core.awaited() == 0 and core.wake_at() is None
    core.on_observation(observation(0, [1, 2]), clock.now)
    assert core.wake_at() == clock.now + 1.0  # the deadline, before any poll
    assert core.poll() == [] and core.awaited() == 2
    clock.now += 1.01
    actions(core.poll())
    assert core.awaited() == 0 and core.wake_at() is None
    core.on_observation(observation(1, [1]), clock.now)
    assert core.wake_at() == clock.now + 1.0  # a new step: the last step's open wait is gone


def test_an_observation_naming_this_agent_as_its_neighbour_is_refused(weights: ModelWeights) -> None:
    core, clock = make(weights)
    message = encode_fields(
        ObservationMsg,
        step=0,
        features=np.linspace(-1, 1, 10).tolist(),
        neighbours=[1, ME],
        distances=[1.0, 1.0],
        sent_at=0.0,
    )
    assert core.on_observation(message, clock.now) == []
    assert core.pending is None and core.counters.counts["invalid_invalid_neighbour"] == 1


def test_agent_zero_is_a_peer_that_can_be_lost_and_come_back() -> None:
    weights = random_weights(paper_architecture(), seed=3)
    config = RunConfig(run_id="unit", task="flocking", agents=4, model="x", mode=RunMode.LOCKSTEP, steps=50)
    core = AgentProtocol(config, 1, weights, T, 250, clock=Clock())
    core.on_peer(0, live=False)
    assert core.dead == {0}
    core.on_peer(0, live=True)
    assert core.dead == set() and core.alive_since == {0: 0}
    core.on_peer(1, live=False)  # itself: no peer
    assert core.dead == set()


def test_a_chosen_aggregate_exactly_at_its_bound_is_used(weights: ModelWeights) -> None:
    core, clock = make(weights)
    norm = support_norm_bound(weights.config.support, 3)
    per_tap = norm ** np.arange(weights.config.taps, dtype=np.float64)
    bound = np.concatenate([np.repeat(per_tap, w) for w in core.controller.widths])
    at_bound = bound * (1.0 + TAP_BOUND_TOLERANCE) + TAP_BOUND_TOLERANCE
    core.on_observation(observation(0, [1]), clock.now)
    deliver(core, clock, 1, 0, at_bound)
    (act,) = actions(core.poll())
    assert act.ages == [0] and core.counters.counts["invalid"] == 0


def test_a_step_without_strangers_counts_none(weights: ModelWeights) -> None:
    core, clock = make(weights)
    core.on_observation(observation(0, [1]), clock.now)
    deliver(core, clock, 1, 0)
    actions(core.poll())
    assert core.counters.counts["aggregates_not_neighbour"] == 0


def test_a_late_aggregate_from_a_neighbour_is_late_but_not_a_stranger_s(weights: ModelWeights) -> None:
    core, clock = make(weights)
    assert timed_out_step(core, clock, 0, [1]) == [NO_AGGREGATE]
    deliver(core, clock, 1, 0)
    assert core.counters.counts["aggregates_late"] == 1
    assert core.counters.counts["aggregates_late_not_neighbour"] == 0


# ---------------------------------------------------------------- choosing among old steps


def test_a_neighbour_that_was_out_of_range_at_a_step_serves_from_an_older_one(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=2)
    core.on_observation(observation(0, [2]), clock.now)
    deliver(core, clock, 2, 0)
    assert actions(core.poll())[0].ages == [0]
    core.on_observation(observation(1, [1]), clock.now)  # 2 out of range at step 1
    deliver(core, clock, 1, 1)
    assert actions(core.poll())[0].ages == [0]
    # step 2's never comes; step 1's was never heard (2 was no neighbour); step 0's serves
    assert timed_out_step(core, clock, 2, [2]) == [2]


def test_a_newcomer_is_not_looked_up_at_steps_it_was_no_neighbour(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=2)
    core.on_observation(observation(0, [1]), clock.now)
    deliver(core, clock, 1, 0)
    actions(core.poll())
    core.on_observation(observation(1, [1, 2]), clock.now)
    deliver(core, clock, 1, 1)
    clock.now += 1.01  # 2's never comes, and at step 0 it was out of range
    assert actions(core.poll())[0].ages == [0, NO_AGGREGATE]


def test_realtime_falls_back_to_an_older_aggregate_when_the_fresh_one_does_not_come(
    weights: ModelWeights,
) -> None:
    core, clock = make(weights, RunMode.REALTIME)
    core.on_observation(observation(0, [1]), clock.now)
    deliver(core, clock, 1, 0)
    assert actions(core.poll())[0].ages == [0]
    core.on_observation(observation(1, [1]), clock.now)
    assert core.poll() == [] and core.awaited() == 1
    clock.now += 0.051  # past the wait (half of the 100 ms period)
    assert actions(core.poll())[0].ages == [1]


def test_realtime_serves_a_released_older_aggregate_while_the_fresh_one_is_held(
    weights: ModelWeights,
) -> None:
    # 50 ms of latency at slowdown 10: every aggregate is held for 500 ms of wall time
    core, clock = make(weights, RunMode.REALTIME, impairment=ImpairmentConfig(latency_ms=50.0))
    core.on_observation(observation(0, [1]), clock.now)
    deliver(core, clock, 1, 0)
    clock.now += 0.051
    assert actions(core.poll())[0].ages == [NO_AGGREGATE]  # not released by the deadline
    clock.now += 0.5  # step 0's is released now
    core.on_observation(observation(1, [1]), clock.now)
    deliver(core, clock, 1, 1)  # held until 500 ms from now
    assert core.poll() == []  # the fresh one may still be released within the wait
    clock.now += 0.051
    assert actions(core.poll())[0].ages == [1]


def test_realtime_acts_on_the_waiting_step_when_the_next_observation_comes(weights: ModelWeights) -> None:
    # 50 ms of latency at slowdown 10: the step-0 aggregate is held for 500 ms of wall time
    core, clock = make(weights, RunMode.REALTIME, impairment=ImpairmentConfig(latency_ms=50.0))
    core.on_observation(observation(0, [1]), clock.now)
    deliver(core, clock, 1, 0)
    assert core.poll() == []
    clock.now += 0.02
    sends = core.on_observation(observation(1, [1]), clock.now)
    (act,) = actions(sends)
    assert act.step == 0 and act.ages == [NO_AGGREGATE]  # not yet released
    assert core.counters.counts["observations_overrun"] == 1


def test_realtime_rechooses_past_invalid_aggregates_at_any_age(weights: ModelWeights) -> None:
    core, clock = make(weights, RunMode.REALTIME, max_age_steps=2)
    nan = np.full(core.controller.packed_size, np.nan)
    core.on_observation(observation(0, [1]), clock.now)
    deliver(core, clock, 1, 0)
    assert actions(core.poll())[0].ages == [0]
    core.on_observation(observation(1, [1]), clock.now)
    deliver(core, clock, 1, 1, nan)  # the fresh one is not finite: step 0's serves
    assert actions(core.poll())[0].ages == [1]
    deliver(core, clock, 1, 1, nan)  # another bad one for step 1, which is now one step old
    core.on_observation(observation(2, [1]), clock.now)
    clock.now += 0.051
    assert actions(core.poll())[0].ages == [2]
    assert core.counters.counts["invalid_not_finite"] == 2 and core.held.get(1) == {}


# ---------------------------------------------------------------- forgetting old steps


def test_every_link_decision_is_drawn_once_however_long_its_step_is_looked_at(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=2, impairment=ImpairmentConfig(drop=1.0))
    steps = 5
    for t in range(steps):
        core.on_observation(observation(t, [1]), clock.now)
        assert actions(core.poll())[0].ages == [NO_AGGREGATE]  # every message lost: nothing awaited
    assert core.counters.counts["aggregates_dropped_emulated"] == steps  # one per (sender, step)


def test_a_link_s_loss_depends_on_its_length(weights: ModelWeights) -> None:
    core, clock = make(weights, impairment=ImpairmentConfig(drop_per_metre=1.0))
    core.on_observation(observation(0, [1]), clock.now)  # at 1 m: P(lost) = 1
    assert actions(core.poll())[0].ages == [NO_AGGREGATE]
    assert core.counters.counts["aggregates_dropped_emulated"] == 1


def test_acting_forgets_exactly_the_steps_no_later_step_can_use(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=2)
    for t in range(4):
        core.on_observation(observation(t, [1]), clock.now)
        deliver(core, clock, 1, t)
        actions(core.poll())
        oldest = t + 1 - 2  # the next step uses ages 0..2
        assert min(core.held) == max(0, oldest) and min(core.seen) == max(0, oldest), t


def test_a_conflict_is_remembered_while_its_step_can_still_serve(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=1)
    core.on_observation(observation(0, [1]), clock.now)
    deliver(core, clock, 1, 0, peer_taps(core, 1))
    deliver(core, clock, 1, 0, peer_taps(core, 2))  # two different ones: both void
    assert actions(core.poll())[0].ages == [NO_AGGREGATE]
    core.on_observation(observation(1, [1]), clock.now)
    deliver(core, clock, 1, 0, peer_taps(core, 3))  # a third for step 0, which step 1 may use
    assert core.counters.counts["aggregates_conflicting"] == 3 and core.held.get(0) == {}
    clock.now += 1.01
    assert actions(core.poll())[0].ages == [NO_AGGREGATE]


# ---------------------------------------------------------------- silent peers


def test_being_heard_resets_a_neighbour_s_count_of_misses(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=0)
    for t in range(SILENT_PEER_STEPS - 1):
        assert timed_out_step(core, clock, t, [1]) == [NO_AGGREGATE]
    t = SILENT_PEER_STEPS - 1
    core.on_observation(observation(t, [1]), clock.now)
    deliver(core, clock, 1, t)
    assert actions(core.poll())[0].ages == [0]
    for t in range(SILENT_PEER_STEPS, 2 * SILENT_PEER_STEPS - 1):  # misses again, one short of silent
        assert timed_out_step(core, clock, t, [1]) == [NO_AGGREGATE]
    assert core.silent_peers == set() and "peers_silent" not in core.counters.counts


def test_a_neighbour_heard_while_another_is_being_missed_is_fine(weights: ModelWeights) -> None:
    core, clock = make(weights)
    for t in range(3):
        core.on_observation(observation(t, [1, 2]), clock.now)
        deliver(core, clock, 1, t)
        clock.now += 1.01  # 2 never comes
        assert actions(core.poll())[0].ages[0] == 0
    assert core.silent_peers == {2}


def test_a_silent_neighbour_heard_again_starts_its_count_of_misses_afresh(weights: ModelWeights) -> None:
    core, clock = make(weights, max_age_steps=0)
    for t in range(SILENT_PEER_STEPS):
        timed_out_step(core, clock, t, [1])
    assert core.silent_peers == {1}
    t = SILENT_PEER_STEPS
    core.on_observation(observation(t, [1]), clock.now)
    deliver(core, clock, 1, t + 1)  # heard, for the next step: waited for again at this one
    assert core.poll() == []
    clock.now += 1.01
    assert actions(core.poll())[0].ages == [NO_AGGREGATE]  # one miss, not a fourth
    assert core.silent_peers == set() and core.counters.counts["peers_silent"] == 1


# ---------------------------------------------------------------- latencies


def test_the_latency_sample_keeps_milliseconds_and_is_the_same_for_the_same_agent(
    weights: ModelWeights,
) -> None:
    samples = []
    for _ in range(2):
        core, _ = make(weights)
        core._record_latencies([0.005] * (2 * LATENCY_SAMPLES))
        assert core.latencies == [5.0] * LATENCY_SAMPLES  # replacements in ms as well
        core._record_latencies([0.001 * k for k in range(LATENCY_SAMPLES)])
        samples.append(list(core.latencies))
    assert samples[0] == samples[1]  # the reservoir's draws are seeded by the agent's id


def test_the_latency_sample_is_algorithm_r_over_every_latency_seen(weights: ModelWeights) -> None:
    """Each latency after the first LATENCY_SAMPLES replaces a kept one with probability
    LATENCY_SAMPLES / (how many were seen, it included): Vitter's Algorithm R, drawn as the core
    draws (random.Random seeded by the agent's id)."""
    import random

    core, _ = make(weights)
    values = [0.001 * k for k in range(LATENCY_SAMPLES + 500)]
    core._record_latencies(values)
    rng, kept = random.Random(ME), [v * 1000.0 for v in values[:LATENCY_SAMPLES]]
    for seen, value in enumerate(values[LATENCY_SAMPLES:], start=LATENCY_SAMPLES + 1):
        j = int(rng.random() * seen)
        if j < LATENCY_SAMPLES:
            kept[j] = value * 1000.0
    assert core.latencies == kept
