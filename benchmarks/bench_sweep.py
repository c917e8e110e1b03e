"""Delay-sweep benchmark (JSON in benchmarks/results/sweep.json).

- the issue's grid with the batched engine: the shipped GGNN/sGGNN pair, N = 10, latency
  0/10/30/50 ms × drop 0/0.1/0.3 (2 × 4 × 3 cells), 10 trajectories of the full horizon
  (goal ≤ 2 min), median of ``--repeats``;
- one cell both ways, side by side: the batched engine and the runtime engine (one lockstep
  run of 10 agent processes per trajectory), per trajectory.

    python benchmarks/bench_sweep.py [--repeats 1] [--runtime-trajectories 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.evaluation.sweep import (  # noqa: E402 - after the path fix
    SweepModel,
    SweepSpec,
    file_sha256,
    run_delay_sweep,
)

RESULTS = ROOT / "benchmarks" / "results"


def shipped_pair() -> list[SweepModel]:
    return [
        SweepModel(
            name=name,
            path=str(ROOT / "models" / f"flocking_{name}.safetensors"),
            sha256=file_sha256(ROOT / "models" / f"flocking_{name}.safetensors"),
        )
        for name in ("ggnn", "sggnn")
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--runtime-trajectories", type=int, default=2)
    args = parser.parse_args()
    grid = SweepSpec(
        task="flocking",
        models=shipped_pair(),
        agents=[10],
        ranges=[4.0],
        latency_ms=[0.0, 10.0, 30.0, 50.0],
        drop=[0.0, 0.1, 0.3],
        trajectories=10,
    )
    results: dict[str, object] = {"machine": "2 cores", "repeats": args.repeats}
    times = []
    for _ in range(args.repeats):
        with TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            outcome = run_delay_sweep(grid, Path(tmp), progress=False)
            times.append(time.perf_counter() - t0)
            assert outcome.computed == 24
    results["grid_2x4x3_n10_10_trajectories_batched_s"] = {
        "median": statistics.median(times),
        "runs": times,
        "goal_s": 120,
    }
    print(f"grid (batched): {statistics.median(times):.1f} s", flush=True)
    one = grid.replace(
        models=grid.models[1:], latency_ms=[30.0], drop=[0.1], trajectories=args.runtime_trajectories
    )
    per_trajectory = {}
    for engine in ("batched", "runtime"):
        with TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            run_delay_sweep(one.replace(engine=engine), Path(tmp), progress=False)
            per_trajectory[engine] = (time.perf_counter() - t0) / one.trajectories
        print(f"one cell, {engine}: {per_trajectory[engine]:.2f} s per trajectory", flush=True)
    results["one_cell_s_per_trajectory"] = {
        **per_trajectory,
        "ratio_runtime_over_batched": per_trajectory["runtime"] / per_trajectory["batched"],
        "cell": "sGGNN, N = 10, 30 ms, drop 0.1, 250 steps",
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "sweep.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {RESULTS / 'sweep.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
