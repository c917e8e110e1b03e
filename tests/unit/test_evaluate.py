"""``run_evaluation``: a condition's config overrides reach the task, and metrics against the expert's
run from the same initial state are added to every record."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from swarm_runtime.evaluation.evaluate import EXPERT, Controller, run_evaluation
from swarm_runtime.model.config import FilterForm
from swarm_runtime.tasks import get_task
from swarm_runtime.tasks.base import Condition
from swarm_runtime.tasks.flocking import FlockingTask


class _Relative(FlockingTask):
    """Flocking whose relative metric is a run's flocking error minus the expert's."""

    def relative_to_expert(self, metrics: dict[str, Any], expert: dict[str, Any]) -> dict[str, float]:
        return {"excess": float(metrics["flocking_error"]) - float(expert["flocking_error"])}


def test_condition_overrides_change_the_task_and_only_that_condition() -> None:
    task = get_task("flocking")
    inst = FilterForm.INSTANTANEOUS
    conditions = [
        Condition(3, 4.0, inst, "a"),
        Condition(3, 4.0, inst, "b", overrides=(("max_acceleration", 0.01),), tag="weak"),
    ]
    result = run_evaluation(task, [Controller(EXPERT)], conditions, trajectories=2, seed=0, progress=False)
    by_key = {c.key: [r for r in result.records if r["condition_key"] == c.key] for c in conditions}
    # Same initial states only when the condition index is the same, so compare against a rerun:
    # the same condition without its override gives other metrics.
    plain = run_evaluation(
        task, [Controller(EXPERT)], [conditions[0], Condition(3, 4.0, inst, "b")], 2, 0, progress=False
    )
    weak = [r["flocking_error"] for r in by_key[conditions[1].key]]
    strong = [r["flocking_error"] for r in plain.records if r["sweep"] == "b"]
    assert not np.allclose(weak, strong)
    assert [r["flocking_error"] for r in by_key[conditions[0].key]] == [
        r["flocking_error"] for r in plain.records if r["sweep"] == "a"
    ]
    assert task.config.max_acceleration == 5.0  # the task itself is unchanged


def test_relative_metrics_pair_each_record_with_the_experts_same_trajectory() -> None:
    from swarm_runtime.model.weights import random_weights

    task = _Relative(task_config_default())
    weights = random_weights(task.default_architecture(), seed=0)
    conditions = [Condition(3, 4.0, FilterForm.INSTANTANEOUS)]
    controllers = [Controller(EXPERT), Controller("m", weights)]
    result = run_evaluation(task, controllers, conditions, trajectories=3, seed=0, progress=False)
    expert = {r["trajectory"]: r for r in result.records if r["controller"] == EXPERT}
    for r in result.records:
        assert r["excess"] == r["flocking_error"] - expert[r["trajectory"]]["flocking_error"]
    assert all(r["excess"] == 0.0 for r in expert.values())
    alone = run_evaluation(task, controllers[1:], conditions, trajectories=3, seed=0, progress=False)
    assert all("excess" not in r for r in alone.records)


def task_config_default() -> Any:
    return FlockingTask.config_type.model_validate({})


def test_conditions_in_worker_processes_give_the_same_records() -> None:
    from swarm_runtime.model.weights import random_weights

    task = get_task("flocking").with_overrides({"duration": 0.2})
    weights = random_weights(task.default_architecture(), seed=1)
    controllers = [Controller(EXPERT), Controller("m", weights)]
    inst = FilterForm.INSTANTANEOUS
    conditions = [Condition(3, 4.0, inst, "a"), Condition(5, 2.0, inst, "b"), Condition(4, 4.0, inst, "c")]
    one = run_evaluation(task, controllers, conditions, trajectories=2, seed=5, progress=False)
    two = run_evaluation(task, controllers, conditions, trajectories=2, seed=5, progress=False, workers=2)
    assert one.records == two.records
    assert set(one.examples) == set(two.examples) == {EXPERT, "m"}


def test_the_experts_chunks_give_the_records_of_one_batched_rollout() -> None:
    from swarm_runtime.evaluation import evaluate as sweep

    task = get_task("flocking").with_overrides({"duration": 0.3})
    trajectories = sweep.EXPERT_CHUNK + 2  # one full chunk and a short one
    cond = Condition(4, 3.0, FilterForm.INSTANTANEOUS)
    result = run_evaluation(task, [Controller(EXPERT)], [cond], trajectories, seed=3, progress=False)
    initial = task.draw_initial_states(4, trajectories, [3, 0])
    whole = task.metrics(task.rollout(initial, task.expert_policy(), record_expert=False, radius=3.0))
    assert [r["trajectory"] for r in result.records] == list(range(trajectories))
    for record, expected in zip(result.records, whole, strict=True):
        assert {k: record[k] for k in expected} == expected


def test_a_rerun_reuses_finished_parts_and_recomputes_only_what_is_missing_or_changed(
    tmp_path: Any, monkeypatch: Any
) -> None:
    from swarm_runtime.evaluation import evaluate as sweep
    from swarm_runtime.model.weights import random_weights

    task = get_task("flocking").with_overrides({"duration": 0.2})
    controllers = [Controller(EXPERT), Controller("m", random_weights(task.default_architecture(), seed=2))]
    conditions = [
        Condition(3, 4.0, FilterForm.INSTANTANEOUS, "a"),
        Condition(4, 2.0, FilterForm.DELAYED, "b"),
    ]
    parts = tmp_path / "parts"
    first = run_evaluation(task, controllers, conditions, 7, seed=1, progress=False, parts=parts)
    jobs = sorted(parts.glob("*.json"))
    assert len(jobs) == 2 * (2 + 1)  # per condition: two expert chunks and one model job
    assert len(list(parts.glob("states-*.npz"))) == 2

    calls: list[Any] = []
    real = sweep.run_part

    def counted(*args: Any) -> Any:
        calls.append(args[2])
        return real(*args)

    monkeypatch.setattr(sweep, "run_part", counted)
    again = run_evaluation(task, controllers, conditions, 7, seed=1, progress=False, parts=parts)
    assert calls == []
    assert again.records == first.records
    assert set(again.examples) == {EXPERT, "m"}
    np.testing.assert_array_equal(again.examples["m"].actions, first.examples["m"].actions)

    jobs[0].unlink()
    assert (
        run_evaluation(task, controllers, conditions, 7, seed=1, progress=False, parts=parts).records
        == first.records
    )
    assert len(calls) == 1
    calls.clear()
    # Another seed draws other initial states: nothing of the first sweep applies.
    run_evaluation(task, controllers, conditions, 7, seed=2, progress=False, parts=parts)
    assert len(calls) == 6
    calls.clear()
    # A change to the model's code recomputes the models' parts only; one to the task's, everything.
    monkeypatch.setattr(sweep, "MODEL_CODE", sweep.MODEL_CODE[1:])
    run_evaluation(task, controllers, conditions, 7, seed=1, progress=False, parts=parts)
    assert sorted(call.controller for call in calls) == [1, 1]
    calls.clear()
    monkeypatch.setattr(sweep, "TASK_CODE", ())
    run_evaluation(task, controllers, conditions, 7, seed=1, progress=False, parts=parts)
    assert len(calls) == 6


def test_a_condition_drawn_with_its_place_among_others_has_the_same_starts_alone(tmp_path: Any) -> None:
    # swarm eval --set-only keeps a set's conditions with the draw indices they have in the whole
    # command; without them, the second condition alone would be drawn as the first
    task = get_task("flocking")
    inst = FilterForm.INSTANTANEOUS
    both = [Condition(3, 4.0, inst, "a"), Condition(3, 4.0, inst, "b")]
    whole = run_evaluation(task, [Controller(EXPERT)], both, 2, 0, progress=False)
    alone = run_evaluation(task, [Controller(EXPERT)], both[1:], 2, 0, progress=False, draws=[1])
    moved = run_evaluation(task, [Controller(EXPERT)], both[1:], 2, 0, progress=False)

    def errors(result: Any) -> list[float]:
        return [r["flocking_error"] for r in result.records if r["sweep"] == "b"]

    assert errors(alone) == errors(whole) != errors(moved)
    # the parts it keeps are those of its draw: a resume with the other draw recomputes them
    parts = tmp_path / "parts"
    first = run_evaluation(task, [Controller(EXPERT)], both[1:], 2, 0, progress=False, parts=parts, draws=[1])
    assert errors(first) == errors(whole)
    again = run_evaluation(task, [Controller(EXPERT)], both[1:], 2, 0, progress=False, parts=parts)
    assert errors(again) == errors(moved)
    with pytest.raises(ValueError, match="one distinct index per condition"):
        run_evaluation(task, [Controller(EXPERT)], both, 2, 0, progress=False, draws=[1, 1])
