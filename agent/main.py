"""Agent process: one robot's GGNN controller. ``python -m agent --config run.yaml --id I --connect …``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    from swarm_runtime.comm.session import add_zenoh_arguments

    parser = argparse.ArgumentParser(prog="agent", description="Run one agent of a swarm over Zenoh.")
    parser.add_argument(
        "--config", required=True, type=Path, help="run config YAML (as written by swarm run)"
    )
    parser.add_argument("--id", required=True, type=int, help="this agent's index, 0..N-1")
    add_zenoh_arguments(parser)
    return parser


def main(argv: Sequence[str]) -> int:
    """Parse arguments, load the model (NumPy only), run until STOP; returns the exit code."""
    args = build_parser().parse_args(argv)
    from swarm_runtime.lifeline import watch_parent

    watch_parent()  # started by a launcher: end with it, even if it is killed
    from swarm_runtime.comm.session import options_from_args
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.model.weights import ModelFileError
    from swarm_runtime.runtime import exit_codes
    from swarm_runtime.runtime.agent_node import AgentNode
    from swarm_runtime.runtime.config import RunConfig
    from swarm_runtime.tasks import task_with_overrides

    try:
        config = load_yaml_config(args.config, RunConfig)
        task = task_with_overrides(config.task, config.task_config)
        node = AgentNode(
            config,
            args.id,
            options_from_args(args),
            time_step=task.time_step,
            horizon_steps=task.horizon_steps,
        )
        task.check_model(node.weights.config)
    except (ConfigError, ModelFileError, ValueError) as exc:
        print(f"agent {args.id}: error: {exc}", file=sys.stderr)
        return exit_codes.BAD_INPUT
    from swarm_runtime.comm.session import ZenohSetupError

    try:
        return node.run()
    except ZenohSetupError as exc:
        print(f"agent {args.id}: error: {exc}", file=sys.stderr)
        return exit_codes.NOT_READY if exc.unreachable else exit_codes.BAD_INPUT
