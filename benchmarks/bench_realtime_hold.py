"""Realtime at the nominal period and slower: what the robots apply when actions come late.

For each period (``--slowdowns``, 1 = the task's own T) and each rule (``late_actions`` hold,
the default, and zero, the earlier one), alternating in rounds, one realtime ``swarm run`` of
``--agents`` agents (flocking, the shipped sGGNN). Per run, from its ``messages.json`` and
``metrics.json``: the fraction of robot-steps that applied their own step's action (on time),
an older one (late or held), none (zero control), the fraction of actions older than one
period, and the flocking error J(v). Medians over rounds go to
``benchmarks/results/realtime_hold.json``. Nothing else should run on the machine meanwhile.

    python benchmarks/bench_realtime_hold.py [--agents 12] [--steps 300] [--rounds 3] [--slowdowns 1 1.5]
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
    args = parser.parse_args()
    runs: dict[str, list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for round_index in range(args.rounds):
            for slowdown in args.slowdowns:
                for rule in ("hold", "zero"):
                    key = f"slowdown {slowdown:g}, {rule}"
                    found = one_run(args.agents, args.steps, slowdown, rule, Path(tmp) / "run")
                    runs.setdefault(key, []).append(found)
                    print(f"round {round_index}: {key}: {found}", file=sys.stderr)
    medians = {key: {k: statistics.median(r[k] for r in rows) for k in rows[0]} for key, rows in runs.items()}
    result = {
        "command": "python benchmarks/bench_realtime_hold.py " + " ".join(sys.argv[1:]),
        "agents": args.agents,
        "steps": args.steps,
        "rounds": args.rounds,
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
