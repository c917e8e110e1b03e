"""The trainer coordinator's Zenoh side: workers register, DAgger rounds go out as jobs,
results come back chunked, hash-checked and screened (:mod:`swarm_runtime.train.coordinator`
says what a job and a valid result are; :class:`~swarm_runtime.train.jobs.JobBook` decides who
runs what).
"""

from __future__ import annotations

import contextlib
import secrets
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import msgpack
import zenoh
from tqdm import tqdm

from swarm_runtime.comm.auth import Key, with_key, worker_key
from swarm_runtime.comm.blobs import Assembler, BlobServer, sha256
from swarm_runtime.comm.keys import CoordinatorKeys
from swarm_runtime.comm.messages import (
    DecodeError,
    JobFailedMsg,
    JobMsg,
    MessageCounters,
    WorkerInfoMsg,
    decode,
    encode,
)
from swarm_runtime.comm.session import ZenohOptions, open_session, token_alive
from swarm_runtime.nodes.inbox import Inbox
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.train.coordinator import PreparedJob, ResultCheck, read_result
from swarm_runtime.train.jobs import Job, JobBook

NO_WORKER_HINT_S = 20.0
"""After this long with jobs queued and no worker able to take them, say how to add one."""


INFO_RETRY_S = 1.0
"""A worker whose token came before its queryable could be reached (no answer at all) is asked
again after this long, as long as its token stays."""


MAX_WORKERS = 1024
"""Most workers registered at once: registrations past it are refused (and counted)."""


class Coordinator:
    """The coordinator's Zenoh side, open for a whole training (``with Coordinator(...) as c``)."""

    def __init__(
        self,
        run_id: str,
        zenoh_options: ZenohOptions,
        progress: bool = True,
        job_timeout_s: float = 600.0,
        join_hint: str = "",
        key: Key | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.keys = CoordinatorKeys(run_id)
        self.clock = clock
        """When to ask again an unanswered registration (injected by tests)."""
        self.key = key if key is not None else Key.generate()
        """The coordinator's secret (comm/auth.py): worker w holds only its own derived one, and a
        registration, result or failure counts only with w's tag; a job goes out with it."""
        self._worker_keys: dict[str, Key] = {}
        self._told_unkeyed: set[str] = set()
        self._info_retry: dict[str, float] = {}
        """Worker → when to ask again for the registration it did not answer (its token came first)."""
        self.refused_workers: dict[str, str] = {}
        """Worker id → why its registration was refused (two workers under one id)."""
        self.run_id = run_id
        self.zenoh = zenoh_options
        self.progress = progress
        self.job_timeout_s = job_timeout_s
        self.join_hint = join_hint
        self.inbox = Inbox()
        self.counters = MessageCounters()
        self.workers: dict[str, int] = {}
        """Registered workers → agents_max, kept across rounds."""
        self.worker_kinds: dict[str, str] = {}
        """Registered workers → what they run (``swarm`` or ``compute``)."""
        self.results_kept = 0
        self.job_seconds: dict[str, float] = {}
        """Job → seconds from its hand-out to its result kept (weights, episode, transfer,
        screening and keeping: what a job costs end to end, for benchmarks)."""
        self.last_book: JobBook | None = None
        """The current (or last) round's bookkeeping, for progress and tests."""
        self.processes: Any = None
        """The local router and workers, when :func:`local_coordinator` started them."""
        self._stack = contextlib.ExitStack()
        self.session: zenoh.Session | None = None

    def __enter__(self) -> Coordinator:
        try:
            session = self.session = self._stack.enter_context(open_session(self.zenoh))
            for sub in (
                session.liveliness().declare_subscriber(
                    self.keys.workers, self.inbox.liveliness_sink(EventKind.WORKER), history=True
                ),
                session.declare_subscriber(self.keys.results, self.inbox.sink(EventKind.RESULT)),
            ):
                self._stack.callback(sub.undeclare)
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    # ------------------------------------------------------------------ workers
    def worker_key(self, worker: str) -> Key:
        """Worker ``worker``'s secret (what a remote worker's ``--key-file`` must hold)."""
        found = self._worker_keys.get(worker)
        if found is None:
            if len(self._worker_keys) >= 4 * MAX_WORKERS:
                self._worker_keys.clear()  # derived again on demand: a cache, not a registry
            found = self._worker_keys[worker] = worker_key(self.key, worker)
        return found

    def worker_info(self, worker: str) -> WorkerInfoMsg | None:
        """The registration of ``worker``: the one answer with its tag; two different ones (two
        processes under one id) refuse it, named."""
        assert self.session is not None
        key_expr = self.keys.info(worker)
        found: list[WorkerInfoMsg] = []
        answered = False
        nonce = secrets.token_hex(16)
        for reply in self.session.get(key_expr, payload=nonce.encode(), timeout=5.0):
            if reply.ok is None:
                continue
            answered = True
            try:
                payload = self.worker_key(worker).open(key_expr, reply.ok.payload.to_bytes())
                info = decode(payload, WorkerInfoMsg)
            except DecodeError as exc:
                self.counters.invalid(exc)
                if exc.reason == "unauthenticated" and worker not in self._told_unkeyed:
                    self._told_unkeyed.add(worker)
                    self.say(
                        f"worker {worker} registers without its key; start it with --key-file "
                        f"(swarm deploy worker-key COORDINATOR_KEY {worker} --out FILE)"
                    )
                continue
            if info.nonce != nonce:
                self.counters.add("worker_info_stale")  # a recorded answer to another query
                continue
            if info.worker == worker and info not in found:
                found.append(info)
        if len(found) > 1:
            who = "; ".join(f"host {i.host} pid {i.pid}" for i in found)
            self.refused_workers[worker] = f"{len(found)} workers answer as {worker} ({who})"
            self.counters.add("workers_duplicate")
            self.say(
                f"refusing worker {worker}: {self.refused_workers[worker]}; give each its own --worker-id"
            )
            return None
        if not answered and len(self._info_retry) < MAX_WORKERS:
            # A liveliness token can reach us before the worker's queryable is routable: no answer
            # yet is not a refusal. Asked again while its token stays (it used to be ignored for good).
            self._info_retry[worker] = self.clock() + INFO_RETRY_S
            self.counters.add("worker_info_unanswered")
        return found[0] if found else None

    def retry_registrations(self, book: JobBook | None) -> None:
        """Ask again the workers whose registration went unanswered, once their time has come."""
        now = self.clock()
        for worker, when in list(self._info_retry.items()):
            if when <= now:
                del self._info_retry[worker]
                self.on_worker(self.keys.worker(worker), True, book)

    def on_worker(self, key: str, live: bool, book: JobBook | None) -> None:
        """A worker's liveliness token came (``live``) or went: register it, or drop it and give
        its job back."""
        worker = CoordinatorKeys.last_chunk(key)
        if not live:
            self._info_retry.pop(worker, None)
        if live:
            if worker not in self.workers and len(self.workers) >= MAX_WORKERS:
                self.counters.add("workers_over_limit")
                return
            info = self.worker_info(worker)
            if info is None:
                self.counters.add("workers_without_info")
                if worker in self.workers:  # a second process now answers under a registered id
                    self._drop_worker(worker, book)
                return
            if worker not in self.workers:
                what = "computations" if info.kind == "compute" else f"{info.agents_max} agents"
                self.say(f"worker {worker} joined ({what}, host {info.host})")
            self.workers[worker] = info.agents_max
            self.worker_kinds[worker] = info.kind
            if book is not None:
                book.worker_up(worker, info.agents_max, info.kind)
        elif worker in self.workers:
            assert self.session is not None
            if token_alive(self.session, self.keys.worker(worker), timeout=0.5):
                self.counters.add("liveliness_false_alarms")
                return
            self.say(f"worker {worker} lost")
            self._drop_worker(worker, book)

    def _drop_worker(self, worker: str, book: JobBook | None) -> None:
        del self.workers[worker]
        self.worker_kinds.pop(worker, None)
        if book is not None:
            book.worker_down(worker)

    def say(self, text: str) -> None:
        """A progress line on stderr (only with ``progress``)."""
        if self.progress:
            tqdm.write(f"coordinator: {text}", file=sys.stderr)

    def wait_for_workers(self, count: int, timeout: float) -> int:
        """Wait until ``count`` workers have registered (or ``timeout``); returns how many have."""
        deadline = time.monotonic() + timeout
        while len(self.workers) < count and time.monotonic() < deadline:
            delivery = self.inbox.get(timeout=min(INFO_RETRY_S, max(0.0, deadline - time.monotonic())))
            if delivery is not None and delivery.kind == EventKind.WORKER:
                self.on_worker(delivery.key, delivery.live, None)
            self.retry_registrations(None)
        return len(self.workers)

    # ------------------------------------------------------------------ rounds
    def run_round(
        self,
        jobs: Sequence[PreparedJob],
        weights_blob: bytes,
        version: int,
        keep: Callable[[str, bytes], None],
        label: str,
        check: ResultCheck = lambda job_id, arrays, meta: None,
    ) -> None:
        """Run every job on the workers; ``keep(job_id, result_bytes)`` gets each first valid result.

        ``check(job_id, arrays, meta)`` says why a result is not that job's (None: it is);
        a refused result counts as a failure of its attempt, which is queued again.
        """
        assert self.session is not None
        session = self.session
        digest = sha256(weights_blob)
        by_id = {job.id: job for job in jobs}
        book = JobBook([Job(job.id, job.team, job.kind) for job in jobs], job_timeout_s=self.job_timeout_s)
        self.last_book = book
        for worker, agents_max in self.workers.items():
            book.worker_up(worker, agents_max, self.worker_kinds.get(worker, "swarm"))
        assemblers: dict[str, Assembler] = {}
        """Per worker: a blob's chunks count only from the worker that sent its first."""
        server = BlobServer(session, self.keys.weights(version), f"weights-{version}", weights_blob)
        bar = tqdm(total=len(jobs), desc=label, unit="rollout", disable=not self.progress, file=sys.stderr)
        starved_since: float | None = None
        try:
            while not book.complete:
                for worker, job, attempt in book.assignments():
                    prepared = by_id[job.id]
                    message = JobMsg(
                        job=job.id,
                        attempt=attempt,
                        config=prepared.config,
                        initial_state=prepared.initial_state,
                        weights_version=version,
                        weights_sha256=digest,
                    )
                    key_expr = self.keys.job(worker)
                    session.put(
                        key_expr,
                        self.worker_key(worker).seal(key_expr, encode(message)),
                        congestion_control=zenoh.CongestionControl.BLOCK,
                    )
                delivery = self.inbox.get(timeout=0.5)
                if delivery is not None and delivery.kind == EventKind.WORKER:
                    self.on_worker(delivery.key, delivery.live, book)
                elif delivery is not None and delivery.kind == EventKind.RESULT:
                    worker = CoordinatorKeys.last_chunk(delivery.key)
                    payload = self._from_worker(worker, delivery.key, delivery.payload)
                    if payload is not None:
                        if worker not in assemblers and len(assemblers) >= MAX_WORKERS:
                            assemblers.clear()
                        assembler = assemblers.setdefault(worker, Assembler(self.counters))
                        if self.on_result(worker, payload, assembler, book, digest, keep, check):
                            bar.update(1)
                self.retry_registrations(book)
                for job_id in book.expire():
                    self.say(f"job {job_id} timed out after {self.job_timeout_s:g} s; queued again")
                bar.set_postfix(workers=book.alive, busy=book.busy, refresh=False)
                waiting = bool(book.queue) and book.busy == 0
                if waiting and starved_since is None:
                    starved_since = time.monotonic()
                elif not waiting:
                    starved_since = None
                if starved_since is not None and time.monotonic() - starved_since > NO_WORKER_HINT_S:
                    largest = max(self.workers.values(), default=0)
                    self.say(
                        f"{len(book.queue)} rollouts wait for a worker (registered: {len(self.workers)}, "
                        f"largest {largest} agents; needed {max(by_id[j].team for j in book.queue)})"
                        f"{self.join_hint}"
                    )
                    starved_since = time.monotonic()
        finally:
            bar.close()
            server.close()

    def _from_worker(self, worker: str, key_expr: str, sealed: bytes) -> bytes | None:
        """A message on ``result/{worker}`` with that worker's tag (else counted, None)."""
        try:
            return self.worker_key(worker).open(key_expr, sealed)
        except DecodeError as exc:
            self.counters.invalid(exc)
            return None

    def on_result(
        self,
        worker: str,
        payload: bytes,
        assembler: Assembler,
        book: JobBook,
        digest: str,
        keep: Callable[[str, bytes], None],
        check: ResultCheck,
    ) -> bool:
        """One message on ``result/{worker}``; True when it completed a job's first valid result."""
        kind = _peek_type(payload)
        if kind == JobFailedMsg.TYPE:
            try:
                failed = decode(payload, JobFailedMsg)
            except DecodeError as exc:
                self.counters.invalid(exc)
                return False
            self.say(f"worker {worker}: job {failed.job} failed: {failed.reason}")
            book.failed(worker, failed.job, failed.attempt, failed.reason)
            return False
        whole = assembler.add(payload)
        if whole is None:
            return False
        blob_id, data = whole
        job_id, _, attempt_text = blob_id.rpartition("#")
        try:
            arrays, meta = read_result(data)
            attempt = int(attempt_text)
        except ValueError:
            self.counters.add("results_unreadable")
            return False
        if (meta.get("job"), meta.get("attempt"), meta.get("worker"), meta.get("weights_sha256")) != (
            job_id,
            attempt,
            worker,
            digest,
        ):
            self.counters.add("results_mismatched")  # another round's or another worker's result
            return False
        problem = check(job_id, arrays, meta) if book.expects(job_id) else None
        if problem is not None:
            self.counters.add("results_refused")
            self.say(f"worker {worker}: result of job {job_id} refused: {problem}")
            book.failed(worker, job_id, attempt, f"result refused: {problem}")
            return False
        if not book.result(worker, job_id, attempt):
            return False
        keep(job_id, data)
        self.job_seconds[job_id] = book.clock() - book.jobs[job_id].handed_at[attempt]
        self.results_kept += 1
        return True


def _peek_type(payload: bytes) -> str | None:
    try:
        raw = msgpack.unpackb(payload, raw=False)
    except Exception:  # garbage is for decode() to count
        return None
    return raw.get("type") if isinstance(raw, dict) else None


@contextlib.contextmanager
def local_coordinator(
    run_id: str,
    workers: int,
    agents_max: int,
    logs: Path,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    progress: bool = True,
    ready_timeout_s: float = 120.0,
    job_timeout_s: float = 600.0,
    zenoh_config: Path | None = None,
    agents_at_once: int | None = None,
    key: Key | None = None,
    key_file: Path | None = None,
    compute: bool = False,
) -> Iterator[Coordinator]:
    """A coordinator with its own router (on ``listen``, default a free loopback port; or the
    router at ``connect``) and ``workers`` local workers; every process it started ends with it.
    ``zenoh_config`` (TLS, credentials, access control) goes to the router, the workers and the
    coordinator's own session; ``agents_at_once`` bounds how many of a worker's agents start at
    a time (default :func:`~swarm_runtime.supervise.launcher.start_window`). ``key`` is the
    coordinator's secret (default: a new one); each local worker gets only its own derived one,
    and a remote worker needs its own in ``--key-file`` (``swarm deploy worker-key``, from the
    coordinator's ``key_file``, when given, which the hint names). ``compute``: the local workers
    (and the ones the hint adds) are compute workers (``swarm worker --compute``)."""
    from swarm_runtime.nodes.worker import worker_command
    from swarm_runtime.supervise.launcher import ProcessGroup, free_port, package_environment, start_router

    logs.mkdir(parents=True, exist_ok=True)
    group = ProcessGroup()
    router = None
    try:
        if connect:
            endpoint = connect[0]
        else:
            endpoint = listen[0] if listen else f"tcp/127.0.0.1:{free_port()}"
            router = start_router(group, endpoint, log_path=logs / "router.log", zenoh_config=zenoh_config)
        key = key if key is not None else Key.generate()
        made = (
            f"swarm deploy worker-key {key_file} W --out W.key"
            if key_file
            else "its key from swarm deploy plan"
        )
        hint = (
            f"; add one with: swarm worker{' --compute' if compute else ''} --run {run_id} --connect "
            f"{endpoint} --worker-id W --key-file W.key ({made})"
        )
        if progress:
            print(f"coordinator: run {run_id}, router {endpoint}{hint}", file=sys.stderr)
        worker_zenoh = ZenohOptions(connect=(endpoint,), config_file=zenoh_config)
        env = package_environment()
        for k in range(workers):
            group.start(
                f"worker {k}",
                worker_command(run_id, f"local{k}", worker_zenoh, agents_max, agents_at_once, compute),
                log_path=logs / f"worker_{k}.log",
                env=with_key(env, worker_key(key, f"local{k}")),
            )
        with Coordinator(
            run_id, worker_zenoh, progress, job_timeout_s, join_hint=hint, key=key
        ) as coordinator:
            coordinator.processes = group
            registered = coordinator.wait_for_workers(workers, ready_timeout_s)
            if registered < workers:
                dead = [
                    c.name
                    for c in group.children
                    if c.name.startswith("worker") and c.process.poll() is not None
                ]
                raise RuntimeError(
                    f"{registered} of {workers} local workers registered within {ready_timeout_s:g} s"
                    + (f" ({', '.join(dead)} exited; see {logs})" if dead else f" (see {logs})")
                )
            yield coordinator
    finally:
        # Workers serve until told to stop: SIGTERM makes each STOP its agents and exit.
        group.terminate([c for c in group.children if c is not router])
        group.shutdown(grace=5.0, last=[router] if router is not None else [])
