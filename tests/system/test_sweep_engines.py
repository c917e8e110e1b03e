"""``swarm sweep --engine runtime`` (agent processes) and ``--engine batched`` (torch) give the same grid."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from swarm_runtime.cli import main


def both_engines(tmp_path: Path, common: list[str]) -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    """The rows of ``results.csv`` of one sweep run by each engine (runtime with two workers)."""
    assert main([*common, "--engine", "runtime", "--workers", "2", "--out", str(tmp_path / "runtime")]) == 0
    assert main([*common, "--engine", "batched", "--out", str(tmp_path / "batched")]) == 0
    runtime, batched = (
        list(csv.DictReader((tmp_path / engine / "results.csv").open())) for engine in ("runtime", "batched")
    )
    return runtime, batched


def test_both_engines_give_the_same_metrics_on_a_small_grid(tmp_path: Path, model_file: Path) -> None:
    common = [
        "sweep",
        "flocking",
        "--model",
        f"m={model_file}",
        "--agents",
        "4",
        "--latency",
        "0ms",
        "30ms",
        "--jitter",
        "5ms",
        "--drop",
        "0",
        "0.3",
        "--trajectories",
        "1",
        "--steps",
        "30",
        # every kind of loss, so both engines must take the same decisions for each
        "--burst",
        "0.1",
        "0.5",
        "--outage-rate",
        "0.02",
        "--reception",
        "1.5",
        "--quiet",
    ]
    runtime, batched = both_engines(tmp_path, common)
    assert len(runtime) == len(batched) == 4
    numeric = [
        "flocking_error",
        "leader_error",
        "min_distance",
        "fraction_aggregates_used",
        "mean_aggregate_age",
    ]
    for r, b in zip(runtime, batched, strict=True):
        assert (r["latency_ms"], r["drop"]) == (b["latency_ms"], b["drop"])
        for name in numeric:
            assert float(r[name]) == pytest.approx(float(b[name]), abs=1e-6), name
        assert r["failure"] == b["failure"]
        for reason in ("outage", "burst", "reception", "random"):
            assert r[f"dropped_{reason}"] == b[f"dropped_{reason}"], reason
    assert all(sum(int(r[f"dropped_{k}"]) for r in runtime) > 0 for k in ("outage", "burst", "reception"))
    ages = {(r["latency_ms"], r["drop"]): float(r["mean_aggregate_age"]) for r in runtime}
    assert ages[("30.0", "0.0")] > ages[("0.0", "0.0")]  # the delay reached the agent processes
    # every run of the runtime engine kept its own folder, logs included
    assert len(list((tmp_path / "runtime" / "runs").glob("*/0/trajectory.npz"))) == 4
    assert not list((tmp_path / "runtime" / "runs").glob("*/0/*.png"))  # the report has the plots

    # The same trajectories as jobs on two worker swarms of a coordinator: bit for bit the local
    # runs' rows (every kind of loss above included), each result kept beside its row.
    coordinated = tmp_path / "coordinated"
    argv = [
        *common,
        "--engine",
        "runtime",
        "--collector",
        "zenoh",
        "--workers",
        "2",
        "--out",
        str(coordinated),
    ]
    assert main(argv) == 0
    assert (coordinated / "results.csv").read_text() == (tmp_path / "runtime" / "results.csv").read_text()
    local_rows = sorted((tmp_path / "runtime" / "runs").glob("*/0/result.json"))
    assert [p.read_text() for p in local_rows] == [
        (coordinated / p.relative_to(tmp_path / "runtime")).read_text() for p in local_rows
    ]
    assert len(list((coordinated / "runs").glob("*/0/result.npz"))) == 4
    # --resume of a sweep whose cells were lost: the trajectories' rows are reused, and no worker
    # is needed (none is started and none may join)
    for cell in (coordinated / "cells").glob("*.json"):
        cell.unlink()
    from swarm_runtime.supervise.launcher import free_port

    listen = f"tcp/127.0.0.1:{free_port()}"
    resumed = [*common, "--engine", "runtime", "--collector", "zenoh", "--workers", "0", "--listen", listen]
    assert main([*resumed, "--out", str(coordinated)]) == 0
    assert (coordinated / "results.csv").read_text() == (tmp_path / "runtime" / "results.csv").read_text()


def test_both_engines_agree_on_the_sensing_and_actuation_axes(tmp_path: Path, model_file: Path) -> None:
    common = [
        "sweep",
        "flocking",
        "--model",
        f"m={model_file}",
        "--agents",
        "4",
        "--latency",
        "10ms",
        "--drop",
        "0.1",
        "--obs-latency",
        "0ms",
        "25ms",
        "--act-latency",
        "15ms",
        "--trajectories",
        "1",
        "--steps",
        "30",
        "--quiet",
    ]
    runtime, batched = both_engines(tmp_path, common)
    assert len(runtime) == len(batched) == 2
    for r, b in zip(runtime, batched, strict=True):
        assert (r["sensing_latency_ms"], r["actuation_latency_ms"]) == (
            b["sensing_latency_ms"],
            b["actuation_latency_ms"],
        )
        for name in ("flocking_error", "leader_error", "min_distance", "mean_aggregate_age"):
            assert float(r[name]) == pytest.approx(float(b[name]), abs=1e-6), name
    errors = {r["sensing_latency_ms"]: float(r["flocking_error"]) for r in batched}
    assert errors["0.0"] != errors["25.0"]  # the sensing delay reached the controllers
    # the runtime engine's robots really read stale sensors and applied delayed commands
    stale = []
    for run in sorted((tmp_path / "runtime" / "runs").glob("*/0")):
        with np.load(run / "trajectory.npz") as data:
            assert (data["action_age"][0, 2:] == 2).all()  # 15 ms: two ticks later, every step
            stale.append(int(data["observation_age"].max()))
    assert sorted(stale) == [0, 3]  # 25 ms of sensing delay: readings three ticks old


def test_ctrl_c_of_a_runtime_sweep_leaves_no_process(tmp_path: Path, model_file: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    from swarm_runtime import exit_codes
    from tests.system.conftest import ROOT, descendants, still_running
    from tests.system.test_runtime import _processes_mentioning

    out = tmp_path / "interrupted"
    argv = [
        sys.executable,
        "-m",
        "swarm_runtime.cli",
        "sweep",
        "flocking",
        "--model",
        str(model_file),
        "--agents",
        "3",
        "--latency",
        "0ms",
        "30ms",
        "--trajectories",
        "2",
        "--steps",
        "100000",  # no run can end before the interrupt, whatever the machine's speed
        "--engine",
        "runtime",
        "--workers",
        "2",
        "--out",
        str(out),
        "--quiet",
    ]
    proc = subprocess.Popen(
        argv, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + 60
        while len(_processes_mentioning(str(out / "runs"))) < 8:  # two runs: sim + 3 agents each
            assert time.monotonic() < deadline, "the runs never started"
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        children = descendants(proc.pid)
        assert len(children) >= 10  # two routers, two sims, six agents
        os.kill(proc.pid, signal.SIGINT)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(
                f"the sweep did not end within 30 s of Ctrl-C; it said: {proc.communicate()[1][-3000:]!r}"
            )
        said = proc.communicate()[1].decode()
        assert code == exit_codes.INTERRUPTED, said
        assert "Traceback" not in said  # a run stopped while it starts says nothing
        assert still_running(children) == set()  # routers included: their command line names no folder
        assert _processes_mentioning(str(out)) == []
        assert not list((out / "cells").glob("*.json"))  # nothing half-done is taken for a result
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for pid in _processes_mentioning(str(out)):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow  # the default suite's time: TLS runs are covered by test_secured and test_two_hosts
def test_a_runtime_sweep_runs_over_tls_with_a_zenoh_config(tmp_path: Path, model_file: Path) -> None:
    import json

    from swarm_runtime.deploy.plan import CertificateAuthority, _pem_cert

    ca = CertificateAuthority()
    cert, key = ca.issue("router", ["127.0.0.1"])
    for name, data in (("ca.pem", _pem_cert(ca.cert)), ("router.pem", cert), ("router.key", key)):
        (tmp_path / name).write_bytes(data)
    tls = {
        "root_ca_certificate": str(tmp_path / "ca.pem"),
        "listen_certificate": str(tmp_path / "router.pem"),
        "listen_private_key": str(tmp_path / "router.key"),
    }
    config = tmp_path / "tls.json5"
    config.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    common = [
        "sweep",
        "flocking",
        "--model",
        f"m={model_file}",
        "--agents",
        "3",
        "--latency",
        "10ms",
        "--drop",
        "0.1",
    ]
    common += ["--trajectories", "1", "--steps", "20", "--engine", "runtime", "--quiet"]
    out = tmp_path / "tls"
    assert main([*common, "--zenoh-config", str(config), "--transport", "tls", "--out", str(out)]) == 0
    endpoints = [p.read_text().strip() for p in (out / "runs").glob("*/0/endpoint")]
    assert endpoints and all(e.startswith("tls/127.0.0.1:") for e in endpoints)  # every run, over TLS
    # and gives what the centralized engine gives: the transport changes nothing
    batched = [*common[:-3], "--engine", "batched", "--quiet", "--out", str(tmp_path / "batched")]
    assert main(batched) == 0
    tls_rows, ref_rows = [
        list(csv.DictReader((tmp_path / d / "results.csv").open())) for d in ("tls", "batched")
    ]
    assert len(tls_rows) == len(ref_rows) == len(endpoints)
    for a, b in zip(tls_rows, ref_rows, strict=True):
        assert a["controller"] == b["controller"]
        assert float(a["flocking_error"]) == pytest.approx(float(b["flocking_error"]), abs=1e-6)


def test_transport_flags_need_the_runtime_engine(tmp_path: Path, model_file: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    argv = ["sweep", "flocking", "--model", f"m={model_file}", "--agents", "3", "--transport", "tls"]
    assert main([*argv, "--out", str(tmp_path / "x")]) != 0
    assert "--engine runtime" in capsys.readouterr().err


def test_a_runtime_run_that_fails_fails_the_sweep_with_its_code(tmp_path: Path) -> None:
    import threading

    from swarm_runtime.evaluation.sweep import (
        Cell,
        SweepError,
        SweepModel,
        SweepSpec,
        _runtime_trajectory,
        file_sha256,
    )

    # a model made for the other task: the sim refuses it (exit 2) after the processes started
    motion = tmp_path / "motion.safetensors"
    assert main(["model", "init", "--task", "motion", "--seed", "0", "--out", str(motion)]) == 0
    model = SweepModel(name="m", path=str(motion), sha256=file_sha256(motion))
    spec = SweepSpec(
        task="flocking", models=[model], agents=[3], ranges=[4.0], latency_ms=[0.0], drop=[0.0],
        trajectories=1, steps=5, engine="runtime",
    )  # fmt: skip
    cell = tmp_path / "cell"
    with pytest.raises(SweepError, match="trajectory 0: run exited 2"):
        _runtime_trajectory(spec, Cell(model, 3, 4.0, 0.0, 0.0, 0.0), 0, cell, threading.Event())
    assert not (cell / "result.json").exists()  # nothing that a resumed sweep would take as done
