"""A DAgger round whose rollouts run as agent-process swarms over Zenoh."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm_runtime.model.weights import load_weights
from swarm_runtime.tasks import get_task
from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset, initial_state_of
from swarm_runtime.train.distributed import LauncherCollector


@pytest.mark.slow  # the default suite's time: test_coordinator runs this collector as its reference
def test_zenoh_collector_labels_the_states_the_swarm_visited(tmp_path: Path, model_file: Path) -> None:
    task_config = {"duration": 0.2}
    task = get_task("flocking", get_task("flocking").config.replace(**task_config))
    dataset = generate_expert_dataset(
        task, DatasetConfig(trajectories=3, team_sizes=[3], split=(1.0, 0.0, 0.0))
    )
    starts = dataset.split("train")
    collector = LauncherCollector(task, task_config=task_config, workdir=tmp_path)
    groups = collector.collect(load_weights(model_file), starts, round_index=1)
    assert len(groups) == 1 and groups[0].size == 3
    group = groups[0]
    assert group.observations.shape == (3, 20, 3, 10) and np.all(group.origin == 1)
    # the runs started from the given states, and the labels are the expert at the visited states
    np.testing.assert_allclose(group.positions[:, 0], initial_state_of(task, starts[0]).positions, atol=1e-12)
    assert not np.allclose(group.observations, starts[0].observations)  # the GGNN, not the expert, drove
    assert np.abs(group.expert_actions).max() > 0
