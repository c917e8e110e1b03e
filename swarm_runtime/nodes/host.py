"""``swarm host``: a daemon per machine that starts a run's processes there for a launcher.

It connects to the launcher's router (retrying until it listens), declares its liveliness token
``swarm/host/{name}/alive`` and answers queries on ``…/info`` with a fresh nonce. A launch sealed
with the host's key (``swarm deploy host-key``) and carrying that nonce (protocol/hosts.py) names
the run config, the model's hash and the processes to start here; the daemon fetches the model
from the launcher (chunked, hash-checked), decrypts the processes' message keys (each process gets
only its own), starts the simulation server and agents as its children, and sends their starts,
log lines and exit codes back, sealed. When they have all ended it serves the sim's run folder (a
zip) and says ``done``. A stop with the launch's nonce, or the launcher's token going, ends the
launch's processes (STOP, SIGTERM, SIGKILL); SIGTERM or Ctrl-C ends the daemon and them.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import secrets
import shutil
import signal
import socket
import sys
import time
import zipfile
from pathlib import Path
from typing import Any, Literal

from zenoh import Query, Session

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key, with_key
from swarm_runtime.comm.blobs import BlobServer, BlobUnavailable, fetch_blob, sha256
from swarm_runtime.comm.keys import HostKeys
from swarm_runtime.comm.messages import (
    DecodeError,
    HostEventMsg,
    HostInfoMsg,
    HostLaunchMsg,
    HostStopMsg,
    MessageCounters,
    decode,
    encode,
)
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, data_publisher, open_session
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.nodes.inbox import Delivery, Inbox
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.protocol.hosts import DaemonLaunches, LaunchVerdict
from swarm_runtime.run_config import RunConfig
from swarm_runtime.supervise.launcher import Child, ProcessGroup, package_environment
from swarm_runtime.supervise.signals import Terminated, raise_terminated

EventName = Literal["started", "log", "exit", "done"]
Start = tuple[str, list[str], Key | None]
"""A process to start: its name, its command line, the message key it gets (None: its own)."""

MODEL_FETCH_TIMEOUT_S = 30.0
LOG_LINES_PER_TURN = 200
"""Log lines sent per turn of the loop at most (a chatty process cannot starve the others)."""
RESULT_SERVED_S = 60.0
"""How long the run folder stays served after ``done`` when the launcher does not stop first."""


def run_folder_zip(folder: Path) -> bytes:
    """The sim's run folder as zip bytes: every file under it, by its path relative to it."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                archive.write(path, path.relative_to(folder).as_posix())
    return buffer.getvalue()


class HostDaemon:
    """One machine's daemon; :meth:`run` returns the exit code."""

    def __init__(
        self,
        name: str,
        zenoh: ZenohOptions,
        key: Key,
        workdir: Path,
        connect_timeout_s: float = 60.0,
        plan: Path | None = None,
    ) -> None:
        self.plan = plan
        """A host folder of ``swarm deploy plan`` (``daemons: true``): the daemon runs the host's
        router, and each process it starts connects with its own planned config and key; None:
        they connect as the daemon does, with the keys the launch hands them."""
        self.planned: dict[str, Any] = {} if plan is None else json.loads((plan / "host.json").read_text())
        """The plan's ``host.json`` (its run id, its router's endpoint); empty without a plan."""
        self.keys = HostKeys(name)
        self.name = name
        self.zenoh = zenoh
        self.key = key
        self.workdir = Path(workdir)
        self.connect_timeout_s = connect_timeout_s
        self.launches = DaemonLaunches(secrets.token_hex(16))
        self.counters = MessageCounters()
        self.inbox = Inbox()
        self.session: Session | None = None
        self.group: ProcessGroup | None = None
        self.children: dict[str, Child] = {}
        self._logs: dict[str, tuple[Path, int]] = {}
        """Process → (its log file, bytes already sent)."""
        self._reported: set[str] = set()
        self._seq = 0
        self._events: Any = None
        self._result: BlobServer | None = None
        self._result_until = 0.0
        self._launcher_gone = False
        self._launcher_token: Any = None

    # ------------------------------------------------------------------ lifecycle
    def run(self) -> int:
        previous = signal.signal(signal.SIGTERM, raise_terminated)
        try:
            self.workdir.mkdir(parents=True, exist_ok=True)
            with contextlib.ExitStack() as stack:
                if self.plan is not None:
                    stack.enter_context(self._planned_router())
                session = self.session = stack.enter_context(open_session(self.zenoh, self.connect_timeout_s))
                keys = self.keys
                for sub in (
                    session.declare_subscriber(keys.launch, self.inbox.sink(EventKind.LAUNCH)),
                    session.declare_subscriber(keys.stop, self.inbox.sink(EventKind.HOST_STOP)),
                    session.declare_queryable(keys.info, self._answer_info),
                ):
                    stack.callback(sub.undeclare)
                self._events = data_publisher(session, keys.events, lossless=True)
                token = session.liveliness().declare_token(keys.alive)
                stack.callback(token.undeclare)
                stack.callback(self._end_launch, "the host daemon stops")
                print(f"READY host {self.name}", flush=True)
                while True:
                    delivery = self.inbox.get(timeout=0.2)
                    if delivery is not None:
                        self._handle(delivery)
                    self._tend()
        except ZenohSetupError as exc:
            print(f"host {self.name}: error: {exc}", file=sys.stderr)
            return exc.exit_code
        except Terminated:
            return exit_codes.TERMINATED
        except KeyboardInterrupt:
            return exit_codes.INTERRUPTED
        finally:
            signal.signal(signal.SIGTERM, previous)

    @contextlib.contextmanager
    def _planned_router(self) -> Any:
        """The host's router of the plan, for the daemon's life."""
        from swarm_runtime.supervise.launcher import process_group, start_router

        assert self.plan is not None
        endpoint = str(self.planned["router"])
        with process_group() as group:
            start_router(
                group, endpoint, log_path=self.workdir / "router.log", zenoh_config=self.plan / "router.json5"
            )
            yield

    def _process_options(self, identity: str, secret: str | None) -> tuple[list[str], Key | None]:
        """A process's Zenoh flags and message key: planned (its own config and key file) or the
        daemon's connection with the key the launch handed it."""
        if self.plan is None:
            return self.zenoh.to_args(), None if secret is None else Key.from_hex(secret)
        config, key_file = self.plan / f"{identity}.json5", self.plan / f"{identity}.msgkey"
        if not config.is_file() or not key_file.is_file():
            raise ValueError(
                f"{identity} is not planned on this host ({config.name} or {key_file.name} missing)"
            )
        return ["--zenoh-config", str(config), "--key-file", str(key_file)], None

    def _answer_info(self, query: Query) -> None:
        info = HostInfoMsg(
            host=self.name, nonce=self.launches.nonce, machine=socket.gethostname()[:200], pid=os.getpid()
        )
        query.reply(self.keys.info, self.key.seal(self.keys.info, encode(info)))

    # ------------------------------------------------------------------ inbox
    def _handle(self, delivery: Delivery) -> None:
        if delivery.kind == EventKind.LAUNCH:
            try:
                launch = decode(self.key.open(self.keys.launch, delivery.payload), HostLaunchMsg)
            except DecodeError as exc:
                self.counters.invalid(exc)
                print(f"host {self.name}: refused a launch ({exc})", file=sys.stderr)
                return
            verdict = self.launches.on_launch(launch)
            self.counters.add(verdict.value)
            if verdict is LaunchVerdict.START:
                self._start(launch)
            else:
                print(
                    f"host {self.name}: refused launch {launch.launch}: {verdict.name.lower()}",
                    file=sys.stderr,
                )
        elif delivery.kind == EventKind.HOST_STOP:
            try:
                stop = decode(self.key.open(self.keys.stop, delivery.payload), HostStopMsg)
            except DecodeError as exc:
                self.counters.invalid(exc)
                return
            if self.launches.obeys_stop(stop):
                self._end_launch(stop.reason)
            else:
                self.counters.add("stops_refused")
        elif delivery.kind == EventKind.LAUNCHER_ALIVE and not delivery.live:
            self._launcher_gone = True

    def _send(self, process: str, kind: EventName, **fields: Any) -> None:
        running = self.launches.running
        if running is None or self._events is None:
            return
        event = HostEventMsg(
            launch=running.launch, nonce=running.nonce, seq=self._seq, process=process, kind=kind, **fields
        )
        self._seq += 1
        self._events.put(self.key.seal(self.keys.events, encode(event)))

    # ------------------------------------------------------------------ a launch
    def _start(self, launch: HostLaunchMsg) -> None:
        """Fetch the model, write the run config, start the processes; a failure is sent as the
        host's exit and ends the launch."""
        assert self.session is not None
        folder = self.workdir / launch.launch
        self._seq, self._reported, self._logs, self.children = 0, set(), {}, {}
        self._launcher_gone = False
        try:
            if folder.exists():
                shutil.rmtree(folder)
            (folder / "logs").mkdir(parents=True)
            handed = json.loads(self.key.decrypt(self.keys.launch, launch.secrets))
            starts = (
                self._worker_starts(launch, folder, handed)
                if launch.workers
                else self._run_starts(launch, folder, handed)
            )
        except (BlobUnavailable, DecodeError, ValueError, OSError, KeyError) as exc:
            self._send("host", "exit", code=exit_codes.BAD_INPUT, line=f"cannot start: {exc}"[:1000])
            self._send("host", "done")
            self._release()
            return
        self._launcher_token = self.session.liveliness().declare_subscriber(
            self.keys.launcher(launch.launch),
            self.inbox.liveliness_sink(EventKind.LAUNCHER_ALIVE),
            history=True,
        )
        env = package_environment()
        self.group = ProcessGroup()
        for name, argv, child_key in starts:
            log = folder / "logs" / f"{name.replace(' ', '_')}.log"
            self.children[name] = self.group.start(name, argv, log_path=log, env=with_key(env, child_key))
            self._logs[name] = (log, 0)
            self._send(name, "started", line=f"pid {self.children[name].pid}")
        print(
            f"host {self.name}: launch {launch.launch}: started {', '.join(self.children)}", file=sys.stderr
        )

    def _run_starts(self, launch: HostLaunchMsg, folder: Path, handed: dict[str, Any]) -> list[Start]:
        """A run's sim and agents: fetch the model, write the run config."""
        assert self.session is not None and launch.config is not None and launch.model_sha256 is not None
        model = fetch_blob(
            self.session, self.keys.model(launch.launch), "model", launch.model_sha256, MODEL_FETCH_TIMEOUT_S
        )
        (folder / "model.safetensors").write_bytes(model)
        config = RunConfig.model_validate({**launch.config, "model": str(folder / "model.safetensors")})
        self._check_planned_run(config.run_id)
        (folder / "run.yaml").write_text(dump_yaml_config(config))
        starts: list[Start] = []
        common = ["--config", str(folder / "run.yaml")]
        if launch.sim:
            flags, key = self._process_options("sim", handed.get("sim"))
            sim_args = [sys.executable, "-m", "sim_server", *common, *flags, "--out", str(folder / "run")]
            starts.append(("sim", sim_args, key))
        for i in launch.agents:
            flags, key = self._process_options(f"agent-{i}", handed["agents"].get(str(i)))
            starts.append(
                (f"agent {i}", [sys.executable, "-m", "agent", *common, *flags, "--id", str(i)], key)
            )
        return starts

    def _worker_starts(self, launch: HostLaunchMsg, folder: Path, handed: dict[str, Any]) -> list[Start]:
        """A coordinator's workers, each under its own id and key, joining run ``launch.launch``."""
        from swarm_runtime.comm.keys import check_worker_id
        from swarm_runtime.nodes.worker import worker_command

        self._check_planned_run(launch.launch)
        starts: list[Start] = []
        for worker in launch.workers:
            check_worker_id(worker)
            flags, key = self._process_options(f"worker-{worker}", handed.get("workers", {}).get(worker))
            argv = worker_command(launch.launch, worker, None, launch.agents_max, compute=launch.compute)
            starts.append((f"worker {worker}", [*argv, *flags, "--logs", str(folder / "logs" / worker)], key))
        return starts

    def _check_planned_run(self, run_id: str) -> None:
        planned_run = self.planned.get("run_id")
        if planned_run is not None and run_id != planned_run:
            raise ValueError(f"run id {run_id!r} is not the plan's {planned_run!r}")

    def _tend(self) -> None:
        """Per turn: forward new log lines, report exits, end a finished or orphaned launch."""
        running = self.launches.running
        if self._result is not None and time.monotonic() > self._result_until:
            self._close_result()
        if running is None or self.group is None:
            return
        budget = LOG_LINES_PER_TURN
        for name, (path, sent) in list(self._logs.items()):
            with contextlib.suppress(OSError), open(path, "rb") as handle:
                handle.seek(sent)
                chunk = handle.read(64 * 1024)
                complete = chunk.rfind(b"\n") + 1
                for line in chunk[:complete].splitlines()[:budget]:
                    self._send(name, "log", line=line.decode(errors="replace")[:1000])
                    budget -= 1
                self._logs[name] = (path, sent + complete)
        for name, child in self.children.items():
            returncode = child.process.poll()
            if returncode is not None and name not in self._reported:
                self._reported.add(name)
                self._send(name, "exit", code=exit_codes.from_returncode(returncode))
        if self._launcher_gone:
            self._end_launch("the launcher is gone")
        elif len(self._reported) == len(self.children):
            self._finish()

    def _finish(self) -> None:
        """Every process ended: serve the run folder (from the sim's host), say done, wait for the next."""
        running = self.launches.running
        assert running is not None and self.session is not None
        digest = None
        folder = self.workdir / running.launch / "run"
        if running.sim and folder.is_dir():
            blob = run_folder_zip(folder)
            digest = sha256(blob)
            self._close_result()
            self._result = BlobServer(self.session, self.keys.result(running.launch), "result", blob)
            self._result_until = time.monotonic() + RESULT_SERVED_S
        self._send("host", "done", result_sha256=digest)
        print(f"host {self.name}: launch {running.launch} done", file=sys.stderr)
        assert self.group is not None
        self.group.shutdown(grace=1.0)  # all have exited: this reaps them and closes their logs
        self._release()

    def _end_launch(self, reason: str) -> None:
        """End the running launch's processes now (STOP first through the run, then signals)."""
        if self.launches.running is None or self.group is None:
            return
        print(f"host {self.name}: ending launch {self.launches.running.launch}: {reason}", file=sys.stderr)
        if self.launches.running.workers:
            # Workers serve until told to stop: SIGTERM makes each STOP its agents and exit.
            self.group.terminate(list(self.group.children))
        self.group.shutdown(grace=2.0)
        for name, child in self.children.items():
            if name not in self._reported:
                self._reported.add(name)
                returncode = child.process.poll()
                code = exit_codes.FAILED if returncode is None else exit_codes.from_returncode(returncode)
                self._send(name, "exit", code=code, line=reason)
        self._send("host", "done")
        self._release()

    def _release(self) -> None:
        """The launch is over (its processes ended and reaped): stop watching its launcher, and
        wait for the next under a new nonce."""
        self.group = None
        if self._launcher_token is not None:
            self._launcher_token.undeclare()
            self._launcher_token = None
        self.launches.finished(secrets.token_hex(16))

    def _close_result(self) -> None:
        if self._result is not None:
            self._result.close()
            self._result = None
