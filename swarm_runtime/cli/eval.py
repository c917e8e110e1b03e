"""``swarm eval``: models beside the expert over a task's conditions, with the paper's claims judged."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.cli.common import (
    CliError,
    model_files,
    set_torch_threads,
    task_model,
    task_settings,
    validation_line,
)
from swarm_runtime.cli.coordination import add_coordinator_arguments, check_collector, open_coordinator
from swarm_runtime.cli.parsing import task_names


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    ev = sub.add_parser(
        "eval",
        help="evaluate models beside the expert over a sweep",
        description=(
            "Roll out the expert and every --model over the product of --agents × --range (or the "
            "paper's sets with --suite paper); write results.csv, summary.json, box plots, a "
            "trajectory picture and report.md to --out."
        ),
    )
    ev.add_argument("task", choices=task_names(), help="task")
    ev.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="[NAME=]FILE",
        help="model to evaluate (repeatable); NAME defaults to the file's stem; files given the same "
        "NAME (or a quoted glob) are seeds of one model, pooled and compared as one",
    )
    ev.add_argument("--agents", action="append", type=int, metavar="N", help="team size (repeatable)")
    ev.add_argument(
        "--range", action="append", type=float, metavar="R", help="communication range in m (repeatable)"
    )
    ev.add_argument(
        "--delayed", action="store_true", help="unit-delayed communication (default instantaneous)"
    )
    ev.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change a task config field in the --agents × --range conditions (repeatable), e.g. "
        "--set time_step=0.05; the task's config lists the fields",
    )
    ev.add_argument(
        "--metric",
        action="append",
        default=[],
        metavar="NAME",
        help="also summarise and compare this per-trajectory metric (a column of results.csv) beside "
        "the task's headline ones (repeatable), e.g. --metric min_distance",
    )
    ev.add_argument("--trajectories", type=int, default=40, help="trajectories per condition")
    ev.add_argument("--seed", type=int, default=0, help="seed of the initial states")
    ev.add_argument(
        "--support", default=None, help="evaluate the models on this support instead of their own"
    )
    ev.add_argument(
        "--suite",
        action="append",
        default=[],
        metavar="NAME",
        help="add one of the paper's sets the task declares (an unknown NAME lists them)",
    )
    ev.add_argument(
        "--workers",
        type=int,
        default=1,
        help="conditions evaluated at a time, one process each (the same results as one); with "
        "--collector zenoh, local compute workers (0: remote only)",
    )
    add_coordinator_arguments(ev, "evaluation parts", zenoh_config=True)
    ev.add_argument(
        "--set-only",
        dest="sets",
        action="append",
        default=[],
        metavar="SET",
        help="of the --suite conditions, keep only this set (repeatable; an unknown SET lists them)",
    )
    ev.add_argument(
        "--animate", action="store_true", help="also write trajectories.gif, the first condition's runs"
    )
    ev.add_argument("--no-measure", action="store_true", help="skip measuring contraction and memory")
    ev.add_argument(
        "--measure-trajectories", type=int, default=10, help="expert trajectories for the measurements"
    )
    ev.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of the contraction and memory measurements (default: torch's, every core); "
        "rollouts use one thread per process, so the results never depend on --threads or --workers",
    )
    ev.add_argument(
        "--out",
        required=True,
        type=Path,
        help="output folder; its parts/ keeps each finished job, so rerunning the same command "
        "resumes an interrupted evaluation (delete parts/ to recompute)",
    )
    ev.add_argument("--json", action="store_true", help="also print the summary JSON to stdout")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate, write the study, print its summary."""
    from swarm_runtime.model.config import FilterForm
    from swarm_runtime.model.support import SupportKind
    from swarm_runtime.tasks import get_task
    from swarm_runtime.tasks.base import Condition

    set_torch_threads(args.threads)
    task = get_task(args.task)
    support = None
    if args.support is not None:
        try:
            support = SupportKind(args.support)
        except ValueError:
            known = ", ".join(k.value for k in SupportKind)
            raise CliError(f"unknown support {args.support!r} (known: {known})") from None
    suites = task.evaluation_suites()
    for suite in args.suite:
        if suite not in suites:
            raise CliError(f"unknown suite {suite!r} for {args.task} (known: {', '.join(suites) or 'none'})")
    agents = args.agents or ([] if args.suite else [10])
    ranges = args.range or ([] if args.suite else [task.communication_range])
    for n in agents:
        if n < 2:
            raise CliError(f"--agents must be at least 2, got {n}")
    for r in ranges:
        if not r > 0:
            raise CliError(f"--range must be positive, got {r:g}")
    if args.trajectories < 1:
        raise CliError(f"--trajectories must be at least 1, got {args.trajectories}")
    coordinated = check_collector(args, ("zenoh_config",))
    if args.workers < (0 if coordinated else 1):
        raise CliError(f"--workers must be at least {0 if coordinated else 1}, got {args.workers}")
    if not args.no_measure and args.measure_trajectories < 3:
        raise CliError(f"--measure-trajectories must be at least 3, got {args.measure_trajectories}")
    from swarm_runtime.evaluation.evaluate import EXPERT, Controller, run_evaluation

    controllers = [Controller(EXPERT)]
    seen: dict[str, int] = {}
    for option in args.model:
        name, paths = model_files(option)
        if name == EXPERT:
            raise CliError(f"{EXPERT!r} is the expert's name; give the model another NAME=")
        for path in paths:
            weights = task_model(task, path)
            seed = seen.get(name, 0)
            seen[name] = seed + 1
            controllers.append(Controller(name, weights, support, seed=seed, source=str(path)))
    form = FilterForm.DELAYED if args.delayed else FilterForm.INSTANTANEOUS
    overrides = task_settings(args.set)
    try:
        task.with_overrides(overrides)
    except ValueError as exc:
        raise CliError(f"--set: {validation_line(exc)}") from None
    tag = ", ".join(f"{k}={v}" for k, v in overrides.items())
    conditions = [c for suite in args.suite for c in suites[suite]]
    if args.sets:
        set_names = list(dict.fromkeys(c.sweep for c in conditions))
        unknown = [wanted for wanted in args.sets if wanted not in set_names]
        if unknown:
            raise CliError(
                f"unknown set {unknown[0]!r} in the chosen suites (known: {', '.join(set_names) or 'none'})"
            )
        conditions = [c for c in conditions if c.sweep in args.sets]
    conditions += [
        Condition(n, r, form, overrides=tuple(overrides.items()), tag=tag) for n in agents for r in ranges
    ]
    try:
        with contextlib.ExitStack() as stack:
            result = run_evaluation(
                task,
                controllers,
                conditions,
                args.trajectories,
                args.seed,
                progress=not args.quiet,
                workers=args.workers,
                parts=Path(args.out) / "parts",
                runner=open_coordinator(args, Path(args.out), args.workers, 1, "eval", stack, compute=True)
                if coordinated
                else None,
            )
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    metrics = _report_metrics(task.headline_metrics, args.metric, result.records)
    dynamics: dict[str, list[dict[str, object]]] = {}
    if not args.no_measure:
        from swarm_runtime.evaluation.dynamics import measure_dynamics
        from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset

        data = generate_expert_dataset(
            task,
            DatasetConfig(
                **{
                    **task.dataset_defaults,
                    "trajectories": args.measure_trajectories,
                    "split": (0.0, 0.0, 1.0),
                    "seed": args.seed + 1,
                }
            ),
        )
        for ctrl in controllers:
            if ctrl.weights is not None:
                dynamics.setdefault(ctrl.name, []).append(measure_dynamics(ctrl.weights, task, data.groups))
    from swarm_runtime.evaluation.study import write_study

    out = Path(args.out)
    command = (
        "swarm " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("swarm") else "swarm eval"
    )
    document = write_study(
        result,
        metrics,
        task.paper_claims(),
        out,
        title=f"{args.task} evaluation",
        command=command,
        dynamics=dynamics,
        extra={"task": args.task, "seed": args.seed, "trajectories": args.trajectories},
        scene=task.scene,
        animate=args.animate,
    )
    if args.json:
        print(json.dumps(document))
        return exit_codes.OK
    metric = next(iter(task.headline_metrics))
    files = sum(1 for c in controllers if c.weights is not None)
    print(
        f"evaluated {len(result.controllers)} controllers ({files} model files and the expert) × "
        f"{len(conditions)} conditions × {args.trajectories} trajectories"
    )
    for name in result.controllers:
        for entry in document["results"][name].values():
            f = entry["failure"]
            print(
                f"  {name:>16} | {entry['sweep'] + ': ' + entry['label']:<40} | {metric} median "
                f"{entry[metric]['median']:.3f} | failures {f['rate']:.0%} "
                f"[{f['ci95'][0]:.0%}, {f['ci95'][1]:.0%}]"
            )
    # Claims whose conditions were not run (a custom --agents/--range set) stay in the report's
    # table only: printed, they were lines of "not evaluated" that said nothing.
    judged = [c for c in document["claims"] if c["verdict"] != "not evaluated"]
    for claim in judged:
        print(f"  claim: {claim['claim']} → {claim['verdict']}")
    if len(judged) < len(document["claims"]):
        print(f"  ({len(document['claims']) - len(judged)} paper claims not evaluated here: see the report)")
    print(f"report: {out / 'report.md'}")
    return exit_codes.OK


def _report_metrics(
    headline: dict[str, str], extra: list[str], records: list[dict[str, Any]]
) -> dict[str, str]:
    """The task's headline metrics plus each ``--metric`` NAME, which must be a numeric
    per-trajectory column of the results (checked once the runs exist: their parts are kept)."""
    metrics = dict(headline)
    numeric = [
        k
        for k, v in (records[0].items() if records else ())
        if isinstance(v, int | float) and not isinstance(v, bool) and k not in _RECORD_KEYS
    ]
    for name in extra:
        if name not in numeric:
            raise CliError(
                f"--metric {name!r} is not a numeric metric of these runs (known: {', '.join(numeric)}); "
                "the finished runs are kept, so the same command with a known NAME only writes the report"
            )
        metrics.setdefault(name, name.replace("_", " "))
    return metrics


_RECORD_KEYS = frozenset({"seed", "trajectory", "agents", "range"})
"""Columns of a result record that say which run it is, not how it went."""
