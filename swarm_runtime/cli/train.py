"""``swarm train``: imitation learning with DAgger, locally or on worker swarms."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.cli.common import (
    CliError,
    check_threads,
    task_settings,
    validation_line,
    with_settings,
)
from swarm_runtime.cli.coordination import (
    add_coordinator_arguments,
    coordinator_flags_given,
    open_coordinator,
)
from swarm_runtime.cli.parsing import task_names


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    train = sub.add_parser(
        "train",
        help="train a GGNN/sGGNN with DAgger",
        description="Imitation learning with DAgger; writes checkpoints, the model, its certificate, plots.",
    )
    train.add_argument("task", choices=task_names(), help="task")
    train.add_argument("--config", required=True, type=Path, help="training config YAML (see configs/)")
    train.add_argument("--out", required=True, type=Path, help="output folder")
    train.add_argument(
        "--dataset", type=Path, default=None, help="use this dataset file instead of generating"
    )
    train.add_argument("--resume", action="store_true", help="continue from the folder's last checkpoint")
    train.add_argument(
        "--seed", type=int, default=None, help="training seed (init, batches, DAgger) instead of the config's"
    )
    train.add_argument("--threads", type=int, default=None, help="torch threads instead of the config's")
    train.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change one field of the training config, dotted for nested ones (VALUE as YAML): "
        "--set epochs=5 --set dataset.trajectories=12 --set stability.rho_plus=2 "
        "--set task_config.duration=1.0; validated like the file",
    )
    add_coordinator_arguments(train, "DAgger rollouts")
    train.add_argument(
        "--workers", type=int, default=None, help="zenoh: local workers to start (default 1; 0: remote only)"
    )
    train.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="zenoh: a Zenoh JSON5 file (TLS, credentials, ACL) for the router, workers and coordinator",
    )
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Train, export both candidates, print the exported epoch and its certificate."""
    config, overrides = _config(args)
    from swarm_runtime.train.dagger import DaggerTrainer
    from swarm_runtime.train.dataset import ExpertDataset

    dataset = None
    if args.dataset is not None:
        try:
            dataset = ExpertDataset.load(args.dataset)
        except ValueError as exc:
            raise CliError(str(exc)) from exc
        _check_dataset_fits(dataset, config, args.dataset)
    out = Path(args.out)
    command = " ".join(["swarm", "train", args.task, "--config", str(args.config), "--out", str(args.out)])
    command += "".join(f" --set {option}" for option in args.set)
    command += "".join(f" --{k} {v}" for k, v in overrides.items())
    zenoh_flags = (args.workers is not None, coordinator_flags_given(args), args.zenoh_config)
    if args.collector != "zenoh" and any(zenoh_flags):
        raise CliError(
            "--workers, --listen, --connect, --run-id, --key-file and --zenoh-config need --collector zenoh"
        )
    if args.collector == "zenoh":
        command += " --collector zenoh"
    from swarm_runtime.train.dagger import CheckpointError, DatasetUnfit

    try:
        trainer = DaggerTrainer(config, out, dataset=dataset, progress=not args.quiet, command=command)
    except DatasetUnfit as exc:
        raise CliError(f"{args.dataset or args.config}: {exc}") from None

    try:
        resumed = args.resume and trainer.resume()
    except CheckpointError as exc:
        raise CliError(str(exc)) from exc
    if resumed:
        print(f"resuming from epoch {trainer.epoch}")
    elif (out / "checkpoint.pt").exists() and not args.resume:
        raise CliError(f"{out} already holds a checkpoint: pass --resume to continue or choose another --out")
    from swarm_runtime.train.dagger import TrainingDiverged

    with contextlib.ExitStack() as stack:
        if args.collector == "zenoh":
            trainer.collector = _coordinator_collector(args, trainer, stack)
        try:
            weights = trainer.run()
        except (TrainingDiverged, RuntimeError) as exc:
            print(f"swarm train: {exc}", file=sys.stderr)
            return exit_codes.FAILED
    from swarm_runtime.stability.certificate import certify

    cert = certify(weights)
    training = weights.extra_metadata.get("training", {})
    epoch, epochs, rule = (training.get(k) for k in ("selected_epoch", "epochs", "selection"))
    model = out / "model.safetensors"
    print(f"model written to {model}, epoch {epoch} of {epochs} ({rule}): {cert.verdict()}")
    kept = ", ".join(str(out / f"model_{name}.safetensors") for name in ("closed_loop", "last"))
    print(f"  both candidates kept: {kept}")
    return exit_codes.OK


def _check_dataset_fits(dataset: Any, config: Any, path: Path) -> None:
    """A dataset made for another task, or with another task config than the training's, would
    train a model on the wrong world without a word: refuse it with what differs."""
    from swarm_runtime.tasks import task_with_overrides

    if dataset.task_name != config.task:
        raise CliError(f"{path}: a {dataset.task_name} dataset, the config trains {config.task}")
    wanted = task_with_overrides(config.task, config.task_config).config.model_dump(mode="json")
    made = dataset.meta.get("task_config")
    if made is None:
        return
    differ = sorted(k for k in set(wanted) | set(made) if wanted.get(k) != made.get(k))
    if differ:
        shown = ", ".join(f"{k}: dataset {made.get(k)!r}, config {wanted.get(k)!r}" for k in differ)
        raise CliError(f"{path}: made with another task config than {config.task}'s training ({shown})")


def _coordinator_collector(args: argparse.Namespace, trainer: Any, stack: contextlib.ExitStack) -> Any:
    """``--collector zenoh``: a coordinator with ``--workers`` local workers, open until ``stack`` closes."""
    from swarm_runtime.train.coordinator import CoordinatorCollector

    out = Path(args.out)
    workers = 1 if args.workers is None else args.workers
    largest = max(g.num_agents for g in trainer.train_groups)
    coordinator = open_coordinator(args, out, workers, largest, "train", stack)
    return CoordinatorCollector(
        coordinator,
        trainer.task,
        store=out / "rollouts",
        task_config=trainer.config.task_config,
    )


def _config(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """The training config of ``--config`` with ``--set``, ``--seed`` and ``--threads``, validated
    down to the task and the model it would build; and the ``--seed``/``--threads`` overrides."""
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.tasks import task_with_overrides
    from swarm_runtime.train.config import TrainConfig

    try:
        config = load_yaml_config(args.config, TrainConfig)
    except ConfigError as exc:
        raise CliError(str(exc)) from exc
    if config.task != args.task:
        raise CliError(f"{args.config} trains task {config.task!r}, not {args.task!r}")
    check_threads(args.threads)
    config = with_settings(config, task_settings(args.set))
    overrides = {k: v for k, v in (("seed", args.seed), ("threads", args.threads)) if v is not None}
    try:
        config = config.replace(**overrides)
    except ValueError as exc:
        raise CliError(validation_line(exc)) from None
    try:
        task = task_with_overrides(config.task, config.task_config)
    except ValueError as exc:
        raise CliError(f"{args.config}: task_config: {validation_line(exc)}") from None
    try:
        config.architecture.apply(task.default_architecture())  # the model it would build
    except ValueError as exc:
        raise CliError(f"{args.config}: architecture: {validation_line(exc)}") from None
    return config, overrides
