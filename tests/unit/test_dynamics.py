"""Measured contraction and memory: a stateless layer forgets at once, a state-driven one does not."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.evaluation.dynamics import measure_dynamics
from swarm_runtime.model.config import ModelConfig
from swarm_runtime.model.weights import ModelWeights, random_weights
from swarm_runtime.tasks import get_task
from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset


@pytest.fixture(scope="module")
def trajectories():  # type: ignore[no-untyped-def]
    task = get_task("flocking", get_task("flocking").config.replace(duration=0.3))
    data = generate_expert_dataset(
        task, DatasetConfig(trajectories=3, team_sizes=[4], split=(0.0, 0.0, 1.0), seed=2)
    )
    return task, data.groups


def scaled(weights: ModelWeights, factor: float, names: tuple[str, ...]) -> ModelWeights:
    tensors = dict(weights.tensors)
    for layer in range(len(weights.config.ggnn_features)):
        for name in names:
            key = f"ggnn.{layer}.{name}"
            tensors[key] = tensors[key] * factor
    return ModelWeights(config=weights.config, tensors=tensors)


def test_a_layer_without_state_filters_forgets_in_one_step(
    small_architecture: ModelConfig, trajectories
) -> None:  # type: ignore[no-untyped-def]
    task, groups = trajectories
    weights = scaled(random_weights(small_architecture, seed=1), 0.0, ("A", "A_hat", "A_tilde"))
    result = measure_dynamics(weights, task, groups)
    assert result["contraction"]["initial_gap"] > 0.5
    assert result["contraction"]["gap_at_step"]["1"] == 0.0 and result["contraction"]["rate_per_step"] == 0.0
    assert result["memory"]["reset_error_ratio"] == pytest.approx(1.0, abs=1e-12)
    assert result["certified_diss"] is True


def test_a_strong_state_filter_keeps_the_gap_and_the_reset_changes_the_error(
    small_architecture: ModelConfig,
    trajectories,  # type: ignore[no-untyped-def]
) -> None:
    task, groups = trajectories
    weights = scaled(random_weights(small_architecture, seed=1), 6.0, ("A",))
    result = measure_dynamics(weights, task, groups)
    contraction = result["contraction"]
    assert contraction["rate_per_step"] > 0.5
    assert contraction["gap_at_step"]["5"] > 1e-3
    assert abs(result["memory"]["reset_error_ratio"] - 1.0) > 1e-3
    assert not result["certified_diss"] and max(result["diss"]) > 1
    assert result["trajectories"] == sum(g.size for g in groups)
    assert np.isfinite(result["memory"]["mse"])
