"""What a trained GGNN does with its state, measured beside what its certificate promises.

- **Contraction** (δISS in practice): the network is run twice over the same inputs and graphs
  (expert trajectories), from the zero state and from states drawn uniformly in [−1, 1]; the
  gap ‖x(t) − x′(t)‖∞ over agents, features and layers is recorded. Theorem 2 bounds it by
  𝒜_δ^t ‖x(0) − x′(0)‖∞ when the inputs agree, so the measured per-step rate sits below 𝒜_δ
  for a certified layer; an uncertified layer may still contract in practice.
- **Memory**: the open-loop imitation error (MSE of the actions against the expert's, both
  divided by the saturation) of the model as it is, and with its state zeroed before every
  step (the same model with its state filters A, Â, Ã set to zero, which is what x = 0 gives).
  A model whose state carries nothing changes its error by ~0 when reset; one that relies on
  its memory gets worse.

Both run the torch recurrence in float64 on the instantaneous form (the training form).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import support_matrix
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.stability.certificate import certify
from swarm_runtime.stability.measured import contraction_rate
from swarm_runtime.tasks.base import Task
from swarm_runtime.train.dataset import TrajectoryGroup

CHECKPOINTS = (1, 5, 25, 100)
"""Steps at which the contraction gap is reported."""


def _sequences(
    task: Task[Any, Any], groups: list[TrajectoryGroup], kind: Any
) -> list[tuple[torch.Tensor, ...]]:
    from swarm_runtime.model.support import disk_adjacency

    out: list[tuple[torch.Tensor, ...]] = []
    for g in groups:
        supports = support_matrix(disk_adjacency(g.positions, task.communication_range), kind)
        out.append(
            (
                torch.from_numpy(np.asarray(g.observations, dtype=np.float64)),
                torch.from_numpy(supports),
                torch.from_numpy(np.asarray(g.expert_actions, dtype=np.float64)),
            )
        )
    return out


def stateless(weights: ModelWeights) -> ModelWeights:
    """The same model with its state filters zeroed: each step sees x = 0, as if reset before it."""
    tensors = dict(weights.tensors)
    for layer in range(len(weights.config.ggnn_features)):
        for name in ("A", "A_hat", "A_tilde"):
            key = f"ggnn.{layer}.{name}"
            tensors[key] = np.zeros_like(tensors[key])
    return ModelWeights(config=weights.config, tensors=tensors)


def measure_dynamics(
    weights: ModelWeights,
    task: Task[Any, Any],
    groups: list[TrajectoryGroup],
    seed: int = 0,
    contraction_steps: int = 100,
) -> dict[str, Any]:
    """Certificate, measured contraction (first ``contraction_steps`` steps) and memory of
    ``weights`` on expert trajectories ``groups``.

    Contraction is measured in both filter forms: ``contraction`` in the instantaneous one (the
    recurrence the certificate bounds, one step at a time) and ``contraction_delayed`` in the
    unit-delayed one the agents run (the figure ``swarm run --probe`` measures, where a state
    difference also rides the taps' pipeline). Each runs a second copy of the whole team from
    another initial state on the same inputs.
    """
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    reset = GGNNPolicy.from_weights(stateless(weights), dtype=torch.float64)
    form = FilterForm.INSTANTANEOUS
    sequences = _sequences(task, groups, weights.config.support)
    squared, squared_reset, count = 0.0, 0.0, 0
    scale = weights.config.max_output
    with torch.no_grad():
        for features, supports, targets in sequences:
            squared += float((((policy(features, supports, form) - targets) / scale) ** 2).sum())
            squared_reset += float((((reset(features, supports, form) - targets) / scale) ** 2).sum())
            count += int(targets.numel())
    cert = certify(weights)
    mse, mse_reset = squared / count, squared_reset / count
    instantaneous = _contraction(policy, sequences, FilterForm.INSTANTANEOUS, seed, contraction_steps)
    delayed = _contraction(policy, sequences, FilterForm.DELAYED, seed, contraction_steps)
    delayed.pop("trajectories")
    return {
        "diss": [layer.diss for layer in cert.layers],
        "diss_tight": cert.diss_tight_values,
        "certified_diss": cert.diss,
        "certified_by": cert.diss_bound,
        "contraction": instantaneous,
        "contraction_delayed": delayed,
        "memory": {
            "mse": mse,
            "mse_state_reset_every_step": mse_reset,
            "reset_error_ratio": mse_reset / mse if mse > 0 else None,
        },
        "trajectories": instantaneous.pop("trajectories"),
    }


def _contraction(
    policy: GGNNPolicy,
    sequences: list[tuple[torch.Tensor, ...]],
    form: FilterForm,
    seed: int,
    contraction_steps: int,
) -> dict[str, Any]:
    """The gap between two copies of the team in ``form`` and its per-step rate (the one estimator,
    stability/measured.py, from the gap after the first step as the probe sees it)."""
    generator = torch.Generator().manual_seed(seed)
    gaps: list[np.ndarray] = []
    with torch.no_grad():
        for features, supports, _targets in sequences:
            batch, steps, agents, _ = features.shape
            state = policy.initial_state(batch, agents, form)
            other = policy.initial_state(batch, agents, form)
            other.states = [
                torch.rand(x.shape, generator=generator, dtype=x.dtype) * 2 - 1 for x in other.states
            ]
            horizon = min(steps, contraction_steps)
            gap = np.empty((batch, horizon + 1))
            gap[:, 0] = _gap(state.states, other.states)
            for t in range(horizon):
                _, state = policy.step(state, features[:, t], supports[:, t], form)
                _, other = policy.step(other, features[:, t], supports[:, t], form)
                gap[:, t + 1] = _gap(state.states, other.states)
            gaps.append(gap)
    horizon = min(g.shape[1] for g in gaps)
    gap_all = np.concatenate([g[:, :horizon] for g in gaps])
    median_gap = np.median(gap_all, axis=0)
    return {
        "form": form.value,
        "initial_gap": float(median_gap[0]),
        "gap_at_step": {str(t): float(median_gap[t]) for t in CHECKPOINTS if t < len(median_gap)},
        "rate_per_step": contraction_rate(median_gap[1:]),
        "worst_rate_per_step": contraction_rate(np.max(gap_all, axis=0)[1:]),
        "trajectories": int(gap_all.shape[0]),
    }


def _gap(a: list[torch.Tensor], b: list[torch.Tensor]) -> np.ndarray:
    """Per batch entry, ‖x − x′‖∞ over agents, features and layers."""
    per_layer = [(x - y).abs().flatten(1).max(dim=1).values for x, y in zip(a, b, strict=True)]
    return torch.stack(per_layer).max(dim=0).values.numpy()
