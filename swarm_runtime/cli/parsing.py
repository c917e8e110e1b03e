"""argparse pieces every command shares: the help formatter, no abbreviated flags, the
closest-flag hint, value types."""

from __future__ import annotations

import argparse
from collections.abc import Sequence


class Help(argparse.ArgumentDefaultsHelpFormatter):
    """Every --help shows defaults, except where the text already says it or there is none."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "default" in text or default in (None, False, argparse.SUPPRESS) or default == []:
            return text
        return super()._get_help_string(action) or text


class Parser(argparse.ArgumentParser):
    """No abbreviated flags (``--agent 3`` is not ``--agents``, ``--mode`` not ``--model``)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", Help)
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]


def chosen_parser(parser: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.ArgumentParser:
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


def non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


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


def task_names() -> list[str]:
    from swarm_runtime.tasks import task_names

    return task_names()


def default_task() -> str:
    from swarm_runtime.tasks import DEFAULT_TASK

    return DEFAULT_TASK


def endpoint_text(text: str) -> str:
    """A Zenoh endpoint (``PROTOCOL/HOST:PORT``), checked as a router would need it."""
    from swarm_runtime.comm.session import ZenohSetupError, check_endpoint

    try:
        check_endpoint(text)
    except ZenohSetupError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def port_number(text: str) -> int:
    """A TCP port, 0 … 65535 (0: any free one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0 … 65535, got {value}")
    return value
