"""A runtime sweep's trajectories: local runs vs jobs on worker swarms (JSON in
benchmarks/results/sweep_jobs.json).

The grid: the shipped GGNN/sGGNN pair, N = 10, latency 0/30 ms, drop 0, ``--trajectories``
per cell, ``--steps`` per trajectory. "local W" is the runtime engine's own: a router, a sim and
N agent processes per trajectory, W at a time; "coordinator K" hands the same trajectories to K
persistent local workers (``swarm sweep --collector zenoh``). Both run in one invocation on the
same machine, and the coordinator's rows are checked bit for bit against the local ones.

Per-job overhead (the issue's goal: a median ≤ 0.1 s) is what a trajectory costs besides its
steps, end to end at the coordinator: from the job's hand-out to its result kept (weights,
RESET and acks, END and reports, the result's transfer, screening, its row), minus the steps
the worker timed. For the local engine it is estimated from the wall time: wall × W / trajectories
minus the median steps (it has no per-run wall clock).

    python benchmarks/bench_sweep_jobs.py [--trajectories 4] [--steps 50] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.evaluation.sweep import SweepSpec, run_delay_sweep  # noqa: E402 - after the path fix
from swarm_runtime.nodes.coordinator import local_coordinator  # noqa: E402
from swarm_runtime.train.coordinator import read_result  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_sweep import shipped_pair  # noqa: E402


def _summary(values: list[float]) -> dict[str, float]:
    ordered = sorted(values)
    return {
        "median": statistics.median(ordered),
        "p95": ordered[min(len(ordered) - 1, round(0.95 * (len(ordered) - 1)))],
        "max": ordered[-1],
        "n": len(ordered),
    }


def _steps_seconds(folder: Path, name: str) -> dict[str, float]:
    """Per trajectory (``cell/b``), the seconds its steps took, as its run recorded them."""
    out = {}
    for path in folder.glob(f"runs/*/*/{name}"):
        key = f"{path.parent.parent.name}-{path.parent.name}"
        if name == "metrics.json":
            out[key] = float(json.loads(path.read_text())["timing"]["seconds"])
        else:
            out[key] = float(read_result(path.read_bytes())[1]["timing"]["steps_s"])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=4)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "sweep_jobs.json")
    args = parser.parse_args()
    spec = SweepSpec(
        task="flocking",
        models=shipped_pair(),
        agents=[10],
        ranges=[4.0],
        latency_ms=[0.0, 30.0],
        drop=[0.0],
        trajectories=args.trajectories,
        steps=args.steps,
        engine="runtime",
    )
    jobs = len(spec.models) * 2 * args.trajectories
    result: dict[str, Any] = {
        "what": "a runtime sweep's trajectories: local runs vs jobs on persistent worker swarms",
        "machine": {"cpus": os.cpu_count()},
        "grid": {"agents": 10, "latency_ms": [0, 30], "models": 2, "steps": args.steps},
        "trajectories": jobs,
        "modes": {},
    }
    with TemporaryDirectory() as tmp:
        for k in args.workers:
            local = Path(tmp) / f"local{k}"
            began = time.monotonic()
            run_delay_sweep(spec, local, workers=k, progress=False)
            wall = time.monotonic() - began
            local_steps = _steps_seconds(local, "metrics.json")
            result["modes"][f"local W={k}"] = {
                "wall_s": wall,
                "trajectory_steps_s": _summary(list(local_steps.values())),
                "estimated_overhead_s": wall * k / jobs - statistics.median(local_steps.values()),
            }
            print(f"local W={k}: {wall:.1f} s", file=sys.stderr)
            coordinated = Path(tmp) / f"coordinated{k}"
            began = time.monotonic()
            with contextlib.ExitStack() as stack:
                coordinator = stack.enter_context(
                    local_coordinator(
                        f"bench-sweep-{k}", k, agents_max=10, logs=Path(tmp) / "logs", progress=False
                    )
                )
                ready = time.monotonic() - began
                began = time.monotonic()
                run_delay_sweep(spec, coordinated, progress=False, runner=coordinator)
                wall = time.monotonic() - began
                seconds = dict(coordinator.job_seconds)
            steps = _steps_seconds(coordinated, "result.npz")
            metas = {
                f"{p.parent.parent.name}-{p.parent.name}": read_result(p.read_bytes())[1]
                for p in coordinated.glob("runs/*/*/result.npz")
            }
            identical = all(
                p.read_text() == (coordinated / p.relative_to(local)).read_text()
                for p in local.glob("runs/*/*/result.json")
            )
            overhead = {job: seconds[job] - steps[job] for job in steps}
            # a worker's first job of a round also fetches that round's weights
            first = {
                min(
                    (j for j, m in metas.items() if m["worker"] == w and m["weights_sha256"] == sha),
                    key=seconds.get,
                )
                for w, sha in {(m["worker"], m["weights_sha256"]) for m in metas.values()}
            }
            result["modes"][f"coordinator K={k}"] = {
                "wall_s": wall,
                "workers_ready_s": ready,
                "trajectory_steps_s": _summary(list(steps.values())),
                "job_overhead_s": _summary(list(overhead.values())),
                "job_overhead_without_weight_fetch_s": _summary(
                    [v for j, v in overhead.items() if j not in first]
                ),
                "worker_setup_and_teardown_s": _summary(
                    [m["timing"]["setup_s"] + m["timing"]["teardown_s"] for m in metas.values()]
                ),
                "identical_rows_to_local": identical,
                "speedup_vs_local": result["modes"][f"local W={k}"]["wall_s"] / wall,
            }
            print(f"coordinator K={k}: {wall:.1f} s (+{ready:.1f} s to start the workers)", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
