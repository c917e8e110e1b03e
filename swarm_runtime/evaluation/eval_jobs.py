"""An evaluation's parts as jobs for compute workers (``swarm eval --collector zenoh``).

A part of an evaluation is one controller's trajectories ``first`` … ``stop`` − 1 of one
condition (:mod:`swarm_runtime.evaluation.evaluate`). As a job it travels as a JSON description
(task and config, condition, controller, trajectories) with its initial states, and a compute
worker (``swarm worker --compute``: no sim, no agents) runs the very function a local evaluation
runs on it, with one torch thread, so its metrics are bit for bit the local ones. The trainer's
coordinator hands the jobs out (:class:`~swarm_runtime.train.coordinator.RoundRunner`): one round
per model file and one for the expert, the model's weights served once and hash-checked; a lost
worker's job is queued again, and a result counts only from the worker that attempt was handed
to, under that worker's key. A result is screened before it counts: one metrics record per
trajectory, each a mapping of names to numbers, booleans or null, and an example rollout only
where one was asked for, with its shapes. This module imports no Zenoh.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from swarm_runtime.evaluation.evaluate import (
    Controller,
    EvalPart,
    first_trajectory_wanted,
    run_part,
)
from swarm_runtime.evaluation.stats import records_problem
from swarm_runtime.files import npz_bytes, read_npz
from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import SupportKind
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.tasks import task_with_overrides
from swarm_runtime.tasks.base import Condition, Rollout, Task
from swarm_runtime.train.coordinator import PreparedJob, RoundRunner, read_result

EVAL_PART = "eval_part"
"""The ``kind`` of a compute job's description that is an evaluation's part."""


def part_description(
    task: Task[Any, Any], ctrl: Controller, part: EvalPart, cond: Condition
) -> dict[str, Any]:
    """What a compute worker needs to run ``part`` (JSON; the weights and states travel apart)."""
    return {
        "kind": EVAL_PART,
        "weights": ctrl.weights is not None,
        "task": task.name,
        "task_config": task.config.model_dump(mode="json"),
        "condition": {
            "agents": cond.agents,
            "communication_range": cond.communication_range,
            "form": cond.form.value,
            "sweep": cond.sweep,
            "overrides": [list(pair) for pair in cond.overrides],
            "tag": cond.tag,
        },
        "controller": {
            "name": ctrl.name,
            "support": None if ctrl.support is None else ctrl.support.value,
            "seed": ctrl.seed,
        },
        "part": {
            "condition": part.condition,
            "controller": part.controller,
            "first": part.first,
            "stop": part.stop,
        },
    }


def run_described_part(
    description: dict[str, Any], weights: ModelWeights | None, initial: bytes
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run a described part (what a compute worker does): the example rollout's arrays, if this
    part holds the picture's, and ``{"metrics": [one record per trajectory]}``. ValueError or
    KeyError when the description is not one."""
    if description.get("kind") != EVAL_PART:
        raise ValueError(f"not an evaluation part: kind {description.get('kind')!r}")
    task = task_with_overrides(description["task"], description["task_config"])
    c = description["condition"]
    cond = Condition(
        agents=int(c["agents"]),
        communication_range=float(c["communication_range"]),
        form=FilterForm(c["form"]),
        sweep=str(c["sweep"]),
        overrides=tuple((str(k), v) for k, v in c["overrides"]),
        tag=str(c["tag"]),
    )
    k = description["controller"]
    model = bool(description["weights"])  # False: the expert's part
    if model and weights is None:
        raise ValueError("a model's part without its weights")
    ctrl = Controller(
        name=str(k["name"]),
        weights=weights if model else None,
        support=None if k["support"] is None else SupportKind(k["support"]),
        seed=int(k["seed"]),
    )
    p = description["part"]
    part = EvalPart(int(p["condition"]), int(p["controller"]), int(p["first"]), int(p["stop"]))
    states = task.state_type.from_arrays(read_npz(initial))
    if states.batch != part.stop - part.first or states.num_agents != cond.agents:
        raise ValueError("its initial states are not the part's trajectories")
    found, example = run_part(task, ctrl, part, cond, states)
    arrays = {} if example is None else example.to_arrays()
    return arrays, {"metrics": found}


def metrics_problem(meta: dict[str, Any], trajectories: int) -> str | None:
    """Why a result's metrics cannot be the part's (None: they can)."""
    return records_problem(meta.get("metrics"), trajectories, "metrics records")


def example_problem(arrays: dict[str, np.ndarray], wanted: bool, agents: int) -> str | None:
    """Why a result's example rollout is not the one asked for (None: it is)."""
    if not wanted:
        return "it holds arrays no one asked for" if arrays else None
    rollout = ("observations", "actions", "adjacency")
    for name in rollout:
        if name not in arrays:
            return f"its example rollout has no {name}"
    for name in arrays:
        if name not in rollout and not name.startswith("state."):
            return f"its example rollout holds an array {name!r} that no rollout has"
    adjacency = arrays["adjacency"]
    if adjacency.ndim != 4 or adjacency.shape[0] != 1 or adjacency.shape[2:] != (agents, agents):
        return f"its example's adjacency has shape {adjacency.shape}"
    for name, array in arrays.items():
        if array.dtype.kind not in "fiub" or (array.dtype.kind == "f" and not np.isfinite(array).all()):
            return f"its example's {name} holds values that are not finite numbers"
    return None


def coordinated_parts(
    task: Task[Any, Any],
    controllers: Sequence[Controller],
    conditions: Sequence[Condition],
    todo: Sequence[EvalPart],
    states: Callable[[EvalPart], Any],
    finish: Callable[[EvalPart, list[dict[str, Any]], Rollout[Any] | None], None],
    runner: RoundRunner,
) -> None:
    """Every part of ``todo`` on the coordinator's compute workers: a round per model file (the
    expert's first), ``states(part)`` its initial states, ``finish`` each as it comes back."""
    rounds: dict[str, list[EvalPart]] = {}
    blobs: dict[str, bytes] = {}
    for part in todo:
        ctrl = controllers[part.controller]
        key = "expert" if ctrl.weights is None else ctrl.weights.fingerprint()
        rounds.setdefault(key, []).append(part)
        if ctrl.weights is not None and key not in blobs:
            blobs[key] = ctrl.weights.to_bytes()
    owners: dict[str, tuple[EvalPart, bool]] = {}

    def check(job_id: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str | None:
        owner = owners.get(job_id)
        if owner is None:
            return "not a part of this evaluation"
        part, wanted = owner
        return metrics_problem(meta, part.stop - part.first) or example_problem(
            arrays, wanted, conditions[part.condition].agents
        )

    def keep(job_id: str, data: bytes) -> None:
        part, wanted = owners[job_id]
        arrays, meta = read_result(data)
        finish(part, list(meta["metrics"]), Rollout.from_arrays(task.state_type, arrays) if wanted else None)

    ordered = sorted(rounds, key=lambda key: key != "expert")
    for version, key in enumerate(ordered, start=1):
        jobs = []
        for part in rounds[key]:
            ctrl, cond = controllers[part.controller], conditions[part.condition]
            job_id = f"c{part.condition}-m{part.controller}-t{part.first}"
            owners[job_id] = (part, first_trajectory_wanted(part, ctrl.seed))
            description = part_description(task, ctrl, part, cond)
            initial = npz_bytes(states(part).arrays())
            jobs.append(PreparedJob(job_id, cond.agents, description, initial, kind="compute"))
        label = (
            "evaluating: expert"
            if key == "expert"
            else f"evaluating: {controllers[rounds[key][0].controller].run_name}"
        )
        runner.run_round(jobs, blobs.get(key, b""), version, keep, label, check)
