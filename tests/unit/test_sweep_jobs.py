"""A runtime sweep's trajectories as coordinator jobs, without a network: a fake coordinator
answers each job as a worker would (``result_blob``), and the sweep's screening and rows are
checked against the task's own rollout. (Real workers, bit for bit against local runs:
``tests/system/test_sweep_engines.py``.)"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm_runtime.evaluation.sweep import SweepModel, SweepSpec, file_sha256, run_delay_sweep
from swarm_runtime.evaluation.sweep_jobs import meta_problem
from swarm_runtime.files import read_npz
from swarm_runtime.model.weights import random_weights
from swarm_runtime.nodes.worker import result_blob
from swarm_runtime.run_config import RunConfig
from swarm_runtime.tasks import task_with_overrides
from swarm_runtime.train.coordinator import PreparedJob

STEPS = 5
AGENTS = 3
DROPS = 2
"""The fake workers' agents report this many aggregates dropped at random, per trajectory."""


def good_meta() -> dict[str, Any]:
    return {
        "metrics": {"agents_silent": {}, "certificate_reported": None},
        "agents_total": {"aggregates_dropped_random": DROPS, "aggregates_heard": 40},
    }


class FakeCoordinator:
    """Runs each job as the task's own rollout under zero control, as a worker would send it back;
    ``tamper(job_id, arrays)`` may change a first answer (a refused one is answered again)."""

    run_id = "sweep-fake"

    def __init__(self, tamper: Callable[[str, dict[str, np.ndarray]], bool] | None = None) -> None:
        self.rounds: list[tuple[int, list[str], str]] = []
        self.configs: list[RunConfig] = []
        self.refused: list[str] = []
        self.rollouts: dict[str, Any] = {}
        self.tamper = tamper

    def say(self, text: str) -> None:
        pass

    def run_round(
        self,
        jobs: Sequence[PreparedJob],
        weights_blob: bytes,
        version: int,
        keep: Callable[[str, bytes], None],
        label: str,
        check: Any = None,
    ) -> None:
        self.rounds.append((version, [j.id for j in jobs], label))
        for job in jobs:
            config = RunConfig.model_validate(job.config)
            self.configs.append(config)
            task = task_with_overrides(config.task, config.task_config)
            initial = task.state_type.from_arrays(read_npz(job.initial_state))
            rollout = task.rollout(
                initial,
                lambda state, obs, adj, t: np.zeros((*obs.shape[:2], 2)),  # flocking: 2-D accelerations
                steps=config.steps,
                record_expert=False,
            )
            self.rollouts[job.id] = (task, rollout)
            arrays: dict[str, np.ndarray] = {f"state.{k}": v for k, v in rollout.states.arrays().items()}
            arrays.update(
                observations=rollout.observations,
                actions=rollout.actions,
                adjacency=rollout.adjacency,
                aggregate_age=np.zeros(rollout.adjacency.shape, np.int8),
            )
            meta = good_meta()
            if self.tamper is not None and self.tamper(job.id, arrays):
                problem = check(job.id, arrays, meta)
                assert problem is not None, "a tampered result passed the screening"
                self.refused.append(problem)
                arrays = {f"state.{k}": v for k, v in rollout.states.arrays().items()} | {
                    "observations": rollout.observations,
                    "actions": rollout.actions,
                    "adjacency": rollout.adjacency,
                    "aggregate_age": np.zeros(rollout.adjacency.shape, np.int8),
                }
            assert check(job.id, arrays, meta) is None
            keep(job.id, result_blob(arrays, meta))


@pytest.fixture
def spec(tmp_path: Path) -> SweepSpec:
    task = task_with_overrides("flocking", {})
    models = []
    for seed in (0, 1):
        path = tmp_path / f"m{seed}.safetensors"
        random_weights(task.default_architecture(), seed=seed).save(path)
        models.append(SweepModel(name="m", path=str(path), sha256=file_sha256(path)))
    return SweepSpec(
        task="flocking",
        models=models,
        agents=[AGENTS],
        ranges=[4.0],
        latency_ms=[0.0, 20.0],
        drop=[0.0],
        trajectories=2,
        steps=STEPS,
        engine="runtime",
    )


def test_coordinated_rows_are_the_tasks_metrics_of_what_came_back(spec: SweepSpec, tmp_path: Path) -> None:
    fake = FakeCoordinator()
    outcome = run_delay_sweep(spec, tmp_path / "out", progress=False, runner=fake)
    # one round per model file, versions apart, every trajectory of its cells in it
    assert [(v, len(ids)) for v, ids, _ in fake.rounds] == [(1, 4), (2, 4)]
    assert all(c.run_id == fake.run_id and c.steps == STEPS and c.agents == AGENTS for c in fake.configs)
    assert sorted({c.impairment.latency_ms for c in fake.configs}) == [0.0, 20.0]
    assert {c.impairment.seed for c in fake.configs} == {0, 1}  # the trajectories' link seeds
    assert outcome.computed == 4 and len(outcome.records) == 8
    by_job = {}
    for path in (tmp_path / "out" / "runs").glob("*/*/result.json"):
        by_job[f"{path.parent.parent.name}-{path.parent.name}"] = json.loads(path.read_text())
        assert (path.parent / "result.npz").is_file()
    assert set(by_job) == set(fake.rollouts)
    for job_id, (task, rollout) in fake.rollouts.items():
        row = by_job[job_id]
        for name, value in task.metrics(rollout)[0].items():
            assert row[name] == value, name  # recomputed from the returned states
        assert row["dropped_random"] == DROPS and row["dropped_burst"] == 0
        assert row["fraction_aggregates_used"] == 1.0 and row["mean_aggregate_age"] == 0.0
        assert row["agents_silent"] == {} and row["certificate_reported"] is None


def test_a_resumed_sweep_reuses_every_kept_trajectory(spec: SweepSpec, tmp_path: Path) -> None:
    first = run_delay_sweep(spec, tmp_path / "out", progress=False, runner=FakeCoordinator())
    for cell in (tmp_path / "out" / "cells").glob("*.json"):
        cell.unlink()  # the cells are lost, the trajectories' rows are kept
    again = FakeCoordinator()
    second = run_delay_sweep(spec, tmp_path / "out", progress=False, runner=again)
    assert again.rounds == [] and second.records == first.records


def test_a_result_that_did_not_start_from_the_jobs_state_is_refused(spec: SweepSpec, tmp_path: Path) -> None:
    def moved_start(job_id: str, arrays: dict[str, np.ndarray]) -> bool:
        arrays["state.positions"] = arrays["state.positions"].copy()
        arrays["state.positions"][0, 0, 0, 0] += 1.0
        return True

    def lost_graph(job_id: str, arrays: dict[str, np.ndarray]) -> bool:
        del arrays["adjacency"]
        return True

    for tamper, reason in ((moved_start, "initial state"), (lost_graph, "adjacency is missing")):
        fake = FakeCoordinator(tamper)
        run_delay_sweep(spec, tmp_path / reason.replace(" ", "_"), progress=False, runner=fake)
        assert len(fake.refused) == 8 and all(reason in p for p in fake.refused)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda m: m.pop("agents_total"), "agents_total"),
        (lambda m: m.update(agents_total=[1, 2]), "agents_total"),
        (lambda m: m["agents_total"].update(aggregates_dropped_random=-1), "agents_total"),
        (lambda m: m["agents_total"].update(aggregates_dropped_random=True), "agents_total"),
        (lambda m: m["agents_total"].update(aggregates_dropped_random=1.5), "agents_total"),
        (lambda m: m.update(metrics="fine"), "metrics are not a mapping"),
        (lambda m: m["metrics"].update(agents_silent={"0": "x"}), "agents_silent"),
        (lambda m: m["metrics"].update(agents_silent=[0]), "agents_silent"),
        (lambda m: m["metrics"].update(certificate_reported=[True]), "certificate_reported"),
    ],
)
def test_a_meta_that_cannot_make_a_row_is_refused(change: Any, reason: str) -> None:
    assert meta_problem(good_meta()) is None
    meta = good_meta()
    change(meta)
    problem = meta_problem(meta)
    assert problem is not None and reason in problem


class FakeComputeWorkers:
    """Computes each batched cell as a compute worker does (``run_compute_job``)."""

    run_id = "sweep-fake"

    def __init__(self, tamper: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.rounds: list[tuple[int, int]] = []
        self.refused: list[str] = []
        self.tamper = tamper

    def say(self, text: str) -> None:
        pass

    def run_round(
        self,
        jobs: Sequence[PreparedJob],
        weights_blob: bytes,
        version: int,
        keep: Callable[[str, bytes], None],
        label: str,
        check: Any = None,
    ) -> None:
        from swarm_runtime.evaluation.compute_jobs import run_compute_job
        from swarm_runtime.model.weights import weights_from_bytes

        self.rounds.append((version, len(jobs)))
        weights = weights_from_bytes(weights_blob, "round")
        for job in jobs:
            assert job.kind == "compute"
            arrays, meta = run_compute_job(job.config, weights, job.initial_state)
            if self.tamper is not None:
                bad = {"rows": [dict(r) for r in meta["rows"]]}
                self.tamper(bad)
                problem = check(job.id, arrays, bad)
                assert problem is not None, "a tampered result passed the screening"
                self.refused.append(problem)
            assert check(job.id, arrays, meta) is None
            keep(job.id, result_blob(arrays, meta))


def test_batched_cells_on_compute_workers_equal_the_local_sweep(spec: SweepSpec, tmp_path: Path) -> None:
    import torch

    batched = spec.model_copy(update={"engine": "batched", "steps": 20})
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # as a compute worker computes
    try:
        local = run_delay_sweep(batched, tmp_path / "local", progress=False)
    finally:
        torch.set_num_threads(previous)
    fake = FakeComputeWorkers()
    remote = run_delay_sweep(batched, tmp_path / "remote", progress=False, runner=fake)
    assert fake.rounds == [(1, 2), (2, 2)]  # a round per model file, its two latencies
    assert remote.records == local.records and remote.computed == 4
    again = FakeComputeWorkers()
    assert run_delay_sweep(batched, tmp_path / "remote", progress=False, runner=again).computed == 0
    assert again.rounds == []  # finished cells are kept, whichever way they were computed


@pytest.mark.parametrize(
    ("tamper", "reason"),
    [
        (lambda m: m["rows"].pop(), "are not 2"),
        (lambda m: m.update(rows="all good"), "are not 2"),
        (lambda m: m["rows"][0].update(flocking_error="fine"), "not a number"),
        (lambda m: m["rows"][1].update(extra=1), "same fields"),
        (lambda m: m["rows"].__setitem__(0, {}), "not a mapping"),
    ],
)
def test_a_cell_whose_rows_are_not_its_own_is_refused(
    spec: SweepSpec, tmp_path: Path, tamper: Any, reason: str
) -> None:
    batched = spec.model_copy(update={"engine": "batched", "steps": 5, "latency_ms": [0.0]})
    fake = FakeComputeWorkers(tamper)
    run_delay_sweep(batched, tmp_path / "out", progress=False, runner=fake)
    assert fake.refused and all(reason in p for p in fake.refused), fake.refused


def test_a_compute_job_of_an_unknown_kind_or_cell_raises(spec: SweepSpec) -> None:
    from swarm_runtime.evaluation.compute_jobs import run_compute_job
    from swarm_runtime.evaluation.sweep_jobs import cell_description
    from swarm_runtime.model.weights import load_weights

    weights = load_weights(spec.models[0].path)
    with pytest.raises(ValueError, match="no computation of kind 'mine'"):
        run_compute_job({"kind": "mine"}, weights, b"")
    with pytest.raises(ValueError, match="the sweep has no cell 99"):
        run_compute_job(cell_description(spec, 99), weights, b"")
    with pytest.raises(ValueError, match="without its model's weights"):
        run_compute_job(cell_description(spec, 0), None, b"")
