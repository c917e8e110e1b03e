"""``swarm sweep --engine runtime`` (agent processes) and ``--engine batched`` (torch) give the same grid."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from swarm_runtime.cli import main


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
        "--quiet",
    ]
    assert main([*common, "--engine", "runtime", "--workers", "2", "--out", str(tmp_path / "runtime")]) == 0
    assert main([*common, "--engine", "batched", "--out", str(tmp_path / "batched")]) == 0
    runtime = list(csv.DictReader((tmp_path / "runtime" / "results.csv").open()))
    batched = list(csv.DictReader((tmp_path / "batched" / "results.csv").open()))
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
    ages = {(r["latency_ms"], r["drop"]): float(r["mean_aggregate_age"]) for r in runtime}
    assert ages[("30.0", "0.0")] > ages[("0.0", "0.0")]  # the delay reached the agent processes
    # every run of the runtime engine kept its own folder, logs included
    assert len(list((tmp_path / "runtime" / "runs").glob("*/0/trajectory.npz"))) == 4
