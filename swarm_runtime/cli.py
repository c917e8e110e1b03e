"""The ``swarm`` command line: one entry point, one subcommand per job.

Heavy imports (torch, zenoh, matplotlib) happen inside the subcommand that
needs them, so ``swarm --help`` and the certify path start fast.

Exit codes: 0 success; 1 the job ran and failed (e.g. a run whose agent died,
a certificate asked to pass that does not); 2 bad input (usage, unreadable or
invalid file or config); 130 interrupted by Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _task_names() -> list[str]:
    return ["flocking"]


# ---------------------------------------------------------------- model / certify
def _cmd_model_init(args: argparse.Namespace) -> int:
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks import get_task

    task = get_task(args.task)
    weights = random_weights(task.default_architecture(), seed=args.seed)
    weights.save(args.out)
    print(f"wrote untrained {args.task} model (seed {args.seed}) to {args.out}")
    return EXIT_OK


def _format_certificate_table(cert_summary: dict[str, object], support: str, s_bound_note: str) -> str:
    rows = [f"support: {support}  ({s_bound_note})", ""]
    header = f"{'layer':>5}  {'σ_q̂':>8}  {'σ_q̃':>8}  {'‖S̄_K‖∞':>9}  {'𝒜 (ISS)':>10}  {'𝒜_δ (δISS)':>11}"
    rows += [header, "-" * len(header)]
    layers = cert_summary["layers"]
    assert isinstance(layers, list)
    for layer in layers:
        rows.append(
            f"{layer['layer']:>5}  {layer['sigma_q_hat']:>8.4f}  {layer['sigma_q_tilde']:>8.4f}  "
            f"{layer['S_norm']:>9.3f}  {layer['iss']:>10.4f}  {layer['diss']:>11.4f}"
        )
    rows.append("")
    rows.append(f"ISS  (Theorems 1, 3: every 𝒜 < 1):   {'yes' if cert_summary['iss'] else 'no'}")
    rows.append(f"δISS (Theorems 2, 4: every 𝒜_δ < 1): {'yes' if cert_summary['diss'] else 'no'}")
    return "\n".join(rows)


def _cmd_certify(args: argparse.Namespace) -> int:
    from swarm_runtime.model.weights import ModelFileError, load_weights
    from swarm_runtime.stability.certificate import certify

    try:
        weights = load_weights(args.model)
        cert = certify(weights, support=args.support, max_degree=args.max_degree)
    except ModelFileError as exc:
        raise CliError(str(exc)) from exc
    except ValueError as exc:
        raise CliError(f"{args.model}: {exc}") from exc
    summary = cert.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        note = (
            "no degree assumption needed"
            if cert.max_degree is None
            else f"assumes every node has at most {cert.max_degree} neighbours"
        )
        print(_format_certificate_table(summary, cert.support.value, note))
    if (args.require == "iss" and not cert.iss) or (args.require == "diss" and not cert.diss):
        return EXIT_FAILED
    return EXIT_OK


# ---------------------------------------------------------------- dataset / train
def _cmd_dataset(args: argparse.Namespace) -> int:
    import time

    from swarm_runtime.tasks import get_task
    from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset

    try:
        config = DatasetConfig(
            trajectories=args.trajectories, team_sizes=args.agents, seed=args.seed, split=tuple(args.split)
        )
    except ValueError as exc:
        raise CliError(str(exc).splitlines()[-1] if "\n" in str(exc) else str(exc)) from exc
    started = time.perf_counter()
    dataset = generate_expert_dataset(get_task(args.task), config, progress=not args.quiet)
    dataset.save(args.out)
    print(
        f"wrote {dataset.count()} {args.task} expert trajectories "
        f"({dataset.count('train')}/{dataset.count('val')}/{dataset.count('test')} train/val/test) "
        f"to {args.out} in {time.perf_counter() - started:.1f} s"
    )
    return EXIT_OK


def _cmd_train(args: argparse.Namespace) -> int:
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.train.config import TrainConfig

    try:
        config = load_yaml_config(args.config, TrainConfig)
    except ConfigError as exc:
        raise CliError(str(exc)) from exc
    if config.task != args.task:
        raise CliError(f"{args.config} trains task {config.task!r}, not {args.task!r}")
    from swarm_runtime.train.dagger import DaggerTrainer
    from swarm_runtime.train.dataset import ExpertDataset

    dataset = None
    if args.dataset is not None:
        try:
            dataset = ExpertDataset.load(args.dataset)
        except ValueError as exc:
            raise CliError(str(exc)) from exc
    out = Path(args.out)
    command = " ".join(["swarm", "train", args.task, "--config", str(args.config), "--out", str(args.out)])
    trainer = DaggerTrainer(config, out, dataset=dataset, progress=not args.quiet, command=command)
    if args.resume and trainer.resume():
        print(f"resuming from epoch {trainer.epoch}")
    elif (out / "checkpoint.pt").exists() and not args.resume:
        raise CliError(f"{out} already holds a checkpoint: pass --resume to continue or choose another --out")
    weights = trainer.run()
    from swarm_runtime.stability.certificate import certify

    cert = certify(weights)
    diss = ", ".join(f"{layer.diss:.3f}" for layer in cert.layers)
    print(f"model written to {out / 'model.safetensors'}; 𝒜_δ per layer: {diss}; δISS: {cert.diss}")
    return EXIT_OK


# ---------------------------------------------------------------- eval
def _parse_model_option(option: str) -> tuple[str, Path]:
    name, sep, path = option.partition("=")
    if sep:
        return name, Path(path)
    return Path(option).stem, Path(option)


def _cmd_eval(args: argparse.Namespace) -> int:
    from swarm_runtime.model.config import FilterForm
    from swarm_runtime.model.support import SupportKind
    from swarm_runtime.model.weights import ModelFileError, load_weights

    support = None
    if args.support is not None:
        try:
            support = SupportKind(args.support)
        except ValueError:
            known = ", ".join(k.value for k in SupportKind)
            raise CliError(f"unknown support {args.support!r} (known: {known})") from None
    agents = args.agents or ([] if args.suite else [10])
    ranges = args.range or ([] if args.suite else [4.0])
    for n in agents:
        if n < 2:
            raise CliError(f"--agents must be at least 2, got {n}")
    for r in ranges:
        if not r > 0:
            raise CliError(f"--range must be positive, got {r:g}")
    if args.trajectories < 1:
        raise CliError(f"--trajectories must be at least 1, got {args.trajectories}")
    from swarm_runtime.evaluation.sweep import (
        EXPERT,
        Condition,
        Controller,
        paper_conditions,
        run_sweep,
        summarize,
        write_outputs,
    )

    controllers = [Controller(EXPERT)]
    for option in args.model:
        name, path = _parse_model_option(option)
        try:
            controllers.append(Controller(name, load_weights(path), support))
        except ModelFileError as exc:
            raise CliError(str(exc)) from exc
    names = [c.name for c in controllers]
    if len(set(names)) != len(names):
        raise CliError(f"controller names must be unique, got {names}; use --model NAME=FILE")
    form = FilterForm.DELAYED if args.delayed else FilterForm.INSTANTANEOUS
    conditions = [Condition(n, r, form) for n in agents for r in ranges]
    if args.suite == "paper":
        conditions = paper_conditions() + conditions
    from swarm_runtime.tasks import get_task

    task = get_task(args.task)
    result = run_sweep(task, controllers, conditions, args.trajectories, args.seed, progress=not args.quiet)
    metrics = ["flocking_error", "leader_error"]
    summary = summarize(result, metrics)
    out = Path(args.out)
    command = (
        "swarm " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("swarm") else "swarm eval"
    )
    figures = write_outputs(
        result, summary, out, metrics, extra={"task": args.task, "seed": args.seed, "command": command}
    )
    from swarm_runtime.evaluation.report import write_report

    report = out / "report.md"
    write_report(
        report, f"{args.task} evaluation", summary, names, result.certificates, figures, command, metrics
    )
    if args.json:
        print(json.dumps({"results": summary, "certificates": result.certificates}))
    else:
        print(
            f"evaluated {len(names)} controllers × {len(conditions)} conditions "
            f"× {args.trajectories} trajectories"
        )
        for ctrl in names:
            for label, entry in summary[ctrl].items():
                print(
                    f"  {ctrl:>16} | {label:<24} | J median {entry['flocking_error']['median']:.3f} | "
                    f"leader {entry['leader_error']['median']:.3f} | failures {entry['failure_rate']:.0%}"
                )
        print(f"report: {report}")
    return EXIT_OK


# ---------------------------------------------------------------- demo
def _cmd_demo(args: argparse.Namespace) -> int:
    from swarm_runtime.demo import run_demo

    return run_demo(out=Path(args.out), json_output=args.json)


# ---------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The full ``swarm`` argument parser (also used to document the CLI)."""
    parser = argparse.ArgumentParser(
        prog="swarm",
        description="Gated GNN swarm controllers: train, certify (ISS/δISS), evaluate and run over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    model = sub.add_parser("model", help="create model files", description="Create GGNN model files.")
    model_sub = model.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    init = model_sub.add_parser(
        "init",
        help="write an untrained model with a task's default architecture",
        description="Write an untrained model (safetensors) with the task's default architecture.",
    )
    init.add_argument("--task", required=True, choices=_task_names(), help="task whose architecture to use")
    init.add_argument("--seed", type=int, default=0, help="random seed of the initial weights (default 0)")
    init.add_argument("--out", required=True, type=Path, help="output .safetensors file")
    init.set_defaults(handler=_cmd_model_init)

    cert = sub.add_parser(
        "certify",
        help="print the ISS/δISS certificate of a model",
        description="Compute the paper's ISS (Thm. 1, 3) and δISS (Thm. 2, 4) conditions from the weights.",
    )
    cert.add_argument("model", type=Path, help="model file (.safetensors)")
    cert.add_argument("--json", action="store_true", help="print JSON instead of a table")
    cert.add_argument(
        "--support",
        default=None,
        choices=["laplacian", "random_walk_laplacian", "normalized_laplacian", "adjacency"],
        help="certify for another support kind than the model's own",
    )
    cert.add_argument("--max-degree", type=int, default=None, help="maximum node degree the bound may assume")
    cert.add_argument(
        "--require",
        choices=["iss", "diss"],
        default=None,
        help="exit 1 unless the model is certified ISS / δISS",
    )
    cert.set_defaults(handler=_cmd_certify)

    demo = sub.add_parser(
        "demo", help="run the shipped demo", description="Run the shipped demo on its embedded defaults."
    )
    demo.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    demo.add_argument("--json", action="store_true", help="print the results as JSON")
    demo.set_defaults(handler=_cmd_demo)

    dataset = sub.add_parser(
        "dataset",
        help="generate an expert dataset",
        description="Roll out the task's expert and save the trajectories (70/10/20 split) to one file.",
    )
    dataset.add_argument("task", choices=_task_names(), help="task")
    dataset.add_argument("--out", required=True, type=Path, help="output .npz file")
    dataset.add_argument("--trajectories", type=int, default=120, help="number of trajectories (default 120)")
    dataset.add_argument(
        "--agents", type=int, nargs="+", default=[4, 6, 10, 12, 15], help="team sizes to draw from"
    )
    dataset.add_argument(
        "--split", type=float, nargs=3, default=[0.7, 0.1, 0.2], help="train/val/test fractions"
    )
    dataset.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    dataset.add_argument("--quiet", action="store_true", help="no progress bar")
    dataset.set_defaults(handler=_cmd_dataset)

    train = sub.add_parser(
        "train",
        help="train a GGNN/sGGNN with DAgger",
        description="Imitation learning with DAgger; writes checkpoints, the model, its certificate, plots.",
    )
    train.add_argument("task", choices=_task_names(), help="task")
    train.add_argument("--config", required=True, type=Path, help="training config YAML (see configs/)")
    train.add_argument("--out", required=True, type=Path, help="output folder")
    train.add_argument(
        "--dataset", type=Path, default=None, help="use this dataset file instead of generating"
    )
    train.add_argument("--resume", action="store_true", help="continue from the folder's last checkpoint")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.set_defaults(handler=_cmd_train)

    ev = sub.add_parser(
        "eval",
        help="evaluate models beside the expert over a sweep",
        description=(
            "Roll out the expert and every --model over the product of --agents × --range (or the "
            "paper's sets with --suite paper); write results.csv, summary.json, box plots, a "
            "trajectory picture and report.md to --out."
        ),
    )
    ev.add_argument("task", choices=_task_names(), help="task")
    ev.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="[NAME=]FILE",
        help="model to evaluate (repeatable); NAME defaults to the file's stem",
    )
    ev.add_argument("--agents", action="append", type=int, metavar="N", help="team size (repeatable)")
    ev.add_argument(
        "--range", action="append", type=float, metavar="R", help="communication range in m (repeatable)"
    )
    ev.add_argument(
        "--delayed", action="store_true", help="unit-delayed communication (default instantaneous)"
    )
    ev.add_argument("--trajectories", type=int, default=40, help="trajectories per condition (default 40)")
    ev.add_argument("--seed", type=int, default=0, help="seed of the initial states (default 0)")
    ev.add_argument(
        "--support", default=None, help="evaluate the models on this support instead of their own"
    )
    ev.add_argument("--suite", choices=["paper"], default=None, help="add the paper's three flocking sets")
    ev.add_argument("--out", required=True, type=Path, help="output folder")
    ev.add_argument("--json", action="store_true", help="also print the summary JSON to stdout")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(handler=_cmd_eval)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return parser


_EXTRA_COMMANDS: list[Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]] = []


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``swarm``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.handler(args)
    except CliError as exc:
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"swarm {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return code


if __name__ == "__main__":
    sys.exit(main())
