"""Trajectory k is the same start whatever the trajectory count, so a small study can be extended."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.evaluation import sweep as delay_sweep
from swarm_runtime.evaluation.evaluate import _states
from swarm_runtime.model.config import FilterForm
from swarm_runtime.tasks import task_with_overrides
from swarm_runtime.tasks.base import Condition

SMALL = {
    "flocking": {},
    "motion": {"map_size": 8.0, "obstacle_density": 0.1, "planner_iterations": 50},
}


@pytest.mark.parametrize("name", sorted(SMALL))
def test_a_longer_draw_extends_a_shorter_one(name: str) -> None:
    task = task_with_overrides(name, SMALL[name])
    few, more = task.draw_initial_states(3, 2, [7, 1]), task.draw_initial_states(3, 4, [7, 1])
    for field, array in few.arrays().items():
        np.testing.assert_array_equal(array, getattr(more, field)[:2], err_msg=field)
    other = task.draw_initial_states(3, 2, [7, 2])
    assert not np.array_equal(other.positions, few.positions)  # the seed still matters


def test_eval_and_sweep_draw_their_starts_that_way() -> None:
    task = task_with_overrides("flocking", {})
    condition = Condition(4, 4.0, FilterForm.INSTANTANEOUS)
    two, four = (_states(task, condition, 0, draw=0, trajectories=n, seed=5, store=None) for n in (2, 4))
    np.testing.assert_array_equal(two.positions, four.positions[:2])
    # The draw reads the seed and the count alone: the rest of a sweep's spec does not matter here.
    short = delay_sweep.initial_states(task, delay_sweep.SweepSpec.model_construct(trajectories=2, seed=5), 4)
    long = delay_sweep.initial_states(task, delay_sweep.SweepSpec.model_construct(trajectories=4, seed=5), 4)
    np.testing.assert_array_equal(short.velocities, long.velocities[:2])
