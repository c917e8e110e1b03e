"""Multi-robot motion control among obstacles (the paper's Sect. VI-B), vectorized over
(trajectories × robots); what the paper leaves open is chosen here and argued in docs/motion.md.

World: a square map (20 m) with disc obstacles placed at random until they cover a fraction of its
area (the *density*); N robots with single-integrator dynamics r⁺ = r + T u, ‖u‖₂ ≤ 1 m/s; starts
and goals drawn in the largest connected region of the free space, with clearance.

Expert (centralized): each robot's obstacle-free path from Informed RRT* (OMPL, seeded, bounded by
an iteration count so a path is reproducible), followed by an MPC that keeps every robot near a
reference moving along its path at full speed, subject to robot–robot and robot–obstacle distance
constraints and the speed bound. The MPC is solved as sequential convex programming: the
distance constraints are linearized around the previous iterate (a half plane per pair, which
lies inside the true feasible set), each iterate is a second-order cone program solved by
Clarabel, and the distance constraints are soft with an exact (L1) penalty, so a state the
learner drove into a violation still gets an action.

Observation of robot i (10 features, from its own sensing within R_C):
[r_id, Σ_o r_io/‖r_io‖⁴, Σ_o r_io/‖r_io‖², Σ_j r_ij/‖r_ij‖⁴, Σ_j r_ij/‖r_ij‖²], where r_id is
the offset from the goal (or, with ``rrt_guidance``, from the point of its RRT path one sensing
range ahead), r_io the offset from the nearest point of obstacle o.

OMPL and Clarabel are imported where the expert needs them, never at module level: agent
processes import this module to read the config.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar, Literal, Self

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from swarm_runtime.model.config import FilterForm, ModelConfig
from swarm_runtime.model.support import SupportKind
from swarm_runtime.tasks.base import (
    Array,
    Condition,
    PaperClaim,
    Rollout,
    Scene,
    ScenePoint,
    Task,
    TaskConfig,
    WorldState,
)

COLLISION_REWARD = -10.0
"""Reward of a step that ends in a collision (:meth:`MotionTask.rewards`): ten full-speed steps."""

LATE_WINDOW_S = 5.0
"""A robot short of its goal at the time limit that moved less than a tenth of full speed's
distance over this last stretch is stuck (a deadlock); one that moved more is late [s]."""

FAR = 1.0e6
"""Centre of a padding obstacle (radius 0): never sensed, never constraining."""


class MotionConfig(TaskConfig):
    """Parameters of the motion-control task; defaults are the paper's evaluation setting."""

    time_step: float = Field(default=0.1, gt=0, description="Sampling time T [s].")
    duration: float = Field(
        default=40.0,
        gt=0,
        description="Time limit [s]: a robot not at its goal by then is deadlocked (docs/motion.md).",
    )
    communication_range: float = Field(
        default=4.0, gt=0, description="Range R of the communication graph [m]."
    )
    map_size: float = Field(default=20.0, gt=0, description="Side of the square map [m].")
    obstacle_density: float = Field(
        default=0.20, ge=0, le=0.5, description="Fraction of the map's area covered by obstacles."
    )
    obstacle_radius: tuple[float, float] = Field(
        default=(0.4, 1.0), description="Obstacles are discs with radii uniform in this range [m]."
    )
    max_speed: float = Field(default=1.0, gt=0, description="Speed bound ‖u_i‖₂ ≤ this [m/s].")
    sensing_range: float = Field(default=1.0, gt=0, description="Sensing range R_C of the features [m].")
    robot_radius: float = Field(
        default=0.1,
        gt=0,
        description="Robots are discs of this radius: two collide closer than twice it, a robot "
        "hits an obstacle closer to its surface than it [m].",
    )
    goal_tolerance: float = Field(
        default=0.2, gt=0, description="A robot has arrived this close to its goal [m]."
    )
    start_clearance: float = Field(
        default=0.5, gt=0, description="Starts and goals lie at least this far from every obstacle [m]."
    )
    start_separation: float = Field(
        default=1.0, gt=0, description="Starts (and goals) lie at least this far from each other [m]."
    )
    robot_separation: float = Field(
        default=0.4, gt=0, description="The expert keeps robots at least this far apart [m]."
    )
    obstacle_clearance: float = Field(
        default=0.2, gt=0, description="The expert keeps robots at least this far from obstacles [m]."
    )
    planner_iterations: int = Field(
        default=1000,
        ge=10,
        description="Informed RRT* iterations per path; doubled (up to 8×) until the path is exact.",
    )
    raster_shortest: bool = Field(
        default=True,
        description="The shortest path on the planner's raster (shortcut by line of sight) replaces "
        "an RRT path that is longer (Informed RRT* can settle on a long detour); false: the RRT path "
        "whenever there is one.",
    )
    mpc_horizon: int = Field(default=8, ge=1, description="MPC horizon [steps].")
    mpc_linearizations: int = Field(
        default=2, ge=1, description="Convex subproblems per MPC solve (sequential convex programming)."
    )
    mpc_effort_weight: float = Field(
        default=0.05, ge=0, description="Weight of Σ‖u‖² beside the path-tracking error in the MPC cost."
    )
    mpc_slack_weight: float = Field(
        default=1000.0, gt=0, description="Penalty per metre of violated distance constraint (exact L1)."
    )
    rrt_guidance: bool = Field(
        default=False,
        description="Features use the robot's RRT path one sensing range ahead instead of its goal "
        "(the paper's GGNN+RRT variant).",
    )
    seed: int = Field(default=0, description="Seed of the planner (each path's seed also names its robot).")
    coordination: bool = Field(
        default=True,
        description="The expert resolves jams: robots that block each other for deadlock_stall_s "
        "give way to the one of highest priority, backing along their own paths (docs/motion.md); "
        "false: independent paths, the MPC's constraints alone.",
    )
    deadlock_stall_s: float = Field(
        default=1.0,
        gt=0,
        description="A robot slower than a fifth of full speed this long, short of its goal, is stalled [s].",
    )
    deadlock_priority: Literal["path", "remaining"] = Field(
        default="path",
        description="Who goes on in a jam: the robot with the longest path (path: a fixed order), "
        "or (remaining) a robot that holds the right of way from a jam it won within deadlock_lead_s, "
        "else the one with the longest way still to go (the least slack before the time limit, so a "
        "robot that gave way ranks higher each time); ties to the lowest index.",
    )
    deadlock_lead_s: float = Field(
        default=4.0,
        ge=0,
        description="With deadlock_priority remaining: how long the winner of a jam keeps the right "
        "of way over the robots it meets again (renewed by each jam it wins, lost by one it loses), "
        "so two robots in a corridor do not take turns at giving way [s].",
    )
    deadlock_retreat_s: float = Field(
        default=2.0,
        gt=0,
        description="How long a robot that gives way backs along its own path, at full speed [s].",
    )
    deadlock_release_s: float = Field(
        default=1.0,
        ge=0,
        description="After its retreat, the k-th robot of a jam in priority order (0: the first after "
        "the winner) waits k times this long where it backed to before going on, so a jam's robots "
        "come back one by one instead of all at once into the same jam [s]; 0: all at once.",
    )


@dataclasses.dataclass(frozen=True)
class MotionState(WorldState):
    """Positions (B, N, 2), path progress (B, N) and the expert's jam bookkeeping (B, N) change per
    step; goals (B, N, 2), obstacles (B, M, 3: centre, radius; radius 0 pads) and RRT paths
    (B, N, V, 2, padded with the goal) are the episode's and keep no time axis when states are
    stacked over time.

    The bookkeeping is the coordinated expert's memory, kept in the state (like ``progress``) so the
    expert stays a function of the state it labels: ``stall``, seconds a robot has been stalled
    short of its goal; ``retreat``, seconds it still gives way; ``anchor``, the arc length on its
    own path its retreat has reached; ``hold``, seconds it then still waits there before going on;
    ``lead``, seconds it keeps the right of way it won in a jam (``deadlock_priority: remaining``).
    All zero at the start (and when a file lacks them)."""

    progress: Array
    goals: Array
    obstacles: Array
    paths: Array
    stall: Array = dataclasses.field(default_factory=lambda: np.zeros(0))
    retreat: Array = dataclasses.field(default_factory=lambda: np.zeros(0))
    anchor: Array = dataclasses.field(default_factory=lambda: np.zeros(0))
    hold: Array = dataclasses.field(default_factory=lambda: np.zeros(0))
    lead: Array = dataclasses.field(default_factory=lambda: np.zeros(0))

    BOOKKEEPING: ClassVar[tuple[str, ...]] = ("stall", "retreat", "anchor", "hold", "lead")
    PER_STEP: ClassVar[tuple[str, ...]] = ("positions", "progress", *BOOKKEEPING)

    def __post_init__(self) -> None:
        for name in self.BOOKKEEPING:
            if np.size(getattr(self, name)) == 0 and np.size(self.progress):  # frozen: filled in once, here
                object.__setattr__(self, name, np.zeros(np.shape(self.progress)))

    @classmethod
    def stack_time(cls, states: Sequence[Self]) -> Self:
        first = states[0]
        per_step = {n: np.stack([getattr(s, n) for s in states], axis=1) for n in cls.PER_STEP}
        return dataclasses.replace(first, **per_step)

    @classmethod
    def concat(cls, states: Sequence[Self]) -> Self:
        """Concatenate along the batch axis, padding obstacles and paths to the largest count."""
        obstacles = _pad_stack([s.obstacles for s in states], axis=1, fill=np.array([FAR, FAR, 0.0]))
        paths = _pad_paths([s.paths for s in states])
        return cls(
            positions=np.concatenate([s.positions for s in states]),
            progress=np.concatenate([s.progress for s in states]),
            goals=np.concatenate([s.goals for s in states]),
            obstacles=obstacles,
            paths=paths,
            **{n: np.concatenate([getattr(s, n) for s in states]) for n in cls.BOOKKEEPING},
        )


def _pad_stack(arrays: Sequence[Array], axis: int, fill: Array) -> Array:
    width = max(a.shape[axis] for a in arrays)
    out = []
    for a in arrays:
        missing = width - a.shape[axis]
        if missing:
            shape = list(a.shape)
            shape[axis] = missing
            a = np.concatenate([a, np.broadcast_to(fill, shape).copy()], axis=axis)
        out.append(a)
    return np.concatenate(out, axis=0)


def _pad_paths(paths: Sequence[Array]) -> Array:
    """Paths (B, N, V, 2) of different V, padded by repeating each path's last vertex."""
    width = max(p.shape[2] for p in paths)
    out = []
    for p in paths:
        if p.shape[2] < width:
            tail = np.repeat(p[:, :, -1:], width - p.shape[2], axis=2)
            p = np.concatenate([p, tail], axis=2)
        out.append(p)
    return np.concatenate(out, axis=0)


# ---------------------------------------------------------------------- geometry (vectorized)
def path_lengths(paths: Array) -> Array:
    """Arc length at each vertex, (…, V); the last entry is the path's length."""
    seg = np.linalg.norm(np.diff(paths, axis=-2), axis=-1)
    return np.concatenate([np.zeros((*seg.shape[:-1], 1)), np.cumsum(seg, axis=-1)], axis=-1)


def point_at(paths: Array, lengths: Array, s: Array) -> Array:
    """Point at arc length ``s`` (…) on each path (…, V, 2), clamped to its ends."""
    v = paths.shape[-2]
    s = np.clip(s, 0.0, lengths[..., -1])
    index = np.clip((lengths <= s[..., None]).sum(axis=-1) - 1, 0, v - 2)
    start = np.take_along_axis(lengths, index[..., None], axis=-1)[..., 0]
    end = np.take_along_axis(lengths, index[..., None] + 1, axis=-1)[..., 0]
    a = np.take_along_axis(paths, index[..., None, None].repeat(2, -1), axis=-2)[..., 0, :]
    b = np.take_along_axis(paths, (index[..., None, None] + 1).repeat(2, -1), axis=-2)[..., 0, :]
    frac = np.where(end > start, (s - start) / np.where(end > start, end - start, 1.0), 0.0)
    return a + frac[..., None] * (b - a)


def project_progress(paths: Array, lengths: Array, points: Array, previous: Array, ahead: float) -> Array:
    """Arc length of the point of each path nearest ``points`` within [previous, previous + ahead]:
    progress never goes back, and cannot jump to a later pass of the path near the robot."""
    a, b = paths[..., :-1, :], paths[..., 1:, :]
    d = b - a
    seg2 = np.einsum("...d,...d->...", d, d)
    seg = np.sqrt(seg2)
    rel = points[..., None, :] - a
    t = np.clip(np.einsum("...d,...d->...", rel, d) / np.where(seg2 > 0, seg2, 1.0), 0.0, 1.0)
    s = np.clip(lengths[..., :-1] + t * seg, previous[..., None], previous[..., None] + ahead)
    # The point at the clipped arc length on the same segment (the window may cut it).
    t = np.clip((s - lengths[..., :-1]) / np.where(seg > 0, seg, 1.0), 0.0, 1.0)
    near = a + t[..., None] * d
    dist2 = np.sum((near - points[..., None, :]) ** 2, axis=-1)
    # Segments outside the window entirely are not candidates.
    outside = (lengths[..., 1:] < previous[..., None]) | (lengths[..., :-1] > previous[..., None] + ahead)
    dist2 = np.where(outside, np.inf, dist2)
    best = np.argmin(dist2, axis=-1)
    found = np.take_along_axis(s, best[..., None], axis=-1)[..., 0]
    return np.where(np.isfinite(dist2.min(axis=-1)), np.maximum(previous, found), previous)


def obstacle_offsets(positions: Array, obstacles: Array) -> tuple[Array, Array]:
    """Unit vectors from each obstacle's nearest point to each robot (…, N, M, 2), pointing out of
    the obstacle, and the distance to its surface (…, N, M), negative inside; r_io is their product."""
    rel = positions[..., :, None, :] - obstacles[..., None, :, :2]
    centre = np.linalg.norm(rel, axis=-1)
    surface = centre - obstacles[..., None, :, 2]
    return rel / np.maximum(centre, 1e-9)[..., None], surface


def _inverse_power_sums(
    direction: Array, distance: Array, sensed: NDArray[np.bool_], floor: float
) -> tuple[Array, Array]:
    """Σ r/‖r‖⁴ and Σ r/‖r‖² (r = distance · direction) over the sensed entries of the
    second-to-last axis; distances are floored at ``floor`` so a robot inside an obstacle or
    touching another robot keeps finite features that still push it out."""
    dist = np.maximum(distance, floor)
    inv4 = np.where(sensed, dist**-3, 0.0)[..., None] * direction
    inv2 = np.where(sensed, dist**-1, 0.0)[..., None] * direction
    return inv4.sum(axis=-2), inv2.sum(axis=-2)


def paper_architecture() -> ModelConfig:
    """The paper's motion controller: 2×128 encoder, two GGNN layers F=30, K=2, 2×128 readout,
    velocity out (‖·‖∞ ≤ 1 m/s per component, then the task's ‖u‖₂ ≤ 1 m/s)."""
    return ModelConfig(
        input_features=10,
        output_features=2,
        max_output=1.0,
        encoder_hidden=[128],
        encoder_output=128,
        ggnn_features=[30, 30],
        taps=2,
        support=SupportKind.RANDOM_WALK_LAPLACIAN,
        output_filter_features=30,
        readout_hidden=[128, 128],
    )


class MotionTask(Task[MotionState, MotionConfig]):
    """N single integrators reaching their goals among disc obstacles, RRT + MPC expert."""

    name: ClassVar[str] = "motion"
    state_type: ClassVar[type[WorldState]] = MotionState
    config_type: ClassVar[type[TaskConfig]] = MotionConfig
    input_features: ClassVar[int] = 10
    output_features: ClassVar[int] = 2
    dataset_defaults: ClassVar[dict[str, Any]] = {"trajectories": 40, "team_sizes": [10]}
    selection_metrics: ClassVar[tuple[tuple[str, Literal["min", "max"]], ...]] = (
        ("success", "max"),
        ("arrived", "max"),
    )
    headline_metrics: ClassVar[dict[str, str]] = {
        "flow_time": "flow time Σ_i T_i [s]",
        "travel_time_increase": "travel-time increase (T_f − T_f*)/T_f*",
    }

    def default_architecture(self) -> ModelConfig:
        return paper_architecture().replace(max_output=self.config.max_speed)

    # ------------------------------------------------------------ maps, starts and goals
    def _obstacles(self, rng: np.random.Generator, grid: Array) -> Array:
        """Discs placed uniformly until their union covers ``obstacle_density`` of the map
        (measured on the raster ``grid`` of cell centres, (G, G, 2))."""
        from swarm_runtime.tasks._motion_expert import occupancy

        c = self.config
        covered = np.zeros(grid.shape[:2], dtype=bool)
        discs: list[tuple[float, float, float]] = []
        while covered.mean() < c.obstacle_density:
            centre = rng.uniform(0.0, c.map_size, size=2)
            radius = rng.uniform(*c.obstacle_radius)
            disc = (float(centre[0]), float(centre[1]), float(radius))
            occupancy(np.array([disc]), c.map_size, out=covered)  # in place: a disc touches its box
            discs.append(disc)
        return np.array(discs, dtype=float).reshape(-1, 3)

    def _spread_points(
        self, candidates: Array, count: int, rng: np.random.Generator, separation: float
    ) -> Array:
        """``count`` points drawn from ``candidates`` (K, 2), pairwise at least ``separation`` apart."""
        points: list[Array] = []
        for _attempt in range(100 * count + 1000):
            p = candidates[rng.integers(len(candidates))] + rng.uniform(-0.025, 0.025, size=2)
            if all(np.linalg.norm(p - q) >= separation for q in points):
                points.append(p)
                if len(points) == count:
                    return np.array(points)
        raise RuntimeError(
            f"cannot place {count} robots {separation:g} m apart in this map's free space; lower "
            "obstacle_density or the team size"
        )

    def _sample_one(self, num_agents: int, rng: np.random.Generator) -> tuple[Array, Array, Array]:
        from scipy import ndimage

        from swarm_runtime.tasks._motion_expert import RASTER, clearance, free_space

        c = self.config
        cells = round(c.map_size / RASTER)
        axis = (np.arange(cells) + 0.5) * RASTER
        grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1)
        for _map in range(20):
            obstacles = self._obstacles(rng, grid)
            distance = clearance(obstacles, c.map_size)
            # Connected as the planner sees the map: a gap the MPC's walls close does not connect.
            labels, count = ndimage.label(free_space(distance, c.robot_radius + c.obstacle_clearance))
            if count == 0:
                continue
            largest = 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
            roomy = (distance >= c.start_clearance + RASTER) & (labels == largest)
            # A margin from the map's edge, where the MPC's walls sit.
            edge = round(c.start_clearance / RASTER)
            roomy[:edge] = roomy[-edge:] = False
            roomy[:, :edge] = roomy[:, -edge:] = False
            candidates = grid[roomy]
            if len(candidates) < 4 * num_agents:
                continue
            try:
                starts = self._spread_points(candidates, num_agents, rng, c.start_separation)
                goals = self._spread_points(candidates, num_agents, rng, c.start_separation)
            except RuntimeError:
                continue
            return obstacles, starts, goals
        raise RuntimeError(
            f"no map with room for {num_agents} robots at density {c.obstacle_density:g} in 20 tries"
        )

    def sample_initial_states(self, num_agents: int, count: int, rng: np.random.Generator) -> MotionState:
        """Maps, starts, goals, and each robot's RRT path (planned here, seeded per map and robot)."""
        if num_agents < 2:
            raise ValueError(f"motion control needs at least 2 robots, got {num_agents}")
        maps = [self._sample_one(num_agents, rng) for _ in range(count)]
        map_seeds = rng.integers(1, 2**31 - 1, size=count)
        paths = [
            self._plan_paths(obstacles, starts, goals, int(seed))
            for (obstacles, starts, goals), seed in zip(maps, map_seeds, strict=True)
        ]
        obstacles = _pad_stack([m[0][None] for m in maps], axis=1, fill=np.array([FAR, FAR, 0.0]))
        return MotionState(
            positions=np.stack([m[1] for m in maps]),
            progress=np.zeros((count, num_agents)),
            goals=np.stack([m[2] for m in maps]),
            obstacles=obstacles,
            paths=_pad_paths([p[None] for p in paths]),
        )

    def _plan_paths(self, obstacles: Array, starts: Array, goals: Array, seed: int) -> Array:
        """One Informed RRT* path per robot (N, V, 2), padded with the goal; a path the planner
        could not make exact within 8× the iterations falls back to the straight line (the MPC's
        constraints then do the avoiding; counted nowhere, documented)."""
        from swarm_runtime.tasks._motion_expert import PathPlanner

        c = self.config
        planner = PathPlanner(obstacles, c.map_size, c.robot_radius + c.obstacle_clearance)
        planned = [
            planner.plan(
                start,
                goal,
                seed=(seed + 7919 * i) % (2**31 - 1),
                iterations=c.planner_iterations,
                raster_shortest=c.raster_shortest,
            )
            for i, (start, goal) in enumerate(zip(starts, goals, strict=True))
        ]
        width = max(len(p) for p in planned)
        return np.stack([np.concatenate([p, np.repeat(p[-1:], width - len(p), axis=0)]) for p in planned])

    # ------------------------------------------------------------ dynamics, expert, features
    def step(self, state: MotionState, actions: Array) -> MotionState:
        """Single integrators with the speed bound; then the expert's bookkeeping: path progress,
        and with ``coordination`` which robots are stalled and which give way."""
        c = self.config
        speed = np.linalg.norm(actions, axis=-1, keepdims=True)
        u = actions * np.minimum(1.0, c.max_speed / np.maximum(speed, 1e-12))
        positions = state.positions + c.time_step * u
        lengths = path_lengths(state.paths)
        progress = project_progress(state.paths, lengths, positions, state.progress, ahead=1.0)
        moved = dataclasses.replace(state, positions=positions, progress=progress)
        if not c.coordination:
            return moved
        return self._give_way(state, moved, lengths)

    def _give_way(self, before: MotionState, after: MotionState, lengths: Array) -> MotionState:
        """Jam resolution (docs/motion.md, "Expert"). A robot short of its goal that moved less than
        a fifth of full speed for ``deadlock_stall_s`` is stalled; the robots linked to a stalled
        one by gaps under the separation plus 0.25 m form a jam, in which one robot short of its goal
        goes on, by a fixed priority (the longest path, then the lowest index), and every other one
        (parked robots too) backs along its own path for ``deadlock_retreat_s`` at full speed, its
        progress going back with it, then waits there ``deadlock_release_s`` times its rank among
        them, so they come back one by one. A fixed total order means two robots never take turns
        at losing, and the robots with the most to do within the time limit lose least; the jam's
        stall clocks restart, giving the winner time to move. ``lengths``: the paths' arc lengths
        (B, N, V), which ``step`` has computed."""
        from scipy.sparse.csgraph import connected_components

        c = self.config
        dt = c.time_step
        arrived = np.linalg.norm(after.positions - after.goals, axis=-1) <= c.goal_tolerance
        slow = np.linalg.norm(after.positions - before.positions, axis=-1) < 0.2 * c.max_speed * dt
        retreat = np.maximum(before.retreat - dt, 0.0)
        # The wait starts when the retreat ends: a robot backs first, then holds where it backed to.
        hold = np.where(before.retreat > 0, before.hold, before.hold - dt)
        hold = np.where(hold > 1e-9, hold, 0.0)  # k waits of a step each end after k steps
        giving_way = (retreat > 0) | (hold > 0)
        lead = np.maximum(before.lead - dt, 0.0)
        anchor = np.where(retreat > 0, np.maximum(before.anchor - c.max_speed * dt, 0.0), before.anchor)
        # Progress goes back with a retreat, so the robot does not rush back to where it gave way.
        yielded = (before.retreat > 0) | (before.hold > 0)
        progress = np.where(yielded, np.minimum(after.progress, anchor), after.progress)
        stall = np.where(slow & ~arrived & ~giving_way, before.stall + dt, 0.0)
        stalled = stall >= c.deadlock_stall_s - 1e-9
        for b in np.flatnonzero(stalled.any(axis=1)):
            p = after.positions[b]
            gaps = np.linalg.norm(p[:, None] - p[None], axis=-1)
            linked = gaps < c.robot_separation + 0.25
            _, label = connected_components(linked, directed=False)
            for jam in np.unique(label[stalled[b]]):
                members = np.flatnonzero(label == jam)
                if len(members) < 2 or arrived[b, members].all():
                    continue  # a robot stalled alone (an obstacle's corner): nothing to give way to
                # A fixed priority, so two robots never take turns at losing: the longest path
                # first (the robot with the most to do within the time limit), then the lowest index.
                # Or the longest way left, the right of way a robot won ranking first: without it,
                # two robots in a corridor would give way to each other in turn. The robots at their
                # goals rank last: they wait longest before coming back.
                to_go, leading = lengths[b, members, -1], np.zeros(len(members), dtype=bool)
                if c.deadlock_priority == "remaining":
                    to_go, leading = to_go - progress[b, members], lead[b, members] > 0
                ranked = members[np.lexsort((members, -to_go, ~leading, arrived[b, members]))]
                losers = ranked[1:][~giving_way[b, ranked[1:]]]  # ranked[0], the winner, goes on
                if c.deadlock_priority == "remaining":
                    lead[b, members] = 0.0
                    lead[b, ranked[0]] = c.deadlock_lead_s
                retreat[b, losers] = c.deadlock_retreat_s
                hold[b, losers] = c.deadlock_release_s * np.arange(len(losers))
                # Where the robot is on its own path (it may have been pushed back from its progress).
                anchor[b, losers] = project_progress(
                    after.paths[b, losers], lengths[b, losers], p[losers], np.zeros(len(losers)), ahead=1e9
                )
                anchor[b, losers] = np.minimum(anchor[b, losers], progress[b, losers])
                stall[b, members] = 0.0
        return dataclasses.replace(
            after, progress=progress, stall=stall, retreat=retreat, anchor=anchor, hold=hold, lead=lead
        )

    def step_reach(self, state: MotionState) -> Array:
        """The speed bound: a step moves a robot by at most T·v_max."""
        return np.full(state.positions.shape[:2], self.config.time_step * self.config.max_speed)

    def expert_actions(self, state: MotionState) -> Array:
        from swarm_runtime.tasks._motion_expert import MpcProblem

        c = self.config
        lengths = path_lengths(state.paths)
        horizon = np.arange(1, c.mpc_horizon + 1) * c.time_step * c.max_speed
        s = state.progress[..., None] + horizon  # (B, N, H)
        # A robot giving way tracks its own path backward from its anchor, kept to the right of it
        # by the separation: two robots face to face in the open do not stay on one line.
        # After its retreat, a robot waiting for its turn holds its reference where it backed to.
        backing = state.retreat[..., None] > 0
        giving_way = backing | (state.hold[..., None] > 0)
        backward = np.maximum(state.anchor[..., None] - horizon, 0.0)
        s = np.where(backing, backward, np.where(giving_way, state.anchor[..., None], s))
        references = point_at(state.paths[:, :, None], lengths[:, :, None], s)  # (B, N, H, 2)
        if giving_way.any():
            ahead = point_at(state.paths, lengths, state.anchor + 0.05) - point_at(
                state.paths, lengths, state.anchor - 0.05
            )
            right = np.stack([ahead[..., 1], -ahead[..., 0]], axis=-1)
            right /= np.maximum(np.linalg.norm(right, axis=-1, keepdims=True), 1e-12)
            references = references + np.where(
                giving_way[..., None], c.robot_separation * right[:, :, None], 0.0
            )
        problem = MpcProblem(
            time_step=c.time_step,
            max_speed=c.max_speed,
            map_size=c.map_size,
            robot_separation=c.robot_separation,
            obstacle_margin=c.robot_radius + c.obstacle_clearance,
            effort_weight=c.mpc_effort_weight,
            slack_weight=c.mpc_slack_weight,
            linearizations=c.mpc_linearizations,
        )
        out = np.zeros_like(state.positions)
        for b in range(state.batch):
            out[b] = problem.solve(state.positions[b], references[b], state.obstacles[b])
        return out

    def observations(self, state: MotionState) -> Array:
        c = self.config
        if c.rrt_guidance:
            lengths = path_lengths(state.paths)
            target = point_at(state.paths, lengths, state.progress + c.sensing_range)
        else:
            target = state.goals
        outward, surface = obstacle_offsets(state.positions, state.obstacles)
        sensed = (surface <= c.sensing_range) & (state.obstacles[..., None, :, 2] > 0)
        obs4, obs2 = _inverse_power_sums(outward, surface, sensed, floor=c.robot_radius / 2)
        rel = state.positions[..., :, None, :] - state.positions[..., None, :, :]
        dist = np.linalg.norm(rel, axis=-1)
        n = state.num_agents
        near = (dist <= c.sensing_range) & ~np.eye(n, dtype=bool)
        away = rel / np.maximum(dist, 1e-12)[..., None]
        rob4, rob2 = _inverse_power_sums(away, dist, near, floor=c.robot_radius / 2)
        return np.concatenate([state.positions - target, obs4, obs2, rob4, rob2], axis=-1)

    def rewards(self, state: MotionState, actions: Array, next_state: MotionState) -> Array:
        """Progress toward the goal over the step, in units of a full-speed step (1 for moving
        straight at the goal at full speed, 0 once there), plus :data:`COLLISION_REWARD` for a robot
        that ends the step in collision with another robot or an obstacle (the metrics' definitions)."""
        c = self.config
        before = np.linalg.norm(state.positions - state.goals, axis=-1)
        after = np.linalg.norm(next_state.positions - next_state.goals, axis=-1)
        reward = (before - after) / (c.max_speed * c.time_step)
        p = next_state.positions
        dist = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
        dist[:, np.arange(p.shape[1]), np.arange(p.shape[1])] = np.inf
        _, surface = obstacle_offsets(p, next_state.obstacles)
        surface = np.where(next_state.obstacles[:, None, :, 2] > 0, surface, np.inf)
        robot_hit = dist.min(axis=-1) < 2 * c.robot_radius
        hit = robot_hit | (surface.min(axis=-1, initial=np.inf) < c.robot_radius)
        return np.asarray(reward + np.where(hit, COLLISION_REWARD, 0.0), dtype=np.float64)

    def step_metrics(self, state: MotionState) -> dict[str, float]:
        """The fraction of robots at their goal and the closest robot–robot distance (trajectory 0)."""
        p = state.positions[0]
        at_goal = np.linalg.norm(p - state.goals[0], axis=-1) <= self.config.goal_tolerance
        dist = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(dist, np.inf)
        return {"arrived": float(at_goal.mean()), "min_distance": float(dist.min())}

    # ------------------------------------------------------------ metrics
    def metrics(self, rollout: Rollout[MotionState]) -> list[dict[str, float | bool]]:
        """Per trajectory (docs/motion.md):

        - ``robot_collision``: two robots ever closer than twice ``robot_radius``;
        - ``obstacle_collision``: a robot ever closer to an obstacle's surface than ``robot_radius``;
        - a robot never within ``goal_tolerance`` of its goal by the time limit is either stuck, when
          it moved less than a tenth of full speed's distance over the last ``LATE_WINDOW_S``, or
          late, still on its way: ``deadlock``, some robot stuck; ``late``, some robot late;
        - ``failure``: any of them; ``success`` 1.0 or 0.0 (a number, for trends);
        - ``flow_time``: Σ_i T_i, T_i the time robot i first reaches its goal [s] (NaN unless all did),
          ``makespan``: max_i T_i; ``arrived``: the fraction of robots that reached their goal;
        - ``min_distance`` (robot–robot) and ``min_clearance`` (robot–obstacle surface) [m];
        - ``travel_time_increase``: (T_f − T_f*)/T_f* with the expert's flow time from the same start
          (added by the evaluation when the expert ran; NaN unless both succeeded).
        """
        c = self.config
        s = rollout.states
        positions = s.positions  # (B, T+1, N, 2)
        steps = positions.shape[1]
        n = positions.shape[2]
        off_diagonal = ~np.eye(n, dtype=bool)
        records: list[dict[str, float | bool]] = []
        for b in range(positions.shape[0]):
            p = positions[b]
            rel = p[:, :, None, :] - p[:, None, :, :]
            dist = np.linalg.norm(rel, axis=-1)[:, off_diagonal]
            min_distance = float(dist.min())
            real = s.obstacles[b][s.obstacles[b][:, 2] > 0]
            if len(real):
                _, surface = obstacle_offsets(p, real)
                min_clearance = float(surface.min())
            else:
                min_clearance = float("inf")
            at_goal = np.linalg.norm(p - s.goals[b][None], axis=-1) <= c.goal_tolerance  # (T+1, N)
            reached = at_goal.any(axis=0)
            first = np.where(reached, at_goal.argmax(axis=0), steps)
            times = first * c.time_step
            robot_collision = min_distance < 2 * c.robot_radius
            obstacle_collision = min_clearance < c.robot_radius
            window = min(round(LATE_WINDOW_S / c.time_step), steps - 1)
            recent = np.linalg.norm(p[-1] - p[-1 - window], axis=-1)
            moving = recent >= 0.1 * c.max_speed * window * c.time_step
            deadlock = bool((~reached & ~moving).any())
            late = bool((~reached & moving).any())
            incomplete = not bool(reached.all())
            failure = robot_collision or obstacle_collision or incomplete
            records.append(
                {
                    "flow_time": float(times.sum()) if not incomplete else float("nan"),
                    "makespan": float(times.max()) if not incomplete else float("nan"),
                    "travel_time_increase": float("nan"),
                    "arrived": float(reached.mean()),
                    "min_distance": min_distance,
                    "min_clearance": min_clearance,
                    "success": 0.0 if failure else 1.0,
                    "robot_collision": bool(robot_collision),
                    "obstacle_collision": bool(obstacle_collision),
                    "deadlock": deadlock,
                    "late": late,
                    "failure": bool(failure),
                }
            )
        return records

    def relative_to_expert(
        self, metrics: dict[str, float | bool], expert: dict[str, float | bool]
    ) -> dict[str, float]:
        """(T_f − T_f*)/T_f* on runs where both the controller and the expert succeeded."""
        if metrics["failure"] or expert["failure"]:
            return {"travel_time_increase": float("nan")}
        reference = float(expert["flow_time"])
        return {"travel_time_increase": (float(metrics["flow_time"]) - reference) / reference}

    @classmethod
    def summary_line(cls, metrics: dict[str, Any]) -> str:
        parts = [f"success {metrics.get('success')}", f"arrived {float(metrics.get('arrived', 0.0)):.0%}"]
        if isinstance(metrics.get("flow_time"), int | float) and np.isfinite(metrics["flow_time"]):
            parts.append(f"flow time {float(metrics['flow_time']):.1f} s")
        kinds = [k for k in ("robot_collision", "obstacle_collision", "deadlock", "late") if metrics.get(k)]
        return ", ".join(parts + ([f"failed: {', '.join(kinds)}"] if kinds else []))

    def scene(self, states: WorldState, index: int) -> Scene:
        """Obstacles as filled discs, goals as crosses."""
        assert isinstance(states, MotionState)
        angles = np.linspace(0.0, 2.0 * np.pi, 33)
        circle = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
        discs = tuple(o[:2] + o[2] * circle for o in states.obstacles[index] if o[2] > 0)
        goals = states.goals[index]
        points = tuple(
            ScenePoint((float(g[0]), float(g[1])), "goal" if i == 0 else "") for i, g in enumerate(goals)
        )
        return Scene(points=points, polygons=discs)

    # ------------------------------------------------------------ the paper's evaluation
    def evaluation_suites(self) -> dict[str, list[Condition]]:
        """``paper``: Fig. 5's three sets (team size, range, obstacle density; all delayed) and
        Fig. 6's GGNN+RRT at N = 50, 30 %."""
        return _paper_suites()

    def paper_claims(self) -> list[PaperClaim]:
        return _paper_claims()


# ------------------------------------------------------------------ the paper's evaluation (Sect. VI-B)
TEAM, RANGE, DENSITY, GUIDED = "team size", "communication range", "obstacle density", "RRT guidance"


def _density(
    value: float, sweep: str, agents: int = 10, radius: float = 4.0, guided: bool = False
) -> Condition:
    overrides: tuple[tuple[str, Any], ...] = (("obstacle_density", value),)
    tag = f"{value:.0%} obstacles"
    if guided:
        overrides += (("rrt_guidance", True),)
        tag += ", RRT-guided"
    return Condition(agents, radius, FilterForm.DELAYED, sweep, overrides=overrides, tag=tag)


def _paper_suites() -> dict[str, list[Condition]]:
    return {
        "paper": [_density(0.2, TEAM, agents=n) for n in (10, 30, 50)]
        + [_density(0.2, RANGE, radius=r) for r in (2.0, 3.0, 4.0, 6.0)]
        + [_density(d, DENSITY) for d in (0.1, 0.2, 0.3)]
        + [_density(0.3, GUIDED, agents=50, guided=True)],
    }


def _keys(sweep: str) -> tuple[str, ...]:
    return tuple(c.key for c in _paper_suites()["paper"] if c.sweep == sweep)


def _paper_claims() -> list[PaperClaim]:
    team, ranges, density, guided = _keys(TEAM), _keys(RANGE), _keys(DENSITY), _keys(GUIDED)
    return [
        PaperClaim(
            "sGGNN succeeds more often than GGNN at every team size.",
            "lower",
            "failure",
            team,
            paper="Fig. 5b: sGGNN 65 % → 45 %, GGNN below 30 %",
        ),
        PaperClaim(
            "Success falls as the team grows.",
            "increasing",
            "failure",
            team,
            axis="agents",
            paper="Fig. 5b: sGGNN 65 % at N = 10 → 45 % at N = 50",
        ),
        PaperClaim(
            "The travel-time increase is comparable for the two controllers (team size).",
            "no_difference",
            "travel_time_increase",
            team,
            paper="Fig. 5a",
        ),
        PaperClaim(
            "Over the communication range sGGNN succeeds more often (GGNN collides more at short range).",
            "lower",
            "failure",
            ranges,
            paper="Fig. 5d: sGGNN steady, GGNN more robot–robot collisions at small R",
        ),
        PaperClaim(
            "sGGNN succeeds more often than GGNN at every obstacle density.",
            "lower",
            "failure",
            density,
            paper="Fig. 5f",
        ),
        PaperClaim(
            "Success falls as obstacles get denser.",
            "increasing",
            "failure",
            density,
            axis="obstacle_density",
            paper="Fig. 5f: sGGNN 80 % at 10 % → 45 % at 30 %",
        ),
        PaperClaim(
            "sGGNN's travel-time increase is lower than GGNN's over the densities.",
            "lower",
            "travel_time_increase",
            density,
            paper="Fig. 5e: 'lower average flow time'",
        ),
        PaperClaim(
            "Following its RRT path, sGGNN never fails (N = 50, 30 %).",
            "never_fails",
            "failure",
            guided,
            paper="Fig. 6b: 100 % success, travel-time increase ≈ 0.01",
        ),
        PaperClaim(
            "Following its RRT path, GGNN fails more often than sGGNN (robot–robot collisions).",
            "lower",
            "failure",
            guided,
            paper="Fig. 6b",
        ),
    ]
