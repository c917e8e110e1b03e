"""``swarm router``: a Zenoh router in a Python session."""

from __future__ import annotations

import argparse
from typing import Any

from swarm_runtime.cli.common import CliError


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    router = sub.add_parser(
        "router",
        help="run a Zenoh router (a Python session in router mode)",
        description="A Zenoh router for agents on this or other hosts; prints READY when listening.",
    )
    from swarm_runtime.comm.session import add_zenoh_arguments

    add_zenoh_arguments(router, default_mode="router")
    router.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Run the router until STOP or a signal."""
    from swarm_runtime.comm.router import run_router
    from swarm_runtime.comm.session import ZenohSetupError, options_from_args

    try:
        return run_router(options_from_args(args))
    except ZenohSetupError as exc:
        raise CliError(str(exc)) from exc
