"""Run controllers (the expert and GGNN models) over a set of conditions and summarize.

A *condition* fixes the team size N, the communication range R and the filter
form (instantaneous or unit-delayed communication). Every controller sees the
same initial states in a condition (seeded by the sweep seed and the condition),
so differences between controllers are paired.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from swarm_runtime.model.config import FilterForm
from swarm_runtime.model.support import SupportKind
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.stability.certificate import certify
from swarm_runtime.tasks.base import Rollout, Task
from swarm_runtime.train.dagger import torch_policy_fn

EXPERT = "expert"


@dataclass(frozen=True)
class Condition:
    """One evaluation setting."""

    agents: int
    communication_range: float
    form: FilterForm
    sweep: str = "custom"
    """Name of the set this condition belongs to (one box-plot figure per sweep)."""

    @property
    def label(self) -> str:
        delay = ", delayed" if self.form is FilterForm.DELAYED else ""
        return f"N={self.agents}, R={self.communication_range:g} m{delay}"


def paper_conditions() -> list[Condition]:
    """The paper's three flocking sets (Fig. 3): N sweep, R sweep, N sweep with delay."""
    inst, delayed = FilterForm.INSTANTANEOUS, FilterForm.DELAYED
    return (
        [Condition(n, 4.0, inst, "team size") for n in (4, 10, 25, 50)]
        + [Condition(25, r, inst, "communication range") for r in (2.0, 4.0, 8.0, 10.0)]
        + [Condition(n, 4.0, delayed, "team size, delayed") for n in (4, 10, 25, 50)]
    )


@dataclass(frozen=True)
class Controller:
    """The expert (``weights`` None) or a GGNN model evaluated on ``support``."""

    name: str
    weights: ModelWeights | None = None
    support: SupportKind | None = None


@dataclass
class SweepResult:
    """Per-trajectory records and one example rollout per controller."""

    records: list[dict[str, Any]] = field(default_factory=list)
    examples: dict[str, Rollout[Any]] = field(default_factory=dict)
    conditions: list[Condition] = field(default_factory=list)
    controllers: list[str] = field(default_factory=list)
    certificates: dict[str, dict[str, Any]] = field(default_factory=dict)


def run_sweep(
    task: Task[Any, Any],
    controllers: Sequence[Controller],
    conditions: Sequence[Condition],
    trajectories: int,
    seed: int,
    progress: bool = True,
) -> SweepResult:
    """Roll out every controller in every condition on the same initial states."""
    result = SweepResult(conditions=list(conditions), controllers=[c.name for c in controllers])
    # A degree-dependent support is certified for the largest degree the sweep can produce.
    largest_degree = max(cond.agents for cond in conditions) - 1
    for c in controllers:
        if c.weights is not None:
            kind = c.support or c.weights.config.support
            degree = c.weights.config.certificate_max_degree if c.support is None else None
            if kind.needs_max_degree and degree is None:
                degree = largest_degree
            result.certificates[c.name] = certify(c.weights, support=kind, max_degree=degree).summary()
    policies = {
        c.name: GGNNPolicy.from_weights(c.weights, dtype=torch.float32)
        for c in controllers
        if c.weights is not None
    }
    jobs = [(cond, ctrl) for cond in conditions for ctrl in controllers]
    bar = tqdm(jobs, desc="evaluating", unit="run", disable=not progress)
    for cond, ctrl in bar:
        bar.set_postfix_str(f"{ctrl.name} @ {cond.label}")
        cond_index = conditions.index(cond)
        rng = np.random.default_rng([seed, cond_index])
        initial = task.sample_initial_states(cond.agents, trajectories, rng)
        if ctrl.weights is None:
            policy = task.expert_policy()
        else:
            support = ctrl.support or ctrl.weights.config.support
            policy = torch_policy_fn(policies[ctrl.name], support, cond.form, trajectories, cond.agents)
        rollout = task.rollout(initial, policy, record_expert=False, radius=cond.communication_range)
        if cond_index == 0:
            result.examples[ctrl.name] = rollout
        for traj, metrics in enumerate(task.metrics(rollout)):
            result.records.append(
                {
                    "controller": ctrl.name,
                    "sweep": cond.sweep,
                    "condition": cond.label,
                    "agents": cond.agents,
                    "range": cond.communication_range,
                    "delayed": cond.form is FilterForm.DELAYED,
                    "trajectory": traj,
                    **metrics,
                }
            )
    return result


def _quartiles(values: Sequence[float]) -> dict[str, float]:
    arr = np.asarray(values, dtype=float)
    q1, med, q3 = np.percentile(arr, [25, 50, 75])
    return {
        "median": float(med),
        "q1": float(q1),
        "q3": float(q3),
        "min": float(arr.min()),
        "max": float(arr.max()),
    }


def summarize(result: SweepResult, metrics: Sequence[str], failure_key: str = "failure") -> dict[str, Any]:
    """Per controller and condition: median/quartiles of ``metrics`` and the failure rate."""
    out: dict[str, Any] = {}
    for ctrl in result.controllers:
        per_condition: dict[str, Any] = {}
        for cond in result.conditions:
            rows = [r for r in result.records if r["controller"] == ctrl and r["condition"] == cond.label]
            if not rows:
                continue
            entry: dict[str, Any] = {name: _quartiles([r[name] for r in rows]) for name in metrics}
            entry["failure_rate"] = float(np.mean([bool(r[failure_key]) for r in rows]))
            # every other boolean metric is a failure kind: report its rate too
            kinds = [
                k for k, v in rows[0].items() if isinstance(v, bool) and k not in (failure_key, "delayed")
            ]
            entry["failure_kinds"] = {k: float(np.mean([bool(r[k]) for r in rows])) for k in kinds}
            entry["trajectories"] = len(rows)
            per_condition[cond.label] = entry
        out[ctrl] = per_condition
    return out


def write_outputs(
    result: SweepResult, summary: dict[str, Any], out: Path, metrics: Sequence[str], extra: dict[str, Any]
) -> dict[str, Path]:
    """results.csv, summary.json, box plots per sweep and a trajectory picture; returns the paths."""
    from swarm_runtime.plots import plot_box_sweep, plot_trajectories

    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    csv_path = out / "results.csv"
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(result.records[0]))
        writer.writeheader()
        writer.writerows(result.records)
    paths["csv"] = csv_path
    json_path = out / "summary.json"
    document = {
        **extra,
        "conditions": [
            {
                "label": c.label,
                "sweep": c.sweep,
                "agents": c.agents,
                "range": c.communication_range,
                "delayed": c.form is FilterForm.DELAYED,
            }
            for c in result.conditions
        ],
        "certificates": result.certificates,
        "results": summary,
    }
    json_path.write_text(json.dumps(document, indent=2))
    paths["json"] = json_path
    sweeps = list(dict.fromkeys(c.sweep for c in result.conditions))
    for sweep in sweeps:
        labels = [c.label for c in result.conditions if c.sweep == sweep]
        slug = sweep.replace(",", "").replace(" ", "_")
        path = out / f"boxplot_{slug}.png"
        plot_box_sweep(result.records, result.controllers, labels, metrics, path, title=sweep)
        paths[f"boxplot_{slug}"] = path
    traj_path = out / "trajectories.png"
    plot_trajectories(result.examples, traj_path, title=result.conditions[0].label)
    paths["trajectories"] = traj_path
    return paths
