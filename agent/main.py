"""Agent process: one robot's GGNN controller.

``python -m agent --config run.yaml --id I --connect …`` joins the swarm of one run (as
``swarm run`` starts it); ``python -m agent --run RUN --worker W --id I --connect …`` joins a
trainer coordinator's worker, whose episodes bring their own config and weights.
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
        prog="agent", description="Run one agent of a swarm over Zenoh.", allow_abbrev=False
    )
    parser.add_argument("--config", type=Path, help="run config YAML (as written by swarm run)")
    parser.add_argument("--run", help="without --config: the coordinator run id to join")
    parser.add_argument("--worker", help="without --config: the worker whose swarm to join")
    parser.add_argument("--id", required=True, type=int, help="this agent's index, 0..N-1")
    parser.add_argument(
        "--record-to", type=Path, help="write this agent's part of the run's recording (MCAP) here"
    )
    add_zenoh_arguments(parser)
    add_key_argument(parser)
    return parser


def main(argv: Sequence[str]) -> int:
    """Parse arguments, load the model (NumPy only), serve episodes until STOP; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if (args.config is None) == (args.run is None or args.worker is None):
        parser.error("give either --config, or --run and --worker")
    from swarm_runtime.supervise.lifeline import watch_parent

    watch_parent()  # started by a launcher: end with it, even if it is killed
    from swarm_runtime import exit_codes
    from swarm_runtime.comm.auth import key_from_environment
    from swarm_runtime.comm.keys import RunKeys
    from swarm_runtime.comm.session import options_from_args
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.model.weights import ModelFileError
    from swarm_runtime.nodes.agent import AgentNode
    from swarm_runtime.run_config import RunConfig
    from swarm_runtime.tasks import task_class, task_config

    try:
        key = key_from_environment(args.key_file)
        if args.config is not None:
            config = load_yaml_config(args.config, RunConfig)
            if not 0 <= args.id < config.agents:
                raise ValueError(f"agent id {args.id} outside 0..{config.agents - 1}")
            model = Path(config.model)
            if not model.is_file():
                # Another host's path: the sim serves the weights the RESET names.
                print(f"agent {args.id}: no {model} here; the sim sends the weights", file=sys.stderr)
            node = AgentNode(
                RunKeys(config.run_id),
                args.id,
                options_from_args(args),
                local_model=model if model.is_file() else None,
                ready_timeout_s=config.ready_timeout_s,
                stop_grace_s=config.stop_grace_s,
                sim_loss_grace_s=config.sim_loss_grace_s,
                record_to=args.record_to,
                key=key,
            )
            if node.local_weights is not None:
                task_config(config.task, config.task_config)  # a bad override: exit 2 here, not later
                task_class(config.task).check_weights(node.local_weights)
        else:
            node = AgentNode(RunKeys(args.run, args.worker), args.id, options_from_args(args), key=key)
    except (ConfigError, ModelFileError, ValueError) as exc:
        print(f"agent {args.id}: error: {exc}", file=sys.stderr)
        return exit_codes.BAD_INPUT
    from swarm_runtime.comm.session import ZenohSetupError

    try:
        return node.run()
    except ZenohSetupError as exc:
        print(f"agent {args.id}: error: {exc}", file=sys.stderr)
        return exc.exit_code
