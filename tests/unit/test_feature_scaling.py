"""Input scaling: the statistics, and one scaled model computing the same controller everywhere.

A model file with ``input_scaling`` holds ``input.shift`` and ``input.scale``; the torch model
(training, the batched evaluator), the NumPy agent (agent processes, the envs) must apply them
alike, clip included, or a model trained on scaled features would see raw ones when deployed.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.envs import SwarmParallelEnv
from swarm_runtime.evaluation.delayed import delayed_links_rollout
from swarm_runtime.model.config import FilterForm, ModelConfig
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelFileError, ModelWeights, random_weights
from swarm_runtime.tasks import task_with_overrides
from swarm_runtime.train.dataset import TrajectoryGroup
from swarm_runtime.train.feature_scaling import feature_statistics
from swarm_runtime.train.policy import torch_policy_fn
from tests.unit.test_envs import per_agent_actions
from tests.unit.test_model_agreement import numpy_actions, time_varying_graphs, torch_actions


def _group(observations: np.ndarray) -> TrajectoryGroup:
    b, t, n, _ = observations.shape
    return TrajectoryGroup(
        observations=observations.astype(np.float32),
        expert_actions=np.zeros((b, t, n, 2), dtype=np.float32),
        positions=np.zeros((b, t, n, 2)),
        initial={},
        split=np.array(["train"] * b),
    )


def test_statistics_standardize_and_robust_by_hand() -> None:
    rng = np.random.default_rng(0)
    heavy = np.concatenate([rng.normal(0, 1, 990), np.full(10, 8000.0)])  # an inverse-power tail
    flag = np.concatenate([np.zeros(900), np.ones(100)])  # IQR 0: mostly one value
    constant = np.full(1000, 3.0)
    observations = np.stack([heavy, flag, constant], axis=-1).reshape(10, 25, 4, 3)
    shift, scale = feature_statistics([_group(observations)], "standardize")
    rows = observations.reshape(-1, 3).astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(shift, rows.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(scale[:2], rows.std(axis=0)[:2], rtol=1e-12)
    assert scale[2] == 1.0  # a constant feature passes through, shifted to 0
    assert scale[0] > 700  # the tail makes the standard deviation about 250 times the bulk's
    shift, scale = feature_statistics([_group(observations)], "robust")
    q1, median, q3 = np.percentile(rows[:, 0], [25, 50, 75])
    np.testing.assert_allclose([shift[0], scale[0]], [median, (q3 - q1) / 1.349], rtol=1e-12)
    assert 0.5 < scale[0] < 2  # the tail does not inflate it
    np.testing.assert_allclose(scale[1], rows[:, 1].std(), rtol=1e-12)  # IQR 0: the deviation stands in
    assert scale[2] == 1.0
    with pytest.raises(ValueError, match="unknown feature scaling"):
        feature_statistics([_group(observations)], "minmax")  # type: ignore[arg-type]


def scaled(config: ModelConfig, seed: int, clip: float | None = 1.5) -> ModelWeights:
    """Random weights with random statistics, so every feature is shifted, scaled and some clipped."""
    config = config.replace(input_scaling=True, input_clip=clip)
    weights = random_weights(config, seed=seed, gain=2.5)
    rng = np.random.default_rng(seed)
    tensors = dict(weights.tensors)
    tensors["input.shift"] = rng.normal(0, 0.5, config.input_features)
    tensors["input.scale"] = rng.uniform(0.2, 3.0, config.input_features)
    return ModelWeights(config=config, tensors=tensors)


@pytest.mark.parametrize("form", list(FilterForm))
@pytest.mark.parametrize("clip", [None, 1.5])
def test_torch_and_the_numpy_agent_apply_the_same_scaling(
    small_architecture: ModelConfig, form: FilterForm, clip: float | None
) -> None:
    rng = np.random.default_rng(7)
    weights = scaled(small_architecture, seed=3, clip=clip)
    steps, n = 12, 5
    features = rng.normal(0, 3, size=(steps, n, small_architecture.input_features))
    adjacency = time_varying_graphs(rng, steps, n)
    expected = torch_actions(weights, features, adjacency, form)
    np.testing.assert_allclose(
        numpy_actions(weights, features, adjacency, form), expected, atol=1e-12, rtol=0
    )
    # The statistics matter: the same weights read as raw features give another controller.
    raw = ModelWeights(
        config=weights.config.replace(input_scaling=False, input_clip=None),
        tensors={k: v for k, v in weights.tensors.items() if not k.startswith("input.")},
    )
    assert np.abs(torch_actions(raw, features, adjacency, form) - expected).max() > 1e-3


def test_the_env_s_agents_and_the_batched_evaluator_match_the_torch_rollout() -> None:
    task = task_with_overrides("flocking", {"duration": 1.0, "communication_range": 2.0})
    weights = scaled(task.default_architecture(), seed=4, clip=2.0)
    env = SwarmParallelEnv(task, 6, expert=False)
    observations, infos = env.reset(seed=5)
    initial = env.world
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    reference = task.rollout(
        initial,
        torch_policy_fn(policy, weights.config.support, FilterForm.DELAYED, 1, 6),
        record_expert=False,
    )
    seen = per_agent_actions(env, weights, observations, infos)
    assert np.abs(reference.actions).max() > 0.1
    np.testing.assert_allclose(seen, reference.actions[0], rtol=0, atol=1e-12)
    batched, _ = delayed_links_rollout(task, weights, initial, ImpairmentConfig(), seeds=[0], max_age_steps=1)
    np.testing.assert_allclose(batched.actions, reference.actions, rtol=0, atol=1e-12)


def test_a_model_file_with_a_scale_that_is_not_positive_is_refused(small_architecture: ModelConfig) -> None:
    weights = scaled(small_architecture, seed=1)
    tensors = dict(weights.tensors)
    tensors["input.scale"] = tensors["input.scale"].copy()
    tensors["input.scale"][2] = 0.0
    with pytest.raises(ModelFileError, match=r"input\.scale"):
        ModelWeights(config=weights.config, tensors=tensors)
    missing = {k: v for k, v in weights.tensors.items() if k != "input.shift"}
    with pytest.raises(ModelFileError, match="missing"):
        ModelWeights(config=weights.config, tensors=missing)
