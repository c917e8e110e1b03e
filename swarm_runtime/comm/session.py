"""Zenoh sessions from the shared command-line flags, always closed, scouting off.

Every process command takes the same flags, as zenoh-python's examples do:
``--mode {peer,client,router}``, ``--connect ENDPOINT`` (repeatable),
``--listen ENDPOINT`` (repeatable) and ``--zenoh-config FILE`` (a standard Zenoh
JSON5 config, applied first so the flags override it). Multicast and gossip
scouting are off unless that file turns them on: we connect explicitly, to
``tcp/127.0.0.1:<port>`` endpoints on one machine or router endpoints across hosts.
Shared memory is off too, unless that file says otherwise (see :func:`build_config`).
"""

from __future__ import annotations

import argparse
import json
import re
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import zenoh


@dataclass(frozen=True)
class ZenohOptions:
    """How a process joins the Zenoh network."""

    mode: str = "client"
    connect: Sequence[str] = field(default_factory=tuple)
    listen: Sequence[str] = field(default_factory=tuple)
    config_file: Path | None = None

    def to_args(self) -> list[str]:
        """The same options as command-line flags, for starting a child process."""
        args = ["--mode", self.mode]
        for endpoint in self.connect:
            args += ["--connect", endpoint]
        for endpoint in self.listen:
            args += ["--listen", endpoint]
        if self.config_file is not None:
            args += ["--zenoh-config", str(self.config_file)]
        return args


def add_zenoh_arguments(parser: argparse.ArgumentParser, default_mode: str = "client") -> None:
    """Add the shared ``--mode/--connect/--listen/--zenoh-config`` flags."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default=default_mode,
        help=f"zenoh session mode (default {default_mode})",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a Zenoh JSON5 config file, applied before the flags above",
    )


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    """The :class:`ZenohOptions` given by :func:`add_zenoh_arguments` flags; a malformed endpoint is
    a :class:`ZenohSetupError` naming it."""
    for endpoint in (*args.connect, *args.listen):
        check_endpoint(endpoint)
    return ZenohOptions(
        mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen), config_file=args.zenoh_config
    )


NETWORK_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")
"""Endpoint protocols whose address is HOST:PORT."""

OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
"""Zenoh's other endpoint protocols, whose addresses it checks itself."""


def check_endpoint(endpoint: str) -> None:
    """``PROTOCOL/HOST:PORT`` (``unixsock-stream/PATH``), else a :class:`ZenohSetupError` that says
    what is wrong: Zenoh itself checks only the ``PROTOCOL/ADDRESS`` form, and a router given
    ``tcp/HOST:99999`` never listens, which a launcher sees only as a silent timeout."""
    protocol, slash, address = endpoint.partition("/")
    address = address.split("?")[0].split("#")[0]
    example = "e.g. tcp/127.0.0.1:7447"
    if not slash or not protocol or not address:
        raise ZenohSetupError(f"{endpoint!r} is not a Zenoh endpoint ({example})")
    if protocol not in NETWORK_PROTOCOLS:
        if protocol in OTHER_PROTOCOLS:
            return  # a path or a device: Zenoh checks it
        known = ", ".join((*NETWORK_PROTOCOLS, *OTHER_PROTOCOLS))
        raise ZenohSetupError(f"{endpoint!r}: unknown protocol {protocol!r} (known: {known})")
    host, colon, port = address.rpartition(":")
    if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ZenohSetupError(f"{endpoint!r}: the address must be HOST:PORT, a port 0 … 65535 ({example})")


class ZenohSetupError(ValueError):
    """A Zenoh config, endpoint or connection could not be used; the message is one line."""

    def __init__(self, message: str, unreachable: bool = False) -> None:
        super().__init__(message)
        self.unreachable = unreachable
        """True when the config was fine but no router could be reached (exit 3, not 2)."""

    @property
    def exit_code(self) -> int:
        """NOT_READY when no router could be reached, else BAD_INPUT (the config or endpoint)."""
        from swarm_runtime import exit_codes

        return exit_codes.NOT_READY if self.unreachable else exit_codes.BAD_INPUT


def _first_line(error: Exception) -> str:
    """Zenoh's errors carry a Rust location and a debug dump: keep the human part."""
    text = str(error) or type(error).__name__
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    # a JSON5 parse error: "--> line:col", the source, "= expected …"
    where = next((line[3:].strip() for line in lines if line.startswith("-->")), None)
    what = next((line[1:].strip() for line in lines if line.startswith("=")), None)
    if where and what:
        text = f"{what.split(' at /')[0]} (line:column {where})"
    else:
        text = lines[0] if lines else text
        if 'msg: "' in text:
            text = text.split('msg: "', 1)[1].split('", location')[0]
        text = text.split(" at /")[0]
    return text.strip()


LINK_LEASE_MS = 30_000
"""Zenoh link lease of every session, unless its config file sets one (Zenoh's default: 10 s)."""

INTEREST_TIMEOUT_MS = 30_000
"""How long a session waits for the answers to its interests (Zenoh's default: 10 s)."""


def build_config(options: ZenohOptions) -> zenoh.Config:
    """A Zenoh config: the file (if any), then mode and endpoints, scouting off by default."""
    try:
        return _build_config(options)
    except ZenohSetupError:
        raise
    except Exception as exc:  # zenoh raises ZError with a Rust debug dump for every mistake
        raise ZenohSetupError(f"bad Zenoh settings: {_first_line(exc)}") from None


def _build_config(options: ZenohOptions) -> zenoh.Config:
    if options.config_file is not None:
        if not options.config_file.is_file():
            raise ZenohSetupError(f"zenoh config {options.config_file}: no such file")
        try:
            config = zenoh.Config.from_file(str(options.config_file))
        except Exception as exc:
            raise ZenohSetupError(f"zenoh config {options.config_file}: {_first_line(exc)}") from None
        file_text = options.config_file.read_text()
    else:
        config = zenoh.Config()
        file_text = ""
    if "multicast" not in file_text:
        config.insert_json5("scouting/multicast/enabled", "false")
    if "gossip" not in file_text:
        config.insert_json5("scouting/gossip/enabled", "false")
    if "shared_memory" not in file_text:
        # Zenoh 1.x moves every message over 3 KB between processes of one host into a
        # shared-memory pool (16 MiB per process). A swarm's aggregates (3.6 KB each, N² per
        # step) exhaust it from about 60 agents on: the router then stalls for seconds,
        # leases expire and healthy agents are reported lost. Over TCP on loopback the same
        # runs go 3x faster and lose nobody (docs/runtime.md, "Transport settings").
        config.insert_json5("transport/shared_memory/enabled", "false")
    if options.mode == "router" and "accept_pending" not in file_text:
        # A swarm's agents connect all at once. Past Zenoh's default of 100 handshakes in progress
        # a router refuses the rest, and at 250 agents on two cores 18 exited with "Unable to
        # connect" (docs/performance.md, "Scaling, footprint, realtime").
        config.insert_json5("transport/unicast/accept_pending", "1000")
    if options.mode == "router" and not options.connect and not {"connect", "delay"} & set(_words(file_text)):
        # Zenoh's open returns after its scouting delay, the time a router gives itself to
        # connect to the routers it was told of. A router told of none (and scouting nothing:
        # multicast is off) waits for nothing, and every local run starts with one.
        config.insert_json5("scouting/delay", "0")
    if "lease" not in file_text:
        # At 250 agents on two cores, the first step's burst of publisher declarations kept the
        # router from sending keep-alives for longer than Zenoh's default lease (10 s). The
        # agents closed and reopened their links, the sim saw them lost, and a few stayed deaf.
        # A crashed process still goes at once (its TCP link closes); only a silent link waits
        # for the lease (docs/runtime.md, "Why agents are lost at 250").
        config.insert_json5("transport/link/tx/lease", str(LINK_LEASE_MS))
    if "interests" not in file_text:
        # The same burst: a router that answers a publisher's interest after Zenoh's 10 s leaves
        # the discovery possibly incomplete ("Didn't receive DeclareFinal").
        config.insert_json5("routing/interests/timeout", str(INTEREST_TIMEOUT_MS))
    config.insert_json5("mode", json.dumps(options.mode))
    if options.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(options.connect)))
    if options.listen:
        config.insert_json5("listen/endpoints", json.dumps(list(options.listen)))
    elif options.mode != "router":
        # A client or peer listens nowhere unless asked: no stray open ports.
        config.insert_json5("listen/endpoints", "[]")
    return config


def _words(text: str) -> list[str]:
    """The identifiers in a JSON5 text (its keys among them)."""
    return re.findall(r"[A-Za-z_]+", text)


RETRY_PERIOD_S = 1.0
"""How often :func:`open_session` tries again while it waits for a router to listen."""


@contextmanager
def open_session(options: ZenohOptions, retry_s: float = 0.0) -> Iterator[zenoh.Session]:
    """``with open_session(opts) as session``: the session is closed on every exit path.

    A session left open hangs the interpreter at exit, so nothing may hold one
    outside such a block. Zenoh's own log goes to stdout when ``RUST_LOG`` asks for it
    (Zenoh's convention, e.g. ``RUST_LOG=zenoh_transport=debug``); silent otherwise.
    ``retry_s``: how long to keep trying while no router is reachable (a daemon started before
    the router it connects to); 0 tries once.
    """
    zenoh.try_init_log_from_env()
    config = build_config(options)  # a bad config fails here, at once, not after the retries
    deadline = time.monotonic() + retry_s
    while True:
        try:
            session = zenoh.open(config)
            break
        except Exception as exc:
            if time.monotonic() < deadline:
                time.sleep(RETRY_PERIOD_S)
                config = build_config(options)  # a fresh one: zenoh.open may take it over
                continue
            where = ", ".join([*options.connect, *options.listen]) or "the configured endpoints"
            raise ZenohSetupError(
                f"cannot open a Zenoh session on {where}: {_first_line(exc)}", True
            ) from None
    try:
        yield session
    finally:
        session.close()


def data_publisher(
    session: zenoh.Session, key: str, lossless: bool, control_loop: bool = False
) -> zenoh.Publisher:
    """A publisher for per-step data: batched by Zenoh; blocking when ``lossless``.

    Zenoh's default congestion control drops samples when its queue is full. A lockstep
    run must not lose data silently (it would stall until a timeout), so it blocks; a
    realtime run drops aggregates, like a radio, and the receiver counts what is missing.
    ``control_loop`` traffic (observations, actions: the simulator's own, not radio) goes at
    interactive priority, in Zenoh's own queue ahead of the bulk aggregates, so a burst of
    aggregates cannot delay or drop what closes the loop.

    Not ``express``: an express sample is written out on its own (about 45 µs of the
    sender's CPU per put, and one write per sample in the router), while batching lets
    Zenoh put the burst of one step into few TCP writes. Lockstep runs at N = 10 / 50 went
    from 48 / 4.0 to 60 / 6.2 steps/s on a 2-core machine (docs/runtime.md, "Transport settings").
    """
    control = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
    priority = zenoh.Priority.INTERACTIVE_HIGH if control_loop else zenoh.Priority.DATA
    return session.declare_publisher(key, congestion_control=control, priority=priority, express=False)


def token_alive(session: zenoh.Session, key: str, timeout: float) -> bool:
    """Whether a liveliness token on ``key`` exists now, asked of the network.

    A liveliness subscriber reports a token gone whenever its owner's session to the router
    drops, also when the owner lives on and reconnects (a link that stalled past its lease,
    a brief partition between hosts); callers confirm a loss with this query before acting.
    """
    return any(reply.ok is not None for reply in session.liveliness().get(key, timeout=timeout))
