"""Link impairment kinds, delays in steps, the freshest-within-max-age rule, the aged torch model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from swarm_runtime.comm.impairment import (
    REASONS,
    BatchLinkImpairment,
    BurstLoss,
    ImpairmentConfig,
    LinkImpairment,
    Outages,
    OutageWindow,
    ReceptionCurve,
    uniform,
    uniform_array,
)
from swarm_runtime.comm.links import NO_AGGREGATE, LinkAgeTracker, delay_steps, delay_steps_array
from swarm_runtime.model.support import SupportKind, aged_shift_coefficients, support_matrix

EVERYTHING = ImpairmentConfig(
    latency_ms=12,
    jitter_ms=9,
    drop=0.05,
    drop_per_metre=0.02,
    burst=BurstLoss(enter_bad=0.1, leave_bad=0.3, loss_bad=0.9, loss_good=0.02),
    reception=ReceptionCurve(half_range_m=3.0, width_m=0.4),
    outages=Outages(windows=[OutageWindow(robot=2, start_step=5, steps=4)], rate=0.03, mean_steps=6),
    seed=11,
)


def test_uniform_array_gives_the_scalar_numbers_bit_for_bit() -> None:
    keys = np.arange(50, dtype=np.uint64)
    got = uniform_array(7, keys, 3, 99)
    want = np.array([uniform(7, int(k), 3, 99) for k in keys])
    assert np.array_equal(got, want)
    assert uniform_array(-5, 1).item() == uniform(-5, 1)  # negative seeds wrap the same way


def test_batch_decisions_equal_the_per_message_ones_for_every_kind() -> None:
    rng = np.random.default_rng(0)
    seeds, n, steps = [11, 12, 13], 5, 60
    batch = BatchLinkImpairment(EVERYTHING, seeds, n)
    singles = [LinkImpairment(EVERYTHING.replace(seed=s)) for s in seeds]
    reasons_seen = set()
    for t in range(steps):
        distances = rng.uniform(0, 6, size=(len(seeds), n, n))
        decided = batch.decide(t, distances)
        for b, single in enumerate(singles):
            for i in range(n):
                for j in range(n):
                    one = single.decide(j, i, t, float(distances[b, i, j]))
                    assert one.dropped == decided.dropped[b, i, j]
                    assert one.delay_s == decided.delay_s[b, i, j]
                    code = decided.reason[b, i, j]
                    assert one.reason == (REASONS[code] if code >= 0 else None)
                    reasons_seen.add(one.reason)
    assert reasons_seen == {None, *REASONS}  # every kind of loss happened at least once


def test_batch_refuses_steps_out_of_order() -> None:
    batch = BatchLinkImpairment(EVERYTHING, [1], 3)
    batch.decide(0, np.zeros((1, 3, 3)))
    with pytest.raises(ValueError, match="in order"):
        batch.decide(2, np.zeros((1, 3, 3)))


def test_decisions_depend_on_the_receiver_and_the_jitter() -> None:
    link = LinkImpairment(ImpairmentConfig(latency_ms=10, jitter_ms=4, drop=0.5, seed=2))
    to_one = [link.decide(0, 1, t) for t in range(300)]
    to_two = [link.decide(0, 2, t) for t in range(300)]
    assert [d.dropped for d in to_one] != [d.dropped for d in to_two]
    assert [d.delay_s for d in to_one] != [d.delay_s for d in to_two]
    delays = np.array([d.delay_s for d in to_one])
    assert delays.min() >= 0.006 and delays.max() <= 0.014 and delays.std() > 0.001
    assert ImpairmentConfig(latency_ms=10).ideal is False
    steady = LinkImpairment(ImpairmentConfig(latency_ms=10, seed=2))
    assert {steady.decide(0, 1, t).delay_s for t in range(50)} == {0.010}


def test_bursty_loss_comes_in_bursts_at_the_stationary_rate() -> None:
    burst = BurstLoss(enter_bad=0.02, leave_bad=0.2)
    link = LinkImpairment(ImpairmentConfig(burst=burst, seed=4))
    lost = np.array([link.decide(0, 1, t).dropped for t in range(40_000)])
    stationary = burst.enter_bad / (burst.enter_bad + burst.leave_bad)
    assert abs(lost.mean() - stationary) < 0.02
    # P(lost | previous lost) = 1 − leave_bad for a pure burst channel, far above the mean rate
    after_loss = lost[1:][lost[:-1]].mean()
    assert abs(after_loss - (1 - burst.leave_bad)) < 0.03
    iid = LinkImpairment(ImpairmentConfig(drop=float(lost.mean()), seed=4))
    iid_lost = np.array([iid.decide(0, 1, t).dropped for t in range(40_000)])
    assert iid_lost[1:][iid_lost[:-1]].mean() < 0.15


def test_an_outage_cuts_every_link_of_the_robot_both_ways_and_only_in_its_window() -> None:
    link = LinkImpairment(
        ImpairmentConfig(outages=Outages(windows=[OutageWindow(robot=3, start_step=10, steps=5)]))
    )
    for t in range(20):
        off = 10 <= t < 15
        for other in (0, 1, 2):
            assert link.decide(3, other, t).dropped == off
            assert link.decide(other, 3, t).dropped == off
            assert link.decide(other, 3, t).reason == ("outage" if off else None)
        assert not link.decide(0, 1, t).dropped


def test_random_outages_last_their_mean_length() -> None:
    link = LinkImpairment(ImpairmentConfig(outages=Outages(rate=0.01, mean_steps=25), seed=9))
    off = np.array([link.radio_off(0, t) for t in range(60_000)])
    starts = np.flatnonzero(off[1:] & ~off[:-1])
    assert len(starts) > 10
    assert 18 < off.sum() / len(starts) < 32  # mean outage length ≈ mean_steps


def test_reception_curve_is_half_at_its_half_range() -> None:
    link = LinkImpairment(ImpairmentConfig(reception=ReceptionCurve(half_range_m=3.0, width_m=0.3)))
    rate = {d: np.mean([link.decide(0, 1, t, d).dropped for t in range(4000)]) for d in (1.0, 3.0, 5.0)}
    assert rate[1.0] < 0.01 and abs(rate[3.0] - 0.5) < 0.03 and rate[5.0] > 0.99


@pytest.mark.parametrize(
    ("delay_ms", "steps"), [(0, 0), (5, 0), (10, 0), (10.5, 1), (20, 1), (30, 2), (50, 4), (51, 5)]
)
def test_delay_rounds_to_whole_steps_with_one_period_on_time(delay_ms: float, steps: int) -> None:
    assert delay_steps(delay_ms / 1000, 0.01) == steps
    assert delay_steps_array(np.array([delay_ms / 1000]), 0.01)[0] == steps
    assert delay_steps_array(np.array([delay_ms / 1000]), 0.01).dtype == np.int64  # steps index arrays


def _tracker_ages(config: ImpairmentConfig, adjacency: np.ndarray, max_age: int) -> list[np.ndarray]:
    steps, n = adjacency.shape[0], adjacency.shape[1]
    tracker = LinkAgeTracker(config, [config.seed], n, max_age, 0.01)
    return [tracker.step(adjacency[t][None], np.ones((1, n, n))).ages[0] for t in range(steps)]


def test_a_fixed_delay_gives_every_link_that_age_once_the_history_allows() -> None:
    n, steps = 4, 8
    full = np.ones((steps, n, n)) - np.eye(n)
    ages = _tracker_ages(ImpairmentConfig(latency_ms=30), full, max_age=5)
    for t, a in enumerate(ages):
        off_diagonal = a[~np.eye(n, dtype=bool)]
        assert np.all(off_diagonal == (2 if t >= 2 else NO_AGGREGATE)), t
    # an age beyond max_age is never used: the neighbour is left out
    assert all(
        np.all(a == NO_AGGREGATE) for a in _tracker_ages(ImpairmentConfig(latency_ms=30), full, max_age=1)
    )


def test_a_lost_aggregate_is_replaced_by_the_previous_one_within_max_age() -> None:
    n, steps = 2, 6
    full = np.ones((steps, n, n)) - np.eye(n)
    outage = ImpairmentConfig(outages=Outages(windows=[OutageWindow(robot=1, start_step=2, steps=3)]))
    ages = [a[0, 1] for a in _tracker_ages(outage, full, max_age=2)]
    assert ages == [0, 0, 1, 2, NO_AGGREGATE, 0]


def test_a_neighbour_out_of_range_when_it_sent_is_not_heard() -> None:
    adjacency = np.zeros((4, 2, 2))
    adjacency[[0, 3]] = [[0, 1], [1, 0]]  # linked at steps 0 and 3 only
    ages = [a[0, 1] for a in _tracker_ages(ImpairmentConfig(latency_ms=30), adjacency, max_age=5)]
    # the step-1 and step-2 aggregates were sent out of range; step 0's, 2 steps late, serves step 3
    assert ages == [NO_AGGREGATE, NO_AGGREGATE, NO_AGGREGATE, 3]
    ages = [a[0, 1] for a in _tracker_ages(ImpairmentConfig(latency_ms=10), adjacency, max_age=5)]
    assert ages == [0, NO_AGGREGATE, NO_AGGREGATE, 0]


@pytest.mark.parametrize("kind", list(SupportKind))
def test_fresh_coefficients_rebuild_the_support(kind: SupportKind) -> None:
    rng = np.random.default_rng(3)
    adjacency = (rng.uniform(size=(2, 6, 6)) < 0.5).astype(float)
    adjacency = np.triu(adjacency, 1)
    adjacency = adjacency + np.swapaxes(adjacency, 1, 2)
    ages = np.where(adjacency > 0, 0, NO_AGGREGATE)
    degrees = np.broadcast_to(adjacency.sum(-1)[:, None, :], adjacency.shape)
    own, by_age = aged_shift_coefficients(kind, ages, degrees, max_age=2)
    rebuilt = by_age[0] + own[..., None] * np.eye(6)
    np.testing.assert_allclose(rebuilt, support_matrix(adjacency, kind), atol=1e-15)
    assert not by_age[1:].any()


def test_the_aged_torch_step_with_fresh_links_is_the_unit_delayed_step() -> None:
    from swarm_runtime.model.config import FilterForm
    from swarm_runtime.model.torch_ggnn import GGNNPolicy
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks import get_task

    weights = random_weights(get_task("flocking").default_architecture(), seed=1)
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    rng = np.random.default_rng(0)
    b, n = 2, 5
    plain = policy.initial_state(b, n, FilterForm.DELAYED)
    aged = policy.initial_aged_state(b, n, max_age=3)
    for _ in range(6):
        adjacency = (rng.uniform(size=(b, n, n)) < 0.6).astype(float) * (1 - np.eye(n))
        features = torch.from_numpy(rng.normal(size=(b, n, 10)))
        support = torch.from_numpy(support_matrix(adjacency, weights.config.support))
        want, plain = policy.step(plain, features, support, FilterForm.DELAYED)
        ages = np.where(adjacency > 0, 0, NO_AGGREGATE)
        own, by_age = aged_shift_coefficients(weights.config.support, ages, np.zeros_like(adjacency), 3)
        got, aged = policy.step_aged(aged, features, torch.from_numpy(own), torch.from_numpy(by_age))
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def test_outage_windows_may_not_repeat_a_robot_and_start() -> None:
    window = OutageWindow(robot=1, start_step=3, steps=2)
    with pytest.raises(ValueError, match="repeat a"):
        ImpairmentConfig(outages=Outages(windows=[window, OutageWindow(robot=1, start_step=3, steps=5)]))
    ImpairmentConfig(outages=Outages(windows=[window, OutageWindow(robot=1, start_step=4, steps=2)]))


def test_a_burst_chain_keeps_a_bounded_window_and_answers_older_steps_as_a_fresh_one() -> None:
    from swarm_runtime.comm.impairment import _Chain

    def chain() -> _Chain:
        return _Chain((7, 1, 2), tag=3, enter=0.2, leave=0.3)

    steps = 5 * _Chain.KEEP
    fresh = [chain().bad(s) for s in (0, 17, steps // 2)]
    long = chain()
    states = [long.bad(s) for s in range(steps)]
    assert len(long.states) <= 2 * _Chain.KEEP and long.base > 0  # memory stays bounded
    assert 0.2 < np.mean(states) < 0.8  # both states occur: the draws below are not trivial
    # a query older than the window it kept recomputes from step 0: the same answers as a fresh chain
    assert [long.bad(s) for s in (0, 17, steps // 2)] == fresh


# ---------------------------------------------------------------- a robot's sensing and actuation
@pytest.mark.parametrize(("delay_ms", "steps"), [(0.0, 0), (1.0, 1), (10.0, 1), (10.5, 2), (30.0, 3)])
def test_a_reading_or_command_waits_for_the_first_tick_after_its_delay(delay_ms: float, steps: int) -> None:
    from swarm_runtime.comm.links import tick_steps

    assert tick_steps(delay_ms / 1000.0, 0.01) == steps


def test_a_fixed_sensing_delay_makes_every_reading_that_old_from_step_zero_on() -> None:
    from swarm_runtime.comm.links import SensingLinks

    links = SensingLinks(ImpairmentConfig(latency_ms=20), agents=2, period_s=0.01)  # 2 steps
    used = [links.step(t).tolist() for t in range(5)]
    # step 0's reading is taken before the run; step 1's arrives at 3, step 2's at 4
    assert used == [[0, 0], [0, 0], [0, 0], [1, 1], [2, 2]]
    assert links.step(5).dtype == np.int64  # steps, not floats


def test_a_lost_reading_leaves_the_freshest_one_and_jitter_never_goes_back() -> None:
    from swarm_runtime.comm.links import SensingLinks

    lossy = SensingLinks(ImpairmentConfig(drop=1.0), agents=1, period_s=0.01)
    assert [lossy.step(t).tolist() for t in range(4)] == [[0]] * 4 and lossy.dropped == 3
    jittery = SensingLinks(ImpairmentConfig(latency_ms=20, jitter_ms=20, seed=1), agents=3, period_s=0.01)
    used = np.stack([jittery.step(t) for t in range(200)])
    assert (np.diff(used, axis=0) >= 0).all() and (used <= np.arange(200)[:, None]).all()
    assert len(np.unique(np.arange(200)[:, None] - used)) >= 3  # the ages vary


def test_an_actuator_applies_a_delayed_command_when_it_arrives_and_holds_it() -> None:
    from swarm_runtime.comm.links import Actuators

    robots = Actuators(ImpairmentConfig(latency_ms=20), 1, 1, 0.01, hold_steps=3)  # 2 steps late
    alive = np.ones(1, dtype=bool)
    applied = []
    for t in range(4):
        robots.deliver(0, t, np.array([float(t + 1)]), arrived=t)
        control, ages = robots.apply(t, alive)
        applied.append((control[0, 0], int(ages[0])))
    assert applied == [(0.0, -1), (0.0, -1), (1.0, 2), (2.0, 2)]


def test_the_hold_expires_at_hold_steps_and_without_a_hold_only_an_arrival_applies() -> None:
    from swarm_runtime.comm.links import Actuators

    alive = np.ones(1, dtype=bool)
    for hold, expected in ((2, [0, 1, 2, -1]), (None, [0, -1, -1, -1])):
        robots = Actuators(ImpairmentConfig(), 1, 1, 0.01, hold_steps=hold)
        robots.deliver(0, 0, np.array([5.0]), arrived=0)
        ages = [int(robots.apply(t, alive)[1][0]) for t in range(4)]
        assert ages == expected, hold


def test_a_late_command_counts_from_its_arrival_an_older_one_never_replaces_a_newer() -> None:
    from swarm_runtime.comm.links import Actuators

    robots = Actuators(ImpairmentConfig(), 1, 1, 0.01, hold_steps=5)
    alive = np.ones(1, dtype=bool)
    robots.deliver(0, 3, np.array([3.0]), arrived=3)
    assert robots.apply(3, alive)[0][0, 0] == 3.0
    robots.deliver(0, 1, np.array([1.0]), arrived=4)  # older, late: ignored
    control, ages = robots.apply(4, alive)
    assert control[0, 0] == 3.0 and ages[0] == 1
    robots.deliver(0, 4, np.array([4.0]), arrived=6)  # step 4's, in the simulator's hands at 6
    assert robots.apply(5, alive)[1][0] == 2  # still step 3's
    control, ages = robots.apply(6, alive)
    assert control[0, 0] == 4.0 and ages[0] == 2


def test_a_lost_command_is_never_applied_and_a_robot_without_agent_forgets_its_own() -> None:
    from swarm_runtime.comm.links import Actuators

    lossy = Actuators(ImpairmentConfig(drop=1.0), 1, 1, 0.01, hold_steps=5)
    lossy.deliver(0, 0, np.array([1.0]), arrived=0)
    assert lossy.apply(0, np.ones(1, dtype=bool))[1][0] == -1 and lossy.dropped == 1
    robots = Actuators(ImpairmentConfig(), 2, 1, 0.01, hold_steps=5)
    for i in range(2):
        robots.deliver(i, 0, np.array([1.0]), arrived=0)
    robots.apply(0, np.ones(2, dtype=bool))
    control, ages = robots.apply(1, np.array([True, False]))  # agent 1 is gone
    assert ages.tolist() == [1, -1] and control[1, 0] == 0.0
    assert robots.apply(2, np.ones(2, dtype=bool))[1].tolist() == [2, -1]  # and it did not come back held


def test_of_two_commands_arriving_together_the_newest_step_serves_and_a_copy_is_not_fresh() -> None:
    """Pinned after surviving mutants: the newest by step (not by value, not the first), each
    lost command counted, and a second copy of a step already applied is not a new arrival."""
    from swarm_runtime.comm.links import Actuators

    alive = np.ones(1, dtype=bool)
    robots = Actuators(ImpairmentConfig(), 1, 1, 0.01, hold_steps=None)
    robots.deliver(0, 0, np.array([9.0]), arrived=1)  # step 0's, late
    robots.deliver(0, 1, np.array([1.0]), arrived=1)  # step 1's, on time
    control, ages = robots.apply(1, alive)
    assert control[0, 0] == 1.0 and ages[0] == 0 and ages.dtype == np.int16
    robots.deliver(0, 1, np.array([1.0]), arrived=2)  # the same step's command again
    assert robots.apply(2, alive)[1][0] == -1  # no hold, nothing new: zero control
    lossy = Actuators(ImpairmentConfig(drop=1.0), 1, 1, 0.01, hold_steps=None)
    for t in range(3):
        lossy.deliver(0, t, np.array([1.0]), arrived=t)
    assert lossy.dropped == 3


def test_a_decision_without_a_distance_is_at_zero_metres_and_adds_no_delay_beyond_the_latency() -> None:
    """Pinned after surviving mutants: the default distance is 0 m (a link with per-metre loss
    then loses nothing), a lossy link without latency adds none, and a certain outage rate
    takes the radio off at once."""
    per_metre = LinkImpairment(ImpairmentConfig(drop_per_metre=1.0))
    assert not any(per_metre.decide(0, 1, t).dropped for t in range(50))  # 0 m: p = 0
    assert all(per_metre.decide(0, 1, t, distance=1.0).dropped for t in range(50))  # 1 m: p = 1
    lossy = LinkImpairment(ImpairmentConfig(drop=0.5))
    assert {lossy.decide(0, 1, t).delay_s for t in range(50)} == {0.0}
    slow = LinkImpairment(ImpairmentConfig(latency_ms=1.0, jitter_ms=5.0))
    delays = [slow.decide(0, 1, t).delay_s for t in range(200)]
    assert min(delays) == 0.0 and max(delays) > 0.001  # a jitter below −latency is clamped at 0
    always = LinkImpairment(ImpairmentConfig(outages=Outages(rate=1.0, mean_steps=1.0)))
    assert always.radio_off(0, 0) and always.decide(0, 1, 0).reason == "outage"


def test_two_copies_of_a_step_arriving_together_serve_once_and_a_robot_without_agent_hides_no_other() -> None:
    """Pinned after surviving mutants: copies are told apart by their step alone (never by
    comparing their commands), and the robots after one without an agent still get theirs."""
    from swarm_runtime.comm.links import Actuators

    robots = Actuators(ImpairmentConfig(), 1, 2, 0.01, hold_steps=None)
    for _ in range(2):  # a duplicate, in the same step
        robots.deliver(0, 2, np.array([1.0, 2.0]), arrived=2)
    control, ages = robots.apply(2, np.ones(1, dtype=bool))
    assert control[0].tolist() == [1.0, 2.0] and ages[0] == 0
    team = Actuators(ImpairmentConfig(), 3, 1, 0.01, hold_steps=None)
    for i in range(3):
        team.deliver(i, 0, np.array([float(i + 1)]), arrived=0)
    control, ages = team.apply(0, np.array([False, True, True]))
    assert control[:, 0].tolist() == [0.0, 2.0, 3.0] and ages.tolist() == [-1, 0, 0]


def test_an_aged_aggregate_carries_its_senders_degree_from_the_step_it_was_sent() -> None:
    """Pinned after surviving mutants: the degree beside each age is the sender's own (its row
    sum, here on a graph where rows and columns differ) at the step its aggregate was sent."""
    steps, n = 5, 3
    adjacency = np.zeros((steps, n, n))
    adjacency[:, 0, 1] = adjacency[:, 1, 0] = 1.0  # 0 and 1 hear each other at every step
    adjacency[::2, 1, 2] = 1.0  # at even steps 1 also hears 2: its degree is 2 there, else 1
    tracker = LinkAgeTracker(ImpairmentConfig(latency_ms=20), [0], n, 3, 0.01)  # one step late
    for t in range(steps):
        found = tracker.step(adjacency[t][None], np.ones((1, n, n)))
        assert found.ages.dtype == np.int64 and found.dropped.dtype == np.int64
        if t == 0:
            assert found.ages[0, 0, 1] == NO_AGGREGATE and found.degrees[0, 0, 1] == 0.0
            continue
        assert found.ages[0, 0, 1] == 1
        assert found.degrees[0, 0, 1] == (2.0 if (t - 1) % 2 == 0 else 1.0), t  # row 1 at t − 1
        assert found.degrees[0, 1, 0] == 1.0  # node 0's row: one link


def test_each_robot_reads_the_row_of_the_reading_it_uses() -> None:
    """Pinned after surviving mutants: the readings behind a delayed sensing link are the steps'
    own rows, and a reading still in use is kept."""
    from swarm_runtime.comm.links import SensingLinks

    links = SensingLinks(ImpairmentConfig(latency_ms=20), agents=2, period_s=0.01)  # 2 steps
    read = []
    for t in range(6):
        observations = np.array([[10.0 * t], [10.0 * t + 1]])  # robot i's row of step t: 10t + i
        read.append(links.read(observations, t)[:, 0].tolist())
    assert read == [[0, 1], [0, 1], [0, 1], [10, 11], [20, 21], [30, 31]]
    ideal = SensingLinks(ImpairmentConfig(), agents=2, period_s=0.01)
    now = np.array([[5.0], [6.0]])
    assert ideal.read(now, 0) is now and ideal.read(now, 1) is now


def test_a_max_age_of_zero_takes_fresh_aggregates_only_and_a_negative_one_is_refused() -> None:
    fresh = LinkAgeTracker(ImpairmentConfig(), [0], 2, 0, 0.01)
    linked = (np.ones((2, 2)) - np.eye(2))[None]
    assert fresh.step(linked, np.ones((1, 2, 2))).ages[0, 0, 1] == 0
    with pytest.raises(ValueError, match="max_age_steps must be ≥ 0, got -1"):
        LinkAgeTracker(ImpairmentConfig(), [0], 2, -1, 0.01)


def test_the_tracker_counts_each_lost_aggregate_of_a_link_in_range_by_its_reason() -> None:
    """Pinned after surviving mutants: only links of the graph count, each under its reason."""
    adjacency = np.zeros((1, 3, 3))
    adjacency[0, 0, 1] = adjacency[0, 1, 0] = 1.0  # robot 2 is out of everyone's range
    lossy = LinkAgeTracker(ImpairmentConfig(drop=1.0), [0], 3, 2, 0.01)
    dropped = lossy.step(adjacency, np.ones((1, 3, 3))).dropped[0]
    assert dropped.tolist() == [2 if reason == "random" else 0 for reason in REASONS]


def test_batch_decisions_of_a_lossy_link_add_no_delay_and_mark_delivered_messages_minus_one() -> None:
    """Pinned after surviving mutants: the batch form of the single-message rules above, and an
    outage window for a robot outside the team is ignored."""
    lossy = BatchLinkImpairment(ImpairmentConfig(drop=0.5), [0, 1], 3)
    decided = lossy.decide(0, np.ones((2, 3, 3)))
    assert (decided.delay_s == 0.0).all()
    assert decided.reason.dtype == np.int8 and (decided.reason[~decided.dropped] == -1).all()
    assert decided.dropped.any() and not decided.dropped.all()
    outside = ImpairmentConfig(outages=Outages(windows=[OutageWindow(robot=3, start_step=0, steps=5)]))
    assert not BatchLinkImpairment(outside, [0], 3).decide(0, np.ones((1, 3, 3))).dropped.any()
