"""``swarm model init``: an untrained model file with a task's default architecture."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.cli.parsing import non_negative, task_names


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    model = sub.add_parser("model", help="create model files", description="Create GGNN model files.")
    model_sub = model.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    init = model_sub.add_parser(
        "init",
        help="write an untrained model with a task's default architecture",
        description="Write an untrained model (safetensors) with the task's default architecture.",
    )
    init.add_argument("--task", required=True, choices=task_names(), help="task whose architecture to use")
    init.add_argument("--seed", type=non_negative, default=0, help="random seed of the initial weights")
    init.add_argument("--out", required=True, type=Path, help="output .safetensors file")
    init.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Write the untrained model."""
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks import get_task

    task = get_task(args.task)
    weights = random_weights(task.default_architecture(), seed=args.seed)
    weights.extra_metadata["task"] = task.name  # so that a run of another task refuses it
    weights.save(args.out)
    print(f"wrote untrained {args.task} model (seed {args.seed}) to {args.out}")
    return exit_codes.OK
