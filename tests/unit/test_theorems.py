"""The theorems hold in our code where their bounds bite, and a wrong constant is caught.

Each trial draws a random GGNN (one or two layers), rescales every layer so that 𝒜 (or 𝒜_δ)
hits a target below 1, and steps the library's own torch layers (``core_step``) on random
time-varying graphs with inputs near ‖u‖∞ = 1, from random states in [−1, 1].

- ISS (Thms. 1, 3): per layer and step, ‖x⁺‖∞ ≤ 𝒜 ‖x‖∞ + ℬ ‖u‖∞ + ‖b‖∞ (u: the layer's
  input, the previous layer's new state in a stack; with the unit-delayed filter, the largest
  over the K + 1 steps its delay lines hold), and over time (instantaneous filter)
  ‖x(t)‖∞ ≤ 𝒜ᵗ‖x(0)‖∞ + (1 − 𝒜ᵗ)/(1 − 𝒜)(ℬ max‖u‖∞ + ‖b‖∞). B and b are scaled so that this bound is below 1
  (where tanh does not already give it) in most checked steps; the tests assert that share.
- δISS (Thms. 2, 4): two trajectories with different initial states, *different inputs* and
  *different graph sequences*: per layer and step ‖Δx⁺‖∞ ≤ 𝒜_δ ‖Δx‖∞ + ℬ_δ ‖Δu‖∞ + 𝒲 ΔS
  with ΔS = Σ_k ‖S₁ᵏ − S₂ᵏ‖∞ (instantaneous filter); for the unit-delayed filter the state and
  input differences are the largest over the K + 1 steps the delay lines hold (same graphs).
- Tightness (observed / bound) is recorded; a deliberately wrong constant (‖S̄_K‖∞ halved)
  makes the same checks fail.

A short run is part of the default suite; ``-m slow`` runs ≥ 10⁴ trials of each theorem.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import (
    SupportKind,
    filter_support_norm_bound,
    support_matrix,
    support_norm_bound,
)
from swarm_runtime.model.torch_ggnn import GGNNPolicy, RecurrentState
from swarm_runtime.model.weights import ModelWeights, random_weights
from swarm_runtime.stability.certificate import (
    LayerCertificate,
    certify,
    layer_constants,
    tight_layer_constants,
)
from swarm_runtime.tasks.flocking import paper_architecture

BATCH = 8  # trajectories per drawn network: each hypothesis example is 8 trials
STEPS = 25
TOL = 1e-10
MAX_DEGREE = 7


@dataclass
class Trial:
    policy: GGNNPolicy
    weights: ModelWeights
    supports: torch.Tensor  # (STEPS, BATCH, N, N)
    inputs: torch.Tensor  # (STEPS, BATCH, N, G), ‖u‖∞ ≤ 1
    form: FilterForm


def draw_network(
    seed: int,
    target: float,
    which: str,
    layers: int = 1,
    input_scale: float = 1.0,
    s_norm_factor: float = 1.0,
    bound: str = "standard",
) -> tuple[ModelWeights, list[LayerCertificate]]:
    """A random network whose every layer has 𝒜 (which='iss') or 𝒜_δ (which='diss') = ``target``.

    With ``input_scale`` < 1 (ISS), B and b are rescaled so that ℬ and ‖b‖∞ are each
    ``input_scale`` · (1 − 𝒜): the bound's fixed point (ℬ + ‖b‖∞)/(1 − 𝒜) is then
    2 · ``input_scale`` < 1, where tanh alone would not give the bound. ``s_norm_factor``
    scales the ‖S̄_K‖∞ used for the rescaling (1: the true constant; 0.5: a wrong one).
    ``bound`` "tight" rescales by the per-tap, per-feature constants (with s = ‖S‖∞ scaled by
    ``s_norm_factor``) and returns those layers: each of them is linear in the same weights.
    """
    rng = np.random.default_rng(seed)
    kind = list(SupportKind)[seed % 4]
    widths = [int(rng.integers(1, 7)) for _ in range(layers)]
    config = paper_architecture().replace(
        **{
            "encoder_hidden": [],
            "encoder_output": int(rng.integers(1, 6)),
            "ggnn_features": widths,
            "taps": int(rng.integers(0, 4)),
            "support": kind,
            "certificate_max_degree": MAX_DEGREE,
            "output_filter_features": 2,
            "readout_hidden": [],
        }
    )
    weights = random_weights(config, seed=seed, gain=float(rng.uniform(0.5, 3.0)))
    tensors = dict(weights.tensors)
    if bound == "tight":
        s_norm = support_norm_bound(kind, MAX_DEGREE) * s_norm_factor

        def constants_of(params: dict[str, np.ndarray]) -> dict[str, object]:
            return tight_layer_constants(params, s_norm, _vector_sigmoid)
    else:
        s_norm = filter_support_norm_bound(kind, MAX_DEGREE, config.taps) * s_norm_factor

        def constants_of(params: dict[str, np.ndarray]) -> dict[str, object]:
            return layer_constants(params, s_norm, _sigmoid)

    for layer in range(layers):
        params = {name: tensors[f"ggnn.{layer}.{name}"] for name in weights.layer(layer)}
        if input_scale < 1:
            constants = constants_of(params)
            # ℬ is linear in B (σ_q̃ depends on B̃, not B) and ‖b‖∞ in b
            for name, gain in (("B", "input_gain"), ("b", "bias_gain")):
                key = f"ggnn.{layer}.{name}"
                tensors[key] = tensors[key] * (input_scale * (1 - target) / float(constants[gain]))
            params = {name: tensors[f"ggnn.{layer}.{name}"] for name in weights.layer(layer)}
        current = float(constants_of(params)[which])  # type: ignore[arg-type]
        # 𝒜 is linear in A; 𝒜_δ is linear in (A, Ã) scaled together (σ_q̂ depends on neither).
        factor = target / current
        tensors[f"ggnn.{layer}.A"] = tensors[f"ggnn.{layer}.A"] * factor
        if which == "diss":
            tensors[f"ggnn.{layer}.A_tilde"] = tensors[f"ggnn.{layer}.A_tilde"] * factor
    weights = ModelWeights(config=config, tensors=tensors)
    cert = certify(weights)
    return weights, cert.tight_layers if bound == "tight" else cert.layers


def _sigmoid(z: float) -> float:
    return float(1.0 / (1.0 + np.exp(-z)))


def _vector_sigmoid(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z))


def graphs(rng: np.random.Generator, n: int, kind: SupportKind) -> np.ndarray:
    """(STEPS, BATCH, N, N) supports of random symmetric graphs (degree ≤ 7)."""
    upper = np.triu(rng.random((STEPS, BATCH, n, n)) < rng.uniform(0.1, 1.0), 1)
    return support_matrix((upper | np.swapaxes(upper, -1, -2)).astype(float), kind)


def make_trial(weights: ModelWeights, seed: int, form: FilterForm, n: int | None = None) -> Trial:
    rng = np.random.default_rng(seed + 1)
    n = int(rng.integers(2, MAX_DEGREE + 2)) if n is None else n
    g = weights.config.encoder_output
    # near ‖u‖∞ = 1: the bounds assume ‖u‖∞ ≤ 1, so that is where they are tightest
    inputs = rng.uniform(-1, 1, (STEPS, BATCH, n, g)) * rng.uniform(0.9, 1.0)
    return Trial(
        policy=GGNNPolicy.from_weights(weights, dtype=torch.float64),
        weights=weights,
        supports=torch.from_numpy(graphs(rng, n, weights.config.support)),
        inputs=torch.from_numpy(inputs),
        form=form,
    )


def variant(trial: Trial, seed: int, other_graphs: bool) -> Trial:
    """Another input sequence (and, if asked, other graphs) of the same size."""
    rng = np.random.default_rng(seed + 11)
    inputs = np.clip(trial.inputs.numpy() + rng.uniform(-0.3, 0.3, trial.inputs.shape), -1, 1)
    supports = trial.supports
    if other_graphs:
        supports = torch.from_numpy(graphs(rng, trial.supports.shape[-1], trial.weights.config.support))
    return Trial(trial.policy, trial.weights, supports, torch.from_numpy(inputs), trial.form)


def run_states(trial: Trial, x0: list[torch.Tensor]) -> list[list[torch.Tensor]]:
    """States of every layer at t = 0..STEPS from x0 (one (BATCH, N, F) per layer)."""
    state = trial.policy.initial_state(BATCH, x0[0].shape[1], trial.form)
    state = RecurrentState(states=list(x0), previous_taps=state.previous_taps)
    states = [list(x0)]
    with torch.no_grad():
        for t in range(STEPS):
            _, state = trial.policy.core_step(state, trial.inputs[t], trial.supports[t], trial.form)
            states.append(list(state.states))
    return states


def initial_states(trial: Trial, seed: int) -> list[torch.Tensor]:
    rng = np.random.default_rng(seed + 2)
    n = trial.supports.shape[-1]
    return [torch.from_numpy(rng.uniform(-1, 1, (BATCH, n, f))) for f in trial.weights.config.ggnn_features]


def norm(x: torch.Tensor) -> torch.Tensor:
    """‖x‖∞ per batch entry."""
    return x.abs().amax(dim=(-2, -1))


def support_difference(a: torch.Tensor, b: torch.Tensor, taps: int) -> torch.Tensor:
    """Σ_{k=1..K} ‖S₁ᵏ − S₂ᵏ‖∞ per batch entry (row-sum norm)."""
    total = torch.zeros(a.shape[0], dtype=a.dtype)
    pa, pb = torch.eye(a.shape[-1], dtype=a.dtype), torch.eye(b.shape[-1], dtype=b.dtype)
    for _ in range(taps):
        pa, pb = a @ pa, b @ pb
        total = total + (pa - pb).abs().sum(dim=-1).amax(dim=-1)
    return total


@dataclass
class Check:
    """Violations of a bound, and how close the observations came to it."""

    violations: int = 0
    checked: int = 0
    below_one: int = 0
    tightest: float = 0.0

    def add(self, observed: torch.Tensor, bound: torch.Tensor) -> None:
        self.violations += int((observed > bound + TOL).sum())
        self.checked += int(observed.numel())
        self.below_one += int((bound < 1.0).sum())
        informative = bound > 1e-12
        if informative.any():
            self.tightest = max(self.tightest, float((observed[informative] / bound[informative]).max()))


def iss_checks(trial: Trial, layers: list[LayerCertificate], seed: int) -> tuple[Check, Check]:
    """(per-step inequality of every layer, the iterated bound of the first layer)."""
    states = run_states(trial, initial_states(trial, seed))
    step, over_time = Check(), Check()
    window = trial.weights.config.taps if trial.form is FilterForm.DELAYED else 0
    for t in range(STEPS):
        span = range(max(0, t - window), t + 1)
        for i, layer in enumerate(layers):
            if i == 0:
                u = torch.stack([norm(trial.inputs[s]) for s in span]).amax(0)
            else:
                u = torch.stack([norm(states[s + 1][i - 1]) for s in span]).amax(0)
            x = torch.stack([norm(states[s][i]) for s in span]).amax(0)
            step.add(norm(states[t + 1][i]), layer.iss * x + layer.input_gain * u + layer.bias_gain)
    if trial.form is FilterForm.INSTANTANEOUS:  # with delay lines the window bound above is the theorem
        first = layers[0]
        a, offset = first.iss, first.input_gain * float(trial.inputs.abs().max()) + first.bias_gain
        x0 = norm(states[0][0])
        for t, x in enumerate(states):
            over_time.add(norm(x[0]), a**t * x0 + (1 - a**t) / (1 - a) * offset)
    return step, over_time


def diss_check(trial: Trial, other: Trial, layers: list[LayerCertificate], seed: int) -> Check:
    """Per layer and step: ‖Δx⁺‖ ≤ 𝒜_δ ‖Δx‖ + ℬ_δ ‖Δu‖ + 𝒲 ΔS (windows of K + 1 steps when delayed)."""
    s1 = run_states(trial, initial_states(trial, seed))
    s2 = run_states(other, initial_states(other, seed + 7))
    k = trial.weights.config.taps
    window = k if trial.form is FilterForm.DELAYED else 0
    check = Check()
    for t in range(STEPS):
        span = range(max(0, t - window), t + 1)
        graph = support_difference(trial.supports[t], other.supports[t], k)
        for i, layer in enumerate(layers):
            if i == 0:
                du = torch.stack([norm(trial.inputs[s] - other.inputs[s]) for s in span]).amax(0)
            else:
                du = torch.stack([norm(s1[s + 1][i - 1] - s2[s + 1][i - 1]) for s in span]).amax(0)
            dx = torch.stack([norm(s1[s][i] - s2[s][i]) for s in span]).amax(0)
            bound = layer.diss * dx + layer.input_gain_delta * du + layer.graph_gain * graph
            check.add(norm(s1[t + 1][i] - s2[t + 1][i]), bound)
    return check


seeds = st.integers(min_value=0, max_value=2**31 - 1)
targets = st.floats(min_value=0.05, max_value=0.99)
forms = st.sampled_from(list(FilterForm))
depths = st.sampled_from([1, 2])


def check_iss(
    seed: int, target: float, form: FilterForm, depth: int, bound: str = "standard"
) -> tuple[Check, Check]:
    weights, layers = draw_network(seed, target, "iss", depth, input_scale=0.2, bound=bound)
    assert all(layer.iss == pytest.approx(target) for layer in layers)
    step, over_time = iss_checks(make_trial(weights, seed, form), layers, seed)
    assert step.violations == 0 and over_time.violations == 0
    return step, over_time


def check_diss(seed: int, target: float, form: FilterForm, depth: int, bound: str = "standard") -> Check:
    weights, layers = draw_network(seed, target, "diss", depth, bound=bound)
    assert all(layer.diss == pytest.approx(target) for layer in layers)
    trial = make_trial(weights, seed, form)
    # different graphs only for the instantaneous filter (the delayed bound takes the same graphs)
    other = variant(trial, seed, other_graphs=form is FilterForm.INSTANTANEOUS)
    check = diss_check(trial, other, layers, seed)
    assert check.violations == 0
    return check


SHORT = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LONG = settings(max_examples=1300, deadline=None, suppress_health_check=[HealthCheck.too_slow])  # ×8 ≥ 10⁴


@SHORT
@given(seed=seeds, target=targets, form=forms, depth=depths)
def test_iss_bounds_hold(seed: int, target: float, form: FilterForm, depth: int) -> None:
    check_iss(seed, target, form, depth)


@SHORT
@given(seed=seeds, target=targets, form=forms, depth=depths)
def test_the_tight_iss_bounds_hold(seed: int, target: float, form: FilterForm, depth: int) -> None:
    check_iss(seed, target, form, depth, bound="tight")


@SHORT
@given(seed=seeds, target=targets, form=forms, depth=depths)
def test_the_tight_diss_bound_holds_with_different_inputs_and_graphs(
    seed: int, target: float, form: FilterForm, depth: int
) -> None:
    check_diss(seed, target, form, depth, bound="tight")


@SHORT
@given(seed=seeds, target=targets, form=forms, depth=depths)
def test_diss_bound_holds_with_different_inputs_and_graphs(
    seed: int, target: float, form: FilterForm, depth: int
) -> None:
    check_diss(seed, target, form, depth)


@pytest.mark.slow
@LONG
@given(seed=seeds, target=targets, form=forms, depth=depths)
def test_iss_bounds_hold_ten_thousand_trials(seed: int, target: float, form: FilterForm, depth: int) -> None:
    check_iss(seed, target, form, depth)


@pytest.mark.slow
@LONG
@given(seed=seeds, target=targets, form=forms, depth=depths)
def test_diss_bound_holds_ten_thousand_trials(seed: int, target: float, form: FilterForm, depth: int) -> None:
    check_diss(seed, target, form, depth)


def test_the_iss_bound_bites_where_it_is_checked() -> None:
    """Below 1 in most checked steps (where tanh alone would not give it), and nearly reached."""
    step_total, time_total = Check(), Check()
    for seed in range(24):
        for form in FilterForm:
            step, over_time = check_iss(seed, 0.9, form, depth=1 + seed % 2)
            for total, part in ((step_total, step), (time_total, over_time)):
                total.checked += part.checked
                total.below_one += part.below_one
                total.tightest = max(total.tightest, part.tightest)
    assert step_total.below_one / step_total.checked > 0.9
    assert time_total.checked > 0 and time_total.below_one / time_total.checked > 0.9
    assert step_total.tightest > 0.3  # observed / bound: the one-step bound is not vacuous


def test_the_diss_bound_is_reached_within_a_factor() -> None:
    tightest = max(
        check_diss(seed, 0.95, form, depth=1).tightest for seed in range(12) for form in FilterForm
    )
    assert 0.05 < tightest <= 1.0 + TOL


def contraction_violations(weights: ModelWeights, claimed: float, seed: int, bound: str = "standard") -> int:
    """Steps where two trajectories (same inputs and graphs) contract by less than ``claimed``."""
    trial = make_trial(weights, seed, FilterForm.INSTANTANEOUS)
    cert = certify(weights)
    own = cert.tight_layers if bound == "tight" else cert.layers
    layers = [layer.model_copy(update={"diss": claimed}) for layer in own]
    return diss_check(trial, trial, layers, seed).violations


def test_a_halved_support_norm_is_caught() -> None:
    """Networks rescaled with ‖S̄_K‖∞ / 2 (a wrong constant) to a claimed 𝒜_δ = 0.95 contract
    slower than claimed; rescaled with the true constant, the same networks never do."""
    wrong = right = 0
    for seed in range(16):
        weights, _ = draw_network(4 * seed + 3, 0.95, "diss", s_norm_factor=0.5)  # adjacency support
        wrong += contraction_violations(weights, 0.95, seed)
        weights, _ = draw_network(4 * seed + 3, 0.95, "diss")
        right += contraction_violations(weights, 0.95, seed)
    assert wrong > 0 and right == 0


def test_a_halved_shift_norm_in_the_tight_bound_is_caught() -> None:
    """The same check for the per-tap, per-feature bound: with s = 0.3 ‖S‖∞ (each tap k charged
    0.3ᵏ of its gain) the networks contract slower than claimed; with the true s, never. (s/2 stays
    inside this bound's slack on random trajectories; the adversarial search of
    test_tight_bound.py catches it.)"""
    wrong = right = 0
    for seed in range(16):
        weights, _ = draw_network(4 * seed + 3, 0.95, "diss", s_norm_factor=0.3, bound="tight")
        wrong += contraction_violations(weights, 0.95, seed, bound="tight")
        weights, _ = draw_network(4 * seed + 3, 0.95, "diss", bound="tight")
        right += contraction_violations(weights, 0.95, seed, bound="tight")
    assert wrong > 0 and right == 0


def first_step_gap(
    seed: int, other_inputs: bool, other_graphs: bool
) -> tuple[torch.Tensor, LayerCertificate, torch.Tensor, torch.Tensor]:
    """‖Δx(1)‖ of two runs from the same state, with other inputs or graphs; the layer, ‖Δu‖, ΔS."""
    weights, layers = draw_network(seed, 0.9, "diss")
    trial = make_trial(weights, seed, FilterForm.INSTANTANEOUS)
    other = variant(trial, seed, other_graphs=other_graphs)
    if not other_inputs:
        other = Trial(other.policy, other.weights, other.supports, trial.inputs, other.form)
    x0 = initial_states(trial, seed)
    gap = norm(run_states(trial, x0)[1][0] - run_states(other, x0)[1][0])
    du = norm(trial.inputs[0] - other.inputs[0])
    ds = support_difference(trial.supports[0], other.supports[0], weights.config.taps)
    return gap, layers[0], du, ds


def test_the_input_and_graph_terms_are_what_bounds_the_gap_from_equal_states() -> None:
    """From the same state, Δx(1) comes from Δu or ΔS alone: 𝒜_δ·0 does not cover it, ℬ_δ‖Δu‖
    (resp. 𝒲ΔS) does; so a bound that dropped either term would be caught."""
    for seed in range(8):
        gap, layer, du, ds = first_step_gap(seed, other_inputs=True, other_graphs=False)
        assert (gap > 1e-6).all() and (ds == 0).all()
        assert (gap <= layer.input_gain_delta * du + TOL).all()
        if seed % 4 == 1:  # random-walk Laplacian: graphs change the filters
            gap, layer, du, ds = first_step_gap(seed, other_inputs=False, other_graphs=True)
            assert (du == 0).all() and (gap[ds > 0] > 1e-9).all()
            assert (gap <= layer.graph_gain * ds + TOL).all()
