"""Run controllers (the expert and GGNN models, several seeds each) over a set of conditions.

A *condition* (:class:`~swarm_runtime.tasks.base.Condition`) fixes the team size N, the
communication range R and the filter form (instantaneous or unit-delayed communication).
Every controller and every seed of it sees the same initial states in a condition (seeded by
the sweep seed and the condition's position), so differences between controllers are paired
over initial states. Statistics and the report are in :mod:`swarm_runtime.evaluation.study`.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from swarm_runtime.files import npz_bytes, write_atomically
from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import SupportKind
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.stability.certificate import certify
from swarm_runtime.tasks.base import Condition, Rollout, Task, WorldState
from swarm_runtime.train.coordinator import RoundRunner
from swarm_runtime.train.policy import torch_policy_fn

EXPERT = "expert"


@dataclass(frozen=True)
class Controller:
    """The expert (``weights`` None) or one seed of a GGNN model evaluated on ``support``.

    Controllers that share a ``name`` are seeds of one model: they are summarized apart and
    pooled, and compared with other models as one.
    """

    name: str
    weights: ModelWeights | None = None
    support: SupportKind | None = None
    seed: int = 0
    """Index of this file among the controller's seeds."""
    source: str = ""
    """The model file, for the report."""

    @property
    def run_name(self) -> str:
        return self.name if self.weights is None else f"{self.name}#{self.seed}"


@dataclass
class EvaluationResult:
    """Per-trajectory records and one example rollout per controller."""

    records: list[dict[str, Any]] = field(default_factory=list)
    examples: dict[str, Rollout[Any]] = field(default_factory=dict)
    conditions: list[Condition] = field(default_factory=list)
    controllers: list[str] = field(default_factory=list)
    """Controller names, each once, in order."""
    seeds: dict[str, list[str]] = field(default_factory=dict)
    """Controller name → its model files (one per seed)."""
    certificates: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    """Controller name → the certificate of each seed."""
    validation_losses: dict[str, list[float | None]] = field(default_factory=dict)
    """Controller name → each seed's validation loss at its exported epoch (None: not recorded)."""


EXPERT_CHUNK = 5
"""Expert trajectories per job. The expert is solved trajectory by trajectory (the motion task's
MPC takes minutes per run at N = 50), so its share of a condition splits across workers; a model's
rollout of a whole condition is one batched pass and stays one job."""

PARTS_FORMAT = 3  # 3: every job with one torch thread
"""Bump when this module changes how a part is drawn, split or stored: older parts are then ignored."""

TASK_CODE = ("tasks/base.py",)
"""Sources every part's result depends on, beside the task's own module and its private helpers
(``tasks/_<name>*.py``); a part is reused only while they are unchanged."""

MODEL_CODE = ("model/torch_ggnn.py", "model/support.py", "train/policy.py")
"""Sources a model's rollout also depends on (the expert's parts survive a change to them)."""


@dataclass(frozen=True)
class EvalPart:
    """One controller's trajectories ``first`` .. ``stop`` − 1 of one condition."""

    condition: int
    controller: int
    first: int
    stop: int


def run_evaluation(
    task: Task[Any, Any],
    controllers: Sequence[Controller],
    conditions: Sequence[Condition],
    trajectories: int,
    seed: int,
    progress: bool = True,
    workers: int = 1,
    parts: Path | None = None,
    runner: RoundRunner | None = None,
    draws: Sequence[int] | None = None,
) -> EvaluationResult:
    """Roll out every controller (every seed) in every condition on the same initial states;
    with ``workers`` > 1, jobs run in that many processes (same results, any order).

    A condition's initial states are drawn with the sweep's ``seed`` and its draw index: its place
    in ``conditions``, or ``draws[i]`` for condition i (``swarm eval --set-only`` gives each kept
    condition its place among all the command's, so a set alone has the starts it has there).

    With ``parts``, each condition's initial states and each job's metrics are written there as
    they finish, and a later call with the same arguments reuses them instead of recomputing (an
    interrupted evaluation resumes); a part whose inputs or result code differ is not reused.
    With ``runner`` (a coordinator), the parts run as jobs on its compute workers instead
    (:mod:`swarm_runtime.evaluation.eval_jobs`; the same records)."""
    draws = list(range(len(conditions))) if draws is None else list(draws)
    if len(draws) != len(conditions) or len(set(draws)) != len(draws):
        raise ValueError(f"draws must be one distinct index per condition, got {draws}")
    keys = [c.key for c in conditions]
    if len(set(keys)) != len(keys):
        raise ValueError(f"conditions repeat: {sorted(k for k in keys if keys.count(k) > 1)}")
    names = list(dict.fromkeys(c.name for c in controllers))
    result = EvaluationResult(conditions=list(conditions), controllers=names)
    # A degree-dependent support is certified for the largest degree the sweep can produce.
    largest_degree = max(cond.agents for cond in conditions) - 1
    for c in controllers:
        if c.weights is None:
            continue
        kind = c.support or c.weights.config.support
        degree = c.weights.config.certificate_max_degree if c.support is None else None
        if kind.needs_max_degree and degree is None:
            degree = largest_degree
        summary = certify(c.weights, support=kind, max_degree=degree).summary()
        result.certificates.setdefault(c.name, []).append(summary)
        result.validation_losses.setdefault(c.name, []).append(c.weights.validation_loss)
        result.seeds.setdefault(c.name, []).append(c.source)
    store = (
        _Parts(parts, task, controllers, conditions, trajectories, seed, draws) if parts is not None else None
    )
    jobs = []
    for ci in range(len(conditions)):
        for k, ctrl in enumerate(controllers):
            size = EXPERT_CHUNK if ctrl.weights is None else trajectories
            jobs += [
                EvalPart(ci, k, first, min(first + size, trajectories))
                for first in range(0, trajectories, size)
            ]
    metrics: dict[EvalPart, list[dict[str, Any]]] = {}
    examples: dict[EvalPart, Rollout[Any]] = {}
    for job in jobs:
        part = store.load(job) if store is not None else None
        if part is not None:
            metrics[job] = part[0]
            if part[1] is not None:
                examples[job] = part[1]
    todo = [job for job in jobs if job not in metrics]
    bar = tqdm(
        total=sum(job.stop - job.first for job in todo),
        desc="evaluating",
        unit="trajectory",
        disable=not progress,
    )
    if len(todo) < len(jobs):
        bar.write(f"reusing {len(jobs) - len(todo)} of {len(jobs)} finished parts in {parts}")

    def finish(job: EvalPart, found: list[dict[str, Any]], example: Rollout[Any] | None) -> None:
        metrics[job] = found
        if example is not None:
            examples[job] = example
        if store is not None:
            store.save(job, found, example)
        bar.update(job.stop - job.first)
        bar.set_postfix_str(
            f"done: {controllers[job.controller].run_name} @ {conditions[job.condition].label}"
        )

    # Largest teams first, the expert's chunks before the models: long jobs start while short ones
    # fill the gaps.
    todo.sort(
        key=lambda job: (-conditions[job.condition].agents, controllers[job.controller].weights is not None)
    )
    needed = sorted({job.condition for job in todo})
    states: dict[int, Any] = {}
    if runner is not None:
        from swarm_runtime.evaluation.eval_jobs import coordinated_parts

        for ci in needed:
            states[ci] = _states(task, conditions[ci], ci, draws[ci], trajectories, seed, store)
        coordinated_parts(
            task, controllers, conditions, todo, lambda job: _of_job(states, job), finish, runner
        )
    elif workers <= 1 or len(todo) <= 1:
        for ci in needed:
            states[ci] = _states(task, conditions[ci], ci, draws[ci], trajectories, seed, store)
        for job in todo:
            found, example = run_part(
                task, controllers[job.controller], job, conditions[job.condition], _of_job(states, job)
            )
            finish(job, found, example)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from swarm_runtime.supervise.signals import as_they_finish

        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_worker_start, initargs=(os.getpid(),)
        ) as pool:
            # Each condition's initial states once (they cost planning), then every job from them.
            drawn = {
                pool.submit(_states, task, conditions[ci], ci, draws[ci], trajectories, seed, store): ci
                for ci in needed
            }
            for drawing in as_they_finish(drawn):
                states[drawn[drawing]] = drawing.result()
            running = {
                pool.submit(
                    run_part,
                    task,
                    controllers[job.controller],
                    job,
                    conditions[job.condition],
                    _of_job(states, job),
                ): job
                for job in todo
            }
            for future in as_they_finish(running):
                finish(running[future], *future.result())
    bar.close()
    for job in jobs:
        cond, ctrl = conditions[job.condition], controllers[job.controller]
        if job in examples:
            result.examples[ctrl.name] = examples[job]
        for traj, row in enumerate(metrics[job], start=job.first):
            result.records.append(
                {
                    "controller": ctrl.name,
                    "seed": ctrl.seed,
                    "sweep": cond.sweep,
                    "condition": cond.label,
                    "condition_key": cond.key,
                    "agents": cond.agents,
                    "range": cond.communication_range,
                    "delayed": cond.form is FilterForm.DELAYED,
                    "trajectory": traj,
                    **row,
                }
            )
    _add_relative_metrics(task, result)
    return result


def _worker_start(parent: int) -> None:
    """A worker process shares the cores (one torch thread) and ends when the evaluation's
    process dies, even by SIGKILL (a pool's workers would otherwise wait on it forever)."""
    from swarm_runtime.supervise.lifeline import watch_pid

    torch.set_num_threads(1)
    watch_pid(parent)


def _states(
    task: Task[Any, Any],
    cond: Condition,
    cond_index: int,
    draw: int,
    trajectories: int,
    seed: int,
    store: _Parts | None,
) -> WorldState:
    """The initial states of condition ``cond_index``, seeded by the sweep's seed and its ``draw``
    index (so they do not depend on the other conditions), trajectory k by k alone (so they do not
    depend on the count either); from ``store`` when it holds them."""
    found = store.load_states(cond_index) if store is not None else None
    if found is not None:
        return found
    here = task.with_overrides(dict(cond.overrides))
    drawn = here.draw_initial_states(cond.agents, trajectories, [seed, draw])
    if store is not None:
        store.save_states(cond_index, drawn)
    states: WorldState = drawn
    return states


def _of_job(states: dict[int, Any], job: EvalPart) -> WorldState:
    """The initial states of ``job``'s trajectories (all a worker process is sent)."""
    drawn: WorldState = states[job.condition].select(slice(job.first, job.stop))
    return drawn


def run_part(
    task: Task[Any, Any], ctrl: Controller, job: EvalPart, cond: Condition, initial: WorldState
) -> tuple[list[dict[str, Any]], Rollout[Any] | None]:
    """The task's metrics of each trajectory of ``job`` from its ``initial`` states, and its first
    trajectory's rollout when it is the picture's (the first condition, a controller's first seed)."""
    with one_torch_thread():
        return _rollout_metrics(task, ctrl, job, cond, initial)


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Every job computes with one torch thread, in a worker process or in this one: a float32
    product's rounding can depend on the thread count (and, with several threads, on the load),
    and an evaluation's records must not depend on ``workers``, ``--threads`` or the machine's load."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _rollout_metrics(
    task: Task[Any, Any], ctrl: Controller, job: EvalPart, cond: Condition, initial: WorldState
) -> tuple[list[dict[str, Any]], Rollout[Any] | None]:
    here = task.with_overrides(dict(cond.overrides))
    if ctrl.weights is None:
        policy = here.expert_policy()
    else:
        support = ctrl.support or ctrl.weights.config.support
        model = GGNNPolicy.from_weights(ctrl.weights, dtype=torch.float32)
        policy = torch_policy_fn(model, support, cond.form, initial.batch, cond.agents)
    rollout = here.rollout(
        initial,
        policy,
        record_expert=False,
        radius=cond.communication_range,
    )
    example = _first_trajectory(rollout) if first_trajectory_wanted(job, ctrl.seed) else None
    return list(here.metrics(rollout)), example


def first_trajectory_wanted(job: EvalPart, seed: int) -> bool:
    """The picture shows the first condition's first trajectory, one per controller (its first seed)."""
    return job.condition == 0 and job.first == 0 and seed == 0


def _first_trajectory(rollout: Rollout[Any]) -> Rollout[Any]:
    keep = slice(0, 1)
    return Rollout(
        states=rollout.states.select(keep),
        observations=rollout.observations[keep],
        actions=rollout.actions[keep],
        expert_actions=None if rollout.expert_actions is None else rollout.expert_actions[keep],
        adjacency=rollout.adjacency[keep],
    )


class _Parts:
    """Finished parts of one sweep in a folder: ``states-<key>.npz`` per condition, and per job
    ``<key>.json`` (its metrics) plus ``<key>.npz`` when it holds the picture's rollout. A key
    digests everything the part's result depends on, so changed arguments never reuse a part."""

    def __init__(
        self,
        folder: Path,
        task: Task[Any, Any],
        controllers: Sequence[Controller],
        conditions: Sequence[Condition],
        trajectories: int,
        seed: int,
        draws: Sequence[int],
    ) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._state_type = task.state_type
        package = Path(__file__).resolve().parents[1]
        module = Path(inspect.getfile(type(task))).resolve()
        task_sources = [package / entry for entry in TASK_CODE]
        task_sources += [module, *sorted(module.parent.glob(f"_{module.stem}*.py"))]
        self._base = {
            "task": task.name,
            "config": task.config.model_dump(mode="json"),
            "trajectories": trajectories,
            "seed": seed,
            "format": PARTS_FORMAT,
            "code": _digest(task_sources),
        }
        model_code = _digest([package / entry for entry in MODEL_CODE])
        self._conditions = [
            {
                "key": c.key,
                "index": draw,  # what its initial states are drawn with
                "overrides": [list(o) for o in c.overrides],
                "range": c.communication_range,
            }
            for draw, c in zip(draws, conditions, strict=True)
        ]
        self._seeds = [c.seed for c in controllers]
        self._controllers = [
            "expert"
            if c.weights is None
            else {
                "model": c.weights.fingerprint(),
                "support": None if c.support is None else c.support.value,
                "code": model_code,
            }
            for c in controllers
        ]

    def _key(self, what: dict[str, Any]) -> str:
        blob = json.dumps({**self._base, **what}, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:24]

    def _states_path(self, cond_index: int) -> Path:
        return self.folder / f"states-{self._key({'condition': self._conditions[cond_index]})}.npz"

    def _job_path(self, job: EvalPart, suffix: str) -> Path:
        key = self._key(
            {
                "condition": self._conditions[job.condition],
                "controller": self._controllers[job.controller],
                "trajectories_of_job": [job.first, job.stop],
                "example": first_trajectory_wanted(job, self._seeds[job.controller]),
            }
        )
        return self.folder / f"{key}{suffix}"

    def load_states(self, cond_index: int) -> WorldState | None:
        path = self._states_path(cond_index)
        if not path.is_file():
            return None
        with np.load(path) as data:
            return self._state_type.from_arrays(dict(data))

    def save_states(self, cond_index: int, states: WorldState) -> None:
        write_atomically(self._states_path(cond_index), npz_bytes(states.arrays()))

    def load(self, job: EvalPart) -> tuple[list[dict[str, Any]], Rollout[Any] | None] | None:
        path = self._job_path(job, ".json")
        if not path.is_file():
            return None
        found: list[dict[str, Any]] = json.loads(path.read_text())["metrics"]
        example = None
        rollout_path = self._job_path(job, ".npz")
        if rollout_path.is_file():
            with np.load(rollout_path) as data:
                arrays = dict(data)
            example = Rollout.from_arrays(self._state_type, arrays)
        return found, example

    def save(self, job: EvalPart, found: list[dict[str, Any]], example: Rollout[Any] | None) -> None:
        if example is not None:
            arrays: dict[str, Any] = {f"state.{k}": v for k, v in example.states.arrays().items()}
            arrays.update(
                observations=example.observations, actions=example.actions, adjacency=example.adjacency
            )
            write_atomically(self._job_path(job, ".npz"), npz_bytes(arrays))
        # The metrics last: a part counts as finished once its JSON exists.
        text = json.dumps({"job": [job.condition, job.controller, job.first, job.stop], "metrics": found})
        write_atomically(self._job_path(job, ".json"), text)


def _digest(sources: Sequence[Path]) -> str:
    code = hashlib.sha256()
    for source in sources:
        code.update(source.name.encode())
        code.update(source.read_bytes())
    return code.hexdigest()


def _add_relative_metrics(task: Task[Any, Any], result: EvaluationResult) -> None:
    """Each record gains the task's metrics against the expert's run from the same initial state
    (the expert's own record too); nothing when the expert was not evaluated."""
    expert = {(r["condition_key"], r["trajectory"]): r for r in result.records if r["controller"] == EXPERT}
    if not expert:
        return
    for record in result.records:
        reference = expert.get((record["condition_key"], record["trajectory"]))
        if reference is not None:
            record.update(task.relative_to_expert(record, reference))
