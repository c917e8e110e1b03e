"""A torch GGNN as a closed-loop policy for :meth:`Task.rollout`, batched over trajectories.

Its own module because both training (DAgger rollouts) and evaluation roll models out with it,
and an evaluation's stored parts depend on exactly this code (``evaluation.evaluate.MODEL_CODE``),
not on the rest of the training loop.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import SupportKind, support_matrix
from swarm_runtime.model.torch_ggnn import GGNNPolicy, RecurrentState
from swarm_runtime.tasks.base import Array, WorldState


def torch_policy_fn(
    policy: GGNNPolicy, support: SupportKind, form: FilterForm, batch: int, agents: int
) -> Callable[[WorldState, Array, Array, int], Array]:
    """Wrap the torch policy as a batched closed-loop policy for :meth:`Task.rollout`; O(1) per step."""
    dtype = policy.param("output.b_y").dtype
    holder: dict[str, RecurrentState] = {"state": policy.initial_state(batch, agents, form)}

    def act(state: WorldState, observations: Array, adjacency: Array, t: int) -> Array:
        sup = torch.from_numpy(support_matrix(adjacency, support)).to(dtype)
        obs = torch.from_numpy(observations).to(dtype)
        with torch.no_grad():
            action, holder["state"] = policy.step(holder["state"], obs, sup, form)
        return action.double().numpy()

    return act
