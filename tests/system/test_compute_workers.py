"""Compute workers (``swarm worker --compute``), local or started by hand as on another host:
an evaluation's parts (``swarm eval --collector zenoh``) and a batched sweep's cells (``swarm
sweep --collector zenoh``) equal what this process computes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from swarm_runtime import exit_codes
from swarm_runtime.cli import main
from swarm_runtime.supervise.launcher import free_port
from tests.system.conftest import ROOT, descendants, outliving, same_evaluation


def common(model: Path) -> list[str]:
    return ["eval", "flocking", "--model", f"m={model}", "--agents", "3", "--agents", "5", "--delayed",
            "--set", "duration=0.5", "--trajectories", "6", "--no-measure", "--quiet"]  # fmt: skip


def test_an_evaluation_on_two_local_compute_workers_equals_the_local_one(
    tmp_path: Path, model_file: Path
) -> None:
    assert main([*common(model_file), "--out", str(tmp_path / "local")]) == 0
    coordinated = tmp_path / "coordinated"
    assert (
        main([*common(model_file), "--collector", "zenoh", "--workers", "2", "--out", str(coordinated)]) == 0
    )
    same_evaluation(tmp_path / "local", coordinated)
    logs = [(coordinated / "coordinator" / f"worker_{k}.log").read_text() for k in (0, 1)]
    assert all("READY worker" in log and "(computations)" in log for log in logs)


def test_remote_compute_workers_with_and_without_their_key(tmp_path: Path, model_file: Path) -> None:
    """Two workers join a coordinator with no local worker, as from another host: one with its
    own key does the work; one holding another worker's key is told and never counts."""
    assert main([*common(model_file), "--out", str(tmp_path / "local")]) == 0
    out = tmp_path / "remote"
    listen = f"tcp/127.0.0.1:{free_port()}"
    chatty = [a for a in common(model_file) if a != "--quiet"]  # the coordinator's lines are the finding
    argv = [sys.executable, "-m", "swarm_runtime.cli", *chatty, "--collector", "zenoh",
            "--workers", "0", "--listen", listen, "--run-id", "eval-remote", "--out", str(out)]  # fmt: skip
    evaluation = subprocess.Popen(argv, cwd=ROOT, start_new_session=True, stderr=subprocess.PIPE, text=True)
    workers: list[subprocess.Popen[str]] = []
    try:
        key = out / "coordinator" / "coordinator.key"
        deadline = time.monotonic() + 60
        while not key.is_file():
            assert time.monotonic() < deadline and evaluation.poll() is None, "no coordinator key"
            time.sleep(0.1)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(evaluation.stderr or ()), daemon=True)
        reader.start()

        def start_worker(worker: str, key_of: str) -> None:
            made = tmp_path / f"{worker}.key"
            assert main(["deploy", "worker-key", str(key), key_of, "--out", str(made)]) == 0
            command = [sys.executable, "-m", "swarm_runtime.cli", "worker", "--compute", "--run",
                       "eval-remote", "--connect", listen, "--worker-id", worker,
                       "--key-file", str(made)]  # fmt: skip
            workers.append(
                subprocess.Popen(command, cwd=ROOT, start_new_session=True, stderr=subprocess.PIPE, text=True)
            )

        # The forger first, alone: the evaluation cannot finish before the coordinator has
        # looked at it (with the good worker first, it could, and the test raced).
        start_worker("forger", "good")
        deadline = time.monotonic() + 90
        while not any("worker forger registers without its key" in line for line in lines):
            assert time.monotonic() < deadline and evaluation.poll() is None, "".join(lines)
            time.sleep(0.1)
        start_worker("good", "good")
        evaluation.wait(timeout=240)
        reader.join(timeout=10)
        err = "".join(lines)
        assert evaluation.returncode == exit_codes.OK, err
        assert "worker good joined (computations" in err and "worker forger joined" not in err
        same_evaluation(tmp_path / "local", out)
    finally:
        children = set()
        for proc in [evaluation, *workers]:
            children |= descendants(proc.pid) | {proc.pid}
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in workers:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        assert outliving(children, within=20) == set()
    # a compute worker ends on SIGTERM with its documented code
    assert [w.returncode for w in workers] == [exit_codes.TERMINATED] * 2


# The default suite's time: the same workers run an evaluation's parts by default (above), and
# tests/unit/test_sweep_jobs.py checks the sweep's cell jobs.
@pytest.mark.slow
def test_a_batched_sweep_on_two_compute_workers_equals_the_local_one(
    tmp_path: Path, model_file: Path
) -> None:
    grid = ["sweep", "flocking", "--model", f"m={model_file}", "--agents", "3", "5",
            "--latency", "0ms", "30ms", "--drop", "0", "0.2", "--trajectories", "3", "--steps", "40",
            "--burst", "0.1", "0.5", "--quiet"]  # fmt: skip
    # one torch thread: a compute worker computes with one, and float32 rounding can depend on it
    assert main([*grid, "--threads", "1", "--out", str(tmp_path / "local")]) == 0
    coordinated = tmp_path / "coordinated"
    assert main([*grid, "--collector", "zenoh", "--workers", "2", "--out", str(coordinated)]) == 0
    assert (coordinated / "results.csv").read_text() == (tmp_path / "local" / "results.csv").read_text()
    assert len(list((coordinated / "cells").glob("*.json"))) == 8
    logs = [(coordinated / "coordinator" / f"worker_{k}.log").read_text() for k in (0, 1)]
    assert all("(computations)" in log for log in logs)
