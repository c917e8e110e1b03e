"""``swarm eval``: models beside the expert over a task's conditions, with the paper's claims judged."""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import shlex
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.cli.common import (
    CliError,
    default_of,
    model_files,
    set_torch_threads,
    task_model,
    task_settings,
    validation_line,
)
from swarm_runtime.cli.coordination import add_coordinator_arguments, check_collector, open_coordinator
from swarm_runtime.cli.parsing import task_names
from swarm_runtime.cli.render import evaluation_lines
from swarm_runtime.evaluation.spec import EvaluationSpec


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    spec = functools.partial(default_of, EvaluationSpec)  # a flag's default is the spec field's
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
    ev.add_argument(
        "--trajectories", type=int, default=spec("trajectories"), help="trajectories per condition"
    )
    ev.add_argument("--seed", type=int, default=spec("seed"), help="seed of the initial states")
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
        default=spec("workers"),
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
        help="of the --suite conditions, keep only this set (repeatable; an unknown SET lists them); "
        "its conditions have the initial states they have in the whole suite",
    )
    ev.add_argument(
        "--animate", action="store_true", help="also write trajectories.gif, the first condition's runs"
    )
    ev.add_argument("--no-measure", action="store_true", help="skip measuring contraction and memory")
    ev.add_argument(
        "--measure-trajectories",
        type=int,
        default=spec("measure_trajectories"),
        help="expert trajectories for the measurements",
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
    coordinated = check_collector(args, ("zenoh_config",))
    try:
        spec = EvaluationSpec(
            agents=args.agents or ([] if args.suite else [10]),
            ranges=args.range or ([] if args.suite else [task.communication_range]),
            trajectories=args.trajectories,
            seed=args.seed,
            workers=args.workers,
            coordinated=coordinated,
            measure=not args.no_measure,
            measure_trajectories=args.measure_trajectories,
        )
    except ValueError as exc:
        raise CliError(validation_line(exc)) from None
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
    suite_count = len(conditions)  # the custom conditions come after the suites'
    if args.sets:
        set_names = list(dict.fromkeys(c.sweep for c in conditions))
        unknown = [wanted for wanted in args.sets if wanted not in set_names]
        if unknown:
            raise CliError(
                f"unknown set {unknown[0]!r} in the chosen suites (known: {', '.join(set_names) or 'none'})"
            )
    conditions += [
        Condition(n, r, form, overrides=tuple(overrides.items()), tag=tag)
        for n in spec.agents
        for r in spec.ranges
    ]
    # each kept condition draws its starts with its place among all of them: a set alone has the
    # initial states it has in the whole suite (the custom ones are all kept)
    draws = [i for i, c in enumerate(conditions) if i >= suite_count or not args.sets or c.sweep in args.sets]
    conditions = [conditions[i] for i in draws]
    try:
        with contextlib.ExitStack() as stack:
            result = run_evaluation(
                task,
                controllers,
                conditions,
                spec.trajectories,
                spec.seed,
                progress=not args.quiet,
                workers=spec.workers,
                parts=Path(args.out) / "parts",
                draws=draws,
                runner=open_coordinator(args, Path(args.out), spec.workers, 1, "eval", stack, compute=True)
                if coordinated
                else None,
            )
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    metrics = _report_metrics(task.headline_metrics, args.metric, result.records)
    dynamics: dict[str, list[dict[str, object]]] = {}
    if spec.measure:
        from swarm_runtime.evaluation.dynamics import measure_dynamics
        from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset

        data = generate_expert_dataset(
            task,
            DatasetConfig(
                **{
                    **task.dataset_defaults,
                    "trajectories": spec.measure_trajectories,
                    "split": (0.0, 0.0, 1.0),
                    "seed": spec.seed + 1,
                }
            ),
        )
        for ctrl in controllers:
            if ctrl.weights is not None:
                dynamics.setdefault(ctrl.name, []).append(measure_dynamics(ctrl.weights, task, data.groups))
    from swarm_runtime.evaluation.study import write_study

    out = Path(args.out)
    # How it was called, quoted as a shell reads it (a model's glob stays one word), whether from
    # the swarm script, python -m swarm_runtime.cli or main() in a test.
    command = "swarm " + shlex.join(args.argv)
    document = write_study(
        result,
        metrics,
        task.paper_claims(),
        out,
        title=f"{args.task} evaluation",
        command=command,
        dynamics=dynamics,
        extra={"task": args.task, "seed": spec.seed, "trajectories": spec.trajectories},
        scene=task.scene,
        animate=args.animate,
    )
    if args.json:
        print(json.dumps(document))
        return exit_codes.OK
    files = sum(1 for c in controllers if c.weights is not None)
    lines = evaluation_lines(document, result.controllers, next(iter(task.headline_metrics)), files)
    print("\n".join(lines))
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
