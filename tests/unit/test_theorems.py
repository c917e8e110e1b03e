"""The theorems hold in our code: property-based checks of the ISS and δISS bounds.

Each trial draws a random GGNN layer, rescales it so that 𝒜 (or 𝒜_δ) hits a
target below 1, and steps the library's own torch layer (``core_step``) on random
time-varying graphs with inputs ‖u‖∞ ≤ 1, from random initial states in [−1, 1].

- ISS (Thm. 1): ‖x(t)‖∞ ≤ 𝒜ᵗ‖x(0)‖∞ + (1 − 𝒜ᵗ)/(1 − 𝒜) (ℬ max‖u‖∞ + ‖b‖∞).
- δISS (Thm. 2), same inputs and graphs, two initial states:
  ‖Δx(t+1)‖∞ ≤ 𝒜_δ ‖Δx(t)‖∞ (instantaneous filter) and
  ‖Δx(t+1)‖∞ ≤ 𝒜_δ max_{0≤k≤K} ‖Δx(t−k)‖∞ (unit-delayed filter, Sect. V).

A short run is part of the default suite; ``-m slow`` runs ≥ 10⁴ trials.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm_runtime.model.config import FilterForm, flocking_default_architecture
from swarm_runtime.model.support import SupportKind, support_matrix
from swarm_runtime.model.torch_ggnn import GGNNPolicy, RecurrentState
from swarm_runtime.model.weights import ModelWeights, random_weights
from swarm_runtime.stability.certificate import certify

BATCH = 8  # trajectories per drawn network: each hypothesis example is 8 trials
STEPS = 25
TOL = 1e-10


@dataclass
class Trial:
    policy: GGNNPolicy
    weights: ModelWeights
    supports: torch.Tensor  # (STEPS, BATCH, N, N)
    inputs: torch.Tensor  # (STEPS, BATCH, N, G), ‖u‖∞ ≤ 1
    form: FilterForm


def draw_layer(seed: int, target: float, which: str, scale_gates: float = 1.0) -> tuple[ModelWeights, float]:
    """One-layer network rescaled so that 𝒜 (which='iss') or 𝒜_δ (which='diss') equals ``target``."""
    rng = np.random.default_rng(seed)
    kind = list(SupportKind)[seed % 4]
    config = flocking_default_architecture().replace(
        **{
            "encoder_hidden": [],
            "encoder_output": int(rng.integers(1, 6)),
            "ggnn_features": [int(rng.integers(1, 7))],
            "taps": int(rng.integers(0, 4)),
            "support": kind,
            "certificate_max_degree": 7,
            "output_filter_features": 2,
            "readout_hidden": [],
        }
    )
    weights = random_weights(config, seed=seed, gain=float(rng.uniform(0.5, 3.0)))
    tensors = dict(weights.tensors)
    for name in ("A_hat", "B_hat", "A_tilde", "B_tilde", "b_hat", "b_tilde", "b"):
        tensors[f"ggnn.0.{name}"] = tensors[f"ggnn.0.{name}"] * scale_gates
    weights = ModelWeights(config=config, tensors=tensors)
    current = getattr(certify(weights).layers[0], which)
    # 𝒜 is linear in A; 𝒜_δ is linear in (A, Ã) scaled together (σ_q̂ depends on neither).
    factor = target / current
    tensors["ggnn.0.A"] = tensors["ggnn.0.A"] * factor
    if which == "diss":
        tensors["ggnn.0.A_tilde"] = tensors["ggnn.0.A_tilde"] * factor
    weights = ModelWeights(config=config, tensors=tensors)
    return weights, getattr(certify(weights).layers[0], which)


def make_trial(weights: ModelWeights, seed: int, form: FilterForm) -> Trial:
    """Random graphs with up to 8 nodes (degree ≤ 7, the certificate's assumption)."""
    rng = np.random.default_rng(seed + 1)
    n = int(rng.integers(2, 9))
    upper = np.triu(rng.random((STEPS, BATCH, n, n)) < rng.uniform(0.1, 1.0), 1)
    adjacency = (upper | np.swapaxes(upper, -1, -2)).astype(float)
    supports = support_matrix(adjacency, weights.config.support)
    g = weights.config.encoder_output
    inputs = rng.uniform(-1, 1, (STEPS, BATCH, n, g)) * rng.uniform(0, 1)
    return Trial(
        policy=GGNNPolicy.from_weights(weights, dtype=torch.float64),
        weights=weights,
        supports=torch.from_numpy(supports),
        inputs=torch.from_numpy(inputs),
        form=form,
    )


def run_states(trial: Trial, x0: torch.Tensor) -> list[torch.Tensor]:
    """States x(0..STEPS) of the single layer from x0 (BATCH, N, F)."""
    state = trial.policy.initial_state(x0.shape[0], x0.shape[1], trial.form)
    state = RecurrentState(states=[x0], previous_taps=state.previous_taps)
    states = [x0]
    with torch.no_grad():
        for t in range(STEPS):
            _, state = trial.policy.core_step(state, trial.inputs[t], trial.supports[t], trial.form)
            states.append(state.states[0])
    return states


def iss_violations(trial: Trial, x0: torch.Tensor) -> int:
    """Steps where ‖x(t)‖∞ exceeds the proof's ISS bound, summed over the batch."""
    layer = certify(trial.weights).layers[0]
    a, b_gain = layer.iss, layer.input_gain
    u_max = trial.inputs.abs().amax(dim=(0, 2, 3))
    offset = b_gain * u_max + layer.bias_gain
    states = run_states(trial, x0)
    x0_norm = x0.abs().amax(dim=(1, 2))
    violations = 0
    for t, x in enumerate(states):
        bound = a**t * x0_norm + (1 - a**t) / (1 - a) * offset
        violations += int((x.abs().amax(dim=(1, 2)) > bound + TOL).sum())
    return violations


def diss_violations(trial: Trial, x1: torch.Tensor, x2: torch.Tensor, a_delta: float) -> int:
    """Steps where two trajectories under the same inputs and graphs contract by less than 𝒜_δ."""
    d = [
        (p - q).abs().amax(dim=(1, 2))
        for p, q in zip(run_states(trial, x1), run_states(trial, x2), strict=True)
    ]
    window = trial.weights.config.taps if trial.form is FilterForm.DELAYED else 0
    violations = 0
    for t in range(STEPS):
        reference = torch.stack(d[max(0, t - window) : t + 1]).amax(dim=0)
        violations += int((d[t + 1] > a_delta * reference + TOL).sum())
    return violations


def initial_states(trial: Trial, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed + 2)
    n = trial.supports.shape[-1]
    f = trial.weights.config.ggnn_features[0]
    return torch.from_numpy(rng.uniform(-1, 1, (BATCH, n, f)))


seeds = st.integers(min_value=0, max_value=2**31 - 1)
targets = st.floats(min_value=0.05, max_value=0.99)
forms = st.sampled_from(list(FilterForm))


def check_iss(seed: int, target: float, form: FilterForm) -> None:
    weights, a = draw_layer(seed, target, "iss")
    assert a == pytest.approx(target)
    trial = make_trial(weights, seed, form)
    assert iss_violations(trial, initial_states(trial, seed)) == 0


def check_diss(seed: int, target: float, form: FilterForm) -> None:
    weights, a_delta = draw_layer(seed, target, "diss")
    assert a_delta == pytest.approx(target)
    trial = make_trial(weights, seed, form)
    x1, x2 = initial_states(trial, seed), initial_states(trial, seed + 7)
    assert diss_violations(trial, x1, x2, a_delta) == 0


SHORT = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LONG = settings(max_examples=1300, deadline=None, suppress_health_check=[HealthCheck.too_slow])  # ×8 ≥ 10⁴


@SHORT
@given(seed=seeds, target=targets, form=forms)
def test_iss_bound_holds(seed: int, target: float, form: FilterForm) -> None:
    check_iss(seed, target, form)


@SHORT
@given(seed=seeds, target=targets, form=forms)
def test_diss_contraction_holds(seed: int, target: float, form: FilterForm) -> None:
    check_diss(seed, target, form)


@pytest.mark.slow
@LONG
@given(seed=seeds, target=targets, form=forms)
def test_iss_bound_holds_ten_thousand_trials(seed: int, target: float, form: FilterForm) -> None:
    check_iss(seed, target, form)


@pytest.mark.slow
@LONG
@given(seed=seeds, target=targets, form=forms)
def test_diss_contraction_holds_ten_thousand_trials(seed: int, target: float, form: FilterForm) -> None:
    check_diss(seed, target, form)


def test_the_check_detects_a_network_that_does_not_contract() -> None:
    """With 𝒜_δ far above 1 the same contraction check reports violations, so it can fail."""
    total = 0
    for seed in range(5):
        weights, a_delta = draw_layer(seed * 4 + 1, 40.0, "diss")  # Laplacian support, strong state filter
        assert a_delta > 10
        trial = make_trial(weights, seed, FilterForm.INSTANTANEOUS)
        x1, x2 = initial_states(trial, seed), initial_states(trial, seed + 7)
        total += diss_violations(trial, x1, x2, 1.0)
    assert total > 0
