"""Certificates computed from the weights: σ_q̂, σ_q̃, ‖S̄_K‖∞, 𝒜 (Thm. 1), 𝒜_δ (Thm. 2).

Norm conventions (derived in docs/stability.md):

- A signal x ∈ R^{N×F} is measured by its largest absolute entry, ‖x‖∞ = max |x_if|;
  tanh keeps the state in [−1, 1] and the encoder's tanh keeps ‖u‖∞ ≤ 1.
- A filter tap H_k ∈ R^{G×F} acts on row vectors, so its gain in that norm is the
  largest over output features f of Σ_g |H_k[g, f]|, i.e. ‖H_kᵀ‖∞ (not the row
  sum of H_k as stored).
- For the filter H_S(x) = Σ_k S^k x H_k: |y_if| ≤ ‖x‖∞ Σ_k ‖S^k‖∞ ‖H_kᵀ‖∞
  ≤ ‖x‖∞ · ‖S̄_K‖∞ · ‖H‖, with ‖S̄_K‖∞ = Σ_k ‖S‖∞^k bounding ‖[I, S, …, S^K]‖∞ and
  ‖H‖ = max_k ‖H_kᵀ‖∞. Every product below uses those two factors.

Two bounds are computed from the same weights (docs/stability.md, "A per-tap, per-feature
bound"): the *standard* one above, the paper's proof made a true bound, and the *tight* one,
which charges each tap k with its own gain ‖S‖∞^k ‖H_kᵀ‖∞ and keeps every output feature f apart
until the last step: 𝒜_δ = max_f [σ_q̂,f γ_f(A) + ¼ γ_f(A) γ_f(Â) + ¼ γ_f(B) γ_f(Ã)] with
γ_f(H) = Σ_k ‖S‖∞^k Σ_g |H_k[g, f]|. It is never looser, and lets tap 0 (the agent's own state)
carry memory while the layer stays certified.

The formula functions take either NumPy arrays or torch tensors, so the
certificate printed by ``swarm certify`` and the regularizer Π minimized during
training are the same arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from pydantic import Field

from swarm_runtime.config import FrozenModel
from swarm_runtime.model.support import SupportKind, filter_support_norm_bound, support_norm_bound
from swarm_runtime.model.weights import ModelWeights


def _exact_max(values: Any) -> Any:
    return values.max()


def filter_gain(taps: Any, maximum: Callable[[Any], Any] = _exact_max) -> Any:
    """‖H‖ = max over taps k and output features f of Σ_g |H_k[g, f]|; taps shape (K+1, G, F)."""
    return maximum(abs(taps).sum(axis=1))


def bias_gain(bias: Any, maximum: Callable[[Any], Any] = _exact_max) -> Any:
    """‖b‖∞ of a bias broadcast to every node: its largest absolute entry."""
    return maximum(abs(bias))


def layer_constants(
    layer: Mapping[str, Any],
    support_norm: float,
    sigmoid: Callable[[Any], Any],
    maximum: Callable[[Any], Any] = _exact_max,
) -> dict[str, Any]:
    """σ_q̂, σ_q̃, 𝒜, ℬ, 𝒜_δ and ℬ_δ of one layer (the paper's eqs. 9–10, Thms. 1–2).

    ``layer`` maps the short names A, B, A_hat, … to arrays or tensors;
    ``support_norm`` is ‖S̄_K‖∞. ``maximum`` replaces every max by another function
    (the regularizer passes a smooth upper bound of it). Returns arrays/tensors of the
    same kind.
    """
    s = support_norm
    names = ("A", "B", "A_hat", "B_hat", "A_tilde", "B_tilde")
    g = {name: filter_gain(layer[name], maximum) for name in names}
    sigma_q_hat = sigmoid(s * (g["A_hat"] + g["B_hat"]) + bias_gain(layer["b_hat"], maximum))
    sigma_q_tilde = sigmoid(s * (g["A_tilde"] + g["B_tilde"]) + bias_gain(layer["b_tilde"], maximum))
    iss = sigma_q_hat * s * g["A"]
    input_gain = sigma_q_tilde * s * g["B"]
    diss = (
        sigma_q_hat * s * g["A"] + 0.25 * s * s * g["A_hat"] * g["A"] + 0.25 * s * s * g["A_tilde"] * g["B"]
    )
    input_gain_delta = (
        sigma_q_tilde * s * g["B"] + 0.25 * s * s * g["B_hat"] * g["A"] + 0.25 * s * s * g["B_tilde"] * g["B"]
    )
    # 𝒲 of the proof of Thm. 2: what multiplies ‖S_K1 − S_K2‖∞ when the two trajectories see
    # different graphs (with ‖x‖∞, ‖u‖∞ ≤ 1): each filter difference gives its gain once.
    graph_gain = (
        sigma_q_hat * g["A"]
        + 0.25 * s * g["A"] * (g["A_hat"] + g["B_hat"])
        + sigma_q_tilde * g["B"]
        + 0.25 * s * g["B"] * (g["A_tilde"] + g["B_tilde"])
    )
    return {
        "sigma_q_hat": sigma_q_hat,
        "sigma_q_tilde": sigma_q_tilde,
        "iss": iss,
        "input_gain": input_gain,
        "diss": diss,
        "input_gain_delta": input_gain_delta,
        "graph_gain": graph_gain,
        "bias_gain": bias_gain(layer["b"], maximum),
    }


def feature_gains(taps: Any, shift_norm: float) -> Any:
    """γ_f(H) = Σ_k s^k Σ_g |H_k[g, f]| per output feature f (taps (K+1, G, F); s bounds ‖S‖∞):
    what one filter can make of an input of largest entry 1, at feature f."""
    per_tap = abs(taps).sum(axis=1)  # (K+1, F)
    total = per_tap[0]
    for k in range(1, per_tap.shape[0]):
        total = total + (shift_norm**k) * per_tap[k]
    return total


def tight_layer_constants(
    layer: Mapping[str, Any],
    shift_norm: float,
    sigmoid: Callable[[Any], Any],
    maximum: Callable[[Any], Any] = _exact_max,
) -> dict[str, Any]:
    """The same constants as :func:`layer_constants` by the per-tap, per-feature bound.

    ``shift_norm`` is s ≥ ‖S‖∞ (not ‖S̄_K‖∞); ``sigmoid`` is applied elementwise. Per output
    feature f (docs/stability.md): |q̂_f| ≤ σ_q̂,f = σ(γ_f(Â) + γ_f(B̂) + |b̂_f|), likewise σ_q̃,f;
    |A_S(x)_f| ≤ γ_f(A) for ‖x‖∞ ≤ 1, |Δ A_S(x)_f| ≤ γ_f(A) ‖Δx‖∞, and σ' ≤ ¼. Every constant is
    the max over f of that feature's bound, so each is at most the standard one.
    """
    g = {
        name: feature_gains(layer[name], shift_norm)
        for name in ("A", "B", "A_hat", "B_hat", "A_tilde", "B_tilde")
    }
    q_hat = sigmoid(g["A_hat"] + g["B_hat"] + abs(layer["b_hat"]))
    q_tilde = sigmoid(g["A_tilde"] + g["B_tilde"] + abs(layer["b_tilde"]))
    diss = q_hat * g["A"] + 0.25 * g["A"] * g["A_hat"] + 0.25 * g["B"] * g["A_tilde"]
    input_gain_delta = q_tilde * g["B"] + 0.25 * g["A"] * g["B_hat"] + 0.25 * g["B"] * g["B_tilde"]
    return {
        "sigma_q_hat": maximum(q_hat),
        "sigma_q_tilde": maximum(q_tilde),
        "iss": maximum(q_hat * g["A"]),
        "input_gain": maximum(q_tilde * g["B"]),
        "diss": maximum(diss),
        "input_gain_delta": maximum(input_gain_delta),
        "bias_gain": bias_gain(layer["b"], maximum),
    }


def _np_sigmoid(z: Any) -> Any:
    if np.ndim(z):
        return 1.0 / (1.0 + np.exp(-np.asarray(z, dtype=np.float64)))
    return 1.0 / (1.0 + math.exp(-float(z)))


class LayerCertificate(FrozenModel):
    """Stability constants of one GGNN layer."""

    layer: int = Field(description="0-based layer index.")
    sigma_q_hat: float = Field(description="Bound σ_q̂ on the state (forget) gate, eq. (9).")
    sigma_q_tilde: float = Field(description="Bound σ_q̃ on the input gate, eq. (10).")
    S_norm: float = Field(description="‖S̄_K‖∞, bound on ‖[I, S, …, S^K]‖∞ for the support kind.")
    iss: float = Field(description="𝒜 of Theorem 1; the layer is ISS when 𝒜 < 1.")
    diss: float = Field(description="𝒜_δ of Theorem 2; the layer is δISS when 𝒜_δ < 1.")
    input_gain: float = Field(description="ℬ = σ_q̃ ‖S̄_K‖∞ ‖B‖, the input gain in the ISS bound.")
    input_gain_delta: float = Field(description="ℬ_δ, the input-difference gain in the δISS bound.")
    graph_gain: float = Field(
        description="𝒲, the gain on ‖S_K1 − S_K2‖∞ (two graph sequences) in the δISS bound."
    )
    bias_gain: float = Field(description="‖b‖∞ of the state bias.")

    @property
    def is_iss(self) -> bool:
        """Theorem 1 holds (strictly: at 𝒜 = 1 the proof's (1 − 𝒜)⁻¹ is undefined)."""
        return self.iss < 1.0

    @property
    def is_diss(self) -> bool:
        """Theorem 2 holds."""
        return self.diss < 1.0


class ModelCertificate(FrozenModel):
    """Certificate of a deep GGNN: per-layer constants and the verdicts of Theorems 3–4."""

    support: SupportKind = Field(description="Support kind the bounds were computed for.")
    max_degree: int | None = Field(description="Maximum degree assumed by the support bound, if any.")
    taps: int = Field(description="Filter length K.")
    layers: list[LayerCertificate] = Field(description="One entry per GGNN layer: the standard bound.")
    tight_layers: list[LayerCertificate] = Field(
        default_factory=list,
        description="One entry per GGNN layer: the per-tap, per-feature bound (never above the standard).",
    )

    def _bounds(self) -> list[tuple[LayerCertificate, LayerCertificate]]:
        return list(zip(self.layers, self.tight_layers or self.layers, strict=True))

    @property
    def iss(self) -> bool:
        """Theorem 3: the deep network is ISS if every layer is (by either bound: both are true)."""
        return all(a.is_iss or b.is_iss for a, b in self._bounds())

    @property
    def diss(self) -> bool:
        """Theorem 4: the deep network is δISS if every layer is (by either bound: both are true)."""
        return all(a.is_diss or b.is_diss for a, b in self._bounds())

    @property
    def diss_standard(self) -> bool:
        """Theorem 4 by the standard bound alone."""
        return all(layer.is_diss for layer in self.layers)

    @property
    def diss_bound(self) -> str | None:
        """Which bound certifies δISS: "standard" (then the tight one does too), "tight", or None."""
        if self.diss_standard:
            return "standard"
        return "tight" if self.diss else None

    @property
    def diss_values(self) -> list[float]:
        """𝒜_δ per layer by the standard bound."""
        return [layer.diss for layer in self.layers]

    @property
    def diss_tight_values(self) -> list[float]:
        """𝒜_δ per layer by the tight bound."""
        return [layer.diss for layer in self.tight_layers]

    def verdict(self) -> str:
        """One line: δISS or not, and by which bound with its 𝒜_δ per layer."""
        standard = ", ".join(f"{v:.3g}" for v in self.diss_values)
        tight = ", ".join(f"{v:.3g}" for v in self.diss_tight_values)
        if self.diss_bound == "standard":
            return f"δISS (standard bound: A_δ = {standard}; tight: {tight})"
        if self.diss_bound == "tight":
            return f"δISS by the tight bound (A_δ = {tight}; standard: {standard})"
        return f"not δISS (tight bound: A_δ = {tight}; standard: {standard})"

    def summary(self) -> dict[str, Any]:
        """The JSON printed by ``swarm certify --json``."""
        return {
            "support": self.support.value,
            "max_degree": self.max_degree,
            "layers": [
                {
                    "layer": c.layer,
                    "sigma_q_hat": c.sigma_q_hat,
                    "sigma_q_tilde": c.sigma_q_tilde,
                    "S_norm": c.S_norm,
                    "iss": c.iss,
                    "diss": c.diss,
                }
                for c in self.layers
            ],
            "tight_layers": [
                {
                    "layer": c.layer,
                    "sigma_q_hat": c.sigma_q_hat,
                    "sigma_q_tilde": c.sigma_q_tilde,
                    "iss": c.iss,
                    "diss": c.diss,
                }
                for c in self.tight_layers
            ],
            "iss": self.iss,
            "diss": self.diss,
            "diss_bound": self.diss_bound,
            "diss_standard": self.diss_standard,
        }


def _assumed_support(
    weights: ModelWeights, support: SupportKind | str | None, max_degree: int | None
) -> tuple[SupportKind, int | None]:
    """The support kind a certificate is for and the maximum degree it assumes (None where the
    kind's norm does not depend on degree): the model's own unless given."""
    cfg = weights.config
    kind = SupportKind(support) if support is not None else cfg.support
    degree = max_degree if max_degree is not None else cfg.certificate_max_degree
    return kind, degree if kind.needs_max_degree else None


def certify(
    weights: ModelWeights, support: SupportKind | str | None = None, max_degree: int | None = None
) -> ModelCertificate:
    """Certificate of a model, optionally for another support kind or assumed maximum degree."""
    cfg = weights.config
    kind, assumed = _assumed_support(weights, support, max_degree)
    s_norm = filter_support_norm_bound(kind, assumed, cfg.taps)
    shift = support_norm_bound(kind, assumed)
    layers, tight = [], []
    for i in range(len(cfg.ggnn_features)):
        params = weights.layer(i)
        constants = {k: float(np.asarray(v)) for k, v in layer_constants(params, s_norm, _np_sigmoid).items()}
        layers.append(LayerCertificate(layer=i, S_norm=s_norm, **constants))
        per_tap = {
            k: float(np.asarray(v)) for k, v in tight_layer_constants(params, shift, _np_sigmoid).items()
        }
        # 𝒲 (two graph sequences) keeps the standard form: a true bound whatever σ_q̂ bounds it uses
        tight.append(LayerCertificate(layer=i, S_norm=s_norm, graph_gain=constants["graph_gain"], **per_tap))
    return ModelCertificate(
        support=kind, max_degree=assumed, taps=cfg.taps, layers=layers, tight_layers=tight
    )


class PrintedLayerConstants(FrozenModel):
    """Theorems 1–2 of one layer exactly as the paper prints them (not a bound: docs/stability.md)."""

    layer: int = Field(description="0-based layer index.")
    sigma_q_hat: float = Field(description="σ_q̂ of eq. (9): σ(‖S_K‖∞(‖Â‖∞ + ‖B̂‖∞) + ‖b̂‖∞).")
    sigma_q_tilde: float = Field(description="σ_q̃ of eq. (10), likewise with Ã, B̃, b̃.")
    iss: float = Field(description="𝒜 = σ_q̂ ‖S_K‖∞ ‖A‖∞ (Thm. 1 as printed).")
    diss: float = Field(
        description="𝒜_δ = σ_q̂ ‖S̄‖∞ ‖A‖∞ + ¼ ‖S̄‖∞² ‖Â‖∞ ‖A‖∞ + ¼ ‖S̄‖∞² ‖Ã‖∞ ‖B‖∞ (Thm. 2 as printed)."
    )


def stacked_row_sum_norm(taps: Any) -> Any:
    """‖[H_0, …, H_K]ᵀ‖∞ as the paper writes it: the induced ∞-norm of the taps stacked as rows,
    i.e. the largest over taps k and input features g of Σ_f |H_k[g, f]| (taps (K+1, G, F))."""
    return abs(taps).sum(axis=2).max()


def printed_layer_constants(
    layer: Mapping[str, Any], shift_norm: float, filter_norm: float
) -> dict[str, float]:
    """The paper's printed σ_q̂, σ_q̃, 𝒜 and 𝒜_δ: ``shift_norm`` is ‖S̄‖∞ (a bound on ‖S‖∞ over
    graphs), ``filter_norm`` ‖S_K‖∞ = Σ_k ‖S̄‖∞^k, every tap norm :func:`stacked_row_sum_norm`.

    Two steps of its proof do not hold in this model's convention (row vectors, y = Σ_k S^k x H_k):
    the δISS first term charges the state filter with ‖S̄‖∞ although A_S sums K+1 taps S^k x A_k,
    and a tap's gain on a row vector is its column sum, not its row sum. So a layer can satisfy
    the printed 𝒜_δ < 1 while two of its trajectories move apart (tests/unit/test_printed_theorem.py).
    """
    g = {
        name: float(stacked_row_sum_norm(np.asarray(layer[name])))
        for name in ("A", "B", "A_hat", "B_hat", "A_tilde", "B_tilde")
    }
    b_hat = float(bias_gain(np.asarray(layer["b_hat"])))
    b_tilde = float(bias_gain(np.asarray(layer["b_tilde"])))
    sigma_q_hat = float(_np_sigmoid(filter_norm * (g["A_hat"] + g["B_hat"]) + b_hat))
    sigma_q_tilde = float(_np_sigmoid(filter_norm * (g["A_tilde"] + g["B_tilde"]) + b_tilde))
    s = shift_norm
    return {
        "sigma_q_hat": sigma_q_hat,
        "sigma_q_tilde": sigma_q_tilde,
        "iss": sigma_q_hat * filter_norm * g["A"],
        "diss": sigma_q_hat * s * g["A"]
        + 0.25 * s * s * g["A_hat"] * g["A"]
        + 0.25 * s * s * g["A_tilde"] * g["B"],
    }


def printed_certificate(
    weights: ModelWeights, support: SupportKind | str | None = None, max_degree: int | None = None
) -> list[PrintedLayerConstants]:
    """Per layer, the paper's printed Thms. 1–2 for the model (same support and degree rules as
    :func:`certify`); shown by ``swarm certify --paper`` beside ours, never used to certify."""
    cfg = weights.config
    kind, assumed = _assumed_support(weights, support, max_degree)
    shift = support_norm_bound(kind, assumed)
    filter_norm = filter_support_norm_bound(kind, assumed, cfg.taps)
    return [
        PrintedLayerConstants(layer=i, **printed_layer_constants(weights.layer(i), shift, filter_norm))
        for i in range(len(cfg.ggnn_features))
    ]
