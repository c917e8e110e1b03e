"""Π's pieces against the certificate (stability/regularizer.py), the certificate's verdict and
summary, and the contraction estimator's boundaries (stability/measured.py): the rules the
mutation run of stability/ found no test of its own pinned."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from swarm_runtime.model.config import ModelConfig
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.stability.certificate import LayerCertificate, ModelCertificate, certify
from swarm_runtime.stability.measured import contraction_rate
from swarm_runtime.stability.regularizer import (
    RegularizerConfig,
    layer_diss,
    smooth_maximum,
    stability_penalty,
)


def values(tensors: list[torch.Tensor]) -> list[float]:
    return [float(t.detach()) for t in tensors]


def test_the_smooth_maximum_bounds_the_maximum_from_above_within_its_temperature() -> None:
    v = torch.tensor([0.5, 2.0, 1.9, -3.0, 0.0], dtype=torch.float64, requires_grad=True)
    got = smooth_maximum(0.05)(v)
    tau = 0.05 * 2.0 + 1e-12
    assert 2.0 <= float(got.detach()) <= 2.0 + tau * math.log(5)
    got.backward()
    assert v.grad is not None
    grad = v.grad.numpy()
    # the gradient is spread over the entries near the top, in their order, and sums to one
    assert grad[1] > grad[2] > grad[0] > grad[4] > grad[3] >= 0 and grad[2] > 0.1
    assert grad.sum() == pytest.approx(1.0)
    # of all-zero values too (the temperature never reaches zero, nor below)
    assert float(smooth_maximum(0.05)(torch.zeros(3, dtype=torch.float64))) > 0.0
    # a colder temperature comes closer to the maximum
    assert float(smooth_maximum(0.01)(v.detach())) < float(got.detach())


@pytest.mark.parametrize("support", ["random_walk_laplacian", "laplacian"])
def test_both_bounds_in_torch_are_the_certificates(small_architecture: ModelConfig, support: str) -> None:
    config = small_architecture.replace(support=support, certificate_max_degree=4)
    policy = GGNNPolicy(config, seed=2).double()
    cert = certify(policy.to_weights())
    np.testing.assert_allclose(values(layer_diss(policy)), cert.diss_values, rtol=1e-12)
    tight = values(layer_diss(policy, bound="tight"))
    np.testing.assert_allclose(tight, cert.diss_tight_values, rtol=1e-12)
    # with a smooth maximum, an upper bound of each, and close to it
    smooth = values(layer_diss(policy, smooth_max_temperature=0.02))
    assert all(e < s <= 1.2 * e for e, s in zip(cert.diss_values, smooth, strict=True))
    smooth_tight = values(layer_diss(policy, smooth_max_temperature=0.02, bound="tight"))
    assert all(e < s <= 1.2 * e for e, s in zip(tight, smooth_tight, strict=True))
    with pytest.raises(ValueError, match="unknown bound 'loose'"):
        layer_diss(policy, bound="loose")


def test_the_penalty_follows_the_bound_it_is_configured_with(small_architecture: ModelConfig) -> None:
    policy = GGNNPolicy(small_architecture, seed=1).double()
    for bound in ("standard", "tight"):
        config = RegularizerConfig(rho_plus=2.0, rho_minus=0.5, epsilon=-0.05, bound=bound)
        diss = values(layer_diss(policy, bound=bound))
        expected = sum(0.5 * min(0.0, d - 0.95) + 2.0 * max(0.0, d - 0.95) for d in diss)
        assert float(stability_penalty(policy, config).detach()) == pytest.approx(expected, rel=1e-12)
    assert stability_penalty(policy, RegularizerConfig()).dtype == torch.float64  # the policy's own


def layer(diss: float, iss: float = 0.5) -> LayerCertificate:
    return LayerCertificate(
        layer=0, sigma_q_hat=1.0, sigma_q_tilde=1.0, S_norm=7.0, iss=iss, diss=diss,
        input_gain=0.1, input_gain_delta=0.2, graph_gain=0.3, bias_gain=0.4,
    )  # fmt: skip


def certificate(standard: float, tight: float) -> ModelCertificate:
    return ModelCertificate(
        support="random_walk_laplacian",
        max_degree=None,
        taps=2,
        layers=[layer(standard)],
        tight_layers=[layer(tight)],
    )


@pytest.mark.parametrize(
    ("standard", "tight", "line", "bound"),
    [
        (0.5, 0.25, "δISS (standard bound: A_δ = 0.5; tight: 0.25)", "standard"),
        (1.5, 0.75, "δISS by the tight bound (A_δ = 0.75; standard: 1.5)", "tight"),
        (2.5, 1.25, "not δISS (tight bound: A_δ = 1.25; standard: 2.5)", None),
    ],
)
def test_the_verdict_names_the_bound_that_certifies(
    standard: float, tight: float, line: str, bound: str | None
) -> None:
    cert = certificate(standard, tight)
    assert cert.verdict() == line and cert.diss_bound == bound
    summary = cert.summary()
    assert summary["layers"] == [
        {"layer": 0, "sigma_q_hat": 1.0, "sigma_q_tilde": 1.0, "S_norm": 7.0, "iss": 0.5, "diss": standard}
    ]
    assert summary["tight_layers"] == [
        {"layer": 0, "sigma_q_hat": 1.0, "sigma_q_tilde": 1.0, "iss": 0.5, "diss": tight}
    ]
    assert (summary["support"], summary["max_degree"], summary["diss_bound"]) == (
        "random_walk_laplacian",
        None,
        bound,
    )
    assert (summary["iss"], summary["diss"], summary["diss_standard"]) == (
        True,
        bound is not None,
        bound == "standard",
    )


def test_the_contraction_rate_over_its_window_and_above_its_floor() -> None:
    gap = 0.5 ** np.arange(40, dtype=np.float64)
    assert contraction_rate(gap) == pytest.approx(0.5, rel=1e-12)  # over the first 25 steps
    assert contraction_rate(gap, window=3) == pytest.approx(0.5, rel=1e-12)
    # a gap that stops falling after the window does not count
    flat = gap.copy()
    flat[26:] = flat[25]
    assert contraction_rate(flat) == pytest.approx(0.5, rel=1e-12)
    assert contraction_rate(flat, window=39) == pytest.approx((flat[39] / flat[0]) ** (1 / 39), rel=1e-12)
    # a gap at the floor is noise: the last usable step is the one before
    floored = np.array([1.0, 0.25, 1e-12, 1e-13])
    assert contraction_rate(floored) == pytest.approx(0.25, rel=1e-12)
    assert contraction_rate(np.array([1.0, 0.0, 0.0])) == 0.0  # gone at once
    assert contraction_rate(np.array([1e-12, 1e-13])) == 0.0  # nothing to contract
    assert contraction_rate(np.array([1e-12, 0.5, 0.25])) == 0.0  # a first gap at the floor is noise
    assert contraction_rate(np.array([1e-13, 1.0, 0.5])) == 0.0
    assert contraction_rate(np.array([1.0])) == 0.0  # no step after the first
    assert contraction_rate(np.array([1.0, 2.0, 4.0])) == pytest.approx(2.0)  # an expansion too
