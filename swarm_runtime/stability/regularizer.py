"""The paper's stability regularizer Π (Sect. VI), differentiable in torch.

Π = Σ_i ρ₋ min(0, 𝒜_δ,i − 1 − ε) + ρ₊ max(0, 𝒜_δ,i − 1 − ε)

With 0 < ρ₋ ≪ ρ₊, layers above the hinge are pushed down hard and layers below
keep a small pull toward faster contraction. A negative ε puts the hinge below 1,
so a trained model is certified with margin.
"""

from __future__ import annotations

import torch
from pydantic import Field
from torch import Tensor

from swarm_runtime.config import FrozenModel
from swarm_runtime.model.support import filter_support_norm_bound
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.stability.certificate import layer_constants


class RegularizerConfig(FrozenModel):
    """Weights of Π; the paper uses ρ₊ = 1, ρ₋ = 0.01."""

    rho_plus: float = Field(default=1.0, ge=0, description="Weight ρ₊ on layers whose 𝒜_δ is above 1 + ε.")
    rho_minus: float = Field(default=0.01, ge=0, description="Weight ρ₋ on layers below the hinge.")
    epsilon: float = Field(default=0.0, description="Hinge offset ε; negative values certify with margin.")


def layer_diss(policy: GGNNPolicy) -> list[Tensor]:
    """𝒜_δ of every GGNN layer, as differentiable scalars."""
    cfg = policy.config
    degree = cfg.certificate_max_degree if cfg.support.needs_max_degree else None
    s_norm = filter_support_norm_bound(cfg.support, degree, cfg.taps)
    return [
        layer_constants(policy.layer_params(i), s_norm, torch.sigmoid)["diss"]
        for i in range(len(cfg.ggnn_features))
    ]


def stability_penalty(policy: GGNNPolicy, config: RegularizerConfig) -> Tensor:
    """Π summed over the layers of ``policy``."""
    total = torch.zeros((), dtype=policy.param("output.b_y").dtype)
    for diss in layer_diss(policy):
        excess = diss - 1.0 - config.epsilon
        total = (
            total
            + config.rho_minus * torch.clamp(excess, max=0.0)
            + config.rho_plus * torch.clamp(excess, min=0.0)
        )
    return total
