"""Supports: centralized matrices, their per-agent local forms, and their ∞-norm bounds."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.model.support import (
    SupportKind,
    disk_adjacency,
    filter_support_norm_bound,
    local_shift,
    support_matrix,
    support_norm_bound,
)

KINDS = list(SupportKind)


def random_graph(rng: np.random.Generator, n: int, p: float) -> np.ndarray:
    upper = np.triu(rng.random((n, n)) < p, 1)
    return (upper | upper.T).astype(float)


def test_disk_graph_is_symmetric_without_self_loops() -> None:
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 5, (3, 9, 2))
    adj = disk_adjacency(pos, 2.0)
    assert np.array_equal(adj, np.swapaxes(adj, -1, -2))
    assert np.all(np.diagonal(adj, axis1=-2, axis2=-1) == 0)
    d = np.linalg.norm(pos[0, 0] - pos[0, 1])
    assert adj[0, 0, 1] == float(d <= 2.0)


def test_negative_range_is_rejected() -> None:
    with pytest.raises(ValueError, match="non-negative"):
        disk_adjacency(np.zeros((3, 2)), -1.0)


@pytest.mark.parametrize("kind", KINDS)
def test_local_form_matches_matrix_on_graphs_with_isolated_nodes(kind: SupportKind) -> None:
    rng = np.random.default_rng(1)
    for trial in range(20):
        n = int(rng.integers(2, 12))
        adj = random_graph(rng, n, p=0.3 if trial % 2 else 0.05)  # sparse ones have isolated nodes
        s = support_matrix(adj, kind)
        z = rng.normal(size=(n, 3))
        degrees = adj.sum(axis=1)
        for i in range(n):
            nbr = np.flatnonzero(adj[i])
            local = local_shift(kind, z[i], z[nbr], neighbour_degrees=degrees[nbr])
            np.testing.assert_allclose(local, (s @ z)[i], atol=1e-12)


def test_isolated_node_has_zero_row_for_laplacians() -> None:
    adj = np.zeros((3, 3))
    adj[0, 1] = adj[1, 0] = 1
    for kind in (SupportKind.LAPLACIAN, SupportKind.RANDOM_WALK_LAPLACIAN, SupportKind.NORMALIZED_LAPLACIAN):
        assert np.all(support_matrix(adj, kind)[2] == 0)


def test_random_walk_norm_is_two_on_every_graph_with_edges() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        adj = random_graph(rng, int(rng.integers(2, 20)), 0.4)
        if adj.sum() == 0:
            continue
        norm = np.abs(support_matrix(adj, "random_walk_laplacian")).sum(axis=1).max()
        assert norm == pytest.approx(2.0)


def test_symmetric_normalized_laplacian_grows_with_star_degree() -> None:
    for leaves in (1, 4, 16, 49):
        adj = np.zeros((leaves + 1, leaves + 1))
        adj[0, 1:] = adj[1:, 0] = 1
        norm = np.abs(support_matrix(adj, "normalized_laplacian")).sum(axis=1).max()
        assert norm == pytest.approx(1 + np.sqrt(leaves))
        assert norm <= support_norm_bound("normalized_laplacian", leaves) + 1e-12


@pytest.mark.parametrize("kind", KINDS)
def test_filter_norm_bound_holds_for_every_admitted_graph(kind: SupportKind) -> None:
    rng = np.random.default_rng(3)
    taps = 3
    for _ in range(60):
        n = int(rng.integers(2, 14))
        adj = random_graph(rng, n, float(rng.uniform(0.05, 1.0)))
        max_degree = max(int(adj.sum(axis=1).max()), 1)
        s = support_matrix(adj, kind)
        stacked = np.concatenate([np.linalg.matrix_power(s, k) for k in range(taps + 1)], axis=1)
        actual = np.abs(stacked).sum(axis=1).max()
        assert actual <= filter_support_norm_bound(kind, max_degree, taps) + 1e-9


def test_path_of_two_attains_the_random_walk_filter_bound() -> None:
    adj = np.array([[0.0, 1.0], [1.0, 0.0]])
    s = support_matrix(adj, "random_walk_laplacian")
    stacked = np.concatenate([np.eye(2), s, s @ s], axis=1)
    assert np.abs(stacked).sum(axis=1).max() == pytest.approx(
        filter_support_norm_bound("random_walk_laplacian", None, 2)
    )


def test_degree_dependent_bound_needs_a_degree() -> None:
    with pytest.raises(ValueError, match="maximum degree"):
        support_norm_bound("laplacian", None)
