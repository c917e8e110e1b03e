"""A PettingZoo ``ParallelEnv`` of one team of a task: every agent acts at every step.

Observations are the task's local features (what an agent process receives from the simulation
server), actions its controller outputs (bounded per axis by the task's saturation, which the
dynamics apply anyway). ``info[agent]`` carries what a learner may want beside them:

- ``neighbours``: the agent's neighbours in the range graph of radius R (indices into
  ``possible_agents``), what a GGNN exchanges with;
- ``expert_action``: the centralized expert's action at this state (``expert=False`` skips it:
  the motion expert solves an MPC each step);
- ``step``: the step index; and, on the last step, ``metrics``: the task's metrics of the whole
  episode (the same record the paper's evaluation reports).

Every agent stays in the episode until the time limit truncates all of them at once: the paper's
tasks run a fixed horizon and report failures (collisions, a lost leader, deadlock) in the metrics,
not by removing agents. Rewards are the task's (:meth:`~swarm_runtime.tasks.base.Task.rewards`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from swarm_runtime.envs.episode import Episode, action_bound, resolve_task
from swarm_runtime.tasks import DEFAULT_TASK
from swarm_runtime.tasks.base import Array, Task, WorldState

AgentID = str


def agent_name(index: int) -> AgentID:
    """PettingZoo's name of agent ``index``."""
    return f"agent_{index}"


class SwarmParallelEnv(ParallelEnv[AgentID, Array, Array]):
    """One team of ``num_agents`` agents of ``task`` (a registered name or a built task).

    ``reset(seed=…)`` draws the team's initial state from the task's own distribution with that
    seed (so two environments reset with one seed start identically); ``options={"initial_state":
    state}`` starts from a given state of batch 1 instead (a paired comparison on the starts
    of an evaluation).
    """

    def __init__(
        self,
        task: str | Task[Any, Any] = DEFAULT_TASK,
        num_agents: int = 10,
        *,
        task_config: dict[str, Any] | None = None,
        expert: bool = True,
    ) -> None:
        if num_agents < 1:
            raise ValueError(f"num_agents must be at least 1, got {num_agents}")
        self.task = resolve_task(task, task_config)
        self.metadata = {"name": f"swarm_runtime_{self.task.name}_v0", "render_modes": []}
        self.render_mode = None
        self.possible_agents: list[AgentID] = [agent_name(i) for i in range(num_agents)]
        self.agents: list[AgentID] = []
        bound = action_bound(self.task)
        observation = spaces.Box(-np.inf, np.inf, shape=(self.task.input_features,), dtype=np.float64)
        action = spaces.Box(-bound, bound, shape=(self.task.output_features,), dtype=np.float64)
        # One space object per agent, kept: PettingZoo requires the same object on every call.
        self.observation_spaces = {a: observation for a in self.possible_agents}
        self.action_spaces = {a: action for a in self.possible_agents}
        self._episode = Episode(self.task, num_agents, batch=1, expert=expert)
        self._rng = np.random.default_rng()

    def observation_space(self, agent: AgentID) -> spaces.Space[Any]:
        return self.observation_spaces[agent]

    def action_space(self, agent: AgentID) -> spaces.Space[Any]:
        return self.action_spaces[agent]

    @property
    def world(self) -> WorldState:
        """The team's current world state (batch 1): positions and the task's other arrays."""
        return self._episode.state

    @property
    def adjacency(self) -> Array:
        """(N, N) range graph at the current state."""
        graph: Array = self._episode.adjacency[0]
        return graph

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[AgentID, Array], dict[AgentID, dict[str, Any]]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        self._episode.start(self._rng, options.get("initial_state"))
        self.agents = list(self.possible_agents)
        return self._observe(), self._infos(final=False)

    def step(
        self, actions: dict[AgentID, Array]
    ) -> tuple[
        dict[AgentID, Array],
        dict[AgentID, float],
        dict[AgentID, bool],
        dict[AgentID, bool],
        dict[AgentID, dict[str, Any]],
    ]:
        if not self.agents:
            raise RuntimeError("the episode is over (or was never started): call reset()")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.agents]
        if missing or unknown:
            raise ValueError(f"actions must name every live agent once: missing {missing}, unknown {unknown}")
        stacked = np.stack([np.asarray(actions[a], dtype=np.float64) for a in self.possible_agents])
        rewards = self._episode.advance(stacked[None])[0]
        final = self._episode.done
        observations, infos = self._observe(), self._infos(final=final)
        names = list(self.agents)
        if final:
            self.agents = []
        return (
            observations,
            {a: float(rewards[i]) for i, a in enumerate(names)},
            dict.fromkeys(names, False),
            dict.fromkeys(names, final),
            infos,
        )

    def _observe(self) -> dict[AgentID, Array]:
        features = self._episode.observations[0]
        return {a: features[i].copy() for i, a in enumerate(self.possible_agents)}

    def _infos(self, final: bool) -> dict[AgentID, dict[str, Any]]:
        episode = self._episode
        graph = episode.adjacency[0]
        metrics = episode.metrics()[0] if final else None
        infos: dict[AgentID, dict[str, Any]] = {}
        for i, a in enumerate(self.possible_agents):
            info: dict[str, Any] = {"step": episode.step_index, "neighbours": np.flatnonzero(graph[i])}
            if episode.expert_actions is not None:
                info["expert_action"] = episode.expert_actions[0, i].copy()
            if metrics is not None:
                info["metrics"] = dict(metrics)
            infos[a] = info
        return infos

    def close(self) -> None:
        """Nothing to release: the environment holds arrays only."""
