"""``--hosts`` of ``swarm train``, ``eval`` and ``sweep``: the workers a host map or a secured plan
names, started on the hosts' ``swarm host`` daemons for the coordinator's life (docs/deploy.md,
"Workers on host daemons")."""

from __future__ import annotations

import argparse
import contextlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm_runtime.cli.common import CliError


@dataclass(frozen=True)
class WorkerHosts:
    """Where the workers run, and how the coordinator and the launcher reach them."""

    placements: list[Any]
    """Per host, the workers it starts (nodes/host_launcher.py ``Placement``)."""
    run_id: str
    """The host map's or the plan's run id: the coordinator's unless ``--run-id`` says otherwise."""
    launcher_key: Any
    launcher_zenoh: Any
    """The launcher's own connection (a plan's launcher credential); None: the coordinator's."""
    planned: bool
    """Under a plan every worker holds its own credential and key, and none is handed over."""
    connect: tuple[str, ...] = ()
    coordinator_config: Path | None = None
    coordinator_key: Path | None = None
    """Under a plan: the hub's router, and the coordinator's credential and message key there."""


def read_worker_hosts(args: argparse.Namespace, local_workers: int) -> WorkerHosts:
    """``--hosts``, checked against the other options (exit 2 when they do not fit)."""
    hosts = _planned(args, local_workers) if args.hosts.is_dir() else _mapped(args)
    named = [w for p in hosts.placements for w in p.workers]
    if not named:
        raise CliError(f"--hosts {args.hosts}: no host names a worker (`workers: [ID, …]`)")
    clash = sorted(set(named) & {f"local{k}" for k in range(local_workers)})
    if clash:
        raise CliError(f"--hosts {args.hosts}: {', '.join(clash)} is the id of a local worker; rename it")
    return hosts


def _mapped(args: argparse.Namespace) -> WorkerHosts:
    """A host map: unsecured transport; the launcher hands each worker its own key."""
    from swarm_runtime.comm.auth import read_key_file
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.deploy.plan import HostMap
    from swarm_runtime.nodes.host_launcher import placements_of

    if not args.listen or args.launcher_key is None:
        raise CliError("--hosts needs --listen ENDPOINT (where the hosts connect) and --launcher-key FILE")
    try:
        hostmap = load_yaml_config(args.hosts, HostMap)
        launcher_key = read_key_file(args.launcher_key)
    except ConfigError as exc:
        raise CliError(f"--hosts {exc}") from None
    except ValueError as exc:
        raise CliError(f"--launcher-key {exc}") from None
    return WorkerHosts(placements_of(hostmap), hostmap.run_id, launcher_key, None, planned=False)


def _planned(args: argparse.Namespace, local_workers: int) -> WorkerHosts:
    """A plan with daemons: the coordinator and the launcher log in to the hub's router with their
    own planned credentials and keys; each worker starts with its own."""
    from swarm_runtime.comm.auth import read_key_file
    from swarm_runtime.comm.session import ZenohOptions
    from swarm_runtime.nodes.host_launcher import planned_placements

    options = {
        "--listen": args.listen,
        "--connect": args.connect,
        "--key-file": args.key_file,
        "--zenoh-config": args.zenoh_config,
        "--launcher-key": args.launcher_key,
    }
    given = [flag for flag, value in options.items() if value]
    if given:
        raise CliError(f"--hosts PLAN gives the routers, credentials and keys: drop {', '.join(given)}")
    if local_workers:
        raise CliError("--hosts PLAN needs --workers 0: a local worker would have no credential of its own")
    plan = args.hosts.resolve()
    try:
        summary = json.loads((plan / "plan.json").read_text())
        hub_name = summary["hub"]
        hub = plan / hub_name
        if "coordinator" not in summary["hosts"][hub_name]["processes"]:
            raise ValueError(f"the coordinator must run on the hub, {hub_name}, where the launcher is")
        launcher_key = read_key_file(hub / "launcher.msgkey")
        placements = planned_placements(summary)
        endpoint = str(summary["hosts"][hub_name]["router"])
        run_id = str(summary["run_id"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CliError(f"--hosts {plan}: not a plan with daemons and workers ({exc})") from None
    if args.run_id not in (None, run_id):
        raise CliError(f"--run-id {args.run_id} is not the plan's run id, {run_id}")
    return WorkerHosts(
        placements,
        run_id,
        launcher_key,
        ZenohOptions(config_file=hub / "launcher.json5"),
        planned=True,
        connect=(endpoint,),
        coordinator_config=hub / "coordinator.json5",
        coordinator_key=hub / "coordinator.msgkey",
    )


def start_worker_hosts(
    args: argparse.Namespace,
    hosts: WorkerHosts,
    coordinator: Any,
    out: Path,
    agents_max: int,
    compute: bool,
    stack: contextlib.ExitStack,
) -> None:
    """Start the hosts' workers on their daemons for as long as ``stack`` is open; exit 3
    (:class:`~swarm_runtime.cli.common.CommandFailed`) when a daemon does not answer."""
    from swarm_runtime import exit_codes
    from swarm_runtime.cli.common import CommandFailed
    from swarm_runtime.nodes.host_launcher import HostsNotReady, HostWorkers

    workers = HostWorkers(
        hosts.placements,
        coordinator.run_id,
        hosts.launcher_key,
        hosts.launcher_zenoh or coordinator.zenoh,
        out / "coordinator" / "hosts",
        None if hosts.planned else coordinator.worker_key,
        compute,
        agents_max,
        ready_timeout_s=args.hosts_timeout,
        log_lines=not args.quiet,
    )
    try:
        stack.enter_context(workers)
    except HostsNotReady as exc:
        raise CommandFailed(exit_codes.NOT_READY, str(exc)) from None
