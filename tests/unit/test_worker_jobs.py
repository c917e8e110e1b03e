"""What a worker accepts as a job's initial state: one start of the job's team, readable and finite.

A job that fails these is answered with ``job_failed`` (the worker goes on); before, a start that
was not a readable zip raised out of the worker's loop.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from swarm_runtime.nodes.sim import read_initial_state
from swarm_runtime.tasks import get_task


def npz(**arrays: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def start() -> dict[str, np.ndarray]:
    return get_task("flocking").sample_initial_states(3, 1, np.random.default_rng(0)).arrays()


def test_one_start_of_the_team_is_read_as_sent(start: dict[str, np.ndarray]) -> None:
    initial = read_initial_state(get_task("flocking"), npz(**start), agents=3)
    for k, v in start.items():
        np.testing.assert_array_equal(initial.arrays()[k], v)


def test_a_start_that_is_not_readable_is_a_value_error(start: dict[str, np.ndarray]) -> None:
    whole = npz(**start)
    corrupted = whole[:60] + bytes(40) + whole[100:]
    for data in (corrupted, whole[: len(whole) // 2], b"PK\x03\x04junk", b""):
        with pytest.raises(ValueError, match="not readable"):
            read_initial_state(get_task("flocking"), data, agents=3)
    missing = {k: v for k, v in start.items() if k != "velocities"}
    with pytest.raises(ValueError, match="not readable"):
        read_initial_state(get_task("flocking"), npz(**missing), agents=3)


def test_a_start_of_another_team_or_several_starts_is_refused(start: dict[str, np.ndarray]) -> None:
    with pytest.raises(ValueError, match="1 starts of 3 agents, not one of 4"):
        read_initial_state(get_task("flocking"), npz(**start), agents=4)
    twice = {k: np.concatenate([v, v]) for k, v in start.items()}
    with pytest.raises(ValueError, match="2 starts of 3 agents"):
        read_initial_state(get_task("flocking"), npz(**twice), agents=3)


def test_a_start_with_values_that_are_not_finite_is_refused(start: dict[str, np.ndarray]) -> None:
    broken = dict(start, positions=start["positions"].copy())
    broken["positions"][0, 1, 0] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        read_initial_state(get_task("flocking"), npz(**broken), agents=3)
