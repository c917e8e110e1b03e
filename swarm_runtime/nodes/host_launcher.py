"""``swarm run --hosts``'s Zenoh side: place a run's processes on host daemons and follow them.

For each host of the host map it waits for the daemon's token, asks for its nonce (the answer
sealed with the host's key, ``comm/auth.py`` ``host_key``), serves the model file to it (chunked,
hash-checked), and sends it a launch sealed with its key, carrying the nonce and only the message
keys of the processes it starts (encrypted for it). Then it prints every host's log lines and
exits as they come (taken only in sequence, from that host, for this launch: protocol/hosts.py)
and keeps them in ``OUT/logs/HOST_PROCESS.log``,
fetches the run folder from the sim's host once it is done, and returns the sim's exit code. A
host whose token goes before it is done ends the run (:data:`~swarm_runtime.exit_codes.HOST_LOST`,
the host named); Ctrl-C or SIGTERM stop every host's processes first.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import sys
import threading
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key, TeamKeys, host_key
from swarm_runtime.comm.blobs import BlobServer, BlobUnavailable, fetch_blob, sha256
from swarm_runtime.comm.keys import HostKeys
from swarm_runtime.comm.messages import (
    DecodeError,
    HostEventMsg,
    HostInfoMsg,
    HostLaunchMsg,
    HostStopMsg,
    decode,
    encode,
)
from swarm_runtime.comm.session import ZenohOptions, data_publisher, open_session
from swarm_runtime.nodes.inbox import Delivery, Inbox
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.protocol.hosts import LaunchEvents
from swarm_runtime.run_config import RunConfig
from swarm_runtime.supervise.signals import Terminated

RESULT_FETCH_TIMEOUT_S = 60.0
STOP_GRACE_S = 15.0
"""After a stop, how long the launcher waits for each host's ``done``."""


@dataclass(frozen=True)
class Placement:
    """What one host runs."""

    host: str
    sim: bool
    agents: tuple[int, ...]
    workers: tuple[str, ...] = ()
    """A coordinator's workers (``swarm worker``) to start there instead (HostWorkers)."""


@dataclass
class _Host:
    placement: Placement
    keys: HostKeys
    key: Key
    events: LaunchEvents | None = None
    publishers: dict[str, Any] = field(default_factory=dict)


def check_placements(placements: list[Placement], agents: int) -> None:
    """ValueError unless one host runs the sim and the agents 0 … ``agents`` − 1 run once each."""
    sims = [p.host for p in placements if p.sim]
    if len(sims) != 1:
        raise ValueError(f"exactly one host runs the sim, not {len(sims)} ({', '.join(sims) or 'none'})")
    placed = sorted(i for p in placements for i in p.agents)
    if placed != list(range(agents)):
        raise ValueError(f"the hosts must run agents 0 … {agents - 1} once each, not {placed}")
    names = [p.host for p in placements]
    if len(set(names)) != len(names):
        raise ValueError(f"a host is named twice: {names}")


def _info(session: Any, host: _Host, timeout: float) -> HostInfoMsg | None:
    """The daemon's sealed answer (its nonce), or None."""
    for reply in session.get(host.keys.info, timeout=timeout):
        if reply.ok is None:
            continue
        try:
            info = decode(host.key.open(host.keys.info, reply.ok.payload.to_bytes()), HostInfoMsg)
        except DecodeError:
            continue
        if info.host == host.placement.host:
            return info
    return None


def run_on_hosts(
    config: RunConfig,
    placements: list[Placement],
    launcher_key: Key,
    out: Path,
    zenoh: ZenohOptions,
    ready_timeout_s: float = 60.0,
    secured: bool = False,
) -> int:
    """Start the run on its hosts, follow it to its end, write the run folder to ``out``.

    ``secured``: under a plan, whose processes have their own credentials and keys; no key is
    handed to a host, and the hub's router (its daemon's) is retried until it listens."""
    check_placements(placements, config.agents)
    model = Path(config.model).read_bytes()
    digest = sha256(model)
    team = None if secured else TeamKeys(Key.generate())
    launch_id = config.run_id
    hosts = [_Host(p, HostKeys(p.host), host_key(launcher_key, p.host)) for p in placements]
    inbox = Inbox()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    code = exit_codes.FAILED
    with contextlib.ExitStack() as stack:
        session = stack.enter_context(open_session(zenoh, ready_timeout_s if secured else 0.0))
        for host in hosts:
            stack.callback(BlobServer(session, host.keys.model(launch_id), "model", model).close)
            _declare(session, host, launch_id, inbox, stack)
        try:
            for host in hosts:
                info = _wait_for(session, host, ready_timeout_s)
                if info is None:
                    print(f"swarm run: {_no_answer(host, ready_timeout_s)}", file=sys.stderr)
                    code = exit_codes.NOT_READY
                    _stop_all(hosts, "a host was not ready")
                    return code
                _launch(host, info, config, digest, team)
                print(f"swarm run: host {host.placement.host} ({info.machine}) launching", file=sys.stderr)
            code = _follow(hosts, inbox, logs)
        except (KeyboardInterrupt, Terminated) as exc:
            code = exit_codes.INTERRUPTED if isinstance(exc, KeyboardInterrupt) else exit_codes.TERMINATED
            _stop_all(hosts, "the launcher was stopped")
            _follow(hosts, inbox, logs, within_s=STOP_GRACE_S)
        sim_host = next(h for h in hosts if h.placement.sim)
        done = sim_host.events.done if sim_host.events is not None else None
        if done is not None and done.result_sha256 is not None:
            try:
                blob = fetch_blob(
                    session,
                    sim_host.keys.result(launch_id),
                    "result",
                    done.result_sha256,
                    RESULT_FETCH_TIMEOUT_S,
                )
                with zipfile.ZipFile(io.BytesIO(blob)) as archive:
                    archive.extractall(out)
            except (BlobUnavailable, zipfile.BadZipFile, OSError) as exc:
                print(f"swarm run: the run folder could not be fetched from {sim_host.placement.host}: {exc}",
                      file=sys.stderr)  # fmt: skip
    return code


def _declare(session: Any, host: _Host, launch_id: str, inbox: Inbox, stack: contextlib.ExitStack) -> None:
    """The launcher's token for ``host``, its subscriptions to the host's events and token, and
    its launch and stop publishers, undeclared when ``stack`` closes."""
    token = session.liveliness().declare_token(host.keys.launcher(launch_id))
    stack.callback(token.undeclare)
    sub = session.declare_subscriber(host.keys.events, inbox.sink(EventKind.HOST_EVENT))
    stack.callback(sub.undeclare)
    alive = session.liveliness().declare_subscriber(
        host.keys.alive, inbox.liveliness_sink(EventKind.HOST_ALIVE), history=True
    )
    stack.callback(alive.undeclare)
    host.publishers = {
        "launch": data_publisher(session, host.keys.launch, lossless=True),
        "stop": data_publisher(session, host.keys.stop, lossless=True),
    }


def _no_answer(host: _Host, timeout: float) -> str:
    return (
        f"host {host.placement.host} did not answer with its key within {timeout:g} s "
        "(not started, or holding another launcher's key?)"
    )


def _wait_for(session: Any, host: _Host, timeout: float) -> HostInfoMsg | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        info = _info(session, host, timeout=min(2.0, max(0.1, deadline - time.monotonic())))
        if info is not None:
            return info
        time.sleep(0.2)
    return None


def _launch(host: _Host, info: HostInfoMsg, config: RunConfig, digest: str, team: TeamKeys | None) -> None:
    """The launch of ``host``'s processes; ``team``: the keys to hand them (None: they have their own)."""
    p = host.placement
    handed: dict[str, Any] = {"sim": None, "agents": {}}
    if team is not None:
        handed = {
            "sim": team.run_key.hex() if p.sim else None,
            "agents": {str(i): team.agent(i).hex() for i in p.agents},
        }
    launch = HostLaunchMsg(
        launch=config.run_id,
        nonce=info.nonce,
        config=config.model_dump(mode="json"),
        model_sha256=digest,
        sim=p.sim,
        agents=list(p.agents),
        secrets=host.key.encrypt(host.keys.launch, json.dumps(handed).encode()),
    )
    host.events = LaunchEvents(config.run_id, info.nonce)
    host.publishers["launch"].put(host.key.seal(host.keys.launch, encode(launch)))


def _stop_all(hosts: list[_Host], reason: str) -> None:
    for host in hosts:
        if host.events is None or host.events.finished:
            continue
        stop = HostStopMsg(launch=host.events.launch, nonce=host.events.nonce, reason=reason[:300])
        host.publishers["stop"].put(host.key.seal(host.keys.stop, encode(stop)))


def _on_event(hosts: list[_Host], key: str, payload: bytes) -> tuple[_Host, HostEventMsg] | None:
    """The event a delivery carries, from the host its key names, sealed with that host's key and
    next in its launch; else None."""
    for host in hosts:
        if key == host.keys.events:
            try:
                event = decode(host.key.open(key, payload), HostEventMsg)
            except DecodeError:
                return None
            if host.events is None or not host.events.take(event):
                return None
            return host, event
    return None


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


def _show(
    host: _Host,
    event: HostEventMsg,
    logs: Path,
    write: Callable[[str], None] = _stderr,
    log_lines: bool = True,
) -> None:
    """Print a log line (with ``log_lines``) or an exit with ``write``, and keep it in
    ``logs/HOST_PROCESS.log`` (the run's logs here)."""
    name = host.placement.host
    if event.kind == "log":
        line = event.line
        if log_lines:
            write(f"[{name}] {event.process}: {line}")
    elif event.kind == "exit":
        said = f" ({event.line})" if event.line else ""
        code = event.code if event.code is not None else exit_codes.FAILED
        line = f"exited {code}: {exit_codes.describe(code)}{said}"
        write(f"[{name}] {event.process} {line}")
    else:
        return
    with (
        contextlib.suppress(OSError),
        open(logs / f"{name}_{event.process.replace(' ', '_')}.log", "a") as log,
    ):
        log.write(line + "\n")


def _unfinished(hosts: list[_Host]) -> bool:
    return any(h.events is not None and not h.events.finished for h in hosts)


def _take(hosts: list[_Host], delivery: Delivery | None, logs: Path, **show: Any) -> str | None:
    """Show the event a delivery carries (when it is one to take; ``show``: how, :func:`_show`);
    the host's name when the delivery says a launched host, not yet done, was lost."""
    if delivery is None:
        return None
    if delivery.kind == EventKind.HOST_ALIVE:
        if not delivery.live:
            host = next((h for h in hosts if h.keys.alive == delivery.key), None)
            if host is not None and host.events is not None and not host.events.finished:
                host.events.lost = True
                return host.placement.host
        return None
    found = _on_event(hosts, delivery.key, delivery.payload)
    if found is not None:
        _show(*found, logs, **show)
    return None


def _follow(hosts: list[_Host], inbox: Inbox, logs: Path, within_s: float = math.inf) -> int:
    """Until every host is done (or ``within_s`` has passed: after a stop): the sim's exit code,
    or HOST_LOST for a host that went first."""
    lost: str | None = None
    deadline = time.monotonic() + within_s
    while _unfinished(hosts) and time.monotonic() < deadline:
        gone = _take(hosts, inbox.get(timeout=0.5), logs)
        if gone is not None:
            lost = gone
            print(f"swarm run: host {lost} was lost; stopping the run", file=sys.stderr)
            _stop_all(hosts, f"host {lost} was lost")
    if lost is not None:
        return exit_codes.HOST_LOST
    sim_host = next(h for h in hosts if h.placement.sim)
    assert sim_host.events is not None
    if "sim" in sim_host.events.exits:
        return sim_host.events.exits["sim"]
    return sim_host.events.exits.get("host", exit_codes.FAILED)


def planned_placements(summary: dict[str, Any]) -> list[Placement]:
    """The placements a plan's ``plan.json`` names: per host, from its process identities
    (``sim``, ``agent-I``, ``worker-W``). KeyError or ValueError when it is not such a summary."""
    placements = []
    for name, host in summary["hosts"].items():
        processes = host["processes"]
        agents = tuple(int(p.removeprefix("agent-")) for p in processes if p.startswith("agent-"))
        workers = tuple(p.removeprefix("worker-") for p in processes if p.startswith("worker-"))
        placements.append(Placement(name, "sim" in processes, agents, workers))
    return placements


def placements_of(hostmap: Any) -> list[Placement]:
    """The placements a host map (deploy/plan.py ``HostMap``) names: every host's sim, agents and
    workers."""
    return [Placement(h.name, h.sim, tuple(h.agents), tuple(h.workers)) for h in hostmap.hosts]


# ---------------------------------------------------------------- a coordinator's workers
class HostsNotReady(RuntimeError):
    """A host's daemon did not answer with its key in time (the message names it)."""


class HostWorkers:
    """A coordinator's workers on host daemons while the block lasts (``swarm train``, ``eval``
    and ``sweep`` with ``--hosts``).

    On entry it launches, on every host that names workers, those workers (each with only its
    own key, derived from the coordinator's, encrypted for that host; none under a plan, whose
    workers have their own), then follows the hosts in a thread: their log lines and exits are
    printed and kept in ``logs/HOST_PROCESS.log``. A lost host is named; its workers' jobs go
    back to the queue (the coordinator's rule for any lost worker) and the others carry on. On
    exit every host's workers are stopped (SIGTERM: each stops its agents) and each host's
    ``done`` is waited for. :class:`HostsNotReady` when a host's daemon does not answer.
    """

    def __init__(
        self,
        placements: list[Placement],
        run_id: str,
        launcher_key: Key,
        zenoh: ZenohOptions,
        logs: Path,
        worker_key: Callable[[str], Key] | None,
        compute: bool,
        agents_max: int,
        ready_timeout_s: float = 60.0,
        log_lines: bool = True,
    ) -> None:
        if not any(p.workers for p in placements):
            raise ValueError("no host of the map names a worker")
        self.hosts = [
            _Host(p, HostKeys(p.host), host_key(launcher_key, p.host)) for p in placements if p.workers
        ]
        self.run_id = run_id
        self.zenoh = zenoh
        self.logs = logs
        self.worker_key = worker_key
        """Worker id → its key, handed to its host; None: the workers hold their own (a plan's)."""
        self.compute = compute
        self.agents_max = agents_max
        self.ready_timeout_s = ready_timeout_s
        self.log_lines = log_lines
        self.inbox = Inbox()
        self._stack = contextlib.ExitStack()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> HostWorkers:
        try:
            self.logs.mkdir(parents=True, exist_ok=True)
            session = self._stack.enter_context(open_session(self.zenoh))
            for host in self.hosts:
                _declare(session, host, self.run_id, self.inbox, self._stack)
            for host in self.hosts:
                info = _wait_for(session, host, self.ready_timeout_s)
                if info is None:
                    raise HostsNotReady(_no_answer(host, self.ready_timeout_s))
                self._launch(host, info)
                _write(f"hosts: {host.placement.host} ({info.machine}) starts workers "
                       f"{', '.join(host.placement.workers)}")  # fmt: skip
            self._thread = threading.Thread(target=self._watch, name="host-workers", daemon=True)
            self._thread.start()
        except BaseException:
            self._close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._close()

    def _launch(self, host: _Host, info: HostInfoMsg) -> None:
        workers = list(host.placement.workers)
        handed: dict[str, Any] = {}
        if self.worker_key is not None:
            handed = {"workers": {w: self.worker_key(w).hex() for w in workers}}
        launch = HostLaunchMsg(
            launch=self.run_id,
            nonce=info.nonce,
            workers=workers,
            compute=self.compute,
            agents_max=0 if self.compute else self.agents_max,
            secrets=host.key.encrypt(host.keys.launch, json.dumps(handed).encode()),
        )
        host.events = LaunchEvents(self.run_id, info.nonce)
        host.publishers["launch"].put(host.key.seal(host.keys.launch, encode(launch)))

    def _watch(self) -> None:
        while not self._closing.is_set():
            gone = _take(
                self.hosts, self.inbox.get(timeout=0.2), self.logs, write=_write, log_lines=self.log_lines
            )
            if gone is not None:
                _write(f"hosts: host {gone} was lost; its workers' jobs go to the other workers")

    def _close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        _stop_all(self.hosts, "the coordinator is done")
        deadline = time.monotonic() + STOP_GRACE_S
        while _unfinished(self.hosts) and time.monotonic() < deadline:
            _take(self.hosts, self.inbox.get(timeout=0.2), self.logs, write=_write, log_lines=False)
        for host in self.hosts:
            if host.events is not None and not host.events.finished:
                _write(f"hosts: host {host.placement.host} did not say its workers ended "
                       f"within {STOP_GRACE_S:g} s")  # fmt: skip
        self._stack.close()


def _write(line: str) -> None:
    """A line on stderr that keeps a coordinator's progress bar whole."""
    from tqdm import tqdm

    tqdm.write(line, file=sys.stderr)
