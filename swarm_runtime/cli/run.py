"""``swarm run``: a router, the simulation server and N agent processes on this machine."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

from swarm_runtime.cli.common import (
    CliError,
    clock_of,
    default_of,
    existing_zenoh_config,
    task_model,
    validation_line,
)
from swarm_runtime.cli.host import add_hosts_arguments, launch_config, run_on_hosts
from swarm_runtime.cli.links import add_link_arguments, impairment_from_args
from swarm_runtime.cli.parsing import default_task, endpoint_text, parse_duration_ms, port_number, task_names
from swarm_runtime.cli.render import print_run
from swarm_runtime.outputs.live_view import serve_run_folder


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    parser = sub.add_parser(
        "run",
        help="run a swarm of agent processes over Zenoh on this machine",
        description="Start a Zenoh router, the simulation server and N agent processes; print metrics.",
        epilog="What each printed figure means: README.md, 'Reading the output'.",
    )
    add_run_arguments(parser, model_required=False)  # a launch file (--hosts FILE) may name it
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Run the swarm and print its summary; the run's exit code."""
    from swarm_runtime.run_config import RunConfig
    from swarm_runtime.supervise.launcher import run_local

    launch = launch_config(args) if args.hosts is not None else None
    if launch is not None:
        return run_on_hosts(args, launch, Path(args.out))
    if args.model is None:
        raise CliError("--model is required (or --hosts FILE, a host map with a run: section)")
    clock = clock_of(args)
    if args.keep_serving and args.live is None:
        raise CliError("--keep-serving serves the live view after the run: give --live [PORT] too")
    if args.agents < 2:
        raise CliError(f"--agents must be at least 2, got {args.agents}")
    from swarm_runtime.tasks import get_task

    task_model(get_task(args.task), args.model)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} is a file, not a run folder")
    run_id = args.run_id or f"run-{os.getpid()}-{int(time.time())}"
    impairment = impairment_from_args(args, args.latency, args.jitter, args.drop, args.seed)
    try:
        config = RunConfig(
            run_id=run_id,
            task=args.task,
            agents=args.agents,
            model=str(Path(args.model).resolve()),
            mode=clock,
            steps=args.steps,
            seed=args.seed,
            record_expert=args.record_expert,
            record=args.record,
            plot=not args.no_plot,
            probe=args.probe,
            require_diss=args.require_diss,
            realtime_slowdown=args.slowdown,
            late_actions=args.late_actions,
            **robot_links_from_args(args),
            action_hold_s=args.action_hold / 1000.0,
            max_age_steps=args.max_age_steps,
            aggregate_routing=args.routing,
            impairment=impairment,
        )
    except ValueError as exc:
        raise CliError(validation_line(exc)) from exc
    if args.hosts is not None:
        return run_on_hosts(args, config, out)
    from swarm_runtime.supervise.launcher import RunFolderError

    try:
        result = run_local(
            config,
            out,
            progress=not args.json and not args.quiet,
            overwrite=args.overwrite,
            zenoh_config=existing_zenoh_config(args.zenoh_config),
            endpoint=args.listen,
            live_port=args.live,
            spawn_agents=args.spawn_agents,
        )
    except RunFolderError as exc:
        raise CliError(str(exc)) from exc
    print_run(result, args.json)
    if args.keep_serving and (out / "trajectory.npz").is_file():
        serve_run_folder(out, args.live)
    return result.exit_code


def add_run_arguments(parser: argparse.ArgumentParser, model_required: bool = True) -> None:
    """Options of ``swarm run`` (``swarm demo`` reuses them with its own defaults)."""
    from swarm_runtime.comm.impairment import ImpairmentConfig
    from swarm_runtime.run_config import RunConfig

    parser.add_argument("--task", choices=task_names(), default=default_task(), help="task")
    parser.add_argument("--agents", type=int, default=10, help="number of agent processes")
    parser.add_argument("--model", required=model_required, type=Path, help="model file (.safetensors)")
    parser.add_argument(
        "--clock",
        choices=["lockstep", "realtime"],
        default=None,
        help="pacing: lockstep (the sim waits for every action; deterministic) or realtime (a wall clock); "
        "default lockstep",
    )
    parser.add_argument(
        "--mode",
        choices=["lockstep", "realtime"],
        default=None,
        dest="mode_deprecated",
        help=argparse.SUPPRESS,  # the old name of --clock; --mode means Zenoh's mode on sim/agent/router
    )
    parser.add_argument(
        "--slowdown",
        type=float,
        default=default_of(RunConfig, "realtime_slowdown"),
        help="realtime: wall-clock period = SLOWDOWN × T (the dynamics keep T)",
    )
    parser.add_argument(
        "--late-actions",
        choices=["hold", "zero"],
        default=default_of(RunConfig, "late_actions"),
        help="realtime: a robot whose action is not in by its tick holds its latest one, a late one "
        "applied once it arrives (hold), or gets zero control and the late one is dropped (zero)",
    )
    parser.add_argument(
        "--action-hold",
        type=parse_duration_ms,
        default=default_of(RunConfig, "action_hold_s") * 1000.0,
        metavar="D",
        help="realtime, hold: the oldest action a robot still applies, in the robots' time, e.g. 500ms",
    )
    parser.add_argument(
        "--latency",
        type=parse_duration_ms,
        default=default_of(ImpairmentConfig, "latency_ms"),
        help="extra link latency, e.g. 10ms (lockstep: whole steps, docs/runtime.md)",
    )
    parser.add_argument(
        "--jitter",
        type=parse_duration_ms,
        default=default_of(ImpairmentConfig, "jitter_ms"),
        help="latency jitter (±), e.g. 2ms",
    )
    parser.add_argument(
        "--drop",
        type=float,
        default=default_of(ImpairmentConfig, "drop"),
        help="aggregate drop probability, e.g. 0.05",
    )
    parser.add_argument("--steps", type=int, default=None, help="steps to run (default: the task's horizon)")
    parser.add_argument(
        "--seed",
        type=int,
        default=default_of(RunConfig, "seed"),
        help="seed of the initial state and link decisions",
    )
    parser.add_argument(
        "--record-expert", action="store_true", help="record the expert action at every state"
    )
    parser.add_argument(
        "--live",
        type=port_number,
        nargs="?",
        const=8765,
        default=None,
        metavar="PORT",
        help="serve the running swarm to the Foxglove app at ws://127.0.0.1:PORT (default 8765): "
        "robots, links coloured by aggregate age, the task's scene, per-step metrics",
    )
    add_hosts_arguments(parser)
    parser.add_argument(
        "--keep-serving",
        action="store_true",
        help="with --live: after the run, serve its replay (looped) there until Ctrl-C; exit: the run's",
    )
    parser.add_argument(
        "--spawn-agents",
        action="store_true",
        help="start each agent as a fresh interpreter, not as a fork of one that has imported an "
        "agent's modules (slower to start, twice the private memory; docs/runtime.md)",
    )
    parser.add_argument(
        "--routing",
        choices=["auto", "broadcast", "addressed"],
        default=default_of(RunConfig, "aggregate_routing"),
        help="how aggregates reach neighbours: broadcast (every agent hears all), addressed (each goes "
        "only to the agents that can be the sender's neighbours), auto (addressed for large teams); "
        "the results are the same (docs/runtime.md, 'Aggregate routing')",
    )
    parser.add_argument(
        "--probe",
        action="store_true",
        help="live δISS probe: each agent also runs its GGNN from another initial state on the same "
        "inputs; the run reports the measured contraction beside 𝒜_δ (probe.png)",
    )
    parser.add_argument(
        "--record",
        action="store_true",
        help="write run.mcap: every message each agent received, with its clock, sends and link "
        "decisions, and the world per step (check it with swarm replay)",
    )
    parser.add_argument("--no-plot", action="store_true", help="leave out trajectory.png and probe.png")
    parser.add_argument(
        "--require-diss", action="store_true", help="agents refuse a model not certified δISS (exit code 7)"
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a Zenoh JSON5 file (TLS, credentials, access control) for the router, the sim and every agent",
    )
    parser.add_argument(
        "--listen",
        type=endpoint_text,
        default=None,
        metavar="ENDPOINT",
        help="where the run's router listens (default tcp/127.0.0.1:<free port>; tls/… with a TLS config)",
    )
    parser.add_argument("--run-id", default=None, help="namespace of the run's keys (default: unique)")
    parser.add_argument("--out", type=Path, default=Path("runs/latest"), help="run folder")
    parser.add_argument("--json", action="store_true", help="print metrics and message statistics as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace a previous run in --out (default: refuse)"
    )
    add_link_arguments(parser)
    add_robot_link_arguments(parser)


ROBOT_LINKS = {"obs": "sensing", "act": "actuation"}
"""Option prefix → the run config's link of each robot (docs/runtime.md, "Sensing and actuation")."""


def add_robot_link_arguments(parser: argparse.ArgumentParser) -> None:
    """``--obs-latency`` … ``--act-drop``: each robot's own sensing and actuation links."""
    from swarm_runtime.comm.impairment import ImpairmentConfig

    group = parser.add_argument_group("sensing and actuation (docs/runtime.md, 'Sensing and actuation')")
    for prefix, link in ROBOT_LINKS.items():
        what = "a sensor reading" if link == "sensing" else "a command"
        group.add_argument(
            f"--{prefix}-latency",
            type=parse_duration_ms,
            default=default_of(ImpairmentConfig, "latency_ms"),
            metavar="D",
            help=f"{link} delay of {what}, in the robots' time (used from the first tick after it)",
        )
        group.add_argument(
            f"--{prefix}-jitter",
            type=parse_duration_ms,
            default=default_of(ImpairmentConfig, "jitter_ms"),
            metavar="D",
            help=f"{link} jitter (±)",
        )
        group.add_argument(
            f"--{prefix}-drop",
            type=float,
            default=default_of(ImpairmentConfig, "drop"),
            metavar="P",
            help=f"probability that the {link} link loses {what}",
        )


def robot_links_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The run config's ``sensing`` and ``actuation`` from the options, seeded with ``--seed``."""
    from swarm_runtime.comm.impairment import ImpairmentConfig

    try:
        return {
            link: ImpairmentConfig(
                latency_ms=getattr(args, f"{prefix}_latency"),
                jitter_ms=getattr(args, f"{prefix}_jitter"),
                drop=getattr(args, f"{prefix}_drop"),
                seed=args.seed,
            )
            for prefix, link in ROBOT_LINKS.items()
        }
    except ValueError as exc:
        raise CliError(f"--obs-…/--act-…: {validation_line(exc)}") from None
