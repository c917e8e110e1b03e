"""One batch of episodes of a task, stepped from outside: what both environments wrap.

It keeps the visited states, observations, actions and graphs, so a finished episode reports the
task's own metrics (:meth:`~swarm_runtime.tasks.base.Task.metrics`), the numbers the paper's
evaluation reports.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarm_runtime.tasks import get_task, task_with_overrides
from swarm_runtime.tasks.base import Array, Rollout, Task, WorldState


def resolve_task(task: str | Task[Any, Any], overrides: dict[str, Any] | None) -> Task[Any, Any]:
    """A task object from a registered name (with config ``overrides``) or a built task."""
    if isinstance(task, str):
        return task_with_overrides(task, overrides) if overrides else get_task(task)
    if overrides:
        return task.with_overrides(overrides)
    return task


def action_bound(task: Task[Any, Any]) -> float:
    """The per-axis bound of an action: the saturation of the task's controller output."""
    bound = task.default_architecture().max_output
    return float(bound) if bound is not None else float("inf")


class Episode:
    """B episodes of ``num_agents`` agents, advanced one step at a time with the actions given."""

    def __init__(self, task: Task[Any, Any], num_agents: int, batch: int, expert: bool) -> None:
        self.task = task
        self.num_agents = num_agents
        self.batch = batch
        self.expert = expert
        self.step_index = 0
        self._visited: list[WorldState] = []
        self._observations: list[Array] = []
        self._actions: list[Array] = []
        self._graphs: list[Array] = []

    def start(self, rng: np.random.Generator, initial: WorldState | None) -> None:
        """Begin from ``initial`` (checked) or from the task's random initial states."""
        if initial is None:
            initial = self.task.sample_initial_states(self.num_agents, self.batch, rng)
        elif not isinstance(initial, self.task.state_type):
            raise ValueError(
                f"initial_state must be a {self.task.state_type.__name__}, got {type(initial).__name__}"
            )
        elif initial.batch != self.batch or initial.num_agents != self.num_agents:
            raise ValueError(
                f"initial_state holds {initial.batch} team(s) of {initial.num_agents} agents; this "
                f"environment runs {self.batch} of {self.num_agents}"
            )
        self.state = initial
        self.step_index = 0
        self._visited = [initial]
        self._observations, self._actions, self._graphs = [], [], []
        self._look()

    def _look(self) -> None:
        """What the agents see at the current state."""
        self.observations = self.task.observations(self.state)
        self.adjacency = self.task.adjacency(self.state)
        self.expert_actions = self.task.expert_actions(self.state) if self.expert else None

    @property
    def done(self) -> bool:
        """The time limit is reached."""
        return self.step_index >= self.task.horizon_steps

    def advance(self, actions: Array) -> Array:
        """Apply (B, N, out) actions; returns the (B, N) rewards."""
        expected = (self.batch, self.num_agents, self.task.output_features)
        if actions.shape != expected:
            raise ValueError(f"actions have shape {actions.shape}, expected {expected}")
        if not np.isfinite(actions).all():
            raise ValueError("actions must be finite")
        if self.done:
            raise RuntimeError("the episode is over: call reset()")
        previous = self.state
        self.state = self.task.step(previous, actions)
        rewards = self.task.rewards(previous, actions, self.state)
        self._observations.append(self.observations)
        self._graphs.append(self.adjacency)
        self._actions.append(actions.copy())
        self._visited.append(self.state)
        self.step_index += 1
        self._look()
        return rewards

    def metrics(self) -> list[dict[str, float | bool]]:
        """The task's metrics of the steps taken so far, one record per team."""
        if not self._actions:
            raise RuntimeError("no step taken yet")
        rollout = Rollout(
            states=type(self.state).stack_time(self._visited),
            observations=np.stack(self._observations, axis=1),
            actions=np.stack(self._actions, axis=1),
            expert_actions=None,
            adjacency=np.stack(self._graphs, axis=1),
        )
        return self.task.metrics(rollout)
