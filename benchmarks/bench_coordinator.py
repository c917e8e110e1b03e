"""One DAgger round: the serial launcher vs the trainer coordinator's persistent workers (JSON).

The round is the flocking config's: its 84 training starts (teams of 4-15), rolled out with the
shipped sGGNN in lockstep over Zenoh, each labelled by the expert. "Serial launcher" starts a
router, a sim and N agents for every start, one after another (``LauncherCollector``, what
``--collector zenoh`` did before); "coordinator K" hands the same starts to K persistent
workers (``swarm worker``). Every mode runs the same work on the same machine in one run, and
each coordinator round is checked bit for bit against the serial one. Per-episode overhead is
what an episode costs besides its steps: for the launcher, process start and readiness and the
run folder; for a worker, weights, RESET and acks before the steps and END and reports after.

    python benchmarks/bench_coordinator.py [--starts 84] [--workers 1 2] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.config import load_yaml_config  # noqa: E402 - after the path fix
from swarm_runtime.model.weights import load_weights  # noqa: E402
from swarm_runtime.nodes.coordinator import local_coordinator  # noqa: E402
from swarm_runtime.train.config import TrainConfig  # noqa: E402
from swarm_runtime.train.coordinator import (  # noqa: E402
    CoordinatorCollector,
    read_result,
    rollout_job_id,
)
from swarm_runtime.train.dagger import task_from_config  # noqa: E402
from swarm_runtime.train.dataset import TrajectoryGroup, generate_expert_dataset  # noqa: E402
from swarm_runtime.train.distributed import LauncherCollector  # noqa: E402


def _summary(values: list[float]) -> dict[str, float]:
    ordered = sorted(values)
    return {
        "median": statistics.median(ordered),
        "p95": ordered[min(len(ordered) - 1, round(0.95 * (len(ordered) - 1)))],
        "max": ordered[-1],
    }


def _first(starts: list[TrajectoryGroup], count: int) -> list[TrajectoryGroup]:
    """The first ``count`` starts, keeping the grouping by team size."""
    out, left = [], count
    for group in starts:
        take = min(left, group.size)
        if take:
            out.append(group.subset(np.arange(group.size) < take))
        left -= take
    return out


def _same(a: list[TrajectoryGroup], b: list[TrajectoryGroup]) -> bool:
    return all(
        np.array_equal(getattr(x, f), getattr(y, f))
        for x, y in zip(a, b, strict=True)
        for f in ("observations", "expert_actions", "positions")
    )


def _paired_step_ratios(
    starts: list[TrajectoryGroup], serial_steps: list[float], worker_steps: dict[str, float]
) -> dict[str, Any]:
    """Each start's stepping time on a worker over the same start's on a fresh swarm, by team size.

    Medians over all starts mix team sizes whose steps differ by ×5; pairing per start keeps
    the comparison to the one thing that differs, the swarm the episode runs on.
    """
    by_team: dict[int, list[float]] = {}
    fresh = iter(serial_steps)
    for gi, group in enumerate(starts):
        for b in range(group.size):
            by_team.setdefault(group.num_agents, []).append(
                worker_steps[rollout_job_id(1, gi, b)] / next(fresh)
            )
    every = [r for ratios in by_team.values() for r in ratios]
    return {
        "median": statistics.median(every),
        "by_team": {str(n): statistics.median(r) for n, r in sorted(by_team.items())},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "flocking_sggnn.yaml")
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "flocking_sggnn.safetensors")
    parser.add_argument("--starts", type=int, default=84)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "coordinator.json")
    args = parser.parse_args()
    config = load_yaml_config(args.config, TrainConfig)
    task = task_from_config(config)
    starts = _first(generate_expert_dataset(task, config.dataset).split("train"), args.starts)
    weights = load_weights(args.model)
    total = sum(g.size for g in starts)
    teams = sorted({g.num_agents for g in starts})
    print(f"{total} starts, teams {teams}, {task.horizon_steps} steps each", file=sys.stderr)
    result: dict[str, Any] = {
        "what": "one DAgger round: wall time and per-episode overhead, serial launcher vs coordinator",
        "machine": {"cpus": os.cpu_count()},
        "starts": total,
        "teams": teams,
        "steps_per_episode": task.horizon_steps,
        "model": str(args.model.relative_to(ROOT)) if args.model.is_relative_to(ROOT) else str(args.model),
        "modes": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        serial = LauncherCollector(task, task_config=config.task_config, workdir=Path(tmp))
        began = time.monotonic()
        reference = serial.collect(weights, starts, 1)
        wall = time.monotonic() - began
        result["modes"]["serial launcher"] = {
            "wall_s": wall,
            "episode_overhead_s": _summary([w - s for w, s in serial.timings]),
            "episode_steps_s": _summary([s for _, s in serial.timings]),
        }
        print(f"serial launcher: {wall:.1f} s", file=sys.stderr)
        for k in args.workers:
            folder = Path(tmp) / f"k{k}"
            began = time.monotonic()
            with local_coordinator(
                f"bench-k{k}", k, agents_max=max(teams), logs=folder / "logs", progress=False
            ) as coordinator:
                ready = time.monotonic() - began
                began = time.monotonic()
                collector = CoordinatorCollector(coordinator, task, folder / "rollouts", config.task_config)
                groups = collector.collect(weights, starts, 1)
                wall = time.monotonic() - began
            by_job = {
                p.stem: read_result(p.read_bytes())[1]
                for p in (folder / "rollouts" / "round_1").glob("*.npz")
            }
            metas = list(by_job.values())
            overhead = [m["timing"]["setup_s"] + m["timing"]["teardown_s"] for m in metas]
            result["modes"][f"coordinator K={k}"] = {
                "wall_s": wall,
                "workers_ready_s": ready,
                "episode_overhead_s": _summary(overhead),
                "episode_steps_s": _summary([m["timing"]["steps_s"] for m in metas]),
                "episode_steps_over_serial": _paired_step_ratios(
                    starts,
                    [s for _, s in serial.timings],
                    {j: m["timing"]["steps_s"] for j, m in by_job.items()},
                ),
                "identical_to_serial": _same(groups, reference),
                "speedup_vs_serial": result["modes"]["serial launcher"]["wall_s"] / wall,
            }
            print(f"coordinator K={k}: {wall:.1f} s (+{ready:.1f} s to start the workers)", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
