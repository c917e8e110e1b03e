"""The paper's stability regularizer Π (Sect. VI), differentiable in torch.

Π = Σ_i ρ₋ min(0, 𝒜_δ,i − 1 − ε) + ρ₊ max(0, 𝒜_δ,i − 1 − ε)

with 𝒜_δ,i of the standard bound, or of the per-tap, per-feature one (``bound: tight``: Π_tight,
the same hinge and weights).

With 0 < ρ₋ ≪ ρ₊, layers above the hinge are pushed down hard and layers below
keep a small pull toward faster contraction. A negative ε puts the hinge below 1,
so a trained model is certified with margin.

Smooth maximum. Every norm in 𝒜_δ is a maximum (over output features and taps),
whose gradient reaches one column at a time. Under Adam, which moves every
parameter at about the learning rate whatever its gradient's size, the other
columns then grow with the imitation loss faster than Π can shrink the largest,
and 𝒜_δ climbs (measured: 1.2 → 28 in four epochs). With
``smooth_max_temperature`` τ > 0 each max is replaced by τ·log Σ exp(v/τ), which
is never below the max: every column near the top receives gradient, and a
penalized value below the hinge still implies the exact certificate below it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
from pydantic import Field
from torch import Tensor

from swarm_runtime.config import FrozenModel
from swarm_runtime.model.support import filter_support_norm_bound, support_norm_bound
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.stability.certificate import layer_constants, tight_layer_constants


class RegularizerConfig(FrozenModel):
    """Weights of Π; the paper uses ρ₊ = 1, ρ₋ = 0.01."""

    rho_plus: float = Field(default=1.0, ge=0, description="Weight ρ₊ on layers whose 𝒜_δ is above 1 + ε.")
    rho_minus: float = Field(default=0.01, ge=0, description="Weight ρ₋ on layers below the hinge.")
    epsilon: float = Field(default=0.0, description="Hinge offset ε; negative values certify with margin.")
    smooth_max_temperature: float = Field(
        default=0.0,
        ge=0,
        description=(
            "Relative temperature τ of the log-sum-exp upper bound used for every max, as a fraction "
            "of that max (0: the exact max of the paper; 0.02 overestimates it by at most 2 % × log n)."
        ),
    )
    bound: Literal["standard", "tight"] = Field(
        default="standard",
        description=(
            "Which 𝒜_δ Π penalizes: the standard bound (the paper's, made true), or the per-tap, "
            "per-feature one (Π_tight, docs/stability.md), which lets tap 0 keep memory while certified."
        ),
    )


def smooth_maximum(relative_temperature: float) -> Callable[[Tensor], Tensor]:
    """τ·logsumexp(v/τ) with τ = relative_temperature · max(v): an upper bound of max(v)
    within τ·log(len v), with gradient on every entry near the top.

    The temperature follows the scale of the weights (a Laplacian model's are ~1e-3,
    a random-walk model's ~1e-1), so one setting fits every support.
    """

    def maximum(values: Tensor) -> Tensor:
        flat = values.flatten()
        tau = relative_temperature * flat.detach().max() + 1e-12
        return tau * torch.logsumexp(flat / tau, dim=0)

    return maximum


def layer_diss(
    policy: GGNNPolicy, smooth_max_temperature: float = 0.0, bound: str = "standard"
) -> list[Tensor]:
    """𝒜_δ of every GGNN layer by ``bound`` ("standard" or "tight"), as differentiable scalars
    (an upper bound of it when τ > 0)."""
    cfg = policy.config
    degree = cfg.certificate_max_degree if cfg.support.needs_max_degree else None
    constants_of: Callable[..., dict[str, Tensor]]
    if bound == "tight":
        norm, constants_of = support_norm_bound(cfg.support, degree), tight_layer_constants
    elif bound == "standard":
        norm, constants_of = filter_support_norm_bound(cfg.support, degree, cfg.taps), layer_constants
    else:
        raise ValueError(f"unknown bound {bound!r}")
    maximum = smooth_maximum(smooth_max_temperature) if smooth_max_temperature > 0 else None
    out = []
    for i in range(len(cfg.ggnn_features)):
        params = policy.layer_params(i)
        constants = (
            constants_of(params, norm, torch.sigmoid)
            if maximum is None
            else constants_of(params, norm, torch.sigmoid, maximum)
        )
        out.append(constants["diss"])
    return out


def stability_penalty(policy: GGNNPolicy, config: RegularizerConfig) -> Tensor:
    """Π summed over the layers of ``policy``."""
    total = torch.zeros((), dtype=policy.param("output.b_y").dtype)
    for diss in layer_diss(policy, config.smooth_max_temperature, config.bound):
        excess = diss - 1.0 - config.epsilon
        total = (
            total
            + config.rho_minus * torch.clamp(excess, max=0.0)
            + config.rho_plus * torch.clamp(excess, min=0.0)
        )
    return total
