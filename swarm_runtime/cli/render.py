"""How results are printed: the certificate table, measured dynamics, a run's summary, an
evaluation's results."""

from __future__ import annotations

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
            *_delayed_line(measured.get("contraction_delayed")),
            f"  memory: open-loop MSE {memory['mse']:.4f}; with the state zeroed every step "
            f"{memory['mse_state_reset_every_step']:.4f} (× {memory['reset_error_ratio']:.2f})",
        ]
    )


def _delayed_line(delayed: object) -> list[str]:
    """The unit-delayed form's rate: what the agents run and ``swarm run --probe`` measures."""
    if not isinstance(delayed, dict):
        return []
    return [
        f"  unit-delayed form (the agents'; swarm run --probe): rate per step "
        f"{delayed['rate_per_step']:.3f} (median), {delayed['worst_rate_per_step']:.3f} (worst)"
    ]


def print_run(result: object, json_output: bool) -> None:
    """A ``swarm run``'s summary (outputs/summary.py), or its JSON."""
    from swarm_runtime.outputs.summary import print_run_summary
    from swarm_runtime.supervise.launcher import LocalRun

    assert isinstance(result, LocalRun)
    print_run_summary(result.exit_code, result.out, result.metrics, result.messages, json_output)


def evaluation_lines(document: dict[str, Any], controllers: list[str], metric: str, files: int) -> list[str]:
    """``swarm eval``'s summary of its study ``document`` (summary.json): per controller and
    condition the median of the headline ``metric`` and the failure rate with its interval, then
    the paper's claims it judged; ``files`` model files were evaluated beside the expert."""
    conditions = document["conditions"]
    lines = [
        f"evaluated {len(controllers)} controllers ({files} model files and the expert) × "
        f"{len(conditions)} conditions × {document['trajectories']} trajectories"
    ]
    for name in controllers:
        for entry in document["results"][name].values():
            f = entry["failure"]
            lines.append(
                f"  {name:>16} | {entry['sweep'] + ': ' + entry['label']:<40} | {metric} median "
                f"{entry[metric]['median']:.3f} | failures {f['rate']:.0%} "
                f"[{f['ci95'][0]:.0%}, {f['ci95'][1]:.0%}]"
            )
    # Claims whose conditions were not run (a custom --agents/--range set) stay in the report's
    # table only: printed, they were lines of "not evaluated" that said nothing.
    judged = [c for c in document["claims"] if c["verdict"] != "not evaluated"]
    lines += [f"  claim: {claim['claim']} → {claim['verdict']}" for claim in judged]
    if len(judged) < len(document["claims"]):
        lines.append(
            f"  ({len(document['claims']) - len(judged)} paper claims not evaluated here: see the report)"
        )
    return lines
