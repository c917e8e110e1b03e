"""``swarm sim`` and ``swarm agent``: the process entry points, listed here for ``swarm --help``.

``app.main`` hands them every argument before parsing (their own ``--help`` included), so the
handler below only runs when a parser is used directly.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

NAMES = ("sim", "agent")
"""The commands that are whole processes with their own argument parsers."""


def register(sub: Any) -> None:
    """Add ``sim`` and ``agent`` to ``swarm``'s subcommands (for its help)."""
    sim = sub.add_parser(
        "sim", help="run the simulation server alone (see python -m sim_server --help)", add_help=False
    )
    sim.add_argument("rest", nargs=argparse.REMAINDER)
    sim.set_defaults(handler=run)
    agent = sub.add_parser("agent", help="run one agent alone (see python -m agent --help)", add_help=False)
    agent.add_argument("rest", nargs=argparse.REMAINDER)
    agent.set_defaults(handler=run)


def main(name: str, argv: Sequence[str]) -> int:
    """Run process ``name`` (one of ``NAMES``) with ``argv``; its exit code."""
    if name == "sim":
        from sim_server.main import main as process_main
    else:
        from agent.main import main as process_main
    return process_main(list(argv))


def run(args: argparse.Namespace) -> int:
    """The parsed form of ``swarm sim …`` / ``swarm agent …``."""
    return main(args.command, args.rest)
