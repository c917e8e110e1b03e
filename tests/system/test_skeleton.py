"""The benchmarks' floors (benchmarks/skeleton.py): the bare one runs to its end under both
routings, and the work floor computes what a lockstep run computes.

A skeleton that stalls or skips steps would make every ratio against it meaningless; the
coordinator counts only actions of the step it is on, so finishing means every step closed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.bench_runtime import skeleton, skeleton_output
from swarm_runtime.cli import main as swarm_main
from swarm_runtime.run_config import AggregateRouting, RunConfig, RunMode
from swarm_runtime.supervise.launcher import run_local


@pytest.mark.parametrize("routing", [AggregateRouting.BROADCAST, AggregateRouting.ADDRESSED])
def test_the_skeleton_closes_every_step(routing: AggregateRouting) -> None:
    steps_per_second = skeleton(5, 40, routing)
    assert steps_per_second > 0


def test_the_work_floor_does_the_runtimes_work(tmp_path: Path) -> None:
    """The work floor (a skeleton with a model) must compute what a lockstep run computes, or a
    ratio against it says nothing about the runtime's overhead: the same final positions."""
    model = tmp_path / "model.safetensors"
    assert swarm_main(["model", "init", "--task", "flocking", "--out", str(model)]) == 0
    n, steps = 4, 12
    config = RunConfig(
        run_id="workfloor", task="flocking", agents=n, model=str(model), mode=RunMode.LOCKSTEP,
        steps=steps, seed=0, aggregate_routing=AggregateRouting.BROADCAST,
    )  # fmt: skip
    result = run_local(config, tmp_path / "run", progress=False)
    assert result.exit_code == 0
    with np.load(tmp_path / "run" / "trajectory.npz") as data:
        expected = data["state.positions"][0, steps]
        moved = np.abs(data["state.positions"][0, steps] - data["state.positions"][0, 0]).max()
    lines = skeleton_output(n, steps, AggregateRouting.BROADCAST, work=model)
    reported = next(line for line in lines if line.startswith("positions "))
    positions = np.array(json.loads(reported.removeprefix("positions ")))
    assert moved > 1e-3  # the comparison means something only if the team moved
    np.testing.assert_allclose(positions, expected, rtol=0, atol=1e-12)
