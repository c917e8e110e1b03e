"""``swarm host``: the daemon that runs a launcher's processes on this machine; and the launcher's
side, ``swarm run --hosts HOSTMAP``, which places a run on such daemons (docs/deploy.md,
"One command, many hosts")."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from swarm_runtime.cli.common import CliError, existing_zenoh_config
from swarm_runtime.cli.parsing import endpoint_text
from swarm_runtime.run_config import RunConfig


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    parser = sub.add_parser(
        "host",
        help="wait for a launcher's runs and start their processes on this machine",
        description=(
            "A daemon per machine: it connects to the launcher's router (retrying until it listens), "
            "and starts the sim and agents a `swarm run --hosts` launch names for this host, sealed "
            "with this host's key (swarm deploy host-key); their logs and exit codes go back to the "
            "launcher. Ctrl-C or SIGTERM ends it and its processes."
        ),
    )
    parser.add_argument("--name", help="this host's name in the launcher's host map")
    parser.add_argument("--connect", type=endpoint_text, metavar="ENDPOINT",
                        help="the launcher's router (e.g. tcp/10.0.0.1:7447)")  # fmt: skip
    parser.add_argument("--key-file", type=Path, help="this host's key (swarm deploy host-key)")
    parser.add_argument("--plan-dir", type=Path, default=None, metavar="DIR",
                        help="secured instead: this host's folder of a plan with `daemons: true` (its "
                        "name, router, credentials and every process's; docs/deploy.md)")  # fmt: skip
    parser.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                        help="a Zenoh JSON5 file (TLS, credentials) for it and its processes")  # fmt: skip
    parser.add_argument("--workdir", type=Path, default=Path("runs/host"), help="where launches are kept")
    parser.add_argument("--connect-timeout", type=float, default=60.0, metavar="S",
                        help="how long to retry a router that does not listen yet")  # fmt: skip
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Serve launches until Ctrl-C or SIGTERM; the exit code."""
    from swarm_runtime.comm.auth import read_key_file
    from swarm_runtime.comm.keys import check_worker_id
    from swarm_runtime.comm.session import ZenohOptions
    from swarm_runtime.nodes.host import HostDaemon

    if args.plan_dir is not None:
        return _planned_daemon(args)
    if args.name is None or args.connect is None or args.key_file is None:
        raise CliError("give --name, --connect and --key-file, or --plan-dir")
    try:
        check_worker_id(args.name)
        key = read_key_file(args.key_file)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    zenoh = ZenohOptions(connect=(args.connect,), config_file=existing_zenoh_config(args.zenoh_config))
    return HostDaemon(args.name, zenoh, key, args.workdir, args.connect_timeout).run()


def _planned_daemon(args: argparse.Namespace) -> int:
    """``swarm host --plan-dir DIR``: name, router, config and key from the plan's host folder."""
    import json

    from swarm_runtime.comm.auth import read_key_file
    from swarm_runtime.comm.session import ZenohOptions
    from swarm_runtime.nodes.host import HostDaemon

    folder = args.plan_dir.resolve()
    try:
        name = str(json.loads((folder / "host.json").read_text())["host"])
        key = read_key_file(folder / f"host-{name}.msgkey")
    except (OSError, ValueError, KeyError) as exc:
        raise CliError(f"--plan-dir {folder}: not a host folder of a plan with daemons ({exc})") from None
    zenoh = ZenohOptions(config_file=folder / f"host-{name}.json5")
    return HostDaemon(name, zenoh, key, args.workdir, args.connect_timeout, plan=folder).run()


def add_hosts_arguments(parser: argparse.ArgumentParser) -> None:
    """``swarm run``'s options for a run on host daemons."""
    parser.add_argument("--hosts", type=Path, default=None, metavar="HOSTMAP",
                        help="run on the `swarm host` daemons a host map names (its sim and agents per "
                        "host; docs/deploy.md); needs --listen and --launcher-key")  # fmt: skip
    parser.add_argument("--launcher-key", type=Path, default=None, metavar="FILE",
                        help="with --hosts: the hosts' keys' root (swarm deploy host-key)")  # fmt: skip
    parser.add_argument("--hosts-timeout", type=float, default=60.0, metavar="S",
                        help="with --hosts: how long to wait for each host's daemon to answer")  # fmt: skip


def launch_config(args: argparse.Namespace) -> RunConfig | None:
    """The run config of a launch file (``--hosts FILE`` whose host map has a ``run:`` section),
    or None: the run is the command line's."""
    from swarm_runtime.cli.common import validation_line
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.deploy.plan import HostMap

    if args.hosts.is_dir():
        return None
    try:
        config = load_yaml_config(args.hosts, HostMap).run_config(args.hosts.resolve().parent)
    except ConfigError as exc:
        raise CliError(f"--hosts {exc}") from None
    except ValueError as exc:
        raise CliError(f"--hosts {args.hosts}: run: {validation_line(exc)}") from None
    if config is not None:
        print(f"swarm run: the run is {args.hosts}'s run: section (run options on the command line "
              "are not used)", file=sys.stderr)  # fmt: skip
    return config


def run_on_hosts(args: argparse.Namespace, config: RunConfig, out: Path) -> int:
    """``swarm run --hosts``: a router here, the run on the daemons, the run folder in ``out``."""
    import signal

    from swarm_runtime.comm.auth import read_key_file
    from swarm_runtime.comm.session import ZenohOptions
    from swarm_runtime.config import ConfigError, load_yaml_config
    from swarm_runtime.deploy.plan import HostMap
    from swarm_runtime.nodes.host_launcher import check_placements, placements_of, run_on_hosts
    from swarm_runtime.supervise.launcher import process_group, start_router
    from swarm_runtime.supervise.signals import raise_terminated

    if args.hosts.is_dir():
        return _run_on_planned_hosts(args, config, out)
    if args.listen is None or args.launcher_key is None:
        raise CliError("--hosts needs --listen ENDPOINT (where the hosts connect) and --launcher-key FILE")
    try:
        hostmap = load_yaml_config(args.hosts, HostMap)
        key = read_key_file(args.launcher_key)
        config = config.model_copy(update={"run_id": args.run_id or hostmap.run_id})
        placements = placements_of(hostmap)
        check_placements(placements, config.agents)
    except (ConfigError, ValueError) as exc:
        raise CliError(f"--hosts {args.hosts}: {exc}") from None
    zenoh_config = existing_zenoh_config(args.zenoh_config)
    here = args.listen.replace("0.0.0.0", "127.0.0.1")
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        with process_group() as group:
            out.mkdir(parents=True, exist_ok=True)
            start_router(group, args.listen, log_path=out / "router.log", zenoh_config=zenoh_config)
            zenoh = ZenohOptions(connect=(here,), config_file=zenoh_config)
            code = run_on_hosts(config, placements, key, out, zenoh, args.hosts_timeout)
    finally:
        signal.signal(signal.SIGTERM, previous)
    _summary(code, out, args.json)
    return code


def _summary(code: int, out: Path, json_output: bool) -> None:
    """The run's summary as ``swarm run`` prints it, from the run folder the sim's host sent."""
    from swarm_runtime.outputs.run_stats import MessageStats, RunMetrics
    from swarm_runtime.outputs.summary import print_run_summary

    metrics, messages = RunMetrics.read(out / "metrics.json"), MessageStats.read(out / "messages.json")
    print_run_summary(code, out, metrics, messages, json_output)


def _run_on_planned_hosts(args: argparse.Namespace, config: RunConfig, out: Path) -> int:
    """``swarm run --hosts PLAN``: the hub's daemon runs its router; the launcher logs in to it with
    the plan's credential and key and runs on the daemons the plan names."""
    import json
    import signal

    from swarm_runtime.comm.auth import read_key_file
    from swarm_runtime.comm.session import ZenohOptions
    from swarm_runtime.nodes.host_launcher import check_placements, planned_placements, run_on_hosts
    from swarm_runtime.supervise.signals import raise_terminated

    plan = args.hosts.resolve()
    try:
        summary = json.loads((plan / "plan.json").read_text())
        hub = plan / summary["hub"]
        key = read_key_file(hub / "launcher.msgkey")
        placements = planned_placements(summary)
        config = config.model_copy(update={"run_id": summary["run_id"]})
        check_placements(placements, config.agents)
    except (OSError, ValueError, KeyError) as exc:
        raise CliError(f"--hosts {plan}: not a plan with daemons ({exc})") from None
    from swarm_runtime.comm.session import ZenohSetupError

    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        zenoh = ZenohOptions(config_file=hub / "launcher.json5")
        code = run_on_hosts(config, placements, key, out, zenoh, args.hosts_timeout, secured=True)
    except ZenohSetupError as exc:
        print(f"swarm run: error: {exc} (is the hub's `swarm host --plan-dir` running?)", file=sys.stderr)
        code = exc.exit_code
    finally:
        signal.signal(signal.SIGTERM, previous)
    _summary(code, out, args.json)
    return code
