"""DAgger rollouts as jobs for worker swarms: what a job carries, what a valid result is, and the
collector the training loop calls.

``swarm train … --collector zenoh --workers K`` starts a Zenoh router, K local workers
(``swarm worker``: a sim server and its agent processes each) and accepts remote ones that
connect to the router (``swarm worker --run RUN --connect ENDPOINT``); the coordinator that
talks to them is a node (:mod:`swarm_runtime.nodes.coordinator`). Every DAgger round:

1. the round's weights are served on ``swarm/{run}/coord/weights/{version}`` (chunked, with
   their SHA-256); workers fetch them once and hand them to their agents;
2. each start becomes a job (run config + initial state); :class:`~swarm_runtime.train.jobs.JobBook`
   hands jobs to free workers, takes a lost worker's job back, re-queues jobs that time out
   and keeps the first result of each job only;
3. each trajectory comes back chunked and hash-checked, is screened by :class:`ExpectedResult`
   and is written atomically to ``OUT/rollouts/round_{r}/{job}.npz`` as it arrives. A trainer
   that is killed and resumed (``--resume``) reuses every trajectory of the round already on
   disk (same model fingerprint) and reruns only the missing ones.

:class:`CoordinatorCollector` implements the :class:`~swarm_runtime.train.dagger.RolloutCollector`
protocol, so the training loop does not change; it needs only a :class:`RoundRunner`, so this
module imports no Zenoh.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.files import npz_bytes, read_npz, write_atomically
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.tasks.base import Task
from swarm_runtime.train.dataset import TrajectoryGroup, labelled_group

LABEL_TOLERANCE = 1e-6
"""Relative slack on the task's action bound for a result's labels (float rounding)."""


@dataclass(frozen=True)
class PreparedJob:
    """A job and what travels with it."""

    id: str
    team: int
    config: dict[str, Any]
    """A swarm job's run config; a compute job's description (its ``kind`` field says which)."""
    initial_state: bytes
    kind: str = "swarm"
    """Who runs it (:class:`~swarm_runtime.train.jobs.Job`): ``swarm`` or ``compute``."""


def rollout_job_id(round_index: int, group: int, index: int) -> str:
    """The job (and result file) name of start ``index`` of group ``group`` in a DAgger round."""
    return f"r{round_index}-g{group}-b{index}"


def read_result(data: bytes) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and ``meta`` of a worker's result (.npz bytes); ValueError if it is not one."""
    try:
        arrays = read_npz(data)
        meta = json.loads(str(arrays.pop("meta")))
    except (ValueError, KeyError) as exc:
        raise ValueError(f"not a result file: {exc}") from exc
    if not isinstance(meta, dict):
        raise ValueError("not a result file: its meta is not a JSON object")
    return arrays, meta


@dataclass(frozen=True)
class ExpectedResult:
    """What a job's trajectory must hold before it enters the dataset.

    A result that names the right job, worker and weights can still be wrong (another version
    of the worker, a bug, a forger with a worker's credentials): it must also have the task's
    shapes for this team and horizon, hold only finite numbers, and start from the job's own
    initial state, or the round's dataset would be misaligned, poisoned or fail to stack.
    """

    shapes: dict[str, tuple[int, ...]]
    """Array name → the shape a trajectory of this job has."""
    initial: dict[str, np.ndarray]
    """The job's initial state, each array (1, …)."""
    action_bound: float = math.inf
    """The task's bound on every action component (its model's saturation): no expert label exceeds it."""

    @classmethod
    def of(
        cls,
        task: Task[Any, Any],
        initial: dict[str, np.ndarray],
        steps: int | None = None,
        expert: bool = True,
    ) -> ExpectedResult:
        """A trajectory of ``steps`` (default: the task's horizon) from ``initial``, with the
        expert's labels when ``expert`` (a DAgger rollout) and with the links' record otherwise
        (a sweep's trajectory: its row reads the aggregate ages and the graph)."""
        steps = task.horizon_steps if steps is None else steps
        state = task.state_type.from_arrays(initial)
        n = state.num_agents
        # the task's own stacking says which of its arrays gain a time axis (some are the episode's)
        stacked = task.state_type.stack_time([state] * (steps + 1)).arrays()
        shapes = {f"state.{k}": v.shape for k, v in stacked.items()}
        shapes["observations"] = (1, steps, n, task.input_features)
        shapes["actions"] = (1, steps, n, task.output_features)
        if expert:
            shapes["expert_actions"] = (1, steps, n, task.output_features)
        else:
            shapes["adjacency"] = shapes["aggregate_age"] = (1, steps, n, n)
        return cls(shapes, initial, float(task.default_architecture().max_output))

    def problem(self, arrays: dict[str, np.ndarray]) -> str | None:
        """Why ``arrays`` are not this job's trajectory, or None when they are."""
        for name, shape in self.shapes.items():
            array = arrays.get(name)
            if array is None:
                return f"{name} is missing"
            if array.shape != shape:
                return f"{name} has shape {array.shape}, expected {shape}"
            if array.dtype.kind not in "fiub":
                return f"{name} holds {array.dtype}, not numbers"
            # in float32, as training reads them: 1e39 is finite in float64 and inf there
            if array.dtype.kind == "f" and not _finite_in_float32(array):
                return f"{name} holds values that are not finite (in float32, as training reads them)"
        labels = np.abs(arrays["expert_actions"]) if "expert_actions" in self.shapes else None
        if labels is not None and labels.size and labels.max() > self.action_bound * (1.0 + LABEL_TOLERANCE):
            return (
                f"expert_actions reach {labels.max():.3g}, beyond the task's action bound "
                f"{self.action_bound:g}"
            )
        for k, v in self.initial.items():
            stored = arrays[f"state.{k}"]
            start = stored[:, 0] if stored.ndim == v.ndim + 1 else stored
            if not np.array_equal(start, v):
                return f"it did not start from the job's initial state (state.{k} differs)"
        return None


def _finite_in_float32(array: np.ndarray) -> bool:
    with np.errstate(over="ignore"):  # what overflows is the finding, not a warning
        return bool(np.isfinite(array.astype(np.float32)).all())


ResultCheck = Callable[[str, dict[str, np.ndarray], dict[str, Any]], "str | None"]
"""``check(job_id, arrays, meta)``: why a worker's result is not that job's, or None when it is."""


class RoundRunner(Protocol):
    """What the collector needs of a coordinator (:class:`~swarm_runtime.nodes.coordinator.Coordinator`)."""

    run_id: str

    def say(self, text: str) -> None:
        """Show a progress line."""

    def run_round(
        self,
        jobs: Sequence[PreparedJob],
        weights_blob: bytes,
        version: int,
        keep: Callable[[str, bytes], None],
        label: str,
        check: ResultCheck = ...,
    ) -> None:
        """Serve ``weights``, run every job on the workers, ``keep`` each result that ``check`` passes."""


@dataclass
class CoordinatorCollector:
    """DAgger rollouts through a :class:`Coordinator`; trajectories persist in ``store``."""

    coordinator: RoundRunner
    task: Task[Any, Any]
    store: Path
    task_config: dict[str, Any] = field(default_factory=dict)
    impairment: ImpairmentConfig = field(default_factory=ImpairmentConfig)

    def _config(self, agents: int) -> dict[str, Any]:
        config = RunConfig(
            run_id=self.coordinator.run_id,
            task=self.task.name,
            task_config=self.task_config,
            agents=agents,
            model="(weights pushed by the coordinator)",
            mode=RunMode.LOCKSTEP,
            steps=self.task.horizon_steps,
            record_expert=True,
            impairment=self.impairment,
        )
        return config.model_dump(mode="json")

    def collect(
        self, weights: ModelWeights, starts: list[TrajectoryGroup], round_index: int
    ) -> list[TrajectoryGroup]:
        blob = weights.to_bytes()
        folder = self.store / f"round_{round_index}"
        # The round's identity is the model's content: the file's bytes differ from save to save.
        fingerprint = weights.fingerprint()
        marker = folder / "weights.fingerprint"
        if folder.exists() and (not marker.is_file() or marker.read_text().strip() != fingerprint):
            # trajectories of other weights (a run resumed from another checkpoint): not this round's
            shutil.rmtree(folder)
        folder.mkdir(parents=True, exist_ok=True)
        write_atomically(marker, (fingerprint + "\n").encode())
        jobs, paths, expected = [], {}, {}
        for gi, group in enumerate(starts):
            for b in range(group.size):
                name = rollout_job_id(round_index, gi, b)
                initial: dict[str, Any] = {k: v[b : b + 1] for k, v in group.initial.items()}
                expected[name] = ExpectedResult.of(self.task, initial)
                paths[(gi, b)] = path = folder / f"{name}.npz"
                if path.is_file() and self._fits(path, expected[name]):
                    continue
                jobs.append(
                    PreparedJob(name, group.num_agents, self._config(group.num_agents), npz_bytes(initial))
                )
        reused = len(paths) - len(jobs)
        if reused:
            self.coordinator.say(
                f"round {round_index}: {reused} trajectories already received, {len(jobs)} to run"
            )
        if jobs:
            self.coordinator.run_round(
                jobs,
                blob,
                version=round_index,
                keep=lambda name, data: write_atomically(folder / f"{name}.npz", data),
                label=f"DAgger round {round_index}",
                check=lambda name, arrays, meta: expected[name].problem(arrays),
            )
        return [
            labelled_group(
                [read_result(paths[(gi, b)].read_bytes())[0] for b in range(group.size)], group, round_index
            )
            for gi, group in enumerate(starts)
        ]

    def _fits(self, path: Path, expected: ExpectedResult) -> bool:
        """Whether a stored trajectory is the job's (its start, shapes, finite), else it is rerun."""
        try:
            arrays, _ = read_result(path.read_bytes())
        except (ValueError, OSError):
            return False
        return expected.problem(arrays) is None
