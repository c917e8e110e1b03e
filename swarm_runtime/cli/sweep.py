"""``swarm sweep``: a delay × drop × team-size grid for several controllers, paired."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.cli.common import (
    CliError,
    existing_zenoh_config,
    model_files,
    set_torch_threads,
    task_model,
    validation_line,
)
from swarm_runtime.cli.coordination import (
    add_coordinator_arguments,
    check_collector,
    open_coordinator,
)
from swarm_runtime.cli.links import add_link_arguments, impairment_from_args
from swarm_runtime.cli.parsing import parse_duration_ms, task_names


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    sweep = sub.add_parser(
        "sweep",
        help="delay × drop × team size grid for several controllers (heatmaps)",
        description=(
            "Run every --model over agents × range × latency × jitter × drop on the same initial states "
            "and link seeds (paired), with the centralized delayed model (--engine batched) or real agent "
            "processes in lockstep (--engine runtime); resumable (finished cells are kept in OUT/cells); "
            "writes results.csv, summary.json and heatmaps of the failure rate and the median error."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sweep.add_argument("task", choices=task_names(), help="task")
    sweep.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="[NAME=]FILE",
        help="controller (repeatable); files given the same NAME (or a quoted glob) are its seeds, "
        "pooled in the cells and averaged per trajectory in the paired tests",
    )
    sweep.add_argument("--agents", type=int, nargs="+", default=[10], metavar="N", help="team sizes")
    sweep.add_argument(
        "--range", type=float, nargs="+", default=None, metavar="R", help="ranges [m] (default: the task's)"
    )
    sweep.add_argument(
        "--latency",
        type=parse_duration_ms,
        nargs="+",
        default=[0.0, 10.0, 30.0, 50.0],
        metavar="D",
        help="latencies, e.g. 0ms 30ms",
    )
    sweep.add_argument(
        "--jitter", type=parse_duration_ms, nargs="+", default=[0.0], metavar="D", help="jitters (±)"
    )
    sweep.add_argument(
        "--drop", type=float, nargs="+", default=[0.0, 0.1, 0.3], metavar="P", help="drop probabilities"
    )
    _add_robot_link_axes(sweep)
    sweep.add_argument("--trajectories", type=int, default=10, help="trajectories per cell")
    sweep.add_argument(
        "--steps", type=int, default=None, help="steps per trajectory (default: the task's horizon)"
    )
    _add_engine_arguments(sweep)
    sweep.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: torch's, every core; 1 when other work shares the cores)",
    )
    sweep.add_argument("--seed", type=int, default=0, help="seed of the initial states and link decisions")
    sweep.add_argument("--out", required=True, type=Path, help="output folder (reused cells are kept there)")
    sweep.add_argument("--json", action="store_true", help="print the summary as JSON")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    add_link_arguments(sweep)
    sweep.set_defaults(handler=run)


def _add_engine_arguments(parser: argparse.ArgumentParser) -> None:
    """``--engine`` and what the runtime engine's runs use: local runs or a coordinator's workers."""
    parser.add_argument(
        "--engine", choices=["batched", "runtime"], default="batched", help="how cells are computed"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="runtime engine: runs at a time; with --collector zenoh, local workers (0: remote only): "
        "swarms for the runtime engine, compute workers for the batched one",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="runtime engine: a Zenoh JSON5 file (TLS, credentials) for every run's router, sim and agents; "
        "with --collector zenoh, for the coordinator's router, its workers and itself",
    )
    parser.add_argument(
        "--transport",
        choices=["tcp", "tls"],
        default="tcp",
        help="runtime engine: each run's router listens on TRANSPORT/127.0.0.1:<free port> (tls: TLS config)",
    )
    add_coordinator_arguments(parser, "runtime engine: trajectories")


def run(args: argparse.Namespace) -> int:
    """Run (or resume) the grid and print its cells and paired changes."""
    from pydantic import ValidationError

    from swarm_runtime.evaluation.sweep import (
        SweepError,
        SweepModel,
        SweepSpec,
        Transport,
        file_sha256,
        run_delay_sweep,
    )
    from swarm_runtime.tasks import get_task, task_class

    if not args.model:
        raise CliError("give at least one --model [NAME=]FILE")
    set_torch_threads(args.threads)
    models = []
    for option in args.model:
        name, paths = model_files(option)  # several files under one NAME are its seeds
        for path in paths:
            task_model(task_class(args.task), path)
            models.append(SweepModel(name=name, path=str(path.resolve()), sha256=file_sha256(path)))
    coordinated = check_collector(args)
    if args.workers < (0 if coordinated else 1):
        raise CliError(f"--workers must be at least {0 if coordinated else 1}, got {args.workers}")
    if args.transport != "tcp" and (coordinated or args.engine != "runtime"):
        raise CliError(
            "--transport is for --engine runtime's local runs; with --collector zenoh, give --zenoh-config"
        )
    if args.engine != "runtime" and not coordinated and args.zenoh_config is not None:
        raise CliError("--zenoh-config is for --engine runtime or --collector zenoh (batched cells run here)")
    transport = Transport(existing_zenoh_config(args.zenoh_config), args.transport)
    task = get_task(args.task)
    links = impairment_from_args(args, 0.0, 0.0, 0.0, 0)
    try:
        spec = SweepSpec(
            task=args.task,
            models=models,
            agents=args.agents,
            ranges=args.range or [task.communication_range],
            latency_ms=args.latency,
            jitter_ms=args.jitter,
            drop=args.drop,
            sensing_latency_ms=args.obs_latency,
            actuation_latency_ms=args.act_latency,
            links=links,
            max_age_steps=args.max_age_steps,
            trajectories=args.trajectories,
            steps=args.steps,
            seed=args.seed,
            engine=args.engine,
        )
    except (ValidationError, ValueError) as exc:
        raise CliError(validation_line(exc)) from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} is a file, not a folder")
    started = time.perf_counter()
    try:
        with contextlib.ExitStack() as stack:
            runner, batched = None, spec.engine == "batched"  # a batched sweep's workers compute only
            if coordinated:
                runner = open_coordinator(args, out, args.workers, max(spec.agents), "sweep", stack, batched)
            outcome = run_delay_sweep(
                spec,
                out,
                workers=args.workers,
                progress=not args.quiet and not args.json,
                transport=transport,
                runner=runner,
            )
    except SweepError as exc:
        print(f"swarm sweep: {exc}", file=sys.stderr)
        return exit_codes.FAILED
    seconds = time.perf_counter() - started
    if args.json:
        print(json.dumps({"seconds": seconds, "computed_cells": outcome.computed, **outcome.summary}))
        return exit_codes.OK
    summary = outcome.summary
    metric = next(iter(summary["headline_metrics"]))
    conditions = len(summary["cells"]) // len(spec.controllers())
    print(
        f"{len(spec.controllers())} controllers ({len(spec.models)} model files) × {conditions} "
        f"conditions × {spec.trajectories} trajectories ({spec.engine}): {outcome.computed} cells "
        f"computed, {conditions * len(spec.models) - outcome.computed} reused, {seconds:.1f} s"
    )
    for cell in summary["cells"]:
        fail = cell["failure"]
        print(
            f"  {cell['controller']:>14} | N={cell['agents']:<3} R={cell['range']:g} m | "
            f"{cell['latency_ms']:>5g} ms ± {cell['jitter_ms']:g} | drop {cell['drop']:<4g} | "
            f"{metric} {cell[metric]['median']:.3g} | failures {fail['rate']:.0%} "
            f"[{fail['ci95'][0]:.0%}, {fail['ci95'][1]:.0%}] | "
            f"aggregates used {cell['fraction_aggregates_used'] or 0:.0%}"
            + _robot_links(cell)
            + (f" | {cell['seeds']} seeds" if cell["seeds"] > 1 else "")
        )
    from swarm_runtime.evaluation.stats import ALPHA, pairs_needed, significance, smallest_wilcoxon_p

    pairs = list(dict.fromkeys((d["a"], d["b"]) for d in summary["degradation"]))
    for a, b in pairs:
        rows = [d for d in summary["degradation"] if (d["a"], d["b"]) == (a, b)]
        base = rows[0]["baseline"]
        print(
            f"change of the median {metric} from {base['latency_ms']:g} ms ± {base['jitter_ms']:g}, drop "
            f"{base['drop']:g}{_robot_links(base)} (same N, R), paired per trajectory, {b} against {a}:"
        )
        for d in rows:
            change = d[metric]
            print(
                f"  N={d['agents']:<3} R={d['range']:g} m | {d['latency_ms']:>5g} ms ± {d['jitter_ms']:g} | "
                f"drop {d['drop']:<4g}{_robot_links(d)} | {d['a']} {change['a_median_change']:+.3g}, "
                f"{d['b']} {change['b_median_change']:+.3g} | {direction(change, a, b)} | "
                f"{significance(change['p'])}"
            )
        pairs_seen = min(d[metric]["n"] for d in rows)
        if smallest_wilcoxon_p(pairs_seen) >= ALPHA:
            print(
                f"  warning: with {pairs_seen} paired trajectories no test can reach p < {ALPHA:g} (the "
                f"smallest p is {smallest_wilcoxon_p(pairs_seen):.3g}); use --trajectories {pairs_needed()} "
                "or more"
            )
    print(f"results: {outcome.paths['csv']}, {outcome.paths['json']}")
    print("heatmaps: " + ", ".join(str(p) for k, p in outcome.paths.items() if k.startswith("heatmap")))
    return exit_codes.OK


def _robot_links(row: dict[str, Any]) -> str:
    """`` | sensing S ms, actuation A ms`` when a row has either delay, else nothing."""
    sense, act = row.get("sensing_latency_ms", 0.0), row.get("actuation_latency_ms", 0.0)
    return f" | sensing {sense:g} ms, actuation {act:g} ms" if sense or act else ""


def _add_robot_link_axes(parser: argparse.ArgumentParser) -> None:
    """``--obs-latency`` and ``--act-latency``: each robot's own links as axes of the grid."""
    parser.add_argument(
        "--obs-latency",
        type=parse_duration_ms,
        nargs="+",
        default=[0.0],
        metavar="D",
        help="each robot's sensing delays, e.g. 0ms 30ms (docs/runtime.md, 'Sensing and actuation')",
    )
    parser.add_argument(
        "--act-latency",
        type=parse_duration_ms,
        nargs="+",
        default=[0.0],
        metavar="D",
        help="each robot's actuation delays (commands held as run's defaults hold them)",
    )


def direction(change: dict[str, Any], a: str, b: str) -> str:
    """Which controller degraded less, on how many trajectories, by how much (median, 95 % CI)."""
    lower, higher, n = change["b_lower"], change["b_higher"], change["n"]
    difference, interval = change["median_difference"], change.get("median_difference_ci95")
    if difference is None or lower == higher:
        return f"neither degrades less ({lower} of {n} trajectories each way)"
    better, count = (b, lower) if lower > higher else (a, higher)
    size = abs(difference)
    shown = f", by {size:.3g}" if interval is None else f", by {size:.3g} [{_span(interval, difference)}]"
    return f"{better} degrades less on {count} of {n} trajectories{shown}"


def _span(interval: list[float], difference: float) -> str:
    """The CI of B − A as a span of the amount the better one degrades less (same sign as shown)."""
    low, high = sorted(abs(x) if (x < 0) == (difference < 0) else -abs(x) for x in interval)
    return f"{low:.3g}, {high:.3g}"
