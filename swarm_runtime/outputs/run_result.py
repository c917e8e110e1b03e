"""What a run simulated: :class:`StepTrace` while it steps, then one typed :class:`RunResult` that
the simulation server writes the run folder from and a worker sends its arrays to the coordinator."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarm_runtime.outputs.run_stats import Timing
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
    timing: Timing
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


BEHIND_WINDOW_STEPS = 100
"""Realtime: the steps over which the fraction of missed actions is judged."""
BEHIND_MIN_STEPS = 50
"""Realtime: no verdict on fewer steps than this."""
BEHIND_FRACTION = 0.2
"""Realtime: more than this fraction of actions missed over the window means the machine is behind."""


def behind_warning(fraction: float, period_s: float, window: int, agents: int, slowdown: float) -> str:
    """The realtime warning that this machine cannot keep the period, and what to do about it."""
    suggestion = max(2, math.ceil(4 * slowdown))
    return (
        f"sim: warning: {fraction:.0%} of the actions missed their {period_s * 1000:g} ms tick over "
        f"the last {window} steps; this machine cannot keep realtime at this period for "
        f"{agents} agents: try --slowdown {suggestion}"
    )


@dataclass
class StepTrace:
    """What a run has simulated so far, step by step (the sim appends each step whole, so a run
    stopped halfway still has what it simulated); :meth:`result` makes it a :class:`RunResult`."""

    visited: list[Any]
    started: float
    """The sim's clock at step 0."""
    observations: list[np.ndarray] = field(default_factory=list)
    graphs: list[np.ndarray] = field(default_factory=list)
    applied: list[np.ndarray] = field(default_factory=list)
    alive: list[np.ndarray] = field(default_factory=list)
    missing: list[np.ndarray] = field(default_factory=list)
    ages: list[np.ndarray] = field(default_factory=list)
    action_ages: list[np.ndarray] = field(default_factory=list)
    """Per step (1, N) the age in steps of the action each robot applied (−1: zero control)."""
    observation_ages: list[np.ndarray] = field(default_factory=list)
    """Per step (1, N) how many steps old the reading each robot's controller used was."""
    experts: list[np.ndarray] = field(default_factory=list)
    step_seconds: list[float] = field(default_factory=list)
    probe: list[np.ndarray] = field(default_factory=list)
    """Per step (1, N) the probe gaps the agents sent (NaN: none), when the run probes."""
    missed_steps: int = 0
    overrun_steps: int = 0
    recent: list[tuple[int, int]] = field(default_factory=list)
    warned: bool = False

    def append(
        self,
        obs: np.ndarray,
        graph: np.ndarray,
        control: np.ndarray,
        alive: np.ndarray,
        missing: np.ndarray,
        ages: np.ndarray,
        expert: np.ndarray | None,
        state: Any,
        seconds: float,
        action_ages: np.ndarray,
        observation_ages: np.ndarray,
        probe: np.ndarray | None = None,
    ) -> None:
        if probe is not None:
            self.probe.append(probe)
        self.action_ages.append(action_ages)
        self.observation_ages.append(observation_ages)
        self.observations.append(obs)
        self.graphs.append(graph)
        self.applied.append(control)
        self.alive.append(alive)
        self.missing.append(missing)
        self.ages.append(ages)
        if expert is not None:
            self.experts.append(expert)
        self.visited.append(state)
        self.step_seconds.append(seconds)

    def behind(self, missed: int, expected: int) -> float | None:
        """Realtime, after each step (``missed`` of ``expected`` actions): the fraction missed over
        the last :data:`BEHIND_WINDOW_STEPS` steps, the first time it exceeds :data:`BEHIND_FRACTION`
        (the machine cannot keep the period); None otherwise, and ever after."""
        self.recent.append((missed, expected))
        window = self.recent[-BEHIND_WINDOW_STEPS:]
        total = sum(e for _, e in window)
        if self.warned or len(window) < BEHIND_MIN_STEPS or total == 0:
            return None
        fraction = sum(m for m, _ in window) / total
        if fraction <= BEHIND_FRACTION:
            return None
        self.warned = True
        return fraction

    @property
    def steps(self) -> int:
        return len(self.observations)

    def result(
        self,
        planned: int,
        elapsed_s: float,
        period_s: float | None,
        actions_missed: int,
        observations_sent: int,
    ) -> RunResult:
        """The rollout and statistics of the whole steps held (all, or those done): a signal
        between two appends of a step leaves one list longer, and that step is dropped.
        ``period_s``: the realtime wall-clock period (None: lockstep)."""
        assert self.observations
        lists: tuple[list[np.ndarray], ...] = (
            self.observations,
            self.graphs,
            self.applied,
            self.alive,
            self.missing,
            self.ages,
            self.action_ages,
            self.observation_ages,
        )
        if self.probe:
            lists = (*lists, self.probe)
        steps = min(min(len(x) for x in lists), len(self.visited) - 1, len(self.step_seconds))
        if self.experts:
            steps = min(steps, len(self.experts))
        for values in lists:
            del values[steps:]
        del self.step_seconds[steps:]
        del self.visited[steps + 1 :]
        if self.experts:
            del self.experts[steps:]
        rollout = Rollout(
            states=type(self.visited[0]).stack_time(self.visited),
            observations=np.stack(self.observations, axis=1),
            actions=np.stack(self.applied, axis=1),
            expert_actions=np.stack(self.experts, axis=1) if self.experts else None,
            adjacency=np.stack(self.graphs, axis=1),
        )
        return RunResult(
            rollout=rollout,
            alive=np.stack(self.alive, axis=1),
            action_missing=np.stack(self.missing, axis=1),
            step_seconds=np.array(self.step_seconds)[None],
            aggregate_age=np.stack(self.ages, axis=1),
            action_age=np.stack(self.action_ages, axis=1),
            observation_age=np.stack(self.observation_ages, axis=1),
            probe_gap=np.stack(self.probe, axis=1) if self.probe else None,
            interrupted=steps < planned,
            timing=Timing(
                steps=steps,
                planned_steps=planned,
                seconds=elapsed_s,
                steps_per_second=steps / elapsed_s if elapsed_s > 0 else float("inf"),
                median_step_ms=float(np.median(self.step_seconds) * 1000),
                wall_clock_period_ms=None if period_s is None else period_s * 1000,
                overrun_steps=self.overrun_steps,
                steps_with_missing_actions=self.missed_steps,
                fraction_steps_missing_actions=self.missed_steps / steps,
                actions_missed=actions_missed,
                fraction_actions_missed=actions_missed / max(1, observations_sent),
            ),
        )
