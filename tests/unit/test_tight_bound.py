"""The per-tap, per-feature δISS bound (docs/stability.md): true, never looser than the standard
one, and caught when tightened or loosened.

An adversarial search (Adam on states, inputs and graph weights of the support kind) looks for
the largest one-step gain ‖x₁⁺ − x₂⁺‖∞ / ‖x₁ − x₂‖∞ of one layer (same input and graph), on the
shipped models and on random ones; it must never exceed the layer's tight 𝒜_δ, while a bound
without its gate terms is exceeded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import SupportKind, support_matrix, support_norm_bound
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelWeights, load_weights, random_weights
from swarm_runtime.stability.certificate import (
    certify,
    feature_gains,
    layer_constants,
    tight_layer_constants,
)
from swarm_runtime.tasks.flocking import paper_architecture

MODELS = Path(__file__).resolve().parents[2] / "models"
NAMES = ("A", "B", "A_hat", "B_hat", "A_tilde", "B_tilde")


def sigmoid(z: object) -> object:
    return 1.0 / (1.0 + np.exp(-np.asarray(z, dtype=np.float64)))


def layer_step(p: dict[str, torch.Tensor], x: torch.Tensor, u: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """One instantaneous GGNN layer step, x (N, F), u (N, G), S (N, N): the recurrence's formula."""

    def filt(taps: torch.Tensor, signal: torch.Tensor) -> torch.Tensor:
        out, shifted = signal @ taps[0], signal
        for k in range(1, taps.shape[0]):
            shifted = s @ shifted
            out = out + shifted @ taps[k]
        return out

    q_hat = torch.sigmoid(filt(p["A_hat"], x) + filt(p["B_hat"], u) + p["b_hat"])
    q_tilde = torch.sigmoid(filt(p["A_tilde"], x) + filt(p["B_tilde"], u) + p["b_tilde"])
    return torch.tanh(q_hat * filt(p["A"], x) + q_tilde * filt(p["B"], u) + p["b"])


def test_the_formula_is_the_librarys_layer() -> None:
    weights = random_weights(paper_architecture().replace(ggnn_features=[6], encoder_output=4), seed=3)
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    rng = np.random.default_rng(0)
    upper = np.triu(rng.random((5, 5)) < 0.5, 1)
    support = torch.from_numpy(support_matrix((upper | upper.T).astype(float), weights.config.support))
    x = torch.from_numpy(rng.uniform(-1, 1, (1, 5, 6)))
    u = torch.from_numpy(rng.uniform(-1, 1, (1, 5, 4)))
    state = policy.initial_state(1, 5, FilterForm.INSTANTANEOUS)
    state.states[0] = x
    _, after = policy.core_step(state, u, support[None], FilterForm.INSTANTANEOUS)
    params = {k: torch.from_numpy(v) for k, v in weights.layer(0).items()}
    torch.testing.assert_close(after.states[0][0], layer_step(params, x[0], u[0], support))


def adversarial_gain(
    weights: ModelWeights, layer: int, seed: int, nodes: int = 5, steps: int = 150, restarts: int = 3
) -> float:
    """The largest one-step δ-gain of ``layer`` Adam finds (same input and graph for both states)."""
    cfg = weights.config
    params = {k: torch.from_numpy(v) for k, v in weights.layer(layer).items()}
    f, g = params["A"].shape[-1], params["B"].shape[1]
    kind, degree = cfg.support, cfg.certificate_max_degree
    best = 0.0
    for restart in range(restarts):
        gen = torch.Generator().manual_seed(seed * 101 + restart)
        theta = [torch.randn(nodes, f, generator=gen, dtype=torch.float64) * 2 for _ in range(2)]
        delta = torch.randn(nodes, f, generator=gen, dtype=torch.float64) * 0.1
        omega = torch.randn(nodes, g, generator=gen, dtype=torch.float64) * 2
        edges = torch.randn(nodes, nodes, generator=gen, dtype=torch.float64)
        variables = [theta[0], delta, omega, edges]
        for v in variables:
            v.requires_grad_(True)
        optimizer = torch.optim.Adam(variables, lr=0.05)
        if kind is SupportKind.RANDOM_WALK_LAPLACIAN:
            mask = 1.0 - torch.eye(nodes, dtype=torch.float64)  # any weighted graph
        else:  # a fixed graph of degree ≤ Δ, edge weights in [0, 1]: ‖S‖∞ within the assumed bound
            ring = torch.zeros(nodes, nodes, dtype=torch.float64)
            for i in range(nodes):
                for j in (i - 1, i + 1):
                    ring[i, j % nodes] = 1.0
            mask = ring if degree is not None and degree >= 2 else torch.zeros_like(ring)
        for _ in range(steps):
            x1 = torch.tanh(theta[0])
            x2 = torch.clamp(x1 + delta, -1.0, 1.0)
            u = torch.tanh(omega)
            w = torch.sigmoid(edges) * mask
            w = (w + w.T) / 2
            d = w.sum(dim=1)
            if kind is SupportKind.RANDOM_WALK_LAPLACIAN:
                s = torch.eye(nodes, dtype=torch.float64) - w / torch.clamp(d, min=1e-9)[:, None]
            elif kind is SupportKind.LAPLACIAN:
                s = torch.diag(d) - w
            elif kind is SupportKind.ADJACENCY:
                s = w
            else:
                root = torch.clamp(d, min=1e-9).rsqrt()
                s = torch.eye(nodes, dtype=torch.float64) - root[:, None] * w * root[None, :]
            dx = (x1 - x2).abs().max()
            gap = (layer_step(params, x1, u, s) - layer_step(params, x2, u, s)).abs().max()
            gain = gap / torch.clamp(dx, min=1e-12)
            if dx > 1e-9:
                best = max(best, float(gain.detach()))
            optimizer.zero_grad()
            (-torch.log(gain + 1e-300)).backward()
            optimizer.step()
    return best


SHIPPED = sorted(p.name for p in MODELS.glob("*sggnn*.safetensors"))
# Seed 0 of every certified arm by default; its seeds 1 and 2 (the same formula on other weights)
# with the slow tests, for the default suite's time.
SHIPPED_PARAMS = [pytest.param(name, marks=pytest.mark.slow) if "_seed" in name else name for name in SHIPPED]


@pytest.mark.parametrize("name", SHIPPED_PARAMS)
def test_no_one_step_gain_of_a_shipped_sggnn_exceeds_its_tight_bound(name: str) -> None:
    weights = load_weights(MODELS / name)
    cert = certify(weights)
    for i, tight in enumerate(cert.tight_layers):
        found = adversarial_gain(weights, i, seed=i, steps=60, restarts=2)
        assert 0 < found <= tight.diss * (1 + 1e-9), (name, i, found, tight.diss)


def scaled(seed: int, target: float, kind: SupportKind) -> ModelWeights:
    """A random one-layer model whose tight 𝒜_δ is ``target`` (linear in A and Ã together)."""
    rng = np.random.default_rng(seed)
    config = paper_architecture().replace(
        encoder_hidden=[],
        encoder_output=int(rng.integers(1, 4)),
        ggnn_features=[int(rng.integers(1, 5))],
        taps=int(rng.integers(1, 3)),
        support=kind,
        certificate_max_degree=2,
        readout_hidden=[],
    )
    weights = random_weights(config, seed=seed, gain=float(rng.uniform(0.5, 3.0)))
    tensors = dict(weights.tensors)
    shift = support_norm_bound(kind, 2)
    current = float(tight_layer_constants(weights.layer(0), shift, sigmoid)["diss"])
    for name in ("A", "A_tilde"):
        tensors[f"ggnn.0.{name}"] = tensors[f"ggnn.0.{name}"] * (target / current)
    return ModelWeights(config=config, tensors=tensors)


# the Laplacian case with the slow tests (the default suite's time): its shipped models run by default
@pytest.mark.parametrize(
    "kind", [SupportKind.RANDOM_WALK_LAPLACIAN, pytest.param(SupportKind.LAPLACIAN, marks=pytest.mark.slow)]
)
def test_no_one_step_gain_of_a_random_layer_exceeds_its_tight_bound_and_a_gateless_bound_is_exceeded(
    kind: SupportKind,
) -> None:
    exceeded_gateless = exceeded_halved = 0
    shift = support_norm_bound(kind, 2)
    for seed in range(6):
        weights = scaled(seed, 0.9, kind)
        tight = certify(weights).tight_layers[0]
        assert tight.diss == pytest.approx(0.9)
        found = adversarial_gain(weights, 0, seed)
        assert found <= tight.diss * (1 + 1e-9), (seed, found, tight.diss)
        # "tightened" formulas: without the gates' ¼ γ(A)γ(Â) + ¼ γ(B)γ(Ã) terms (𝒜 of Theorem 1),
        # and with s = ‖S‖∞ / 2 (tap k charged 2⁻ᵏ of its gain)
        exceeded_gateless += found > tight.iss * (1 + 1e-9)
        halved = float(tight_layer_constants(weights.layer(0), shift / 2, sigmoid)["diss"])
        exceeded_halved += found > halved * (1 + 1e-9)
    assert exceeded_gateless > 0, "the search cannot even beat a bound without the gate terms"
    assert exceeded_halved > 0, "the search cannot beat a bound with half the shift norm"


weights_seeds = st.integers(min_value=0, max_value=2**31 - 1)


@settings(max_examples=60, deadline=None)
@given(seed=weights_seeds, kind=st.sampled_from(list(SupportKind)), taps=st.integers(0, 3))
def test_the_tight_bound_is_never_looser_than_the_standard_one(
    seed: int, kind: SupportKind, taps: int
) -> None:
    config = paper_architecture().replace(
        encoder_hidden=[], ggnn_features=[3, 2], taps=taps, support=kind, certificate_max_degree=5
    )
    cert = certify(random_weights(config, seed=seed, gain=2.0))
    for standard, tight in zip(cert.layers, cert.tight_layers, strict=True):
        for field in ("sigma_q_hat", "sigma_q_tilde", "iss", "diss", "input_gain", "input_gain_delta"):
            assert getattr(tight, field) <= getattr(standard, field) * (1 + 1e-12), field
    assert cert.diss or not cert.diss_standard  # certified by the standard bound ⇒ by the tight one


def test_a_hand_computed_layer() -> None:
    """One feature, K = 1, random-walk support (s = 2): every term by hand; a loosened or tightened
    formula (the max over taps charged to every tap, a missing ¼ term, s¹ read as s⁰) differs."""
    layer = {
        "A": np.array([[[0.5]], [[0.1]]]),  # tap 0 (own state) 0.5, tap 1 0.1
        "B": np.array([[[0.2]], [[0.0]]]),
        "A_hat": np.array([[[0.3]], [[0.0]]]),
        "B_hat": np.array([[[0.0]], [[0.1]]]),
        "A_tilde": np.array([[[0.0]], [[0.2]]]),
        "B_tilde": np.array([[[0.1]], [[0.0]]]),
        "b": np.array([0.05]),
        "b_hat": np.array([-0.2]),
        "b_tilde": np.array([0.1]),
    }
    g_a, g_b = 0.5 + 2 * 0.1, 0.2
    g_ah, g_bh, g_at, g_bt = 0.3, 2 * 0.1, 2 * 0.2, 0.1
    q_hat = 1 / (1 + np.exp(-(g_ah + g_bh + 0.2)))
    q_tilde = 1 / (1 + np.exp(-(g_at + g_bt + 0.1)))
    constants = tight_layer_constants(layer, 2.0, sigmoid)
    assert float(constants["diss"]) == pytest.approx(q_hat * g_a + 0.25 * g_a * g_ah + 0.25 * g_b * g_at)
    assert float(constants["iss"]) == pytest.approx(q_hat * g_a)
    assert float(constants["input_gain_delta"]) == pytest.approx(
        q_tilde * g_b + 0.25 * g_a * g_bh + 0.25 * g_b * g_bt
    )
    np.testing.assert_allclose(feature_gains(layer["A"], 2.0), [g_a])
    # the standard bound charges both taps with the largest (0.5) and ‖S̄_1‖ = 1 + 2: 0.5·3 = 1.5 > 0.7
    standard = layer_constants(layer, 3.0, sigmoid)
    assert float(standard["diss"]) > float(constants["diss"]) * 1.5


def test_features_are_bounded_apart() -> None:
    """Two output features, each large in a different filter: the per-feature bound takes the max
    of their sums, below the sum of their maxima (the per-tap bound alone)."""
    zero = np.zeros((1, 2, 2))
    layer = {name: zero.copy() for name in NAMES}
    layer["A"] = np.array([[[0.6, 0.0], [0.0, 0.0]]])  # feature 0 keeps state
    layer["A_hat"] = np.array([[[0.0, 0.0], [0.0, 2.0]]])  # feature 1's gate is state-driven
    layer.update(b=np.zeros(2), b_hat=np.zeros(2), b_tilde=np.zeros(2))
    constants = tight_layer_constants(layer, 2.0, sigmoid)
    q0 = 1 / (1 + np.exp(-0.0))  # feature 0's gate sees nothing: σ(0)
    assert float(constants["diss"]) == pytest.approx(q0 * 0.6)  # feature 1 contributes 0·… only


def test_a_layer_that_keeps_its_state_is_certified_by_the_tight_bound_only() -> None:
    """Tap 0 (the agent's own state) of gain 0.8 behind an open gate: the standard bound charges it
    ‖S̄_2‖∞ = 7 times and refuses the layer; the tight bound charges it once and certifies it, and
    the layer does keep its state: a uniform state decays by about 0.8 a step, not 0.01."""
    zero = np.zeros((3, 1, 1))
    layer = {name: zero.copy() for name in NAMES}
    layer["A"] = np.array([[[0.8]], [[0.0]], [[0.0]]])
    layer["B"] = np.array([[[0.1]], [[0.0]], [[0.0]]])
    layer.update(b=np.zeros(1), b_hat=np.array([3.0]), b_tilde=np.zeros(1))
    tight = tight_layer_constants(layer, 2.0, sigmoid)
    standard = layer_constants(layer, 7.0, sigmoid)
    assert float(tight["diss"]) < 1 < float(standard["diss"])
    params = {k: torch.from_numpy(v) for k, v in layer.items()}
    x = torch.full((4, 1), 0.5, dtype=torch.float64)
    u = torch.zeros(4, 1, dtype=torch.float64)
    ring = np.roll(np.eye(4), 1, axis=1) + np.roll(np.eye(4), -1, axis=1)
    support = torch.from_numpy(support_matrix(ring, SupportKind.RANDOM_WALK_LAPLACIAN))
    after = layer_step(params, x, u, support)
    assert 0.7 < float(after.abs().max() / x.abs().max()) <= float(tight["diss"]) + 1e-12
