"""Expert trajectory datasets: generation, the 70/10/20 split, and one-file storage.

A dataset is a list of *groups*, one per team size N, because trajectories of
one group batch together without padding. Each group holds, for B trajectories
of T steps: the agents' observations (B, T, N, G0), the expert's actions
(B, T, N, out), the positions used for the communication graph (B, T, N, 2),
and the initial world states (for DAgger rollouts from the same starts).

Saved as one ``.npz`` whose ``meta`` entry is the JSON of the generation config,
so a file always says how it was made.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator

from swarm_runtime.config import FrozenModel
from swarm_runtime.files import atomic_path, read_npz
from swarm_runtime.tasks.base import Task, WorldState

SPLITS = ("train", "val", "test")


MAX_TRAJECTORIES = 100_000
"""The most expert trajectories a dataset may hold (a bound against typos: the paper's are 120)."""
MAX_TEAM = 1024
"""The largest team of a dataset (the paper's largest is 50; one rollout holds N² links per step)."""


class DatasetConfig(FrozenModel):
    """How an expert dataset is generated (the paper: 120 trajectories, N ∈ {4, 6, 10, 12, 15}, 70/10/20)."""

    trajectories: int = Field(
        default=120, ge=3, le=MAX_TRAJECTORIES, description="Number of expert trajectories."
    )
    team_sizes: list[Annotated[int, Field(le=MAX_TEAM)]] = Field(
        default=[4, 6, 10, 12, 15], min_length=1, description="Each trajectory draws N uniformly from these."
    )
    split: tuple[float, float, float] = Field(
        default=(0.7, 0.1, 0.2), description="Fractions of trajectories for train / validation / test."
    )
    seed: int = Field(default=0, description="Seed of every random draw of the generation.")

    @field_validator("team_sizes")
    @classmethod
    def _at_least_two(cls, sizes: list[int]) -> list[int]:
        if min(sizes) < 2:
            raise ValueError("every team needs at least 2 agents")
        return sizes

    @field_validator("split")
    @classmethod
    def _sums_to_one(cls, split: tuple[float, float, float]) -> tuple[float, float, float]:
        if abs(sum(split) - 1.0) > 1e-9 or min(split) < 0:
            raise ValueError("split fractions must be non-negative and sum to 1")
        return split


@dataclass
class TrajectoryGroup:
    """B trajectories of one team size N."""

    observations: NDArray[np.float32]
    expert_actions: NDArray[np.float32]
    positions: NDArray[np.float64]
    initial: dict[str, NDArray[Any]]
    split: NDArray[np.str_]
    origin: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """0 for expert trajectories, k for those added by the k-th DAgger round."""

    def __post_init__(self) -> None:
        if self.origin.shape[0] != self.observations.shape[0]:
            self.origin = np.zeros(self.observations.shape[0], dtype=np.int64)

    def check(self) -> None:
        """ValueError unless the arrays are one group's: observations (B, T, N, F), expert actions
        (B, T, N, A) and positions (B, T, N, D), finite; one split label ("train", "val", "test")
        and one origin per trajectory; initial states of B."""
        obs, expert, positions = self.observations, self.expert_actions, self.positions
        if obs.ndim != 4 or expert.ndim != 4 or positions.ndim != 4:
            raise ValueError(
                f"observations, expert actions and positions must be (B, T, N, ·), not "
                f"{obs.shape}, {expert.shape} and {positions.shape}"
            )
        if expert.shape[:3] != obs.shape[:3] or positions.shape[:3] != obs.shape[:3]:
            raise ValueError(
                f"observations {obs.shape}, expert actions {expert.shape} and positions "
                f"{positions.shape} disagree on trajectories, steps or agents"
            )
        if min(obs.shape) == 0:
            raise ValueError(f"observations {obs.shape} hold nothing")
        for name, array in (("observations", obs), ("expert actions", expert), ("positions", positions)):
            if array.dtype.kind != "f" or not np.isfinite(array).all():
                raise ValueError(f"{name} must be finite floats")
        if self.split.shape != (obs.shape[0],) or not set(self.split.tolist()) <= {"train", "val", "test"}:
            raise ValueError(
                f"the split must give each of {obs.shape[0]} trajectories one of train, val, test, "
                f"not {self.split.shape[0] if self.split.ndim else 0} labels"
            )
        if self.origin.shape != (obs.shape[0],):
            raise ValueError(f"the origins must be one per trajectory, not {self.origin.shape}")
        for name, array in self.initial.items():
            if array.ndim == 0 or array.shape[0] != obs.shape[0]:
                raise ValueError(f"initial state {name!r} {array.shape} is not one per trajectory")

    @property
    def num_agents(self) -> int:
        return int(self.observations.shape[2])

    @property
    def size(self) -> int:
        return int(self.observations.shape[0])

    def subset(self, mask: NDArray[np.bool_]) -> TrajectoryGroup:
        return TrajectoryGroup(
            observations=self.observations[mask],
            expert_actions=self.expert_actions[mask],
            positions=self.positions[mask],
            initial={k: v[mask] for k, v in self.initial.items()},
            split=self.split[mask],
            origin=self.origin[mask],
        )

    def extend(self, other: TrajectoryGroup) -> TrajectoryGroup:
        return TrajectoryGroup(
            observations=np.concatenate([self.observations, other.observations]),
            expert_actions=np.concatenate([self.expert_actions, other.expert_actions]),
            positions=np.concatenate([self.positions, other.positions]),
            initial={k: np.concatenate([v, other.initial[k]]) for k, v in self.initial.items()},
            split=np.concatenate([self.split, other.split]),
            origin=np.concatenate([self.origin, other.origin]),
        )


@dataclass
class ExpertDataset:
    """Trajectory groups plus the config that generated them."""

    task_name: str
    meta: dict[str, Any]
    groups: list[TrajectoryGroup]

    def split(self, name: str) -> list[TrajectoryGroup]:
        """The groups restricted to one split (empty groups dropped)."""
        out = [g.subset(g.split == name) for g in self.groups]
        return [g for g in out if g.size > 0]

    def missing_for_training(self) -> list[str]:
        """Which of the sets training needs hold no trajectory ("training", "validation")."""
        return [name for name, part in (("training", "train"), ("validation", "val")) if not self.count(part)]

    def fingerprint(self) -> str:
        """SHA-256 of what training reads: the generation record and every group's arrays (a
        resumed training refuses another dataset by it)."""
        import hashlib

        digest = hashlib.sha256(json.dumps({"task": self.task_name, **self.meta}, sort_keys=True).encode())
        for g in self.groups:
            for array in (g.observations, g.expert_actions, g.positions, g.split, g.origin):
                digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest()

    def count(self, name: str | None = None) -> int:
        return sum(g.size if name is None else int((g.split == name).sum()) for g in self.groups)

    def save(self, path: str | Path, compress: bool = True) -> None:
        """Write every group to one ``.npz``; ``compress=False`` for scratch copies rewritten often
        (zlib on float trajectories saves about a third of the size at about twenty times the time).
        """
        arrays: dict[str, Any] = {"meta": np.array(json.dumps({"task": self.task_name, **self.meta}))}
        for i, g in enumerate(self.groups):
            arrays[f"g{i}.observations"] = g.observations
            arrays[f"g{i}.expert_actions"] = g.expert_actions
            arrays[f"g{i}.positions"] = g.positions
            arrays[f"g{i}.split"] = g.split
            arrays[f"g{i}.origin"] = g.origin
            for k, v in g.initial.items():
                arrays[f"g{i}.initial.{k}"] = v
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        # Written beside and renamed: a file at ``path`` is always a whole dataset (a campaign
        # takes its existence as "done").
        with atomic_path(path) as partial, open(partial, "wb") as handle:
            (np.savez_compressed if compress else np.savez)(handle, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> ExpertDataset:
        groups = []
        try:
            data = read_npz(Path(path))
            meta = json.loads(str(data["meta"]))
            task = meta.pop("task")
            i = 0
            while f"g{i}.observations" in data:
                prefix = f"g{i}.initial."
                groups.append(
                    TrajectoryGroup(
                        observations=data[f"g{i}.observations"],
                        expert_actions=data[f"g{i}.expert_actions"],
                        positions=data[f"g{i}.positions"],
                        initial={k[len(prefix) :]: v for k, v in data.items() if k.startswith(prefix)},
                        split=data[f"g{i}.split"],
                        origin=data[f"g{i}.origin"],
                    )
                )
                groups[-1].check()
                i += 1
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            where = f" (group {i})" if groups else ""
            raise ValueError(f"{path}: not a swarm_runtime dataset{where}: {exc}") from exc
        if not groups:
            raise ValueError(f"{path}: a swarm_runtime dataset without trajectories")
        return cls(task_name=task, meta=meta, groups=groups)


def assign_splits(
    count: int, fractions: tuple[float, float, float], rng: np.random.Generator
) -> NDArray[np.str_]:
    """Split labels for ``count`` trajectories: exact counts by rounding, in random order."""
    n_train = round(fractions[0] * count)
    n_val = round(fractions[1] * count)
    labels = np.array(["train"] * n_train + ["val"] * n_val + ["test"] * (count - n_train - n_val))
    return labels[rng.permutation(count)]


def generate_expert_dataset(
    task: Task[Any, Any], config: DatasetConfig, progress: bool = False
) -> ExpertDataset:
    """Roll out the expert from random initial states; deterministic for a given config."""
    from tqdm import tqdm

    rng = np.random.default_rng(config.seed)
    sizes = rng.choice(config.team_sizes, size=config.trajectories)
    splits = assign_splits(config.trajectories, config.split, rng)
    groups = []
    team_sizes = sorted(set(int(s) for s in sizes))
    # Progress in trajectory-steps: one team size's trajectories run as one batch, step by step.
    steps = task.horizon_steps
    bar = tqdm(total=config.trajectories * steps, desc="expert rollouts", unit="step", disable=not progress)
    for n in team_sizes:
        mask = sizes == n
        count = int(mask.sum())
        bar.set_postfix_str(f"N = {n}, drawing {count} initial states")
        initial = task.sample_initial_states(n, count, rng)
        bar.set_postfix_str(f"N = {n}, {count} trajectories")

        def advance(step: int, batch: int = count) -> None:
            bar.update(batch)

        rollout = task.rollout(initial, task.expert_policy(), record_expert=False, progress=advance)
        groups.append(
            TrajectoryGroup(
                observations=rollout.observations.astype(np.float32),
                expert_actions=rollout.actions.astype(np.float32),
                positions=rollout.states.positions[:, :-1],
                initial=initial.arrays(),
                split=splits[mask],
            )
        )
    bar.close()
    meta = {
        "config": config.model_dump(mode="json"),
        "task_config": task.config.model_dump(mode="json"),
    }
    return ExpertDataset(task_name=task.name, meta=meta, groups=groups)


def initial_state_of(task: Task[Any, Any], group: TrajectoryGroup) -> WorldState:
    """The world states the group's trajectories started from."""
    return task.state_type.from_arrays(group.initial)


def labelled_group(runs: list[dict[str, Any]], starts: TrajectoryGroup, round_index: int) -> TrajectoryGroup:
    """DAgger trajectories from the arrays of one run per start (``trajectory.npz`` of each: the
    observations visited, the expert's action at each, the positions), grouped like ``starts``."""
    return TrajectoryGroup(
        observations=np.stack([r["observations"][0] for r in runs]).astype(np.float32),
        expert_actions=np.stack([r["expert_actions"][0] for r in runs]).astype(np.float32),
        positions=np.stack([r["state.positions"][0, :-1] for r in runs]),
        initial=starts.initial,
        split=np.array(["train"] * starts.size),
        origin=np.full(starts.size, round_index, dtype=np.int64),
    )
