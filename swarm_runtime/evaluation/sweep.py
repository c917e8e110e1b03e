"""``swarm sweep``: how communication delay and loss change a swarm, for several controllers at once.

A *cell* is one controller in one condition (team size N, range R, latency, jitter, drop;
the other loss kinds and ``max_age_steps`` are fixed for the sweep). Every cell of a team
size sees the same initial states, and trajectory b uses link seed ``link_seed(seed, b)``
in every cell, so two controllers (and two latencies) are compared on the same starts and
the same per-message random numbers: a paired design. Several files under one controller
name are its training seeds: cells are computed per file, summaries pool the seeds, and the
paired tests compare per trajectory the mean over seeds (failures: the fraction of seeds that
failed, by paired bootstrap; exact McNemar as well when each side has one seed).

Two engines compute a cell:

- ``batched``: the centralized delayed model (:mod:`swarm_runtime.evaluation.delayed`),
  one torch rollout of all trajectories of the cell; fast, for large grids;
- ``runtime``: one lockstep ``swarm run`` of real agent processes per trajectory, W at a
  time. With the same seeds both engines give the same trajectories (test).

A finished cell is written to ``cells/<key>.json`` (the key hashes everything that
determines its result) and never recomputed, so an interrupted or extended sweep picks up
where it stopped; the runtime engine also keeps each finished trajectory.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, model_validator

from swarm_runtime.comm.impairment import MAX_SEED, REASONS, ImpairmentConfig
from swarm_runtime.comm.links import NO_AGGREGATE
from swarm_runtime.config import FrozenModel
from swarm_runtime.evaluation.stats import (
    mean_over_seeds,
    oriented_pairs,
    paired_errors,
    paired_failure_fractions,
    rate_summary,
)
from swarm_runtime.files import atomic_path, write_atomically
from swarm_runtime.model.weights import ModelWeights, load_weights
from swarm_runtime.supervise.signals import wait_first_failure
from swarm_runtime.tasks import task_with_overrides
from swarm_runtime.tasks.base import Task
from swarm_runtime.train.coordinator import RoundRunner

Engine = Literal["batched", "runtime"]
NonNegative = Annotated[float, Field(ge=0)]


class SweepModel(FrozenModel):
    """One model file of the sweep; files that share a ``name`` are seeds of one controller."""

    name: str = Field(description="Controller label in tables and figures (shared by its seeds).")
    path: str = Field(description="Model file (.safetensors).")
    sha256: str = Field(description="Content hash: a changed file is a different controller.")


class SweepSpec(FrozenModel):
    """Everything that determines a sweep's results (saved as ``sweep.json``)."""

    task: str = Field(description="Task name.")
    task_config: dict[str, Any] = Field(default_factory=dict, description="Overrides of the task's config.")
    models: list[SweepModel] = Field(min_length=1, description="Controllers.")
    agents: list[Annotated[int, Field(ge=2)]] = Field(min_length=1, description="Team sizes.")
    ranges: list[Annotated[float, Field(gt=0)]] = Field(
        min_length=1, description="Communication ranges R [m]."
    )
    latency_ms: list[NonNegative] = Field(min_length=1, description="Extra one-way latencies [ms].")
    jitter_ms: list[NonNegative] = Field(default=[0.0], min_length=1, description="Latency jitters (±) [ms].")
    drop: list[Annotated[float, Field(ge=0, le=1)]] = Field(
        min_length=1, description="Independent drop probabilities."
    )
    sensing_latency_ms: list[NonNegative] = Field(
        default=[0.0], min_length=1, description="Each robot's sensing delays [ms] (docs/runtime.md)."
    )
    actuation_latency_ms: list[NonNegative] = Field(
        default=[0.0], min_length=1, description="Each robot's actuation delays [ms]; commands are held."
    )
    links: ImpairmentConfig = Field(
        default_factory=ImpairmentConfig,
        description="The other loss kinds (burst, reception, outages, drop per metre) for every cell; "
        "its latency, jitter, drop and seed are replaced per cell and trajectory.",
    )
    max_age_steps: int = Field(default=5, ge=0, description="Oldest aggregate an agent combines [steps].")
    trajectories: int = Field(ge=1, description="Trajectories per cell.")
    steps: int | None = Field(default=None, ge=1, description="Steps per trajectory (default: horizon).")
    seed: int = Field(
        default=0,
        ge=0,
        le=MAX_SEED // 1_000_004,  # its link seeds (link_seed) stay within a run's seeds
        description="Seed of the initial states and link decisions.",
    )
    engine: Engine = Field(default="batched", description="batched (torch) or runtime (agent processes).")

    @model_validator(mode="after")
    def _seeds_are_distinct(self) -> SweepSpec:
        seen: set[tuple[str, str]] = set()
        for m in self.models:
            if (m.name, m.sha256) in seen:
                raise ValueError(f"controller {m.name!r} lists the same model file twice ({m.path})")
            seen.add((m.name, m.sha256))
        return self

    def controllers(self) -> dict[str, list[SweepModel]]:
        """Controller name → its model files (seeds), in the order given."""
        out: dict[str, list[SweepModel]] = {}
        for m in self.models:
            out.setdefault(m.name, []).append(m)
        return out

    def seed_of(self, model: SweepModel) -> int:
        """Index of ``model`` among its controller's files."""
        return next(i for i, m in enumerate(self.controllers()[model.name]) if m.sha256 == model.sha256)


@dataclass(frozen=True)
class Cell:
    """One controller in one condition."""

    model: SweepModel
    agents: int
    range: float
    latency_ms: float
    jitter_ms: float
    drop: float
    sensing_latency_ms: float = 0.0
    actuation_latency_ms: float = 0.0

    def condition(self) -> dict[str, float | int]:
        return {
            "agents": self.agents,
            "range": self.range,
            "latency_ms": self.latency_ms,
            "jitter_ms": self.jitter_ms,
            "drop": self.drop,
            "sensing_latency_ms": self.sensing_latency_ms,
            "actuation_latency_ms": self.actuation_latency_ms,
        }

    def key(self, spec: SweepSpec) -> str:
        """Hash of everything that determines this cell's result."""
        links = spec.links.model_dump(exclude={"latency_ms", "jitter_ms", "drop", "seed"})
        condition = self.condition()
        for robot_link in ("sensing_latency_ms", "actuation_latency_ms"):
            if not condition[robot_link]:
                del condition[robot_link]  # a cell without them keeps the key it had before them
        identity = {
            "engine": spec.engine,
            "task": spec.task,
            "task_config": spec.task_config,
            "model": self.model.sha256,
            **condition,
            "links": links,
            "max_age_steps": spec.max_age_steps,
            "trajectories": spec.trajectories,
            "steps": spec.steps,
            "seed": spec.seed,
        }
        return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:20]

    def impairment(self, spec: SweepSpec, trajectory: int) -> ImpairmentConfig:
        return spec.links.replace(
            latency_ms=self.latency_ms,
            jitter_ms=self.jitter_ms,
            drop=self.drop,
            seed=link_seed(spec.seed, trajectory),
        )

    def robot_links(self, spec: SweepSpec, trajectory: int) -> dict[str, ImpairmentConfig]:
        """The run config's ``sensing`` and ``actuation`` of a trajectory (the aggregates' seed)."""
        seed = link_seed(spec.seed, trajectory)
        return {
            "sensing": ImpairmentConfig(latency_ms=self.sensing_latency_ms, seed=seed),
            "actuation": ImpairmentConfig(latency_ms=self.actuation_latency_ms, seed=seed),
        }


def link_seed(seed: int, trajectory: int) -> int:
    """Impairment seed of trajectory ``trajectory``: the same in every cell of a sweep."""
    return seed * 1_000_003 + trajectory


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def cells_of(spec: SweepSpec) -> list[Cell]:
    """The grid, controllers innermost (so paired cells finish together)."""
    return [
        Cell(model, n, r, lat, jit, drop, sense, act)
        for n, r, jit, sense, act, lat, drop, model in itertools.product(
            spec.agents,
            spec.ranges,
            spec.jitter_ms,
            spec.sensing_latency_ms,
            spec.actuation_latency_ms,
            spec.latency_ms,
            spec.drop,
            spec.models,
        )
    ]


def task_for(spec: SweepSpec, radius: float) -> Task[Any, Any]:
    """The task with the sweep's overrides and range ``radius``."""
    return task_with_overrides(spec.task, {**spec.task_config, Task.RANGE_FIELD: radius})


def initial_states(task: Task[Any, Any], spec: SweepSpec, agents: int) -> Any:
    """The trajectories' initial states for team size ``agents``: shared by every cell with it, and
    trajectory k the same start for any ``--trajectories`` above k."""
    return task.draw_initial_states(agents, spec.trajectories, [spec.seed, agents])


def link_statistics(ages: np.ndarray, adjacency: np.ndarray) -> list[dict[str, float | None]]:
    """Per trajectory: fraction of links that combined an aggregate, of fresh ones, the mean age."""
    out = []
    for b in range(ages.shape[0]):
        used = ages[b][adjacency[b] > 0]
        combined = used[used != NO_AGGREGATE]
        out.append(
            {
                "fraction_aggregates_used": float(combined.size / used.size) if used.size else None,
                "fraction_aggregates_fresh": float((used == 0).sum() / used.size) if used.size else None,
                "mean_aggregate_age": float(combined.mean()) if combined.size else None,
            }
        )
    return out


# ---------------------------------------------------------------------- engines
def batched_cell(spec: SweepSpec, cell: Cell, weights: ModelWeights) -> list[dict[str, Any]]:
    from swarm_runtime.evaluation.delayed import delayed_links_rollout
    from swarm_runtime.run_config import default_hold_steps

    task = task_for(spec, cell.range)
    initial = initial_states(task, spec, cell.agents)
    seeds = [link_seed(spec.seed, b) for b in range(spec.trajectories)]
    robot_links = cell.robot_links(spec, 0)  # each trajectory reseeds them with its own seed
    rollout, record = delayed_links_rollout(
        task,
        weights,
        initial,
        cell.impairment(spec, 0),
        seeds,
        spec.max_age_steps,
        steps=spec.steps,
        sensing=robot_links["sensing"],
        actuation=robot_links["actuation"],
        hold_steps=default_hold_steps(task.time_step),  # what a runtime cell's run config holds
    )
    links = link_statistics(record.age_array(), rollout.adjacency)
    assert record.dropped is not None
    drops = [
        {f"dropped_{reason}": int(count) for reason, count in zip(REASONS, row, strict=True)}
        for row in record.dropped
    ]
    return [{**m, **lk, **d} for m, lk, d in zip(task.metrics(rollout), links, drops, strict=True)]


_RUNTIME_KEYS = {
    "task",
    "agents",
    "mode",
    "status",
    "exit_code",
    "last_step",
    "agents_lost",
    "agents_rejoined",
    "timing",
}


@dataclass(frozen=True)
class Transport:
    """How the runtime engine's runs talk: not part of the spec (it does not change results)."""

    zenoh_config: Path | None = None
    """A Zenoh JSON5 file (TLS, credentials) for each run's router, sim and agents."""
    scheme: str = "tcp"
    """Each run's router listens on ``{scheme}/127.0.0.1:<a free port>`` (``tls`` with a TLS config)."""


COORDINATED_MODEL = "(weights pushed by the coordinator)"
"""A coordinated trajectory's ``model``: its workers run the weights the coordinator serves."""


def trajectory_config(
    spec: SweepSpec, cell: Cell, trajectory: int, model: str, initial_state: str | None
) -> Any:
    """The lockstep run config of one trajectory of ``cell`` (local or on a worker alike)."""
    from swarm_runtime.run_config import RunConfig, RunMode

    task = task_for(spec, cell.range)
    return RunConfig(
        run_id=f"sweep-{cell.key(spec)[:10]}-{trajectory}-{os.getpid()}",
        task=spec.task,
        task_config={**spec.task_config, Task.RANGE_FIELD: cell.range},
        agents=cell.agents,
        model=model,
        mode=RunMode.LOCKSTEP,
        steps=spec.steps or task.horizon_steps,
        initial_state=initial_state,
        impairment=cell.impairment(spec, trajectory),
        **cell.robot_links(spec, trajectory),
        max_age_steps=spec.max_age_steps,
        plot=False,  # the sweep's report has the plots; one per trajectory would be most of its CPU
    )


def trajectory_row(
    metrics: dict[str, Any], arrays: dict[str, np.ndarray], agents_total: dict[str, Any]
) -> dict[str, Any]:
    """A runtime trajectory's row: the run's metrics (not the run's own bookkeeping), its links'
    statistics and the aggregates its agents dropped, by reason."""
    links = link_statistics(arrays["aggregate_age"], arrays["adjacency"])[0]
    drops = {
        f"dropped_{reason}": int(agents_total.get(f"aggregates_dropped_{reason}", 0)) for reason in REASONS
    }
    return {**{k: v for k, v in metrics.items() if k not in _RUNTIME_KEYS}, **links, **drops}


def _runtime_trajectory(
    spec: SweepSpec,
    cell: Cell,
    trajectory: int,
    folder: Path,
    cancel: threading.Event,
    transport: Transport = Transport(),
) -> dict[str, Any]:
    from swarm_runtime.supervise.launcher import free_port, run_local

    done = folder / "result.json"
    if done.is_file():
        loaded: dict[str, Any] = json.loads(done.read_text())
        return loaded
    folder.mkdir(parents=True, exist_ok=True)
    task = task_for(spec, cell.range)
    start = initial_states(task, spec, cell.agents).select(slice(trajectory, trajectory + 1))
    np.savez(folder / "initial.npz", **start.arrays())
    config = trajectory_config(
        spec, cell, trajectory, str(Path(cell.model.path).resolve()), str(folder / "initial.npz")
    )
    result = run_local(
        config,
        folder,
        progress=False,
        cancel=cancel,
        zenoh_config=transport.zenoh_config,
        endpoint=f"{transport.scheme}/127.0.0.1:{free_port()}",
    )
    if result.exit_code != 0 or result.metrics is None:
        raise SweepError(
            f"{cell.model.name} at {cell.condition()}, trajectory {trajectory}: run exited "
            f"{result.exit_code} (logs in {folder / 'logs'})"
        )
    with np.load(folder / "trajectory.npz") as data:
        arrays = {k: data[k] for k in ("aggregate_age", "adjacency")}
    totals = result.messages.agents_total if result.messages is not None else {}
    row = trajectory_row(result.metrics.model_dump(), arrays, totals)
    write_atomically(done, json.dumps(row))
    return row


class SweepError(RuntimeError):
    """A cell could not be computed (a runtime run failed)."""


# ---------------------------------------------------------------------- the sweep
@dataclass
class SweepOutcome:
    """Every trajectory's row, the summaries and the written files."""

    records: list[dict[str, Any]]
    summary: dict[str, Any]
    paths: dict[str, Path]
    computed: int
    """Cells computed in this call (the others came from ``cells/``)."""


def run_delay_sweep(
    spec: SweepSpec,
    out: Path,
    workers: int = 1,
    progress: bool = True,
    on_cell: Callable[[Cell, int, int], None] | None = None,
    transport: Transport = Transport(),
    runner: RoundRunner | None = None,
) -> SweepOutcome:
    """Compute every missing cell (resumable), then write CSV, JSON and heatmaps to ``out``;
    ``transport`` is how the runtime engine's runs connect. With ``runner`` (a coordinator), the
    runtime engine's trajectories run as jobs on its worker swarms, the batched engine's cells on
    its compute workers (:mod:`swarm_runtime.evaluation.sweep_jobs`)."""
    from tqdm import tqdm

    out = Path(out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    write_atomically(out / "sweep.json", spec.model_dump_json(indent=2))
    cells = cells_of(spec)
    results: dict[str, list[dict[str, Any]]] = {}
    todo = []
    for cell in cells:
        path = out / "cells" / f"{cell.key(spec)}.json"
        if path.is_file():
            results[cell.key(spec)] = json.loads(path.read_text())["rows"]
        else:
            todo.append(cell)
    units = len(todo) * (spec.trajectories if spec.engine == "runtime" else 1)
    bar = tqdm(
        total=units,
        desc=f"sweep ({spec.engine})",
        unit="run" if spec.engine == "runtime" else "cell",
        disable=not progress,
    )

    def finish(cell: Cell, rows: list[dict[str, Any]]) -> None:
        key = cell.key(spec)
        results[key] = rows
        document = {
            "cell": {"model": cell.model.name, "seed": spec.seed_of(cell.model), **cell.condition()},
            "rows": rows,
        }
        write_atomically(out / "cells" / f"{key}.json", json.dumps(document))
        if on_cell is not None:
            on_cell(cell, len(results), len(cells))

    try:
        if runner is not None:
            from swarm_runtime.evaluation import sweep_jobs

            if spec.engine == "batched":
                sweep_jobs.coordinated_batched_cells(spec, todo, finish, bar.update, runner)
            else:
                sweep_jobs.coordinated_cells(spec, todo, out, finish, bar.update, runner)
        elif spec.engine == "batched":
            _local_batched_cells(spec, todo, finish, bar)
        else:
            _runtime_cells(spec, todo, out, max(1, workers), finish, bar, transport)
    finally:
        bar.close()
    records = [
        {
            "controller": cell.model.name,
            "seed": spec.seed_of(cell.model),
            **cell.condition(),
            "trajectory": b,
            "engine": spec.engine,
            **row,
        }
        for cell in cells
        for b, row in enumerate(results[cell.key(spec)])
    ]
    summary = summarize_sweep(spec, records)
    paths = write_sweep_outputs(spec, records, summary, out)
    return SweepOutcome(records=records, summary=summary, paths=paths, computed=len(todo))


def _local_batched_cells(
    spec: SweepSpec, todo: Sequence[Cell], finish: Callable[[Cell, list[dict[str, Any]]], None], bar: Any
) -> None:
    """Each cell in this process, one after another."""
    weights = {m.sha256: load_weights(m.path) for m in spec.models}
    for cell in todo:
        bar.set_postfix_str(f"{cell.model.name} N={cell.agents} {cell.latency_ms:g}ms drop {cell.drop:g}")
        finish(cell, batched_cell(spec, cell, weights[cell.model.sha256]))
        bar.update(1)


def _runtime_cells(
    spec: SweepSpec,
    todo: Sequence[Cell],
    out: Path,
    workers: int,
    finish: Callable[[Cell, list[dict[str, Any]]], None],
    bar: Any,
    transport: Transport,
) -> None:
    """W lockstep runs at a time; a cell is written once all its trajectories are in."""
    cancel = threading.Event()
    rows: dict[str, list[dict[str, Any] | None]] = {c.key(spec): [None] * spec.trajectories for c in todo}
    lock = threading.Lock()

    def job(cell: Cell, b: int) -> None:
        folder = out / "runs" / cell.key(spec) / str(b)
        row = _runtime_trajectory(spec, cell, b, folder, cancel, transport)
        with lock:
            slots = rows[cell.key(spec)]
            slots[b] = row
            bar.update(1)
            if all(r is not None for r in slots):
                finish(cell, [r for r in slots if r is not None])

    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sweep-run") as pool:
        futures: list[Future[None]] = [pool.submit(job, c, b) for c in todo for b in range(spec.trajectories)]
        try:
            wait_first_failure(futures)
        except BaseException:
            cancel.set()  # Ctrl-C reaches this thread only: end the runs on the others
            for future in futures:
                future.cancel()
            raise


# ---------------------------------------------------------------------- summaries
LINK_FIELDS = ("latency_ms", "jitter_ms", "drop", "sensing_latency_ms", "actuation_latency_ms")
"""The fields of a condition that describe its links (the degradation's baseline is their first values)."""

CONDITION_FIELDS = ("agents", "range", *LINK_FIELDS)
"""The fields of a row that name its condition (the order of :func:`_condition_key`)."""


def _condition_key(row: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(row[k] for k in CONDITION_FIELDS)


def comparison_pairs(spec: SweepSpec, certificates: dict[str, dict[str, Any]]) -> list[tuple[str, str]]:
    """Every pair of controllers, oriented by :func:`oriented_pairs`: a δISS-certified one (every
    seed) minus one that is not, else the later listed minus the earlier; the first two come first."""
    return oriented_pairs(list(spec.controllers()), lambda name: bool(certificates.get(name, {}).get("diss")))


def comparison_pair(spec: SweepSpec, certificates: dict[str, dict[str, Any]]) -> tuple[str, str] | None:
    """(A, B) for the difference maps B − A: the first two controllers' pair (None with one)."""
    pairs = comparison_pairs(spec, certificates)
    return pairs[0] if pairs else None


def sweep_certificates(spec: SweepSpec) -> dict[str, dict[str, Any]]:
    """Per controller: whether every seed is certified ISS and δISS, each seed's certificate, and
    beside it (as in an evaluation's report) its validation loss (None: the file records none)."""
    from swarm_runtime.stability.certificate import certify

    certificates: dict[str, dict[str, Any]] = {}
    for name, files in spec.controllers().items():
        weights = [load_weights(m.path) for m in files]
        per_seed = [certify(w).summary() for w in weights]
        certificates[name] = {
            "iss": all(c["iss"] for c in per_seed),
            "diss": all(c["diss"] for c in per_seed),
            "seeds": per_seed,
            "validation_losses": [w.validation_loss for w in weights],
        }
    return certificates


def summarize_sweep(spec: SweepSpec, records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per cell: quartiles of the task's headline metrics, failure rate with CI, link statistics;
    per condition: paired tests of the comparison pair; the controllers' certificates."""
    from swarm_runtime.tasks import get_task

    task = get_task(spec.task)
    metrics = list(task.headline_metrics)
    certificates = sweep_certificates(spec)
    cells = []
    by_condition: dict[tuple[Any, ...], dict[str, list[dict[str, Any]]]] = {}
    for key, group in itertools.groupby(
        sorted(records, key=lambda r: (_condition_key(r), r["controller"])),
        key=lambda r: (_condition_key(r), r["controller"]),
    ):
        rows = sorted(group, key=lambda r: (r["seed"], r["trajectory"]))
        by_condition.setdefault(key[0], {})[key[1]] = rows
        seeds = sorted({r["seed"] for r in rows})
        entry: dict[str, Any] = {
            "controller": key[1],
            **{k: rows[0][k] for k in CONDITION_FIELDS},
            "seeds": len(seeds),
        }
        for m in metrics:
            values = np.array([r[m] for r in rows], dtype=float)
            values = values[np.isfinite(values)]  # a metric that does not apply to a run (NaN)
            if values.size:
                q1, med, q3 = np.percentile(values, [25, 50, 75])
                entry[m] = {"median": float(med), "q1": float(q1), "q3": float(q3), "n": int(values.size)}
            else:
                entry[m] = {"median": float("nan"), "q1": float("nan"), "q3": float("nan"), "n": 0}
        entry["failure"] = rate_summary([bool(r["failure"]) for r in rows])
        entry["failure_per_seed"] = [
            float(np.mean([bool(r["failure"]) for r in rows if r["seed"] == s])) for s in seeds
        ]
        for name in ("fraction_aggregates_used", "fraction_aggregates_fresh", "mean_aggregate_age"):
            present = [r[name] for r in rows if r.get(name) is not None]
            entry[name] = float(np.mean(present)) if present else None
        cells.append(entry)
    pair = comparison_pair(spec, certificates)
    comparisons = []
    degradation = []
    for a, b in comparison_pairs(spec, certificates):
        degradation += _degradation(spec, by_condition, a, b, metrics[0])
        for condition, per_controller in sorted(by_condition.items()):
            if a not in per_controller or b not in per_controller:
                continue
            ra, rb = per_controller[a], per_controller[b]
            one_seed_each = {r["seed"] for r in ra} == {r["seed"] for r in rb} == {0}
            error = paired_errors(mean_over_seeds(ra, metrics[0]), mean_over_seeds(rb, metrics[0]))
            failure = paired_failure_fractions(
                mean_over_seeds(ra, "failure"), mean_over_seeds(rb, "failure"), one_seed_each
            )
            comparisons.append(
                {
                    **dict(zip(CONDITION_FIELDS, condition, strict=True)),
                    "a": a,
                    "b": b,
                    metrics[0]: error,
                    "failure": failure,
                }
            )
    return {
        "spec": json.loads(spec.model_dump_json()),
        "certificates": certificates,
        "headline_metrics": task.headline_metrics,
        "difference": None if pair is None else {"a": pair[0], "b": pair[1]},
        "cells": cells,
        "comparisons": comparisons,
        "degradation": degradation,
    }


def _degradation(
    spec: SweepSpec,
    by_condition: dict[tuple[Any, ...], dict[str, list[dict[str, Any]]]],
    a: str,
    b: str,
    metric: str,
) -> list[dict[str, Any]]:
    """Does one controller degrade less than the other? Per condition, each trajectory's change of
    ``metric`` from the baseline link (the grid's first latency, jitter and drop, at the same N
    and R), averaged over seeds; B's change against A's by Wilcoxon signed-rank."""
    baseline = tuple(getattr(spec, field)[0] for field in LINK_FIELDS)
    out = []
    for condition, per_controller in sorted(by_condition.items()):
        agents, radius, *link = condition
        reference = by_condition.get((agents, radius, *baseline))
        if tuple(link) == baseline or reference is None:
            continue
        if not all(name in group for name in (a, b) for group in (per_controller, reference)):
            continue
        change_a = mean_over_seeds(per_controller[a], metric) - mean_over_seeds(reference[a], metric)
        change_b = mean_over_seeds(per_controller[b], metric) - mean_over_seeds(reference[b], metric)
        out.append(
            {
                **dict(zip(CONDITION_FIELDS, condition, strict=True)),
                "a": a,
                "b": b,
                "baseline": dict(zip(LINK_FIELDS, baseline, strict=True)),
                metric: {
                    "a_median_change": float(np.nanmedian(change_a))
                    if np.isfinite(change_a).any()
                    else float("nan"),
                    "b_median_change": float(np.nanmedian(change_b))
                    if np.isfinite(change_b).any()
                    else float("nan"),
                    **paired_errors(change_a, change_b),
                },
            }
        )
    return out


def write_sweep_outputs(
    spec: SweepSpec, records: list[dict[str, Any]], summary: dict[str, Any], out: Path
) -> dict[str, Path]:
    """``results.csv`` (one row per controller × condition × trajectory), ``summary.json``, heatmaps."""
    from swarm_runtime.plots import plot_sweep_heatmaps

    paths: dict[str, Path] = {}
    csv_path = out / "results.csv"
    fields = list(dict.fromkeys(k for r in records for k in r))
    with atomic_path(csv_path) as tmp, tmp.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(records)
    paths["csv"] = csv_path
    json_path = out / "summary.json"
    write_atomically(json_path, json.dumps(summary, indent=2))
    paths["json"] = json_path
    metric = next(iter(summary["headline_metrics"]))
    label = summary["headline_metrics"][metric]
    robot = len(spec.sensing_latency_ms) > 1 or len(spec.actuation_latency_ms) > 1
    for r, jitter, sense, act in itertools.product(
        spec.ranges, spec.jitter_ms, spec.sensing_latency_ms, spec.actuation_latency_ms
    ):
        suffix = "" if len(spec.ranges) == 1 and len(spec.jitter_ms) == 1 else f"_R{r:g}_J{jitter:g}"
        suffix += f"_S{sense:g}_A{act:g}" if robot else ""
        page = {"range": r, "jitter_ms": jitter, "sensing_latency_ms": sense, "actuation_latency_ms": act}
        cells = [c for c in summary["cells"] if all(c[k] == v for k, v in page.items())]
        difference = summary["difference"] or {}
        comparisons = [
            c
            for c in summary["comparisons"]
            if all(c[k] == v for k, v in page.items())
            and (c["a"], c["b"]) == (difference.get("a"), difference.get("b"))  # the map's pair
        ]
        robot_title = f", sensing {sense:g} ms, actuation {act:g} ms" if sense or act else ""
        title = (
            f"{spec.task}: R = {r:g} m, jitter ± {jitter:g} ms{robot_title}, "
            f"{spec.trajectories} trajectories per cell ({spec.engine} engine)"
        )
        for kind in ("failure", metric):
            path = out / f"heatmap_{'failure_rate' if kind == 'failure' else metric}{suffix}.png"
            plot_sweep_heatmaps(
                cells,
                comparisons,
                controllers=list(spec.controllers()),
                agents=spec.agents,
                latencies=spec.latency_ms,
                drops=spec.drop,
                metric=kind,
                label="failure rate" if kind == "failure" else f"median {label}",
                difference=summary["difference"],
                path=path,
                title=title,
            )
            paths[path.stem] = path
        degradation = [
            d
            for d in summary["degradation"]
            if all(d[k] == v for k, v in page.items())
            and (d["a"], d["b"]) == (difference.get("a"), difference.get("b"))
        ]
        if degradation:
            path = out / f"heatmap_degradation_{metric}{suffix}.png"
            plot_sweep_heatmaps(
                *_degradation_cells(degradation, metric, spec),
                controllers=list(spec.controllers()),
                agents=spec.agents,
                latencies=spec.latency_ms,
                drops=spec.drop,
                metric="change",
                label=f"median change of {label}",
                difference=summary["difference"],
                path=path,
                title=title + f"\nchange from {spec.latency_ms[0]:g} ms, drop {spec.drop[0]:g}, paired",
            )
            paths[path.stem] = path
    return paths


def _degradation_cells(
    degradation: list[dict[str, Any]], metric: str, spec: SweepSpec
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The degradation rows as heatmap cells (each controller's median change, 0 at the baseline)
    and comparisons (the paired test of the changes)."""
    cells, comparisons = [], []
    for d in degradation:
        where = {"agents": d["agents"], "drop": d["drop"], "latency_ms": d["latency_ms"]}
        change = d[metric]
        for side in ("a", "b"):
            cells.append(
                {**where, "controller": d[side], "change": {"median": change[f"{side}_median_change"]}}
            )
        comparisons.append({**where, "a": d["a"], "b": d["b"], "change": change})
    # the baseline itself changes by 0, on the page where it lies (the robot delays of its own)
    taken = {(c["agents"], c["drop"], c["latency_ms"]) for c in cells}
    for n in {d["agents"] for d in degradation}:
        base = {"agents": n, "drop": spec.drop[0], "latency_ms": spec.latency_ms[0]}
        if (n, base["drop"], base["latency_ms"]) in taken:
            continue
        for name in {d[side] for d in degradation for side in ("a", "b")}:
            cells.append({**base, "controller": name, "change": {"median": 0.0}})
    return cells, comparisons
