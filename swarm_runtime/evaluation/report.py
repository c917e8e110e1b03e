"""The evaluation report: our figures beside the paper's claims, each judged plainly.

A claim compares a stable controller (a model whose name contains "sggnn") with
a plain one (a name containing "ggnn" but not "sggnn") and the expert. A claim
whose conditions were not part of the sweep is reported as "not evaluated".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm_runtime.evaluation.sweep import EXPERT


@dataclass(frozen=True)
class ClaimCheck:
    """One of the paper's statements and what our sweep says about it."""

    claim: str
    ours: str
    verdict: str  # "holds", "does not hold", "partly holds" or "not evaluated"


def _roles(controllers: Sequence[str]) -> tuple[str | None, str | None]:
    stable = next((c for c in controllers if "sggnn" in c.lower()), None)
    plain = next((c for c in controllers if "ggnn" in c.lower() and "sggnn" not in c.lower()), None)
    return stable, plain


def _find(
    summary: dict[str, Any], controller: str, agents: int, radius: float, delayed: bool
) -> dict[str, Any] | None:
    label = f"N={agents}, R={radius:g} m" + (", delayed" if delayed else "")
    return summary.get(controller, {}).get(label)


def flocking_claims(summary: dict[str, Any], controllers: Sequence[str]) -> list[ClaimCheck]:
    """Checks of the paper's flocking statements (Sect. VI-A) against ``summary``."""
    stable, plain = _roles(controllers)
    if stable is None or plain is None:
        return [
            ClaimCheck("all claims", "needs one model named *sggnn* and one named *ggnn*", "not evaluated")
        ]
    checks = []

    s, p = _find(summary, stable, 25, 2.0, False), _find(summary, plain, 25, 2.0, False)
    claim = "At R = 2 m (N = 25) GGNN fails in 12 % of trajectories, sGGNN never."
    if s and p:
        ours = f"GGNN {p['failure_rate']:.0%}, sGGNN {s['failure_rate']:.0%} failures"
        verdict = (
            "holds"
            if p["failure_rate"] > s["failure_rate"] and s["failure_rate"] == 0
            else ("partly holds" if p["failure_rate"] > s["failure_rate"] else "does not hold")
        )
        checks.append(ClaimCheck(claim, ours, verdict))
        claim2 = "At R = 2 m GGNN's flocking error (0.40) is about 3× sGGNN's (0.13)."
        ratio = p["flocking_error"]["median"] / max(s["flocking_error"]["median"], 1e-12)
        ours2 = (
            f"median GGNN {p['flocking_error']['median']:.3f}, sGGNN {s['flocking_error']['median']:.3f} "
            f"m²/s² (ratio {ratio:.2f})"
        )
        checks.append(
            ClaimCheck(
                claim2, ours2, "holds" if ratio > 1.5 else ("partly holds" if ratio > 1 else "does not hold")
            )
        )
    else:
        checks.append(ClaimCheck(claim, "condition not in the sweep", "not evaluated"))

    rows = []
    for n in (25, 50):
        s, p = _find(summary, stable, n, 4.0, True), _find(summary, plain, n, 4.0, True)
        if s and p:
            rows.append((n, p["failure_rate"], s["failure_rate"]))
    claim = "With delayed communication at large N, GGNN fails in 20–35 % of trajectories, sGGNN in none."
    if rows:
        ours = "; ".join(f"N={n}: GGNN {pf:.0%}, sGGNN {sf:.0%}" for n, pf, sf in rows)
        if all(sf == 0 and pf >= 0.2 for _, pf, sf in rows):
            verdict = "holds"
        elif all(pf > sf for _, pf, sf in rows):
            verdict = "partly holds"
        else:
            verdict = "does not hold"
        checks.append(ClaimCheck(claim, ours, verdict))
    else:
        checks.append(ClaimCheck(claim, "conditions not in the sweep", "not evaluated"))

    closer, total = 0, 0
    details = []
    for label, entry in summary.get(stable, {}).items():
        expert = summary.get(EXPERT, {}).get(label)
        other = summary.get(plain, {}).get(label)
        if expert is None or other is None:
            continue
        e = expert["flocking_error"]["median"]
        ds = abs(entry["flocking_error"]["median"] - e)
        dp = abs(other["flocking_error"]["median"] - e)
        total += 1
        closer += int(ds < dp)
        details.append(label)
    claim = "sGGNN's flocking error is closer to the expert's than GGNN's."
    if total:
        frac = closer / total
        checks.append(
            ClaimCheck(
                claim,
                f"closer (median) in {closer} of {total} conditions",
                "holds" if frac >= 0.75 else ("partly holds" if frac >= 0.5 else "does not hold"),
            )
        )
    else:
        checks.append(ClaimCheck(claim, "no condition with expert, GGNN and sGGNN", "not evaluated"))

    worst = max((e["failure_rate"] for e in summary.get(stable, {}).values()), default=None)
    claim = "The stable controller never fails."
    if worst is None:
        checks.append(ClaimCheck(claim, "no sGGNN results", "not evaluated"))
    else:
        checks.append(
            ClaimCheck(
                claim,
                f"worst sGGNN failure rate over all conditions: {worst:.0%}",
                "holds" if worst == 0 else ("partly holds" if worst <= 0.05 else "does not hold"),
            )
        )

    gaps = []
    for radius in (8.0, 10.0):
        s, p = _find(summary, stable, 25, radius, False), _find(summary, plain, 25, radius, False)
        if s and p:
            a, b = s["flocking_error"]["median"], p["flocking_error"]["median"]
            gaps.append((radius, abs(a - b) / max(a, b, 1e-12)))
    claim = "At ranges above the training range (R = 8, 10 m) the GGNN/sGGNN difference disappears (Fig. 4)."
    if gaps:
        ours = "; ".join(f"R={r:g} m: medians differ by {g:.0%}" for r, g in gaps)
        verdict = (
            "holds"
            if all(g < 0.2 for _, g in gaps)
            else ("partly holds" if any(g < 0.2 for _, g in gaps) else "does not hold")
        )
        checks.append(ClaimCheck(claim, ours, verdict))
    else:
        checks.append(ClaimCheck(claim, "R = 8, 10 m at N = 25 not in the sweep", "not evaluated"))

    ratios = []
    for n in (4, 10, 25, 50):
        s, p = _find(summary, stable, n, 4.0, False), _find(summary, plain, n, 4.0, False)
        if s and p:
            ratios.append(p["leader_error"]["median"] / max(s["leader_error"]["median"], 1e-12))
    claim = "Leader errors are similar; GGNN's is 7–12 % smaller on average over the N sweep."
    if ratios:
        mean_ratio = sum(ratios) / len(ratios)
        ours = f"GGNN/sGGNN median leader error ratio, mean over N: {mean_ratio:.2f}"
        verdict = (
            "holds"
            if 0.85 <= mean_ratio <= 0.95
            else ("partly holds" if 0.75 <= mean_ratio <= 1.1 else "does not hold")
        )
        checks.append(ClaimCheck(claim, ours, verdict))
    else:
        checks.append(ClaimCheck(claim, "N sweep not in the sweep", "not evaluated"))
    return checks


def write_report(
    path: Path,
    title: str,
    summary: dict[str, Any],
    controllers: Sequence[str],
    certificates: dict[str, Any],
    figures: dict[str, Path],
    command: str,
    metrics: Sequence[str],
) -> None:
    """A short markdown report: command, certificates, result table, claims, figures."""
    lines = [f"# {title}", "", f"Command: `{command}`", ""]
    if certificates:
        lines += ["## Certificates", "", "| model | 𝒜_δ per layer | δISS |", "|---|---|---|"]
        for name, cert in certificates.items():
            diss = ", ".join(f"{layer['diss']:.3f}" for layer in cert["layers"])
            lines.append(f"| {name} | {diss} | {'yes' if cert['diss'] else 'no'} |")
        lines.append("")
    lines += ["## Results (median [q1, q3]; failure rate)", ""]
    header = "| condition | controller | " + " | ".join(metrics) + " | failures | of which |"
    lines += [header, "|" + "---|" * (len(metrics) + 4)]
    conditions = list(dict.fromkeys(label for c in controllers for label in summary.get(c, {})))
    for label in conditions:
        for ctrl in controllers:
            entry = summary.get(ctrl, {}).get(label)
            if entry is None:
                continue
            cells = [
                f"{entry[m]['median']:.3f} [{entry[m]['q1']:.3f}, {entry[m]['q3']:.3f}]" for m in metrics
            ]
            kinds = ", ".join(
                f"{k.replace('_', ' ')} {v:.0%}" for k, v in entry.get("failure_kinds", {}).items() if v
            )
            lines.append(
                f"| {label} | {ctrl} | "
                + " | ".join(cells)
                + f" | {entry['failure_rate']:.0%} | {kinds or '–'} |"
            )
    lines += ["", "## The paper's claims", "", "| claim | ours | verdict |", "|---|---|---|"]
    for check in flocking_claims(summary, controllers):
        lines.append(f"| {check.claim} | {check.ours} | **{check.verdict}** |")
    lines += ["", "## Figures", ""]
    for name, fig in figures.items():
        if fig.suffix == ".png":
            lines.append(f"![{name}]({fig.name})")
    path.write_text("\n".join(lines) + "\n")
