"""``swarm run``: router + simulation server + N agent processes on this machine, supervised.

Every child starts in its own session (process group), so the launcher can end
exactly what it started: STOP (sent by the sim at the end, or on SIGTERM) →
grace period → SIGTERM to each group → grace → SIGKILL. Ctrl-C of the launcher
runs the same sequence, and no child outlives it. Agents are forked from one pre-loaded fork
server (:mod:`~swarm_runtime.supervise.forkserver`), each in its own group too, unless spawned.
"""

from __future__ import annotations

import collections
import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import KEY_ENV, Key, TeamKeys, with_key
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.outputs.recording import RECORD_FOLDER, RUN_FILE, merge_parts
from swarm_runtime.outputs.run_stats import MessageStats, RunMetrics
from swarm_runtime.run_config import RunConfig
from swarm_runtime.supervise.forkserver import ForkedProcess, ForkServer, ForkServerError
from swarm_runtime.supervise.lifeline import child_environment
from swarm_runtime.supervise.signals import Terminated, raise_terminated


def package_environment() -> dict[str, str]:
    """This environment, with this very package first on ``PYTHONPATH``: the children must import
    it whatever the launcher's working directory."""
    env = {k: v for k, v in os.environ.items() if k != KEY_ENV}  # each child gets only its own key
    package_root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = package_root + os.pathsep + env.get("PYTHONPATH", "")
    return env


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now.

    Ours, not a library's: binding port 0 is the whole technique (what portpicker does too).
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class Child:
    """One started process (or one forked by this launcher's fork server)."""

    name: str
    process: subprocess.Popen[bytes] | ForkedProcess
    log: IO[bytes] | None = None
    ends_last: bool = False
    """Ended with the last ones (the router): a fork server, whose children report through it."""

    @property
    def pid(self) -> int:
        return self.process.pid


@dataclass
class ProcessGroup:
    """Children started by this launcher; :meth:`shutdown` ends every one of them.

    Ours, not a supervisor's (supervisord, circus): those are daemons that outlive the run,
    while a run needs its children in its own scope, each in a process group, ended in order.
    """

    children: list[Child] = field(default_factory=list)

    def start(
        self,
        name: str,
        argv: Sequence[str],
        log_path: Path | None = None,
        stdout: int | None = None,
        env: dict[str, str] | None = None,
        stderr_to_log: bool = True,
        pass_fds: tuple[int, ...] = (),
    ) -> Child:
        """Start ``argv``; stdout (and stderr unless ``stderr_to_log`` is false) go to ``log_path``."""
        log = open(log_path, "wb") if log_path is not None else None  # noqa: SIM115 - closed in shutdown
        process = subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=stdout if stdout is not None else (log or subprocess.DEVNULL),
            stderr=log if log is not None and stderr_to_log else None,
            start_new_session=True,  # own process group: Ctrl-C reaches only the launcher
            env=child_environment(env),  # the child ends itself if this process dies (supervise/lifeline.py)
            pass_fds=pass_fds,
        )
        child = Child(name, process, log)
        self.children.append(child)
        return child

    def adopt(self, name: str, process: ForkedProcess, log: IO[bytes] | None) -> Child:
        """A process this launcher's fork server started, ended like the others."""
        child = Child(name, process, log)
        self.children.append(child)
        return child

    def alive(self) -> list[Child]:
        return [c for c in self.children if c.process.poll() is None]

    def _signal(self, children: Sequence[Child], sig: int) -> None:
        for child in children:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child.pid, sig)

    def terminate(self, children: Sequence[Child]) -> None:
        """SIGTERM to each child's process group (for children that never exit on their own)."""
        self._signal([c for c in children if c.process.poll() is None], signal.SIGTERM)

    def wait_all(self, children: Sequence[Child], timeout: float) -> list[Child]:
        """Wait up to ``timeout`` for ``children`` to exit; returns those still running."""
        deadline = time.monotonic() + timeout
        for child in children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.process.wait(timeout=max(0.0, deadline - time.monotonic()))
        return [c for c in children if c.process.poll() is None]

    def shutdown(self, grace: float, last: Sequence[Child] = ()) -> None:
        """Grace for voluntary exit, then SIGTERM, then SIGKILL; ``last`` (the router) goes last."""
        last = [*last, *(c for c in self.children if c.ends_last and c not in last)]
        first = [c for c in self.children if c not in last]
        for group in (first, list(last)):
            running = self.wait_all(group, grace if group is first else 0.0)
            self._signal(running, signal.SIGTERM)
            running = self.wait_all(running, grace)
            self._signal(running, signal.SIGKILL)
            self.wait_all(running, grace)
            # reap any leftover member of each child's group as well
            self._signal(group, signal.SIGKILL)
        for child in self.children:
            if child.log is not None:
                child.log.close()


@contextlib.contextmanager
def process_group() -> Iterator[ProcessGroup]:
    """A :class:`ProcessGroup` whose children are all ended when the block exits."""
    group = ProcessGroup()
    try:
        yield group
    finally:
        group.shutdown(grace=1.0)


def wait_for_line(child: Child, prefix: bytes, timeout: float) -> bytes:
    """Read the child's stdout until a line starting with ``prefix``; raises on timeout or exit."""
    assert child.process.stdout is not None
    deadline = time.monotonic() + timeout
    buffer = b""
    fd = child.process.stdout.fileno()
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        buffer += chunk
        for line in buffer.splitlines():
            if line.startswith(prefix):
                return line
    raise RuntimeError(f"{child.name} did not report {prefix.decode()!r} within {timeout:g} s")


def drain_stdout(child: Child) -> None:
    """Copy the rest of ``child``'s stdout pipe to its log (or nowhere) until it exits.

    A pipe nobody reads fills at 64 KiB and then blocks the writer: a router run with
    ``RUST_LOG`` set (Zenoh logs to stdout) would stall every session it routes.
    """
    assert child.process.stdout is not None
    pipe, log = child.process.stdout, child.log

    def copy() -> None:
        with contextlib.suppress(OSError, ValueError):
            while chunk := os.read(pipe.fileno(), 65536):
                if log is not None and not log.closed:
                    log.write(chunk)
                    log.flush()

    threading.Thread(target=copy, name=f"drain {child.name}", daemon=True).start()


def start_router(
    group: ProcessGroup,
    endpoint: str,
    connect: Sequence[str] = (),
    env: dict[str, str] | None = None,
    timeout: float = 30.0,
    log_path: Path | None = None,
    zenoh_config: Path | None = None,
) -> Child:
    """A router (``swarm router --listen endpoint``) as a child of ``group``; returns once it prints READY.

    Its later output (Zenoh's log, when ``RUST_LOG`` asks for one) goes to ``log_path``.
    """
    # the router module itself, not ``swarm router``: the same flags without the CLI's imports
    argv = [sys.executable, "-m", "swarm_runtime.comm.router", "--listen", endpoint]
    for upstream in connect:
        argv += ["--connect", upstream]
    if zenoh_config is not None:
        argv += ["--zenoh-config", str(zenoh_config)]
    router = group.start("router", argv, log_path=log_path, stdout=subprocess.PIPE, env=env)
    wait_for_line(router, b"READY", timeout)
    drain_stdout(router)
    return router


def start_window(cpus: int | None = None) -> int:
    """How many agents may be starting (not yet READY) at once: a few per core.

    A fresh interpreter's start-up is about a CPU second of imports (a fork of the fork server's,
    a fifth of that, but its session's handshake and declarations remain); hundreds at once on a
    few cores starve the sessions already open (liveliness tokens seem to vanish, handshakes time
    out), while a team that fits the window starts all at once, as before.
    """
    return max(16, 4 * (cpus or os.cpu_count() or 1))


def start_fork_server(
    group: ProcessGroup, env: dict[str, str], preload: Sequence[str] | None = None, timeout: float = 60.0
) -> ForkServer:
    """A fork server (default preload: an agent's modules) as a child of ``group``, ended last."""

    def start(argv: list[str], pass_fds: tuple[int, ...]) -> Child:
        child = group.start("fork server", argv, env=env, pass_fds=pass_fds)
        child.ends_last = True
        return child

    return ForkServer.start(start, preload=preload, timeout=timeout)


def forking_supported() -> bool:
    """Whether agents can be forked from a pre-loaded server here (Linux: ``SOCK_SEQPACKET``)."""
    return sys.platform.startswith("linux")


class AgentStarter:
    """Starts agent processes with at most ``window`` of them starting at a time.

    An agent counts as started once it prints READY (its liveliness token is declared), once
    it exits (the launcher reports that), or after ``timeout`` seconds without either, so a
    hung agent cannot hold the rest back. Its stdout then goes to its log.

    ``add`` takes an agent's arguments (those of ``python -m agent``). Unless ``spawn`` (or where
    forking is not supported), agents are forked from one pre-loaded fork server
    (:mod:`~swarm_runtime.supervise.forkserver`), started at the first agent with that agent's
    environment; should it fail to start, agents start as fresh interpreters and the launcher
    says so.
    """

    def __init__(
        self,
        group: ProcessGroup,
        window: int,
        timeout: float,
        spawn: bool = False,
        program: Sequence[str] | None = None,
    ) -> None:
        self.group = group
        self.window = window
        self.timeout = timeout
        self.program = list(program) if program is not None else [sys.executable, "-m", "agent"]
        """What the arguments are given to when spawned (another ``program`` than an agent's is
        always spawned)."""
        self.fork = not spawn and program is None and forking_supported()
        self._forks: ForkServer | None = None
        self._queued: collections.deque[tuple[str, list[str], Path | None, dict[str, str]]] = (
            collections.deque()
        )
        self._starting: dict[int, tuple[Child, float, bytes]] = {}
        """stdout fd → (child, when it was started, what it printed so far)."""
        self.started = 0
        """Agents past their start (READY, exited, or timed out)."""

    def add(self, name: str, argv: list[str], log_path: Path | None, env: dict[str, str]) -> None:
        self._queued.append((name, argv, log_path, env))

    @property
    def done(self) -> bool:
        return not self._queued and not self._starting

    def advance(self, timeout: float) -> None:
        """Start what the window allows, then wait at most ``timeout`` for READY lines."""
        while self._queued and len(self._starting) < self.window:
            name, args, log_path, env = self._queued.popleft()
            child = self._start(name, args, log_path, env)
            assert child.process.stdout is not None
            self._starting[child.process.stdout.fileno()] = (child, time.monotonic(), b"")
        if not self._starting:
            time.sleep(timeout)
            return
        readable, _, _ = select.select(list(self._starting), [], [], timeout)
        for fd in readable:
            child, started, printed = self._starting[fd]
            chunk = os.read(fd, 4096)
            printed += chunk
            if not chunk or any(line.startswith(b"READY") for line in printed.splitlines()):
                self._started(fd, printed)
            else:
                self._starting[fd] = (child, started, printed)
        now = time.monotonic()
        for fd, (_, started, printed) in list(self._starting.items()):
            if now - started > self.timeout:
                self._started(fd, printed)

    def _start(self, name: str, args: list[str], log_path: Path | None, env: dict[str, str]) -> Child:
        forks = self._fork_server(env) if self.fork else None
        if forks is None:
            argv = [*self.program, *args]
            return self.group.start(name, argv, log_path=log_path, stdout=subprocess.PIPE, env=env)
        log = open(log_path, "wb") if log_path is not None else None  # noqa: SIM115 - closed in shutdown
        try:
            # titled as the command it stands for, so ps and pgrep -f tell agents apart
            title = " ".join([*self.program, *args])
            process = forks.spawn(args, child_environment(env), stderr=log, title=title)
        except ForkServerError as exc:
            print(f"swarm: {exc}; starting agents as fresh interpreters", file=sys.stderr)
            self.fork = False
            if log is not None:
                log.close()
            return self._start(name, args, log_path, env)
        return self.group.adopt(name, process, log)

    def _fork_server(self, env: dict[str, str]) -> ForkServer | None:
        if self._forks is None:
            try:
                # The server is no agent: it gets no agent's key (each child's comes with its request).
                self._forks = start_fork_server(self.group, with_key(env, None), timeout=self.timeout)
            except ForkServerError as exc:
                print(f"swarm: {exc}; starting agents as fresh interpreters", file=sys.stderr)
                self.fork = False
                return None
        return self._forks

    def _started(self, fd: int, printed: bytes) -> None:
        child, _, _ = self._starting.pop(fd)
        self.started += 1
        if child.log is not None and printed:
            child.log.write(printed)
            child.log.flush()
        drain_stdout(child)


class StartProgress:
    """The lines that tell a user how a long start-up goes: at most one per ``every_s`` while
    agents start, and one when all have (a team of hundreds takes minutes on a few cores)."""

    def __init__(self, agents: int, began: float, every_s: float = 5.0) -> None:
        self.agents = agents
        self.began = began
        self.every_s = every_s
        self._last = began
        self._finished = False

    def update(self, started: int, now: float) -> str | None:
        if self._finished:
            return None
        if started >= self.agents:
            self._finished = True
            return f"swarm run: all {self.agents} agents started in {now - self.began:.0f} s"
        if now - self._last >= self.every_s:
            self._last = now
            return f"swarm run: {started} of {self.agents} agents started"
        return None


@dataclass
class LocalRun:
    """Outcome of :func:`run_local`."""

    exit_code: int
    out: Path
    metrics: RunMetrics | None
    """The run folder's ``metrics.json``, None when the run wrote none."""
    messages: MessageStats | None


SIM_WRITE_GRACE_S = 15.0
"""After SIGTERM, how long the simulation server gets to write the run folder."""


class Cancelled(Exception):
    """:func:`run_local` was asked to stop through its ``cancel`` event."""


class RunFolderError(ValueError):
    """The run folder holds another run, or another launcher is using it."""


@contextlib.contextmanager
def run_folder(out: Path, overwrite: bool) -> Iterator[None]:
    """Hold an exclusive lock on ``out`` for the run; refuse a folder that already holds a run.

    A second launcher on the same folder would otherwise read the first one's ``run.yaml``
    and both would write the same files.
    """
    import fcntl
    import shutil

    if out.exists() and not out.is_dir():
        raise RunFolderError(f"{out} is a file, not a run folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        handle = (out / ".lock").open("a+")
    except OSError as exc:  # under a file, on a read-only filesystem, without permission
        raise RunFolderError(f"{out}: cannot write the run folder there ({exc.strerror})") from None
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunFolderError(f"{out} is in use by another run") from None
        if (out / "run.yaml").exists():
            if not overwrite:
                raise RunFolderError(f"{out} already holds a run (pass --overwrite to replace it)")
            for entry in out.iterdir():
                if entry.name != ".lock":
                    shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        yield
    finally:
        handle.close()


def run_local(
    config: RunConfig,
    out: Path,
    progress: bool = True,
    startup_timeout: float = 30.0,
    cancel: threading.Event | None = None,
    overwrite: bool = True,
    zenoh_config: Path | None = None,
    endpoint: str | None = None,
    live_port: int | None = None,
    agents_at_once: int | None = None,
    spawn_agents: bool = False,
) -> LocalRun:
    """Start a router, the simulation server and ``config.agents`` agents; wait for the run to end.

    The exit code is the simulation server's, unless the router died during the run
    (:data:`~swarm_runtime.exit_codes.ROUTER_LOST`) or the launcher was stopped:
    Ctrl-C (130), SIGTERM (143, main thread only) or ``cancel`` (for runs on worker threads,
    which signals do not reach: the children are ended and :class:`Cancelled` is raised). A
    child that dies by signal N gives 128 + N. ``overwrite`` False refuses a folder that already
    holds a run (:class:`RunFolderError`). ``zenoh_config`` (a Zenoh JSON5 file: TLS, credentials,
    access control) goes to the router, the sim and every agent; ``endpoint`` is where the router
    listens and the others connect (default ``tcp/127.0.0.1:<a free port>``; ``tls/…`` with TLS).
    ``live_port``: the sim serves the run to the Foxglove app there (``swarm run --live``).
    ``agents_at_once``: how many agents may be starting at a time (default :func:`start_window`).
    ``spawn_agents``: each agent a fresh interpreter, not a fork of the pre-loaded fork server
    (:class:`AgentStarter`).
    """
    out = Path(out)
    with run_folder(out, overwrite):
        return _run_in(
            config,
            out,
            progress,
            startup_timeout,
            cancel,
            zenoh_config,
            endpoint,
            live_port,
            agents_at_once,
            spawn_agents,
        )


def _run_in(
    config: RunConfig,
    out: Path,
    progress: bool,
    startup_timeout: float,
    cancel: threading.Event | None,
    zenoh_config: Path | None = None,
    endpoint: str | None = None,
    live_port: int | None = None,
    agents_at_once: int | None = None,
    spawn_agents: bool = False,
) -> LocalRun:
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    config_path = out / "run.yaml"
    config_path.write_text(dump_yaml_config(config))
    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    # Recorded, so another process of this host (a viewer, a test, a late agent) can join.
    (out / "endpoint").write_text(endpoint + "\n")
    python = sys.executable
    env = package_environment()
    code = exit_codes.FAILED
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, raise_terminated) if main_thread else None
    try:
        with process_group() as group:
            try:
                router = start_router(
                    group,
                    endpoint,
                    env=env,
                    timeout=startup_timeout,
                    log_path=logs / "router.log",
                    zenoh_config=zenoh_config,
                )
                if progress:
                    print(f"swarm run: router at {endpoint} (in {out / 'endpoint'})", file=sys.stderr)
                common = ["--config", str(config_path), "--connect", endpoint]
                if zenoh_config is not None:
                    common += ["--zenoh-config", str(Path(zenoh_config).resolve())]
                sim_args = [python, "-m", "sim_server", *common, "--out", str(out)]
                if progress:
                    sim_args.append("--progress")
                if live_port is not None:
                    sim_args += ["--live", str(live_port)]
                # The run's key: the sim holds it, each agent only its own (comm/auth.py), so nothing
                # sent without them steers the run, even on an open network.
                run_key = Key.generate()
                team_keys = TeamKeys(run_key)
                # The sim's stderr stays on the terminal: its progress bar and the agents it loses.
                sim = group.start(
                    "sim",
                    sim_args,
                    log_path=logs / "sim.log",
                    env=with_key(env, run_key),
                    stderr_to_log=False,
                )
                starter = AgentStarter(
                    group, agents_at_once or start_window(), startup_timeout, spawn=spawn_agents
                )
                # Only a team larger than the window takes long enough to start to report on.
                start_progress = (
                    StartProgress(config.agents, time.monotonic())
                    if progress and config.agents > starter.window
                    else None
                )
                for i in range(config.agents):
                    part = out / RECORD_FOLDER / f"agent_{i}.mcap"
                    record = ["--record-to", str(part)] if config.record else []
                    starter.add(
                        f"agent {i}",
                        [*common, "--id", str(i), *record],
                        logs / f"agent_{i}.log",
                        with_key(env, team_keys.agent(i)),
                    )
                reported: set[str] = set()
                while True:
                    wait_s = 0.2
                    if not starter.done:
                        starter.advance(wait_s)  # the wait for READY lines is the loop's pause
                        wait_s = 0.0
                    if start_progress is not None and (
                        line := start_progress.update(starter.started, time.monotonic())
                    ):
                        print(line, file=sys.stderr)
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        code = exit_codes.from_returncode(sim.process.wait(timeout=wait_s))
                        break
                    if progress:
                        _report_exited_agents(group, logs, reported)
                    if router.process.poll() is not None:
                        print("swarm run: the Zenoh router died; stopping the run", file=sys.stderr)
                        code = exit_codes.ROUTER_LOST
                        break
                    if cancel is not None and cancel.is_set():
                        raise Cancelled(f"run {config.run_id} cancelled")
                agents = [c for c in group.children if c.name.startswith("agent")]
                group.wait_all(agents, config.stop_grace_s)
                if code == exit_codes.OK and router.process.poll() is not None:
                    code = exit_codes.ROUTER_LOST
            except KeyboardInterrupt:
                code = exit_codes.INTERRUPTED
            except Terminated:
                code = exit_codes.TERMINATED
            finally:
                # SIGTERM makes the sim send STOP to the agents (and write what it has) before it exits.
                sim_children = [c for c in group.children if c.name == "sim"]
                group._signal([c for c in sim_children if c.process.poll() is None], signal.SIGTERM)
                # the sim writes what it simulated before it exits: give it time for that
                group.wait_all(sim_children, max(config.stop_grace_s, SIM_WRITE_GRACE_S))
                group.shutdown(config.stop_grace_s, last=[c for c in group.children if c.name == "router"])
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if config.record:
        _merge_recording(out, progress)
    metrics = RunMetrics.read(out / "metrics.json")
    messages = MessageStats.read(out / "messages.json")
    return LocalRun(exit_code=code, out=out, metrics=metrics, messages=messages)


def _report_exited_agents(group: ProcessGroup, logs: Path, reported: set[str]) -> None:
    """Name each agent that failed while the sim still runs: the sim sees only a token that went,
    which looks the same as an agent out of reach, and a user needs the log that says why.
    (An agent that exits 0 got STOP: the run is ending.)"""
    for child in group.children:
        returncode = child.process.poll()
        if child.name.startswith("agent") and returncode and child.name not in reported:
            reported.add(child.name)
            name = child.name.replace(" ", "_")
            print(
                f"swarm run: {child.name} exited with code {exit_codes.from_returncode(returncode)} "
                f"while the run goes on ({exit_codes.describe(exit_codes.from_returncode(returncode))}); "
                f"its log: {logs / (name + '.log')}",
                file=sys.stderr,
            )


def _merge_recording(out: Path, progress: bool) -> None:
    """Every process's part (all have ended) into ``run.mcap``; the parts are then removed."""
    parts = sorted((out / RECORD_FOLDER).glob("*.mcap"))
    if not parts:
        print("swarm run: --record: no process wrote a recording", file=sys.stderr)
        return
    counts = merge_parts(parts, out / RUN_FILE, metadata={})
    for part in parts:
        part.unlink()
    with contextlib.suppress(OSError):
        (out / RECORD_FOLDER).rmdir()
    if progress:
        calls = sum(n for topic, n in counts.items() if topic.endswith("/calls"))
        print(
            f"swarm run: recorded {calls} agent inputs and {counts.get('/world', 0)} world steps "
            f"in {out / RUN_FILE}",
            file=sys.stderr,
        )
