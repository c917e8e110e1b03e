"""DAgger rollouts across processes: every start runs as a real swarm over Zenoh.

``LauncherCollector`` implements the :class:`~swarm_runtime.train.dagger.RolloutCollector`
protocol: it exports the current weights, and for each start launches router + simulation
server + N agent processes (``swarm run`` machinery) with the sim recording the expert's
action at every visited state; the run folder's trajectory becomes a labelled DAgger
trajectory. The agents use the unit-delayed filter, as a real network computes it, and the
run config's link impairment, so the aggregated data is what a deployed swarm visits.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.supervise.launcher import run_local
from swarm_runtime.tasks.base import Task
from swarm_runtime.train.dataset import TrajectoryGroup, labelled_group


@dataclass
class LauncherCollector:
    """Each DAgger rollout on a fresh swarm (router, sim, agents) of its own, one after another.

    What `--collector zenoh` did before the coordinator; kept as the baseline of
    `benchmarks/bench_coordinator.py` and the reference of the coordinator's bit-for-bit test.
    """

    task: Task[Any, Any]
    task_config: dict[str, Any] = field(default_factory=dict)
    impairment: ImpairmentConfig = field(default_factory=ImpairmentConfig)
    workdir: Path | None = None
    timings: list[tuple[float, float]] = field(default_factory=list)
    """Per rollout: (wall seconds of the whole run, seconds its steps took), for benchmarks."""

    def collect(
        self, weights: ModelWeights, starts: list[TrajectoryGroup], round_index: int
    ) -> list[TrajectoryGroup]:
        with tempfile.TemporaryDirectory(dir=self.workdir) as tmp:
            folder = Path(tmp)
            model = folder / "model.safetensors"
            weights.save(model)
            groups = []
            for gi, group in enumerate(starts):
                runs = []
                for b in range(group.size):
                    start_path = folder / f"start_{gi}_{b}.npz"
                    start_arrays: dict[str, Any] = {k: v[b : b + 1] for k, v in group.initial.items()}
                    np.savez(start_path, **start_arrays)
                    config = RunConfig(
                        run_id=f"dagger-{round_index}-{gi}-{b}-{np.random.default_rng().integers(1 << 30)}",
                        task=self.task.name,
                        task_config=self.task_config,
                        agents=group.num_agents,
                        model=str(model),
                        mode=RunMode.LOCKSTEP,
                        steps=self.task.horizon_steps,
                        record_expert=True,
                        plot=False,  # rollouts are data: nobody looks at their pictures
                        initial_state=str(start_path),
                        impairment=self.impairment,
                    )
                    began = time.monotonic()
                    run = run_local(config, folder / f"run_{gi}_{b}", progress=False)
                    steps_s = run.metrics.timing.seconds if run.metrics is not None else float("nan")
                    self.timings.append((time.monotonic() - began, steps_s))
                    if run.exit_code != 0:
                        raise RuntimeError(f"DAgger rollout {gi}/{b} failed with exit code {run.exit_code}")
                    with np.load(folder / f"run_{gi}_{b}" / "trajectory.npz") as data:
                        runs.append(
                            {k: data[k] for k in ("observations", "expert_actions", "state.positions")}
                        )
                groups.append(labelled_group(runs, group, round_index))
            return groups
