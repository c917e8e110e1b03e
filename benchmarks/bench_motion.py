"""The motion task's expert and training costs (JSON in benchmarks/results/motion.json).

- **planning**: Informed RRT* per robot path (median over the paths of one draw), and a whole
  draw of initial states (maps, starts, goals, every path) per trajectory;
- **expert step**: one MPC action for the whole team (sequential convex programming, Clarabel),
  median over ``--steps`` steps of an expert rollout, at N = 10, 25, 50 and 20 % obstacles;
- **dataset**: the paper's dataset cost per trajectory, from those two (a draw plus a horizon of
  expert steps), and measured for ``--dataset-trajectories`` trajectories at N = 10;
- **training epoch**: median epoch time of the shipped motion configs' first epochs on the same
  machine (``--epochs``; one torch thread, as the configs train).

    python benchmarks/bench_motion.py [--steps 20] [--epochs 3] [--dataset-trajectories 2] [--out F]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.config import load_yaml_config  # noqa: E402 - after the path fix
from swarm_runtime.tasks import get_task  # noqa: E402
from swarm_runtime.tasks._motion_expert import PathPlanner  # noqa: E402
from swarm_runtime.train.config import TrainConfig  # noqa: E402
from swarm_runtime.train.dataset import DatasetConfig, ExpertDataset, generate_expert_dataset  # noqa: E402


def expert_costs(agents: int, steps: int, density: float) -> dict[str, Any]:
    task = get_task("motion").with_overrides({"obstacle_density": density})
    rng = np.random.default_rng(agents)
    started = time.perf_counter()
    state = task.sample_initial_states(agents, 1, rng)
    draw = time.perf_counter() - started
    obstacles = state.obstacles[0][state.obstacles[0, :, 2] > 0]
    c = task.config
    planner = PathPlanner(obstacles, c.map_size, c.robot_radius + c.obstacle_clearance)
    plans = []
    for i in range(min(agents, 10)):
        t0 = time.perf_counter()
        planner.plan(state.positions[0, i], state.goals[0, i], seed=i + 1, iterations=c.planner_iterations)
        plans.append(time.perf_counter() - t0)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        action = task.expert_actions(state)
        times.append(time.perf_counter() - t0)
        state = task.step(state, action)
    step = statistics.median(times)
    return {
        "agents": agents,
        "obstacle_density": density,
        "draw_s_per_trajectory": draw,
        "plan_median_s_per_path": statistics.median(plans),
        "expert_step_median_s": step,
        "expert_step_p90_s": float(np.percentile(times, 90)),
        "dataset_s_per_trajectory_estimate": draw + step * task.horizon_steps,
    }


def epoch_times(config_path: Path, epochs: int, dataset: ExpertDataset) -> dict[str, Any]:
    config = load_yaml_config(config_path, TrainConfig).replace(epochs=epochs, dagger_every=0)
    from swarm_runtime.train.dagger import DaggerTrainer

    with TemporaryDirectory() as folder:
        trainer = DaggerTrainer(config, Path(folder), dataset=dataset, progress=False)
        times = []
        for _ in range(epochs):
            t0 = time.perf_counter()
            trainer.train_epoch()
            times.append(time.perf_counter() - t0)
    return {
        "config": str(config_path.relative_to(ROOT)),
        "epoch_median_s": statistics.median(times),
        "epochs": epochs,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20, help="expert steps timed per team size")
    parser.add_argument("--epochs", type=int, default=3, help="training epochs timed per config")
    parser.add_argument(
        "--dataset-trajectories", type=int, default=3, help="trajectories of the measured dataset"
    )
    parser.add_argument(
        "--dataset",
        type=Path,
        default=ROOT / "runs" / "motion" / "data_d15.npz",
        help="the paper's dataset (swarm dataset motion --set obstacle_density=0.15) to time epochs on",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "motion.json")
    args = parser.parse_args()
    results: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "load_at_start": os.getloadavg()[0]},
        "expert": [expert_costs(n, args.steps, 0.2) for n in (10, 25, 50)],
    }
    task = get_task("motion").with_overrides({"obstacle_density": 0.15})
    t0 = time.perf_counter()
    made = DatasetConfig(trajectories=args.dataset_trajectories, team_sizes=[10], split=(0.0, 0.0, 1.0))
    generate_expert_dataset(task, made)
    results["dataset_n10_s_per_trajectory"] = (time.perf_counter() - t0) / args.dataset_trajectories
    if args.dataset.is_file():
        dataset = ExpertDataset.load(args.dataset)
        results["training"] = [
            epoch_times(ROOT / "configs" / name, args.epochs, dataset)
            for name in ("motion_ggnn.yaml", "motion_sggnn.yaml")
        ]
    else:
        print(f"no {args.dataset}: epoch times not measured", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
