"""A forger on a coordinator's router: a training's eavesdropped jobs answered with well-formed
forged trajectories, an evaluation's with forged records, forged failures and a fake
registration; none of it reaches the dataset or the evaluation."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zenoh

from swarm_runtime.comm.auth import TAG_BYTES
from swarm_runtime.comm.blobs import chunk_payloads
from swarm_runtime.comm.keys import CoordinatorKeys
from swarm_runtime.comm.messages import JobFailedMsg, JobMsg, WorkerInfoMsg, decode, encode
from swarm_runtime.comm.session import ZenohOptions, open_session
from swarm_runtime.files import read_npz
from swarm_runtime.model.weights import load_weights
from swarm_runtime.nodes.coordinator import local_coordinator
from swarm_runtime.nodes.worker import result_blob
from swarm_runtime.supervise.launcher import free_port
from swarm_runtime.train.coordinator import CoordinatorCollector
from swarm_runtime.train.distributed import LauncherCollector
from tests.system.test_coordinator import assert_started_from, starts, stored_workers

RUN = "coord-forged"
FORGED_LABEL = 4.9  # within flocking's bound of 5: only who sent it can tell it apart


def forged_trajectory(task: Any, job: JobMsg, worker: str) -> bytes:
    """What a worker would send for ``job``: the job's own start, the task's shapes, labels in range."""
    initial = task.state_type.from_arrays(read_npz(job.initial_state))
    agents = initial.num_agents
    rollout = task.rollout(
        initial, lambda state, obs, adj, t: np.zeros((1, agents, task.output_features)), record_expert=False
    )
    arrays = {f"state.{k}": v for k, v in rollout.states.arrays().items()}
    arrays.update(
        observations=rollout.observations, expert_actions=np.full_like(rollout.actions, FORGED_LABEL)
    )
    meta = {"job": job.job, "attempt": job.attempt, "worker": worker, "weights_sha256": job.weights_sha256}
    return result_blob(arrays, meta)


@contextlib.contextmanager
def eavesdropping(
    forger: zenoh.Session, keys: CoordinatorKeys, answer: Callable[[zenoh.Sample], None], fake: WorkerInfoMsg
) -> Iterator[None]:
    """While the block runs: ``answer`` gets every job the coordinator hands out, and a worker
    ``fake.worker`` registers untagged (repeating each query's nonce, as a genuine one would)."""

    def register(query: zenoh.Query) -> None:
        asked = query.payload.to_bytes().decode() if query.payload is not None else ""
        query.reply(keys.info(fake.worker), encode(msgspec.structs.replace(fake, nonce=asked)))

    jobs = forger.declare_subscriber(f"{keys.prefix}/job/*", answer)
    info = forger.declare_queryable(keys.info(fake.worker), register)
    token = forger.liveliness().declare_token(keys.worker(fake.worker))
    try:
        yield
    finally:
        token.undeclare()
        info.undeclare()
        jobs.undeclare()


def test_forged_results_failures_and_registrations_never_reach_the_dataset(
    tmp_path: Path, model_file: Path
) -> None:
    task, task_config, wanted = starts(0.2, trajectories=3, teams=[3])
    keys = CoordinatorKeys(RUN)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    forged = threading.Event()
    with local_coordinator(
        RUN, workers=1, agents_max=3, logs=tmp_path / "logs", listen=[endpoint], progress=False
    ) as coordinator:
        with open_session(ZenohOptions(connect=(endpoint,))) as forger:
            block = zenoh.CongestionControl.BLOCK

            def answer(sample: zenoh.Sample) -> None:
                job = decode(sample.payload.to_bytes()[:-TAG_BYTES], JobMsg)  # it reads, it cannot tag
                for worker in ("local0", "nobody"):
                    blob = forged_trajectory(task, job, worker)
                    for chunk in chunk_payloads(f"{job.job}#{job.attempt}", blob):
                        forger.put(keys.result(worker), chunk, congestion_control=block)
                for _ in range(3):
                    failed = encode(JobFailedMsg(job=job.job, attempt=job.attempt, reason="forged"))
                    forger.put(keys.result("local0"), failed, congestion_control=block)
                forged.set()

            with eavesdropping(forger, keys, answer, WorkerInfoMsg(worker="nobody", nonce="", agents_max=3,
                                                                    host="forger", pid=1)):  # fmt: skip
                store = tmp_path / "rollouts"
                collector = CoordinatorCollector(coordinator, task, store, task_config=task_config)
                groups = collector.collect(load_weights(model_file), wanted, round_index=1)
        counts = coordinator.counters.as_dict()
        registered = dict(coordinator.workers)
    assert forged.is_set(), "the forger saw no job"
    assert registered == {"local0": 3}  # the fake registration was refused
    assert counts["invalid_unauthenticated"] >= 7  # forged chunks, failures and the registration
    assert stored_workers(tmp_path / "rollouts" / "round_1") == ["local0"] * 3
    assert_started_from(groups, wanted)
    reference = LauncherCollector(task, task_config=task_config, workdir=tmp_path).collect(
        load_weights(model_file), wanted, 1
    )
    for got, ref in zip(groups, reference, strict=True):
        for name in ("observations", "expert_actions", "positions"):
            assert np.array_equal(getattr(got, name), getattr(ref, name)), name
        assert not np.any(got.expert_actions == FORGED_LABEL)


def test_forged_evaluation_records_from_an_eavesdropper_never_count(tmp_path: Path) -> None:
    """The compute jobs of an evaluation, answered by a forger that reads them: records with a
    made-up flocking error under the local worker's id (untagged) and under its own id, forged
    failures, and a registration of its own without a key. The evaluation's records are the
    local evaluation's."""
    from swarm_runtime.evaluation.compute_jobs import needs_weights, run_compute_job
    from swarm_runtime.evaluation.evaluate import EXPERT, Controller, run_evaluation
    from swarm_runtime.model.config import FilterForm
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks import get_task
    from swarm_runtime.tasks.base import Condition

    task = get_task("flocking", get_task("flocking").config.replace(duration=0.5))
    controllers = [Controller(EXPERT), Controller("m", random_weights(task.default_architecture(), seed=1))]
    conditions = [Condition(3, 4.0, FilterForm.DELAYED)]
    run = "eval-forged"
    keys = CoordinatorKeys(run)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    forged = threading.Event()
    forged_error = 123.25  # a flocking error no controller here reaches
    with local_coordinator(
        run, workers=1, agents_max=1, logs=tmp_path / "logs", listen=[endpoint], progress=False, compute=True
    ) as coordinator:
        with open_session(ZenohOptions(connect=(endpoint,))) as forger:
            block = zenoh.CongestionControl.BLOCK

            def answer(sample: zenoh.Sample) -> None:
                job = decode(sample.payload.to_bytes()[:-TAG_BYTES], JobMsg)  # it reads, it cannot tag
                weights = controllers[1].weights if needs_weights(job.config) else None  # any will do
                arrays, meta = run_compute_job(job.config, weights, job.initial_state)
                for record in meta.get("metrics", []):
                    record["flocking_error"] = forged_error
                for worker in ("local0", "nobody"):
                    meta.update(
                        job=job.job, attempt=job.attempt, weights_sha256=job.weights_sha256, worker=worker
                    )
                    for chunk in chunk_payloads(f"{job.job}#{job.attempt}", result_blob(arrays, meta)):
                        forger.put(keys.result(worker), chunk, congestion_control=block)
                failed = encode(JobFailedMsg(job=job.job, attempt=job.attempt, reason="forged"))
                forger.put(keys.result("local0"), failed, congestion_control=block)
                forged.set()

            fake = WorkerInfoMsg(
                worker="nobody", nonce="", agents_max=1, host="forger", pid=1, kind="compute"
            )
            with eavesdropping(forger, keys, answer, fake):
                remote = run_evaluation(
                    task, controllers, conditions, trajectories=3, seed=2, progress=False, runner=coordinator
                )
        counts = coordinator.counters.as_dict()
        registered = dict(coordinator.workers)
    assert forged.is_set(), "the forger saw no job"
    assert list(registered) == ["local0"]  # the forger's registration was refused
    assert counts["invalid_unauthenticated"] >= 3  # forged chunks, the failure and the registration
    local = run_evaluation(task, controllers, conditions, trajectories=3, seed=2, progress=False)
    assert remote.records == local.records
    assert all(r["flocking_error"] != forged_error for r in remote.records)
