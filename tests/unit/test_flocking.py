"""Flocking task: dynamics, expert sanity, hand-computed features, metrics."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.tasks.flocking import FlockingConfig, FlockingState, FlockingTask


@pytest.fixture
def task() -> FlockingTask:
    return FlockingTask(FlockingConfig())


def three_agents() -> FlockingState:
    return FlockingState(
        positions=np.array([[[0.0, 0.0], [0.5, 0.0], [0.0, 2.0]]]),
        velocities=np.array([[[1.0, 0.0], [-1.0, 0.5], [0.0, 0.0]]]),
        leader=np.array([2]),
        target=np.array([[3.0, 6.0]]),
    )


def test_double_integrator_with_per_axis_saturation(task: FlockingTask) -> None:
    state = three_agents()
    nxt = task.step(state, np.array([[[10.0, -1.0], [0.0, 0.0], [-7.0, 2.0]]]))
    np.testing.assert_allclose(nxt.positions, state.positions + 0.01 * state.velocities)
    np.testing.assert_allclose(nxt.velocities[0, 0], [1.0 + 0.05, -0.01])
    np.testing.assert_allclose(nxt.velocities[0, 2], [-0.05, 0.02])


def test_features_match_a_hand_computed_case(task: FlockingTask) -> None:
    obs = task.observations(three_agents())[0]
    # agent 0 senses agent 1 at r_01 = (−0.5, 0): r/‖r‖⁴ = (−8, 0), r/‖r‖² = (−2, 0); agent 2 is beyond R_CA.
    np.testing.assert_allclose(obs[0], [1.0, 0.0, -8.0, 0.0, -2.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(obs[1], [-1.0, 0.5, 8.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    # the leader senses nobody, knows its offset to the target and its role.
    np.testing.assert_allclose(obs[2], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -3.0, -4.0, 1.0, 0.0])


def test_collision_avoidance_repels(task: FlockingTask) -> None:
    state = FlockingState(
        positions=np.array([[[0.0, 0.0], [0.4, 0.0]]]),
        velocities=np.zeros((1, 2, 2)),
        leader=np.array([1]),
        target=np.array([[0.4, 0.0]]),  # the leader is on its target: only avoidance acts
    )
    u = task.expert_actions(state)[0]
    assert u[0, 0] < 0 and u[1, 0] > 0  # pushed apart along the line joining them


def test_avoidance_vanishes_at_the_sensing_range(task: FlockingTask) -> None:
    state = FlockingState(
        positions=np.array([[[0.0, 0.0], [1.0, 0.0]]]),
        velocities=np.zeros((1, 2, 2)),
        leader=np.array([1]),
        target=np.array([[1.0, 0.0]]),
    )
    np.testing.assert_allclose(task.expert_actions(state), 0.0, atol=1e-12)


def test_initial_conditions_follow_the_paper(task: FlockingTask) -> None:
    state = task.sample_initial_states(12, 10, np.random.default_rng(0))
    diff = state.positions[:, :, None] - state.positions[:, None]
    dist = np.linalg.norm(diff, axis=-1) + np.eye(12) * 1e9
    assert dist.min() >= 0.6 - 1e-12
    assert np.all(dist.min(axis=-1) <= 1.0 + 1e-12)  # every agent has a neighbour within 1 m
    assert np.all(np.abs(state.velocities) <= 2.0)
    leader_pos = state.positions[np.arange(10), state.leader]
    assert np.all(np.abs(state.target - leader_pos) <= 10.0)


def test_expert_flocks_without_collisions_in_the_standard_setting(task: FlockingTask) -> None:
    initial = task.sample_initial_states(10, 20, np.random.default_rng(1))
    rollout = task.rollout(initial, task.expert_policy(), record_expert=False)
    v = rollout.states.velocities
    followers = np.ones(v.shape[:3], dtype=bool)
    followers[np.arange(20), :, initial.leader] = False

    def spread(t: int) -> np.ndarray:
        dev = v[:, t] - v[:, t].mean(axis=1, keepdims=True)
        return (dev**2).sum(axis=-1).mean(axis=-1)

    assert np.median(spread(-1)) < 0.5 * np.median(spread(0))  # the flocking error falls
    metrics = task.metrics(rollout)
    assert not any(m["collision"] for m in metrics)
    assert np.median([m["leader_error"] for m in metrics]) < 0.5  # the leader gets closer to its target


def test_failures_are_detected(task: FlockingTask) -> None:
    initial = task.sample_initial_states(4, 2, np.random.default_rng(2))

    def crash(state, obs, adj, t):  # type: ignore[no-untyped-def]
        # agents 0 and 1 accelerate toward each other; the leader is driven away from its target.
        u = np.zeros((2, 4, 2))
        d = state.positions[:, 1] - state.positions[:, 0]
        u[:, 0] = 5 * d / np.linalg.norm(d, axis=-1, keepdims=True)
        u[:, 1] = -u[:, 0]
        return u

    metrics = task.metrics(task.rollout(initial, crash, record_expert=False))
    assert all(m["collision"] and m["failure"] for m in metrics)
    assert all(m["min_distance"] < 0.1 for m in metrics)


def test_fewer_than_two_agents_is_rejected(task: FlockingTask) -> None:
    with pytest.raises(ValueError, match="at least 2"):
        task.sample_initial_states(1, 1, np.random.default_rng(0))


def _rollout_through(task: FlockingTask, positions: np.ndarray, leader: int, target: tuple[float, float]):  # type: ignore[no-untyped-def]
    """A hand-made rollout visiting ``positions`` (T+1, N, 2) with zero velocities."""
    from swarm_runtime.tasks.base import Rollout

    steps, n = positions.shape[0] - 1, positions.shape[1]
    states = FlockingState(
        positions=positions[None],
        velocities=np.zeros((1, steps + 1, n, 2)),
        leader=np.full((1, steps + 1), leader),
        target=np.broadcast_to(np.array(target), (1, steps + 1, 2)).copy(),
    )
    zeros = np.zeros((1, steps, n, 2))
    return Rollout(states=states, observations=zeros, actions=zeros, expert_actions=None, adjacency=zeros)


def _team(gap: float) -> np.ndarray:
    """Two pairs of agents 0.5 m apart within a pair, ``gap`` metres between the pairs."""
    return np.array([[0.0, 0.0], [0.5, 0.0], [0.5 + gap, 0.0], [1.0 + gap, 0.0]])


@pytest.mark.parametrize(("gap", "split"), [(5.0, False), (7.9, False), (8.1, True)])
def test_a_team_splits_only_beyond_the_split_distance_not_beyond_R(
    task: FlockingTask, gap: float, split: bool
) -> None:
    assert task.config.communication_range < 5.0 < task.config.split_distance  # parts between R and 2R
    positions = np.stack([_team(gap), _team(gap)])
    (record,) = task.metrics(_rollout_through(task, positions, leader=0, target=(0.0, 0.0)))
    assert record["team_split"] is split and record["failure"] is split
    assert not record["collision"] and not record["leader_divergence"]


@pytest.mark.parametrize(("radius", "gap", "split"), [(2.0, 3.9, False), (2.0, 4.1, True), (4.0, 7.9, False)])
def test_a_split_judged_relative_to_r_moves_with_it(
    task: FlockingTask, radius: float, gap: float, split: bool
) -> None:
    relative = task.with_overrides({"communication_range": radius, "split_range_multiple": 2.0})
    assert relative.config.split_radius == 2.0 * radius
    positions = np.stack([_team(gap), _team(gap)])
    (record,) = relative.metrics(_rollout_through(relative, positions, leader=0, target=(0.0, 0.0)))
    assert record["team_split"] is split
    # The fixed rule (8 m whatever R) reads the same team at R = 2 m as whole.
    fixed = task.with_overrides({"communication_range": radius})
    (record,) = fixed.metrics(_rollout_through(fixed, positions, leader=0, target=(0.0, 0.0)))
    assert record["team_split"] is False


@pytest.mark.parametrize(("farther", "diverged"), [(0.99, False), (1.01, True)])
def test_the_leader_diverges_when_it_ends_more_than_the_margin_farther(
    task: FlockingTask, farther: float, diverged: bool
) -> None:
    start, end = _team(1.0), _team(1.0)
    end[0] = [-farther, 0.0]  # the leader, which began on its target, moves away from it
    (record,) = task.metrics(_rollout_through(task, np.stack([start, end]), leader=0, target=(0.0, 0.0)))
    assert record["leader_distance_growth"] == pytest.approx(farther)
    assert record["leader_divergence"] is diverged and record["failure"] is diverged


@pytest.mark.parametrize(("closest", "collided"), [(0.049, True), (0.051, False)])
def test_a_collision_is_two_agents_closer_than_the_collision_distance(
    task: FlockingTask, closest: float, collided: bool
) -> None:
    start = _team(1.0)
    near = start.copy()
    near[1] = [closest, 0.0]
    (record,) = task.metrics(
        _rollout_through(task, np.stack([start, near, start]), leader=3, target=(1.5, 0.0))
    )
    assert record["min_distance"] == pytest.approx(closest)
    assert record["collision"] is collided and record["failure"] is collided


def test_the_leader_law_with_nobody_sensed(task: FlockingTask) -> None:
    state = FlockingState(
        positions=np.array([[[0.0, 0.0], [2.0, 1.0]]]),  # 2.2 m apart: beyond R_CA, no avoidance
        velocities=np.array([[[0.0, 0.0], [0.3, -0.4]]]),
        leader=np.array([1]),
        target=np.array([[3.0, 2.5]]),
    )
    u = task.expert_actions(state)[0, 1]
    c = task.config
    want = -c.leader_gain * (np.array([2.0, 1.0]) - [3.0, 2.5]) - c.leader_damping * np.array([0.3, -0.4])
    np.testing.assert_allclose(u, np.clip(want, -c.max_acceleration, c.max_acceleration))
    other = FlockingTask(c.replace(leader_gain=2 * c.leader_gain)).expert_actions(state)[0, 1]
    assert not np.allclose(other, u)  # the gain is not ignored


def test_the_default_expert_agrees_velocities_with_the_whole_team_not_only_the_range_graph() -> None:
    # three agents 10 m apart (beyond R and the sensing range): no avoidance, no range-graph links
    far = FlockingState(
        positions=np.array([[[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]]),
        velocities=np.array([[[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]]),
        leader=np.array([2]),
        target=np.array([[20.0, 0.0]]),
    )
    complete = FlockingTask(FlockingConfig()).expert_actions(far)
    np.testing.assert_allclose(complete[0, 0], [-2.0, 0.0])  # −(N v₀ − Σ v) over every agent
    np.testing.assert_allclose(complete[0, 1], [1.0, 0.0])
    ranged = FlockingTask(FlockingConfig(consensus_graph="communication")).expert_actions(far)
    np.testing.assert_allclose(ranged[0, :2], 0.0)  # no neighbour in range: no consensus term
