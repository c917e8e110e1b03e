"""The motion task's expert: Informed RRT* paths (OMPL) and the MPC as sequential convex
programming on Clarabel. Imported only where the expert runs (never by agent processes).

Both are maintained libraries; what is ours is the problem statement: a raster of the inflated
obstacles as OMPL's validity checker (one list lookup per check, so a Python callback stays
cheap), and the MPC's matrices, assembled with NumPy index arithmetic.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

Array = NDArray[np.float64]

RASTER = 0.05
"""Cell size of the planner's validity raster [m]."""

WALL_MARGIN = 0.2
"""The MPC keeps robots this far inside the map's edges [m]; paths keep to the same walls (a path
between an obstacle and the edge that the MPC's wall closes would hold its robot there forever)."""


def occupancy(
    obstacles: Array, size: float, resolution: float = RASTER, out: NDArray[np.bool_] | None = None
) -> NDArray[np.bool_]:
    """Raster (G, G) of the cells whose centre lies in a disc of ``obstacles`` (M, 3); with
    ``out``, those cells are set in it (each disc touches only its bounding box)."""
    cells = round(size / resolution)
    occupied = np.zeros((cells, cells), dtype=bool) if out is None else out
    for cx, cy, radius in obstacles:
        if radius <= 0:
            continue
        lo = np.clip(np.floor((np.array([cx, cy]) - radius) / resolution).astype(int), 0, cells)
        hi = np.clip(np.ceil((np.array([cx, cy]) + radius) / resolution).astype(int) + 1, 0, cells)
        xs = (np.arange(lo[0], hi[0]) + 0.5) * resolution
        ys = (np.arange(lo[1], hi[1]) + 0.5) * resolution
        inside = (xs[:, None] - cx) ** 2 + (ys[None, :] - cy) ** 2 <= radius**2
        occupied[lo[0] : hi[0], lo[1] : hi[1]] |= inside
    return occupied


def clearance(obstacles: Array, size: float, resolution: float = RASTER) -> Array:
    """Per raster cell, the distance from its centre to the nearest obstacle cell [m] (0 inside),
    by a Euclidean distance transform: within one cell of the distance to the nearest surface."""
    from scipy import ndimage

    occupied = occupancy(obstacles, size, resolution)
    if not occupied.any():
        return np.full(occupied.shape, np.inf)
    return np.asarray(ndimage.distance_transform_edt(~occupied) * resolution)


def free_space(distance: Array, inflation: float, wall_margin: float = WALL_MARGIN) -> NDArray[np.bool_]:
    """Raster (G, G) of the cells a robot's centre may pass, from the map's :func:`clearance`
    ``distance``: ``inflation`` from every obstacle and inside the MPC's walls, each with one cell
    of slack (the raster's distance is to a cell centre). What the planner searches, and what
    starts and goals must be connected in."""
    free = distance >= inflation + RASTER
    edge = int(np.ceil(wall_margin / RASTER)) + 1
    free[:edge] = free[-edge:] = False
    free[:, :edge] = free[:, -edge:] = False
    return np.asarray(free)


class PathPlanner:
    """Informed RRT* on one map: discs (M, 3) inflated by ``inflation``, inside the MPC's walls
    (``wall_margin`` from each edge of [0, size]²)."""

    def __init__(
        self, obstacles: Array, size: float, inflation: float, wall_margin: float = WALL_MARGIN
    ) -> None:
        free = free_space(clearance(obstacles, size), inflation, wall_margin)
        self._raster = free
        self._free: list[list[bool]] = free.tolist()  # one list lookup per OMPL validity check
        self._cells = free.shape[0]
        self.size = size

    def valid(self, x: float, y: float) -> bool:
        """Whether (x, y) is in the map and outside every inflated obstacle."""
        i, j = int(x / RASTER), int(y / RASTER)
        return 0 <= i < self._cells and 0 <= j < self._cells and self._free[i][j]

    def plan(
        self, start: Array, goal: Array, seed: int, iterations: int, raster_shortest: bool = True
    ) -> Array:
        """Vertices (V, 2) of an exact path from ``start`` to ``goal``: Informed RRT* with an
        iteration budget doubling up to 8× until it finds one, unless the shortest 8-connected
        path on the planner's own raster, shortcut by line of sight, is shorter (Informed RRT* can
        settle on a long detour within its budget), or where it finds none (a narrow passage it
        does not sample): the raster's path is complete, found whenever the two cells are
        connected. Else, start and goal in two components, the straight segment. Without
        ``raster_shortest``, the sampled path whenever there is one (the raster's only without)."""
        found = None
        budget = iterations
        while found is None and budget <= 8 * iterations:
            found = self._solve(start, goal, seed, budget)
            budget *= 2
        sampled = None if found is None else _without_collinear(found)
        if sampled is not None and not raster_shortest:
            return sampled
        cells = self._grid_path(start, goal)
        on_raster = None if cells is None else _without_collinear(self._shortcut(cells))
        if sampled is not None and (
            on_raster is None or polyline_length(sampled) <= polyline_length(on_raster)
        ):
            return sampled
        if on_raster is not None:
            return on_raster
        return np.stack([np.asarray(start, dtype=float), np.asarray(goal, dtype=float)])

    def _cell(self, point: Array) -> tuple[int, int]:
        return int(point[0] / RASTER), int(point[1] / RASTER)

    def _grid_path(self, start: Array, goal: Array) -> Array | None:
        """Points (P, 2) from ``start`` through free cell centres to ``goal`` along a shortest
        8-connected raster path (no corner cut between two occupied cells), by scipy's Dijkstra;
        None when the two cells are not connected."""
        from scipy.sparse.csgraph import dijkstra

        free = self._raster
        a, b = self._cell(start), self._cell(goal)
        cells = self._cells
        if not all(0 <= c < cells for c in (*a, *b)) or not (free[a] and free[b]):
            return None
        source, target = a[0] * cells + a[1], b[0] * cells + b[1]  # row-major, as the graph's
        distance, previous = dijkstra(
            self._raster_graph, directed=False, indices=source, return_predecessors=True
        )
        if not np.isfinite(distance[target]):
            return None
        chain = [target]
        while chain[-1] != source:
            chain.append(int(previous[chain[-1]]))
        ij = np.array(np.unravel_index(np.array(chain[::-1]), (cells, cells))).T
        points = (ij + 0.5) * RASTER
        points[0], points[-1] = start, goal
        return np.asarray(points, dtype=np.float64)

    @functools.cached_property
    def _raster_graph(self) -> sparse.csr_matrix:
        """The free cells' 8-connected graph (edge weights in metres), built once per map."""
        free, cells = self._raster, self._cells
        index = np.arange(cells * cells).reshape(cells, cells)
        rows, cols, weights = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            i0, i1 = max(0, -di), cells - max(0, di)
            j0, j1 = max(0, -dj), cells - max(0, dj)
            both = free[i0:i1, j0:j1] & free[i0 + di : i1 + di, j0 + dj : j1 + dj]
            if di and dj:  # a diagonal step needs both cells it passes between
                both &= free[i0 + di : i1 + di, j0:j1] & free[i0:i1, j0 + dj : j1 + dj]
            rows.append(index[i0:i1, j0:j1][both])
            cols.append(index[i0 + di : i1 + di, j0 + dj : j1 + dj][both])
            weights.append(np.full(int(both.sum()), RASTER * (np.sqrt(2.0) if di and dj else 1.0)))
        return sparse.csr_matrix(
            (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
            shape=(cells**2, cells**2),
        )

    def _visible(self, a: Array, b: Array) -> bool:
        """Whether the segment a → b stays in free cells (checked every half cell)."""
        steps = max(2, int(np.ceil(float(np.linalg.norm(b - a)) / (0.5 * RASTER))) + 1)
        ij = (np.linspace(a, b, steps) / RASTER).astype(int)  # truncation, as in ``valid``
        if not ((ij >= 0) & (ij < self._cells)).all():
            return False
        return bool(self._raster[ij[:, 0], ij[:, 1]].all())

    def _shortcut(self, points: Array) -> Array:
        """The polyline through ``points`` with runs replaced by straight segments: from each kept
        point, on to the last point before the first one out of line of sight."""
        kept = [0]
        while kept[-1] < len(points) - 1:
            here, reach = kept[-1], kept[-1] + 1
            while reach + 1 < len(points) and self._visible(points[here], points[reach + 1]):
                reach += 1
            kept.append(reach)
        return points[kept]

    def _solve(self, start: Array, goal: Array, seed: int, budget: int) -> Array | None:
        """One Informed RRT* solve of at most ``budget`` iterations; None without an exact path."""
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_NONE)
        # Seeding before each solve makes every path a function of (map, robot, seed) alone.
        ou.RNG.setSeed(seed)
        space = ob.RealVectorStateSpace(2)
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0.0)
        bounds.setHigh(self.size - 1e-9)
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        free, cells, scale = self._free, self._cells, 1.0 / RASTER

        def valid(state: Any) -> bool:
            i, j = int(state[0] * scale), int(state[1] * scale)
            return 0 <= i < cells and 0 <= j < cells and free[i][j]

        setup.setStateValidityChecker(valid)
        a, b = space.allocState(), space.allocState()
        a[0], a[1] = float(start[0]), float(start[1])
        b[0], b[1] = float(goal[0]), float(goal[1])
        setup.setStartAndGoalStates(a, b)
        info = setup.getSpaceInformation()
        # Motions are checked every ~0.2 m (a fraction of the space's extent, √2 · size): an
        # inflated obstacle is at least 1.4 m across, so no motion steps over one.
        info.setStateValidityCheckingResolution(0.2 / (np.sqrt(2.0) * self.size))
        setup.setPlanner(og.InformedRRTstar(info))
        iterations = [0]

        def spent() -> bool:
            iterations[0] += 1
            return iterations[0] > budget

        setup.solve(ob.PlannerTerminationCondition(spent))
        if not setup.haveExactSolutionPath():
            return None
        path = setup.getSolutionPath()
        return np.array([[path.getState(k)[0], path.getState(k)[1]] for k in range(path.getStateCount())])


def polyline_length(vertices: Array) -> float:
    """Arc length of a polyline (V, 2) [m]."""
    return float(np.linalg.norm(np.diff(vertices, axis=0), axis=1).sum())


def _without_collinear(vertices: Array, tolerance: float = 1e-6) -> Array:
    """The polyline without the vertices that lie on the segment of their neighbours (OMPL returns
    a straight connection subdivided finely), so paths stay short to store and to search."""
    keep = [0]
    for k in range(1, len(vertices) - 1):
        a, b, c = vertices[keep[-1]], vertices[k], vertices[k + 1]
        ab, ac = b - a, c - a
        cross = abs(ab[0] * ac[1] - ab[1] * ac[0])
        if cross > tolerance * max(float(np.linalg.norm(ac)), 1e-12) or np.dot(ab, ac) < 0:
            keep.append(k)
    keep.append(len(vertices) - 1)
    return vertices[keep]


@dataclasses.dataclass(frozen=True)
class MpcProblem:
    """min Σ_k Σ_i ‖r_i^k − ref_i^k‖² + w_u Σ ‖u‖² + w_s Σ σ over the horizon, subject to
    r^{k+1} = r^k + T u^k, ‖u_i^k‖₂ ≤ v_max, and linearized distance constraints
    n̂ᵀ(r_i^k − r_j^k) ≥ d − σ (robot pairs), n̂ᵀ(r_i^k − c_o) ≥ ρ_o + m − σ (obstacles),
    and the map's walls, each with a slack σ ≥ 0; ``linearizations`` convex programs per solve."""

    time_step: float
    max_speed: float
    map_size: float
    robot_separation: float
    obstacle_margin: float
    effort_weight: float
    slack_weight: float
    linearizations: int
    wall_margin: float = WALL_MARGIN

    def solve(self, positions: Array, references: Array, obstacles: Array) -> Array:
        """First action (N, 2) of the plan from ``positions`` (N, 2) tracking ``references``
        (N, H, 2) among ``obstacles`` (M, 3)."""
        n, horizon = references.shape[:2]
        guess = np.repeat(positions[:, None], horizon, axis=1)  # linearize first at the current state
        action = np.zeros((n, 2))
        for _ in range(self.linearizations):
            plan = self._solve_convex(positions, references, obstacles, guess)
            if plan is None:
                break
            action = plan[:, 0]
            guess = positions[:, None] + self.time_step * np.cumsum(plan, axis=1)
        speed = np.linalg.norm(action, axis=-1, keepdims=True)
        return np.asarray(action * np.minimum(1.0, self.max_speed / np.maximum(speed, 1e-12)))

    def _solve_convex(self, p0: Array, references: Array, obstacles: Array, guess: Array) -> Array | None:
        import clarabel

        n, h = references.shape[:2]
        dt = self.time_step
        nu = n * h * 2
        # r_i^{k+1} = p0_i + T Σ_{m ≤ k} u_i^m: G maps one robot's (u^0..u^{H-1}) to its positions.
        lower = np.tril(np.ones((h, h)))
        g = dt * np.kron(lower, np.eye(2))
        p_block = 2.0 * (g.T @ g + self.effort_weight * np.eye(2 * h))
        q_u = (2.0 * (g.T @ (p0[:, None, :] - references).reshape(n, 2 * h).T)).T.reshape(-1)
        # Lower-triangular (k, m ≤ k) pairs: the u^m that move r^{k+1}.
        ks, ms = np.tril_indices(h)

        rows: list[NDArray[np.int64]] = []
        cols: list[NDArray[np.int64]] = []
        vals: list[Array] = []
        rhs: list[Array] = []
        count = 0

        def add(robot: NDArray[np.int64], sign: float, normals: Array, start: int) -> None:
            """Entries −sign·T·n̂ on u_robot^m for each constraint row (C rows × H steps)."""
            c = robot.shape[0]
            row = start + np.arange(c)[:, None, None] * h + ks[None, :, None]
            col = (robot[:, None, None] * h + ms[None, :, None]) * 2 + np.arange(2)[None, None, :]
            val = -sign * dt * normals[:, ks, :]
            rows.append(np.broadcast_to(row, val.shape).ravel())
            cols.append(np.broadcast_to(col, val.shape).ravel())
            vals.append(val.ravel())

        reach = h * dt * self.max_speed
        # Obstacles near each robot.
        real = obstacles[obstacles[:, 2] > 0]
        if len(real):
            surface = np.linalg.norm(p0[:, None] - real[None, :, :2], axis=-1) - real[None, :, 2]
            robot, obstacle = np.nonzero(surface <= reach + self.obstacle_margin + 0.3)
            if robot.size:
                rel = guess[robot] - real[obstacle][:, None, :2]  # (C, H, 2)
                normals = rel / np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-9)
                add(robot, 1.0, normals, count)
                bound = np.einsum("chd,cd->ch", normals, p0[robot] - real[obstacle][:, :2])
                rhs.append((bound - real[obstacle][:, None, 2] - self.obstacle_margin).ravel())
                count += robot.size * h
        # Robot pairs that can meet within the horizon.
        i, j = np.triu_indices(n, 1)
        close = np.linalg.norm(p0[i] - p0[j], axis=-1) <= 2 * reach + self.robot_separation + 0.2
        i, j = i[close], j[close]
        if i.size:
            rel = guess[i] - guess[j]
            length = np.linalg.norm(rel, axis=-1, keepdims=True)
            fallback = np.broadcast_to(np.array([1.0, 0.0]), rel.shape)
            normals = np.where(length > 1e-9, rel / np.maximum(length, 1e-9), fallback)
            add(i, 1.0, normals, count)
            add(j, -1.0, normals, count)
            bound = np.einsum("chd,cd->ch", normals, p0[i] - p0[j])
            rhs.append((bound - self.robot_separation).ravel())
            count += i.size * h
        # Walls, for robots that can reach one within the horizon: ±r_d ≤ …
        low, high = self.wall_margin, self.map_size - self.wall_margin
        for d in range(2):
            for sign, limit in ((1.0, high), (-1.0, low)):
                near = np.flatnonzero(sign * (p0[:, d] - limit) >= -reach - 0.1)
                if not near.size:
                    continue
                normals = np.zeros((near.size, h, 2))
                normals[:, :, d] = -sign  # constraint −sign·r_d ≥ −sign·limit
                add(near, 1.0, normals, count)
                rhs.append(np.repeat(-sign * p0[near, d] + sign * limit, h))
                count += near.size * h
        m = count
        nx = nu + m
        # One COO assembly each for P (upper triangle, block diagonal per robot) and A.
        pr, pc = np.triu_indices(2 * h)
        offsets = (np.arange(n) * 2 * h)[:, None]
        p_matrix = sparse.csc_matrix(
            (np.tile(p_block[pr, pc], n), ((offsets + pr).ravel(), (offsets + pc).ravel())), shape=(nx, nx)
        )
        q = np.concatenate([q_u, np.full(m, self.slack_weight)])
        slack_rows = np.arange(m)
        soc_rows = 2 * m + (np.arange(n * h)[:, None] * 3 + np.array([1, 2])[None, :]).ravel()
        a_matrix = sparse.csc_matrix(
            (
                np.concatenate([*vals, -np.ones(m), -np.ones(m), -np.ones(nu)]),
                (
                    np.concatenate([*rows, slack_rows, m + slack_rows, soc_rows]).astype(np.int64),
                    np.concatenate([*cols, nu + slack_rows, nu + slack_rows, np.arange(nu)]).astype(np.int64),
                ),
            ),
            shape=(2 * m + 3 * n * h, nx),
        )
        b_soc = np.zeros(3 * n * h)
        b_soc[0::3] = self.max_speed  # (v_max, u_i^k) in the second-order cone: ‖u_i^k‖ ≤ v_max
        b = np.concatenate([*rhs, np.zeros(m), b_soc])
        cones = ([clarabel.NonnegativeConeT(2 * m)] if m else []) + [clarabel.SecondOrderConeT(3)] * (n * h)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        # An action to 1e-6 m/s is plenty; the default 1e-8 costs iterations for nothing.
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-6
        solver = clarabel.DefaultSolver(p_matrix, q, a_matrix, b, cones, settings)
        solution = solver.solve()
        if str(solution.status) not in ("Solved", "AlmostSolved"):
            return None
        return np.asarray(solution.x[:nu]).reshape(n, h, 2)
