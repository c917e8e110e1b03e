"""An evaluation's parts as compute jobs, without a network: a fake coordinator runs each job's
description as a compute worker does (``run_described_part``), and the evaluation must equal the
local one; a result that is not the part's is refused. (Real compute workers:
``tests/system/test_compute_workers.py``.)"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest

from swarm_runtime.evaluation.eval_jobs import example_problem, metrics_problem, run_described_part
from swarm_runtime.evaluation.evaluate import EXPERT, Controller, run_evaluation
from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.weights import random_weights, weights_from_bytes
from swarm_runtime.nodes.worker import result_blob
from swarm_runtime.tasks import get_task
from swarm_runtime.tasks.base import Condition
from swarm_runtime.train.coordinator import PreparedJob
from swarm_runtime.train.jobs import Job, JobBook


class FakeComputeWorkers:
    """Runs every job as a compute worker would, after ``tamper`` had a go at the first answer
    (a refused answer is run again, as the coordinator would queue it for another worker)."""

    run_id = "eval-fake"

    def __init__(self, tamper: Callable[[dict[str, np.ndarray], dict[str, Any]], None] | None = None) -> None:
        self.rounds: list[tuple[int, int, str]] = []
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
        self.rounds.append((version, len(jobs), label))
        weights = weights_from_bytes(weights_blob, "round") if weights_blob else None
        for job in jobs:
            assert job.kind == "compute"
            arrays, meta = run_described_part(job.config, weights, job.initial_state)
            if self.tamper is not None:
                bad_arrays, bad_meta = dict(arrays), {**meta, "metrics": [dict(r) for r in meta["metrics"]]}
                self.tamper(bad_arrays, bad_meta)
                problem = check(job.id, bad_arrays, bad_meta)
                assert problem is not None, "a tampered result passed the screening"
                self.refused.append(problem)
            assert check(job.id, arrays, meta) is None
            keep(job.id, result_blob(arrays, meta))


@pytest.fixture(scope="module")
def setup() -> tuple[Any, list[Controller], list[Condition]]:
    task = get_task("flocking", get_task("flocking").config.replace(duration=0.5))
    controllers = [Controller(EXPERT)] + [
        Controller("m", random_weights(task.default_architecture(), seed=s), seed=s) for s in (0, 1)
    ]
    conditions = [
        Condition(3, 4.0, FilterForm.INSTANTANEOUS),
        Condition(4, 2.0, FilterForm.DELAYED, overrides=(("leader_gain", 2.0),), tag="stiff"),
    ]
    return task, controllers, conditions


def test_parts_on_compute_workers_equal_the_local_evaluation(setup: Any) -> None:
    task, controllers, conditions = setup
    local = run_evaluation(task, controllers, conditions, trajectories=7, seed=3, progress=False)
    fake = FakeComputeWorkers()
    remote = run_evaluation(
        task, controllers, conditions, trajectories=7, seed=3, progress=False, runner=fake
    )
    assert remote.records == local.records
    assert set(remote.examples) == set(local.examples) == {EXPERT, "m"}
    for name, example in local.examples.items():
        np.testing.assert_array_equal(remote.examples[name].states.positions, example.states.positions)
        np.testing.assert_array_equal(remote.examples[name].adjacency, example.adjacency)
    # the expert's round first (no weights), then one round per model file
    assert [(v, label) for v, _, label in fake.rounds] == [
        (1, "evaluating: expert"),
        (2, "evaluating: m#0"),
        (3, "evaluating: m#1"),
    ]
    assert fake.rounds[0][1] == 2 * 2  # 7 expert trajectories: chunks of 5 and 2, in 2 conditions


@pytest.mark.parametrize(
    ("tamper", "reason"),
    [
        (lambda arrays, meta: meta["metrics"].pop(), "are not 2"),
        (lambda arrays, meta: meta.update(metrics={"a": 1}), "are not 2"),
        (lambda arrays, meta: meta["metrics"][0].update(flocking_error="low"), "not a number"),
        (lambda arrays, meta: meta["metrics"][0].update(flocking_error=float("inf")), "infinite"),
        (lambda arrays, meta: meta["metrics"][1].update(extra=1.0), "same fields"),
        (lambda arrays, meta: meta["metrics"].__setitem__(0, {}), "not a mapping"),
        (lambda arrays, meta: arrays.update(junk=np.zeros(2)), "'junk' that no rollout has"),
    ],
)
def test_a_result_that_is_not_the_parts_is_refused(setup: Any, tamper: Any, reason: str) -> None:
    task, controllers, conditions = setup
    fake = FakeComputeWorkers(tamper)
    run_evaluation(
        task, controllers[1:2], conditions[1:], trajectories=2, seed=3, progress=False, runner=fake
    )
    assert fake.refused and all(reason in p for p in fake.refused), fake.refused


def test_an_example_rollout_must_be_the_one_asked_for() -> None:
    good = {
        "observations": np.zeros((1, 5, 3, 4)),
        "actions": np.zeros((1, 5, 3, 2)),
        "adjacency": np.ones((1, 5, 3, 3)),
    }
    assert example_problem(good, wanted=True, agents=3) is None
    assert example_problem({}, wanted=False, agents=3) is None
    assert "no one asked for" in str(example_problem(good, wanted=False, agents=3))
    assert "no actions" in str(example_problem({k: v for k, v in good.items() if k != "actions"}, True, 3))
    assert "adjacency has shape" in str(example_problem(good, wanted=True, agents=4))
    nan = dict(good, observations=np.full((1, 5, 3, 4), np.nan))
    assert "not finite" in str(example_problem(nan, wanted=True, agents=3))
    assert metrics_problem({"metrics": [{"a": 1.0, "b": None, "ok": True}]}, 1) is None


def test_a_description_that_is_not_a_part_raises() -> None:
    with pytest.raises(ValueError, match="not an evaluation part"):
        run_described_part({"kind": "sweep_cell"}, None, b"")


def test_compute_jobs_go_to_compute_workers_only() -> None:
    book = JobBook([Job("episode", 4), Job("part", 4, kind="compute")], clock=lambda: 0.0)
    book.worker_up("swarm", agents_max=10)
    assert [(w, j.id) for w, j, _ in book.assignments()] == [("swarm", "episode")]
    assert book.unrunnable() == ["part"]  # no compute worker yet
    book.worker_up("calc", agents_max=4096, kind="compute")
    assert [(w, j.id) for w, j, _ in book.assignments()] == [("calc", "part")]
    book2 = JobBook([Job("episode", 4)], clock=lambda: 0.0)
    book2.worker_up("calc", agents_max=4096, kind="compute")
    assert book2.assignments() == [] and book2.unrunnable() == ["episode"]
