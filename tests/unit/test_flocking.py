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
