"""The motion task in the distributed runtime: the sim owns the map and each robot's features,
agent processes run the two-layer GGNN, and the run equals the centralized delayed model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm_runtime import exit_codes
from swarm_runtime.cli import main as swarm_main
from swarm_runtime.supervise.launcher import run_local
from tests.system.conftest import run_config
from tests.system.test_runtime import centralized_delayed_rollout


@pytest.fixture(scope="module")
def motion_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("model") / "motion.safetensors"
    assert swarm_main(["model", "init", "--task", "motion", "--seed", "2", "--out", str(path)]) == 0
    return path


def test_a_motion_run_equals_the_centralized_model_and_reports_its_metrics(
    tmp_path: Path, motion_model: Path
) -> None:
    # R = 3 m on a 20 m map: the graph changes as the robots move.
    config = run_config(
        motion_model,
        agents=5,
        steps=40,
        run_id="motion-equiv",
        task="motion",
        task_config={"communication_range": 3.0, "planner_iterations": 300},
        aggregate_routing="addressed",  # candidates from the speed bound (Task.step_reach)
    )
    result = run_local(config, tmp_path, progress=False)
    assert result.exit_code == exit_codes.OK
    reference = centralized_delayed_rollout(config, motion_model)
    data = np.load(tmp_path / "trajectory.npz")
    assert np.abs(reference.actions).max() > 0.1
    np.testing.assert_allclose(data["actions"], reference.actions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(data["state.positions"], reference.states.positions, rtol=0, atol=1e-9)
    assert result.metrics is not None
    kinds = {"success", "deadlock", "robot_collision", "obstacle_collision"}
    assert kinds <= set(result.metrics.task_metrics)
