"""``swarm worker``: a sim server and its agents serving a trainer coordinator's episodes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from swarm_runtime.cli.common import (
    CliError,
    existing_zenoh_config,
)
from swarm_runtime.comm.session import add_zenoh_arguments


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    worker = sub.add_parser(
        "worker",
        help="serve a trainer coordinator's DAgger episodes (a sim server and its agents)",
        description=(
            "Start a simulation server and N agent processes that register with the trainer "
            "coordinator of run RUN (swarm train --collector zenoh) and run the episodes it hands "
            "out, on this host or another. Runs until Ctrl-C or SIGTERM."
        ),
    )
    worker.add_argument("--run", required=True, help="the coordinator's run id (it prints it)")
    worker.add_argument("--worker-id", default=None, help="this worker's id (default: HOST-PID)")
    worker.add_argument(
        "--agents-max", type=int, default=15, help="agent processes, i.e. the largest team it runs (15)"
    )
    worker.add_argument(
        "--agents-at-once",
        type=int,
        default=None,
        metavar="N",
        help="agents starting at a time (default: 16, or 4 per core where more)",
    )
    worker.add_argument(
        "--spawn-agents",
        action="store_true",
        help="start each agent as a fresh interpreter, not as a fork of a pre-loaded one",
    )
    worker.add_argument(
        "--compute",
        action="store_true",
        help="a compute worker: no sim, no agents; runs evaluation parts (swarm eval --collector zenoh)",
    )
    worker.add_argument("--logs", type=Path, default=None, help="folder for the sim's and agents' logs")
    add_zenoh_arguments(worker)
    from swarm_runtime.comm.auth import add_key_argument

    add_key_argument(worker)
    worker.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Serve the coordinator until Ctrl-C or SIGTERM."""
    from swarm_runtime.comm.keys import check_run_id, check_worker_id
    from swarm_runtime.comm.session import options_from_args
    from swarm_runtime.nodes.worker import default_worker_id, run_worker

    worker_id = args.worker_id or default_worker_id()
    try:
        check_run_id(args.run)
        check_worker_id(worker_id)
        zenoh = options_from_args(args)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    from swarm_runtime.comm.auth import MAX_RECIPIENTS

    if not 1 <= args.agents_max <= MAX_RECIPIENTS:
        raise CliError(f"--agents-max must be 1 … {MAX_RECIPIENTS}, not {args.agents_max}")
    if args.agents_at_once is not None and args.agents_at_once < 1:
        raise CliError(f"--agents-at-once must be at least 1, not {args.agents_at_once}")
    if not args.connect and not args.listen and args.zenoh_config is None:
        raise CliError(
            "give --connect ENDPOINT (the coordinator's router, or a router of this host) "
            "or --zenoh-config FILE (e.g. this worker's file of a swarm deploy plan)"
        )
    existing_zenoh_config(args.zenoh_config)
    from swarm_runtime.comm.auth import key_from_environment

    try:
        key = key_from_environment(args.key_file)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if key is None:
        print(
            f"worker {worker_id}: warning: no --key-file; a coordinator takes no result of a worker "
            "without its key",
            file=sys.stderr,
        )
    if args.compute:
        from swarm_runtime.nodes.compute_worker import ComputeWorker

        print(f"worker {worker_id}: computations for run {args.run}", file=sys.stderr)
        return ComputeWorker(args.run, worker_id, zenoh, key).serve()
    print(f"worker {worker_id}: starting {args.agents_max} agents for run {args.run}", file=sys.stderr)
    return run_worker(
        args.run,
        worker_id,
        zenoh,
        args.agents_max,
        logs=args.logs,
        agents_at_once=args.agents_at_once,
        spawn_agents=args.spawn_agents,
        key=key,
    )
