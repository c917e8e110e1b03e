"""The runtime at two revisions and both skeletons, alternating in one run, with CPU per step per process.

For each team size, each round runs a lockstep ``swarm run`` (flocking, an untrained model of the
shipped architecture) from a ``git worktree`` of ``--before`` and from this tree, then
``benchmarks/skeleton.py`` bare and as the work floor (with that model), one after the other.
Each run reports steps/s, and the CPU time of every process of the run (from /proc, sampled
once the run is under way and again before it ends) divided by the steps between the samples:
milliseconds of CPU per step for each agent, the sim (or the skeleton's coordinator), and the
whole machine's busy CPU (the router and the rest; nothing else should run). Medians over
rounds; ratios against both skeletons and after/before go to ``benchmarks/results/runtime_ab.json``.

    python benchmarks/bench_runtime_ab.py --before REV [--agents 10 20] [--rounds 3] [--steps 600]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from revisions import revision_tree, short_commit  # this folder: run as a script

from swarm_runtime.run_config import ADDRESSED_FROM_AGENTS

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
TICK = os.sysconf("SC_CLK_TCK")

ROLES = {"-m agent": "agent", "-m sim_server": "sim", "skeleton.py agent": "agent",
         "skeleton.py coordinator": "sim"}  # fmt: skip


def _machine_cpu() -> float:
    """CPU seconds all cores spent busy (user, nice, system, interrupts), from /proc/stat."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    user, nice, system, _idle, _iowait, irq, softirq = (int(v) for v in fields[:7])
    return (user + nice + system + irq + softirq) / TICK


def _cpu_by_role(root: int) -> dict[str, dict[int, float]]:
    """CPU seconds of every live descendant of process ``root``, by role."""
    parent: dict[int, int] = {}
    seen: dict[int, tuple[str, float]] = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(pid)] = int(fields[1])
        seen[int(pid)] = (command, (int(fields[11]) + int(fields[12])) / TICK)
    found: dict[str, dict[int, float]] = {}
    for pid, (command, cpu) in seen.items():
        up = pid
        while up not in (root, 0, 1) and up in parent:
            up = parent[up]
        if up != root:
            continue
        for pattern, role in ROLES.items():
            if pattern in command:
                found.setdefault(role, {})[pid] = cpu
    return found


def _sampled(command: list[str], env: dict[str, str], n: int, seconds: float) -> Any:
    """Run ``command``; once its ``n`` agents have run a while (start-up over), sample CPU by role
    twice, ``seconds`` apart, both while the run still steps."""
    samples: list[tuple[float, dict[str, dict[int, float]]]] = []
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

    def sample() -> None:
        while process.poll() is None and len(_cpu_by_role(process.pid).get("agent", [])) < n:
            time.sleep(0.05)
        time.sleep(3.0)  # imports, warm-up and readiness
        for _ in range(2):
            if process.poll() is not None:
                return
            found = _cpu_by_role(process.pid)
            found["machine"] = {0: _machine_cpu()}  # everything busy: the router and the rest too
            samples.append((time.perf_counter(), found))
            time.sleep(seconds)

    watcher = threading.Thread(target=sample, daemon=True)
    watcher.start()
    out, _ = process.communicate(timeout=900)
    watcher.join(timeout=5)
    if process.returncode != 0:
        raise RuntimeError(f"{command[:4]} exited {process.returncode}")
    return out, samples[:2] if len(samples) == 2 and process.returncode == 0 else []


def _per_step(
    samples: list[tuple[float, dict[str, dict[int, float]]]], steps_per_s: float
) -> dict[str, float]:
    if len(samples) < 2:
        return {}
    (t0, a), (t1, b) = samples
    steps = (t1 - t0) * steps_per_s
    out = {}
    for role in b:
        spent = [cpu - a[role][pid] for pid, cpu in b[role].items() if pid in a.get(role, {})]
        if spent:
            out[f"{role}_ms_per_step"] = 1000 * statistics.median(spent) / steps
            out[f"{role}s_total_ms_per_step"] = 1000 * sum(spent) / steps
    return out


def ours(tree: Path, model: Path, n: int, steps: int, folder: Path, seconds: float) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    command = [sys.executable, "-m", "swarm_runtime.cli", "run", "--agents", str(n), "--model", str(model),
               "--steps", str(steps), "--out", str(folder), "--quiet"]  # fmt: skip
    _, samples = _sampled(command, env, n, seconds)
    timing = json.loads((folder / "metrics.json").read_text())["timing"]
    return {"steps_per_s": timing["steps_per_second"], **_per_step(samples, timing["steps_per_second"])}


def skeleton(n: int, steps: int, seconds: float, work: Path | None = None) -> dict[str, float]:
    """The bare skeleton, or with ``work`` (a model) the work floor (``benchmarks/skeleton.py``)."""
    code = (
        "import sys; sys.path[:0] = [sys.argv[1], sys.argv[1] + '/benchmarks']; import bench_runtime as b; "
        "from pathlib import Path; from swarm_runtime.run_config import AggregateRouting as R; "
        "work = Path(sys.argv[4]) if sys.argv[4] else None; "
        "print(b.skeleton(int(sys.argv[2]), int(sys.argv[3]), R.AUTO, work))"
    )
    command = [sys.executable, "-c", code, str(ROOT), str(n), str(steps), str(work or "")]
    out, samples = _sampled(command, dict(os.environ), n, seconds)
    rate = float(out.strip().splitlines()[-1])
    return {"steps_per_s": rate, **_per_step(samples, rate)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--before", required=True, help="git revision to compare with")
    parser.add_argument("--agents", type=int, nargs="+", default=[10, 20])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=600)
    args = parser.parse_args()
    results: dict[str, Any] = {"machine": "2 cores", "steps": args.steps, "rounds": args.rounds}
    with tempfile.TemporaryDirectory() as scratch:
        scratch_path = Path(scratch)
        with revision_tree(args.before, scratch_path / "before") as before:
            model = scratch_path / "model.safetensors"
            subprocess.run([sys.executable, "-m", "swarm_runtime.cli", "model", "init", "--task", "flocking",
                            "--out", str(model)], check=True, capture_output=True)  # fmt: skip
            for n in args.agents:
                rows: dict[str, list[dict[str, float]]] = {"before": [], "after": [], "skeleton": []}
                if n <= ADDRESSED_FROM_AGENTS:  # the work floor sends on the broadcast keys only
                    rows["work_floor"] = []
                seconds = 2.0  # between the two CPU samples: well inside a run of --steps
                for r in range(args.rounds):
                    for label, tree in (("before", before), ("after", ROOT)):
                        rows[label].append(
                            ours(tree, model, n, args.steps, scratch_path / f"{label}{n}_{r}", seconds)
                        )
                    rows["skeleton"].append(skeleton(n, args.steps, seconds))
                    if "work_floor" in rows:
                        rows["work_floor"].append(skeleton(n, args.steps, seconds, work=model))
                    rates = ", ".join(f"{k} {v[-1]['steps_per_s']:.1f} steps/s" for k, v in rows.items())
                    print(f"N={n} round {r + 1}: {rates}", flush=True)
                medians = {
                    label: {key: statistics.median(row[key] for row in got if key in row) for key in got[0]}
                    for label, got in rows.items()
                }
                results[str(n)] = {
                    "median": medians,
                    "runs": rows,
                    "after_over_before": medians["after"]["steps_per_s"] / medians["before"]["steps_per_s"],
                    "before_over_skeleton": medians["before"]["steps_per_s"]
                    / medians["skeleton"]["steps_per_s"],
                    "after_over_skeleton": medians["after"]["steps_per_s"]
                    / medians["skeleton"]["steps_per_s"],
                }
                if "work_floor" in medians:
                    results[str(n)].update(
                        after_over_work_floor=medians["after"]["steps_per_s"]
                        / medians["work_floor"]["steps_per_s"],
                        work_floor_over_skeleton=medians["work_floor"]["steps_per_s"]
                        / medians["skeleton"]["steps_per_s"],
                    )
                print(
                    json.dumps({k: v for k, v in results[str(n)].items() if k != "runs"}, indent=1),
                    flush=True,
                )
    results["before"] = short_commit(args.before)
    results["after"] = short_commit()
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "runtime_ab.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {RESULTS / 'runtime_ab.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
