"""``swarm``'s entry point: the command table, the parser built from it, and the one place where
a user error becomes exit code 2.

Heavy imports (torch, zenoh, matplotlib) happen inside the command that needs them, so
``swarm --help`` and the certify path start fast. Exit codes: ``swarm_runtime/exit_codes.py``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from types import ModuleType

from swarm_runtime import exit_codes
from swarm_runtime.cli import (
    certify,
    dataset,
    demo,
    deploy,
    host,
    model,
    processes,
    replay,
    router,
    run,
    sweep,
    train,
    worker,
)
from swarm_runtime.cli import eval as eval_command
from swarm_runtime.cli.common import CliError, CommandFailed
from swarm_runtime.cli.parsing import Parser, chosen_parser, unrecognized_message

COMMANDS: tuple[ModuleType, ...] = (
    model,
    certify,
    demo,
    run,
    replay,
    router,
    processes,
    deploy,
    host,
    worker,
    dataset,
    train,
    eval_command,
    sweep,
)
"""Every command module, in ``swarm --help``'s order; each has ``register(sub)`` and ``run(args)``."""


def build_parser() -> Parser:
    """The full ``swarm`` argument parser (also used to document the CLI)."""
    parser = Parser(
        prog="swarm",
        description="Gated GNN swarm controllers: train, certify (ISS/δISS), evaluate and run over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=Parser)
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``swarm``; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # `swarm sim …` and `swarm agent …` are the process entry points themselves: hand them
    # every argument, --help included.
    if argv and argv[0] in processes.NAMES:
        return processes.main(argv[0], argv[1:])
    from swarm_runtime.supervise.lifeline import watch_parent

    # Started by a swarm process that recorded itself (a coordinator's worker, a campaign's
    # training): end with it, even if it is killed.
    watch_parent()
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    args.argv = tuple(argv)  # the words after `swarm`, for a report that records how it was made
    if extra:
        target = chosen_parser(parser, argv)
        target.error(unrecognized_message(target, extra))
    try:
        code: int = args.handler(args)
        sys.stdout.flush()  # a closed pipe shows here, not as a traceback at exit
    except BrokenPipeError:
        # `swarm … | head`: the reader left. Quiet, and the shell's code for a death by SIGPIPE.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return exit_codes.PIPE_CLOSED
    except CliError as exc:
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return exit_codes.BAD_INPUT
    except CommandFailed as exc:
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        print(f"swarm {args.command}: interrupted", file=sys.stderr)
        return exit_codes.INTERRUPTED
    return code
