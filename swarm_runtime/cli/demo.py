"""``swarm demo``: ``swarm run`` with the shipped model and a little latency and loss."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from swarm_runtime.cli import run as run_command
from swarm_runtime.cli.common import CliError
from swarm_runtime.cli.run import add_run_arguments


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    demo = sub.add_parser(
        "demo",
        help="run the shipped sGGNN over Zenoh: 10 agents, 10 ms latency, 5 %% drop",
        description=(
            "swarm run with the shipped sGGNN model of the default task, 10 agent processes, 10 ms "
            "extra latency and 5 % packet drop; prints the metrics and where the plot is."
        ),
    )
    add_run_arguments(demo, model_required=False)
    demo.set_defaults(handler=run, latency=10.0, drop=0.05, out=Path("runs/demo"), overwrite=True)


def run(args: argparse.Namespace) -> int:
    """``swarm run`` with the shipped model."""
    from swarm_runtime.demo import SHIPPED_MODEL

    if not SHIPPED_MODEL.is_file():
        raise CliError(f"the shipped model {SHIPPED_MODEL} is missing")
    args.model = SHIPPED_MODEL
    return run_command.run(args)
