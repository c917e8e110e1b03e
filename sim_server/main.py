"""Simulation server process.

``python -m sim_server --config run.yaml --out DIR --connect …`` simulates one run (as ``swarm
run`` starts it); ``python -m sim_server --run RUN --worker W --agents-max N --connect …`` is a
trainer coordinator's worker, serving one episode per job (``swarm worker`` starts it).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    from swarm_runtime.comm.auth import add_key_argument
    from swarm_runtime.comm.session import add_zenoh_arguments

    parser = argparse.ArgumentParser(
        prog="sim_server", description="Simulate the world of a swarm run over Zenoh.", allow_abbrev=False
    )
    parser.add_argument("--config", type=Path, help="run config YAML (as written by swarm run)")
    parser.add_argument("--out", type=Path, help="with --config: the run folder to write")
    parser.add_argument("--progress", action="store_true", help="show a progress bar on stderr")
    parser.add_argument(
        "--live", type=int, default=None, metavar="PORT", help="with --config: serve the run to Foxglove"
    )
    parser.add_argument(
        "--json", action="store_true", help="with --config: print the summary as JSON, not as swarm run does"
    )
    parser.add_argument("--run", help="without --config: the coordinator run id to serve")
    parser.add_argument("--worker", help="without --config: this worker's id")
    parser.add_argument("--agents-max", type=int, default=None, help="worker: its agent processes")
    parser.add_argument(
        "--ready-timeout", type=float, default=60.0, help="worker: longest wait for its agents [s]"
    )
    add_zenoh_arguments(parser)
    add_key_argument(parser)
    return parser


def main(argv: Sequence[str]) -> int:
    """Parse arguments, wait for the agents, run, write the run folder; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    worker_mode = args.config is None
    if worker_mode and (args.run is None or args.worker is None or args.agents_max is None):
        parser.error("give --config and --out, or --run, --worker and --agents-max")
    if not worker_mode and args.out is None:
        parser.error("--config needs --out")
    from swarm_runtime.supervise.lifeline import watch_parent

    watch_parent()  # started by a launcher: end with it, even if it is killed
    from swarm_runtime import exit_codes
    from swarm_runtime.comm.auth import key_from_environment
    from swarm_runtime.comm.session import options_from_args
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.model.weights import ModelFileError
    from swarm_runtime.nodes.sim import SimServer
    from swarm_runtime.nodes.worker import WorkerSim
    from swarm_runtime.run_config import RunConfig

    server: SimServer | WorkerSim
    try:
        key = key_from_environment(args.key_file)
        if worker_mode:
            if args.agents_max < 1:
                raise ValueError(f"--agents-max must be at least 1, not {args.agents_max}")
            server = WorkerSim(
                args.run, args.worker, args.agents_max, options_from_args(args), args.ready_timeout, key
            )
        else:
            config = load_yaml_config(args.config, RunConfig)
            server = SimServer(
                config,
                options_from_args(args),
                args.out,
                progress=args.progress,
                live_port=args.live,
                key=key,
                summary_json=args.json,
            )
    except (ConfigError, ModelFileError, ValueError) as exc:
        print(f"sim_server: error: {exc}", file=sys.stderr)
        return exit_codes.BAD_INPUT
    from swarm_runtime.comm.session import ZenohSetupError

    try:
        return server.serve() if isinstance(server, WorkerSim) else server.run()
    except ZenohSetupError as exc:
        print(f"sim_server: error: {exc}", file=sys.stderr)
        return exc.exit_code
