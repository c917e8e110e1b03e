"""Flocking with a leader (the paper's Sect. VI-A), vectorized over (trajectories × agents).

Dynamics: double integrator r⁺ = r + T v, v⁺ = v + T u, with u clipped to
±u_max per axis. Expert (centralized, after Tolstaya et al. and Tanner et al.):

- followers: u_i = −(L v)_i − ∇_{r_i} CA
- leader:    u_l = −W_p (r_l − d) − W_v v_l − ∇_{r_l} CA   (W_v: damping, docs/flocking.md)

with the Tanner potential CA(r) = 1/‖r‖² + log ‖r‖² on pairs closer than R_CA,
whose gradient −r/‖r‖⁴ + r/‖r‖² makes −∇CA push agents apart and vanishes
at ‖r‖ = 1 (the paper prints both terms with a minus sign; see docs/flocking.md).

Observation of agent i (10 features, from its own sensing within R_CA):
[v_i, Σ r_ij/‖r_ij‖⁴, Σ r_ij/‖r_ij‖², (r_l − d if leader else 0), one-hot role
([1, 0] leader, [0, 1] follower)].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from enum import StrEnum
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from swarm_runtime.model.config import FilterForm, ModelConfig
from swarm_runtime.model.support import SupportKind, disk_adjacency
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


class ConsensusGraph(StrEnum):
    """Which graph's Laplacian the follower expert uses for −L v."""

    COMPLETE = "complete"
    """Every agent (centralized, as in Tolstaya et al.'s expert); the default."""
    COMMUNICATION = "communication"
    """The range graph of radius R at the current step."""


class FlockingConfig(TaskConfig):
    """Parameters of the flocking task; defaults are the paper's."""

    time_step: float = Field(default=0.01, gt=0, description="Sampling time T [s].")
    duration: float = Field(default=2.5, gt=0, description="Episode length [s] (2.5 s → 250 steps).")
    max_acceleration: float = Field(default=5.0, gt=0, description="Control saturation per axis [m/s²].")
    communication_range: float = Field(
        default=4.0, gt=0, description="Range R of the communication graph [m]."
    )
    sensing_range: float = Field(default=1.0, gt=0, description="Collision-avoidance sensing range R_CA [m].")
    leader_gain: float = Field(default=1.0, gt=0, description="Leader position gain W_p [1/s²].")
    leader_damping: float = Field(
        default=2.0,
        ge=0,
        description=(
            "Leader velocity damping W_v [1/s] (not in the paper's law, which leaves it open): "
            "2·√W_p makes the leader critically damped, so it neither overshoots its target nor "
            "carries its random initial velocity past it."
        ),
    )
    consensus_graph: ConsensusGraph = Field(
        default=ConsensusGraph.COMPLETE, description="Graph of the expert's velocity consensus term −L v."
    )
    initial_min_distance: float = Field(
        default=0.6, gt=0, description="Smallest initial inter-agent distance [m]."
    )
    initial_max_distance: float = Field(
        default=1.0, gt=0, description="Each new agent starts this close to an agent already placed [m]."
    )
    initial_speed: float = Field(
        default=2.0, ge=0, description="Initial velocities uniform in ±this per axis [m/s]."
    )
    target_box: float = Field(
        default=20.0, gt=0, description="Side of the square, centred on the leader, of targets [m]."
    )
    collision_distance: float = Field(
        default=0.05,
        gt=0,
        description="Failure (collision): two agents ever closer than this [m] (docs/flocking.md).",
    )
    divergence_margin: float = Field(
        default=1.0,
        ge=0,
        description=(
            "Failure (leader divergence): the leader ends more than this farther from its target "
            "than it began [m]."
        ),
    )
    split_distance: float = Field(
        default=8.0,
        gt=0,
        description=(
            "Failure: the final range graph of this radius is disconnected (team split). "
            "Twice R by default: the expert's followers lag the leader by a few metres."
        ),
    )
    split_range_multiple: float | None = Field(
        default=None,
        gt=0,
        description=(
            "Judge the split relative to the communication range instead: the final graph of radius "
            "this × R (e.g. 2: 8 m at R = 4 m, 4 m at R = 2 m); None keeps split_distance fixed "
            "(a sensitivity arm of the paper's unstated rule, docs/flocking.md)."
        ),
    )

    @property
    def split_radius(self) -> float:
        """The radius of the final graph a team split is judged on [m]."""
        if self.split_range_multiple is not None:
            return self.split_range_multiple * self.communication_range
        return self.split_distance


@dataclasses.dataclass(frozen=True)
class FlockingState(WorldState):
    """Flocking world: positions and velocities (B, N, 2), leader index (B,), target (B, 2)."""

    velocities: Array
    leader: NDArray[np.int64]
    target: Array


def pairwise_offsets(positions: Array) -> tuple[Array, Array]:
    """r_ij = r_i − r_j, shape (…, N, N, 2), and ‖r_ij‖², shape (…, N, N)."""
    diff = positions[..., :, None, :] - positions[..., None, :, :]
    return diff, np.einsum("...d,...d->...", diff, diff)


def repulsion_sums(positions: Array, sensing_range: float) -> tuple[Array, Array]:
    """Σ_{j ∈ NS_i} r_ij/‖r_ij‖⁴ and Σ r_ij/‖r_ij‖² over neighbours sensed within R_CA."""
    diff, dist2 = pairwise_offsets(positions)
    n = positions.shape[-2]
    sensed = (dist2 <= sensing_range**2) & ~np.eye(n, dtype=bool)
    safe = np.where(sensed, dist2, 1.0)
    inv4 = np.where(sensed, 1.0 / (safe * safe), 0.0)
    inv2 = np.where(sensed, 1.0 / safe, 0.0)
    return np.einsum("...ij,...ijd->...id", inv4, diff), np.einsum("...ij,...ijd->...id", inv2, diff)


def connected_components(adjacency: Array) -> int:
    """Number of connected components of one undirected graph (N, N)."""
    n = adjacency.shape[0]
    seen = np.zeros(n, dtype=bool)
    components = 0
    for start in range(n):
        if seen[start]:
            continue
        components += 1
        frontier = [start]
        seen[start] = True
        while frontier:
            node = frontier.pop()
            for nxt in np.flatnonzero(adjacency[node] > 0):
                if not seen[nxt]:
                    seen[nxt] = True
                    frontier.append(int(nxt))
    return components


def paper_architecture() -> ModelConfig:
    """The paper's flocking controller: 2×128 encoder, one GGNN layer F=50, K=2, 2×128 readout."""
    return ModelConfig(
        input_features=10,
        output_features=2,
        max_output=5.0,
        encoder_hidden=[128],
        encoder_output=128,
        ggnn_features=[50],
        taps=2,
        support=SupportKind.RANDOM_WALK_LAPLACIAN,
        output_filter_features=50,
        readout_hidden=[128, 128],
    )


class FlockingTask(Task[FlockingState, FlockingConfig]):
    """Flocking of N double integrators behind one leader that steers toward a target."""

    name: ClassVar[str] = "flocking"
    state_type: ClassVar[type[WorldState]] = FlockingState
    config_type: ClassVar[type[TaskConfig]] = FlockingConfig
    input_features: ClassVar[int] = 10
    output_features: ClassVar[int] = 2
    dataset_defaults: ClassVar[dict[str, Any]] = {"trajectories": 120, "team_sizes": [4, 6, 10, 12, 15]}
    selection_metrics: ClassVar[tuple[tuple[str, Literal["min", "max"]], ...]] = (
        ("failure", "min"),
        ("flocking_error", "min"),
    )
    headline_metrics: ClassVar[dict[str, str]] = {
        "flocking_error": "flocking error J(v) [m²/s²]",
        "leader_error": "leader error e_f / e_s",
    }

    def default_architecture(self) -> ModelConfig:
        """Encoder 2×128, one GGNN layer F=50, K=2, readout 2×128, random-walk normalized Laplacian."""
        return paper_architecture().replace(max_output=self.config.max_acceleration)

    def scene(self, states: WorldState, index: int) -> Scene:
        """The leader drawn apart, its target as a cross."""
        assert isinstance(states, FlockingState)
        target = states.target[index].reshape(-1, 2)[0]
        return Scene(
            highlight=int(np.asarray(states.leader[index]).reshape(-1)[0]),
            highlight_label="leader",
            points=(ScenePoint((float(target[0]), float(target[1])), "target"),),
        )

    # ------------------------------------------------------------ initial conditions
    def _place_team(self, num_agents: int, rng: np.random.Generator) -> Array:
        """Grow a cluster: each agent within [d_min, d_max] of a placed one, ≥ d_min from all."""
        c = self.config
        positions = np.zeros((num_agents, 2))
        for k in range(1, num_agents):
            for _attempt in range(10_000):
                anchor = positions[rng.integers(k)]
                radius = rng.uniform(c.initial_min_distance, c.initial_max_distance)
                angle = rng.uniform(0.0, 2.0 * np.pi)
                candidate = anchor + radius * np.array([np.cos(angle), np.sin(angle)])
                if np.all(np.linalg.norm(positions[:k] - candidate, axis=1) >= c.initial_min_distance):
                    positions[k] = candidate
                    break
            else:  # pragma: no cover - geometric packing always leaves room on the rim
                raise RuntimeError("could not place agents with the requested spacing")
        centred: Array = positions - positions.mean(axis=0)
        return centred

    def sample_initial_states(self, num_agents: int, count: int, rng: np.random.Generator) -> FlockingState:
        if num_agents < 2:
            raise ValueError(f"flocking needs at least 2 agents, got {num_agents}")
        c = self.config
        positions = np.stack([self._place_team(num_agents, rng) for _ in range(count)])
        velocities = rng.uniform(-c.initial_speed, c.initial_speed, size=(count, num_agents, 2))
        leader = rng.integers(num_agents, size=count)
        leader_pos = positions[np.arange(count), leader]
        target = leader_pos + rng.uniform(-c.target_box / 2, c.target_box / 2, size=(count, 2))
        return FlockingState(positions=positions, velocities=velocities, leader=leader, target=target)

    # ------------------------------------------------------------ dynamics and expert
    def step(self, state: FlockingState, actions: Array) -> FlockingState:
        u = np.clip(actions, -self.config.max_acceleration, self.config.max_acceleration)
        dt = self.config.time_step
        return dataclasses.replace(
            state, positions=state.positions + dt * state.velocities, velocities=state.velocities + dt * u
        )

    def step_reach(self, state: FlockingState) -> Array:
        """Exact: a step moves positions by T·v, before the action acts."""
        reach: Array = self.config.time_step * np.linalg.norm(state.velocities, axis=-1)
        return reach

    def _leader_mask(self, state: FlockingState) -> Array:
        mask = np.zeros(state.positions.shape[:2], dtype=bool)
        mask[np.arange(state.batch), state.leader.astype(int)] = True
        return mask

    def evaluation_suites(self) -> dict[str, list[Condition]]:
        """``paper``: the three sets of Fig. 3 (N sweep, R sweep at N = 25, N sweep with delay);
        ``laplacian``: the R sweep of Fig. 4 (N = 25)."""
        return _paper_suites()

    def paper_claims(self) -> list[PaperClaim]:
        """The statements of Sect. VI-A about those sets."""
        return _paper_claims()

    def expert_actions(self, state: FlockingState) -> Array:
        c = self.config
        inv4_sum, inv2_sum = repulsion_sums(state.positions, c.sensing_range)
        avoidance = inv4_sum - inv2_sum  # −∇CA, Tanner potential: repulsive inside R_CA
        v = state.velocities
        if c.consensus_graph is ConsensusGraph.COMPLETE:
            n = state.num_agents
            consensus = -(n * v - v.sum(axis=1, keepdims=True))
        else:
            adj = disk_adjacency(state.positions, c.communication_range)
            consensus = -(adj.sum(axis=-1, keepdims=True) * v - adj @ v)
        batch = np.arange(state.batch)
        leader_pos = state.positions[batch, state.leader.astype(int)]
        leader_vel = state.velocities[batch, state.leader.astype(int)]
        to_target = -c.leader_gain * (leader_pos - state.target) - c.leader_damping * leader_vel
        u = np.where(self._leader_mask(state)[..., None], to_target[:, None, :], consensus) + avoidance
        clipped: Array = np.clip(u, -c.max_acceleration, c.max_acceleration)
        return clipped

    def rewards(self, state: FlockingState, actions: Array, next_state: FlockingState) -> Array:
        """−‖v_i − v̄‖² after the step for every agent (the paper's flocking cost J, split per agent:
        the agents' mean is J at that step) [m²/s²]; the leader's also − ‖r_l − d‖, its distance
        to the target [m]."""
        v = next_state.velocities
        deviation = v - v.mean(axis=1, keepdims=True)
        reward = -np.einsum("bnd,bnd->bn", deviation, deviation)
        batch = np.arange(next_state.batch)
        leader = next_state.leader.astype(int)
        to_target = next_state.positions[batch, leader] - next_state.target
        reward[batch, leader] -= np.linalg.norm(to_target, axis=-1)
        out: Array = reward
        return out

    def step_metrics(self, state: FlockingState) -> dict[str, float]:
        """J(v) and the leader–target distance at this state (trajectory 0)."""
        v = state.velocities[0]
        deviation = v - v.mean(axis=0)
        leader = int(np.asarray(state.leader).reshape(-1)[0])
        return {
            "flocking_error": float(np.sum(deviation**2) / v.shape[0]),
            "leader_target_distance": float(np.linalg.norm(state.positions[0, leader] - state.target[0])),
        }

    def controlled_agent(self, state: FlockingState) -> NDArray[np.int64]:
        """The leader."""
        return np.asarray(state.leader, dtype=np.int64).reshape(state.batch)

    def observations(self, state: FlockingState) -> Array:
        inv4_sum, inv2_sum = repulsion_sums(state.positions, self.config.sensing_range)
        leader = self._leader_mask(state)[..., None]
        offset = state.positions - state.target[:, None, :]
        role = np.where(leader, np.array([1.0, 0.0]), np.array([0.0, 1.0]))
        return np.concatenate(
            [state.velocities, inv4_sum, inv2_sum, np.where(leader, offset, 0.0), role], axis=-1
        )

    # ------------------------------------------------------------ metrics
    def metrics(self, rollout: Rollout[FlockingState]) -> list[dict[str, float | bool]]:
        """Per trajectory (see docs/flocking.md for the failure definitions):

        - ``flocking_error``: J(v) = (1/N) Σ_i ‖v_i − v̄‖² averaged over the visited steps [m²/s²];
        - ``leader_error``: e_f / e_s, final over initial squared leader–target distance;
        - ``leader_distance_growth``: final minus initial leader–target distance [m];
        - ``min_distance``: closest approach of any two agents [m];
        - failures, each with an absolute threshold: ``collision`` (two agents closer than
          ``collision_distance``), ``leader_divergence`` (the leader ends more than
          ``divergence_margin`` farther from its target than it began), ``team_split`` (the final
          range graph at ``split_radius`` is disconnected) and ``failure`` (any of them).
        """
        c = self.config
        s = rollout.states
        v = s.velocities  # (B, T+1, N, 2)
        dev = v - v.mean(axis=2, keepdims=True)
        flocking = np.einsum("btnd,btnd->bt", dev, dev).mean(axis=-1) / v.shape[2]
        n = s.positions.shape[2]
        off_diagonal = ~np.eye(n, dtype=bool)
        # One step at a time: all pairs over all steps at N = 50 would take ~0.5 GB.
        min_dist2 = np.full(v.shape[0], np.inf)
        for t in range(s.positions.shape[1]):
            _, dist2 = pairwise_offsets(s.positions[:, t])
            min_dist2 = np.minimum(min_dist2, dist2[:, off_diagonal].min(axis=-1))
        min_dist = np.sqrt(min_dist2)
        leader = s.leader[:, 0].astype(int)
        batch = np.arange(v.shape[0])
        target = s.target[:, 0]
        e_s = np.sum((s.positions[batch, 0, leader] - target) ** 2, axis=-1)
        e_f = np.sum((s.positions[batch, -1, leader] - target) ** 2, axis=-1)
        leader_error = e_f / np.maximum(e_s, 1e-12)
        growth = np.sqrt(e_f) - np.sqrt(e_s)
        final_graph = disk_adjacency(s.positions[:, -1], c.split_radius)
        records: list[dict[str, float | bool]] = []
        for b in range(v.shape[0]):
            collision = bool(min_dist[b] < c.collision_distance)
            divergence = bool(growth[b] > c.divergence_margin)
            split = connected_components(final_graph[b]) > 1
            records.append(
                {
                    "flocking_error": float(flocking[b]),
                    "leader_error": float(leader_error[b]),
                    "leader_distance_growth": float(growth[b]),
                    "min_distance": float(min_dist[b]),
                    "collision": collision,
                    "leader_divergence": divergence,
                    "team_split": split,
                    "failure": collision or divergence or split,
                }
            )
        return records


# ------------------------------------------------------------------ the paper's evaluation (Sect. VI-A)
TEAM, RANGE, DELAYED, LAPLACIAN = "team size", "communication range", "team size, delayed", "Laplacian range"


def _paper_suites() -> dict[str, list[Condition]]:
    inst, delayed = FilterForm.INSTANTANEOUS, FilterForm.DELAYED
    return {
        "paper": [Condition(n, 4.0, inst, TEAM) for n in (4, 10, 25, 50)]
        + [Condition(25, r, inst, RANGE) for r in (2.0, 4.0, 8.0, 10.0)]
        + [Condition(n, 4.0, delayed, DELAYED) for n in (4, 10, 25, 50)],
        "laplacian": [Condition(25, r, inst, LAPLACIAN) for r in (2.0, 4.0, 8.0, 10.0)],
    }


def _keys(suite: str, sweep: str, select: Callable[[Condition], bool] = lambda c: True) -> tuple[str, ...]:
    return tuple(c.key for c in _paper_suites()[suite] if c.sweep == sweep and select(c))


def _paper_claims() -> list[PaperClaim]:
    team, ranges, delayed = _keys("paper", TEAM), _keys("paper", RANGE), _keys("paper", DELAYED)
    r2 = _keys("paper", RANGE, lambda c: c.communication_range == 2.0)
    large_delayed = _keys("paper", DELAYED, lambda c: c.agents >= 25)
    wide = _keys("laplacian", LAPLACIAN, lambda c: c.communication_range >= 8.0)
    return [
        PaperClaim(
            "sGGNN's flocking error is generally closer to the expert's than GGNN's (N sweep).",
            "closer_to_expert",
            "flocking_error",
            team,
            paper="Fig. 3a",
        ),
        PaperClaim(
            "GGNN's leader error is smaller (7–12 % on average over N) ...",
            "lower",
            "leader_error",
            team,
            lower="unstable",
            paper="Fig. 3d: 7–12 % smaller for GGNN",
        ),
        PaperClaim(
            "... at the cost of a higher flocking error than sGGNN's (N sweep).",
            "lower",
            "flocking_error",
            team,
            paper="Fig. 3a",
        ),
        PaperClaim(
            "At R = 2 m GGNN's flocking error is greater than sGGNN's.",
            "lower",
            "flocking_error",
            r2,
            paper="GGNN 0.40 (outliers to 0.68), sGGNN 0.13",
        ),
        PaperClaim(
            "At R = 2 m GGNN's leader error is worse than sGGNN's.",
            "lower",
            "leader_error",
            r2,
            paper="27 % worse for GGNN",
        ),
        PaperClaim(
            "At R = 2 m GGNN fails more often than sGGNN.",
            "lower",
            "failure",
            r2,
            paper="GGNN 12 %, sGGNN 0 %",
        ),
        PaperClaim(
            "The stable controller never fails (R sweep).", "never_fails", "failure", ranges, paper="0 %"
        ),
        PaperClaim(
            "Flocking errors decrease as the range grows, for both controllers.",
            "decreasing",
            "flocking_error",
            ranges,
            paper="Fig. 3b",
        ),
        PaperClaim(
            "With delayed communication at large N, GGNN fails more often than sGGNN.",
            "lower",
            "failure",
            large_delayed,
            paper="GGNN 20–35 %, sGGNN 0 %",
        ),
        PaperClaim(
            "With delayed communication the stable controller never fails.",
            "never_fails",
            "failure",
            delayed,
            paper="100 % success",
        ),
        PaperClaim(
            "With delayed communication sGGNN's flocking error stays closer to the expert's.",
            "closer_to_expert",
            "flocking_error",
            delayed,
            paper="Fig. 3c",
        ),
        PaperClaim(
            "Laplacian support: above the training range the two controllers' flocking errors do not differ.",
            "no_difference",
            "flocking_error",
            wide,
            paper="Fig. 4: 'the differences ... disappear'",
        ),
    ]
