"""A run's summary as ``swarm run`` and ``swarm sim`` print it, from its metrics and message statistics."""

from __future__ import annotations

from pathlib import Path

from swarm_runtime.files import strict_json
from swarm_runtime.outputs.run_stats import MessageStats, ProbeSummary, RunMetrics


def drop_reasons(totals: dict[str, int]) -> str:
    from swarm_runtime.comm.impairment import REASONS

    parts = [
        f"{r} {totals[f'aggregates_dropped_{r}']}" for r in REASONS if totals.get(f"aggregates_dropped_{r}")
    ]
    return f" ({', '.join(parts)})" if parts else ""


def print_run_summary(
    exit_code: int,
    out: Path,
    metrics: RunMetrics | None,
    messages: MessageStats | None,
    json_output: bool = False,
) -> None:
    """What a run did, in the lines ``swarm run`` prints (README, "Reading the output"), or one
    JSON object with the exit code, the run folder, its metrics and message statistics."""
    if json_output:
        summary = {
            "exit_code": exit_code,
            "run_folder": str(out),
            "metrics": metrics.model_dump() if metrics is not None else None,
            "messages": messages.model_dump() if messages is not None else None,
        }
        print(strict_json(summary, indent=None))
        return
    from swarm_runtime import exit_codes

    m, msg = metrics, messages
    if exit_code != exit_codes.OK:
        print(f"run FAILED: {exit_codes.describe(exit_code)} (exit code {exit_code}); logs in {out / 'logs'}")
    if m is None:
        return
    timing = m.timing
    if m.status == "interrupted":
        print(f"  interrupted: {timing.steps} of {timing.planned_steps} steps simulated and written")
    rate = f"{timing.steps_per_second:.1f}" if timing.steps_per_second is not None else "∞"
    print(
        f"{m.task}: {m.agents} agent processes, {m.mode}, {timing.steps} steps "
        f"in {timing.seconds:.1f} s ({rate} steps/s)"
    )
    from swarm_runtime.tasks import task_class

    print(f"  {task_class(m.task).summary_line(m.task_metrics)}")
    if m.probe is not None:
        _print_probe(m.probe)
    if m.agents_lost:
        print(f"  agents lost (agent: step): {m.agents_lost}")
    if m.agents_rejoined:
        print(f"  agents rejoined (agent: step): {m.agents_rejoined}")
    if msg is not None:
        if msg.agents_reported < m.agents:
            print(
                f"  agent reports: {msg.agents_reported} of {m.agents} (the agents' counts "
                "below are of those that reported)"
            )
        totals = msg.agents_total
        if msg.aggregate_delivery_ratio is None:
            print("  no aggregates expected")
        print(
            f"  dropped (emulated) {totals.get('aggregates_dropped_emulated', 0)}{drop_reasons(totals)}, "
            f"missed {totals.get('aggregates_missed', 0)}, late {totals.get('aggregates_late', 0)} "
            f"({totals.get('aggregates_late_not_neighbour', 0)} of them from non-neighbours), "
            f"invalid {totals.get('invalid', 0) + msg.sim.get('invalid', 0)}, "
            f"actions missed {msg.sim.get('actions_missed', 0)}"
        )
        _print_robot_links(m, msg)
        if msg.fraction_aggregates_used is not None:
            ages = ", ".join(f"{k}: {v}" for k, v in msg.aggregate_ages.items())
            print(
                f"  aggregates combined {msg.fraction_aggregates_used:.1%} "
                f"(on time {msg.fraction_aggregates_fresh or 0.0:.1%}); ages in steps {{{ages}}}"
            )
        if msg.latency_ms is not None:
            lat = msg.latency_ms
            print(f"  aggregate latency median {lat.median:.2f} ms, p95 {lat.p95:.2f} ms")
    plot = out / "trajectory.png"
    # a run without plots (RunConfig.plot) is not told to have one
    print(f"  run folder: {out} (trajectory plot: {plot})" if plot.is_file() else f"  run folder: {out}")


def _print_probe(probe: ProbeSummary) -> None:
    diss = ", ".join(f"{d:.3g}" for d in probe.diss or [])
    if probe.diss_tight:
        diss += " (tight bound: " + ", ".join(f"{d:.3g}" for d in probe.diss_tight) + ")"
    verdict = "certified δISS" if probe.certified_diss else "not certified δISS"
    rate, worst = probe.rate_per_step, probe.worst_rate_per_step
    if rate is None or worst is None or probe.gap_first_step is None or probe.gap_last_step is None:
        print("  δISS probe: too few steps to measure")
        return
    print(
        f"  δISS probe: measured contraction {rate:.3g} per step (worst agent "
        f"{worst:.3g}), 𝒜_δ per layer {diss} ({verdict}); "
        f"gap {probe.gap_first_step:.3g} → {probe.gap_last_step:.3g}"
    )


def _print_robot_links(m: RunMetrics, msg: MessageStats) -> None:
    """The sensing line (when a reading was stale) and the actions line (realtime, or delayed)."""
    readings = msg.observation_ages
    if any(k not in ("0", "none") and v for k, v in readings.items()):
        ages = ", ".join(f"{k}: {v}" for k, v in readings.items() if k != "none")
        print(f"  sensing: readings used, by age in steps {{{ages}}}")
    applied = msg.action_ages
    delayed = any(k not in ("0", "none") and v for k, v in applied.items())
    if (m.mode == "realtime" or delayed) and applied:
        late = sum(v for k, v in applied.items() if k not in ("0", "none"))
        total = sum(applied.values())
        ages = ", ".join(f"{k}: {v}" for k, v in applied.items())
        print(
            f"  actions applied on time {msg.fraction_actions_on_time or 0.0:.1%}, "
            f"older (late, delayed or held) {late / total:.1%}, "
            f"zero control {msg.fraction_actions_zeroed or 0.0:.1%}; "
            f"ages in steps {{{ages}}}"
        )
