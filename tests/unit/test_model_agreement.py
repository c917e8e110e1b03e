"""The torch model and the per-agent NumPy model compute the same controller (float64, 1e-10)."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from swarm_runtime.model.config import FilterForm, ModelConfig
from swarm_runtime.model.numpy_ggnn import DelayedAgent, InstantaneousSwarm
from swarm_runtime.model.support import SupportKind, disk_adjacency, support_matrix
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelFileError, ModelWeights, load_weights, random_weights


def time_varying_graphs(rng: np.random.Generator, steps: int, n: int) -> np.ndarray:
    """Agents drifting through a box: the range graph changes, sometimes disconnects."""
    start = rng.uniform(0, 4, (n, 2))
    drift = rng.normal(0, 0.3, (steps, n, 2)).cumsum(axis=0)
    return disk_adjacency(start + drift, radius=1.6)


def torch_actions(
    weights: ModelWeights, features: np.ndarray, adjacency: np.ndarray, form: FilterForm
) -> np.ndarray:
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    supports = support_matrix(adjacency, weights.config.support)
    with torch.no_grad():
        out = policy(torch.from_numpy(features[None]), torch.from_numpy(supports[None]), form)
    return out[0].numpy()


def delayed_agent_actions(weights: ModelWeights, features: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    steps, n = features.shape[:2]
    agents = [DelayedAgent(weights) for _ in range(n)]
    actions = []
    for t in range(steps):
        neighbours = [np.flatnonzero(adjacency[t, i]) for i in range(n)]
        messages = [agent.outgoing(degree=len(neighbours[i])) for i, agent in enumerate(agents)]
        actions.append(
            np.stack([agents[i].step(features[t, i], [messages[j] for j in neighbours[i]]) for i in range(n)])
        )
    return np.stack(actions)


def numpy_actions(
    weights: ModelWeights, features: np.ndarray, adjacency: np.ndarray, form: FilterForm
) -> np.ndarray:
    """(T, N, out) actions of the per-agent NumPy model in ``form``: one DelayedAgent per agent, or
    an InstantaneousSwarm's K exchange rounds per step."""
    if form is FilterForm.DELAYED:
        return delayed_agent_actions(weights, features, adjacency)
    swarm = InstantaneousSwarm(weights, features.shape[1])
    return np.stack([swarm.step(features[t], adjacency[t]) for t in range(features.shape[0])])


@pytest.mark.parametrize("kind", list(SupportKind))
@pytest.mark.parametrize("form", list(FilterForm))
def test_torch_and_numpy_agree_on_time_varying_graphs(
    small_architecture: ModelConfig, kind: SupportKind, form: FilterForm
) -> None:
    config = small_architecture.replace(**{"support": kind, "certificate_max_degree": 8})
    rng = np.random.default_rng(zlib.crc32(f"{kind.value}/{form.value}".encode()))
    # Unnormalized supports multiply signals by up to degree^k; a smaller gain keeps the
    # comparison about the algorithm rather than float64 rounding of huge pre-activations.
    gain = 2.5 if kind in (SupportKind.RANDOM_WALK_LAPLACIAN, SupportKind.NORMALIZED_LAPLACIAN) else 1.0
    for trial in range(3):
        weights = random_weights(config, seed=trial, gain=gain)
        steps, n = 15, int(rng.integers(2, 9))
        features = rng.normal(size=(steps, n, config.input_features))
        adjacency = time_varying_graphs(rng, steps, n)
        expected = torch_actions(weights, features, adjacency, form)
        got = numpy_actions(weights, features, adjacency, form)
        np.testing.assert_allclose(got, expected, atol=1e-10, rtol=0)
        assert np.abs(expected).max() > 1e-3  # the comparison is not between zeros


def test_delayed_and_instantaneous_differ_on_a_connected_graph(small_architecture: ModelConfig) -> None:
    weights = random_weights(small_architecture, seed=4, gain=2.5)
    rng = np.random.default_rng(5)
    features = rng.normal(size=(6, 4, small_architecture.input_features))
    adjacency = np.broadcast_to(1 - np.eye(4), (6, 4, 4)).copy()
    a = torch_actions(weights, features, adjacency, FilterForm.DELAYED)
    b = torch_actions(weights, features, adjacency, FilterForm.INSTANTANEOUS)
    assert np.abs(a - b).max() > 1e-4


def test_batched_sequence_equals_stepping(small_architecture: ModelConfig) -> None:
    """forward() over a sequence is exactly the O(T) step loop a rollout uses."""
    weights = random_weights(small_architecture, seed=6)
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    rng = np.random.default_rng(7)
    feats = torch.from_numpy(rng.normal(size=(3, 10, 5, small_architecture.input_features)))
    adj = np.stack([time_varying_graphs(rng, 10, 5) for _ in range(3)])
    sup = torch.from_numpy(support_matrix(adj, small_architecture.support))
    for form in FilterForm:
        with torch.no_grad():
            whole = policy(feats, sup, form)
            state = policy.initial_state(3, 5, form)
            stepped = []
            for t in range(10):
                action, state = policy.step(state, feats[:, t], sup[:, t], form)
                stepped.append(action)
        torch.testing.assert_close(whole, torch.stack(stepped, dim=1), rtol=0, atol=1e-12)


def test_missing_neighbour_is_left_out_and_degree_renormalized(small_architecture: ModelConfig) -> None:
    """Losing a message equals that link being absent from the graph for the step."""
    weights = random_weights(small_architecture, seed=8, gain=2.0)
    rng = np.random.default_rng(9)
    features = rng.normal(size=(3, small_architecture.input_features))
    full = [DelayedAgent(weights) for _ in range(3)]
    cut = [DelayedAgent(weights) for _ in range(3)]
    for _ in range(3):
        msgs_full = [a.outgoing(2) for a in full]
        msgs_cut = [a.outgoing(2) for a in cut]
        full[0].step(features[0], [msgs_full[1], msgs_full[2]])
        cut[0].step(features[0], [msgs_cut[1], msgs_cut[2]])
        for agents, msgs in ((full, msgs_full), (cut, msgs_cut)):
            agents[1].step(features[1], [msgs[0], msgs[2]])
            agents[2].step(features[2], [msgs[0], msgs[1]])
    a = full[0].step(features[0], [full[1].outgoing(2), full[2].outgoing(2)])
    b = cut[0].step(features[0], [cut[1].outgoing(2)])
    assert np.abs(a - b).max() > 1e-6
    assert np.all(np.isfinite(b))


def test_zero_taps_model_runs(small_architecture: ModelConfig) -> None:
    config = small_architecture.replace(taps=0)
    weights = random_weights(config, seed=1)
    rng = np.random.default_rng(0)
    features = rng.normal(size=(4, 3, config.input_features))
    adjacency = np.ones((4, 3, 3)) - np.eye(3)
    np.testing.assert_allclose(
        delayed_agent_actions(weights, features, adjacency),
        torch_actions(weights, features, adjacency, FilterForm.DELAYED),
        atol=1e-10,
    )


def test_safetensors_round_trip(tmp_path: Path, small_architecture: ModelConfig) -> None:
    weights = random_weights(small_architecture, seed=3)
    path = tmp_path / "m.safetensors"
    weights.save(path)
    loaded = load_weights(path)
    assert loaded.config == small_architecture
    for name, value in weights.tensors.items():
        np.testing.assert_allclose(loaded.tensors[name], value, rtol=1e-6)
    assert loaded.tensors["ggnn.0.A_hat"].shape == (3, 6, 6)
    assert loaded.tensors["ggnn.1.B"].shape == (3, 6, 4)


def test_torch_export_is_a_copy_of_the_parameters(small_architecture: ModelConfig) -> None:
    policy = GGNNPolicy(small_architecture, seed=2)
    weights = policy.to_weights()
    np.testing.assert_array_equal(
        weights.tensors["ggnn.0.A"], policy.param("ggnn.0.A").detach().double().numpy()
    )


def test_not_a_model_file_is_reported(tmp_path: Path) -> None:
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"this is not a model")
    with pytest.raises(ModelFileError, match="not a safetensors model"):
        load_weights(junk)
    with pytest.raises(ModelFileError, match="no such file"):
        load_weights(tmp_path / "missing.safetensors")


def test_wrong_shape_is_rejected(small_architecture: ModelConfig) -> None:
    weights = random_weights(small_architecture, seed=0)
    tensors = dict(weights.tensors)
    tensors["ggnn.0.A"] = np.zeros((2, 6, 6))
    with pytest.raises(ModelFileError, match=r"ggnn\.0\.A has shape"):
        ModelWeights(config=small_architecture, tensors=tensors)


def _reference_step(
    agent: DelayedAgent, features: np.ndarray, taps: np.ndarray, degrees: np.ndarray
) -> np.ndarray:
    """The agent's step composed from AgentGGNN's building blocks, allocating as it goes."""
    from swarm_runtime.model.support import local_shift_coefficients

    k, model = agent.config.taps, agent.model
    own, coefficients = local_shift_coefficients(agent.support, taps.shape[0], neighbour_degrees=degrees)
    shifted = own * agent._previous + (coefficients @ taps if len(coefficients) else 0.0)
    upcoming = np.empty(agent.packed_size)

    def taps_of(signal: int, value: np.ndarray) -> np.ndarray:
        sl = agent.signal_slices[signal]
        out = np.concatenate([value[None], shifted[sl].reshape(k, -1)])
        upcoming[sl] = out[:k].reshape(-1)
        return out

    u = model.encode(features)
    for layer in range(len(agent.states)):
        x_taps, u_taps = taps_of(2 * layer, agent.states[layer]), taps_of(2 * layer + 1, u)
        u = agent.states[layer] = model.layer_update(layer, x_taps, u_taps)
    y_taps = taps_of(len(agent.widths) - 1, u)
    agent._previous = upcoming
    return model.readout(y_taps)


@pytest.mark.parametrize("kind", list(SupportKind))
def test_the_agents_buffered_step_gives_the_building_blocks_bits(
    small_architecture: ModelConfig, kind: SupportKind
) -> None:
    weights = random_weights(
        small_architecture.replace(support=kind, certificate_max_degree=8), seed=7, gain=2.5
    )
    fast, reference = DelayedAgent(weights), DelayedAgent(weights)
    rng = np.random.default_rng(1)
    for step in range(12):
        m = [2, 0, 3, 1, 3][step % 5]  # neighbour counts change, so a cached shift must follow
        taps = rng.uniform(-1, 1, (m, fast.packed_size))
        degrees = rng.integers(1, 5, m).astype(float)
        features = rng.normal(size=small_architecture.input_features)
        expected = _reference_step(reference, features, taps, degrees)
        np.testing.assert_array_equal(fast.step_packed(features, taps, degrees), expected)
        np.testing.assert_array_equal(fast.outgoing_packed(), reference.outgoing_packed())
        for mine, theirs in zip(fast.states, reference.states, strict=True):
            np.testing.assert_array_equal(mine, theirs)
    assert np.abs(expected).max() > 1e-3
