"""The PettingZoo and Gymnasium environments: the libraries' own API checks, the same episode the
library's rollout gives, per-agent GGNNs equal to the centralized delayed model, rewards, and the
refusals (a missing agent, a bad action, a step after the end, a wrong initial state)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test
from pettingzoo.test.seed_test import parallel_seed_test

from swarm_runtime.envs import ControlledAgentVectorEnv, SwarmParallelEnv, ggnn_team
from swarm_runtime.model.numpy_ggnn import DelayedAgent
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import random_weights
from swarm_runtime.tasks import get_task, task_with_overrides
from swarm_runtime.tasks.motion import COLLISION_REWARD
from swarm_runtime.train.policy import torch_policy_fn
from tests.unit.test_motion import state as motion_state

SHORT = {"duration": 1.0}  # 20 flocking steps
SMALL_MOTION = {"duration": 0.5, "map_size": 8.0, "obstacle_density": 0.1, "planner_iterations": 200}


def test_the_parallel_env_passes_pettingzoo_s_api_and_seed_tests() -> None:
    parallel_api_test(SwarmParallelEnv("flocking", 4, task_config=SHORT), num_cycles=50)
    parallel_seed_test(lambda: SwarmParallelEnv("flocking", 4, task_config=SHORT), num_cycles=30)


def test_the_motion_env_passes_the_api_test_and_ends_with_the_task_s_metrics() -> None:
    env = SwarmParallelEnv("motion", 3, task_config=SMALL_MOTION, expert=False)
    parallel_api_test(env, num_cycles=10)
    env.reset(seed=1)
    infos: dict = {}
    while env.agents:
        *_, infos = env.step({a: np.zeros(2) for a in env.agents})
    metrics = infos["agent_0"]["metrics"]
    assert metrics["deadlock"] and metrics["failure"]  # nobody moved
    assert env.metadata["name"] == "swarm_runtime_motion_v0"


def test_driven_by_the_expert_in_info_the_env_replays_the_library_s_expert_rollout() -> None:
    task = task_with_overrides("flocking", SHORT)
    env = SwarmParallelEnv(task, 5)
    observations, infos = env.reset(seed=3)
    initial = env.world
    reference = task.rollout(initial, task.expert_policy(), record_expert=False)
    step = 0
    while env.agents:
        np.testing.assert_array_equal(
            np.stack([observations[a] for a in env.possible_agents]), reference.observations[0, step]
        )
        for i, a in enumerate(env.possible_agents):
            neighbours = np.flatnonzero(reference.adjacency[0, step, i])
            np.testing.assert_array_equal(infos[a]["neighbours"], neighbours)
        observations, _, terminated, truncated, infos = env.step(
            {a: infos[a]["expert_action"] for a in env.agents}
        )
        step += 1
        assert not any(terminated.values())
        assert all(truncated.values()) == (step == task.horizon_steps)
    np.testing.assert_array_equal(env.world.positions, reference.states.positions[:, -1])
    assert infos["agent_0"]["metrics"] == task.metrics(reference)[0]
    assert env.agents == []


def per_agent_actions(env: SwarmParallelEnv, weights: Any, observations: Any, infos: Any) -> np.ndarray:
    """(T, N, out) actions of one NumPy GGNN per agent, each hearing its neighbours' aggregates,
    stepping ``env`` (just reset to ``observations``, ``infos``) to its end."""
    agents = {a: DelayedAgent(weights) for a in env.possible_agents}
    seen = []
    while env.agents:
        sent = {a: agents[a].outgoing(len(infos[a]["neighbours"])) for a in env.agents}
        actions = {
            a: agents[a].step(observations[a], [sent[f"agent_{j}"] for j in infos[a]["neighbours"]])
            for a in env.agents
        }
        seen.append(np.stack([actions[a] for a in env.possible_agents]))
        observations, _, _, _, infos = env.step(actions)
    return np.stack(seen)


def test_one_numpy_ggnn_per_agent_equals_the_centralized_delayed_model() -> None:
    task = task_with_overrides("flocking", {"duration": 2.0, "communication_range": 2.0})
    weights = random_weights(task.default_architecture(), seed=4, gain=0.5)
    env = SwarmParallelEnv(task, 6, expert=False)
    observations, infos = env.reset(seed=5)
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    reference = task.rollout(
        env.world,
        torch_policy_fn(policy, weights.config.support, "delayed", 1, 6),
        record_expert=False,
    )
    actions_seen = per_agent_actions(env, weights, observations, infos)
    assert np.abs(reference.actions).max() > 0.1
    np.testing.assert_allclose(actions_seen, reference.actions[0], rtol=0, atol=1e-9)
    # The graph changed during the run, so the test exercised the neighbour lists.
    assert (reference.adjacency[0, 0] != reference.adjacency[0, -1]).any()


def test_flocking_rewards_are_the_split_flocking_cost_and_the_leader_s_distance() -> None:
    task = get_task("flocking")
    initial = task.sample_initial_states(4, 1, np.random.default_rng(0))
    same = dataclasses.replace(initial, velocities=np.ones_like(initial.velocities))
    rewards = task.rewards(same, np.zeros((1, 4, 2)), same)
    leader = int(same.leader[0])
    distance = np.linalg.norm(same.positions[0, leader] - same.target[0])
    expected = np.zeros(4)
    expected[leader] = -distance
    np.testing.assert_allclose(rewards[0], expected, atol=1e-12)
    spread = task.rewards(initial, np.zeros((1, 4, 2)), initial)[0]
    v = initial.velocities[0]
    cost = np.mean(np.sum((v - v.mean(axis=0)) ** 2, axis=-1))
    spread[leader] += distance
    assert np.mean(spread) == pytest.approx(-cost)


def test_motion_rewards_count_progress_in_full_speed_steps_and_punish_collisions() -> None:
    task = get_task("motion")
    # Two robots 1 m apart heading for goals 5 m straight ahead; one obstacle far away.
    before = motion_state([[1.0, 1.0], [1.0, 2.0]], [[6.0, 1.0], [6.0, 2.0]], [[15.0, 15.0, 0.5]])
    step = task.step(before, np.array([[[1.0, 0.0], [0.0, 0.0]]]))
    np.testing.assert_allclose(task.rewards(before, np.zeros((1, 2, 2)), step)[0], [1.0, 0.0])
    # Exactly twice the robot radius apart is not a collision; closer is, for both robots.
    r = task.config.robot_radius

    def apart(d: float) -> np.ndarray:
        after = dataclasses.replace(before, positions=np.array([[[1.0, 0.0], [1.0, d]]]))
        moved = np.linalg.norm(before.positions - before.goals, axis=-1) - np.linalg.norm(
            after.positions - after.goals, axis=-1
        )
        return task.rewards(before, np.zeros((1, 2, 2)), after)[0] - moved[0] / 0.1

    np.testing.assert_allclose(apart(2 * r), [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(apart(2 * r - 1e-6), [COLLISION_REWARD] * 2, atol=1e-9)
    # A robot closer to an obstacle's surface than its radius.
    inside = motion_state([[1.0, 1.0], [5.0, 5.0]], [[6.0, 1.0], [6.0, 2.0]], [[5.0, 5.55, 0.5]])
    np.testing.assert_allclose(task.rewards(inside, np.zeros((1, 2, 2)), inside)[0], [0.0, COLLISION_REWARD])


def test_the_parallel_env_refuses_what_it_cannot_apply() -> None:
    env = SwarmParallelEnv("flocking", 3, task_config={"duration": 0.1}, expert=False)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"missing \['agent_2'\]"):
        env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2)})
    with pytest.raises(ValueError, match="unknown"):
        env.step({**{a: np.zeros(2) for a in env.agents}, "agent_9": np.zeros(2)})
    with pytest.raises(ValueError, match="finite"):
        env.step({a: np.full(2, np.nan) for a in env.agents})
    with pytest.raises(ValueError, match="shape"):
        env.step({a: np.zeros(3) for a in env.agents})
    other = get_task("flocking").sample_initial_states(4, 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="1 team"):
        env.reset(options={"initial_state": other})
    with pytest.raises(ValueError, match="FlockingState"):
        env.reset(options={"initial_state": motion_state([[1.0, 1.0]], [[2.0, 2.0]])})
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.zeros(2) for a in env.agents})
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: np.zeros(2) for a in env.possible_agents})


def test_the_vector_env_hands_over_the_leader_and_the_expert_team_flies_the_rest() -> None:
    task = task_with_overrides("flocking", SHORT)
    env = ControlledAgentVectorEnv(task, num_envs=3, num_agents=5)
    observations, info = env.reset(seed=7)
    initial = env.world
    np.testing.assert_array_equal(info["controlled"], initial.leader)
    reference = task.rollout(initial, task.expert_policy(), record_expert=False)
    leaders = np.arange(3), initial.leader
    np.testing.assert_array_equal(observations, reference.observations[:, 0][leaders])
    total = np.zeros(3)
    for step in range(task.horizon_steps):
        observations, rewards, terminated, truncated, info = env.step(info["expert_action"])
        total += rewards
        assert not terminated.any()
        assert truncated.all() == (step == task.horizon_steps - 1)
    np.testing.assert_array_equal(env.world.positions, reference.states.positions[:, -1])
    assert info["metrics"] == task.metrics(reference)
    assert observations.shape == (3, task.input_features) and env.observation_space.contains(observations)
    # The leaders take the user's actions, not the team's: held at zero, their velocities stay.
    still = ControlledAgentVectorEnv(task, num_envs=3, num_agents=5)
    still.reset(options={"initial_state": initial})
    for _ in range(3):
        still.step(np.zeros((3, 2)))
    np.testing.assert_array_equal(still.world.velocities[leaders], initial.velocities[leaders])
    followers = np.ones((3, 5), dtype=bool)
    followers[leaders] = False
    assert not np.allclose(still.world.velocities[followers], initial.velocities[followers])
    # Next-step autoreset: new teams, zero reward, actions ignored.
    observations, rewards, terminated, truncated, info = env.step(np.full((3, 2), np.nan))
    assert (rewards == 0).all() and not truncated.any() and info["step"] == 0
    assert not np.array_equal(env.world.positions, initial.positions)


def test_the_vector_env_is_reproducible_from_its_seed_and_runs_a_ggnn_team() -> None:
    task = task_with_overrides("flocking", SHORT)
    weights = random_weights(task.default_architecture(), seed=1, gain=0.5)

    def trace(seed: int) -> list[np.ndarray]:
        env = ControlledAgentVectorEnv(task, 2, 4, team=ggnn_team(weights), expert=False)
        observations, _ = env.reset(seed=seed)
        out = [observations]
        for _ in range(5):
            observations, rewards, *_ = env.step(np.zeros((2, 2)))
            out += [observations, rewards]
        return out

    first, again, other = trace(0), trace(0), trace(1)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], other[0])
    with pytest.raises(ValueError, match="shape"):
        env = ControlledAgentVectorEnv(task, 2, 4)
        env.reset(seed=0)
        env.step(np.zeros((3, 2)))


def test_the_example_steps_both_environments_with_the_shipped_model(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import runpy

    example = Path(__file__).parents[2] / "examples" / "envs_with_the_shipped_ggnn.py"
    module = runpy.run_path(str(example))
    assert module["main"](["--agents", "4", "--teams", "2", "--duration", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "flocking error" in out and "team 1" in out
