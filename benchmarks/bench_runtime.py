"""Runtime benchmarks (JSON in benchmarks/results/runtime.json, plot runtime_step_time.png).

- lockstep steps/s at N = 10, 20, 50: ours (swarm run), the bare skeleton and the work floor
  (the skeleton with the runtime's validated messages, GGNN and world: ``benchmarks/skeleton.py``),
  side by side in one run, alternating, median of ``--repeats``; ratio ours / skeleton (goal
  ≥ 0.8), and how much of the skeleton's pace the work alone leaves;
- RSS, private memory and start-up time of one agent process (goals ≤ 55 MB, ≤ 25 MB, ≤ 0.3 s),
  forked from the fork server (as swarm run starts agents) and spawned, alternating; and
  (``--start-ab``) whole lockstep runs with forked and with spawned agents, alternating;
- realtime mode at T = 0.01 s with 20 agents: fraction of steps with a missing action, and at
  wall-clock slowdowns 2, 5, 10 (period = slowdown × T) to find the pace 20 agents can hold; the
  goals themselves (``--realtime-only``): 12 agents at 10 ms and 20 agents at 20 ms, < 1 % missed,
  each beside the lockstep step time of both skeletons at that size;
- median step time versus N up to 250 agent processes, for each aggregate routing (broadcast:
  N² deliveries a step; addressed: N × degree), with the mean degree, so the growth can be read
  per delivery.

    python benchmarks/bench_runtime.py [--repeats 3] [--steps 200] [--quick]
    python benchmarks/bench_runtime.py --scaling-only [--scaling-agents 10 50 100 …] [--routings addressed …]
    python benchmarks/bench_runtime.py --lockstep-only [--agents 10 20 50]
    python benchmarks/bench_runtime.py --realtime-only [--repeats 3]
    python benchmarks/bench_runtime.py --footprint-only
    python benchmarks/bench_runtime.py --start-ab 50 250 --steps 40 --repeats 2
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.cli import main as swarm_main  # noqa: E402 - after the path fix
from swarm_runtime.run_config import ADDRESSED_FROM_AGENTS, AggregateRouting, RunConfig, RunMode  # noqa: E402
from swarm_runtime.supervise.launcher import ProcessGroup, free_port, run_local, start_router  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def ours(
    model: Path,
    n: int,
    steps: int,
    mode: RunMode,
    folder: Path,
    slowdown: float = 1.0,
    routing: AggregateRouting = AggregateRouting.AUTO,
    spawn_agents: bool = False,
) -> dict[str, Any]:
    config = RunConfig(
        aggregate_routing=routing,
        # hundreds of agent processes take minutes to start on two cores
        ready_timeout_s=max(60.0, 3.0 * n),
        realtime_slowdown=slowdown,
        run_id=f"bench-{n}-{mode.value}-{time.monotonic_ns()}",
        task="flocking",
        agents=n,
        model=str(model),
        mode=mode,
        steps=steps,
        seed=0,
    )
    began = time.monotonic()
    result = run_local(config, folder, progress=False, spawn_agents=spawn_agents)
    wall_s = time.monotonic() - began
    if result.exit_code != 0 or result.metrics is None:
        raise RunFailed(result.exit_code, folder)
    timing = {
        **result.metrics.timing.model_dump(),
        "agents_lost": len(result.metrics.agents_lost),
        "run_wall_s": wall_s,
        "aggregates_missed": (
            result.messages.agents_total.get("aggregates_missed") if result.messages is not None else None
        ),
    }
    import numpy as np

    with np.load(folder / "trajectory.npz") as data:
        timing["mean_degree"] = float(data["adjacency"].sum(axis=-1).mean())
    timing["addressed"] = config.addressed
    assert result.messages is not None
    timing["aggregates_received_per_step"] = result.messages.agents_total["aggregates_received"] / steps
    if mode is RunMode.REALTIME:
        # Steady state: the first second of a realtime run is a cold start (see docs/runtime.md).
        import numpy as np

        missing = np.load(folder / "trajectory.npz")["action_missing"][0]
        first = int(np.ceil(1.0 / (timing["wall_clock_period_ms"] / 1000)))
        timing["fraction_actions_missed_after_1s"] = float(missing[first:].mean()) if first < steps else None
    return timing


class RunFailed(Exception):
    """A benchmarked run that did not end well (its exit code, docs/runtime.md "Exit codes")."""

    def __init__(self, exit_code: int, folder: Path) -> None:
        super().__init__(f"run failed with exit code {exit_code} ({folder})")
        self.exit_code = exit_code
        self.folder = folder


def skeleton(
    n: int, steps: int, routing: AggregateRouting = AggregateRouting.AUTO, work: Path | None = None
) -> float:
    """Steps/s of ``benchmarks/skeleton.py``: the bare exchange, or with ``work`` (a model) the
    work floor (the runtime's messages validated, its GGNN, the flocking world)."""
    return float(skeleton_output(n, steps, routing, work)[-1])


def skeleton_output(
    n: int, steps: int, routing: AggregateRouting = AggregateRouting.AUTO, work: Path | None = None
) -> list[str]:
    """The skeleton coordinator's output lines (the last one: steps/s)."""
    group = ProcessGroup()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    extra = [routing.value] + ([str(work)] if work is not None else [])
    try:
        start_router(group, endpoint)
        script = str(ROOT / "benchmarks" / "skeleton.py")
        coord = group.start(
            "coordinator",
            [sys.executable, script, "coordinator", endpoint, str(n), str(steps), *extra],
            stdout=subprocess.PIPE,
        )
        for i in range(n):
            group.start(f"agent {i}", [sys.executable, script, "agent", endpoint, str(n), str(i), *extra])
        out, _ = coord.process.communicate(timeout=600)
        return out.decode().strip().splitlines()
    finally:
        group.shutdown(grace=2.0, last=[c for c in group.children if c.name == "router"])


def agent_footprint(
    model: Path, folder: Path, repeats: int, extra_args: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Start one agent (no sim), time until its liveliness token is visible, read its memory;
    ``extra_args`` go to the agent (``--record-to``). Both ways a launcher starts agents,
    alternating: forked from the pre-loaded fork server (the default; the top-level figures) and
    as a fresh interpreter (``spawned``). The fork server's own start is timed once."""
    from swarm_runtime.comm.keys import RunKeys
    from swarm_runtime.comm.session import ZenohOptions, open_session
    from swarm_runtime.config import dump_yaml_config
    from swarm_runtime.supervise.launcher import package_environment, start_fork_server
    from swarm_runtime.supervise.lifeline import child_environment

    group = ProcessGroup()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = package_environment()
    ways: dict[str, dict[str, list[float]]] = {
        way: {"startup_s": [], "rss_mb": [], "pss_mb": [], "private_mb": []} for way in ("forked", "spawned")
    }
    try:
        start_router(group, endpoint)
        t0 = time.perf_counter()
        forks = start_fork_server(group, env)
        server_start = time.perf_counter() - t0
        with open_session(ZenohOptions(connect=(endpoint,))) as session:
            for r in range(2 * repeats):
                way = ("forked", "spawned")[r % 2]
                config = RunConfig(
                    run_id=f"footprint{r}",
                    task="flocking",
                    agents=2,
                    model=str(model),
                    mode=RunMode.LOCKSTEP,
                    ready_timeout_s=60,
                )
                path = folder / f"footprint{r}.yaml"
                path.write_text(dump_yaml_config(config))
                args = [
                    "--config",
                    str(path),
                    "--id",
                    "0",
                    "--connect",
                    endpoint,
                    *[a.replace("{r}", str(r)) for a in extra_args],
                ]
                t0 = time.perf_counter()
                if way == "forked":
                    process: Any = forks.spawn(args, child_environment(env), stderr=None)
                else:
                    argv = [sys.executable, "-m", "agent", *args]
                    process = group.start(f"agent{r}", argv, env=env).process
                key = RunKeys(config.run_id).alive_agent(0)
                while not list(session.liveliness().get(key, timeout=0.5)):
                    if time.perf_counter() - t0 > 60:
                        raise RuntimeError("agent did not start")
                ways[way]["startup_s"].append(time.perf_counter() - t0)
                rollup = _smaps_rollup_mb(process.pid)
                ways[way]["rss_mb"].append(rollup["Rss"])
                ways[way]["pss_mb"].append(rollup["Pss"])
                ways[way]["private_mb"].append(rollup["Private_Clean"] + rollup["Private_Dirty"])
                process.terminate()
                process.wait(timeout=10)
        forks.close()
    finally:
        group.shutdown(grace=2.0)

    def summary(measured: dict[str, list[float]]) -> dict[str, Any]:
        medians = {f"{name}_median": statistics.median(values) for name, values in measured.items()}
        return {**medians, **measured}

    return {
        **summary(ways["forked"]),
        "spawned": summary(ways["spawned"]),
        "fork_server_start_s": server_start,
        "note": "forked: an agent as swarm run starts it, a fork of the fork server (which imported an "
        "agent's modules once); spawned: python -m agent (swarm run --spawn-agents). RSS counts shared "
        "library pages (zenoh's .so alone ~13 MB) and, forked, the server's pages the agent shares; "
        "private memory is what each further agent adds.",
    }


def _smaps_rollup_mb(pid: int) -> dict[str, float]:
    fields = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        name, value = line.split(":", 1)
        fields[name] = int(value.split()[0]) / 1024
    return fields


PIPELINED_QUEUE_SKELETON = "pipelined: aggregate for t+1 sent after acting at t, as the runtime does"
SKELETON = (
    "pipelined (aggregate for t+1 sent after acting at t, as the runtime does), acting in the "
    "Zenoh callback that completes a step"
)

SCALING_AGENTS = (10, 25, 50, 100, 150, 200, 250)
SCALING_STEPS = 40


def plot_scaling(points: dict[str, dict[str, Any]]) -> None:
    """``runtime_step_time.png``: step time and time per delivery against N, per routing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for routing in sorted(points):
        by_n = {k: v for k, v in points[routing].items() if "median_step_ms" in v}  # failed sizes have none
        ns = sorted(int(k) for k in by_n)
        if not ns:
            continue
        step_ms = [by_n[str(n)]["median_step_ms"] for n in ns]
        (line,) = axes[0].plot(ns, step_ms, marker="o", label=routing)
        axes[1].plot(ns, [by_n[str(n)]["step_us_per_delivery"] for n in ns], marker="o", label=routing)
        if routing == AggregateRouting.ADDRESSED.value and "mean_degree" in by_n[str(ns[0])]:
            # what linear growth in N × degree would give, from the smallest size
            work = [n * by_n[str(n)]["mean_degree"] for n in ns]
            axes[0].plot(
                ns,
                [step_ms[0] * w / work[0] for w in work],
                "--",
                color=line.get_color(),
                alpha=0.6,
                label="∝ N × degree",
            )
        lost = [n for n in ns if by_n[str(n)].get("agents_lost", 0) > 0]
        if lost:
            axes[0].plot(
                lost,
                [by_n[str(n)]["median_step_ms"] for n in lost],
                "x",
                color="red",
                markersize=9,
                label=f"{routing}: agents reported lost (rejoined)",
            )
    axes[0].set_ylabel("lockstep step time [ms]")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("step time per aggregate delivery [µs]")
    axes[1].set_ylim(bottom=0)
    for ax in axes:
        ax.set_xlabel("agent processes N")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(
        "flocking, lockstep, 2 cores: broadcast delivers N(N−1) aggregates a step, addressed N·degree"
    )
    fig.tight_layout()
    fig.savefig(RESULTS / "runtime_step_time.png", dpi=120)
    plt.close(fig)


def scaling(
    model: Path,
    folder: Path,
    agents: tuple[int, ...] = SCALING_AGENTS,
    routings: tuple[AggregateRouting, ...] = (AggregateRouting.BROADCAST, AggregateRouting.ADDRESSED),
    save: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Median lockstep step time per routing and N (sizes alternating between the routings), the
    mean degree, the step time per aggregate the agents received, and agents that dropped out;
    ``save`` gets the result so far after every size (a sweep of hundreds of agents takes an hour)."""
    points: dict[str, dict[str, Any]] = {r.value: {} for r in routings}
    for n in agents:
        for routing in routings:
            try:
                timing = ours(
                    model,
                    n,
                    SCALING_STEPS,
                    RunMode.LOCKSTEP,
                    folder / f"s{n}{routing.value}",
                    routing=routing,
                )
            except RunFailed as failed:
                if failed.exit_code in (130, 143):
                    raise  # the benchmark itself was interrupted (SIGINT, SIGTERM): stop, not the next size
                # Kept, not hidden: where a size stops working is a result too.
                kept = ROOT / "runs" / "bench_scaling" / f"{routing.value}_{n}"
                shutil.rmtree(kept, ignore_errors=True)
                shutil.copytree(failed.folder, kept, ignore=shutil.ignore_patterns("*.npz", "*.mcap"))
                points[routing.value][str(n)] = {"failed_exit_code": failed.exit_code, "logs": str(kept)}
                if save is not None:
                    save({"step_time_vs_agents": {"steps": SCALING_STEPS, **points}})
                print(
                    f"{routing.value} N={n}: failed with exit code {failed.exit_code}; logs in {kept}",
                    flush=True,
                )
                continue
            deliveries = timing["aggregates_received_per_step"]  # counted by the agents, not estimated
            points[routing.value][str(n)] = {
                "median_step_ms": timing["median_step_ms"],
                "agents_lost": timing["agents_lost"],
                "steps_per_second": timing["steps_per_second"],
                "mean_degree": timing["mean_degree"],
                "aggregate_deliveries_per_step": deliveries,
                "step_us_per_delivery": 1000.0 * timing["median_step_ms"] / deliveries,
            }
            print(
                f"{routing.value} N={n}: median step {timing['median_step_ms']:.1f} ms, mean degree "
                f"{timing['mean_degree']:.1f}, {points[routing.value][str(n)]['step_us_per_delivery']:.1f} "
                f"µs per delivery, agents lost {timing['agents_lost']}",
                flush=True,
            )
            if save is not None:
                save({"step_time_vs_agents": {"steps": SCALING_STEPS, **points}})
    plot_scaling(points)
    return {"step_time_vs_agents": {"steps": SCALING_STEPS, **points}}


REALTIME_TARGETS = ((12, 1.0), (20, 2.0))
"""Issue 14's realtime goals: 12 agents at T = 10 ms, 20 agents at a 20 ms period (< 1 % missed)."""


def realtime_runs(
    model: Path, folder: Path, n: int, slowdowns: tuple[float, ...], repeats: int
) -> dict[str, Any]:
    """Realtime runs of ``n`` agents (300 steps) at each wall-clock period 10 ms × slowdown:
    medians over ``repeats`` of the fractions of steps and actions that missed their tick."""
    realtime: dict[str, Any] = {}
    for slowdown in slowdowns:
        runs = [
            ours(model, n, 300, RunMode.REALTIME, folder / f"rt{n}_{slowdown:g}_{r}", slowdown)
            for r in range(repeats)
        ]
        realtime[f"slowdown_{slowdown:g}"] = _realtime_row(n, slowdown, runs)
    return realtime


def _realtime_row(n: int, slowdown: float, runs: list[dict[str, Any]]) -> dict[str, Any]:
    row = {
        "wall_clock_period_ms": 10.0 * slowdown,
        "fraction_steps_missing_actions_median": statistics.median(
            r["fraction_steps_missing_actions"] for r in runs
        ),
        "fraction_actions_missed_median": statistics.median(r["fraction_actions_missed"] for r in runs),
        "fraction_actions_missed_after_1s_median": statistics.median(
            r["fraction_actions_missed_after_1s"] for r in runs
        ),
        "runs": runs,
    }
    print(
        f"realtime {n} agents, period {10 * slowdown:g} ms: steps missing an action "
        f"{row['fraction_steps_missing_actions_median']:.3f}, actions missed "
        f"{row['fraction_actions_missed_median']:.3f}, "
        f"after 1 s {row['fraction_actions_missed_after_1s_median']:.3f}",
        flush=True,
    )
    return row


def realtime_target(model: Path, folder: Path, n: int, slowdown: float, repeats: int) -> dict[str, Any]:
    """A realtime goal (``n`` agents at 10 ms × slowdown), and beside it, alternating, the lockstep
    step time of the bare skeleton and of the work floor at the same size: a period shorter than
    the floor's step leaves the 2 cores no time to do a step's work within it, whatever the runtime."""
    runs, bare, work = [], [], []
    for r in range(repeats):
        runs.append(ours(model, n, 300, RunMode.REALTIME, folder / f"rt{n}_{slowdown:g}_{r}", slowdown))
        bare.append(1000.0 / skeleton(n, 300))
        work.append(1000.0 / skeleton(n, 300, work=model))
    row = _realtime_row(n, slowdown, runs)
    row.update(
        skeleton_lockstep_step_ms=statistics.median(bare),
        work_floor_lockstep_step_ms=statistics.median(work),
        skeleton_lockstep_step_ms_runs=bare,
        work_floor_lockstep_step_ms_runs=work,
    )
    print(
        f"  lockstep floors at {n} agents: bare skeleton {row['skeleton_lockstep_step_ms']:.1f} ms a step, "
        f"work floor {row['work_floor_lockstep_step_ms']:.1f} ms (period {10 * slowdown:g} ms)",
        flush=True,
    )
    return {f"slowdown_{slowdown:g}": row}


def start_ab(model: Path, folder: Path, sizes: tuple[int, ...], steps: int, rounds: int) -> dict[str, Any]:
    """Lockstep runs with forked and with spawned agents, alternating at each size: the median
    step, the whole run's wall time (start-up included) and what was lost or missed. Addressed
    routing from 100 agents on, as ``auto`` would choose."""
    out: dict[str, Any] = {"steps": steps, "rounds": rounds}
    for n in sizes:
        routing = AggregateRouting.ADDRESSED if n >= 100 else AggregateRouting.AUTO
        runs: dict[str, list[dict[str, Any]]] = {"forked": [], "spawned": []}
        for r in range(rounds):
            for way in ("spawned", "forked"):
                timing = ours(
                    model,
                    n,
                    steps,
                    RunMode.LOCKSTEP,
                    folder / f"ab{n}_{way}_{r}",
                    routing=routing,
                    spawn_agents=way == "spawned",
                )
                runs[way].append(
                    {
                        k: timing[k]
                        for k in ("median_step_ms", "run_wall_s", "agents_lost", "aggregates_missed")
                    }
                )
                print(f"N={n} {way} round {r}: {runs[way][-1]}", flush=True)
        out[str(n)] = {
            way: {
                "median_step_ms": statistics.median(x["median_step_ms"] for x in measured),
                "run_wall_s": statistics.median(x["run_wall_s"] for x in measured),
                "runs": measured,
            }
            for way, measured in runs.items()
        }
    return out


def previous_results() -> dict[str, Any]:
    """What ``runtime.json`` holds so far (empty when absent): the ``--…-only`` modes rerun one
    part and keep the rest."""
    path = RESULTS / "runtime.json"
    found: dict[str, Any] = json.loads(path.read_text()) if path.is_file() else {}
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--quick", action="store_true", help="N = 10 and 20 only, no scaling sweep")
    parser.add_argument("--scaling-only", action="store_true", help="rerun only the step-time sweep")
    parser.add_argument(
        "--lockstep-only",
        action="store_true",
        help="rerun only ours against the skeleton (for --agents), keeping the rest of the JSON",
    )
    parser.add_argument("--agents", type=int, nargs="+", default=None, help="team sizes of the lockstep part")
    parser.add_argument("--scaling-agents", type=int, nargs="+", default=list(SCALING_AGENTS))
    parser.add_argument(
        "--footprint-only", action="store_true", help="rerun only the agent process's memory and start-up"
    )
    parser.add_argument(
        "--realtime-only",
        action="store_true",
        help="rerun only the issue's realtime goals (12 agents at 10 ms, 20 at 20 ms), keeping the rest",
    )
    parser.add_argument(
        "--routings", nargs="+", default=["broadcast", "addressed"], choices=["broadcast", "addressed"]
    )
    parser.add_argument(
        "--start-ab",
        type=int,
        nargs="+",
        default=None,
        metavar="N",
        help="rerun only forked against spawned agents at these team sizes (lockstep, --steps, --repeats)",
    )
    args = parser.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    results: dict[str, object] = {"machine": "2 cores", "steps": args.steps, "repeats": args.repeats}
    with TemporaryDirectory() as tmp:
        folder = Path(tmp)
        model = folder / "model.safetensors"
        swarm_main(["model", "init", "--task", "flocking", "--out", str(model)])
        if args.footprint_only:
            previous = previous_results()
            previous["agent_process"] = agent_footprint(model, folder, repeats=5)
            print("agent process:", previous["agent_process"], flush=True)
            (RESULTS / "runtime.json").write_text(json.dumps(previous, indent=2))
            return 0
        if args.start_ab:
            previous = previous_results()
            previous["forked_vs_spawned"] = start_ab(
                model, folder, tuple(args.start_ab), args.steps, args.repeats
            )
            (RESULTS / "runtime.json").write_text(json.dumps(previous, indent=2))
            return 0
        if args.realtime_only:
            previous = previous_results()
            previous["realtime_targets"] = {
                f"{n}_agents": realtime_target(model, folder, n, slowdown, args.repeats)
                for n, slowdown in REALTIME_TARGETS
            }
            (RESULTS / "runtime.json").write_text(json.dumps(previous, indent=2))
            return 0
        if args.scaling_only:
            previous = previous_results()
            routings = tuple(AggregateRouting(r) for r in args.routings)

            def save(part: dict[str, Any]) -> None:
                """Merged by routing and size into what earlier sweeps measured."""
                merged = dict(previous.get("step_time_vs_agents", {}))
                for routing, by_n in part["step_time_vs_agents"].items():
                    if isinstance(by_n, dict):
                        by_n = {**merged.get(routing, {}), **by_n}
                    merged[routing] = by_n
                (RESULTS / "runtime.json").write_text(
                    json.dumps({**previous, "step_time_vs_agents": merged}, indent=2)
                )

            save(scaling(model, folder, tuple(args.scaling_agents), routings, save))
            # Every size measured so far, not only this sweep's (the JSON merges by routing and size).
            merged = json.loads((RESULTS / "runtime.json").read_text())["step_time_vs_agents"]
            plot_scaling({r: v for r, v in merged.items() if isinstance(v, dict)})
            return 0
        lockstep = {}
        sizes = args.agents or ([10, 20] if args.quick else [10, 20, 50])
        for n in sizes:
            ours_runs, skel_runs, work_runs = [], [], []
            # The work floor sends on the broadcast keys only, as ours does up to this size.
            with_work = n <= ADDRESSED_FROM_AGENTS
            for r in range(args.repeats):  # alternate so all see the same machine state
                ours_runs.append(
                    ours(model, n, args.steps, RunMode.LOCKSTEP, folder / f"o{n}_{r}")["steps_per_second"]
                )
                skel_runs.append(skeleton(n, args.steps))
                if with_work:
                    work_runs.append(skeleton(n, args.steps, work=model))
            o, s = statistics.median(ours_runs), statistics.median(skel_runs)
            lockstep[str(n)] = {
                "ours_steps_per_s": o,
                "skeleton_steps_per_s": s,
                "ratio": o / s,
                "ours_runs": ours_runs,
                "skeleton_runs": skel_runs,
            }
            line = f"N={n}: ours {o:.1f} steps/s, skeleton {s:.1f} steps/s, ratio {o / s:.2f}"
            if with_work:
                w = statistics.median(work_runs)
                # The machine's pace drifts between repeats (shared cores): each repeat's ratio pairs
                # runs made side by side, so their median is the drift-free figure.
                paired = [a / b for a, b in zip(ours_runs, work_runs, strict=True)]
                lockstep[str(n)].update(
                    work_floor_steps_per_s=w,
                    work_floor_over_skeleton=w / s,
                    ours_over_work_floor=o / w,
                    ours_over_work_floor_paired_median=statistics.median(paired),
                    ours_over_work_floor_paired=paired,
                    work_floor_runs=work_runs,
                )
                line += (
                    f"; work floor {w:.1f} steps/s ({w / s:.2f} of the skeleton, ours {o / w:.2f} of it; "
                    f"median of the paired repeats' ratios {statistics.median(paired):.2f})"
                )
            print(line, flush=True)
        if args.lockstep_only:
            previous = previous_results()
            if "lockstep" in previous and "skeleton" not in previous["lockstep"]:
                # measured against the earlier skeleton, which sent aggregates on the critical path
                previous["lockstep_unpipelined_skeleton"] = previous.pop("lockstep")
            if previous.get("lockstep", {}).get("skeleton") == PIPELINED_QUEUE_SKELETON:
                # measured against the skeleton that handed every message to its main thread
                previous["lockstep_queue_skeleton"] = previous.pop("lockstep")
            previous["lockstep"] = {
                **previous.get("lockstep", {}),
                **lockstep,
                "skeleton": SKELETON,
                "steps": args.steps,
                "repeats": args.repeats,
            }
            (RESULTS / "runtime.json").write_text(json.dumps(previous, indent=2))
            return 0
        results["lockstep"] = lockstep
        results["agent_process"] = agent_footprint(model, folder, repeats=5)
        print("agent process:", results["agent_process"], flush=True)
        results["realtime_20_agents"] = realtime_runs(model, folder, 20, (1.0, 2.0, 5.0, 10.0), args.repeats)
        if not args.quick:
            results.update(scaling(model, folder))
    (RESULTS / "runtime.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {RESULTS / 'runtime.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
