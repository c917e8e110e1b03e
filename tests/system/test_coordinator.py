"""The trainer coordinator with real workers: equal to the serial launcher, and robust to faults."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import with_key
from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.model.weights import load_weights, random_weights
from swarm_runtime.nodes.coordinator import local_coordinator
from swarm_runtime.nodes.worker import worker_command
from swarm_runtime.supervise.launcher import ProcessGroup, free_port, package_environment, start_router
from swarm_runtime.tasks import get_task
from swarm_runtime.train.coordinator import CoordinatorCollector, read_result
from swarm_runtime.train.dataset import DatasetConfig, TrajectoryGroup, generate_expert_dataset
from swarm_runtime.train.distributed import LauncherCollector
from tests.system.conftest import ROOT, descendants, outliving


def starts(
    duration: float, trajectories: int, teams: list[int]
) -> tuple[Any, dict[str, Any], list[TrajectoryGroup]]:
    task_config = {"duration": duration}
    task = get_task("flocking", get_task("flocking").config.replace(**task_config))
    dataset = generate_expert_dataset(
        task, DatasetConfig(trajectories=trajectories, team_sizes=teams, split=(1.0, 0.0, 0.0))
    )
    return task, task_config, dataset.split("train")


def stored_workers(folder: Path) -> list[str]:
    return sorted(read_result(p.read_bytes())[1]["worker"] for p in folder.glob("*.npz"))


def assert_started_from(groups: list[TrajectoryGroup], wanted: list[TrajectoryGroup]) -> None:
    assert [g.size for g in groups] == [g.size for g in wanted]
    for got, start in zip(groups, wanted, strict=True):
        np.testing.assert_array_equal(got.positions[:, 0], start.initial["positions"])


def test_a_round_on_two_workers_equals_the_serial_launcher_bit_for_bit(
    tmp_path: Path, model_file: Path
) -> None:
    task, task_config, wanted = starts(0.2, trajectories=4, teams=[3, 4])
    weights = load_weights(model_file)
    # Two of each worker's four agents start at a time: the start window must not change a bit.
    with local_coordinator(
        "coord-eq", workers=2, agents_max=4, logs=tmp_path / "logs", agents_at_once=2
    ) as coordinator:
        collector = CoordinatorCollector(coordinator, task, tmp_path / "rollouts", task_config=task_config)
        groups = collector.collect(weights, wanted, round_index=1)
    # both workers ran episodes, in parallel
    assert set(stored_workers(tmp_path / "rollouts" / "round_1")) == {"local0", "local1"}
    reference = LauncherCollector(task, task_config=task_config, workdir=tmp_path).collect(weights, wanted, 1)
    for got, ref in zip(groups, reference, strict=True):
        for name in ("observations", "expert_actions", "positions", "origin", "split"):
            assert np.array_equal(getattr(got, name), getattr(ref, name)), name
    assert_started_from(groups, wanted)
    for got, start in zip(groups, wanted, strict=True):
        assert np.all(got.origin == 1) and np.abs(got.expert_actions).max() > 0
        assert not np.allclose(got.observations, start.observations)  # the GGNN drove, not the expert


@pytest.mark.slow  # CI time; a lost worker's jobs going back to the queue is covered by test_jobs (unit)
def test_kill_9_of_a_worker_mid_round_loses_and_repeats_nothing(tmp_path: Path, model_file: Path) -> None:
    task, task_config, wanted = starts(0.6, trajectories=8, teams=[3])
    weights = load_weights(model_file)
    with local_coordinator("coord-kill", workers=2, agents_max=3, logs=tmp_path / "logs") as coordinator:
        collector = CoordinatorCollector(coordinator, task, tmp_path / "rollouts", task_config=task_config)
        outcome: dict[str, Any] = {}

        def collect() -> None:
            try:
                outcome["groups"] = collector.collect(weights, wanted, round_index=2)
            except BaseException as exc:  # reported by the assertion below
                outcome["error"] = exc

        thread = threading.Thread(target=collect)
        thread.start()
        victim = next(c for c in coordinator.processes.children if c.name == "worker 0")
        deadline = time.monotonic() + 120
        # kill it while it runs an episode, after the round has produced something
        while time.monotonic() < deadline:
            book = coordinator.last_book
            busy = book is not None and "local0" in book.workers and book.workers["local0"].job is not None
            if busy and book is not None and book.done:
                break
            time.sleep(0.02)
        victims = {victim.pid} | descendants(victim.pid)
        os.kill(victim.pid, signal.SIGKILL)
        thread.join(timeout=180)
        assert not thread.is_alive(), "the round did not complete"
        assert "error" not in outcome, outcome.get("error")
        book = coordinator.last_book
        assert book is not None
        assert book.counts["workers_lost"] == 1 and book.counts["jobs_requeued"] >= 1
        assert coordinator.results_kept == 8 and book.complete
    groups = outcome["groups"]
    assert_started_from(groups, wanted)
    assert len(list((tmp_path / "rollouts" / "round_2").glob("*.npz"))) == 8
    assert outliving(victims, within=10) == set(), "the killed worker's sim or agents outlived it"


@pytest.mark.slow  # the default suite's time: chained routers are covered by test_two_hosts/test_runtime
def test_a_worker_behind_a_second_router_takes_part_and_a_restarted_one_is_used_again(
    tmp_path: Path, model_file: Path
) -> None:
    task, task_config, wanted = starts(0.2, trajectories=3, teams=[3])
    weights = load_weights(model_file)
    hub = f"tcp/127.0.0.1:{free_port()}"
    with local_coordinator(
        "coord-chain", workers=0, agents_max=3, logs=tmp_path / "logs", listen=[hub]
    ) as coordinator:
        group = ProcessGroup()
        try:
            edge = f"tcp/127.0.0.1:{free_port()}"
            start_router(group, edge, connect=[hub])  # the remote host's router, chained to the hub
            remote = ZenohOptions(connect=(edge,))
            keyed = with_key(package_environment(), coordinator.worker_key("far"))  # its own key only
            group.start(
                "remote worker",
                worker_command("coord-chain", "far", remote, 3),
                log_path=tmp_path / "w1.log",
                env=keyed,
            )
            assert coordinator.wait_for_workers(1, timeout=120) == 1
            collector = CoordinatorCollector(
                coordinator, task, tmp_path / "rollouts", task_config=task_config
            )
            first_round = collector.collect(weights, wanted, round_index=1)
            assert_started_from(first_round, wanted)
            assert stored_workers(tmp_path / "rollouts" / "round_1") == ["far"] * 3
            # the worker goes away and comes back under the same id: the next round uses it again
            first = group.children[-1]
            os.kill(first.pid, signal.SIGTERM)
            assert first.process.wait(timeout=30) == exit_codes.TERMINATED
            group.start(
                "remote worker",
                worker_command("coord-chain", "far", remote, 3),
                log_path=tmp_path / "w2.log",
                env=keyed,
            )
            # new weights for the new round: the agents switch at the episode boundary
            other = random_weights(weights.config, seed=11, gain=0.3)
            one = [wanted[0].subset(np.arange(wanted[0].size) == 0)]
            got = collector.collect(other, one, round_index=2)
            assert stored_workers(tmp_path / "rollouts" / "round_2") == ["far"]
        finally:
            group.shutdown(grace=5.0)
    reference = LauncherCollector(task, task_config=task_config, workdir=tmp_path).collect(other, one, 2)
    assert np.array_equal(got[0].observations, reference[0].observations)
    assert not np.array_equal(got[0].observations[0], first_round[0].observations[0])


def test_a_worker_started_before_its_router_waits_for_it_then_joins(tmp_path: Path) -> None:
    """A remote worker started first (its host's boot order): it keeps trying to reach the
    router, and its sim and agents start once it listens."""
    from swarm_runtime.comm.auth import Key, worker_key

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    key = Key.generate()
    group = ProcessGroup()
    try:
        worker = group.start(
            "early worker",
            worker_command("coord-early", "early", ZenohOptions(connect=(endpoint,)), 2),
            log_path=tmp_path / "early.log",
            env=with_key(package_environment(), worker_key(key, "early")),
        )
        time.sleep(1.5)  # the stimulus: no router for a while (no event to wait on but time)
        assert worker.process.poll() is None, (tmp_path / "early.log").read_text()
        with local_coordinator(
            "coord-early", 0, 2, tmp_path / "logs", listen=[endpoint], progress=False, key=key
        ) as coordinator:
            assert coordinator.wait_for_workers(1, timeout=120) == 1, (tmp_path / "early.log").read_text()
            assert coordinator.workers == {"early": 2}
    finally:
        group.shutdown(grace=5.0)
    assert not group.alive()


TINY_TRAINING = """
task: flocking
task_config: {duration: 0.4}
dataset: {trajectories: 12, team_sizes: [3], split: [0.5, 0.5, 0.0], seed: 0}
architecture: {support: random_walk_laplacian, taps: 2, ggnn_features: [8]}
epochs: 2
batch_size: 4
dagger_every: 1
filter_form: delayed
ggnn_init_gain: 0.05
seed: 0
threads: 1
"""


@pytest.mark.slow  # CI time; resuming a training is covered by test_training (unit)
def test_kill_of_the_trainer_then_resume_reruns_only_the_missing_rollouts(tmp_path: Path) -> None:
    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_TRAINING)
    out = tmp_path / "train"
    argv = [
        sys.executable, "-m", "swarm_runtime.cli", "train", "flocking", "--config", str(config),
        "--out", str(out), "--collector", "zenoh", "--workers", "1",
    ]  # fmt: skip
    round_dir = out / "rollouts" / "round_1"
    proc = subprocess.Popen(
        argv, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + 240
        while len(list(round_dir.glob("*.npz"))) < 2:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no rollout arrived"
            time.sleep(0.05)
        children = descendants(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    before = {p.name: p.stat().st_mtime_ns for p in round_dir.glob("*.npz")}
    assert 2 <= len(before) < 6
    assert outliving(children, within=10) == set(), "the trainer's router or workers outlived it"
    resumed = subprocess.run([*argv, "--resume"], cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    reused = f"{len(before)} trajectories already received, {6 - len(before)} to run"
    assert reused in resumed.stderr, resumed.stderr[-4000:]
    after = {p.name: p.stat().st_mtime_ns for p in round_dir.glob("*.npz")}
    assert len(after) == 6 and all(after[name] == mtime for name, mtime in before.items())
    from swarm_runtime.train.dataset import ExpertDataset

    groups = ExpertDataset.load(out / "dagger_data.npz").groups
    origins = np.concatenate([g.origin for g in groups])
    assert (origins == 1).sum() == 6 and (origins == 0).sum() == 6  # the round once, nothing twice


def test_a_job_whose_run_config_a_worker_cannot_run_is_answered_as_failed(
    tmp_path: Path, model_file: Path
) -> None:
    """An authentic job with another run's config is refused by the worker with a reason at once
    (it used to be dropped unanswered: the coordinator waited its job timeout out)."""
    from swarm_runtime.run_config import RunConfig, RunMode
    from swarm_runtime.train.coordinator import PreparedJob
    from swarm_runtime.train.jobs import JobsFailed

    task = get_task("flocking")
    initial = task.sample_initial_states(3, 1, np.random.default_rng(0)).arrays()
    buffer = io.BytesIO()
    np.savez(buffer, **initial)
    config = RunConfig(
        run_id="another-run", task="flocking", agents=3, model="-", mode=RunMode.LOCKSTEP, steps=5
    )
    job = PreparedJob("j0", 3, config.model_dump(mode="json"), buffer.getvalue())
    with local_coordinator("coord-bad", workers=1, agents_max=3, logs=tmp_path / "logs") as coordinator:
        began = time.monotonic()
        with pytest.raises(JobsFailed, match="run config is not one this worker runs"):
            coordinator.run_round([job], model_file.read_bytes(), 1, lambda *a: None, "bad")
        assert time.monotonic() - began < 60  # answered, not timed out (600 s)
        assert coordinator.last_book is not None and len(coordinator.last_book.jobs["j0"].failures) == 3


@pytest.mark.parametrize("flag", ["--workers", "--listen"])
def test_coordinator_flags_need_the_zenoh_collector(tmp_path: Path, flag: str) -> None:
    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_TRAINING)
    value = "2" if flag == "--workers" else "tcp/127.0.0.1:1"
    argv = [sys.executable, "-m", "swarm_runtime.cli", "train", "flocking", "--config", str(config),
            "--out", str(tmp_path / "t"), flag, value]  # fmt: skip
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "need --collector zenoh" in done.stderr


def test_require_diss_refuses_an_uncertified_model_and_runs_a_certified_one(
    tmp_path: Path, model_file: Path
) -> None:
    def run(model: Path, out: str) -> subprocess.CompletedProcess[str]:
        argv = [sys.executable, "-m", "swarm_runtime.cli", "run", "--agents", "2", "--steps", "5",
                "--model", str(model), "--require-diss", "--out", str(tmp_path / out), "--quiet"]  # fmt: skip
        return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)

    refused = run(model_file, "refused")  # untrained: not certified
    assert refused.returncode == exit_codes.MODEL_REFUSED, refused.stderr
    assert "refused the model" in refused.stderr and "not certified δISS" in refused.stderr
    certified = run(ROOT / "swarm_runtime" / "assets" / "flocking_sggnn.safetensors", "certified")
    assert certified.returncode == exit_codes.OK, certified.stderr
    reported = json.loads((tmp_path / "certified" / "metrics.json").read_text())["certificate_reported"]
    assert reported["diss"] is True and reported["agents"] == 2 and reported["agree"]
    # certified by the bound it names: the shipped sGGNN passes the tight one (never looser than
    # the standard one, which it may miss, as the demo model does at 1.001)
    tight, standard = reported["diss_tight_values"], reported["diss_values"]
    assert all(value < 1 for value in tight) and all(t <= s for t, s in zip(tight, standard, strict=True))
