"""What commands share beyond argparse: the one-line user error, configs built from options,
model files checked against a task."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


class CommandFailed(Exception):
    """A command that cannot go on for a reason other than its input: printed as one line, with
    its own exit code (exit_codes.py; e.g. NOT_READY for a host that never answered)."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def validation_line(exc: Exception) -> str:
    """One line naming the field and the reason of a pydantic error."""
    from pydantic import ValidationError

    from swarm_runtime.config import validation_problems

    if isinstance(exc, ValidationError):
        return validation_problems(exc)
    return str(exc).splitlines()[-1]


def task_model(task: Any, path: Path | str) -> Any:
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


def parse_model_option(option: str) -> tuple[str, Path]:
    name, sep, path = option.partition("=")
    if sep:
        return name, Path(path)
    return Path(option).stem, Path(option)


def model_files(option: str) -> tuple[str, list[Path]]:
    """``[NAME=]FILE`` where FILE may be a glob (quoted): every match is a seed of NAME."""
    import glob

    name, path = parse_model_option(option)
    if any(ch in str(path) for ch in "*?["):
        matches = sorted(Path(p) for p in glob.glob(str(path)))
        if not matches:
            raise CliError(f"--model {option}: no file matches {path}")
        return name, matches
    return name, [path]


def check_threads(threads: int | None) -> None:
    if threads is not None and threads < 1:
        raise CliError(f"--threads must be at least 1, got {threads}")


def set_torch_threads(threads: int | None) -> None:
    """Apply ``--threads``: torch's default uses every core, which thrashes when other work shares them."""
    check_threads(threads)
    if threads is None:
        return
    import torch

    torch.set_num_threads(threads)


def with_settings(config: Any, settings: dict[str, Any]) -> Any:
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
        raise CliError(f"--set: {validation_line(exc)}") from None


def task_settings(options: list[str]) -> dict[str, Any]:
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


def existing_zenoh_config(path: Path | None) -> Path | None:
    """``--zenoh-config`` checked here, so a typo is one line, not a child's failure."""
    if path is not None and not path.is_file():
        raise CliError(f"--zenoh-config {path}: no such file")
    return None if path is None else path.resolve()


def default_of(model: Any, field: str) -> Any:
    """The default of ``model``'s ``field``: a CLI option that sets a config field has the field's
    own default, so the two cannot drift apart (``tests/unit/test_cli_defaults.py``)."""
    default = model.model_fields[field].get_default(call_default_factory=True)
    return getattr(default, "value", default)  # an enum's option takes its value


def clock_of(args: argparse.Namespace) -> str:
    """``swarm run``'s clock: ``--clock``, else the deprecated ``--mode`` (with a warning), else lockstep."""
    if args.mode_deprecated is not None:
        print(
            "swarm run: warning: --mode is deprecated here (it names Zenoh's session mode on sim, agent "
            "and router); use --clock",
            file=sys.stderr,
        )
        if args.clock is not None and args.clock != args.mode_deprecated:
            raise CliError(f"--clock {args.clock} and --mode {args.mode_deprecated} disagree")
    return str(args.clock or args.mode_deprecated or "lockstep")
