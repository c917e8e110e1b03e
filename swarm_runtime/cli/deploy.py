"""``swarm deploy plan|denials|worker-key|check``: secured multi-host deployments."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.cli.common import CliError


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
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
    plan.set_defaults(handler=_plan)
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
    denials.set_defaults(handler=_denials)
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
    worker_key.set_defaults(handler=_worker_key)
    host = deploy_sub.add_parser(
        "host-key",
        help="the key of one host daemon (swarm host), derived from a launcher's",
        description=(
            "Write host H's own key, derived from the launcher's key LAUNCHER_KEY (created if it does "
            "not exist yet): `swarm host --name H --key-file OUT` needs it, `swarm run --hosts "
            "--launcher-key LAUNCHER_KEY` derives it again; a host holds no other host's key."
        ),
    )
    host.add_argument("launcher_key", type=Path, help="the launcher's key file (created when missing)")
    host.add_argument("host", help="the host's name in the host map")
    host.add_argument("--out", required=True, type=Path, help="the host's key file to write")
    host.set_defaults(handler=_host_key)
    check = deploy_sub.add_parser(
        "check",
        help="print a host folder's run id, refusing a run config of another run",
        description=(
            "Read HOST_DIR/host.json of a plan and print its run id; with RUN_YAML, also validate "
            "the run config and refuse (exit 2) one whose run_id is not the plan's: the plan's "
            "access control would refuse every process of it, silently."
        ),
    )
    check.add_argument("host_dir", type=Path, help="this host's folder of the plan (plan/a)")
    check.add_argument("run_yaml", type=Path, nargs="?", default=None, help="the run config to start")
    check.set_defaults(handler=_check)


def _plan(args: argparse.Namespace) -> int:
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.deploy.plan import HostMap, write_plan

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
    return exit_codes.OK


def _denials(args: argparse.Namespace) -> int:
    from swarm_runtime.deploy.plan import DENIAL_LOG, count_denials

    if not args.log.is_file():
        raise CliError(f"{args.log}: no such file")
    text = args.log.read_text(errors="replace")
    found = count_denials(text)
    if args.json:
        rows = [{"identity": i, "message": m, "key": k, "count": n} for (i, m, k), n in sorted(found.items())]
        print(json.dumps(rows))
        return exit_codes.OK
    if not found:
        logged = "access_control" in text
        print("no refusals" + ("" if logged else f" (was the router started with RUST_LOG={DENIAL_LOG}?)"))
    for (identity, message, key), count in sorted(found.items()):
        print(f"{count:6d}  {identity}: {message} on {key}")
    return exit_codes.OK


def _worker_key(args: argparse.Namespace) -> int:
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
    return exit_codes.OK


def _host_key(args: argparse.Namespace) -> int:
    from swarm_runtime.comm.auth import Key, host_key, read_key_file, write_key_file
    from swarm_runtime.comm.keys import check_worker_id

    try:
        check_worker_id(args.host)
        if not args.launcher_key.exists():
            write_key_file(args.launcher_key, Key.generate())
            print(f"{args.launcher_key}: a new launcher key (keep it on the launching machine only)")
        write_key_file(args.out, host_key(read_key_file(args.launcher_key), args.host))
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
    print(f"{args.out}: the key of host {args.host} (swarm host --name {args.host} --key-file {args.out})")
    return exit_codes.OK


def _check(args: argparse.Namespace) -> int:
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.run_config import RunConfig

    host_file = args.host_dir / "host.json"
    try:
        run_id = json.loads(host_file.read_text())["run_id"]
    except (OSError, ValueError, KeyError, TypeError):
        raise CliError(f"{args.host_dir}: not a host folder of a plan (no readable host.json)") from None
    if args.run_yaml is not None:
        try:
            config = load_yaml_config(args.run_yaml, RunConfig)
        except ConfigError as exc:
            raise CliError(str(exc)) from exc
        if config.run_id != run_id:
            raise CliError(
                f"{args.run_yaml} has run_id {config.run_id!r} but the plan is for {run_id!r}: its "
                "access control would refuse every process (set run_id, or plan for this run)"
            )
    print(run_id)
    return exit_codes.OK


_ACTIONS = {"plan": _plan, "denials": _denials, "worker-key": _worker_key, "check": _check}


def run(args: argparse.Namespace) -> int:
    """``swarm deploy ACTION``."""
    return _ACTIONS[args.deploy_command](args)
