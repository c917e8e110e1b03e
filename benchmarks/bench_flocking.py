"""Flocking benchmarks (JSON in benchmarks/results/flocking.json).

- generating the 120-trajectory expert dataset (goal ≤ 10 s), median of ``--repeats``;
- one training epoch on the 84 training trajectories, GGNN and sGGNN side by side;
- with ``--pipeline``: the whole train-with-DAgger pipeline of configs/flocking_sggnn.yaml
  (goal ≤ 10 min).

    python benchmarks/bench_flocking.py [--repeats 3] [--pipeline]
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

from swarm_runtime.config import load_yaml_config  # noqa: E402 - after the path fix
from swarm_runtime.tasks import get_task  # noqa: E402
from swarm_runtime.train.config import TrainConfig  # noqa: E402
from swarm_runtime.train.dagger import DaggerTrainer  # noqa: E402
from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pipeline", action="store_true")
    args = parser.parse_args()
    results: dict[str, object] = {"machine": "2 cores", "repeats": args.repeats}
    task = get_task("flocking")
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        dataset = generate_expert_dataset(task, DatasetConfig())
        times.append(time.perf_counter() - t0)
    results["dataset_120_trajectories_s"] = {"median": statistics.median(times), "runs": times}
    print(f"dataset: {statistics.median(times):.2f} s", flush=True)
    epochs: dict[str, list[float]] = {"ggnn": [], "sggnn": []}
    with TemporaryDirectory() as tmp:
        trainers = {
            name: DaggerTrainer(
                load_yaml_config(ROOT / "configs" / f"flocking_{name}.yaml", TrainConfig),
                Path(tmp) / name,
                dataset=dataset,
                progress=False,
            )
            for name in epochs
        }
        for _ in range(args.repeats):  # alternate GGNN and sGGNN epochs
            for name, trainer in trainers.items():
                t0 = time.perf_counter()
                trainer.train_epoch()
                epochs[name].append(time.perf_counter() - t0)
        results["epoch_84_trajectories_s"] = {
            name: {"median": statistics.median(v), "runs": v} for name, v in epochs.items()
        }
        print("epoch:", {k: round(statistics.median(v), 2) for k, v in epochs.items()}, flush=True)
        if args.pipeline:
            config = load_yaml_config(ROOT / "configs" / "flocking_sggnn.yaml", TrainConfig)
            t0 = time.perf_counter()
            DaggerTrainer(config, Path(tmp) / "pipeline", progress=True).run()
            results["pipeline_sggnn_s"] = time.perf_counter() - t0
            print(f"pipeline: {results['pipeline_sggnn_s']:.0f} s", flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "flocking.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {RESULTS / 'flocking.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
