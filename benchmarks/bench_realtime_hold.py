"""Realtime at the nominal period and slower: what the robots apply when actions come late.

For each period (``--slowdowns``, 1 = the task's own T) and each rule (``late_actions`` hold,
the default, and zero, the earlier one), alternating in rounds, one realtime ``swarm run`` of
``--agents`` agents (flocking, the shipped sGGNN). Per run, from its ``messages.json`` and
``metrics.json``: the fraction of robot-steps that applied their own step's action (on time),
an older one (late or held), none (zero control), the fraction of actions older than one
period, and the flocking error J(v). Medians over rounds go to
``benchmarks/results/realtime_hold.json``. Nothing else should run on the machine meanwhile.

``--floor-multiple M`` adds the issue's own period: each round first times the work floor's
lockstep step at the same team size (``benchmarks/skeleton.py`` with the same model, as
``bench_runtime.py`` runs it), then runs both rules at a period of M times that step
(slowdown = M · step / T), so the period follows the machine's pace in that round. A run
cannot be faster than the robots' own time: where M · step < T the run keeps T (slowdown 1, a
longer period than asked), and the JSON has both the slowdown wanted and the one run.

    python benchmarks/bench_realtime_hold.py [--agents 12] [--steps 300] [--rounds 3] [--slowdowns 1 1.5]
        [--floor-multiple 1.5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
MODEL = ROOT / "swarm_runtime" / "assets" / "flocking_sggnn.safetensors"


def _flocking_time_step() -> float:
    sys.path.insert(0, str(ROOT))
    from swarm_runtime.tasks import task_with_overrides

    return float(task_with_overrides("flocking", {}).time_step)


TIME_STEP_S = _flocking_time_step()
"""The task's period T: a realtime run's wall-clock period is slowdown · T."""


def work_floor_step_s(agents: int, steps: int) -> float:
    """One lockstep run of the work floor at this team size with the same model: seconds a step."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_runtime import skeleton

    return 1.0 / skeleton(agents, steps, work=MODEL)


def one_run(agents: int, steps: int, slowdown: float, rule: str, out: Path) -> dict[str, Any]:
    command = [
        sys.executable, "-m", "swarm_runtime.cli", "run", "--agents", str(agents), "--model", str(MODEL),
        "--clock", "realtime", "--slowdown", str(slowdown), "--late-actions", rule, "--steps", str(steps),
        "--out", str(out), "--overwrite", "--quiet", "--json",
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} exited {done.returncode}: {done.stderr[-800:]}")
    messages = json.loads((out / "messages.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    ages = messages["action_ages"]
    total = sum(ages.values())
    older = sum(v for k, v in ages.items() if k not in ("0", "none"))
    beyond_a_period = sum(v for k, v in ages.items() if k not in ("0", "1", "none")) + ages.get("none", 0)
    return {
        "on_time": messages["fraction_actions_on_time"],
        "older": older / total,
        "zero_control": messages["fraction_actions_zeroed"],
        "older_than_one_period": beyond_a_period / total,
        "flocking_error": metrics["flocking_error"],
        "steps_per_second": metrics["timing"]["steps_per_second"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", type=int, default=12)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--slowdowns", type=float, nargs="+", default=[1.0, 1.5])
    parser.add_argument(
        "--floor-multiple",
        type=float,
        default=None,
        help="also run at this multiple of the work floor's lockstep step, timed in each round",
    )
    args = parser.parse_args()
    runs: dict[str, list[dict[str, Any]]] = {}
    floor_steps_ms: list[float] = []
    floor_slowdowns: list[tuple[float, float]] = []  # per round: M · step / T asked for, and the one run
    with tempfile.TemporaryDirectory() as tmp:
        for round_index in range(args.rounds):
            periods: list[tuple[str, float]] = [(f"slowdown {s:g}", s) for s in args.slowdowns]
            if args.floor_multiple is not None:
                step_s = work_floor_step_s(args.agents, args.steps)
                floor_steps_ms.append(step_s * 1000.0)
                wanted = args.floor_multiple * step_s / TIME_STEP_S
                # A run cannot be faster than the robots' time (slowdown ≥ 1): a machine whose floor
                # is that fast is held to the task's own period, a longer one than asked (reported).
                floor_slowdowns.append((wanted, max(1.0, wanted)))
                periods.append((f"{args.floor_multiple:g} x work floor", floor_slowdowns[-1][1]))
                print(
                    f"round {round_index}: work floor step {step_s * 1000:.2f} ms, "
                    f"{args.floor_multiple:g}x of it is slowdown {wanted:.3g}",
                    file=sys.stderr,
                )
            for name, slowdown in periods:
                for rule in ("hold", "zero"):
                    key = f"{name}, {rule}"
                    found = one_run(args.agents, args.steps, slowdown, rule, Path(tmp) / "run")
                    found["slowdown"] = slowdown
                    runs.setdefault(key, []).append(found)
                    print(f"round {round_index}: {key}: {found}", file=sys.stderr)
    medians = {key: {k: statistics.median(r[k] for r in rows) for k in rows[0]} for key, rows in runs.items()}
    result = {
        "command": "python benchmarks/bench_realtime_hold.py " + " ".join(sys.argv[1:]),
        "agents": args.agents,
        "steps": args.steps,
        "rounds": args.rounds,
        "work_floor_step_ms": floor_steps_ms or None,
        "floor_multiple_slowdown_wanted": [wanted for wanted, _ in floor_slowdowns] or None,
        "floor_multiple_slowdown_run": [run for _, run in floor_slowdowns] or None,
        "medians": medians,
        "runs": runs,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "realtime_hold.json").write_text(json.dumps(result, indent=2) + "\n")
    for key, row in medians.items():
        print(f"{key}: " + ", ".join(f"{k} {v:.3g}" for k, v in row.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
