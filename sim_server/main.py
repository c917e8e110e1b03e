"""Simulation server process. ``python -m sim_server --config run.yaml --out DIR --connect …``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    from swarm_runtime.comm.session import add_zenoh_arguments

    parser = argparse.ArgumentParser(
        prog="sim_server", description="Simulate the world of a swarm run over Zenoh."
    )
    parser.add_argument(
        "--config", required=True, type=Path, help="run config YAML (as written by swarm run)"
    )
    parser.add_argument("--out", required=True, type=Path, help="run folder to write")
    parser.add_argument("--progress", action="store_true", help="show a progress bar on stderr")
    add_zenoh_arguments(parser)
    return parser


def main(argv: Sequence[str]) -> int:
    """Parse arguments, wait for the agents, run, write the run folder; returns the exit code."""
    args = build_parser().parse_args(argv)
    from swarm_runtime.lifeline import watch_parent

    watch_parent()  # started by a launcher: end with it, even if it is killed
    from swarm_runtime.comm.session import options_from_args
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.model.weights import ModelFileError
    from swarm_runtime.runtime import exit_codes
    from swarm_runtime.runtime.config import RunConfig
    from swarm_runtime.runtime.sim_node import SimServer

    try:
        config = load_yaml_config(args.config, RunConfig)
        server = SimServer(config, options_from_args(args), args.out, progress=args.progress)
    except (ConfigError, ModelFileError, ValueError) as exc:
        print(f"sim_server: error: {exc}", file=sys.stderr)
        return exit_codes.BAD_INPUT
    from swarm_runtime.comm.session import ZenohSetupError

    try:
        return server.run()
    except ZenohSetupError as exc:
        print(f"sim_server: error: {exc}", file=sys.stderr)
        return exit_codes.NOT_READY if exc.unreachable else exit_codes.BAD_INPUT
