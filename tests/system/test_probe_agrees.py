"""The live δISS probe and ``swarm certify --measure`` measure the unit-delayed filter with one
estimator, and agree on the shipped certified model."""

from __future__ import annotations

from pathlib import Path

from swarm_runtime import exit_codes
from swarm_runtime.evaluation.dynamics import measure_dynamics
from swarm_runtime.model.weights import load_weights
from swarm_runtime.supervise.launcher import run_local
from swarm_runtime.tasks import get_task
from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset
from tests.system.conftest import ROOT, run_config

SHIPPED = ROOT / "swarm_runtime" / "assets" / "flocking_sggnn.safetensors"


def test_the_probe_and_certify_measure_agree_on_the_shipped_sggnn(tmp_path: Path) -> None:
    result = run_local(run_config(SHIPPED, agents=6, steps=60, run_id="probe-agrees", probe=True), tmp_path)
    assert result.exit_code == exit_codes.OK and result.metrics is not None
    probe = result.metrics.probe.rate_per_step
    task = get_task("flocking")
    data = generate_expert_dataset(
        task,
        DatasetConfig(**{**task.dataset_defaults, "trajectories": 3, "split": (0.0, 0.0, 1.0), "seed": 1}),
    )
    measured = measure_dynamics(load_weights(SHIPPED), task, data.groups, contraction_steps=30)
    delayed, instantaneous = measured["contraction_delayed"], measured["contraction"]
    assert abs(probe - delayed["rate_per_step"]) < 0.06, (probe, delayed)
    # the instantaneous recurrence contracts much faster: the two forms are not one figure
    assert instantaneous["rate_per_step"] < 0.5 * delayed["rate_per_step"]
