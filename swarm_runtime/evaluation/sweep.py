"""Run controllers (the expert and GGNN models, several seeds each) over a set of conditions.

A *condition* (:class:`~swarm_runtime.tasks.base.Condition`) fixes the team size N, the
communication range R and the filter form (instantaneous or unit-delayed communication).
Every controller and every seed of it sees the same initial states in a condition (seeded by
the sweep seed and the condition's position), so differences between controllers are paired
over initial states. Statistics and the report are in :mod:`swarm_runtime.evaluation.study`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import SupportKind
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.stability.certificate import certify
from swarm_runtime.tasks.base import Condition, Rollout, Task
from swarm_runtime.train.dagger import torch_policy_fn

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
class SweepResult:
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


def run_sweep(
    task: Task[Any, Any],
    controllers: Sequence[Controller],
    conditions: Sequence[Condition],
    trajectories: int,
    seed: int,
    progress: bool = True,
    workers: int = 1,
) -> SweepResult:
    """Roll out every controller (every seed) in every condition on the same initial states;
    with ``workers`` > 1, conditions run in that many processes (same results, any order)."""
    keys = [c.key for c in conditions]
    if len(set(keys)) != len(keys):
        raise ValueError(f"conditions repeat: {sorted(k for k in keys if keys.count(k) > 1)}")
    names = list(dict.fromkeys(c.name for c in controllers))
    result = SweepResult(conditions=list(conditions), controllers=names)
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
        result.seeds.setdefault(c.name, []).append(c.source)
    jobs = list(enumerate(conditions))
    bar = tqdm(total=len(jobs) * len(controllers), desc="evaluating", unit="run", disable=not progress)
    if workers <= 1 or len(jobs) == 1:
        for cond_index, cond in jobs:
            records, examples = _evaluate_condition(
                task, controllers, cond_index, cond, trajectories, seed, bar=bar
            )
            result.records += records
            result.examples.update(examples)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # Conditions are independent (each seeds its own draw): one per process, merged in order.
        done: dict[int, list[dict[str, Any]]] = {}
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_worker_start, initargs=(os.getpid(),)
        ) as pool:
            # Largest teams first: the longest jobs start while the short ones fill the gaps.
            ordered = sorted(jobs, key=lambda job: -job[1].agents)
            futures = {
                pool.submit(_evaluate_condition, task, controllers, i, cond, trajectories, seed): i
                for i, cond in ordered
            }
            for future in as_completed(futures):
                records, examples = future.result()
                done[futures[future]] = records
                result.examples.update(examples)
                bar.update(len(controllers))
                bar.set_postfix_str(f"done: {conditions[futures[future]].label}")
        for i, _ in jobs:
            result.records += done[i]
    bar.close()
    _add_relative_metrics(task, result)
    return result


def _worker_start(parent: int) -> None:
    """A worker process shares the cores (one torch thread) and ends when the evaluation's
    process dies, even by SIGKILL (a pool's workers would otherwise wait on it forever)."""
    from swarm_runtime.lifeline import watch_pid

    torch.set_num_threads(1)
    watch_pid(parent)


def _evaluate_condition(
    task: Task[Any, Any],
    controllers: Sequence[Controller],
    cond_index: int,
    cond: Condition,
    trajectories: int,
    seed: int,
    bar: Any = None,
) -> tuple[list[dict[str, Any]], dict[str, Rollout[Any]]]:
    """Every controller in one condition from one draw of initial states (seeded by the sweep's
    seed and the condition's index, so a condition's draw does not depend on the others)."""
    here = task.with_overrides(dict(cond.overrides))
    rng = np.random.default_rng([seed, cond_index])
    initial = here.sample_initial_states(cond.agents, trajectories, rng)
    records: list[dict[str, Any]] = []
    examples: dict[str, Rollout[Any]] = {}
    policies: dict[str, GGNNPolicy] = {}
    for ctrl in controllers:
        if bar is not None:
            bar.set_postfix_str(f"{ctrl.run_name} @ {cond.label}")
        if ctrl.weights is None:
            policy = here.expert_policy()
        else:
            support = ctrl.support or ctrl.weights.config.support
            model = policies.setdefault(
                ctrl.run_name, GGNNPolicy.from_weights(ctrl.weights, dtype=torch.float32)
            )
            policy = torch_policy_fn(model, support, cond.form, trajectories, cond.agents)
        rollout = here.rollout(
            initial,
            policy,
            record_expert=False,
            radius=cond.communication_range,
        )
        if cond_index == 0 and ctrl.seed == 0:
            examples[ctrl.name] = rollout
        for traj, metrics in enumerate(here.metrics(rollout)):
            records.append(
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
                    **metrics,
                }
            )
        if bar is not None:
            bar.update(1)
    return records, examples


def _add_relative_metrics(task: Task[Any, Any], result: SweepResult) -> None:
    """Each record gains the task's metrics against the expert's run from the same initial state
    (the expert's own record too); nothing when the expert was not evaluated."""
    expert = {(r["condition_key"], r["trajectory"]): r for r in result.records if r["controller"] == EXPERT}
    if not expert:
        return
    for record in result.records:
        reference = expert.get((record["condition_key"], record["trajectory"]))
        if reference is not None:
            record.update(task.relative_to_expert(record, reference))
