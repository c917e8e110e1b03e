"""What a run simulated, as one typed result: the simulation server writes the run folder from it,
and a worker sends its arrays to the coordinator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarm_runtime.tasks.base import Rollout


@dataclass(frozen=True)
class RunResult:
    """Whole steps only (an interrupted run keeps the steps it finished); arrays are batch 1."""

    rollout: Rollout[Any]
    """States, observations (the true ones), applied actions, expert actions, range graphs."""
    alive: NDArray[np.bool_]
    """(1, T, N) which robots' agents were alive at each step."""
    action_missing: NDArray[np.bool_]
    """(1, T, N) robot-steps whose action was not in by the step's deadline."""
    step_seconds: NDArray[np.float64]
    """(1, T) wall seconds of each step."""
    aggregate_age: NDArray[np.int8]
    """(1, T, N, N) age of the aggregate each receiver combined from each sender (−1: none)."""
    action_age: NDArray[np.int16]
    """(1, T, N) age of the command each robot applied (−1: zero control)."""
    observation_age: NDArray[np.int64]
    """(1, T, N) age of the reading each robot's controller used."""
    probe_gap: NDArray[np.float64] | None
    """(1, T, N) the probe's gap per agent and step (``--probe``), else None."""
    interrupted: bool
    """Fewer steps than planned were simulated."""
    timing: dict[str, Any]
    """Steps, seconds, steps per second, the realtime period and what was missed (metrics.json)."""

    def trajectory_arrays(self) -> dict[str, Any]:
        """The arrays of ``trajectory.npz`` (also what a worker sends its coordinator)."""
        arrays: dict[str, Any] = {f"state.{k}": v for k, v in self.rollout.states.arrays().items()}
        arrays.update(
            observations=self.rollout.observations,
            actions=self.rollout.actions,
            adjacency=self.rollout.adjacency,
            alive=self.alive,
            action_missing=self.action_missing,
            step_seconds=self.step_seconds,
            aggregate_age=self.aggregate_age,
            action_age=self.action_age,
            observation_age=self.observation_age,
        )
        if self.rollout.expert_actions is not None:
            arrays["expert_actions"] = self.rollout.expert_actions
        if self.probe_gap is not None:
            arrays["probe_gap"] = self.probe_gap
        return arrays
