"""``swarm dataset``: roll out a task's expert and save the trajectories."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.cli.common import (
    CliError,
    task_settings,
    validation_line,
)
from swarm_runtime.cli.parsing import task_names


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    dataset = sub.add_parser(
        "dataset",
        help="generate an expert dataset",
        description="Roll out the task's expert and save the trajectories (70/10/20 split) to one file.",
    )
    dataset.add_argument("task", choices=task_names(), help="task")
    dataset.add_argument("--out", required=True, type=Path, help="output .npz file")
    dataset.add_argument(
        "--trajectories", type=int, default=None, help="number of trajectories (default: the paper's)"
    )
    dataset.add_argument(
        "--agents", type=int, nargs="+", default=None, help="team sizes to draw from (default: the paper's)"
    )
    dataset.add_argument(
        "--split", type=float, nargs=3, default=None, help="train/val/test fractions (default 0.7 0.1 0.2)"
    )
    dataset.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change a task config field (repeatable), as a training config's task_config does",
    )
    dataset.add_argument("--seed", type=int, default=0, help="random seed")
    dataset.add_argument("--quiet", action="store_true", help="no progress bar")
    dataset.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Generate and save the expert dataset."""
    import time

    from swarm_runtime.tasks import get_task, task_class
    from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset

    given = {
        "trajectories": args.trajectories,
        "team_sizes": args.agents,
        "split": None if args.split is None else tuple(args.split),
    }
    fields = {**task_class(args.task).dataset_defaults, **{k: v for k, v in given.items() if v is not None}}
    try:
        config = DatasetConfig(**fields, seed=args.seed)
    except ValueError as exc:
        raise CliError(validation_line(exc)) from None
    try:
        task = get_task(args.task).with_overrides(task_settings(args.set))
    except ValueError as exc:
        raise CliError(f"--set: {validation_line(exc)}") from None
    started = time.perf_counter()
    dataset = generate_expert_dataset(task, config, progress=not args.quiet)
    dataset.save(args.out)
    print(
        f"wrote {dataset.count()} {args.task} expert trajectories "
        f"({dataset.count('train')}/{dataset.count('val')}/{dataset.count('test')} train/val/test) "
        f"to {args.out} in {time.perf_counter() - started:.1f} s"
    )
    empty = dataset.missing_for_training()
    if empty:
        print(
            f"swarm dataset: note: no {' and no '.join(empty)} trajectories in this split; "
            "swarm train needs both (more --trajectories, or another --split)",
            file=sys.stderr,
        )
    return exit_codes.OK
