"""A sweep's work as jobs for workers (``swarm sweep --collector zenoh``): the runtime engine's
trajectories on worker swarms, the batched engine's cells on compute workers.

Every trajectory of a cell is the lockstep run config the local runtime engine starts (the same
initial state, link seeds and robot links), handed as a job to a ``swarm worker`` by the trainer's
coordinator (:class:`~swarm_runtime.train.coordinator.RoundRunner`): one round per model file,
whose weights are served once and hash-checked by each worker; a lost worker's job is queued
again, a late duplicate is discarded, and a result counts only from the worker that attempt was
handed to, under that worker's key.

A result is screened before it becomes a row: the trajectory must have this job's shapes, hold
finite numbers and start from the job's initial state (:class:`ExpectedResult`), and its ``meta``
must carry the agents' counters as counts. The row is then computed here, as the local engine
computes it: the task's metrics are **recomputed from the returned states** (a worker's own
figures are not taken), the link statistics from its aggregate ages and graph, and the drop
counts, silent agents and reported certificate from its ``meta``. Each result is kept as
``runs/<cell>/<b>/result.npz`` beside the row ``result.json`` that the local engine writes too,
so ``--resume`` reuses a trajectory whichever collector computed it.

A batched cell travels as its sweep's spec and its index in the grid; a compute worker
(``swarm worker --compute``) computes it with the very function a local sweep uses, with one
torch thread, so its rows equal a local sweep's run with ``--threads 1`` bit for bit. Its rows
must be one per trajectory, each a mapping of names to numbers, booleans or null. This module
imports no Zenoh.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from swarm_runtime.evaluation.stats import records_problem
from swarm_runtime.evaluation.sweep import (
    COORDINATED_MODEL,
    Cell,
    SweepError,
    SweepModel,
    SweepSpec,
    initial_states,
    task_for,
    trajectory_config,
    trajectory_row,
)
from swarm_runtime.files import npz_bytes, strict_json, write_atomically
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.tasks.base import Rollout, Task
from swarm_runtime.train.coordinator import ExpectedResult, PreparedJob, RoundRunner, read_result


def trajectory_job_id(cell_key: str, trajectory: int) -> str:
    """The job of trajectory ``trajectory`` of the cell with key ``cell_key``."""
    return f"{cell_key}-{trajectory}"


def meta_problem(meta: dict[str, Any]) -> str | None:
    """Why a result's ``meta`` cannot make a row (None: it can): the agents' counters must be
    counts, the run's metrics a mapping."""
    totals = meta.get("agents_total")
    if not isinstance(totals, dict) or not all(
        isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) and v >= 0
        for k, v in totals.items()
    ):
        return "its agents_total is not a mapping of counter names to counts"
    metrics = meta.get("metrics")
    if not isinstance(metrics, dict):
        return "its metrics are not a mapping"
    silent = metrics.get("agents_silent", {})
    if not isinstance(silent, dict) or not all(isinstance(v, int) for v in silent.values()):
        return "its agents_silent is not a mapping of agents to steps"
    certificate = metrics.get("certificate_reported")
    if certificate is not None and not isinstance(certificate, dict):
        return "its certificate_reported is not a mapping"
    return None


def recomputed_metrics(task: Task[Any, Any], arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """The task's metrics of a returned trajectory, computed from its states and graph."""
    return dict(task.metrics(Rollout.from_arrays(task.state_type, arrays))[0])


def result_row(task: Task[Any, Any], arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """A screened result's row, as the local runtime engine's ``result.json`` holds it."""
    reported = meta["metrics"]
    metrics = {
        **recomputed_metrics(task, arrays),
        "agents_silent": reported.get("agents_silent", {}),
        "certificate_reported": reported.get("certificate_reported"),
    }
    row = trajectory_row(metrics, arrays, meta["agents_total"])
    # the local row passed through metrics.json: the same JSON, non-finite numbers as null
    loaded: dict[str, Any] = json.loads(strict_json(row, indent=None))
    return loaded


def model_rounds(todo: Sequence[Cell]) -> Iterator[tuple[int, SweepModel, bytes, list[Cell]]]:
    """The cells of ``todo`` by model file, one round each: its version, model, weights' bytes
    (checked against the SHA-256 the sweep recorded) and cells."""
    by_model: dict[str, list[Cell]] = {}
    for cell in todo:
        by_model.setdefault(cell.model.sha256, []).append(cell)
    for version, cells in enumerate(by_model.values(), start=1):
        model = cells[0].model
        blob = Path(model.path).read_bytes()
        if hashlib.sha256(blob).hexdigest() != model.sha256:
            raise SweepError(f"{model.path} changed since the sweep began (its SHA-256 differs)")
        yield version, model, blob, cells


def round_label(spec: SweepSpec, model: SweepModel) -> str:
    return f"sweep: {model.name} (seed {spec.seed_of(model)})"


def coordinated_cells(
    spec: SweepSpec,
    todo: Sequence[Cell],
    out: Path,
    finish: Callable[[Cell, list[dict[str, Any]]], None],
    advance: Callable[[int], None],
    runner: RoundRunner,
) -> None:
    """Every missing trajectory of ``todo`` on the coordinator's workers, one round per model
    file; ``finish`` gets each cell once all its rows are in, ``advance`` each trajectory done."""
    rows: dict[str, list[dict[str, Any] | None]] = {c.key(spec): [None] * spec.trajectories for c in todo}

    def store(cell: Cell, b: int, row: dict[str, Any]) -> None:
        slots = rows[cell.key(spec)]
        slots[b] = row
        advance(1)
        if all(r is not None for r in slots):
            finish(cell, [r for r in slots if r is not None])

    owners: dict[str, tuple[Cell, int, Task[Any, Any], ExpectedResult]] = {}
    """Job → its cell, trajectory, task and what its result must be (job ids name the cell's key,
    which names the model: unique across rounds)."""

    def check(job_id: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str | None:
        owner = owners.get(job_id)
        if owner is None:
            return "not a job of this sweep"
        return owner[3].problem(arrays) or meta_problem(meta)

    def keep(job_id: str, data: bytes) -> None:
        cell, b, task, _ = owners[job_id]
        arrays, meta = read_result(data)
        row = result_row(task, arrays, meta)
        folder = out / "runs" / cell.key(spec) / str(b)
        folder.mkdir(parents=True, exist_ok=True)
        write_atomically(folder / "result.npz", data)
        write_atomically(folder / "result.json", json.dumps(row))
        store(cell, b, row)

    for version, model, blob, cells in model_rounds(todo):
        jobs: list[PreparedJob] = []
        for cell in cells:
            task = task_for(spec, cell.range)
            starts = initial_states(task, spec, cell.agents)
            key = cell.key(spec)
            for b in range(spec.trajectories):
                done = out / "runs" / key / str(b) / "result.json"
                if done.is_file():
                    store(cell, b, json.loads(done.read_text()))
                    continue
                initial = starts.select(slice(b, b + 1)).arrays()
                config = trajectory_config(spec, cell, b, COORDINATED_MODEL, None).replace(
                    run_id=runner.run_id  # a worker runs only its coordinator's run
                )
                job_id = trajectory_job_id(key, b)
                expected = ExpectedResult.of(task, initial, steps=config.steps, expert=False)
                owners[job_id] = (cell, b, task, expected)
                jobs.append(
                    PreparedJob(job_id, cell.agents, config.model_dump(mode="json"), npz_bytes(initial))
                )
        if jobs:
            runner.run_round(jobs, blob, version, keep, round_label(spec, model), check)


SWEEP_CELL = "sweep_cell"
"""The ``kind`` of a compute job's description that is a batched sweep cell."""


def cell_description(spec: SweepSpec, index: int) -> dict[str, Any]:
    """What a compute worker needs to compute cell ``index`` of ``spec``'s grid (the weights travel apart)."""
    return {"kind": SWEEP_CELL, "weights": True, "spec": spec.model_dump(mode="json"), "cell": index}


def run_described_cell(
    description: dict[str, Any], weights: ModelWeights | None, initial: bytes
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Compute a described batched cell (what a compute worker does): ``{"rows": [...]}``."""
    from swarm_runtime.evaluation.evaluate import one_torch_thread
    from swarm_runtime.evaluation.sweep import batched_cell, cells_of

    if description.get("kind") != SWEEP_CELL:
        raise ValueError(f"not a sweep cell: kind {description.get('kind')!r}")
    if weights is None:
        raise ValueError("a sweep cell without its model's weights")
    spec = SweepSpec.model_validate(description["spec"])
    cells = cells_of(spec)
    index = int(description["cell"])
    if not 0 <= index < len(cells):
        raise ValueError(f"the sweep has no cell {index}")
    with one_torch_thread():
        rows = batched_cell(spec, cells[index], weights)
    return {}, {"rows": json.loads(strict_json(rows, indent=None))}


def rows_problem(meta: dict[str, Any], trajectories: int) -> str | None:
    """Why a result's rows cannot be a cell's (None: they can)."""
    return records_problem(meta.get("rows"), trajectories, "rows")


def coordinated_batched_cells(
    spec: SweepSpec,
    todo: Sequence[Cell],
    finish: Callable[[Cell, list[dict[str, Any]]], None],
    advance: Callable[[int], None],
    runner: RoundRunner,
) -> None:
    """Every cell of ``todo`` on the coordinator's compute workers, one round per model file."""
    from swarm_runtime.evaluation.sweep import cells_of

    index = {cell: i for i, cell in enumerate(cells_of(spec))}
    owners: dict[str, Cell] = {}

    def check(job_id: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str | None:
        if job_id not in owners:
            return "not a cell of this sweep"
        return ("it holds arrays no one asked for" if arrays else None) or rows_problem(
            meta, spec.trajectories
        )

    def keep(job_id: str, data: bytes) -> None:
        _, meta = read_result(data)
        finish(owners[job_id], list(meta["rows"]))
        advance(1)

    for version, model, blob, cells in model_rounds(todo):
        jobs = []
        for cell in cells:
            job_id = f"cell-{cell.key(spec)}"
            owners[job_id] = cell
            jobs.append(
                PreparedJob(job_id, cell.agents, cell_description(spec, index[cell]), b"", kind="compute")
            )
        runner.run_round(jobs, blob, version, keep, round_label(spec, model), check)
