"""A Gymnasium ``VectorEnv``: B teams of a task, the user acting for one agent of each.

The controlled agent is the task's :meth:`~swarm_runtime.tasks.base.Task.controlled_agent`
(the flocking leader; agent 0 where a task distinguishes none); every other agent follows a team
policy, by default the centralized expert, or any batched :data:`~swarm_runtime.tasks.base.PolicyFn`
(:func:`ggnn_team`: a GGNN; ``examples/envs_with_the_shipped_ggnn.py``).
The B teams are stepped as one batch by the task's vectorized dynamics, not as B Python
environments.

Every team runs the task's fixed horizon, so all truncate on the same step; the step after that
starts B new teams (Gymnasium's next-step autoreset): it ignores the actions and returns the new
observations with reward 0. The team policy is rebuilt from its factory at every reset, so a
recurrent one starts from its initial state.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from swarm_runtime.envs.episode import Episode, action_bound, resolve_task
from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import SupportKind
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.tasks import DEFAULT_TASK
from swarm_runtime.tasks.base import Array, PolicyFn, Task, WorldState

TeamFactory = Callable[[Task[Any, Any], int, int], PolicyFn]
"""(task, teams B, agents N) → a fresh batched policy for the team."""


def expert_team(task: Task[Any, Any], teams: int, agents: int) -> PolicyFn:
    """The centralized expert for every agent."""
    return task.expert_policy()


def ggnn_team(weights: ModelWeights, form: FilterForm | str = FilterForm.DELAYED) -> TeamFactory:
    """A team of GGNN controllers (``weights``, float64), each team's state started fresh."""

    def build(task: Task[Any, Any], teams: int, agents: int) -> PolicyFn:
        import torch

        from swarm_runtime.model.torch_ggnn import GGNNPolicy
        from swarm_runtime.train.policy import torch_policy_fn

        task.check_weights(weights)
        policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
        return torch_policy_fn(policy, SupportKind(weights.config.support), FilterForm(form), teams, agents)

    return build


class ControlledAgentVectorEnv(VectorEnv[Array, Array, Array]):
    """``num_envs`` teams of ``num_agents``; observation (B, G0) and action (B, out) are the
    controlled agents'. ``info`` holds ``controlled`` (B,) their indices, ``expert_action``
    (B, out) the expert's action for them (``expert=False`` skips it), and at the last step
    ``metrics``: the task's per-team metrics (a list of B records)."""

    def __init__(
        self,
        task: str | Task[Any, Any] = DEFAULT_TASK,
        num_envs: int = 8,
        num_agents: int = 10,
        *,
        task_config: dict[str, Any] | None = None,
        team: TeamFactory = expert_team,
        expert: bool = True,
    ) -> None:
        if num_envs < 1 or num_agents < 1:
            raise ValueError(f"need at least one team and one agent, got {num_envs} and {num_agents}")
        self.task = resolve_task(task, task_config)
        self.metadata = {
            "autoreset_mode": AutoresetMode.NEXT_STEP,
            "name": f"swarm_runtime_{self.task.name}_v0",
        }
        self.num_envs = num_envs
        self.num_agents = num_agents
        bound = action_bound(self.task)
        self.single_observation_space = spaces.Box(
            -np.inf, np.inf, shape=(self.task.input_features,), dtype=np.float64
        )
        self.single_action_space = spaces.Box(
            -bound, bound, shape=(self.task.output_features,), dtype=np.float64
        )
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._team_factory = team
        self._episode = Episode(self.task, num_agents, batch=num_envs, expert=expert)
        self._rng = np.random.default_rng()
        self._needs_reset = True

    @property
    def world(self) -> WorldState:
        """The B teams' current world state."""
        return self._episode.state

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        """New teams, drawn with ``seed`` or given as ``options={"initial_state": state}`` (batch B)."""
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._start((options or {}).get("initial_state"))
        return self._observe(), self._infos(final=False)

    def _start(self, initial: WorldState | None) -> None:
        self._episode.start(self._rng, initial)
        self._team = self._team_factory(self.task, self.num_envs, self.num_agents)
        self._controlled = self.task.controlled_agent(self._episode.state)
        self._needs_reset = False

    def step(self, actions: Array) -> tuple[Array, Array, Array, Array, dict[str, Any]]:
        batch = np.arange(self.num_envs)
        if self._needs_reset:
            # Next-step autoreset: this step only starts the new teams.
            self._start(None)
            zeros = np.zeros(self.num_envs)
            no = np.zeros(self.num_envs, dtype=bool)
            return self._observe(), zeros, no, no.copy(), self._infos(final=False)
        own = np.asarray(actions, dtype=np.float64)
        expected = (self.num_envs, self.task.output_features)
        if own.shape != expected:
            raise ValueError(f"actions have shape {own.shape}, expected {expected}")
        episode = self._episode
        team = np.asarray(
            self._team(episode.state, episode.observations, episode.adjacency, episode.step_index),
            dtype=np.float64,
        ).copy()
        team[batch, self._controlled] = own
        rewards = episode.advance(team)[batch, self._controlled]
        final = episode.done
        self._needs_reset = final
        truncated = np.full(self.num_envs, final)
        return (
            self._observe(),
            rewards,
            np.zeros(self.num_envs, dtype=bool),
            truncated,
            self._infos(final=final),
        )

    def _observe(self) -> Array:
        episode = self._episode
        return episode.observations[np.arange(self.num_envs), self._controlled].copy()

    def _infos(self, final: bool) -> dict[str, Any]:
        episode = self._episode
        info: dict[str, Any] = {"controlled": self._controlled.copy(), "step": episode.step_index}
        if episode.expert_actions is not None:
            info["expert_action"] = episode.expert_actions[np.arange(self.num_envs), self._controlled].copy()
        if final:
            info["metrics"] = episode.metrics()
        return info
