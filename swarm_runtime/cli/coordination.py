"""The options and set-up shared by the commands that hand their long jobs to worker swarms
(``swarm train`` for DAgger rollouts, ``swarm sweep --engine runtime`` for trajectories):
``--collector zenoh`` with a coordinator, its router, local workers and remote ones."""

from __future__ import annotations

import argparse
import contextlib
import hashlib
from pathlib import Path
from typing import Any

from swarm_runtime.cli.common import CliError, existing_zenoh_config


def add_coordinator_arguments(parser: argparse.ArgumentParser, jobs: str, zenoh_config: bool = False) -> None:
    """``--collector``, ``--listen``, ``--connect``, ``--run-id`` and ``--key-file`` (and
    ``--zenoh-config`` with ``zenoh_config``); ``jobs`` names what the workers run ("DAgger
    rollouts"). ``--workers`` is each command's own (it means something without a coordinator)."""
    parser.add_argument(
        "--collector",
        choices=["local", "zenoh"],
        default="local",
        help=f"{jobs} in this process (local) or as jobs for workers over Zenoh (zenoh: swarm worker)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh: the coordinator's router listens here (default a free port on 127.0.0.1)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh: use the router at ENDPOINT instead of starting one",
    )
    parser.add_argument("--run-id", default=None, help="zenoh: the run id workers join (default from --out)")
    parser.add_argument(
        "--key-file",
        type=Path,
        default=None,
        metavar="FILE",
        help=(
            "zenoh: the coordinator's message key (swarm deploy plan writes it); default: "
            "OUT/coordinator/coordinator.key, made on first use"
        ),
    )
    parser.add_argument(
        "--hosts",
        type=Path,
        default=None,
        metavar="HOSTMAP",
        help=(
            "zenoh: also start the workers a host map names (its hosts' `workers:`) on their `swarm "
            "host` daemons; needs --listen and --launcher-key (docs/deploy.md)"
        ),
    )
    parser.add_argument(
        "--launcher-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="with --hosts: the hosts' keys' root (swarm deploy host-key)",
    )
    parser.add_argument(
        "--hosts-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="with --hosts: how long to wait for each host's daemon to answer (60)",
    )
    if zenoh_config:
        parser.add_argument(
            "--zenoh-config",
            type=Path,
            default=None,
            metavar="FILE",
            help="zenoh: a Zenoh JSON5 file (TLS, credentials, ACL) for the router, workers and coordinator",
        )


def coordinator_flags_given(args: argparse.Namespace) -> bool:
    """Whether any of the coordinator-only options was given."""
    return bool(
        args.listen or args.connect or args.run_id or args.key_file or args.hosts or args.launcher_key
    )


def check_collector(args: argparse.Namespace, extra: tuple[str, ...] = ()) -> bool:
    """Whether ``--collector zenoh`` was chosen; exit 2 when a coordinator-only option (or one
    of the command's ``extra`` ones, by attribute) is given without it."""
    coordinated = bool(args.collector == "zenoh")
    if not coordinated and (coordinator_flags_given(args) or any(getattr(args, e) for e in extra)):
        flags = [
            "--listen",
            "--connect",
            "--run-id",
            "--key-file",
            "--hosts",
            "--launcher-key",
            *(f"--{e.replace('_', '-')}" for e in extra),
        ]
        raise CliError(f"{', '.join(flags)} need --collector zenoh")
    return coordinated


def open_coordinator(
    args: argparse.Namespace,
    out: Path,
    workers: int,
    agents_max: int,
    prefix: str,
    stack: contextlib.ExitStack,
    compute: bool = False,
) -> Any:
    """A coordinator with ``workers`` local workers of ``agents_max`` agents (compute workers
    with ``compute``; and room for remote ones), open until ``stack`` closes; ``prefix`` starts
    its default run id (``train``)."""
    from swarm_runtime.cli.worker_hosts import read_worker_hosts, start_worker_hosts
    from swarm_runtime.comm.auth import Key, read_key_file, write_key_file
    from swarm_runtime.comm.keys import check_run_id
    from swarm_runtime.nodes.coordinator import local_coordinator

    if workers < 0:
        raise CliError(f"--workers must be 0 or more, got {workers}")
    hosts = read_worker_hosts(args, workers) if args.hosts is not None else None
    planned = hosts is not None and hosts.planned
    connect = list(hosts.connect) if hosts is not None and planned else args.connect
    if workers == 0 and not (args.listen or connect):
        raise CliError("--workers 0 needs --listen ENDPOINT (or --connect) for remote workers to reach")
    out = Path(out).resolve()
    # Derived from the folder, so a --resume keeps the run id that remote workers were given.
    run_id = (
        args.run_id
        or (hosts.run_id if hosts is not None else None)
        or f"{prefix}-" + hashlib.sha256(str(out).encode()).hexdigest()[:10]
    )
    try:
        check_run_id(run_id)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    # The coordinator's key: a plan's, or one kept in the run folder, so that a --resume keeps
    # the keys remote workers were given (they derive from it: swarm deploy worker-key).
    key_file = (hosts.coordinator_key if hosts is not None else None) or args.key_file
    key_file = key_file or out / "coordinator" / "coordinator.key"
    try:
        if key_file.is_file():
            key = read_key_file(key_file)
        elif args.key_file is not None or planned:
            raise CliError(f"--key-file {key_file}: no such file")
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
                agents_max=agents_max,
                logs=out / "coordinator",
                listen=args.listen,
                connect=connect,
                progress=not args.quiet,
                zenoh_config=(hosts.coordinator_config if hosts is not None else None)
                or existing_zenoh_config(args.zenoh_config),
                key=key,
                key_file=key_file,
                compute=compute,
            )
        )
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    if hosts is not None:
        start_worker_hosts(args, hosts, coordinator, out, agents_max, compute, stack)
    return coordinator
