"""The motion expert as a reference: how often it succeeds, how it fails, what a step costs.

Per condition (team size N, obstacle density, the paper's 40 s limit) and arm, ``--runs`` expert
rollouts from the same initial states (paired): ``coordinated``, the shipped expert (jams resolved
by giving way, the robots that gave way coming back one by one, docs/motion.md); ``simultaneous``,
the same with ``deadlock_release_s: 0`` (they all come back at once: the expert before the
staggered release); ``rrt_paths``, the same with ``raster_shortest: false`` (the RRT path even
where the raster's shortest path is shorter: the expert before that check); ``earlier``, both
off (the expert before either); ``remaining`` and ``remaining_rrt``, the shipped expert and
``rrt_paths`` with ``deadlock_priority: remaining`` (in a jam the robot with the longest way left
goes on, not the one with the longest path); and
``independent``, the same expert with ``coordination: false`` (each robot on its own path, the
MPC's constraints alone). Recorded per run: success, the failure
kinds (robot/obstacle collision, deadlock: a robot stuck short of its goal, late: still on its
way), the fraction of robots arrived, and the expert's time per step (the whole loop of one step:
MPC action, dynamics, bookkeeping). Every finished run is appended to ``--parts`` as one JSON line
and never run again, so the command resumes after any stop.

    python benchmarks/bench_motion_expert.py [--runs 40] [--workers 2] [--arms coordinated independent]

Output: benchmarks/results/motion_expert.json (success rate with a Wilson 95 % interval, failure
kinds, median and p90 step time per condition and arm). ``--draws K`` instead times K draws of an
initial state (every robot's path planned) per team size with the raster check on and off,
alternating, and adds them to that JSON as ``planning``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.evaluation.stats import wilson_interval  # noqa: E402 - after the path fix
from swarm_runtime.tasks import task_with_overrides  # noqa: E402

CONDITIONS = {
    "N=10, 20%": (10, 0.2),
    "N=10, 30%": (10, 0.3),
    "N=30, 20%": (30, 0.2),
    "N=50, 20%": (50, 0.2),
}
"""The issue's conditions: N = 10, 30, 50 at 20 % (the paper's), and 30 % density at N = 10."""

KINDS = ("robot_collision", "obstacle_collision", "deadlock", "late")

ARMS: dict[str, dict[str, object]] = {
    "coordinated": {},
    "simultaneous": {"deadlock_release_s": 0.0},
    "rrt_paths": {"raster_shortest": False},
    "earlier": {"deadlock_release_s": 0.0, "raster_shortest": False},
    "remaining": {"deadlock_priority": "remaining"},
    "remaining_rrt": {"deadlock_priority": "remaining", "raster_shortest": False},
    "independent": {"coordination": False},
}
"""Each arm's task overrides of the shipped expert's config."""


def run_one(condition: str, index: int, arm: str) -> dict[str, Any]:
    """One expert rollout; the initial state is drawn from the condition's own seed and index."""
    agents, density = CONDITIONS[condition]
    task = task_with_overrides("motion", {"obstacle_density": density, **ARMS[arm]})
    rng = np.random.default_rng([agents, round(density * 100), index])
    initial = task.sample_initial_states(agents, 1, rng)
    started = time.perf_counter()
    step_times: list[float] = []
    policy = task.expert_policy()

    def timed(state: Any, observations: Any, adjacency: Any, t: int) -> Any:
        t0 = time.perf_counter()
        action = policy(state, observations, adjacency, t)
        step_times.append(time.perf_counter() - t0)
        return action

    rollout = task.rollout(initial, timed, record_expert=False)
    record = task.metrics(rollout)[0]
    return {
        "condition": condition,
        "index": index,
        "arm": arm,
        "success": record["success"],
        "arrived": record["arrived"],
        **{kind: bool(record[kind]) for kind in KINDS},
        "step_s_median": statistics.median(step_times),
        "seconds": time.perf_counter() - started,
    }


def draw_costs(agents: int, draws: int) -> dict[str, Any]:
    """Seconds to draw one initial state at N = ``agents``, 20 % (map, starts, goals and every
    robot's path) with the raster check on and off, alternating draw by draw on the same seeds;
    medians and the paired ratio."""
    times: dict[str, list[float]] = {"raster_shortest": [], "rrt_paths": []}
    for draw in range(draws):
        for arm, check in (("raster_shortest", True), ("rrt_paths", False)):
            task = task_with_overrides("motion", {"obstacle_density": 0.2, "raster_shortest": check})
            started = time.perf_counter()
            task.sample_initial_states(agents, 1, np.random.default_rng([agents, 20, 1000 + draw]))
            times[arm].append(time.perf_counter() - started)
    ratios = [a / b for a, b in zip(times["raster_shortest"], times["rrt_paths"], strict=True)]
    return {
        "agents": agents,
        "draws": draws,
        **{f"{arm}_draw_s_median": statistics.median(ts) for arm, ts in times.items()},
        "ratio_paired_median": statistics.median(ratios),
    }


def summarize(
    parts: list[dict[str, Any]], first: int, runs: int, arms: list[str], conditions: list[str]
) -> dict[str, Any]:
    """Per condition and arm asked for, the runs of ``parts`` with index in [first, first + runs)."""
    out: dict[str, Any] = {}
    for condition in (c for c in CONDITIONS if c in conditions):
        for arm in arms:
            rows = [
                p
                for p in parts
                if p["condition"] == condition and p["arm"] == arm and first <= p["index"] < first + runs
            ]
            if not rows:
                continue
            wins = sum(int(r["success"]) for r in rows)
            steps = sorted(r["step_s_median"] for r in rows)
            out.setdefault(condition, {})[arm] = {
                "runs": len(rows),
                "success": wins / len(rows),
                "success_ci95": wilson_interval(wins, len(rows)),
                "failures": {kind: sum(r[kind] for r in rows) for kind in KINDS},
                "arrived_mean": statistics.fmean(r["arrived"] for r in rows),
                "step_s_median": statistics.median(steps),
                "step_s_p90": steps[min(len(steps) - 1, int(0.9 * len(steps)))],
            }
    return out


def write_section(out: Path, section: str | None, value: dict[str, Any]) -> None:
    """Put ``value`` into the JSON at ``out`` under ``section`` (None: its top level), keeping the
    JSON's other keys."""
    document = json.loads(out.read_text()) if out.is_file() else {}
    if section is None:
        document.update(value)
    else:
        document[section] = value
    out.write_text(json.dumps(document, indent=2) + "\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40, help="expert rollouts per condition and arm")
    parser.add_argument(
        "--first",
        type=int,
        default=0,
        help="index of the first initial state (40: a fresh set, apart from states used to tune)",
    )
    parser.add_argument("--workers", type=int, default=1, help="processes running rollouts")
    parser.add_argument("--arms", nargs="+", default=["coordinated", "independent"], choices=list(ARMS))
    parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    parser.add_argument(
        "--parts", type=Path, default=ROOT / "runs" / "bench_motion_expert.jsonl", help="finished runs"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "motion_expert.json")
    parser.add_argument(
        "--section",
        default="results",
        help="where in the JSON the summary goes: 'results' (the top level) or a key of its own "
        "(a second set of starts, an ablation); the JSON's other keys are kept",
    )
    parser.add_argument(
        "--draws",
        type=int,
        default=0,
        help="only time drawing initial states (paths planned) with the raster check on and off, "
        "this many per team size, into the JSON's 'planning' (no rollouts)",
    )
    args = parser.parse_args()
    command = shlex.join(["python", "benchmarks/bench_motion_expert.py", *sys.argv[1:]])
    if args.draws:
        planning = {"command": command, "results": [draw_costs(agents, args.draws) for agents in (10, 50)]}
        write_section(args.out, "planning", planning)
        print(json.dumps(planning, indent=2))
        return 0
    args.parts.parent.mkdir(parents=True, exist_ok=True)
    done = [json.loads(line) for line in args.parts.read_text().splitlines()] if args.parts.is_file() else []
    have = {(p["condition"], p["index"], p["arm"]) for p in done}
    todo = [
        (condition, index, arm)
        for arm in args.arms
        for condition in args.conditions
        for index in range(args.first, args.first + args.runs)
        if (condition, index, arm) not in have
    ]
    print(f"{len(have)} runs found in {args.parts}, {len(todo)} to go", file=sys.stderr)
    with ProcessPoolExecutor(max_workers=args.workers) as pool, open(args.parts, "a") as sink:
        for part in pool.map(run_one, *zip(*todo, strict=True)) if todo else []:
            done.append(part)
            sink.write(json.dumps(part) + "\n")
            sink.flush()
            print(
                f"{part['arm']:>11} {part['condition']} #{part['index']}: success {part['success']}",
                file=sys.stderr,
            )
    result = {
        "command": command,
        "runs_per_condition": args.runs,
        "first_index": args.first,
        "time_limit_s": task_with_overrides("motion", {}).config.duration,
        "results": summarize(done, args.first, args.runs, args.arms, args.conditions),
    }
    write_section(args.out, None if args.section == "results" else args.section, result)
    print(json.dumps(result["results"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
