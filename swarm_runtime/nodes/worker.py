"""A worker: one simulation server and its agent processes, serving a trainer coordinator's episodes.

``swarm worker --run RUN --connect ENDPOINT [--agents-max N]`` starts the sim (``python -m
sim_server --worker …``) and N agents (``python -m agent --run RUN --worker W --id i``),
all kept for the worker's life. The sim waits for its agents, then registers with the
coordinator (a liveliness token ``swarm/{run}/coord/worker/{w}`` plus a queryable that says
what it can run) and serves jobs one at a time: fetch the job's weights from the
coordinator (chunked, hash-checked; cached), RESET its agents for a new episode, simulate it
lockstep or realtime as the job's run config says, END it, and send the trajectory back
(chunked, with its hash). A job it cannot run is answered with a failure; a lost agent ends
the worker (exit 5), and the coordinator hands the job to another worker.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Literal

import numpy as np
from zenoh import Query, Session

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key, TeamKeys, with_key
from swarm_runtime.comm.blobs import BlobUnavailable, chunk_payloads, fetch_blob
from swarm_runtime.comm.keys import CoordinatorKeys, RunKeys
from swarm_runtime.comm.messages import (
    DecodeError,
    EpisodeEndMsg,
    JobFailedMsg,
    JobMsg,
    MessageCounters,
    WorkerInfoMsg,
    decode,
    encode,
)
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, data_publisher, open_session
from swarm_runtime.files import npz_bytes
from swarm_runtime.model.weights import ModelFileError, ModelWeights, weights_from_bytes
from swarm_runtime.nodes.inbox import Delivery
from swarm_runtime.nodes.sim import SimCore, read_initial_state
from swarm_runtime.outputs.run_folder import agents_total, run_metrics
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.protocol.sim_episode import ForgedTraffic
from swarm_runtime.run_config import episode_config
from swarm_runtime.supervise.signals import Terminated, raise_terminated, wait_child

CONNECT_RETRY_S = 60.0
"""How long a worker keeps trying to reach its router (one started before the coordinator's)."""
WEIGHTS_FETCH_TIMEOUT_S = 30.0


def default_worker_id() -> str:
    """``{host}-{pid}`` with the characters a key chunk allows."""
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40]
    return f"{host or 'host'}-{os.getpid()}"


def result_blob(arrays: dict[str, Any], meta: dict[str, Any]) -> bytes:
    """A job's result: the trajectory arrays and a JSON ``meta`` entry, as .npz bytes."""
    return npz_bytes({**arrays, "meta": np.array(json.dumps(meta))})


class RoundWeights:
    """A worker's weights of the current round: fetched from the coordinator once (chunked,
    hash-checked) and kept, as bytes (what a sim serves its agents) and parsed, until a job of
    another round needs others."""

    def __init__(self) -> None:
        self._kept: tuple[str, bytes, ModelWeights] | None = None

    def get(self, session: Session, coord: CoordinatorKeys, job: JobMsg) -> tuple[bytes, ModelWeights]:
        if self._kept is None or self._kept[0] != job.weights_sha256:
            name = f"weights-{job.weights_version}"
            blob = fetch_blob(
                session, coord.weights(job.weights_version), name, job.weights_sha256, WEIGHTS_FETCH_TIMEOUT_S
            )
            self._kept = (
                job.weights_sha256,
                blob,
                weights_from_bytes(blob, f"weights version {job.weights_version}"),
            )
        return self._kept[1], self._kept[2]


def open_job(payload: bytes, key: Key | None, key_expr: str, counters: MessageCounters) -> JobMsg | None:
    """A message on a worker's job key: opened with its key (when it has one) and decoded; None,
    counted, when it is not an authentic job."""
    try:
        return decode(payload if key is None else key.open(key_expr, payload), JobMsg)
    except DecodeError as exc:
        counters.invalid(exc)
        return None


def answer_info(
    query: Query,
    coord: CoordinatorKeys,
    worker_id: str,
    key: Key | None,
    agents_max: int,
    kind: Literal["swarm", "compute"],
) -> None:
    """Answer the coordinator's registration query: what this worker runs, with the query's
    nonce, tagged with its key."""
    asked = query.payload.to_bytes() if query.payload is not None else b""
    info = WorkerInfoMsg(
        worker=worker_id,
        nonce=asked[:32].decode("ascii", errors="replace"),
        agents_max=agents_max,
        host=socket.gethostname()[:200],
        pid=os.getpid(),
        kind=kind,
    )
    key_expr = coord.info(worker_id)
    payload = encode(info)
    query.reply(key_expr, payload if key is None else key.seal(key_expr, payload))


def send_failure(
    publisher: Any, key: Key | None, key_expr: str, worker_id: str, job: JobMsg, reason: str
) -> None:
    """Tell the coordinator (on ``key_expr``, tagged with the worker's ``key``) that ``job`` failed, why."""
    print(f"worker {worker_id}: job {job.job} failed: {reason}", file=sys.stderr)
    failed = encode(JobFailedMsg(job=job.job, attempt=job.attempt, reason=reason[:300]))
    publisher.put(failed if key is None else key.seal(key_expr, failed))


class WorkerSim:
    """The worker's simulation server: one :class:`~swarm_runtime.nodes.sim.SimCore` for its
    swarm, an episode per job; :meth:`serve` returns the exit code."""

    def __init__(
        self,
        run_id: str,
        worker_id: str,
        agents_max: int,
        zenoh: ZenohOptions,
        ready_timeout_s: float = 60.0,
        key: Key | None = None,
    ) -> None:
        # A worker has no run config until its first job. Its key (comm/auth.py: its own under
        # the coordinator's) is its swarm's run key too.
        self.core = SimCore(RunKeys(run_id, worker_id), agents_max, zenoh, key, on_other=self._on_job)
        self.agents_max = agents_max
        self.key = key
        self.worker_id = worker_id
        self.coord = CoordinatorKeys(run_id)
        self.ready_timeout_s = ready_timeout_s
        self.jobs: deque[bytes] = deque()
        self.weights = RoundWeights()
        self.jobs_done = 0

    def _on_job(self, delivery: Delivery) -> None:
        if delivery.kind == EventKind.JOB:
            self.jobs.append(delivery.payload)  # one episode at a time: the next waits its turn
        else:
            self.core.counters.add(f"unhandled_{delivery.kind}")

    def _answer_info(self, query: Query) -> None:
        answer_info(query, self.coord, self.worker_id, self.key, self.agents_max, "swarm")

    def _to_coordinator(self, key_expr: str, payload: bytes) -> bytes:
        """Tagged with this worker's key, when it has one: the coordinator takes nothing else."""
        return payload if self.key is None else self.key.seal(key_expr, payload)

    def serve(self) -> int:
        """Wait for the agents, register, run jobs until SIGTERM/SIGINT or a lost agent."""
        previous = signal.signal(signal.SIGTERM, raise_terminated)
        code = exit_codes.FAILED
        core = self.core
        try:
            with open_session(core.zenoh) as session, contextlib.ExitStack() as stack:
                core.declare(session, stack)
                stack.callback(core.send_stop, "worker stopped")
                job_sub = session.declare_subscriber(
                    self.coord.job(self.worker_id), core.inbox.sink(EventKind.JOB)
                )
                stack.callback(job_sub.undeclare)
                result_pub = data_publisher(session, self.coord.result(self.worker_id), lossless=True)
                end_pub = data_publisher(session, core.keys.end, lossless=True)
                missing = core.wait_ready(range(self.agents_max), self.ready_timeout_s)
                if missing:
                    print(
                        f"worker {self.worker_id}: agents not ready: {missing} (no further agent "
                        f"became ready for {self.ready_timeout_s:g} s)",
                        file=sys.stderr,
                    )
                    return exit_codes.NOT_READY
                info = session.declare_queryable(self.coord.info(self.worker_id), self._answer_info)
                stack.callback(info.undeclare)
                # Registration last: a coordinator that sees the token can send a job at once.
                token = session.liveliness().declare_token(self.coord.worker(self.worker_id))
                stack.callback(token.undeclare)
                print(f"READY worker {self.worker_id} ({self.agents_max} agents)", flush=True)
                try:
                    while True:
                        if self.jobs:
                            outcome = self._run_job(session, self.jobs.popleft(), end_pub, result_pub)
                            if outcome is not None:
                                return outcome
                            continue
                        delivery = core.inbox.get(timeout=1.0)
                        if delivery is not None:
                            core.handle(delivery)
                        if lost := sorted(core.ever_alive - core.alive):
                            print(f"worker {self.worker_id}: agents {lost} lost; exiting", file=sys.stderr)
                            return exit_codes.AGENTS_LOST
                except Terminated:
                    code = exit_codes.TERMINATED
                except KeyboardInterrupt:
                    code = exit_codes.INTERRUPTED
                return code
        finally:
            signal.signal(signal.SIGTERM, previous)

    def _fail(self, result_pub: Any, job: JobMsg, reason: str) -> None:
        send_failure(result_pub, self.key, self.coord.result(self.worker_id), self.worker_id, job, reason)

    def _run_job(self, session: Session, payload: bytes, end_pub: Any, result_pub: Any) -> int | None:
        """One job, start to result; returns an exit code when the worker must end."""
        core = self.core
        received = time.monotonic()
        job = open_job(payload, self.key, self.coord.job(self.worker_id), core.counters)
        if job is None:
            return None
        try:
            config = episode_config(job.config, core.keys.run_id)
        except DecodeError as exc:
            # an authentic job this worker cannot run: answered, or the coordinator waits it out
            core.counters.invalid(exc)
            self._fail(result_pub, job, f"its run config is not one this worker runs ({exc})")
            return None
        if config.agents > self.agents_max:
            self._fail(
                result_pub, job, f"a team of {config.agents} exceeds this worker's {self.agents_max} agents"
            )
            return None
        try:
            blob, weights = self.weights.get(session, self.coord, job)
            core.begin(config, None)  # the next episode, no gap: the agents take only the next one
            core.task.check_weights(weights)
            initial = read_initial_state(core.task, job.initial_state, config.agents)
        except (BlobUnavailable, ModelFileError, ValueError, OSError, KeyError) as exc:
            self._fail(result_pub, job, str(exc))
            return None
        core.initial = initial
        core.serve_weights(session, job.weights_version, blob)
        try:
            refusal = core.reset_agents(job.weights_version, job.weights_sha256)
            if refusal is not None:
                self._fail(result_pub, job, refusal[1])
                return None
            stepping = time.monotonic()
            core.run_steps()
            core.take_held_actions()
        except ForgedTraffic as exc:
            # No trajectory of an episode whose control traffic was forged goes to a dataset.
            self._fail(result_pub, job, str(exc))
            self._end_episode(end_pub)
            return None
        stepped = time.monotonic()
        self._end_episode(end_pub)
        core.gather_reports()
        if core.episode.lost:
            self._fail(result_pub, job, f"agents {sorted(core.episode.lost)} lost during the episode")
            return exit_codes.AGENTS_LOST
        result = core.result()
        meta = {
            "job": job.job,
            "attempt": job.attempt,
            "weights_sha256": job.weights_sha256,
            "worker": self.worker_id,
            "episode": core.episode.episode,
            # what an episode costs besides its steps: weights, RESET and acks before; END and
            # reports after (the result's own transfer follows)
            "timing": {
                "setup_s": stepping - received,
                "steps_s": stepped - stepping,
                "teardown_s": time.monotonic() - stepped,
            },
            # what the run's metrics.json and messages.json's agents_total would hold (a sweep's
            # row takes the agents' drop counts and reported certificate from them)
            "metrics": run_metrics(config, core.task, result, exit_codes.OK, core.episode).model_dump(),
            "agents_total": agents_total(core.episode),
        }
        result_key = self.coord.result(self.worker_id)
        for chunk in chunk_payloads(
            f"{job.job}#{job.attempt}", result_blob(result.trajectory_arrays(), meta)
        ):
            result_pub.put(self._to_coordinator(result_key, chunk))
        self.jobs_done += 1
        return None

    def _end_episode(self, end_pub: Any) -> None:
        """END (tagged for every agent in a keyed swarm); the agents' reports are taken from now."""
        core = self.core
        core.episode.reports_open = True
        end = encode(EpisodeEndMsg(episode=core.episode.episode, nonce=core.episode.nonce))
        end_pub.put(core.broadcast(core.keys.end, end))


def worker_command(
    run_id: str,
    worker_id: str,
    zenoh: ZenohOptions | None,
    agents_max: int,
    agents_at_once: int | None = None,
    compute: bool = False,
) -> list[str]:
    """The ``swarm worker`` command line that starts this worker (for a launcher); ``compute``:
    a compute worker (no sim, no agents: ``agents_max`` and ``agents_at_once`` do not apply);
    ``zenoh`` None: the caller appends the Zenoh options (a host daemon: the plan's)."""
    if compute:
        size = ["--compute"]
    else:
        window = [] if agents_at_once is None else ["--agents-at-once", str(agents_at_once)]
        size = ["--agents-max", str(agents_max), *window]
    return [
        sys.executable,
        "-m",
        "swarm_runtime.cli",
        "worker",
        "--run",
        run_id,
        "--worker-id",
        worker_id,
        *size,
        *(zenoh.to_args() if zenoh is not None else []),
    ]


def run_worker(
    run_id: str,
    worker_id: str,
    zenoh: ZenohOptions,
    agents_max: int,
    logs: Path | None = None,
    ready_timeout_s: float = 60.0,
    agents_at_once: int | None = None,
    spawn_agents: bool = False,
    key: Key | None = None,
) -> int:
    """Start the worker's sim and agents and supervise them until the sim ends; returns its code.

    ``key``: this worker's secret (comm/auth.py); its sim gets it, each agent only its own derived
    one. None: the worker and its swarm run unauthenticated.

    At most ``agents_at_once`` agents start at a time (default :func:`start_window`); they are
    forked from a pre-loaded fork server unless ``spawn_agents``.
    Ctrl-C or SIGTERM ends every child (STOP, then SIGTERM, then SIGKILL); a child's death
    ends the worker too (the sim notices a lost agent; a lost sim ends the agents).
    """
    from swarm_runtime.supervise.launcher import (
        AgentStarter,
        drain_stdout,
        package_environment,
        process_group,
        start_window,
        wait_for_line,
    )

    try:
        with open_session(zenoh, CONNECT_RETRY_S):
            pass  # its router listens: the sim and agents, which try once, can connect now
    except ZenohSetupError as exc:
        print(f"worker {worker_id}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    env = package_environment()
    if logs is not None:
        logs.mkdir(parents=True, exist_ok=True)
    common = ["--run", run_id, "--worker", worker_id, *zenoh.to_args()]
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    code = exit_codes.FAILED
    try:
        with process_group() as group:
            try:
                sim = group.start(
                    "sim",
                    [
                        sys.executable,
                        "-m",
                        "sim_server",
                        *common,
                        "--agents-max",
                        str(agents_max),
                        "--ready-timeout",
                        str(ready_timeout_s),
                    ],
                    log_path=None if logs is None else logs / "sim.log",
                    stdout=subprocess.PIPE,
                    env=with_key(env, key),
                    stderr_to_log=logs is not None,
                )
                team_keys = None if key is None else TeamKeys(key)
                # A few agents at a time, as swarm run does: hundreds starting at once on a few
                # cores starve each other's sessions.
                starter = AgentStarter(
                    group, agents_at_once or start_window(), ready_timeout_s, spawn=spawn_agents
                )
                for i in range(agents_max):
                    starter.add(
                        f"agent {i}",
                        [*common, "--id", str(i)],
                        None if logs is None else logs / f"agent_{i}.log",
                        with_key(env, None if team_keys is None else team_keys.agent(i)),
                    )
                while not starter.done and sim.process.poll() is None:
                    starter.advance(0.2)
                try:
                    # The sim bounds its own wait (ready_timeout_s per agent that becomes ready).
                    ready = wait_for_line(sim, b"READY", ready_timeout_s * (agents_max + 1) + 30.0)
                except RuntimeError:
                    returncode = sim.process.poll()
                    ended = None if returncode is None else exit_codes.from_returncode(returncode)
                    return exit_codes.NOT_READY if ended in (None, exit_codes.OK) else ended
                print(ready.decode(errors="replace"), flush=True)
                drain_stdout(sim)
                code = exit_codes.from_returncode(wait_child(sim.process))
            except KeyboardInterrupt:
                code = exit_codes.INTERRUPTED
            except Terminated:
                code = exit_codes.TERMINATED
    finally:
        signal.signal(signal.SIGTERM, previous)
    return code
