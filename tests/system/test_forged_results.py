"""A forger on a training's router: eavesdropped jobs answered with well-formed forged
trajectories, forged failures and a fake registration; none of it reaches the dataset."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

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

            def register(query: zenoh.Query) -> None:
                info = WorkerInfoMsg(worker="nobody", agents_max=3, host="forger", pid=1)
                query.reply(keys.info("nobody"), encode(info))

            jobs = forger.declare_subscriber(f"{keys.prefix}/job/*", answer)
            info = forger.declare_queryable(keys.info("nobody"), register)
            token = forger.liveliness().declare_token(keys.worker("nobody"))
            store = tmp_path / "rollouts"
            collector = CoordinatorCollector(coordinator, task, store, task_config=task_config)
            groups = collector.collect(load_weights(model_file), wanted, round_index=1)
            token.undeclare()
            info.undeclare()
            jobs.undeclare()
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
