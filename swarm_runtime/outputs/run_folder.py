"""A run folder from what a run simulated: ``config.yaml``, ``trajectory.npz``, ``metrics.json``,
``messages.json``, ``trajectory.png`` (and ``probe.png`` for a probed run), and the sim's part of
the recording.

Every file is written under a temporary name and renamed into place, so a folder holds complete
files; an interrupted run is marked as such in ``metrics.json``. The summaries here (aggregate,
action and observation ages, the probe's contraction) are documented in docs/runtime.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarm_runtime.comm.links import NO_AGGREGATE
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.files import atomic_path, write_atomically
from swarm_runtime.outputs.run_result import RunResult
from swarm_runtime.outputs.run_stats import (
    AgentCertificate,
    LatencySummary,
    MessageStats,
    ProbeSummary,
    ReportedCertificate,
    RunMetrics,
)
from swarm_runtime.protocol.sim_episode import SimEpisode
from swarm_runtime.run_config import RunConfig
from swarm_runtime.tasks.base import Task


@dataclass(frozen=True)
class WrittenRun:
    """What the run folder's two JSON files hold (the run's printed summary reads them)."""

    metrics: RunMetrics
    messages: MessageStats


def probe_gaps(actions: dict[int, Any], agents: int) -> np.ndarray:
    """(N,) the probe gap each agent sent with its action this step (NaN: no action, no probe)."""
    gaps = np.full(agents, np.nan)
    for i, msg in actions.items():
        if msg.probe_gap is not None:
            gaps[i] = msg.probe_gap
    return gaps


def probe_summary(gaps: np.ndarray, certificate: ReportedCertificate | None) -> ProbeSummary:
    """The measured contraction of a probed run beside the certificate.

    ``gaps`` (T, N): per step and agent ‖x − x′‖∞ after the step. The rate is the one estimator
    (stability/measured.py) over the median gap over agents: the unit-delayed filter's figure, which
    ``swarm certify --measure`` reports beside the instantaneous one.
    """
    from swarm_runtime.stability.measured import contraction_rate

    usable = ~np.isnan(gaps).all(axis=1)
    median = np.nanmedian(gaps[usable], axis=1) if usable.any() else np.array([])
    worst = np.nanmax(gaps[usable], axis=1) if usable.any() else np.array([])
    return ProbeSummary(
        steps=int(usable.sum()),
        gap_first_step=float(median[0]) if len(median) else None,
        gap_last_step=float(median[-1]) if len(median) else None,
        rate_per_step=contraction_rate(median) if len(median) > 1 else None,
        worst_rate_per_step=contraction_rate(worst) if len(worst) > 1 else None,
        diss=certificate.diss_values if certificate else None,
        diss_tight=certificate.diss_tight_values if certificate else None,
        certified_diss=certificate.diss if certificate else None,
    )


def age_summary(
    ages: np.ndarray, adjacency: np.ndarray, action_missing: np.ndarray, alive: np.ndarray
) -> dict[str, Any]:
    """Histogram of the aggregate ages agents combined, over the links of steps they acted on."""
    acted = alive & ~action_missing  # (B, T, N): the agents whose action (with its ages) came in
    links = (adjacency > 0) & acted[..., None]
    used = ages[links]
    total = int(links.sum())
    histogram = {str(a): int((used == a).sum()) for a in range(int(used.max()) + 1)} if used.size else {}
    histogram["none"] = int((used == NO_AGGREGATE).sum())
    return {
        "aggregate_ages": histogram,
        "fraction_aggregates_used": float((used >= 0).mean()) if total else None,
        "fraction_aggregates_fresh": float((used == 0).mean()) if total else None,
        "mean_aggregate_age": float(used[used >= 0].mean()) if (used >= 0).any() else None,
    }


def age_histogram(ages: np.ndarray) -> dict[str, int]:
    """{"0": …, "1": …, …, "none": …} of ages in steps (−1: none)."""
    histogram = {str(a): int((ages == a).sum()) for a in range(int(ages.max(initial=0)) + 1)}
    histogram["none"] = int((ages == NO_AGGREGATE).sum())
    return histogram


def action_age_summary(action_age: np.ndarray, alive: np.ndarray) -> dict[str, Any]:
    """Histogram of the ages of the actions live robots applied ({"0": on time, "1": …, "none":
    zero control}), and the fraction on time and the fraction with no action at all."""
    applied = action_age[alive]
    return {
        "action_ages": age_histogram(applied),
        "fraction_actions_on_time": float((applied == 0).mean()) if applied.size else None,
        "fraction_actions_zeroed": float((applied == NO_AGGREGATE).mean()) if applied.size else None,
    }


def agents_total(episode: SimEpisode) -> dict[str, int]:
    """messages.json's ``agents_total``: every counter summed over the agents' reports."""
    totals: dict[str, int] = {}
    for report in episode.reports.values():
        for name, value in report.counters.items():
            totals[name] = totals.get(name, 0) + value
    return totals


def messages_summary(result: RunResult, episode: SimEpisode, sim_counters: dict[str, int]) -> MessageStats:
    """``messages.json``: the sim's and agents' counters, ages and latencies of links and actions."""
    rollout = result.rollout
    totals = agents_total(episode)
    latencies = [ms for report in episode.reports.values() for ms in report.latency_ms]
    expected = sim_counters.get("aggregates_expected", 0)
    return MessageStats(
        sim=sim_counters,
        agents_total=totals,
        agents_reported=len(episode.reports),
        aggregate_delivery_ratio=sim_counters.get("aggregates_heard", 0) / expected if expected else None,
        **age_summary(result.aggregate_age, rollout.adjacency, result.action_missing, result.alive),
        **action_age_summary(result.action_age, result.alive),
        observation_ages=age_histogram(result.observation_age[result.alive]),
        latency_ms=(
            LatencySummary(
                median=float(np.median(latencies)),
                p95=float(np.percentile(latencies, 95)),
                max=float(np.max(latencies)),
                samples=len(latencies),
            )
            if latencies
            else None
        ),
        per_agent={str(k): v.counters for k, v in sorted(episode.reports.items())},
        certificates_reported={
            str(k): AgentCertificate(diss_values=v.diss_values, weights_sha256=v.weights_sha256)
            for k, v in sorted(episode.reports.items())
        },
    )


def run_metrics(
    config: RunConfig, task: Task[Any, Any], result: RunResult, code: int, episode: SimEpisode
) -> RunMetrics:
    """``metrics.json``: the run, the task's metrics of its trajectory, the agents lost, rejoined
    and silent, the certificate they reported, the timing (and the probe's summary, with one)."""
    reported = episode.reported_certificate()
    certificate = ReportedCertificate(**reported) if reported is not None else None
    return RunMetrics(
        task=task.name,
        agents=config.agents,
        mode=config.mode.value,
        status="interrupted" if result.interrupted else "finished",
        exit_code=code,
        last_step=result.timing.steps - 1,
        task_metrics=dict(task.metrics(result.rollout)[0]),
        **episode.agents_summary(),
        certificate_reported=certificate,
        timing=result.timing,
        probe=probe_summary(result.probe_gap[0], certificate) if result.probe_gap is not None else None,
    )


def write_run_folder(
    out: Path,
    config: RunConfig,
    task: Task[Any, Any],
    result: RunResult,
    code: int,
    episode: SimEpisode,
    sim_counters: dict[str, int],
) -> WrittenRun:
    """The run folder's files (module docstring); ``sim_counters``: messages.json's ``sim``."""
    out.mkdir(parents=True, exist_ok=True)
    rollout = result.rollout
    write_atomically(out / "config.yaml", dump_yaml_config(config))
    with atomic_path(out / "trajectory.npz") as tmp, open(tmp, "wb") as handle:
        np.savez_compressed(handle, **result.trajectory_arrays())
    metrics = run_metrics(config, task, result, code, episode)
    write_atomically(out / "metrics.json", metrics.to_json())
    messages = messages_summary(result, episode, sim_counters)
    write_atomically(out / "messages.json", messages.to_json())
    if not config.plot:
        return WrittenRun(metrics, messages)
    from swarm_runtime.plots import plot_trajectories

    label = f"{config.agents} agent processes, {config.mode.value}"
    title = _picture_title(config, task, metrics)
    with atomic_path(out / "trajectory.png", keep_suffix=True) as tmp_png:
        plot_trajectories({label: rollout}, tmp_png, title=title, scene=task.scene)
    if result.probe_gap is not None:
        from swarm_runtime.plots import plot_probe

        with atomic_path(out / "probe.png", keep_suffix=True) as tmp_probe:
            assert metrics.probe is not None
            plot_probe(result.probe_gap[0], metrics.probe, tmp_probe, task.time_step)
    return WrittenRun(metrics, messages)


def write_sim_record(
    log: Any,
    config: RunConfig,
    task: Task[Any, Any],
    result: RunResult,
    episode: int,
    started_at: float,
    code: int,
    metrics: RunMetrics,
) -> None:
    """The sim's part of the recording (an open ``McapLog``, closed here): the world per step
    from ``started_at`` (wall clock, s), the run, the certificate the agents reported, the model."""
    from swarm_runtime.comm.blobs import sha256
    from swarm_runtime.outputs.recording import weights_attachment, write_world

    try:
        blob = Path(config.model).read_bytes()
        log.attach(weights_attachment(sha256(blob)), "application/x-safetensors", blob)
        rollout = result.rollout
        states = type(rollout.states)
        steps = result.timing.steps
        arrays = rollout.states.arrays()
        write_world(
            log,
            episode,
            task.time_step,
            [states(**{k: v[:, t] for k, v in arrays.items()}) for t in range(steps)],
            [rollout.adjacency[:, t] for t in range(steps)],
            [rollout.actions[:, t] for t in range(steps)],
            [result.alive[:, t] for t in range(steps)],
            [result.action_missing[:, t] for t in range(steps)],
            [result.aggregate_age[:, t] for t in range(steps)],
            [result.action_age[:, t] for t in range(steps)],
            started_at,
        )
        log.metadata(
            "run",
            {
                "config": dump_yaml_config(config),
                "exit_code": str(code),
                "status": metrics.status,
                "task": task.name,
            },
        )
        reported = metrics.certificate_reported
        log.metadata("certificate", {"reported": json.dumps(reported.model_dump() if reported else None)})
    finally:
        log.close()


def _picture_title(config: RunConfig, task: Task[Any, Any], metrics: RunMetrics) -> str:
    imp = config.impairment
    try:
        from swarm_runtime.model.weights import load_weights
        from swarm_runtime.stability.certificate import certify

        cert = certify(load_weights(config.model))
        model = f"{Path(config.model).stem} ({cert.verdict()})"
    except Exception:  # the picture must not fail the run
        model = Path(config.model).stem
    status = "" if metrics.status == "finished" else f" — interrupted at step {metrics.last_step}"
    return (
        f"{task.name}: N = {config.agents}, {config.mode.value}, "
        f"latency {imp.latency_ms:g} ± {imp.jitter_ms:g} ms, drop {imp.drop:g}{status}\n{model}"
    )
