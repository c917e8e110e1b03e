"""Agent processes forked from one pre-loaded interpreter instead of each importing everything.

An agent's start-up is mostly imports (NumPy, pydantic, zenoh, our modules: about a CPU second
on a loaded 2-core machine), and each fresh interpreter keeps its own copy of what they
allocate. A *fork server* imports them once; every agent is then a ``fork()`` of it that calls
``agent.main.main(argv)``. The children share the pre-loaded pages copy-on-write (the server
calls ``gc.freeze()`` so a child's collector does not touch, and so copy, them), start in a
fraction of the time, and each holds about half the private memory (docs/performance.md,
"Scaling, footprint, realtime").

Ours, not ``multiprocessing``'s forkserver: that one is a process-wide singleton that hands back
no stdout pipe and takes no per-child environment or process group, which the launcher's start
window (READY lines), logs and shutdown by process group need.

The server (``python -m swarm_runtime.supervise.forkserver --fd N --preload MOD …``) never holds
a Zenoh session, so forking it is safe, and it stays single-threaded. It talks to its launcher
over one ``SOCK_SEQPACKET`` socket, a JSON message per packet:

- launcher → server: ``{"entry": "module:function", "argv": […], "env": {…}, "title": …}`` with the child's
  stdout and stderr as passed file descriptors; the server answers ``{"pid": P}`` (or
  ``{"error": …}``);
- server → launcher: ``{"exit": P, "returncode": R}`` when child P ends (R as ``Popen`` gives it:
  the exit status, or −N for death by signal N).

Each child starts its own session (process group, as ``start_new_session``), runs with the given
environment (``SWARM_PARENT_PID`` set to the server: its lifeline watches the server) and ends
with the entry's return value. When the launcher goes (EOF on the socket, also after SIGKILL) or
the server gets SIGTERM, the server ends its children: SIGTERM to each group, a grace, SIGKILL.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import IO, Any

MAX_PACKET = 1 << 20
"""Largest request (argv and environment as JSON)."""

CHILD_GRACE_S = 3.0
"""When the server ends: how long its children get after SIGTERM before SIGKILL."""

AGENT_PRELOAD = (
    "agent.main",
    "swarm_runtime.comm.session",
    "swarm_runtime.config",
    "swarm_runtime.nodes.agent",
    "swarm_runtime.run_config",
    "swarm_runtime.tasks",
)
"""What an agent imports before its first RESET; the server imports it once for all of them."""

AGENT_ENTRY = "agent.main:main"


def agent_preload() -> list[str]:
    """:data:`AGENT_PRELOAD` and every registered task's module (an agent reads its task's class
    at RESET; none of them imports a solver, torch or zenoh: tests/unit/test_layering.py)."""
    from swarm_runtime.tasks import REGISTRY

    return [*AGENT_PRELOAD, *sorted({path.partition(":")[0] for path in REGISTRY.values()})]


class ForkServerError(RuntimeError):
    """The fork server did not start, refused a request or is gone."""


# ---------------------------------------------------------------------------- server
def _entry(name: str) -> Callable[[list[str]], int]:
    module, _, function = name.partition(":")
    found: Callable[[list[str]], int] = getattr(importlib.import_module(module), function)
    return found


def _run_child(request: dict[str, Any], fds: list[int], closing: Sequence[int]) -> None:
    """In the forked child: become the requested process; never returns."""
    code = 1
    try:
        os.setsid()
        for fd in closing:
            os.close(fd)
        signal.set_wakeup_fd(-1)
        # as in a fresh interpreter (SIGPIPE stays ignored, as Python sets it at start-up)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        stdout, stderr = fds
        os.dup2(stdout, 1)
        os.dup2(stderr, 2)
        os.close(stdout)
        os.close(stderr)
        if request.get("title"):
            # before the environment changes: setproctitle finds argv's memory through environ
            import setproctitle

            setproctitle.setproctitle(str(request["title"]))
        os.environ.clear()
        os.environ.update(request["env"])
        os.environ["SWARM_PARENT_PID"] = str(os.getppid())  # the lifeline watches this server
        argv = [str(a) for a in request["argv"]]
        sys.argv = [request["entry"], *argv]
        try:
            code = int(_entry(request["entry"])(argv))
        except SystemExit as exc:  # argparse's errors, sys.exit(n), sys.exit("why")
            if exc.code is not None and not isinstance(exc.code, int):
                print(exc.code, file=sys.stderr)  # as the interpreter does on its way out
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # a child must end with a code, never return into the server's loop
        with contextlib.suppress(Exception):
            import traceback

            traceback.print_exc()
        code = 1
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _send(sock: socket.socket, message: dict[str, Any]) -> None:
    with contextlib.suppress(OSError):
        sock.send(json.dumps(message).encode())


def _end_children(children: set[int], sock: socket.socket) -> None:
    """SIGTERM to every child's group, a grace, SIGKILL; each exit is reported while the socket lasts."""
    for pid in children:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGTERM)
    deadline = time.monotonic() + CHILD_GRACE_S
    while children and time.monotonic() < deadline:
        _reap(children, sock)
        time.sleep(0.02)
    for pid in children:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGKILL)
    _reap(children, sock, block=True)


def _reap(children: set[int], sock: socket.socket, block: bool = False) -> None:
    """Report every child that has ended (``block``: wait until none is left)."""
    while children:
        try:
            pid, status = os.waitpid(-1, 0 if block else os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        children.discard(pid)
        _send(sock, {"exit": pid, "returncode": os.waitstatus_to_exitcode(status)})


class _Stop(Exception):
    """SIGTERM reached the server."""


def _raise_stop(signum: int, frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise _Stop


def serve(fd: int, preload: Sequence[str]) -> int:
    """The server's loop on the launcher's socket ``fd``; returns its exit code."""
    sock = socket.socket(fileno=fd)
    for module in ("setproctitle", *preload):
        importlib.import_module(module)
    gc.collect()
    gc.freeze()  # the pre-loaded objects: a child's collector leaves their pages shared
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda signum, frame: None)  # wakes select through the pipe
    signal.signal(signal.SIGTERM, _raise_stop)
    children: set[int] = set()
    _send(sock, {"ready": os.getpid()})
    try:
        while True:
            readable, _, _ = select.select([sock.fileno(), wake_r], [], [])
            if wake_r in readable:
                os.read(wake_r, 4096)
                _reap(children, sock)
            if sock.fileno() not in readable:
                continue
            try:
                data, fds, _, _ = socket.recv_fds(sock, MAX_PACKET, 2)
            except OSError:
                return 0
            if not data:
                return 0  # the launcher is gone
            try:
                request = json.loads(data)
                if len(fds) != 2:
                    raise ValueError(f"expected 2 file descriptors, got {len(fds)}")
                _entry(request["entry"])  # an unknown entry is refused here, not in a child
            except (ValueError, KeyError, TypeError, ImportError, AttributeError) as exc:
                for passed in fds:
                    os.close(passed)
                _send(sock, {"error": str(exc)[:300]})
                continue
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _run_child(request, fds, (sock.fileno(), wake_r, wake_w))
            for passed in fds:
                os.close(passed)
            children.add(pid)
            _send(sock, {"pid": pid})
    except _Stop:
        return 128 + signal.SIGTERM
    finally:
        _end_children(children, sock)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="forkserver", description=__doc__.splitlines()[0])
    parser.add_argument("--fd", type=int, required=True, help="the launcher's socket (inherited)")
    parser.add_argument(
        "--preload", nargs="*", default=None, help="modules to import once (default: an agent's)"
    )
    args = parser.parse_args(argv)
    return serve(args.fd, agent_preload() if args.preload is None else args.preload)


# ---------------------------------------------------------------------------- launcher side
class ForkedProcess:
    """A child of the fork server, with the part of ``subprocess.Popen`` the launcher uses."""

    def __init__(self, server: ForkServer, pid: int, stdout: IO[bytes] | None) -> None:
        self._server = server
        self.pid = pid
        self.stdout = stdout
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self._server.update()
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise subprocess.TimeoutExpired(f"forked pid {self.pid}", timeout or 0.0)
            self._server.wait_for_news(0.1 if remaining is None else min(remaining, 0.1))
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The launcher's end: :meth:`spawn` forks a pre-loaded child.

    ``start`` runs the server's command (``argv``, with ``pass_fds``); a launcher passes its
    :class:`~swarm_runtime.supervise.launcher.ProcessGroup`'s start so the server is one of its
    children and is ended with them.
    """

    def __init__(self, sock: socket.socket, server: Any) -> None:
        self._sock = sock
        self.server = server
        """The server's own process (a ``Popen`` or the group's child)."""
        self._lock = threading.Lock()
        self._running: dict[int, ForkedProcess] = {}
        """Forked and not yet reported ended (an exit report settles the one process it names, so
        a pid the kernel reuses later cannot inherit it)."""
        self._unclaimed: dict[int, int] = {}
        """Exits reported before their process was registered (the fork's reply in the same read)."""
        self._replies: list[dict[str, Any]] = []
        self._gone = False

    @classmethod
    def start(
        cls,
        start: Callable[[list[str], tuple[int, ...]], Any],
        preload: Sequence[str] | None = None,
        timeout: float = 60.0,
    ) -> ForkServer:
        """Run the server through ``start(argv, pass_fds)``; returns once it has pre-loaded."""
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            argv = [sys.executable, "-m", "swarm_runtime.supervise.forkserver", "--fd", str(theirs.fileno())]
            if preload is not None:
                argv += ["--preload", *preload]
            server = start(argv, (theirs.fileno(),))
        finally:
            theirs.close()
        forks = cls(ours, server)
        with forks._lock:
            reply = forks._reply(timeout)
        if "ready" not in reply:
            forks.close()
            raise ForkServerError(f"the fork server did not start: {reply.get('error', reply)}")
        return forks

    # -- messages
    def _receive(self, timeout: float) -> bool:
        """Read what the server sent within ``timeout`` (exits are noted); False once it is gone."""
        if self._gone:
            return False
        readable, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
        while readable:
            try:
                data = self._sock.recv(MAX_PACKET)
            except OSError:
                data = b""
            if not data:
                self._gone = True
                return False
            message = json.loads(data)
            if "exit" in message:
                pid, code = int(message["exit"]), int(message["returncode"])
                process = self._running.pop(pid, None)
                if process is None:
                    self._unclaimed[pid] = code
                else:
                    process.returncode = code
            else:
                self._replies.append(message)
            readable, _, _ = select.select([self._sock], [], [], 0.0)
        return True

    def _reply(self, timeout: float) -> dict[str, Any]:
        """The server's next answer (the caller holds the lock)."""
        deadline = time.monotonic() + timeout
        while not self._replies:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return {"error": f"no answer within {timeout:g} s"}
            if not self._receive(remaining):
                return {"error": "the fork server is gone"}
        return self._replies.pop(0)

    def wait_for_news(self, timeout: float) -> None:
        """Wait at most ``timeout`` for the server to report something."""
        with self._lock:
            alive = self._receive(timeout)
        if not alive:
            time.sleep(max(0.0, timeout))

    def update(self) -> None:
        """Take the exits reported so far; once the server is gone, a child whose pid has gone
        counts as ended by SIGKILL (its lifeline's last resort), its status being unknowable."""
        with self._lock:
            self._receive(0.0)
            if self._gone:
                for pid in [pid for pid in self._running if not os.path.exists(f"/proc/{pid}")]:
                    self._running.pop(pid).returncode = -signal.SIGKILL

    # -- forking
    def spawn(
        self,
        argv: Sequence[str],
        env: dict[str, str],
        stderr: IO[bytes] | None,
        entry: str = AGENT_ENTRY,
        title: str | None = None,
    ) -> ForkedProcess:
        """Fork ``entry(argv)`` with ``env``; its stdout is the returned process's pipe, its
        stderr ``stderr`` (None: discarded); ``title``: its command line as ``ps`` shows it."""
        read_end, write_end = os.pipe()
        devnull = os.open(os.devnull, os.O_WRONLY) if stderr is None else None
        error_fd = devnull if devnull is not None else stderr.fileno()  # type: ignore[union-attr]
        request = json.dumps({"entry": entry, "argv": list(argv), "env": env, "title": title}).encode()
        with self._lock:
            try:
                socket.send_fds(self._sock, [request], [write_end, error_fd])
            except OSError as exc:
                os.close(read_end)
                raise ForkServerError(f"the fork server is gone: {exc}") from None
            finally:
                os.close(write_end)
                if devnull is not None:
                    os.close(devnull)
            reply = self._reply(30.0)
            if "pid" not in reply:
                os.close(read_end)
                raise ForkServerError(f"the fork server refused {entry}: {reply.get('error', reply)}")
            process = ForkedProcess(self, int(reply["pid"]), os.fdopen(read_end, "rb", buffering=0))
            if process.pid in self._unclaimed:
                process.returncode = self._unclaimed.pop(process.pid)
            else:
                self._running[process.pid] = process
        return process

    def close(self) -> None:
        """Hang up: the server ends its children and exits."""
        with contextlib.suppress(OSError):
            self._sock.close()


if __name__ == "__main__":
    sys.exit(main())
