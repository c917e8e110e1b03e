"""Range graphs and graph shift operators (supports), centralized and per-agent.

A *support* S is an N×N matrix with the sparsity of the graph. Four kinds:

- ``laplacian``: L = D − A.
- ``random_walk_laplacian``: I − D⁻¹A (rows of isolated nodes are zero). This is
  the project's "normalized Laplacian": ‖S‖∞ = 2 on every graph with edges, so
  the paper's Assumption 2 holds with no restriction on topology (docs/stability.md).
- ``normalized_laplacian``: the symmetric I − D^{-1/2} A D^{-1/2}; its ∞-norm is
  1 + √d_max (a star's centre), so its bound needs a maximum degree.
- ``adjacency``: A.

Isolated nodes get a zero row in every Laplacian form (D⁻¹ is read as the
pseudo-inverse), which makes a node with no neighbours see no graph signal,
exactly what it would compute locally from an empty neighbour set.

Each kind also has a *local form*: what agent i computes from its own value and
the values (and, for the symmetric form, degrees) its neighbours sent.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class SupportKind(StrEnum):
    """Which graph shift operator the graph filters use."""

    LAPLACIAN = "laplacian"
    RANDOM_WALK_LAPLACIAN = "random_walk_laplacian"
    NORMALIZED_LAPLACIAN = "normalized_laplacian"
    ADJACENCY = "adjacency"

    @property
    def needs_neighbour_degrees(self) -> bool:
        """True when (S z)_i needs the neighbours' current degrees, not only their values."""
        return self is SupportKind.NORMALIZED_LAPLACIAN

    @property
    def needs_max_degree(self) -> bool:
        """True when ‖S‖∞ can only be bounded through an assumed maximum degree."""
        return self is not SupportKind.RANDOM_WALK_LAPLACIAN

    @property
    def needs_neighbour_degree(self) -> bool:
        """True when the local form needs each neighbour's degree in its message."""
        return self is SupportKind.NORMALIZED_LAPLACIAN


def disk_adjacency(positions: FloatArray, radius: float) -> FloatArray:
    """0/1 adjacency of the range graph: i ~ j iff ‖r_i − r_j‖₂ ≤ radius, i ≠ j.

    ``positions`` has shape (..., N, d); the result has shape (..., N, N).
    """
    if radius < 0:
        raise ValueError(f"communication range must be non-negative, got {radius}")
    diff = positions[..., :, None, :] - positions[..., None, :, :]
    dist2 = np.einsum("...d,...d->...", diff, diff)
    adj = (dist2 <= radius * radius).astype(positions.dtype)
    n = positions.shape[-2]
    adj[..., np.arange(n), np.arange(n)] = 0.0
    out: NDArray[np.float64] = adj
    return out


def support_matrix(adjacency: FloatArray, kind: SupportKind | str) -> FloatArray:
    """Support S of the given kind for a (batch of) adjacency matrices (..., N, N)."""
    kind = SupportKind(kind)
    adj = np.asarray(adjacency, dtype=np.float64)
    n = adj.shape[-1]
    eye = np.eye(n, dtype=adj.dtype)
    degree = adj.sum(axis=-1)
    has_edges = (degree > 0).astype(adj.dtype)
    if kind is SupportKind.ADJACENCY:
        return adj.copy()
    if kind is SupportKind.LAPLACIAN:
        laplacian: NDArray[np.float64] = degree[..., :, None] * eye - adj
        return laplacian
    if kind is SupportKind.RANDOM_WALK_LAPLACIAN:
        inv_deg = np.divide(1.0, degree, out=np.zeros_like(degree), where=degree > 0)
        walk: NDArray[np.float64] = has_edges[..., :, None] * eye - inv_deg[..., :, None] * adj
        return walk
    inv_sqrt = np.divide(1.0, np.sqrt(degree), out=np.zeros_like(degree), where=degree > 0)
    normalized: NDArray[np.float64] = (
        has_edges[..., :, None] * eye - inv_sqrt[..., :, None] * adj * inv_sqrt[..., None, :]
    )
    return normalized


def local_shift_coefficients(
    kind: SupportKind | str,
    neighbour_count: int,
    own_degree: int | None = None,
    neighbour_degrees: FloatArray | None = None,
) -> tuple[float, FloatArray]:
    """(a, c) with (S z)_i = a·z_i + Σ_j c_j z_j over the m neighbours j agent i heard.

    Every support is linear in the neighbours' values, so an agent can shift all its
    signals and hops at once: one matrix-vector product with the stacked messages.
    ``own_degree`` defaults to m; ``neighbour_degrees`` (m,) is needed only by the
    symmetric normalized Laplacian. An isolated agent (m = 0) gets (0, []): S z = 0.
    """
    kind = SupportKind(kind)
    m = neighbour_count
    degree = m if own_degree is None else own_degree
    if m == 0:
        return 0.0, np.zeros(0)
    if kind is SupportKind.ADJACENCY:
        return 0.0, np.ones(m)
    if kind is SupportKind.LAPLACIAN:
        return float(degree), -np.ones(m)
    if kind is SupportKind.RANDOM_WALK_LAPLACIAN:
        return 1.0, np.full(m, -1.0 / degree)
    if neighbour_degrees is None:
        raise ValueError("the symmetric normalized Laplacian needs the neighbours' degrees")
    return 1.0, -1.0 / np.sqrt(degree * np.asarray(neighbour_degrees, dtype=np.float64))


def local_shift(
    kind: SupportKind | str,
    own_value: FloatArray,
    neighbour_values: FloatArray,
    own_degree: int | None = None,
    neighbour_degrees: FloatArray | None = None,
) -> FloatArray:
    """(S z)_i computed by agent i alone.

    ``own_value`` is z_i with shape (F,), ``neighbour_values`` stacks z_j for
    the neighbours j with shape (m, F). ``own_degree`` defaults to m (the
    neighbours actually heard from); ``neighbour_degrees`` (m,) is needed only by
    the symmetric normalized Laplacian.
    """
    own, coefficients = local_shift_coefficients(
        kind, neighbour_values.shape[0], own_degree, neighbour_degrees
    )
    if len(coefficients) == 0:
        return np.zeros_like(own_value)
    return own * own_value + coefficients @ neighbour_values


def support_norm_bound(kind: SupportKind | str, max_degree: int | None) -> float:
    """Upper bound on ‖S‖∞ (max absolute row sum) over every graph the assumption admits.

    The random-walk Laplacian needs no assumption (bound 2). The others are
    bounded through the maximum node degree Δ (the paper's Remark 2): ‖L‖∞ ≤ 2Δ,
    ‖I − D^{-1/2}AD^{-1/2}‖∞ ≤ 1 + √Δ, ‖A‖∞ ≤ Δ.
    """
    kind = SupportKind(kind)
    if kind is SupportKind.RANDOM_WALK_LAPLACIAN:
        return 2.0
    if max_degree is None or max_degree < 1:
        raise ValueError(f"support {kind.value!r} needs an assumed maximum degree ≥ 1 for its norm bound")
    if kind is SupportKind.LAPLACIAN:
        return 2.0 * max_degree
    if kind is SupportKind.NORMALIZED_LAPLACIAN:
        return 1.0 + float(np.sqrt(max_degree))
    return float(max_degree)


def filter_support_norm_bound(kind: SupportKind | str, max_degree: int | None, taps: int) -> float:
    """Bound on ‖S̄_K‖∞ = ‖[I, S, …, S^K]‖∞ ≤ Σ_{k=0..K} ‖S‖∞^k, K = ``taps``.

    The same bound holds for the unit-delayed filter, whose k-th tap multiplies k
    possibly different supports S(τ), each bounded by ‖S‖∞.
    """
    s = support_norm_bound(kind, max_degree)
    return float(sum(s**k for k in range(taps + 1)))


def aged_shift_coefficients(
    kind: SupportKind | str, ages: NDArray[np.int64], message_degrees: FloatArray, max_age: int
) -> tuple[FloatArray, FloatArray]:
    """:func:`local_shift_coefficients` of every agent of a batch, split by aggregate age.

    ``ages`` (B, N, N) holds the age of the aggregate receiver i uses from sender j (−1:
    none), ``message_degrees`` (B, N, N) the degree that aggregate carries. Returns own
    coefficients (B, N) and neighbour coefficients (max_age + 1, B, N, N), c[a]_ij nonzero
    where j's aggregate of age a is used; each agent normalizes by the m_i neighbours it uses.
    """
    kind = SupportKind(kind)
    ages = np.asarray(ages)
    used = ages >= 0
    m = used.sum(axis=-1).astype(np.float64)
    has = m > 0
    safe_m = np.where(has, m, 1.0)
    if kind is SupportKind.ADJACENCY:
        own = np.zeros_like(m)
        neighbour = np.ones_like(ages, dtype=np.float64)
    elif kind is SupportKind.LAPLACIAN:
        own = m.copy()
        neighbour = -np.ones_like(ages, dtype=np.float64)
    elif kind is SupportKind.RANDOM_WALK_LAPLACIAN:
        own = has.astype(np.float64)
        neighbour = np.broadcast_to((-1.0 / safe_m)[..., None], ages.shape).copy()
    else:
        own = has.astype(np.float64)
        degrees = np.where(used, message_degrees, 1.0)
        neighbour = -1.0 / np.sqrt(safe_m[..., None] * degrees)
    neighbour = np.where(used, neighbour, 0.0)
    by_age = np.stack([np.where(ages == a, neighbour, 0.0) for a in range(max_age + 1)])
    return own, by_age
