"""The retraining campaign of the fixed protocol (docs/training.md): every arm, three seeds, resumable.

    python models/campaign.py [--jobs 2] [--only flocking_] [--list] [--root runs/campaign]

Each job is one ``swarm`` command writing into ``ROOT/<name>`` (a dataset job, one file). A
finished job (its model or dataset file exists) is skipped; an unfinished training continues from
its checkpoint (``--resume``), so the command may be stopped at any point and run again. A job
starts when the jobs it needs are finished (motion trainings need their dataset). Each job's
output goes to ``ROOT/<name>.log``; its wall time and exit code to ``ROOT/campaign.jsonl``.

Jobs: flocking GGNN, sGGNN, sGGNN-tight and the Laplacian GGNN, sGGNN, sGGNN-tight, seeds 0-2;
motion GGNN, sGGNN and sGGNN-tight on the paper's 15 % dataset, seeds 0-2; and the paper's
ambiguities as sensitivity arms on seed 0 (issue 31): the follower expert's consensus on the range
graph instead of the complete graph, the leader law without the added damping, and motion
features relative to the robot's RRT path instead of its goal. (The fourth, a split judged
relative to R, changes only the metric: ``swarm eval … --set split_range_multiple=2`` on the main
models.) And the feature-scaling evidence for motion (seed 0, GGNN): standardized and
robust-with-clip features beside the raw ones of ``motion_ggnn_seed0`` (flocking's is in
docs/training.md).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.supervise.lifeline import child_environment  # noqa: E402 - after the path fix

SWARM = [sys.executable, "-m", "swarm_runtime.cli"]
SEEDS = (0, 1, 2)


@dataclass(frozen=True)
class Job:
    name: str
    args: tuple[str, ...]
    """The swarm command's arguments; ``{out}`` is the job's output path."""
    output: str
    """What exists once the job is finished, relative to the job's path."""
    needs: tuple[str, ...] = field(default=())

    def command(self, root: Path) -> list[str]:
        out = root / self.name
        resume = ["--resume"] if self.args[0] == "train" else []
        return [
            *SWARM,
            *(a.replace("{out}", str(out)).replace("{root}", str(root)) for a in self.args),
            *resume,
        ]

    def finished(self, root: Path) -> bool:
        return (root / self.name / self.output).exists() if self.output else (root / self.name).exists()


def _train(task: str, config: str, name: str, seed: int, *extra: str, needs: tuple[str, ...] = ()) -> Job:
    args = ("train", task, "--config", f"configs/{config}.yaml", "--out", "{out}", "--seed", str(seed))
    return Job(name, (*args, "--threads", "1", "--quiet", *extra), "model.safetensors", needs)


def jobs() -> list[Job]:
    out: list[Job] = []
    for seed in SEEDS:
        for arm in (
            "ggnn",
            "sggnn",
            "sggnn_tight",
            "laplacian_ggnn",
            "laplacian_sggnn",
            "laplacian_sggnn_tight",
        ):
            out.append(_train("flocking", f"flocking_{arm}", f"flocking_{arm}_seed{seed}", seed))
    for arm in ("ggnn", "sggnn"):
        out.append(
            _train(
                "flocking", f"flocking_{arm}", f"sensitivity_flocking_{arm}_range_consensus", 0,
                "--set", "task_config.consensus_graph=communication",
            )
        )  # fmt: skip
        out.append(
            _train(
                "flocking", f"flocking_{arm}", f"sensitivity_flocking_{arm}_no_damping", 0,
                "--set", "task_config.leader_damping=0",
            )
        )  # fmt: skip
    for name, guided in (("motion_data_d15.npz", "false"), ("motion_data_d15_rrt.npz", "true")):
        out.append(
            Job(
                name,
                ("dataset", "motion", "--set", "obstacle_density=0.15", "--set", f"rrt_guidance={guided}",
                 "--out", "{out}", "--quiet"),
                "",
            )
        )  # fmt: skip
    for scaling, extra in (("standardize", ()), ("robust", ("--set", "feature_clip=5.0"))):
        out.append(
            _train(
                "motion", "motion_ggnn", f"scaling_motion_ggnn_{scaling}", 0,
                "--set", f"feature_scaling={scaling}", *extra,
                "--dataset", "{root}/motion_data_d15.npz", needs=("motion_data_d15.npz",),
            )
        )  # fmt: skip
    for seed in SEEDS:
        for arm in ("ggnn", "sggnn", "sggnn_tight"):
            out.append(
                _train(
                    "motion", f"motion_{arm}", f"motion_{arm}_seed{seed}", seed,
                    "--dataset", "{root}/motion_data_d15.npz", needs=("motion_data_d15.npz",),
                )
            )  # fmt: skip
    for arm in ("ggnn", "sggnn"):
        out.append(
            _train(
                "motion", f"motion_{arm}", f"sensitivity_motion_{arm}_rrt_features", 0,
                "--set", "task_config.rrt_guidance=true", "--dataset", "{root}/motion_data_d15_rrt.npz",
                needs=("motion_data_d15_rrt.npz",),
            )
        )  # fmt: skip
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--jobs", type=int, default=2, help="jobs at a time (one torch thread each)")
    parser.add_argument("--only", default="", help="only the jobs whose name starts with this")
    parser.add_argument("--list", action="store_true", help="print the jobs and their state, run nothing")
    parser.add_argument("--root", type=Path, default=ROOT / "runs" / "campaign", help="output folder")
    args = parser.parse_args()
    # SIGTERM as Ctrl-C: the finally below stops the children; were this process killed, each
    # child's lifeline (it runs swarm's main) ends it.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    root: Path = args.root.resolve()
    root.mkdir(parents=True, exist_ok=True)
    every = {j.name: j for j in jobs()}
    todo = [j for j in every.values() if j.name.startswith(args.only)]
    if args.list:
        for job in todo:
            state = "done" if job.finished(root) else ("started" if (root / job.name).exists() else "to do")
            print(f"{state:>8}  {job.name}: swarm {' '.join(job.command(root)[3:])}")
        return 0
    pending = [j for j in todo if not j.finished(root)]
    running: dict[str, tuple[subprocess.Popen[bytes], float]] = {}
    failed: set[str] = set()
    try:
        while pending or running:
            for name, (process, started) in list(running.items()):
                if process.poll() is None:
                    continue
                del running[name]
                record = {"job": name, "exit": process.returncode, "seconds": round(time.time() - started, 1)}
                with open(root / "campaign.jsonl", "a") as sink:
                    sink.write(json.dumps(record) + "\n")
                print(json.dumps(record), flush=True)
                if process.returncode != 0:
                    failed.add(name)
            ready = [j for j in pending if all(every[n].finished(root) for n in j.needs)]
            blocked = [j for j in pending if set(j.needs) & failed]
            for job in blocked:
                pending.remove(job)
                print(f"skipped {job.name}: needs {', '.join(job.needs)}, which failed", flush=True)
            while ready and len(running) < args.jobs:
                job = ready.pop(0)
                pending.remove(job)
                with open(root / f"{job.name}.log", "ab") as log:  # the child keeps its own copy
                    child = subprocess.Popen(
                        job.command(root),
                        cwd=ROOT,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        env=child_environment(),
                    )
                running[job.name] = (child, time.time())
                print(f"started {job.name}", flush=True)
            if not ready and not running and pending:
                for job in pending:  # a need this run does not make (left out by --only)
                    missing = [n for n in job.needs if not every[n].finished(root)]
                    print(f"not started {job.name}: needs {', '.join(missing)} first", flush=True)
                failed.update(j.name for j in pending)
                break
            time.sleep(5)
    finally:
        for process, _ in running.values():  # our children end with us
            process.terminate()
        for process, _ in running.values():
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
