"""The GGNN in NumPy, as one agent computes it: no torch, no global view.

``AgentGGNN`` holds one agent's state. Its building blocks (``encode``,
``layer_update``, ``readout``) take the filter *taps* (S^k z)_i already formed;
two drivers form those taps:

- ``DelayedAgent``: the unit-delayed filter of the paper's Sect. V, one exchange
  per step. This is what agent processes run. Each step the agent first
  publishes :meth:`DelayedAgent.outgoing` (its taps 0..K−1 of every filter input
  from the previous step, plus its current degree), then calls
  :meth:`DelayedAgent.step` with the messages of the neighbours it heard.
- ``InstantaneousSwarm``: K synchronous exchange rounds inside a step, for
  every agent held in memory, each still computing only from neighbours' values
  with :func:`~swarm_runtime.model.support.local_shift`. Used to check the torch
  model's instantaneous form against purely local computation.

Filter inputs ("signals") are, per GGNN layer i, the state x^i and the input
u^i, then the input of the output filter, x^M after its update: 2M + 1 signals.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarm_runtime.model.config import ModelConfig
from swarm_runtime.model.support import SupportKind, local_shift, local_shift_coefficients
from swarm_runtime.model.weights import ModelWeights

Array = NDArray[np.float64]


def signal_widths(config: ModelConfig) -> list[int]:
    """Width of every filter input, in the order x^0, u^0, x^1, u^1, …, y-input."""
    widths: list[int] = []
    for i, features in enumerate(config.ggnn_features):
        widths += [features, config.layer_input_features(i)]
    widths.append(config.ggnn_features[-1])
    return widths


def _flat_filter(*taps: Array) -> Array:
    """Filters (K+1, F_in, F_out) sharing an input, as one ((K+1)·F_in, ΣF_out) matrix."""
    fused = np.concatenate(taps, axis=-1)
    return np.ascontiguousarray(fused.reshape(-1, fused.shape[-1]))


class AgentGGNN:
    """The per-agent maps of a GGNN controller, given already-formed filter taps."""

    def __init__(self, weights: ModelWeights) -> None:
        self.config = weights.config
        t = weights.tensors
        self._encoder = self._mlp(t, "encoder", len(self.config.encoder_hidden) + 1)
        self._input_statistics = (t["input.shift"], t["input.scale"]) if self.config.input_scaling else None
        self._readout = self._mlp(t, "readout", len(self.config.readout_hidden) + 1)
        self._layers = [weights.layer(i) for i in range(len(self.config.ggnn_features))]
        # Stacking the three filters that share an input into one ((K+1)·F_in, 3F) matrix
        # turns three contractions over (tap, feature) into one matrix-vector product,
        # which matters for agents that run at 100 Hz.
        self._state_filters = [_flat_filter(w["A"], w["A_hat"], w["A_tilde"]) for w in self._layers]
        self._input_filters = [_flat_filter(w["B"], w["B_hat"], w["B_tilde"]) for w in self._layers]
        self._output_filter = _flat_filter(t["output.Y"])
        self._output_bias = t["output.b_y"]
        self._gate_biases = [np.concatenate([w["b_hat"], w["b_tilde"]]) for w in self._layers]

    @staticmethod
    def _mlp(t: Mapping[str, Array], prefix: str, depth: int) -> list[tuple[Array, Array]]:
        return [(t[f"{prefix}.{j}.weight"], t[f"{prefix}.{j}.bias"]) for j in range(depth)]

    def buffers(self) -> ModelBuffers:
        """Buffers for :meth:`encode`, :meth:`layer_update` and :meth:`readout` to write into."""
        features = self.config.ggnn_features
        return ModelBuffers(
            encoder=[np.empty(w.shape[1]) for w, _ in self._encoder],
            from_state=[np.empty(3 * f) for f in features],
            from_input=[np.empty(3 * f) for f in features],
            gates=[np.empty(2 * f) for f in features],
            candidate=[np.empty(f) for f in features],
            readout=[np.empty(self._output_filter.shape[1])]
            + [np.empty(w.shape[1]) for w, _ in self._readout],
        )

    def encode(self, features: Array, out: ModelBuffers | None = None) -> Array:
        """Input scaling ((x − shift) / scale, clipped, where the architecture says), then the input
        MLP: ReLU hidden layers, tanh output so that ‖u‖∞ ≤ 1 (into ``out`` when given)."""
        h = np.asarray(features, dtype=np.float64)
        if self._input_statistics is not None:
            shift, scale = self._input_statistics
            h = (h - shift) / scale
        if self.config.input_clip is not None:
            h = np.clip(h, -self.config.input_clip, self.config.input_clip)
        for j, (w, b) in enumerate(self._encoder):
            h = np.dot(h, w, out=None if out is None else out.encoder[j])
            h += b
            if j == len(self._encoder) - 1:
                np.tanh(h, out=h)
            else:
                np.maximum(h, 0.0, out=h)
        return h

    def layer_update(
        self, layer: int, state_taps: Array, input_taps: Array, out: ModelBuffers | None = None
    ) -> Array:
        """x⁺ of one layer from taps (K+1, F) of its state and (K+1, G) of its input; a fresh array
        (intermediate results go to ``out`` when given)."""
        w = self._layers[layer]
        f = w["b"].shape[0]
        to_state, to_input, to_gates, to_candidate = (
            (None, None, None, None)
            if out is None
            else (out.from_state[layer], out.from_input[layer], out.gates[layer], out.candidate[layer])
        )
        from_state = np.dot(state_taps.reshape(-1), self._state_filters[layer], out=to_state)
        from_input = np.dot(input_taps.reshape(-1), self._input_filters[layer], out=to_input)
        gates = np.add(from_state[f:], from_input[f:], out=to_gates)  # [q̂, q̃]
        gates += self._gate_biases[layer]
        gates *= 0.5  # the sigmoid, as 0.5 (1 + tanh(z / 2))
        np.tanh(gates, out=gates)
        gates += 1.0
        gates *= 0.5
        state = np.multiply(gates[:f], from_state[:f])
        state += np.multiply(gates[f:], from_input[:f], out=to_candidate)
        state += w["b"]
        np.tanh(state, out=state)
        new_state: NDArray[np.float64] = state
        return new_state

    def readout(self, output_taps: Array, out: ModelBuffers | None = None) -> Array:
        """Output filter Y_S(x^M) + b_y, then the readout MLP saturated to max_output."""
        h = np.dot(output_taps.reshape(-1), self._output_filter, out=None if out is None else out.readout[0])
        h += self._output_bias
        for j, (w, b) in enumerate(self._readout):
            h = np.dot(h, w, out=None if out is None else out.readout[j + 1])
            h += b
            if j < len(self._readout) - 1:
                np.maximum(h, 0.0, out=h)
        action: Array = self.config.max_output * np.tanh(h)
        return action


@dataclass
class ModelBuffers:
    """Where :class:`AgentGGNN`'s building blocks write, allocated once per agent: at 100 Hz a
    step is a few dozen operations on vectors of 50–400 numbers, where allocating each result
    costs about as much as computing it."""

    encoder: list[Array]
    from_state: list[Array]
    from_input: list[Array]
    gates: list[Array]
    candidate: list[Array]
    readout: list[Array]


@dataclass(frozen=True)
class NeighbourAggregates:
    """What one neighbour sent for this step: its taps 0..K−1 of every signal and its degree."""

    taps: Sequence[Array]
    """One array (K, width) per signal, in :func:`signal_widths` order."""
    degree: int


class DelayedAgent:
    """One agent running the unit-delayed GGNN; holds its own state and delay lines.

    What it sends and receives is *packed*: taps 0..K−1 of every signal, signal after
    signal, hop-major within a signal, in one float64 vector of :attr:`packed_size`.
    :attr:`signal_slices` says where each signal's (K, width) block lies.
    """

    def __init__(self, weights: ModelWeights) -> None:
        self.model = AgentGGNN(weights)
        self.config = weights.config
        self.support = SupportKind(self.config.support)
        self.widths = signal_widths(self.config)
        k = self.config.taps
        bounds = np.cumsum([0] + [k * w for w in self.widths])
        self.signal_slices = [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
        self.packed_size = int(bounds[-1])
        self._buffers = _StepBuffers.of(self)
        self._shift_cache: dict[int, tuple[float, Array]] = {}
        self.reset()

    def reset(self) -> None:
        """Zero the GGNN states and the delay lines (the network's initial condition)."""
        self.states = [np.zeros(f) for f in self.config.ggnn_features]
        self._previous = np.zeros(self.packed_size)

    def outgoing_packed(self) -> Array:
        """Last step's taps 0..K−1 of every signal, packed: what to publish at the start of a step."""
        return self._previous.copy()

    def outgoing(self, degree: int) -> NeighbourAggregates:
        """:meth:`outgoing_packed` split per signal, with the agent's current degree."""
        k = self.config.taps
        taps = [
            self._previous[sl].reshape(k, w).copy()
            for sl, w in zip(self.signal_slices, self.widths, strict=True)
        ]
        return NeighbourAggregates(taps=taps, degree=degree)

    def step(self, features: Array, neighbours: Sequence[NeighbourAggregates]) -> Array:
        """Advance one step from local features and the neighbours heard; return the action.

        A neighbour whose message did not arrive is simply absent from
        ``neighbours``: the agent's degree counts only neighbours heard from, so a
        normalized support stays normalized and the certificate keeps holding.
        """
        packed = np.zeros((len(neighbours), self.packed_size))
        for row, message in zip(packed, neighbours, strict=True):
            for sl, taps in zip(self.signal_slices, message.taps, strict=True):
                row[sl] = np.asarray(taps).reshape(-1)
        degrees = np.array([n.degree for n in neighbours], dtype=np.float64)
        return self.step_packed(features, packed, degrees)

    def step_packed(self, features: Array, neighbour_taps: Array, neighbour_degrees: Array) -> Array:
        """:meth:`step` with the heard messages stacked: (m, packed_size) taps, (m,) degrees; every
        intermediate result goes into buffers allocated once (:class:`ModelBuffers`)."""
        b = self._buffers
        m = neighbour_taps.shape[0]
        own, coefficients = self._coefficients(m, neighbour_degrees)
        # Hops 1..K of every signal at once: hop h of a signal is S(t) applied to the
        # hop h−1 values the neighbours (and this agent) held at t−1 (Sect. V).
        shifted = np.multiply(self._previous, own, out=b.shifted)
        if m:
            shifted += np.dot(coefficients, neighbour_taps, out=b.mixed)
        upcoming = b.upcoming
        u = self.model.encode(features, b.model)
        for layer in range(len(self.states)):
            x_taps = self._taps(2 * layer, self.states[layer], shifted, upcoming)
            u_taps = self._taps(2 * layer + 1, u, shifted, upcoming)
            u = self.states[layer] = self.model.layer_update(layer, x_taps, u_taps, b.model)
        y_taps = self._taps(len(self.widths) - 1, u, shifted, upcoming)
        b.upcoming, self._previous = self._previous, upcoming
        return self.model.readout(y_taps, b.model)

    def _coefficients(self, m: int, neighbour_degrees: Array) -> tuple[float, Array]:
        if self.support.needs_neighbour_degrees:
            return local_shift_coefficients(self.support, m, neighbour_degrees=neighbour_degrees)
        found = self._shift_cache.get(m)  # the other supports depend on the neighbour count only
        if found is None:
            found = self._shift_cache[m] = local_shift_coefficients(self.support, m)
        return found

    def _taps(self, signal: int, value: Array, shifted: Array, upcoming: Array) -> Array:
        """Taps 0..K of ``signal`` as one row ((K+1)·width): its value, then its shifted hops; taps
        0..K−1 also go to ``upcoming`` (what the next step sends)."""
        sl = self.signal_slices[signal]
        width = value.shape[0]
        taps = self._buffers.taps[signal]
        taps[:width] = value
        taps[width:] = shifted[sl]
        upcoming[sl] = taps[: sl.stop - sl.start]
        return taps


@dataclass
class _StepBuffers:
    """Everything :meth:`DelayedAgent.step_packed` writes, allocated once per agent."""

    shifted: Array
    mixed: Array
    upcoming: Array
    taps: list[Array]
    model: ModelBuffers

    @classmethod
    def of(cls, agent: DelayedAgent) -> _StepBuffers:
        k = agent.config.taps
        return cls(
            shifted=np.empty(agent.packed_size),
            mixed=np.empty(agent.packed_size),
            upcoming=np.empty(agent.packed_size),
            taps=[np.empty((k + 1) * w) for w in agent.widths],
            model=agent.model.buffers(),
        )


class InstantaneousSwarm:
    """Every agent of one team in memory, forming S(t)^k taps with K exchange rounds per filter."""

    def __init__(self, weights: ModelWeights, num_agents: int) -> None:
        self.model = AgentGGNN(weights)
        self.config = weights.config
        self.support = SupportKind(self.config.support)
        self.num_agents = num_agents
        self.states = [np.zeros((num_agents, f)) for f in self.config.ggnn_features]

    def _taps(self, values: Array, adjacency: Array) -> Array:
        """(K+1, N, F) taps; round k: each agent shifts what its neighbours held after round k−1."""
        neighbours = [np.flatnonzero(adjacency[i]) for i in range(self.num_agents)]
        degrees = np.array([len(n) for n in neighbours], dtype=np.float64)
        taps = [values]
        for _ in range(self.config.taps):
            previous = taps[-1]
            taps.append(
                np.stack(
                    [
                        local_shift(self.support, previous[i], previous[nbr], neighbour_degrees=degrees[nbr])
                        for i, nbr in enumerate(neighbours)
                    ]
                )
            )
        return np.stack(taps)

    def step(self, features: Array, adjacency: Array) -> Array:
        """Advance every agent one step; ``features`` (N, G0), ``adjacency`` (N, N) → actions (N, out)."""
        u = np.stack([self.model.encode(w) for w in features])
        for layer in range(len(self.states)):
            x_taps = self._taps(self.states[layer], adjacency)
            u_taps = self._taps(u, adjacency)
            self.states[layer] = np.stack(
                [self.model.layer_update(layer, x_taps[:, i], u_taps[:, i]) for i in range(self.num_agents)]
            )
            u = self.states[layer]
        y_taps = self._taps(u, adjacency)
        return np.stack([self.model.readout(y_taps[:, i]) for i in range(self.num_agents)])
