"""A compute worker: one process, no sim and no agents, running a coordinator's computations.

``swarm worker --compute --run RUN --connect ENDPOINT`` registers with the coordinator as a swarm
worker does (a liveliness token ``swarm/{run}/coord/worker/{w}`` and a queryable that says it
runs computations) and serves its compute jobs one at a time: fetch the job's weights from the
coordinator (chunked, hash-checked; cached) unless the job needs none, run the described
computation (an evaluation's part, a batched sweep cell: :mod:`swarm_runtime.evaluation.compute_jobs`)
and send the result back chunked, tagged with its key. A job it cannot run is answered with a
failure and its reason; Ctrl-C or SIGTERM ends it.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key
from swarm_runtime.comm.blobs import BlobUnavailable, chunk_payloads
from swarm_runtime.comm.keys import CoordinatorKeys
from swarm_runtime.comm.messages import (
    JobMsg,
    MessageCounters,
)
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, data_publisher, open_session
from swarm_runtime.model.weights import ModelFileError
from swarm_runtime.nodes.inbox import Inbox
from swarm_runtime.nodes.worker import (
    CONNECT_RETRY_S,
    RoundWeights,
    answer_info,
    open_job,
    result_blob,
    send_failure,
)
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.supervise.signals import Terminated, raise_terminated

COMPUTE_AGENTS_MAX = 4096
"""What a compute worker registers as its largest team: it runs a part of any team size."""


class ComputeWorker:
    """Registers, then runs compute jobs until SIGTERM/SIGINT; :meth:`serve` returns the exit code."""

    def __init__(self, run_id: str, worker_id: str, zenoh: ZenohOptions, key: Key | None = None) -> None:
        self.worker_id = worker_id
        self.zenoh = zenoh
        self.key = key
        self.coord = CoordinatorKeys(run_id)
        self.inbox = Inbox()
        self.counters = MessageCounters()
        self.weights = RoundWeights()
        self.jobs_done = 0

    def _seal(self, key_expr: str, payload: bytes) -> bytes:
        return payload if self.key is None else self.key.seal(key_expr, payload)

    def _answer_info(self, query: Any) -> None:
        answer_info(query, self.coord, self.worker_id, self.key, COMPUTE_AGENTS_MAX, "compute")

    def serve(self) -> int:
        previous = signal.signal(signal.SIGTERM, raise_terminated)
        try:
            with open_session(self.zenoh, CONNECT_RETRY_S) as session, contextlib.ExitStack() as stack:
                sub = session.declare_subscriber(
                    self.coord.job(self.worker_id), self.inbox.sink(EventKind.JOB)
                )
                stack.callback(sub.undeclare)
                results = data_publisher(session, self.coord.result(self.worker_id), lossless=True)
                info = session.declare_queryable(self.coord.info(self.worker_id), self._answer_info)
                stack.callback(info.undeclare)
                token = session.liveliness().declare_token(self.coord.worker(self.worker_id))
                stack.callback(token.undeclare)
                print(f"READY worker {self.worker_id} (computations)", flush=True)
                try:
                    while True:  # one job at a time: the inbox holds the next ones
                        delivery = self.inbox.get(timeout=1.0)
                        if delivery is not None and delivery.kind == EventKind.JOB:
                            self._run_job(session, delivery.payload, results)
                except Terminated:
                    return exit_codes.TERMINATED
                except KeyboardInterrupt:
                    return exit_codes.INTERRUPTED
        except ZenohSetupError as exc:
            print(f"worker {self.worker_id}: error: {exc}", file=sys.stderr)
            return exc.exit_code
        finally:
            signal.signal(signal.SIGTERM, previous)

    def _fail(self, results: Any, job: JobMsg, reason: str) -> None:
        send_failure(results, self.key, self.coord.result(self.worker_id), self.worker_id, job, reason)

    def _run_job(self, session: Any, payload: bytes, results: Any) -> None:
        from swarm_runtime.evaluation.compute_jobs import needs_weights, run_compute_job

        received = time.monotonic()
        job = open_job(payload, self.key, self.coord.job(self.worker_id), self.counters)
        if job is None:
            return
        try:
            weights = None
            if needs_weights(job.config):
                weights = self.weights.get(session, self.coord, job)[1]
            fetched = time.monotonic()
            arrays, meta = run_compute_job(job.config, weights, job.initial_state)
        except (
            BlobUnavailable,
            ModelFileError,
            ValueError,
            KeyError,
            TypeError,
            OSError,
            RuntimeError,
        ) as exc:
            self._fail(results, job, f"{type(exc).__name__}: {exc}")
            return
        meta.update(
            job=job.job,
            attempt=job.attempt,
            weights_sha256=job.weights_sha256,
            worker=self.worker_id,
            timing={"setup_s": fetched - received, "steps_s": time.monotonic() - fetched, "teardown_s": 0.0},
        )
        result_key = self.coord.result(self.worker_id)
        for chunk in chunk_payloads(f"{job.job}#{job.attempt}", result_blob(arrays, meta)):
            results.put(self._seal(result_key, chunk))
        self.jobs_done += 1
