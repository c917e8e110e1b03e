"""The paper's Theorem 2 as printed is not a bound: a layer it certifies whose trajectories part.

The printed 𝒜_δ charges the state filter A_S with ‖S̄‖∞ although A_S(x) = Σ_k S^k x A_k reaches
‖S‖∞^K; ours (standard and tight) charge every tap its power. The layer below keeps only tap 2 of
A, a forget gate held open by its bias, and no input: on two nodes joined by an edge, the
random-walk Laplacian doubles an alternating signal, so S² quadruples it.
"""

from __future__ import annotations

import numpy as np

from swarm_runtime.model.config import ModelConfig
from swarm_runtime.model.numpy_ggnn import InstantaneousSwarm
from swarm_runtime.model.support import SupportKind
from swarm_runtime.model.weights import ModelWeights, expected_shapes
from swarm_runtime.stability.certificate import (
    certify,
    filter_gain,
    printed_certificate,
    stacked_row_sum_norm,
)

A_TAP2 = 0.4
GATE_BIAS = 10.0


def _counterexample() -> ModelWeights:
    config = ModelConfig(
        input_features=2,
        output_features=1,
        max_output=1.0,
        encoder_hidden=[],
        encoder_output=1,
        ggnn_features=[1],
        taps=2,
        support=SupportKind.RANDOM_WALK_LAPLACIAN,
        output_filter_features=1,
        readout_hidden=[],
    )
    tensors = {name: np.zeros(shape) for name, shape in expected_shapes(config).items()}
    tensors["ggnn.0.A"][2, 0, 0] = A_TAP2
    tensors["ggnn.0.b_hat"][0] = GATE_BIAS
    return ModelWeights(config=config, tensors=tensors)


def _one_step_gain(weights: ModelWeights, x1: np.ndarray, x2: np.ndarray) -> float:
    adjacency = np.array([[0.0, 1.0], [1.0, 0.0]])
    features = np.zeros((2, 2))
    after = []
    for x in (x1, x2):
        swarm = InstantaneousSwarm(weights, num_agents=2)
        swarm.states = [x.reshape(2, 1).copy()]
        swarm.step(features, adjacency)
        after.append(swarm.states[0])
    return float(np.abs(after[0] - after[1]).max() / np.abs(x1 - x2).max())


def test_the_printed_theorem_2_certifies_a_layer_whose_trajectories_part() -> None:
    weights = _counterexample()
    printed = printed_certificate(weights)[0]
    sigma = 1.0 / (1.0 + np.exp(-GATE_BIAS))
    # By hand: ‖S̄‖∞ = 2, every other filter zero, so 𝒜_δ = σ(b̂) · 2 · 0.4.
    np.testing.assert_allclose(printed.diss, sigma * 2 * A_TAP2, rtol=1e-12)
    assert printed.diss < 1.0  # the printed condition holds
    x1 = np.array([1e-4, -1e-4])  # an alternating pair around 0, where tanh' ≈ 1
    x2 = -x1
    gain = _one_step_gain(weights, x1, x2)
    assert gain > 1.5 > printed.diss  # ≈ σ(b̂) · 4 · 0.4: the two states move apart
    cert = certify(weights)
    # Ours are bounds: the tight one is met within tanh' of 1, the standard one is above it.
    assert cert.layers[0].diss >= gain and cert.tight_layers[0].diss >= gain
    np.testing.assert_allclose(cert.tight_layers[0].diss, sigma * 4 * A_TAP2, rtol=1e-12)
    assert gain > 0.999 * cert.tight_layers[0].diss
    assert not cert.diss


def test_the_printed_tap_norm_is_the_row_sum_of_the_stored_taps() -> None:
    taps = np.zeros((3, 3, 1))
    taps[0, :, 0] = [0.1, 0.2, 0.3]  # three inputs into one output feature
    # As printed: the largest row sum of the stacked taps, 0.3; on a row vector x the output
    # x·H_0 can reach 0.1 + 0.2 + 0.3 = 0.6 with ‖x‖∞ = 1, the column sum ours charges.
    assert stacked_row_sum_norm(taps) == 0.3
    np.testing.assert_allclose(filter_gain(taps), 0.6, rtol=1e-12)
    x = np.ones(3)
    np.testing.assert_allclose(x @ taps[0], [0.6], rtol=1e-12)
