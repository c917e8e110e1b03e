"""The ``swarm`` command line: one entry point, one subcommand per job.

Heavy imports (torch, zenoh, matplotlib) happen inside the subcommand that
needs them, so ``swarm --help`` and the certify path start fast.

Exit codes: 0 success; 1 the job ran and failed (e.g. a run whose agent died,
a certificate asked to pass that does not); 2 bad input (usage, unreadable or
invalid file or config); 130 interrupted by Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Every --help shows defaults, except where the text already says it or there is none."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "default" in text or default in (None, False, argparse.SUPPRESS) or default == []:
            return text
        return super()._get_help_string(action) or text


class _Parser(argparse.ArgumentParser):
    """No abbreviated flags (``--agent 3`` is not ``--agents``, ``--mode`` not ``--model``)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", _Help)
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]


def _chosen_parser(parser: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.ArgumentParser:
    """The deepest subcommand's parser that ``argv`` names (``swarm deploy plan …`` → deploy plan)."""
    current = parser
    while True:
        commands = [a for a in current._actions if isinstance(a, argparse._SubParsersAction)]
        if not commands:
            return current
        chosen = next((t for t in argv if t in commands[0].choices), None)
        if chosen is None:
            return current
        current = commands[0].choices[chosen]
        argv = argv[list(argv).index(chosen) + 1 :]


def unrecognized_message(parser: argparse.ArgumentParser, extra: Sequence[str]) -> str:
    """argparse's "unrecognized arguments" line, with the closest flag of ``parser`` for each typo."""
    import difflib

    flags = [f for f in parser._option_string_actions if f.startswith("--")]
    hints = []
    for token in extra:
        if token.startswith("-"):
            close = difflib.get_close_matches(token.split("=")[0], flags, n=1, cutoff=0.6)
            if close:
                hints.append(f"{token.split('=')[0]}: did you mean {close[0]}?")
    return " ".join([f"unrecognized arguments: {' '.join(extra)}", *(f"({h})" for h in hints)])


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def _task_names() -> list[str]:
    from swarm_runtime.tasks import task_names

    return task_names()


def _default_task() -> str:
    from swarm_runtime.tasks import DEFAULT_TASK

    return DEFAULT_TASK


# ---------------------------------------------------------------- model / certify
def _cmd_model_init(args: argparse.Namespace) -> int:
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks import get_task

    task = get_task(args.task)
    weights = random_weights(task.default_architecture(), seed=args.seed)
    weights.extra_metadata["task"] = task.name  # so that a run of another task refuses it
    weights.save(args.out)
    print(f"wrote untrained {args.task} model (seed {args.seed}) to {args.out}")
    return EXIT_OK


def _format_certificate_table(cert_summary: dict[str, object], support: str, s_bound_note: str) -> str:
    rows = [f"support: {support}  ({s_bound_note})", ""]
    header = (
        f"{'layer':>5}  {'bound':>8}  {'σ_q̂':>8}  {'σ_q̃':>8}  {'‖S̄_K‖∞':>9}  {'𝒜 (ISS)':>10}  "
        f"{'𝒜_δ (δISS)':>11}"
    )
    rows += [header, "-" * len(header)]
    layers, tight = cert_summary["layers"], cert_summary.get("tight_layers") or []
    assert isinstance(layers, list) and isinstance(tight, list)
    for layer, per_tap in zip(layers, tight or [None] * len(layers), strict=True):
        rows.append(
            f"{layer['layer']:>5}  {'standard':>8}  {layer['sigma_q_hat']:>8.4f}  "
            f"{layer['sigma_q_tilde']:>8.4f}  {layer['S_norm']:>9.3f}  "
            f"{layer['iss']:>10.4f}  {layer['diss']:>11.4f}"
        )
        if per_tap is not None:
            rows.append(
                f"{'':>5}  {'tight':>8}  {per_tap['sigma_q_hat']:>8.4f}  "
                f"{per_tap['sigma_q_tilde']:>8.4f}  {'':>9}  "
                f"{per_tap['iss']:>10.4f}  {per_tap['diss']:>11.4f}"
            )
        printed = cert_summary.get("paper_printed")
        if isinstance(printed, list):
            paper = printed[layer["layer"]]
            rows.append(
                f"{'':>5}  {'printed':>8}  {paper['sigma_q_hat']:>8.4f}  "
                f"{paper['sigma_q_tilde']:>8.4f}  {layer['S_norm']:>9.3f}  "
                f"{paper['iss']:>10.4f}  {paper['diss']:>11.4f}"
            )
    bound = cert_summary.get("diss_bound")
    by = f" (by the {bound} bound)" if bound else ""
    rows.append("")
    rows.append(f"ISS  (Theorems 1, 3: every 𝒜 < 1):   {'yes' if cert_summary['iss'] else 'no'}")
    rows.append(f"δISS (Theorems 2, 4: every 𝒜_δ < 1): {'yes' if cert_summary['diss'] else 'no'}{by}")
    rows.append(
        "standard: the paper's bound made true; tight: each tap k charged its own ‖S‖∞^k ‖H_k‖, each "
        "output feature apart (docs/stability.md)"
    )
    if "paper_printed" in cert_summary:
        rows.append(
            "printed: Theorems 1-2 exactly as the paper prints them, for comparison only: not a bound "
            "(docs/stability.md, 'The printed Theorem 2'); the verdicts above never use it"
        )
    return "\n".join(rows)


def _task_model(task: Any, path: Path | str) -> Any:
    """The model at ``path``, checked to run on ``task`` (a Task or its class); CliError if not."""
    from swarm_runtime.model.weights import ModelFileError, load_weights

    try:
        weights = load_weights(path)
        task.check_weights(weights)
    except ModelFileError as exc:
        raise CliError(str(exc)) from exc
    except ValueError as exc:
        raise CliError(f"{path}: {exc}") from exc
    return weights


def _cmd_certify(args: argparse.Namespace) -> int:
    from swarm_runtime.model.weights import ModelFileError, load_weights
    from swarm_runtime.stability.certificate import certify, printed_certificate

    try:
        weights = load_weights(args.model)
        cert = certify(weights, support=args.support, max_degree=args.max_degree)
    except ModelFileError as exc:
        raise CliError(str(exc)) from exc
    except ValueError as exc:
        raise CliError(f"{args.model}: {exc}") from exc
    summary = cert.summary()
    if args.paper:
        summary["paper_printed"] = [
            layer.model_dump() for layer in printed_certificate(weights, args.support, args.max_degree)
        ]
    measured = None
    if args.measure:
        measured = _measure(weights, args)
        summary = {**summary, "measured": measured}
    if args.json:
        print(json.dumps(summary))
    else:
        note = (
            "no degree assumption needed"
            if cert.max_degree is None
            else f"assumes every node has at most {cert.max_degree} neighbours"
        )
        print(_format_certificate_table(summary, cert.support.value, note))
        if measured is not None:
            print(_format_measured(measured))
    if (args.require == "iss" and not cert.iss) or (args.require == "diss" and not cert.diss):
        return EXIT_FAILED
    return EXIT_OK


def _measure(weights: object, args: argparse.Namespace) -> dict[str, object]:
    from swarm_runtime.evaluation.dynamics import measure_dynamics
    from swarm_runtime.model.weights import ModelWeights
    from swarm_runtime.tasks import get_task
    from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset

    assert isinstance(weights, ModelWeights)
    task = get_task(args.task)
    data = generate_expert_dataset(
        task,
        DatasetConfig(
            **{
                **task.dataset_defaults,
                "trajectories": args.measure_trajectories,
                "split": (0.0, 0.0, 1.0),
                "seed": args.measure_seed,
            }
        ),
    )
    return measure_dynamics(weights, task, data.groups)


def _format_measured(measured: dict[str, object]) -> str:
    contraction, memory = measured["contraction"], measured["memory"]
    assert isinstance(contraction, dict) and isinstance(memory, dict)
    gaps = ", ".join(f"t={t}: {v:.2e}" for t, v in contraction["gap_at_step"].items())
    return "\n".join(
        [
            "",
            f"measured on {measured['trajectories']} expert trajectories "
            "(docs/stability.md, 'Measured: contraction and memory'):",
            f"  contraction: gap ‖x − x′‖∞ from {contraction['initial_gap']:.2f} at t=0 → {gaps}",
            f"               rate per step {contraction['rate_per_step']:.3f} (median), "
            f"{contraction['worst_rate_per_step']:.3f} (worst) beside 𝒜_δ = "
            + ", ".join(f"{d:.3f}" for d in measured["diss"])  # type: ignore[attr-defined]
            + " (standard), "
            + ", ".join(f"{d:.3f}" for d in measured.get("diss_tight") or [])  # type: ignore[attr-defined]
            + " (tight)",
            f"  memory: open-loop MSE {memory['mse']:.4f}; with the state zeroed every step "
            f"{memory['mse_state_reset_every_step']:.4f} (× {memory['reset_error_ratio']:.2f})",
        ]
    )


# ---------------------------------------------------------------- dataset / train
def _cmd_dataset(args: argparse.Namespace) -> int:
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
        raise CliError(_validation_line(exc)) from None
    try:
        task = get_task(args.task).with_overrides(_task_settings(args.set))
    except ValueError as exc:
        raise CliError(f"--set: {_validation_line(exc)}") from None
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
    return EXIT_OK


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


def _cmd_train(args: argparse.Namespace) -> int:
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.train.config import TrainConfig

    try:
        config = load_yaml_config(args.config, TrainConfig)
    except ConfigError as exc:
        raise CliError(str(exc)) from exc
    if config.task != args.task:
        raise CliError(f"{args.config} trains task {config.task!r}, not {args.task!r}")
    _check_threads(args.threads)
    config = _with_settings(config, _task_settings(args.set))
    overrides = {k: v for k, v in (("seed", args.seed), ("threads", args.threads)) if v is not None}
    config = config.replace(**overrides)
    from swarm_runtime.tasks import task_with_overrides

    try:
        task_with_overrides(config.task, config.task_config)
    except ValueError as exc:
        raise CliError(f"{args.config}: task_config: {_validation_line(exc)}") from None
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
    zenoh_flags = (args.workers is not None, args.listen, args.connect, args.run_id, args.zenoh_config)
    if args.collector != "zenoh" and any(zenoh_flags):
        raise CliError("--workers, --listen, --connect, --run-id and --zenoh-config need --collector zenoh")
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
            return EXIT_FAILED
    from swarm_runtime.stability.certificate import certify

    cert = certify(weights)
    training = weights.extra_metadata.get("training", {})
    epoch, epochs, rule = (training.get(k) for k in ("selected_epoch", "epochs", "selection"))
    model = out / "model.safetensors"
    print(f"model written to {model}, epoch {epoch} of {epochs} ({rule}): {cert.verdict()}")
    kept = ", ".join(str(out / f"model_{name}.safetensors") for name in ("closed_loop", "last"))
    print(f"  both candidates kept: {kept}")
    return EXIT_OK


def _existing_zenoh_config(path: Path | None) -> Path | None:
    """``--zenoh-config`` checked here, so a typo is one line, not a child's failure."""
    if path is not None and not path.is_file():
        raise CliError(f"--zenoh-config {path}: no such file")
    return None if path is None else path.resolve()


def _coordinator_collector(args: argparse.Namespace, trainer: Any, stack: contextlib.ExitStack) -> Any:
    """``--collector zenoh``: a coordinator with ``--workers`` local workers, open until ``stack`` closes."""
    import hashlib

    from swarm_runtime.comm.keys import check_run_id
    from swarm_runtime.train.coordinator import CoordinatorCollector, local_coordinator

    workers = 1 if args.workers is None else args.workers
    if workers < 0:
        raise CliError(f"--workers must be 0 or more, got {workers}")
    if workers == 0 and not (args.listen or args.connect):
        raise CliError("--workers 0 needs --listen ENDPOINT (or --connect) for remote workers to reach")
    out = Path(args.out).resolve()
    # Derived from the folder, so a --resume keeps the run id that remote workers were given.
    run_id = args.run_id or "train-" + hashlib.sha256(str(out).encode()).hexdigest()[:10]
    try:
        check_run_id(run_id)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    largest = max(g.num_agents for g in trainer.train_groups)
    from swarm_runtime.comm.auth import Key, read_key_file, write_key_file

    # The coordinator's key: a plan's, or one kept in the run folder, so that a --resume keeps
    # the keys remote workers were given (they derive from it: swarm deploy worker-key).
    key_file = args.key_file or out / "coordinator" / "coordinator.key"
    try:
        if key_file.is_file():
            key = read_key_file(key_file)
        elif args.key_file is not None:
            raise CliError(f"--key-file {args.key_file}: no such file")
        else:
            key = Key.generate()
            write_key_file(key_file, key)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        coordinator = stack.enter_context(
            local_coordinator(
                run_id,
                workers,
                agents_max=largest,
                logs=out / "coordinator",
                listen=args.listen,
                connect=args.connect,
                progress=not args.quiet,
                zenoh_config=_existing_zenoh_config(args.zenoh_config),
                key=key,
                key_file=key_file,
            )
        )
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    return CoordinatorCollector(
        coordinator,
        trainer.task,
        store=out / "rollouts",
        task_config=trainer.config.task_config,
    )


# ---------------------------------------------------------------- eval
def _parse_model_option(option: str) -> tuple[str, Path]:
    name, sep, path = option.partition("=")
    if sep:
        return name, Path(path)
    return Path(option).stem, Path(option)


def _model_files(option: str) -> tuple[str, list[Path]]:
    """``[NAME=]FILE`` where FILE may be a glob (quoted): every match is a seed of NAME."""
    import glob

    name, path = _parse_model_option(option)
    if any(ch in str(path) for ch in "*?["):
        matches = sorted(Path(p) for p in glob.glob(str(path)))
        if not matches:
            raise CliError(f"--model {option}: no file matches {path}")
        return name, matches
    return name, [path]


def _check_threads(threads: int | None) -> None:
    if threads is not None and threads < 1:
        raise CliError(f"--threads must be at least 1, got {threads}")


def _set_torch_threads(threads: int | None) -> None:
    """Apply ``--threads``: torch's default uses every core, which thrashes when other work shares them."""
    _check_threads(threads)
    if threads is None:
        return
    import torch

    torch.set_num_threads(threads)


def _with_settings(config: Any, settings: dict[str, Any]) -> Any:
    """``config`` (a pydantic model) with dotted ``FIELD=VALUE`` settings applied, validated; a
    misspelled field or a bad value is a CliError naming it."""
    data = config.model_dump(mode="json")
    for dotted, value in settings.items():
        *parents, leaf = dotted.split(".")
        node = data
        for part in parents:
            child = node.get(part) if isinstance(node, dict) else None
            if child is None and isinstance(node, dict) and part in node:
                child = node[part] = {}  # an optional section left out (stability of a GGNN)
            if not isinstance(child, dict):
                raise CliError(f"--set {dotted}: {part!r} is not a section of the config")
            node = child
        node[leaf] = value
    try:
        return type(config).model_validate(data)
    except ValueError as exc:
        raise CliError(f"--set: {_validation_line(exc)}") from None


def _task_settings(options: list[str]) -> dict[str, Any]:
    """``FIELD=VALUE`` options (VALUE read as YAML: 0.3, true, [1, 2]) as task config overrides."""
    import yaml

    settings: dict[str, Any] = {}
    for option in options:
        name, sep, value = option.partition("=")
        if not sep or not name:
            raise CliError(f"--set takes FIELD=VALUE, got {option!r}")
        try:
            settings[name.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            example = "0.3, true, [1, 2]"
            raise CliError(f"--set {name.strip()}: {value!r} is not a YAML value ({example})") from None
    return settings


def _cmd_eval(args: argparse.Namespace) -> int:
    from swarm_runtime.model.config import FilterForm
    from swarm_runtime.model.support import SupportKind
    from swarm_runtime.tasks import get_task
    from swarm_runtime.tasks.base import Condition

    _set_torch_threads(args.threads)
    task = get_task(args.task)
    support = None
    if args.support is not None:
        try:
            support = SupportKind(args.support)
        except ValueError:
            known = ", ".join(k.value for k in SupportKind)
            raise CliError(f"unknown support {args.support!r} (known: {known})") from None
    suites = task.evaluation_suites()
    for suite in args.suite:
        if suite not in suites:
            raise CliError(f"unknown suite {suite!r} for {args.task} (known: {', '.join(suites) or 'none'})")
    agents = args.agents or ([] if args.suite else [10])
    ranges = args.range or ([] if args.suite else [task.communication_range])
    for n in agents:
        if n < 2:
            raise CliError(f"--agents must be at least 2, got {n}")
    for r in ranges:
        if not r > 0:
            raise CliError(f"--range must be positive, got {r:g}")
    if args.trajectories < 1:
        raise CliError(f"--trajectories must be at least 1, got {args.trajectories}")
    if args.workers < 1:
        raise CliError(f"--workers must be at least 1, got {args.workers}")
    if not args.no_measure and args.measure_trajectories < 3:
        raise CliError(f"--measure-trajectories must be at least 3, got {args.measure_trajectories}")
    from swarm_runtime.evaluation.sweep import EXPERT, Controller, run_sweep

    controllers = [Controller(EXPERT)]
    seen: dict[str, int] = {}
    for option in args.model:
        name, paths = _model_files(option)
        if name == EXPERT:
            raise CliError(f"{EXPERT!r} is the expert's name; give the model another NAME=")
        for path in paths:
            weights = _task_model(task, path)
            seed = seen.get(name, 0)
            seen[name] = seed + 1
            controllers.append(Controller(name, weights, support, seed=seed, source=str(path)))
    form = FilterForm.DELAYED if args.delayed else FilterForm.INSTANTANEOUS
    overrides = _task_settings(args.set)
    try:
        task.with_overrides(overrides)
    except ValueError as exc:
        raise CliError(f"--set: {_validation_line(exc)}") from None
    tag = ", ".join(f"{k}={v}" for k, v in overrides.items())
    conditions = [c for suite in args.suite for c in suites[suite]]
    if args.sets:
        set_names = list(dict.fromkeys(c.sweep for c in conditions))
        unknown = [wanted for wanted in args.sets if wanted not in set_names]
        if unknown:
            raise CliError(
                f"unknown set {unknown[0]!r} in the chosen suites (known: {', '.join(set_names) or 'none'})"
            )
        conditions = [c for c in conditions if c.sweep in args.sets]
    conditions += [
        Condition(n, r, form, overrides=tuple(overrides.items()), tag=tag) for n in agents for r in ranges
    ]
    try:
        result = run_sweep(
            task,
            controllers,
            conditions,
            args.trajectories,
            args.seed,
            progress=not args.quiet,
            workers=args.workers,
            parts=Path(args.out) / "parts",
        )
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    metrics = _report_metrics(task.headline_metrics, args.metric, result.records)
    dynamics: dict[str, list[dict[str, object]]] = {}
    if not args.no_measure:
        from swarm_runtime.evaluation.dynamics import measure_dynamics
        from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset

        data = generate_expert_dataset(
            task,
            DatasetConfig(
                **{
                    **task.dataset_defaults,
                    "trajectories": args.measure_trajectories,
                    "split": (0.0, 0.0, 1.0),
                    "seed": args.seed + 1,
                }
            ),
        )
        for ctrl in controllers:
            if ctrl.weights is not None:
                dynamics.setdefault(ctrl.name, []).append(measure_dynamics(ctrl.weights, task, data.groups))
    from swarm_runtime.evaluation.study import write_study

    out = Path(args.out)
    command = (
        "swarm " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("swarm") else "swarm eval"
    )
    document = write_study(
        result,
        metrics,
        task.paper_claims(),
        out,
        title=f"{args.task} evaluation",
        command=command,
        dynamics=dynamics,
        extra={"task": args.task, "seed": args.seed, "trajectories": args.trajectories},
        scene=task.scene,
        animate=args.animate,
    )
    if args.json:
        print(json.dumps(document))
        return EXIT_OK
    metric = next(iter(task.headline_metrics))
    print(
        f"evaluated {len(result.controllers)} controllers ({len(controllers)} model files and the expert) × "
        f"{len(conditions)} conditions × {args.trajectories} trajectories"
    )
    for name in result.controllers:
        for entry in document["results"][name].values():
            f = entry["failure"]
            print(
                f"  {name:>16} | {entry['sweep'] + ': ' + entry['label']:<40} | {metric} median "
                f"{entry[metric]['median']:.3f} | failures {f['rate']:.0%} "
                f"[{f['ci95'][0]:.0%}, {f['ci95'][1]:.0%}]"
            )
    # Claims whose conditions were not run (a custom --agents/--range set) stay in the report's
    # table only: printed, they were lines of "not evaluated" that said nothing.
    judged = [c for c in document["claims"] if c["verdict"] != "not evaluated"]
    for claim in judged:
        print(f"  claim: {claim['claim']} → {claim['verdict']}")
    if len(judged) < len(document["claims"]):
        print(f"  ({len(document['claims']) - len(judged)} paper claims not evaluated here: see the report)")
    print(f"report: {out / 'report.md'}")
    return EXIT_OK


def _report_metrics(
    headline: dict[str, str], extra: list[str], records: list[dict[str, Any]]
) -> dict[str, str]:
    """The task's headline metrics plus each ``--metric`` NAME, which must be a numeric
    per-trajectory column of the results (checked once the runs exist: their parts are kept)."""
    metrics = dict(headline)
    numeric = [
        k
        for k, v in (records[0].items() if records else ())
        if isinstance(v, int | float) and not isinstance(v, bool) and k not in _RECORD_KEYS
    ]
    for name in extra:
        if name not in numeric:
            raise CliError(
                f"--metric {name!r} is not a numeric metric of these runs (known: {', '.join(numeric)}); "
                "the finished runs are kept, so the same command with a known NAME only writes the report"
            )
        metrics.setdefault(name, name.replace("_", " "))
    return metrics


_RECORD_KEYS = frozenset({"seed", "trajectory", "agents", "range"})
"""Columns of a result record that say which run it is, not how it went."""


# ---------------------------------------------------------------- runtime
def parse_duration_ms(text: str) -> float:
    """'10ms', '0.01s', '2 ms' or a bare number (milliseconds) → milliseconds.

    Ours, not pytimeparse's: it has no milliseconds, and these two units are all a link needs.
    """
    value = text.strip().lower().replace(" ", "")
    try:
        if value.endswith("ms"):
            ms = float(value[:-2])
        elif value.endswith("s"):
            ms = float(value[:-1]) * 1000.0
        else:
            ms = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 10ms, 0.01s)") from None
    if ms < 0:
        raise argparse.ArgumentTypeError(f"duration must be non-negative: {text!r}")
    return ms


def _cmd_router(args: argparse.Namespace) -> int:
    from swarm_runtime.comm.router import run_router
    from swarm_runtime.comm.session import ZenohSetupError, options_from_args

    try:
        return run_router(options_from_args(args))
    except ZenohSetupError as exc:
        raise CliError(str(exc)) from exc


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim_server.main import main as sim_main

    return sim_main(args.rest)


def _cmd_agent(args: argparse.Namespace) -> int:
    from agent.main import main as agent_main

    return agent_main(args.rest)


def _cmd_worker(args: argparse.Namespace) -> int:
    from swarm_runtime.comm.keys import check_run_id, check_worker_id
    from swarm_runtime.comm.session import options_from_args
    from swarm_runtime.runtime.worker import default_worker_id, run_worker

    worker_id = args.worker_id or default_worker_id()
    try:
        check_run_id(args.run)
        check_worker_id(worker_id)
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
    _existing_zenoh_config(args.zenoh_config)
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
    print(f"worker {worker_id}: starting {args.agents_max} agents for run {args.run}", file=sys.stderr)
    return run_worker(
        args.run,
        worker_id,
        options_from_args(args),
        args.agents_max,
        logs=args.logs,
        agents_at_once=args.agents_at_once,
        spawn_agents=args.spawn_agents,
        key=key,
    )


def _cmd_deploy_worker_key(args: argparse.Namespace) -> int:
    from swarm_runtime.comm.auth import read_key_file, worker_key, write_key_file
    from swarm_runtime.comm.keys import check_worker_id

    try:
        check_worker_id(args.worker)
        write_key_file(args.out, worker_key(read_key_file(args.coordinator_key), args.worker))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(
        f"{args.out}: the key of worker {args.worker} "
        f"(swarm worker --worker-id {args.worker} --key-file {args.out})"
    )
    return EXIT_OK


def _cmd_deploy_denials(args: argparse.Namespace) -> int:
    from swarm_runtime.comm.secure import DENIAL_LOG, count_denials

    if not args.log.is_file():
        raise CliError(f"{args.log}: no such file")
    text = args.log.read_text(errors="replace")
    found = count_denials(text)
    if args.json:
        rows = [{"identity": i, "message": m, "key": k, "count": n} for (i, m, k), n in sorted(found.items())]
        print(json.dumps(rows))
        return EXIT_OK
    if not found:
        logged = "access_control" in text
        print("no refusals" + ("" if logged else f" (was the router started with RUST_LOG={DENIAL_LOG}?)"))
    for (identity, message, key), count in sorted(found.items()):
        print(f"{count:6d}  {identity}: {message} on {key}")
    return EXIT_OK


def _cmd_deploy_plan(args: argparse.Namespace) -> int:
    from swarm_runtime.comm.secure import HostMap, write_plan
    from swarm_runtime.config import ConfigError, load_yaml_config

    try:
        hosts = load_yaml_config(args.hostmap, HostMap)
    except ConfigError as exc:
        raise CliError(str(exc)) from exc
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise CliError(f"{out} is not empty (another plan's keys?): pass --overwrite or another --out")
    summary = write_plan(hosts, out, root=args.root)
    for name, host in summary["hosts"].items():
        print(f"{name}: router {host['router']}; processes {', '.join(host['processes']) or '(router only)'}")
    print(f"wrote {out}: copy {out}/HOST/ to each host (keys are private: mode 0600); see docs/deploy.md")
    return EXIT_OK


def _drop_reasons(totals: dict[str, int]) -> str:
    from swarm_runtime.comm.impairment import REASONS

    parts = [
        f"{r} {totals[f'aggregates_dropped_{r}']}" for r in REASONS if totals.get(f"aggregates_dropped_{r}")
    ]
    return f" ({', '.join(parts)})" if parts else ""


def _print_run(result: object, json_output: bool) -> None:
    from swarm_runtime.runtime.launcher import LocalRun

    assert isinstance(result, LocalRun)
    summary = {
        "exit_code": result.exit_code,
        "run_folder": str(result.out),
        "metrics": result.metrics,
        "messages": result.messages,
    }
    if json_output:
        print(json.dumps(summary))
        return
    from swarm_runtime.runtime import exit_codes

    m, msg = result.metrics, result.messages
    if result.exit_code != exit_codes.OK:
        print(
            f"run FAILED: {exit_codes.describe(result.exit_code)} (exit code {result.exit_code}); "
            f"logs in {result.out / 'logs'}"
        )
    if m is None:
        return
    if m.get("status") == "interrupted":
        print(
            f"  interrupted: {m['timing']['steps']} of {m['timing']['planned_steps']} steps "
            "simulated and written"
        )
    timing = m["timing"]
    print(
        f"{m['task']}: {m['agents']} agent processes, {m['mode']}, {timing['steps']} steps "
        f"in {timing['seconds']:.1f} s ({timing['steps_per_second']:.1f} steps/s)"
    )
    from swarm_runtime.tasks import task_class

    print(f"  {task_class(m['task']).summary_line(m)}")
    if m.get("probe"):
        probe = m["probe"]
        diss = ", ".join(f"{d:.3g}" for d in probe["diss"] or [])
        tight = probe.get("diss_tight") or []
        if tight:
            diss += " (tight bound: " + ", ".join(f"{d:.3g}" for d in tight) + ")"
        verdict = "certified δISS" if probe["certified_diss"] else "not certified δISS"
        rate = probe["rate_per_step"]
        print(
            f"  δISS probe: measured contraction {rate:.3g} per step (worst agent "
            f"{probe['worst_rate_per_step']:.3g}), 𝒜_δ per layer {diss} ({verdict}); "
            f"gap {probe['gap_first_step']:.3g} → {probe['gap_last_step']:.3g}"
            if rate is not None
            else "  δISS probe: too few steps to measure"
        )
    if m["agents_lost"]:
        print(f"  agents lost (agent: step): {m['agents_lost']}")
    if m.get("agents_rejoined"):
        print(f"  agents rejoined (agent: step): {m['agents_rejoined']}")
    if msg is not None:
        ratio = msg["aggregate_delivery_ratio"]
        totals = msg["agents_total"]
        if ratio is None:
            print("  no aggregates expected")
        print(
            f"  dropped (emulated) {totals.get('aggregates_dropped_emulated', 0)}{_drop_reasons(totals)}, "
            f"missed {totals.get('aggregates_missed', 0)}, late {totals.get('aggregates_late', 0)}, "
            f"invalid {totals.get('invalid', 0) + msg['sim'].get('invalid', 0)}, "
            f"actions missed {msg['sim'].get('actions_missed', 0)}"
        )
        if msg.get("fraction_aggregates_used") is not None:
            ages = ", ".join(f"{k}: {v}" for k, v in msg["aggregate_ages"].items())
            print(
                f"  aggregates combined {msg['fraction_aggregates_used']:.1%} "
                f"(on time {msg['fraction_aggregates_fresh']:.1%}); ages in steps {{{ages}}}"
            )
        if msg["latency_ms"]:
            lat = msg["latency_ms"]
            print(f"  aggregate latency median {lat['median']:.2f} ms, p95 {lat['p95']:.2f} ms")
    print(f"  run folder: {result.out} (trajectory plot: {result.out / 'trajectory.png'})")


def _outage_window(text: str) -> tuple[int, int, int]:
    """'ROBOT:START:STEPS' → (robot, start step, steps)."""
    try:
        robot, start, steps = (int(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not ROBOT:START:STEPS: {text!r} (e.g. 3:100:50)") from None
    return robot, start, steps


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    """Loss and delay-use options beyond latency/jitter/drop (``run``, ``demo``, ``sweep``)."""
    group = parser.add_argument_group("links (docs/runtime.md, 'Delays and loss')")
    group.add_argument(
        "--drop-per-metre",
        type=float,
        default=0.0,
        help="extra drop probability per metre of link",
    )
    group.add_argument(
        "--burst",
        type=float,
        nargs="+",
        metavar="P",
        default=None,
        help="bursty loss, a Gilbert-Elliott channel per link: ENTER_BAD LEAVE_BAD [LOSS_BAD [LOSS_GOOD]] "
        "(per-step probabilities; e.g. 0.05 0.3: bursts of ~3 steps, 14 %% of the time)",
    )
    group.add_argument(
        "--reception",
        type=float,
        nargs="+",
        metavar="M",
        default=None,
        help="logistic loss over link length: HALF_RANGE_M [WIDTH_M] (half the messages lost at "
        "HALF_RANGE_M metres; width default 0.5)",
    )
    group.add_argument(
        "--outage",
        type=_outage_window,
        action="append",
        default=[],
        metavar="ROBOT:START:STEPS",
        help="robot's radio off for STEPS steps from step START, every link both ways (repeatable)",
    )
    group.add_argument(
        "--outage-rate",
        type=float,
        default=0.0,
        help="random outages: probability per robot and step that a working radio fails",
    )
    group.add_argument(
        "--outage-mean-steps", type=float, default=20.0, help="mean length of a random outage [steps]"
    )
    group.add_argument(
        "--max-age-steps",
        type=int,
        default=5,
        help="oldest aggregate (steps past its own) an agent still combines; 0: a late or lost one is a "
        "link down",
    )


def impairment_from_args(args: argparse.Namespace, latency: float, jitter: float, drop: float, seed: int):  # type: ignore[no-untyped-def]
    """The :class:`ImpairmentConfig` of the link options; raises CliError with the field and reason."""
    from pydantic import ValidationError

    from swarm_runtime.comm.impairment import (
        BurstLoss,
        ImpairmentConfig,
        Outages,
        OutageWindow,
        ReceptionCurve,
    )

    try:
        burst = None
        if args.burst is not None:
            if not 2 <= len(args.burst) <= 4:
                raise CliError("--burst takes ENTER_BAD LEAVE_BAD [LOSS_BAD [LOSS_GOOD]]")
            names = ["enter_bad", "leave_bad", "loss_bad", "loss_good"]
            burst = BurstLoss(**dict(zip(names, args.burst, strict=False)))
        reception = None
        if args.reception is not None:
            if not 1 <= len(args.reception) <= 2:
                raise CliError("--reception takes HALF_RANGE_M [WIDTH_M]")
            reception = ReceptionCurve(**dict(zip(["half_range_m", "width_m"], args.reception, strict=False)))
        windows = [OutageWindow(robot=r, start_step=a, steps=n) for r, a, n in args.outage]
        return ImpairmentConfig(
            latency_ms=latency,
            jitter_ms=jitter,
            drop=drop,
            drop_per_metre=args.drop_per_metre,
            burst=burst,
            reception=reception,
            outages=Outages(windows=windows, rate=args.outage_rate, mean_steps=args.outage_mean_steps),
            seed=seed,
        )
    except ValidationError as exc:
        raise CliError(_validation_line(exc)) from None


def _validation_line(exc: Exception) -> str:
    """One line naming the field and the reason of a pydantic error."""
    from pydantic import ValidationError

    if isinstance(exc, ValidationError):
        parts = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err["loc"])
            message = str(err["msg"]).removeprefix("Value error, ")  # a validator's own sentence
            parts.append(f"{where}: {message}" if where else message)
        return "; ".join(parts)
    return str(exc).splitlines()[-1]


def _cmd_run(args: argparse.Namespace) -> int:
    from swarm_runtime.runtime.config import RunConfig
    from swarm_runtime.runtime.launcher import run_local

    if args.mode_deprecated is not None:
        print(
            "swarm run: warning: --mode is deprecated here (it names Zenoh's session mode on sim, agent "
            "and router); use --clock",
            file=sys.stderr,
        )
        if args.clock is not None and args.clock != args.mode_deprecated:
            raise CliError(f"--clock {args.clock} and --mode {args.mode_deprecated} disagree")
    clock = args.clock or args.mode_deprecated or "lockstep"
    if args.agents < 2:
        raise CliError(f"--agents must be at least 2, got {args.agents}")
    if not 0 <= args.drop <= 1:
        raise CliError(f"--drop must be in [0, 1], got {args.drop:g}")
    from swarm_runtime.tasks import get_task

    _task_model(get_task(args.task), args.model)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} is a file, not a run folder")
    run_id = args.run_id or f"run-{os.getpid()}-{int(time.time())}"
    impairment = impairment_from_args(args, args.latency, args.jitter, args.drop, args.seed)
    try:
        config = RunConfig(
            run_id=run_id,
            task=args.task,
            agents=args.agents,
            model=str(Path(args.model).resolve()),
            mode=clock,
            steps=args.steps,
            seed=args.seed,
            record_expert=args.record_expert,
            record=args.record,
            probe=args.probe,
            require_diss=args.require_diss,
            realtime_slowdown=args.slowdown,
            max_age_steps=args.max_age_steps,
            aggregate_routing=args.routing,
            impairment=impairment,
        )
    except ValueError as exc:
        raise CliError(_validation_line(exc)) from exc
    from swarm_runtime.runtime.launcher import RunFolderError

    try:
        result = run_local(
            config,
            out,
            progress=not args.json and not args.quiet,
            overwrite=args.overwrite,
            zenoh_config=_existing_zenoh_config(args.zenoh_config),
            endpoint=args.listen,
            live_port=args.live,
            spawn_agents=args.spawn_agents,
        )
    except RunFolderError as exc:
        raise CliError(str(exc)) from exc
    _print_run(result, args.json)
    return result.exit_code


def add_run_arguments(parser: argparse.ArgumentParser, model_required: bool = True) -> None:
    """Options of ``swarm run`` (``swarm demo`` reuses them with its own defaults)."""
    parser.add_argument("--task", choices=_task_names(), default=_default_task(), help="task")
    parser.add_argument("--agents", type=int, default=10, help="number of agent processes")
    parser.add_argument("--model", required=model_required, type=Path, help="model file (.safetensors)")
    parser.add_argument(
        "--clock",
        choices=["lockstep", "realtime"],
        default=None,
        help="pacing: lockstep (the sim waits for every action; deterministic) or realtime (a wall clock); "
        "default lockstep",
    )
    parser.add_argument(
        "--mode",
        choices=["lockstep", "realtime"],
        default=None,
        dest="mode_deprecated",
        help=argparse.SUPPRESS,  # the old name of --clock; --mode means Zenoh's mode on sim/agent/router
    )
    parser.add_argument(
        "--slowdown",
        type=float,
        default=1.0,
        help="realtime: wall-clock period = SLOWDOWN × T (the dynamics keep T)",
    )
    parser.add_argument(
        "--latency",
        type=parse_duration_ms,
        default=0.0,
        help="extra link latency, e.g. 10ms (lockstep: whole steps, docs/runtime.md)",
    )
    parser.add_argument("--jitter", type=parse_duration_ms, default=0.0, help="latency jitter (±), e.g. 2ms")
    parser.add_argument("--drop", type=float, default=0.0, help="aggregate drop probability, e.g. 0.05")
    parser.add_argument("--steps", type=int, default=None, help="steps to run (default: the task's horizon)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial state and link decisions")
    parser.add_argument(
        "--record-expert", action="store_true", help="record the expert action at every state"
    )
    parser.add_argument(
        "--live",
        type=int,
        nargs="?",
        const=8765,
        default=None,
        metavar="PORT",
        help="serve the running swarm to the Foxglove app at ws://127.0.0.1:PORT (default 8765): "
        "robots, links coloured by aggregate age, the task's scene, per-step metrics",
    )
    parser.add_argument(
        "--spawn-agents",
        action="store_true",
        help="start each agent as a fresh interpreter, not as a fork of one that has imported an "
        "agent's modules (slower to start, twice the private memory; docs/runtime.md)",
    )
    parser.add_argument(
        "--routing",
        choices=["auto", "broadcast", "addressed"],
        default="auto",
        help="how aggregates reach neighbours: broadcast (every agent hears all), addressed (each goes "
        "only to the agents that can be the sender's neighbours), auto (addressed for large teams); "
        "the results are the same (docs/runtime.md, 'Aggregate routing')",
    )
    parser.add_argument(
        "--probe",
        action="store_true",
        help="live δISS probe: each agent also runs its GGNN from another initial state on the same "
        "inputs; the run reports the measured contraction beside 𝒜_δ (probe.png)",
    )
    parser.add_argument(
        "--record",
        action="store_true",
        help="write run.mcap: every message each agent received, with its clock, sends and link "
        "decisions, and the world per step (check it with swarm replay)",
    )
    parser.add_argument(
        "--require-diss",
        action="store_true",
        help="agents refuse a model that is not certified δISS (the run then exits with code 7)",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a Zenoh JSON5 file (TLS, credentials, access control) for the router, the sim and every agent",
    )
    parser.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help="where the run's router listens (default tcp/127.0.0.1:<free port>; tls/… with a TLS config)",
    )
    parser.add_argument("--run-id", default=None, help="namespace of the run's keys (default: unique)")
    parser.add_argument("--out", type=Path, default=Path("runs/latest"), help="run folder")
    parser.add_argument("--json", action="store_true", help="print metrics and message statistics as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace a previous run in --out (default: refuse)"
    )
    add_link_arguments(parser)


# ---------------------------------------------------------------- sweep
def _cmd_sweep(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from swarm_runtime.evaluation.delay_sweep import (
        SweepError,
        SweepModel,
        SweepSpec,
        Transport,
        file_sha256,
        run_delay_sweep,
    )
    from swarm_runtime.tasks import get_task, task_class

    if not args.model:
        raise CliError("give at least one --model [NAME=]FILE")
    _set_torch_threads(args.threads)
    models = []
    for option in args.model:
        name, paths = _model_files(option)  # several files under one NAME are its seeds
        for path in paths:
            _task_model(task_class(args.task), path)
            models.append(SweepModel(name=name, path=str(path.resolve()), sha256=file_sha256(path)))
    for n in args.agents:
        if n < 2:
            raise CliError(f"--agents must be at least 2, got {n}")
    if args.workers < 1:
        raise CliError(f"--workers must be at least 1, got {args.workers}")
    if args.engine != "runtime" and (args.zenoh_config is not None or args.transport != "tcp"):
        raise CliError("--zenoh-config and --transport are for --engine runtime (agent processes)")
    transport = Transport(_existing_zenoh_config(args.zenoh_config), args.transport)
    task = get_task(args.task)
    links = impairment_from_args(args, 0.0, 0.0, 0.0, 0)
    try:
        spec = SweepSpec(
            task=args.task,
            models=models,
            agents=args.agents,
            ranges=args.range or [task.communication_range],
            latency_ms=args.latency,
            jitter_ms=args.jitter,
            drop=args.drop,
            links=links,
            max_age_steps=args.max_age_steps,
            trajectories=args.trajectories,
            steps=args.steps,
            seed=args.seed,
            engine=args.engine,
        )
    except (ValidationError, ValueError) as exc:
        raise CliError(_validation_line(exc)) from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} is a file, not a folder")
    started = time.perf_counter()
    try:
        outcome = run_delay_sweep(
            spec, out, workers=args.workers, progress=not args.quiet and not args.json, transport=transport
        )
    except SweepError as exc:
        print(f"swarm sweep: {exc}", file=sys.stderr)
        return EXIT_FAILED
    seconds = time.perf_counter() - started
    if args.json:
        print(json.dumps({"seconds": seconds, "computed_cells": outcome.computed, **outcome.summary}))
        return EXIT_OK
    summary = outcome.summary
    metric = next(iter(summary["headline_metrics"]))
    conditions = len(summary["cells"]) // len(spec.controllers())
    print(
        f"{len(spec.controllers())} controllers ({len(spec.models)} model files) × {conditions} "
        f"conditions × {spec.trajectories} trajectories ({spec.engine}): {outcome.computed} cells "
        f"computed, {conditions * len(spec.models) - outcome.computed} reused, {seconds:.1f} s"
    )
    for cell in summary["cells"]:
        fail = cell["failure"]
        print(
            f"  {cell['controller']:>14} | N={cell['agents']:<3} R={cell['range']:g} m | "
            f"{cell['latency_ms']:>5g} ms ± {cell['jitter_ms']:g} | drop {cell['drop']:<4g} | "
            f"{metric} {cell[metric]['median']:.3g} | failures {fail['rate']:.0%} "
            f"[{fail['ci95'][0]:.0%}, {fail['ci95'][1]:.0%}] | "
            f"aggregates used {cell['fraction_aggregates_used'] or 0:.0%}"
            + (f" | {cell['seeds']} seeds" if cell["seeds"] > 1 else "")
        )
    from swarm_runtime.evaluation.stats import significance

    pairs = list(dict.fromkeys((d["a"], d["b"]) for d in summary["degradation"]))
    for a, b in pairs:
        rows = [d for d in summary["degradation"] if (d["a"], d["b"]) == (a, b)]
        base = rows[0]["baseline"]
        print(
            f"change of the median {metric} from {base['latency_ms']:g} ms ± {base['jitter_ms']:g}, drop "
            f"{base['drop']:g} (same N, R), paired per trajectory, {b} against {a}:"
        )
        for d in rows:
            change = d[metric]
            print(
                f"  N={d['agents']:<3} R={d['range']:g} m | {d['latency_ms']:>5g} ms ± {d['jitter_ms']:g} | "
                f"drop {d['drop']:<4g} | {d['a']} {change['a_median_change']:+.3g}, {d['b']} "
                f"{change['b_median_change']:+.3g} | {significance(change['p'])}"
            )
    print(f"results: {outcome.paths['csv']}, {outcome.paths['json']}")
    print("heatmaps: " + ", ".join(str(p) for k, p in outcome.paths.items() if k.startswith("heatmap")))
    return EXIT_OK


# ---------------------------------------------------------------- demo
def _cmd_replay(args: argparse.Namespace) -> int:
    from swarm_runtime.runtime import exit_codes
    from swarm_runtime.runtime.recording import RUN_FILE
    from swarm_runtime.runtime.replay import replay_run

    path = Path(args.run)
    if path.is_dir():
        path = path / RUN_FILE
    if not path.is_file():
        raise CliError(f"{path}: no recording (swarm run --record writes {RUN_FILE})")
    try:
        results = replay_run(path, args.agent)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    code = exit_codes.OK
    for result in results:
        if result.mismatch is None:
            print(
                f"agent {result.agent}: {result.actions} actions in {result.episodes} episode(s), "
                f"{result.inputs} inputs: reproduced bit for bit"
            )
        else:
            print(f"agent {result.agent}: differs at {result.mismatch}")
            code = exit_codes.REPLAY_MISMATCH
    return code


def _cmd_demo(args: argparse.Namespace) -> int:
    from swarm_runtime.demo import SHIPPED_MODEL

    if not SHIPPED_MODEL.is_file():
        raise CliError(f"the shipped model {SHIPPED_MODEL} is missing")
    args.model = SHIPPED_MODEL
    return _cmd_run(args)


# ---------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The full ``swarm`` argument parser (also used to document the CLI)."""
    parser = _Parser(
        prog="swarm",
        description="Gated GNN swarm controllers: train, certify (ISS/δISS), evaluate and run over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)

    model = sub.add_parser("model", help="create model files", description="Create GGNN model files.")
    model_sub = model.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    init = model_sub.add_parser(
        "init",
        help="write an untrained model with a task's default architecture",
        description="Write an untrained model (safetensors) with the task's default architecture.",
    )
    init.add_argument("--task", required=True, choices=_task_names(), help="task whose architecture to use")
    init.add_argument("--seed", type=_non_negative, default=0, help="random seed of the initial weights")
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
        "--paper",
        action="store_true",
        help="also print Theorems 1-2 exactly as the paper prints them (not a bound; for comparison)",
    )
    cert.add_argument(
        "--measure",
        action="store_true",
        help="also measure the contraction and memory of the state on expert trajectories of --task",
    )
    cert.add_argument("--task", choices=_task_names(), default=_default_task(), help="task for --measure")
    cert.add_argument(
        "--measure-trajectories", type=int, default=20, help="expert trajectories for --measure"
    )
    cert.add_argument("--measure-seed", type=int, default=1, help="seed of those trajectories")
    cert.add_argument(
        "--require",
        choices=["iss", "diss"],
        default=None,
        help="exit 1 unless the model is certified ISS / δISS",
    )
    cert.set_defaults(handler=_cmd_certify)

    demo = sub.add_parser(
        "demo",
        help="run the shipped sGGNN over Zenoh: 10 agents, 10 ms latency, 5 %% drop",
        description=(
            "swarm run with the shipped sGGNN model of the default task, 10 agent processes, 10 ms "
            "extra latency and 5 % packet drop; prints the metrics and where the plot is."
        ),
    )
    add_run_arguments(demo, model_required=False)
    demo.set_defaults(handler=_cmd_demo, latency=10.0, drop=0.05, out=Path("runs/demo"), overwrite=True)

    run = sub.add_parser(
        "run",
        help="run a swarm of agent processes over Zenoh on this machine",
        description="Start a Zenoh router, the simulation server and N agent processes; print metrics.",
    )
    add_run_arguments(run)
    run.set_defaults(handler=_cmd_run)

    replay = sub.add_parser(
        "replay",
        help="replay a recorded run's agents and check every message bit for bit",
        description="Feed each agent's recorded inputs (swarm run --record) to a fresh protocol core "
        "with the recorded clock readings, in recorded order, and compare what it sends with what "
        "the agent sent. Exit code 8 names the first difference.",
    )
    replay.add_argument("run", type=Path, help="a run folder (or its run.mcap)")
    replay.add_argument("--agent", type=int, action="append", help="replay only this agent (repeatable)")
    replay.set_defaults(handler=_cmd_replay)

    router = sub.add_parser(
        "router",
        help="run a Zenoh router (a Python session in router mode)",
        description="A Zenoh router for agents on this or other hosts; prints READY when listening.",
    )
    from swarm_runtime.comm.session import add_zenoh_arguments

    add_zenoh_arguments(router, default_mode="router")
    router.set_defaults(handler=_cmd_router)

    sim = sub.add_parser(
        "sim", help="run the simulation server alone (see python -m sim_server --help)", add_help=False
    )
    sim.add_argument("rest", nargs=argparse.REMAINDER)
    sim.set_defaults(handler=_cmd_sim)
    agent = sub.add_parser("agent", help="run one agent alone (see python -m agent --help)", add_help=False)
    agent.add_argument("rest", nargs=argparse.REMAINDER)
    agent.set_defaults(handler=_cmd_agent)

    deploy = sub.add_parser("deploy", help="plan a secured multi-host deployment", description="Deployments.")
    deploy_sub = deploy.add_subparsers(dest="deploy_command", metavar="COMMAND", required=True)
    plan = deploy_sub.add_parser(
        "plan",
        help="TLS certificates, credentials and access control for every host of a host map",
        description=(
            "From a host map (YAML: run id, team size, hosts with their address, port, agents and "
            "the sim), write per host: its router's Zenoh config (mutual TLS, user/password "
            "dictionary, access control) and one config, certificate and password per process."
        ),
    )
    plan.add_argument("hostmap", type=Path, help="host map YAML (see deploy/hosts.example.yaml)")
    plan.add_argument("--out", required=True, type=Path, help="folder to write (one subfolder per host)")
    plan.add_argument(
        "--root", type=Path, default=None, help="where --out will lie on the hosts (default: --out here)"
    )
    plan.add_argument("--overwrite", action="store_true", help="write into a folder that is not empty")
    plan.set_defaults(handler=_cmd_deploy_plan)
    denials = deploy_sub.add_parser(
        "denials",
        help="what a router's access control refused, per identity, message and key",
        description=(
            "Read a router log written with RUST_LOG=zenoh::net::routing::interceptor::access_control=trace "
            "and count the messages its access control refused (what each member tried to send)."
        ),
    )
    denials.add_argument("log", type=Path, help="the router's log")
    denials.add_argument("--json", action="store_true", help="print the counts as JSON")
    denials.set_defaults(handler=_cmd_deploy_denials)
    worker_key = deploy_sub.add_parser(
        "worker-key",
        help="the message key of one coordinator worker, derived from the coordinator's",
        description=(
            "Write worker W's own key (derived from the coordinator's, which swarm train keeps in "
            "OUT/coordinator/coordinator.key): a remote swarm worker --worker-id W needs it in "
            "--key-file, and holds no other worker's."
        ),
    )
    worker_key.add_argument("coordinator_key", type=Path, help="the coordinator's key file")
    worker_key.add_argument("worker", help="the worker's id")
    worker_key.add_argument("--out", required=True, type=Path, help="the worker's key file to write")
    worker_key.set_defaults(handler=_cmd_deploy_worker_key)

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
    worker.add_argument("--logs", type=Path, default=None, help="folder for the sim's and agents' logs")
    add_zenoh_arguments(worker)
    from swarm_runtime.comm.auth import add_key_argument

    add_key_argument(worker)
    worker.set_defaults(handler=_cmd_worker)

    dataset = sub.add_parser(
        "dataset",
        help="generate an expert dataset",
        description="Roll out the task's expert and save the trajectories (70/10/20 split) to one file.",
    )
    dataset.add_argument("task", choices=_task_names(), help="task")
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
    train.add_argument(
        "--collector",
        choices=["local", "zenoh"],
        default="local",
        help="DAgger rollouts in this process (local) or as episodes on worker swarms over Zenoh (zenoh)",
    )
    train.add_argument(
        "--workers", type=int, default=None, help="zenoh: local workers to start (default 1; 0: remote only)"
    )
    train.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh: the coordinator's router listens here (default a free port on 127.0.0.1)",
    )
    train.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh: use the router at ENDPOINT instead of starting one",
    )
    train.add_argument("--run-id", default=None, help="zenoh: the run id workers join (default from --out)")
    train.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="zenoh: a Zenoh JSON5 file (TLS, credentials, ACL) for the router, workers and coordinator",
    )
    train.add_argument(
        "--key-file",
        type=Path,
        default=None,
        metavar="FILE",
        help=(
            "zenoh: the coordinator's message key (swarm deploy plan writes it); default: "
            "OUT/coordinator/coordinator.key, made on first use"
        ),
    )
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
        help="model to evaluate (repeatable); NAME defaults to the file's stem; files given the same "
        "NAME (or a quoted glob) are seeds of one model, pooled and compared as one",
    )
    ev.add_argument("--agents", action="append", type=int, metavar="N", help="team size (repeatable)")
    ev.add_argument(
        "--range", action="append", type=float, metavar="R", help="communication range in m (repeatable)"
    )
    ev.add_argument(
        "--delayed", action="store_true", help="unit-delayed communication (default instantaneous)"
    )
    ev.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change a task config field in the --agents × --range conditions (repeatable), e.g. "
        "--set time_step=0.05; the task's config lists the fields",
    )
    ev.add_argument(
        "--metric",
        action="append",
        default=[],
        metavar="NAME",
        help="also summarise and compare this per-trajectory metric (a column of results.csv) beside "
        "the task's headline ones (repeatable), e.g. --metric min_distance",
    )
    ev.add_argument("--trajectories", type=int, default=40, help="trajectories per condition")
    ev.add_argument("--seed", type=int, default=0, help="seed of the initial states")
    ev.add_argument(
        "--support", default=None, help="evaluate the models on this support instead of their own"
    )
    ev.add_argument(
        "--suite",
        action="append",
        default=[],
        metavar="NAME",
        help="add one of the paper's sets the task declares (an unknown NAME lists them)",
    )
    ev.add_argument(
        "--workers",
        type=int,
        default=1,
        help="conditions evaluated at a time, one process each (the same results as one)",
    )
    ev.add_argument(
        "--set-only",
        dest="sets",
        action="append",
        default=[],
        metavar="SET",
        help="of the --suite conditions, keep only this set (repeatable; an unknown SET lists them)",
    )
    ev.add_argument(
        "--animate", action="store_true", help="also write trajectories.gif, the first condition's runs"
    )
    ev.add_argument("--no-measure", action="store_true", help="skip measuring contraction and memory")
    ev.add_argument(
        "--measure-trajectories", type=int, default=10, help="expert trajectories for the measurements"
    )
    ev.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: torch's, every core; 1 when other work shares the cores)",
    )
    ev.add_argument(
        "--out",
        required=True,
        type=Path,
        help="output folder; its parts/ keeps each finished job, so rerunning the same command "
        "resumes an interrupted evaluation (delete parts/ to recompute)",
    )
    ev.add_argument("--json", action="store_true", help="also print the summary JSON to stdout")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(handler=_cmd_eval)

    sweep = sub.add_parser(
        "sweep",
        help="delay × drop × team size grid for several controllers (heatmaps)",
        description=(
            "Run every --model over agents × range × latency × jitter × drop on the same initial states "
            "and link seeds (paired), with the centralized delayed model (--engine batched) or real agent "
            "processes in lockstep (--engine runtime); resumable (finished cells are kept in OUT/cells); "
            "writes results.csv, summary.json and heatmaps of the failure rate and the median error."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sweep.add_argument("task", choices=_task_names(), help="task")
    sweep.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="[NAME=]FILE",
        help="controller (repeatable); files given the same NAME (or a quoted glob) are its seeds, "
        "pooled in the cells and averaged per trajectory in the paired tests",
    )
    sweep.add_argument("--agents", type=int, nargs="+", default=[10], metavar="N", help="team sizes")
    sweep.add_argument(
        "--range", type=float, nargs="+", default=None, metavar="R", help="ranges [m] (default: the task's)"
    )
    sweep.add_argument(
        "--latency",
        type=parse_duration_ms,
        nargs="+",
        default=[0.0, 10.0, 30.0, 50.0],
        metavar="D",
        help="latencies, e.g. 0ms 30ms",
    )
    sweep.add_argument(
        "--jitter", type=parse_duration_ms, nargs="+", default=[0.0], metavar="D", help="jitters (±)"
    )
    sweep.add_argument(
        "--drop", type=float, nargs="+", default=[0.0, 0.1, 0.3], metavar="P", help="drop probabilities"
    )
    sweep.add_argument("--trajectories", type=int, default=10, help="trajectories per cell")
    sweep.add_argument(
        "--steps", type=int, default=None, help="steps per trajectory (default: the task's horizon)"
    )
    sweep.add_argument(
        "--engine", choices=["batched", "runtime"], default="batched", help="how cells are computed"
    )
    sweep.add_argument("--workers", type=int, default=1, help="runtime engine: runs at a time")
    sweep.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="runtime engine: a Zenoh JSON5 file (TLS, credentials) for every run's router, sim and agents",
    )
    sweep.add_argument(
        "--transport",
        choices=["tcp", "tls"],
        default="tcp",
        help="runtime engine: each run's router listens on TRANSPORT/127.0.0.1:<free port> (tls: TLS config)",
    )
    sweep.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: torch's, every core; 1 when other work shares the cores)",
    )
    sweep.add_argument("--seed", type=int, default=0, help="seed of the initial states and link decisions")
    sweep.add_argument("--out", required=True, type=Path, help="output folder (reused cells are kept there)")
    sweep.add_argument("--json", action="store_true", help="print the summary as JSON")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    add_link_arguments(sweep)
    sweep.set_defaults(handler=_cmd_sweep)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``swarm``; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # `swarm sim …` and `swarm agent …` are the process entry points themselves: hand them
    # every argument, --help included.
    if argv and argv[0] in ("sim", "agent"):
        if argv[0] == "sim":
            from sim_server.main import main as process_main
        else:
            from agent.main import main as process_main
        return process_main(argv[1:])
    from swarm_runtime.lifeline import watch_parent

    # Started by a swarm process that recorded itself (a coordinator's worker, a campaign's
    # training): end with it, even if it is killed.
    watch_parent()
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        target = _chosen_parser(parser, argv)
        target.error(unrecognized_message(target, extra))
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
