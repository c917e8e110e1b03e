"""``swarm replay``: a recorded run's agents fed their inputs again, every send compared."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from swarm_runtime.cli.common import CliError


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    replay = sub.add_parser(
        "replay",
        help="replay a recorded run's agents and check every message bit for bit",
        description="Feed each agent's recorded inputs (swarm run --record) to a fresh protocol core "
        "with the recorded clock readings, in recorded order, and compare what it sends with what "
        "the agent sent. Exit code 8 names the first difference.",
    )
    replay.add_argument("run", type=Path, help="a run folder (or its run.mcap)")
    replay.add_argument("--agent", type=int, action="append", help="replay only this agent (repeatable)")
    replay.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Replay every (or each ``--agent``) agent; exit 8 at the first difference."""
    from swarm_runtime import exit_codes
    from swarm_runtime.outputs.recording import RUN_FILE
    from swarm_runtime.outputs.replay import replay_run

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
