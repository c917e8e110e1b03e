"""How results are printed: the certificate table, measured dynamics, a run's summary."""

from __future__ import annotations

import json
from typing import Any


def format_certificate_table(cert_summary: dict[str, object], support: str, s_bound_note: str) -> str:
    rows = [f"support: {support}  ({s_bound_note})", ""]
    header = (
        f"{'layer':>5}  {'bound':>8}  {'σ_q̂':>8}  {'σ_q̃':>8}  {'‖S̄_K‖∞':>9}  {'𝒜 (ISS)':>10}  "
        f"{'𝒜_δ (δISS)':>11}"
    )
    rows += [header, "-" * len(header)]
    layers, tight = cert_summary["layers"], cert_summary.get("tight_layers") or []
    assert isinstance(layers, list) and isinstance(tight, list)
    for layer, per_tap in zip(layers, tight or [None] * len(layers), strict=True):
        rows.append(
            f"{layer['layer']:>5}  {'standard':>8}  {layer['sigma_q_hat']:>8.4f}  "
            f"{layer['sigma_q_tilde']:>8.4f}  {layer['S_norm']:>9.3f}  "
            f"{layer['iss']:>10.4f}  {layer['diss']:>11.4f}"
        )
        if per_tap is not None:
            rows.append(
                f"{'':>5}  {'tight':>8}  {per_tap['sigma_q_hat']:>8.4f}  "
                f"{per_tap['sigma_q_tilde']:>8.4f}  {'':>9}  "
                f"{per_tap['iss']:>10.4f}  {per_tap['diss']:>11.4f}"
            )
        printed = cert_summary.get("paper_printed")
        if isinstance(printed, list):
            paper = printed[layer["layer"]]
            rows.append(
                f"{'':>5}  {'printed':>8}  {paper['sigma_q_hat']:>8.4f}  "
                f"{paper['sigma_q_tilde']:>8.4f}  {layer['S_norm']:>9.3f}  "
                f"{paper['iss']:>10.4f}  {paper['diss']:>11.4f}"
            )
    bound = cert_summary.get("diss_bound")
    by = f" (by the {bound} bound)" if bound else ""
    rows.append("")
    rows.append(f"ISS  (Theorems 1, 3: every 𝒜 < 1):   {'yes' if cert_summary['iss'] else 'no'}")
    rows.append(f"δISS (Theorems 2, 4: every 𝒜_δ < 1): {'yes' if cert_summary['diss'] else 'no'}{by}")
    rows.append(
        "standard: the paper's bound made true; tight: each tap k charged its own ‖S‖∞^k ‖H_k‖, each "
        "output feature apart (docs/stability.md)"
    )
    if "paper_printed" in cert_summary:
        rows.append(
            "printed: Theorems 1-2 exactly as the paper prints them, for comparison only: not a bound "
            "(docs/stability.md, 'The printed Theorem 2'); the verdicts above never use it"
        )
    return "\n".join(rows)


def format_measured(measured: dict[str, object]) -> str:
    contraction, memory = measured["contraction"], measured["memory"]
    assert isinstance(contraction, dict) and isinstance(memory, dict)
    gaps = ", ".join(f"t={t}: {v:.2e}" for t, v in contraction["gap_at_step"].items())
    return "\n".join(
        [
            "",
            f"measured on {measured['trajectories']} expert trajectories "
            "(docs/stability.md, 'Measured: contraction and memory'):",
            f"  contraction: gap ‖x − x′‖∞ from {contraction['initial_gap']:.2f} at t=0 → {gaps}",
            f"               rate per step {contraction['rate_per_step']:.3f} (median), "
            f"{contraction['worst_rate_per_step']:.3f} (worst) beside 𝒜_δ = "
            + ", ".join(f"{d:.3f}" for d in measured["diss"])  # type: ignore[attr-defined]
            + " (standard), "
            + ", ".join(f"{d:.3f}" for d in measured.get("diss_tight") or [])  # type: ignore[attr-defined]
            + " (tight)",
            f"  memory: open-loop MSE {memory['mse']:.4f}; with the state zeroed every step "
            f"{memory['mse_state_reset_every_step']:.4f} (× {memory['reset_error_ratio']:.2f})",
        ]
    )


def drop_reasons(totals: dict[str, int]) -> str:
    from swarm_runtime.comm.impairment import REASONS

    parts = [
        f"{r} {totals[f'aggregates_dropped_{r}']}" for r in REASONS if totals.get(f"aggregates_dropped_{r}")
    ]
    return f" ({', '.join(parts)})" if parts else ""


def print_run(result: object, json_output: bool) -> None:
    from swarm_runtime.supervise.launcher import LocalRun

    assert isinstance(result, LocalRun)
    summary = {
        "exit_code": result.exit_code,
        "run_folder": str(result.out),
        "metrics": result.metrics,
        "messages": result.messages,
    }
    if json_output:
        print(json.dumps(summary))
        return
    from swarm_runtime import exit_codes

    m, msg = result.metrics, result.messages
    if result.exit_code != exit_codes.OK:
        print(
            f"run FAILED: {exit_codes.describe(result.exit_code)} (exit code {result.exit_code}); "
            f"logs in {result.out / 'logs'}"
        )
    if m is None:
        return
    if m.get("status") == "interrupted":
        print(
            f"  interrupted: {m['timing']['steps']} of {m['timing']['planned_steps']} steps "
            "simulated and written"
        )
    timing = m["timing"]
    print(
        f"{m['task']}: {m['agents']} agent processes, {m['mode']}, {timing['steps']} steps "
        f"in {timing['seconds']:.1f} s ({timing['steps_per_second']:.1f} steps/s)"
    )
    from swarm_runtime.tasks import task_class

    print(f"  {task_class(m['task']).summary_line(m)}")
    if m.get("probe"):
        probe = m["probe"]
        diss = ", ".join(f"{d:.3g}" for d in probe["diss"] or [])
        tight = probe.get("diss_tight") or []
        if tight:
            diss += " (tight bound: " + ", ".join(f"{d:.3g}" for d in tight) + ")"
        verdict = "certified δISS" if probe["certified_diss"] else "not certified δISS"
        rate = probe["rate_per_step"]
        print(
            f"  δISS probe: measured contraction {rate:.3g} per step (worst agent "
            f"{probe['worst_rate_per_step']:.3g}), 𝒜_δ per layer {diss} ({verdict}); "
            f"gap {probe['gap_first_step']:.3g} → {probe['gap_last_step']:.3g}"
            if rate is not None
            else "  δISS probe: too few steps to measure"
        )
    if m["agents_lost"]:
        print(f"  agents lost (agent: step): {m['agents_lost']}")
    if m.get("agents_rejoined"):
        print(f"  agents rejoined (agent: step): {m['agents_rejoined']}")
    if msg is not None:
        ratio = msg["aggregate_delivery_ratio"]
        totals = msg["agents_total"]
        if ratio is None:
            print("  no aggregates expected")
        print(
            f"  dropped (emulated) {totals.get('aggregates_dropped_emulated', 0)}{drop_reasons(totals)}, "
            f"missed {totals.get('aggregates_missed', 0)}, late {totals.get('aggregates_late', 0)}, "
            f"invalid {totals.get('invalid', 0) + msg['sim'].get('invalid', 0)}, "
            f"actions missed {msg['sim'].get('actions_missed', 0)}"
        )
        _print_robot_links(m, msg)
        if msg.get("fraction_aggregates_used") is not None:
            ages = ", ".join(f"{k}: {v}" for k, v in msg["aggregate_ages"].items())
            print(
                f"  aggregates combined {msg['fraction_aggregates_used']:.1%} "
                f"(on time {msg['fraction_aggregates_fresh']:.1%}); ages in steps {{{ages}}}"
            )
        if msg["latency_ms"]:
            lat = msg["latency_ms"]
            print(f"  aggregate latency median {lat['median']:.2f} ms, p95 {lat['p95']:.2f} ms")
    print(f"  run folder: {result.out} (trajectory plot: {result.out / 'trajectory.png'})")


def _print_robot_links(m: dict[str, Any], msg: dict[str, Any]) -> None:
    """The sensing line (when a reading was stale) and the actions line (realtime, or delayed)."""
    readings = msg.get("observation_ages") or {}
    if any(k not in ("0", "none") and v for k, v in readings.items()):
        ages = ", ".join(f"{k}: {v}" for k, v in readings.items() if k != "none")
        print(f"  sensing: readings used, by age in steps {{{ages}}}")
    delayed = any(k not in ("0", "none") and v for k, v in (msg.get("action_ages") or {}).items())
    if (m["mode"] == "realtime" or delayed) and msg.get("action_ages"):
        late = sum(v for k, v in msg["action_ages"].items() if k not in ("0", "none"))
        total = sum(msg["action_ages"].values())
        ages = ", ".join(f"{k}: {v}" for k, v in msg["action_ages"].items())
        print(
            f"  actions applied on time {msg['fraction_actions_on_time']:.1%}, "
            f"older (late, delayed or held) {late / total:.1%}, "
            f"zero control {msg['fraction_actions_zeroed']:.1%}; "
            f"ages in steps {{{ages}}}"
        )
