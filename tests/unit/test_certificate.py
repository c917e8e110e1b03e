"""Certificates: the norms are true bounds, the JSON has the promised shape, Π has a useful gradient."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from swarm_runtime.model.config import ModelConfig
from swarm_runtime.model.support import filter_support_norm_bound, support_matrix
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import random_weights
from swarm_runtime.stability.certificate import certify, filter_gain
from swarm_runtime.stability.regularizer import RegularizerConfig, layer_diss, stability_penalty


def test_gain_of_a_column_is_its_absolute_sum() -> None:
    """H = [[1], [1]] maps x = (1, 1) to 2: the gain is the column sum, not the row sum."""
    h = np.array([[[1.0], [1.0]]])
    assert filter_gain(h) == 2.0
    x = np.array([[1.0, 1.0]])
    assert np.abs(x @ h[0]).max() == 2.0


def test_filter_bound_holds_on_random_filters_and_graphs() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        n, g, f, k = (int(v) for v in rng.integers(2, 8, size=4))
        upper = np.triu(rng.random((n, n)) < 0.5, 1)
        adj = (upper | upper.T).astype(float)
        s = support_matrix(adj, "random_walk_laplacian")
        taps = rng.normal(size=(k + 1, g, f))
        x = rng.uniform(-1, 1, (n, g))
        y = sum(np.linalg.matrix_power(s, j) @ x @ taps[j] for j in range(k + 1))
        bound = (
            filter_support_norm_bound("random_walk_laplacian", None, k) * filter_gain(taps) * np.abs(x).max()
        )
        assert np.abs(y).max() <= bound + 1e-9


def test_certificate_summary_has_the_documented_keys(small_architecture: ModelConfig) -> None:
    cert = certify(random_weights(small_architecture, seed=0))
    summary = cert.summary()
    assert set(summary) == {
        "support",
        "max_degree",
        "layers",
        "tight_layers",
        "iss",
        "diss",
        "diss_bound",
        "diss_standard",
    }
    assert summary["support"] == "random_walk_laplacian" and summary["max_degree"] is None
    assert [layer["layer"] for layer in summary["layers"]] == [0, 1]
    assert set(summary["layers"][0]) == {"layer", "sigma_q_hat", "sigma_q_tilde", "S_norm", "iss", "diss"}
    assert summary["layers"][0]["S_norm"] == pytest.approx(1 + 2 + 4)
    for layer in cert.layers:
        assert 0.5 < layer.sigma_q_hat < 1 and layer.diss >= layer.iss


def test_degree_dependent_support_uses_the_assumed_degree(small_architecture: ModelConfig) -> None:
    config = small_architecture.replace(**{"support": "laplacian", "certificate_max_degree": 3})
    cert = certify(random_weights(config, seed=0))
    assert cert.layers[0].S_norm == pytest.approx(1 + 6 + 36)
    wider = certify(random_weights(config, seed=0), max_degree=10)
    assert wider.layers[0].diss > cert.layers[0].diss


def test_torch_and_numpy_certificates_agree(small_architecture: ModelConfig) -> None:
    policy = GGNNPolicy(small_architecture, seed=1).double()
    cert = certify(policy.to_weights())
    torch_values = [float(v.detach()) for v in layer_diss(policy)]
    np.testing.assert_allclose(torch_values, [c.diss for c in cert.layers], rtol=1e-12)


def test_penalty_is_piecewise_as_in_the_paper(small_architecture: ModelConfig) -> None:
    policy = GGNNPolicy(small_architecture, seed=1).double()
    diss = [float(v.detach()) for v in layer_diss(policy)]
    cfg = RegularizerConfig(rho_plus=1.0, rho_minus=0.01, epsilon=0.1)
    expected = sum(0.01 * min(0.0, d - 1.1) + 1.0 * max(0.0, d - 1.1) for d in diss)
    assert float(stability_penalty(policy, cfg).detach()) == pytest.approx(expected)


def test_gradient_step_on_penalty_lowers_diss_above_one(small_architecture: ModelConfig) -> None:
    policy = GGNNPolicy(small_architecture, seed=1).double()
    before = [float(v.detach()) for v in layer_diss(policy)]
    assert max(before) > 1.0
    optimizer = torch.optim.SGD(policy.parameters(), lr=1e-3)
    optimizer.zero_grad()
    stability_penalty(policy, RegularizerConfig()).backward()
    optimizer.step()
    after = [float(v.detach()) for v in layer_diss(policy)]
    for b, a in zip(before, after, strict=True):
        if b > 1.0:
            assert a < b


def test_penalty_on_both_sides_of_its_hinge(small_architecture: ModelConfig) -> None:
    """Layer 0 below the hinge, layer 1 above it: Π = ρ₋(𝒜₀ − 1 − ε) + ρ₊(𝒜₁ − 1 − ε), and a
    gradient step lowers both (the ρ₋ term pulls a certified layer toward faster contraction)."""
    policy = GGNNPolicy(small_architecture, seed=1).double()
    with torch.no_grad():
        for name in ("A", "A_hat", "A_tilde", "B", "B_hat", "B_tilde"):
            policy.param(f"ggnn.0.{name}").mul_(0.01)
    diss = [float(v.detach()) for v in layer_diss(policy)]
    cfg = RegularizerConfig(rho_plus=1.0, rho_minus=0.01, epsilon=-0.05)
    assert diss[0] < 0.95 < diss[1]
    value = float(stability_penalty(policy, cfg).detach())
    assert value == pytest.approx(0.01 * (diss[0] - 0.95) + 1.0 * (diss[1] - 0.95))
    optimizer = torch.optim.SGD(policy.parameters(), lr=1e-2)
    optimizer.zero_grad()
    stability_penalty(policy, cfg).backward()
    below = policy.param("ggnn.0.A").grad
    assert below is not None and float(below.abs().sum()) > 0  # the layer below still gets a gradient
    optimizer.step()
    after = [float(v.detach()) for v in layer_diss(policy)]
    assert after[0] < diss[0] and after[1] < diss[1]
    zero_minus = RegularizerConfig(rho_plus=1.0, rho_minus=0.0, epsilon=-0.05)
    assert float(stability_penalty(policy, zero_minus).detach()) == pytest.approx(max(0.0, after[1] - 0.95))
