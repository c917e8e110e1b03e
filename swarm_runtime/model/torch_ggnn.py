"""The GGNN in torch, batched over (trajectories × agents), for training and rollouts.

The recurrence is stepped once per time step with the state carried forward,
so a rollout or a training sequence costs O(T); nothing is recomputed from the
start of the history. Parameters use the same names, shapes and row-vector
convention as the safetensors file (docs/model-format.md), so export is a copy.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from swarm_runtime.model.config import FilterForm, ModelConfig
from swarm_runtime.model.weights import GATE_BIASES, GATE_FILTERS, ModelWeights, expected_shapes


@dataclass
class RecurrentState:
    """Everything the network carries from one step to the next, for a batch (B, N)."""

    states: list[Tensor]
    """x^i of every layer, (B, N, F_i)."""
    previous_taps: list[Tensor]
    """Unit-delayed form only: taps 0..K−1 of every signal at the previous step, (K, B, N, width)."""


@dataclass
class AgedState:
    """The delayed network with per-link ages: states and the taps of the last A+1 steps."""

    states: list[Tensor]
    """x^i of every layer, (B, N, F_i)."""
    history: list[list[Tensor]]
    """history[a]: taps 0..K−1 of every signal at step t−1−a, each (K, B, N, width); a = 0..A."""


def linear(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """x @ weight (+ bias) over any leading dims, as one 2-D product.

    A batched tensor times a matrix goes through a slower path in torch than the same rows
    as a 2-D matrix (measured 1.7× on the training shapes), and addmm fuses the bias.
    """
    rows = x.reshape(-1, x.shape[-1])
    out = torch.mm(rows, weight) if bias is None else torch.addmm(bias, rows, weight)
    return out.reshape(*x.shape[:-1], weight.shape[-1])


def _mlp_forward(h: Tensor, layers: nn.ParameterList, final: str) -> Tensor:
    n = len(layers) // 2
    for j in range(n):
        h = linear(h, layers[2 * j], layers[2 * j + 1])
        if j < n - 1:
            h = torch.relu(h)
        elif final == "tanh":
            h = torch.tanh(h)
    return h


class GGNNPolicy(nn.Module):
    """Encoder MLP → M GGNN layers → output graph filter → readout MLP (saturated)."""

    def __init__(self, config: ModelConfig, seed: int = 0, ggnn_init_gain: float = 1.0) -> None:
        """Uniform ±1/√fan_in initialization; GGNN filters and biases scaled by ``ggnn_init_gain``."""
        super().__init__()
        self.config = config
        shapes = expected_shapes(config)
        generator = torch.Generator().manual_seed(seed)

        def init(name: str, shape: tuple[int, ...]) -> nn.Parameter:
            if name.startswith("input."):  # data statistics, set from the training set, never trained
                start = torch.zeros(shape) if name == "input.shift" else torch.ones(shape)
                return nn.Parameter(start, requires_grad=False)
            fan_in = shape[-2] * shape[0] if len(shape) == 3 else shape[0]
            bound = 1.0 / float(np.sqrt(fan_in)) * (ggnn_init_gain if name.startswith("ggnn.") else 1.0)
            return nn.Parameter((torch.rand(shape, generator=generator) * 2 - 1) * bound)

        self.params = nn.ParameterDict(
            {name.replace(".", "__"): init(name, shape) for name, shape in shapes.items()}
        )
        n_enc = len(config.encoder_hidden) + 1
        n_read = len(config.readout_hidden) + 1
        self._encoder = nn.ParameterList(
            [self.param(f"encoder.{j}.{p}") for j in range(n_enc) for p in ("weight", "bias")]
        )
        self._readout = nn.ParameterList(
            [self.param(f"readout.{j}.{p}") for j in range(n_read) for p in ("weight", "bias")]
        )

    def param(self, name: str) -> nn.Parameter:
        """The parameter with the file's tensor name, e.g. ``ggnn.0.A_hat``."""
        found: nn.Parameter = self.params[name.replace(".", "__")]
        return found

    def layer_params(self, layer: int) -> dict[str, Tensor]:
        """The nine tensors of GGNN layer ``layer`` keyed by short name (A, b_hat, …)."""
        return {name: self.param(f"ggnn.{layer}.{name}") for name in (*GATE_FILTERS, *GATE_BIASES)}

    # ----------------------------------------------------------------- weights I/O
    def to_weights(self, extra_metadata: Mapping[str, Any] | None = None) -> ModelWeights:
        """Copy the parameters into a :class:`ModelWeights` (float64 NumPy)."""
        tensors = {
            name: self.param(name).detach().to(torch.float64).cpu().numpy().copy()
            for name in expected_shapes(self.config)
        }
        return ModelWeights(config=self.config, tensors=tensors, extra_metadata=dict(extra_metadata or {}))

    @classmethod
    def from_weights(cls, weights: ModelWeights, dtype: torch.dtype = torch.float32) -> GGNNPolicy:
        """A policy holding exactly the given weights."""
        policy = cls(weights.config).to(dtype)
        with torch.no_grad():
            for name, value in weights.tensors.items():
                policy.param(name).copy_(torch.from_numpy(value))
        return policy

    # ----------------------------------------------------------------- recurrence
    def initial_state(self, batch: int, agents: int, form: FilterForm | str) -> RecurrentState:
        """Zero states (and zero delay lines for the unit-delayed form)."""
        dtype = self.param("output.b_y").dtype
        cfg = self.config
        states = [torch.zeros(batch, agents, f, dtype=dtype) for f in cfg.ggnn_features]
        previous: list[Tensor] = []
        if FilterForm(form) is FilterForm.DELAYED:
            widths: list[int] = []
            for i, f in enumerate(cfg.ggnn_features):
                widths += [f, cfg.layer_input_features(i)]
            widths.append(cfg.ggnn_features[-1])
            previous = [torch.zeros(cfg.taps, batch, agents, w, dtype=dtype) for w in widths]
        return RecurrentState(states=states, previous_taps=previous)

    def initial_aged_state(self, batch: int, agents: int, max_age: int) -> AgedState:
        """Zero states and A+1 zero steps of history (aggregates from before step 0 carry zeros)."""
        delayed = self.initial_state(batch, agents, FilterForm.DELAYED)
        history = [[torch.zeros_like(p) for p in delayed.previous_taps] for _ in range(max_age + 1)]
        return AgedState(states=delayed.states, history=history)

    def step_aged(
        self, state: AgedState, features: Tensor, own: Tensor, coefficients: Tensor
    ) -> tuple[Tensor, AgedState]:
        """Delayed step where neighbour j's taps in i's shift are ``a_ij`` steps older than t−1.

        ``own`` (B, N) is a_i and ``coefficients`` (A+1, B, N, N) holds c_ij in slice a_ij:
        (S^k z)_i(t) = a_i z_i^{(k−1)}(t−1) + Σ_a Σ_j c[a]_ij z_j^{(k−1)}(t−1−a) (comm/links.py).
        With every age 0 and c + diag(a) = S(t) this is :meth:`step` in the delayed form.
        """
        k = self.config.taps
        scale = own[None, :, :, None]
        # Most steps combine aggregates of one or two ages: skip the all-zero slices.
        ages = [a for a in range(len(state.history)) if bool(coefficients[a].any())]

        def taps(signal: int, value: Tensor) -> Tensor:
            if k == 0:
                return value.unsqueeze(0)
            shifted = scale * state.history[0][signal]
            for age in ages:
                shifted = shifted + coefficients[age].unsqueeze(0) @ state.history[age][signal]
            return torch.cat([value.unsqueeze(0), shifted], dim=0)

        u = self.encode(features)
        new_states: list[Tensor] = []
        new_previous: list[Tensor] = []
        for layer, x in enumerate(state.states):
            a_all, b_all = self._stacked_filters(layer)
            x_taps = taps(2 * layer, x)
            u_taps = taps(2 * layer + 1, u)
            new_previous += [x_taps[:k], u_taps[:k]]
            from_state = torch.einsum("kbng,kgf->bnf", x_taps, a_all)
            from_input = torch.einsum("kbng,kgf->bnf", u_taps, b_all)
            u = self._update(layer, from_state, from_input)
            new_states.append(u)
        y_taps = taps(len(new_previous), u)
        new_previous.append(y_taps[:k])
        filtered = torch.einsum("kbng,kgf->bnf", y_taps, self.param("output.Y")) + self.param("output.b_y")
        history = [new_previous, *state.history[:-1]]
        return self.readout(filtered), AgedState(states=new_states, history=history)

    def set_input_statistics(self, shift: np.ndarray, scale: np.ndarray) -> None:
        """The per-feature ``input.shift`` and ``input.scale`` (a model with ``input_scaling``)."""
        if not self.config.input_scaling:
            raise ValueError("the architecture has no input scaling (input_scaling: false)")
        with torch.no_grad():
            self.param("input.shift").copy_(torch.from_numpy(np.asarray(shift, dtype=np.float64)))
            self.param("input.scale").copy_(torch.from_numpy(np.asarray(scale, dtype=np.float64)))

    def scale_input(self, features: Tensor) -> Tensor:
        """(x − shift) / scale, then clipped to ±input_clip, as the file's architecture says."""
        if self.config.input_scaling:
            features = (features - self.param("input.shift")) / self.param("input.scale")
        if self.config.input_clip is not None:
            features = torch.clamp(features, -self.config.input_clip, self.config.input_clip)
        return features

    def encode(self, features: Tensor) -> Tensor:
        """Input scaling, then the input MLP over any leading dims; tanh output so ‖u‖∞ ≤ 1
        (Assumption 1)."""
        return _mlp_forward(self.scale_input(features), self._encoder, final="tanh")

    def readout(self, filtered: Tensor) -> Tensor:
        """Readout MLP over any leading dims, saturated to ±max_output."""
        return self.config.max_output * torch.tanh(_mlp_forward(filtered, self._readout, final="linear"))

    def _instant_taps(self, support: Tensor, value: Tensor) -> Tensor:
        taps = [value]
        for _ in range(self.config.taps):
            taps.append(support @ taps[-1])
        return torch.stack(taps)

    @staticmethod
    def _delayed_taps(support: Tensor, value: Tensor, previous: Tensor) -> Tensor:
        if previous.shape[0] == 0:
            return value.unsqueeze(0)
        shifted = support.unsqueeze(0) @ previous
        return torch.cat([value.unsqueeze(0), shifted], dim=0)

    def _stacked_filters(self, layer: int) -> tuple[Tensor, Tensor]:
        """[A | Â | Ã] and [B | B̂ | B̃]: the three filters sharing an input, as one contraction."""
        w = self.layer_params(layer)
        return (
            torch.cat([w["A"], w["A_hat"], w["A_tilde"]], dim=-1),
            torch.cat([w["B"], w["B_hat"], w["B_tilde"]], dim=-1),
        )

    def _update(self, layer: int, from_state: Tensor, from_input: Tensor) -> Tensor:
        """x⁺ = tanh(q̂ ∘ A_S(x) + q̃ ∘ B_S(u) + b) from the stacked filter outputs (…, 3F)."""
        w = self.layer_params(layer)
        f = w["b"].shape[0]
        q_hat = torch.sigmoid(from_state[..., f : 2 * f] + from_input[..., f : 2 * f] + w["b_hat"])
        q_tilde = torch.sigmoid(from_state[..., 2 * f :] + from_input[..., 2 * f :] + w["b_tilde"])
        return torch.tanh(q_hat * from_state[..., :f] + q_tilde * from_input[..., :f] + w["b"])

    def _taps(self, support: Tensor, value: Tensor, previous: Tensor | None) -> Tensor:
        return (
            self._instant_taps(support, value)
            if previous is None
            else self._delayed_taps(support, value, previous)
        )

    def core_step(
        self, state: RecurrentState, encoded: Tensor, support: Tensor, form: FilterForm | str
    ) -> tuple[Tensor, RecurrentState]:
        """One step of the GGNN stack and output filter: (B, N, G) encoded input, (B, N, N) support.

        Returns the output-filter result Y_S(x^M⁺) + b_y, shape (B, N, F_y), and the next state.
        """
        delayed = FilterForm(form) is FilterForm.DELAYED
        k = self.config.taps
        new_states: list[Tensor] = []
        new_previous: list[Tensor] = []
        u = encoded
        for layer, x in enumerate(state.states):
            a_all, b_all = self._stacked_filters(layer)
            x_taps = self._taps(support, x, state.previous_taps[2 * layer] if delayed else None)
            u_taps = self._taps(support, u, state.previous_taps[2 * layer + 1] if delayed else None)
            if delayed:
                new_previous += [x_taps[:k], u_taps[:k]]
            from_state = torch.einsum("kbng,kgf->bnf", x_taps, a_all)
            from_input = torch.einsum("kbng,kgf->bnf", u_taps, b_all)
            u = self._update(layer, from_state, from_input)
            new_states.append(u)
        y_taps = self._taps(support, u, state.previous_taps[-1] if delayed else None)
        if delayed:
            new_previous.append(y_taps[:k])
        filtered = torch.einsum("kbng,kgf->bnf", y_taps, self.param("output.Y")) + self.param("output.b_y")
        return filtered, RecurrentState(states=new_states, previous_taps=new_previous)

    def step(
        self, state: RecurrentState, features: Tensor, support: Tensor, form: FilterForm | str
    ) -> tuple[Tensor, RecurrentState]:
        """Closed-loop step: features (B, N, G0), support (B, N, N) → actions (B, N, out)."""
        filtered, state = self.core_step(state, self.encode(features), support, form)
        return self.readout(filtered), state

    def _sequence_taps(self, supports: Tensor, values: Tensor, delayed: bool) -> Tensor:
        """Taps (K+1, B, T, N, F) of a whole known sequence (B, T, N, F), without the recurrence."""
        if not delayed:
            return self._instant_taps(supports, values)
        k = self.config.taps
        previous = torch.zeros(k, *values.shape[:1], *values.shape[2:], dtype=values.dtype)
        taps = []
        for support, value in zip(supports.unbind(dim=1), values.unbind(dim=1), strict=True):
            current = self._delayed_taps(support, value, previous)
            previous = current[:k]
            taps.append(current)
        return torch.stack(taps, dim=2)

    def _flat_filters(self, layer: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """[A | Â | Ã] as a ((K+1)·F, 3F) matrix, [B | B̂ | B̃] as (K+1, G, 3F), [b̂ | b̃], b.

        State taps concatenated along the feature axis ([z, S z, …, S^K z], index k·F + f) times
        the first matrix is the three filters of the state in one matrix product.
        """
        a_all, b_all = self._stacked_filters(layer)
        w = self.layer_params(layer)
        return (
            a_all.reshape(-1, a_all.shape[-1]),
            b_all,
            torch.cat([w["b_hat"], w["b_tilde"]]),
            w["b"],
        )

    def forward(self, features: Tensor, supports: Tensor, form: FilterForm | str) -> Tensor:
        """Actions for whole sequences: features (B, T, N, G0), supports (B, T, N, N) → (B, T, N, out).

        Same result as stepping :meth:`step` T times, computed faster for training, layer by
        layer: a layer's input taps depend only on the previous layer's known sequence, so the
        encoder, every input filter, the output filter and the readout run once over all
        steps; only each layer's state recurrence loops over T, in
        :class:`~swarm_runtime.model.recurrence.GatedRecurrence` (hand-written backward).
        """
        from swarm_runtime.model.recurrence import gated_recurrence

        delayed = FilterForm(form) is FilterForm.DELAYED
        k = self.config.taps
        values = self.encode(features)
        for layer in range(len(self.config.ggnn_features)):
            w_state, w_input, gate_bias, bias = self._flat_filters(layer)
            from_input = self._sequence_filter(supports, values, delayed, w_input)
            values = gated_recurrence(from_input, supports, w_state, gate_bias, bias, k, delayed)
        filtered = self._sequence_filter(supports, values, delayed, self.param("output.Y")) + self.param(
            "output.b_y"
        )
        return self.readout(filtered)

    def _sequence_filter(self, supports: Tensor, values: Tensor, delayed: bool, weight: Tensor) -> Tensor:
        """Σ_k (S^k z) W_k over a whole known sequence (B, T, N, F), weight (K+1, F, F_out).

        Instantaneous taps are formed and multiplied one hop at a time, so the (K+1)-fold
        stack of a sequence-sized tensor is never materialized.
        """
        if delayed:
            taps = self._sequence_taps(supports, values, delayed)
            return sum(
                (linear(taps[hop], weight[hop]) for hop in range(1, weight.shape[0])),
                linear(taps[0], weight[0]),
            )
        z = values
        rows = torch.mm(z.reshape(-1, z.shape[-1]), weight[0])
        for hop in range(1, weight.shape[0]):
            z = supports @ z
            # Accumulating inside the product saves a pass over a sequence-sized tensor per tap.
            rows.addmm_(z.reshape(-1, z.shape[-1]), weight[hop])
        return rows.view(*values.shape[:-1], weight.shape[-1])
