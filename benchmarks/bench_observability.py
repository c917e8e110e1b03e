"""What recording and the live δISS probe cost (JSON in benchmarks/results/observability.json).

- one agent process: start-up time and memory (RSS, private) plain and with ``--record-to``
  (the recording libraries load at start), alternating, median of ``--repeats``;
- lockstep steps/s of ``swarm run`` at N = 10: plain, ``--probe``, ``--record``, both,
  alternating in one run, medians and ratios to plain.

Off, neither changes what an agent imports (tests/unit/test_layering.py), so the runtime
benchmarks' own figures are the "off" case.

    python benchmarks/bench_observability.py [--repeats 3] [--steps 150] [--agents 10]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_runtime import agent_footprint  # noqa: E402 - after the path fix
from swarm_runtime.cli import main as swarm_main  # noqa: E402
from swarm_runtime.run_config import RunConfig, RunMode  # noqa: E402
from swarm_runtime.supervise.launcher import run_local  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
VARIANTS = {
    "plain": {},
    "probe": {"probe": True},
    "record": {"record": True},
    "both": {"probe": True, "record": True},
}


def steps_per_second(model: Path, agents: int, steps: int, folder: Path, changes: dict[str, Any]) -> float:
    config = RunConfig(
        run_id=f"obs-{time.monotonic_ns()}",
        task="flocking",
        agents=agents,
        model=str(model),
        mode=RunMode.LOCKSTEP,
        steps=steps,
        seed=0,
        **changes,
    )
    result = run_local(config, folder, progress=False)
    assert result.exit_code == 0 and result.metrics is not None, f"run failed: {result.exit_code}"
    assert result.metrics is not None and result.metrics.timing.steps_per_second is not None
    return result.metrics.timing.steps_per_second


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--agents", type=int, default=10)
    args = parser.parse_args()
    with TemporaryDirectory() as tmp:
        folder = Path(tmp)
        model = folder / "model.safetensors"
        swarm_main(["model", "init", "--task", "flocking", "--out", str(model)])
        footprint: dict[str, list[dict[str, Any]]] = {"plain": [], "record": []}
        for r in range(args.repeats):
            footprint["plain"].append(agent_footprint(model, folder, 1))
            record = ("--record-to", str(folder / f"part{r}_{{r}}.mcap"))
            footprint["record"].append(agent_footprint(model, folder, 1, record))
        agent = {
            name: {
                "startup_s_median": statistics.median(f["startup_s_median"] for f in runs),
                "rss_mb_median": statistics.median(f["rss_mb_median"] for f in runs),
                "private_mb_median": statistics.median(f["private_mb_median"] for f in runs),
            }
            for name, runs in footprint.items()
        }
        rates: dict[str, list[float]] = {name: [] for name in VARIANTS}
        for r in range(args.repeats):  # alternating, so every variant sees the same machine
            for name, changes in VARIANTS.items():
                rate = steps_per_second(model, args.agents, args.steps, folder / f"{name}{r}", changes)
                rates[name].append(rate)
                print(f"repeat {r}: {name} {rate:.1f} steps/s", flush=True)
    plain = statistics.median(rates["plain"])
    lockstep = {
        name: {
            "steps_per_s_median": statistics.median(runs),
            "ratio_to_plain": statistics.median(runs) / plain,
            "runs": runs,
        }
        for name, runs in rates.items()
    }
    results = {
        "machine": "2 cores",
        "agents": args.agents,
        "steps": args.steps,
        "repeats": args.repeats,
        "agent_process": agent,
        "lockstep": lockstep,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "observability.json").write_text(json.dumps(results, indent=2))
    print(
        json.dumps(
            {"agent_process": agent, "lockstep": {k: v["ratio_to_plain"] for k, v in lockstep.items()}},
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
