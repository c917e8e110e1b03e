"""Environments for users of the common RL interfaces, on the tasks' batched dynamics.

- :class:`~swarm_runtime.envs.parallel.SwarmParallelEnv`: a PettingZoo ``ParallelEnv`` of one
  team, every agent observing the task's local features, the expert's action and the range graph
  in ``info``;
- :class:`~swarm_runtime.envs.vector.ControlledAgentVectorEnv`: a Gymnasium ``VectorEnv`` of B
  teams in which the user acts for one agent per team (the flocking leader) and a team policy (the
  expert, or a GGNN) for the others.

Both work for every registered task and never name one. Neither is imported by agent processes.
"""

from swarm_runtime.envs.parallel import SwarmParallelEnv
from swarm_runtime.envs.vector import ControlledAgentVectorEnv, expert_team, ggnn_team

__all__ = ["ControlledAgentVectorEnv", "SwarmParallelEnv", "expert_team", "ggnn_team"]
