"""Statistics of an evaluation sweep and the paper's claims judged by them.

- **Summaries** per controller and condition: median and IQR of the task's headline metrics,
  pooled over seeds and per seed; the failure rate with a 95 % Wilson interval (pooled over
  seeds × trajectories) and per seed; the rate of each failure kind.
- **Paired comparisons** over the same initial states: per trajectory a controller's value is
  the mean over its seeds; errors are compared with the Wilcoxon signed-rank test, failures
  (fractions over seeds) with a paired bootstrap (and exact McNemar when both have one seed).
- **Roles** come from the certificates: *stable* = every seed certified δISS, *unstable* = no
  seed certified. File names play no part.
- **Claims** (:class:`~swarm_runtime.tasks.base.PaperClaim`, declared by the task): each gets
  "reproduced", "not reproduced" (the opposite is significant, or a "never" is broken),
  "not significant", "partly reproduced" (some conditions significant, the rest not),
  "inconclusive (too few pairs)" (a metric that applies to too few paired runs for any test to
  reach significance, e.g. a travel time when nearly every run failed), or "not evaluated",
  with the numbers behind it. A "no difference" rests only on conditions with enough pairs.
  p-values are not corrected for the number of tests (a report checks a few dozen; about one
  in twenty is below 0.05 by chance).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from swarm_runtime.evaluation.evaluate import EXPERT, EvaluationResult
from swarm_runtime.evaluation.stats import (
    ALPHA,
    mean_over_seeds,
    oriented_pairs,
    paired_bootstrap,
    paired_errors,
    paired_failure_fractions,
    rate_summary,
    significance,
    smallest_wilcoxon_p,
    trend,
)
from swarm_runtime.files import write_atomically
from swarm_runtime.tasks.base import Condition, PaperClaim, Scene


# ---------------------------------------------------------------------- per-trajectory values
def _rows(result: EvaluationResult, controller: str, key: str) -> list[dict[str, Any]]:
    return [r for r in result.records if r["controller"] == controller and r["condition_key"] == key]


def trajectory_values(result: EvaluationResult, controller: str, key: str, metric: str) -> np.ndarray:
    """Per trajectory, the mean over the controller's seeds of ``metric`` ("failure": the fraction)."""
    return mean_over_seeds(_rows(result, controller, key), metric)


def _quartiles(values: Sequence[float]) -> dict[str, float]:
    """Median and IQR of the values where the metric applies (finite), and how many those are."""
    finite = np.asarray(values, dtype=float)
    finite = finite[np.isfinite(finite)]
    if not finite.size:
        return {"median": float("nan"), "q1": float("nan"), "q3": float("nan"), "n": 0}
    q1, med, q3 = np.percentile(finite, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "n": int(finite.size)}


def summarize(result: EvaluationResult, metrics: Sequence[str]) -> dict[str, dict[str, Any]]:
    """controller → condition key → pooled and per-seed statistics."""
    out: dict[str, dict[str, Any]] = {}
    for ctrl in result.controllers:
        per_condition: dict[str, Any] = {}
        for cond in result.conditions:
            rows = _rows(result, ctrl, cond.key)
            if not rows:
                continue
            seeds = sorted({r["seed"] for r in rows})
            entry: dict[str, Any] = {"label": cond.label, "sweep": cond.sweep, "seeds": len(seeds)}
            for m in metrics:
                entry[m] = {
                    **_quartiles([r[m] for r in rows]),
                    "per_seed": [_quartiles([r[m] for r in rows if r["seed"] == s]) for s in seeds],
                }
            entry["failure"] = rate_summary([bool(r["failure"]) for r in rows])
            entry["failure"]["per_seed"] = [
                rate_summary([bool(r["failure"]) for r in rows if r["seed"] == s])["rate"] for s in seeds
            ]
            kinds = _failure_kinds(rows)
            entry["failure_kinds"] = {k: float(np.mean([bool(r[k]) for r in rows])) for k in kinds}
            entry["trajectories"] = len({r["trajectory"] for r in rows})
            per_condition[cond.key] = entry
        out[ctrl] = per_condition
    return out


# ---------------------------------------------------------------------- roles and comparisons
def roles(result: EvaluationResult) -> dict[str, str]:
    """controller → "stable" (every seed certified δISS), "unstable" (none), "mixed" or "expert"."""
    out = {}
    for ctrl in result.controllers:
        certs = result.certificates.get(ctrl)
        if not certs:
            out[ctrl] = "expert"
            continue
        certified = [bool(c["diss"]) for c in certs]
        out[ctrl] = "stable" if all(certified) else ("unstable" if not any(certified) else "mixed")
    return out


def comparison_pair(result: EvaluationResult) -> tuple[str, str] | None:
    """(unstable, stable): the first model of each role, compared everywhere as B − A."""
    r = roles(result)
    unstable = next((c for c in result.controllers if r[c] == "unstable"), None)
    stable = next((c for c in result.controllers if r[c] == "stable"), None)
    return None if unstable is None or stable is None else (unstable, stable)


def compare(result: EvaluationResult, a: str, b: str, key: str, metrics: Sequence[str]) -> dict[str, Any]:
    """B − A at one condition: every metric by Wilcoxon, failures by paired bootstrap (and McNemar)."""
    out: dict[str, Any] = {"a": a, "b": b}
    for m in metrics:
        out[m] = paired_errors(trajectory_values(result, a, key, m), trajectory_values(result, b, key, m))
    fa, fb = trajectory_values(result, a, key, "failure"), trajectory_values(result, b, key, "failure")
    single = {
        r["seed"] for r in result.records if r["controller"] in (a, b) and r["condition_key"] == key
    } == {0}
    out["failure"] = paired_failure_fractions(fa, fb, one_seed_each=single)
    # Each kind of failure on its own: two controllers that fail equally often may fail differently.
    out["failure_kinds"] = {
        kind: paired_bootstrap(
            trajectory_values(result, a, key, kind), trajectory_values(result, b, key, kind)
        )
        for kind in _failure_kinds(_rows(result, a, key) or _rows(result, b, key))
    }
    return out


def _failure_kinds(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The per-trajectory flags that name a kind of failure (every boolean but the verdict)."""
    if not rows:
        return []
    return [k for k, v in rows[0].items() if isinstance(v, bool) and k not in ("failure", "delayed")]


def model_pairs(result: EvaluationResult) -> list[tuple[str, str]]:
    """Every pair of models as (A, B) for B − A: the stable one as B when only one of the two is
    stable, else the later listed; a third arm is compared with each of the others."""
    r = roles(result)
    return oriented_pairs([c for c in result.controllers if c != EXPERT], lambda c: r[c] == "stable")


def all_comparisons(result: EvaluationResult, metrics: Sequence[str]) -> dict[str, dict[str, Any]]:
    """condition key → {"stable vs unstable": …, "<B> vs <A>" for every other pair of models,
    "<model> vs expert": …}."""
    pair = comparison_pair(result)
    models = [c for c in result.controllers if c != EXPERT]
    others = [p for p in model_pairs(result) if pair is None or set(p) != set(pair)]
    out: dict[str, dict[str, Any]] = {}
    for cond in result.conditions:
        entry: dict[str, Any] = {}
        if pair is not None and _rows(result, pair[0], cond.key) and _rows(result, pair[1], cond.key):
            entry["stable vs unstable"] = compare(result, pair[0], pair[1], cond.key, metrics)
        for a, b in others:
            if _rows(result, a, cond.key) and _rows(result, b, cond.key):
                entry[f"{b} vs {a}"] = compare(result, a, b, cond.key, metrics)
        if _rows(result, EXPERT, cond.key):
            for m in models:
                entry[f"{m} vs expert"] = compare(result, EXPERT, m, cond.key, metrics)
        out[cond.key] = entry
    return out


# ---------------------------------------------------------------------- claims
@dataclass(frozen=True)
class ClaimVerdict:
    """A claim, what the paper reports, what we measured, and the verdict."""

    claim: PaperClaim
    ours: str
    verdict: str


def _directional(p: float | None, difference: float | None, wanted_negative: bool) -> str:
    """ "yes"/"opposite"/"ns" for a B − A difference expected below (or above) zero."""
    if not _tested(p) or difference is None or not np.isfinite(difference) or p >= ALPHA:
        return "ns"
    return "yes" if (difference < 0) == wanted_negative else "opposite"


def _tested(p: float | None) -> TypeGuard[float]:
    """A p-value a verdict may rest on: None (no test possible) and NaN are not."""
    return p is not None and bool(np.isfinite(p))


def _combine(outcomes: list[str]) -> str:
    if not outcomes:
        return "not evaluated"
    if "opposite" in outcomes:
        return "not reproduced"
    if all(o == "yes" for o in outcomes):
        return "reproduced"
    if "yes" in outcomes:
        return "partly reproduced"
    return "not significant"


def check_claim(claim: PaperClaim, result: EvaluationResult, pair: tuple[str, str] | None) -> ClaimVerdict:
    """Judge one claim (see the module docstring) on the conditions it names."""
    keys = [k for k in claim.conditions if any(c.key == k for c in result.conditions)]
    if pair is None:
        return ClaimVerdict(claim, "needs one certified (δISS) and one uncertified model", "not evaluated")
    if not keys:
        return ClaimVerdict(claim, "its conditions were not evaluated", "not evaluated")
    unstable, stable = pair
    labels = {c.key: c.label for c in result.conditions}
    parts, outcomes = [], []
    if claim.kind in ("lower", "no_difference"):
        for key in keys:
            a = trajectory_values(result, unstable, key, claim.metric)
            b = trajectory_values(result, stable, key, claim.metric)
            if claim.metric == "failure":
                test = paired_bootstrap(a, b)
                diff, p = test["mean_difference"], test["p"]
                shown = f"{labels[key]}: unstable {a.mean():.0%}, stable {b.mean():.0%}"
            else:
                test = paired_errors(a, b)
                diff, p = test["median_difference"], test["p"]
                if test["n"] == 0:  # the metric applies to no pair (e.g. no run of either succeeded)
                    parts.append(f"{labels[key]}: no pair where the metric applies")
                    continue
                shown = (
                    f"{labels[key]}: median unstable {np.nanmedian(a):.3g}, stable {np.nanmedian(b):.3g}, "
                    f"{test['n']} pairs"
                )
                if claim.kind == "no_difference" and smallest_wilcoxon_p(test["n"]) >= ALPHA:
                    # Absence of a difference is evidence only where a difference could have shown.
                    parts.append(f"{shown} (too few to show a difference)")
                    continue
            if claim.kind == "lower":
                outcomes.append(_directional(p, diff, wanted_negative=claim.lower == "stable"))
            else:
                outcomes.append("opposite" if _tested(p) and p < ALPHA else "yes")
            parts.append(f"{shown} ({significance(p)})")
        verdict = _combine(outcomes)
        if claim.kind == "no_difference" and verdict == "reproduced":
            verdict = "reproduced (no significant difference)"
        if not outcomes and parts:
            verdict = "inconclusive (too few pairs)"
    elif claim.kind == "closer_to_expert":
        for key in keys:
            expert = trajectory_values(result, EXPERT, key, claim.metric)
            if not expert.size:
                continue
            du = np.abs(trajectory_values(result, unstable, key, claim.metric) - expert)
            ds = np.abs(trajectory_values(result, stable, key, claim.metric) - expert)
            test = paired_errors(du, ds)
            outcomes.append(_directional(test["p"], test["median_difference"], wanted_negative=True))
            parts.append(
                f"{labels[key]}: median |Δ expert| unstable {np.nanmedian(du):.3g}, "
                f"stable {np.nanmedian(ds):.3g} ({significance(test['p'])})"
            )
        verdict = _combine(outcomes) if outcomes else "not evaluated"
    elif claim.kind == "never_fails":
        failures = trials = 0
        for key in keys:
            rows = _rows(result, stable, key)
            failures += sum(bool(r["failure"]) for r in rows)
            trials += len(rows)
        summary = rate_summary([True] * failures + [False] * (trials - failures))
        parts.append(
            f"stable: {failures} failures in {trials} runs ({summary['rate']:.1%}, 95 % CI "
            f"{summary['ci95'][0]:.1%}–{summary['ci95'][1]:.1%})"
        )
        verdict = "reproduced" if failures == 0 else "not reproduced"
    else:  # decreasing / increasing along claim.axis
        condition_of = {c.key: c for c in result.conditions}
        for ctrl, role in ((unstable, "unstable"), (stable, "stable")):
            positions, values = [], []
            for key in keys:
                vals = trajectory_values(result, ctrl, key, claim.metric)
                positions += [condition_of[key].setting(claim.axis)] * len(vals)
                values += list(vals)
            test = trend(positions, values)
            wanted_negative = claim.kind == "decreasing"
            outcomes.append(_directional(test["p"], test["spearman_rho"], wanted_negative=wanted_negative))
            if test["spearman_rho"] is None:
                parts.append(f"{role}: every run alike (no test possible)")
            else:
                parts.append(f"{role}: Spearman ρ = {test['spearman_rho']:+.2f} ({significance(test['p'])})")
        verdict = _combine(outcomes)
    return ClaimVerdict(claim, "; ".join(parts), verdict)


# ---------------------------------------------------------------------- outputs
def write_study(
    result: EvaluationResult,
    metrics: dict[str, str],
    claims: Sequence[PaperClaim],
    out: Path,
    title: str,
    command: str,
    dynamics: dict[str, list[dict[str, Any]]] | None = None,
    extra: dict[str, Any] | None = None,
    scene: Callable[[Any, int], Scene] | None = None,
    animate: bool = False,
) -> dict[str, Any]:
    """results.csv, summary.json, box plots per set, a trajectory picture (with the task's
    ``scene``), with ``animate`` a GIF of the same rollouts, and report.md."""
    from swarm_runtime.plots import animate_trajectories, plot_box_sweep, plot_trajectories

    out.mkdir(parents=True, exist_ok=True)
    names = list(metrics)
    summary = summarize(result, names)
    comparisons = all_comparisons(result, names)
    pair = comparison_pair(result)
    verdicts = [check_claim(c, result, pair) for c in claims]
    with (out / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(result.records[0]))
        writer.writeheader()
        writer.writerows(result.records)
    figures: dict[str, Path] = {}
    for sweep in dict.fromkeys(c.sweep for c in result.conditions):
        conditions = [(c.key, c.label) for c in result.conditions if c.sweep == sweep]
        slug = sweep.replace(",", "").replace(" ", "_")
        path = out / f"boxplot_{slug}.png"
        plot_box_sweep(
            result.records, result.controllers, conditions, names, path, title=sweep, labels=metrics
        )
        figures[f"boxplot_{slug}"] = path
    plot_trajectories(
        result.examples, out / "trajectories.png", title=result.conditions[0].label, scene=scene
    )
    figures["trajectories"] = out / "trajectories.png"
    if animate:
        animate_trajectories(
            result.examples, out / "trajectories.gif", title=result.conditions[0].label, scene=scene
        )
        figures["animation"] = out / "trajectories.gif"
    document = {
        **(extra or {}),
        "command": command,
        "conditions": [
            {
                "key": c.key,
                "label": c.label,
                "sweep": c.sweep,
                "agents": c.agents,
                "range": c.communication_range,
                "delayed": c.form.value == "delayed",
                "overrides": dict(c.overrides),
            }
            for c in result.conditions
        ],
        "roles": roles(result),
        "models": result.seeds,
        "certificates": result.certificates,
        "validation_losses": result.validation_losses,
        "dynamics": dynamics or {},
        "results": summary,
        "comparisons": comparisons,
        "claims": [
            {"claim": v.claim.text, "paper": v.claim.paper, "ours": v.ours, "verdict": v.verdict}
            for v in verdicts
        ],
    }
    write_atomically(out / "summary.json", json.dumps(document, indent=2))
    write_atomically(
        out / "report.md",
        _report(title, command, result, summary, comparisons, verdicts, metrics, dynamics or {}, figures),
    )
    return document


def _report(
    title: str,
    command: str,
    result: EvaluationResult,
    summary: dict[str, Any],
    comparisons: dict[str, Any],
    verdicts: list[ClaimVerdict],
    metrics: dict[str, str],
    dynamics: dict[str, list[dict[str, Any]]],
    figures: dict[str, Path],
) -> str:
    role = roles(result)
    lines = [f"# {title}", "", f"Command: `{command}`", ""]
    lines += [
        "## Controllers",
        "",
        "Roles come from the certificates (stable: every seed certified δISS). Measured on expert "
        "trajectories: the per-step contraction rate of two states started apart (median), and the "
        "open-loop error when the state is zeroed every step, relative to the model as it is "
        "(1.00: the state carries nothing). Validation loss: the training's, at the exported epoch, "
        "as the model file records it.",
        "",
        "| controller | role | seed | file | 𝒜_δ per layer | validation loss | measured contraction rate "
        "| error × when reset |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for ctrl in result.controllers:
        if role[ctrl] == "expert":
            lines.append(f"| {ctrl} | expert | – | – | – | – | – | – |")
            continue
        losses = result.validation_losses.get(ctrl, [])
        for s, (cert, source) in enumerate(zip(result.certificates[ctrl], result.seeds[ctrl], strict=True)):
            diss = ", ".join(f"{layer['diss']:.3g}" for layer in cert["layers"])
            loss = losses[s] if s < len(losses) else None
            validation = "–" if loss is None else f"{loss:.4g}"
            measured = dynamics.get(ctrl, [])
            rate = f"{measured[s]['contraction']['rate_per_step']:.3f}" if s < len(measured) else "–"
            ratio = f"{measured[s]['memory']['reset_error_ratio']:.2f}" if s < len(measured) else "–"
            lines.append(
                f"| {ctrl} | {role[ctrl]} | {s} | `{source}` | {diss} | {validation} | {rate} | {ratio} |"
            )
    lines += ["", "## The paper's claims", "", "| claim | paper | ours | verdict |", "|---|---|---|---|"]
    for v in verdicts:
        lines.append(f"| {v.claim.text} | {v.claim.paper} | {v.ours} | **{v.verdict}** |")
    names = list(metrics)
    lines += [
        "",
        "## Results",
        "",
        "Median [q1, q3] pooled over seeds and trajectories (per-seed medians after the slash); failure "
        "rate pooled with its 95 % Wilson interval, and per seed.",
        "",
        "| condition | controller | " + " | ".join(names) + " | failures | per seed | of which |",
        "|" + "---|" * (len(names) + 5),
    ]
    for cond in result.conditions:
        for ctrl in result.controllers:
            entry = summary.get(ctrl, {}).get(cond.key)
            if entry is None:
                continue
            cells = []
            for m in names:
                e = entry[m]
                seeds = ", ".join(f"{s['median']:.3g}" for s in e["per_seed"]) if entry["seeds"] > 1 else ""
                cells.append(
                    f"{e['median']:.3g} [{e['q1']:.3g}, {e['q3']:.3g}]" + (f" / {seeds}" if seeds else "")
                )
            f = entry["failure"]
            per_seed = ", ".join(f"{r:.0%}" for r in f["per_seed"])
            kinds = ", ".join(
                f"{k.replace('_', ' ')} {v:.0%}" for k, v in entry["failure_kinds"].items() if v
            )
            lines.append(
                f"| {cond.key} | {ctrl} | "
                + " | ".join(cells)
                + f" | {f['rate']:.0%} [{f['ci95'][0]:.0%}, {f['ci95'][1]:.0%}]"
                + f" | {per_seed} | {kinds or '–'} |"
            )
    lines += [
        "",
        "## Paired comparisons (B − A over the same initial states)",
        "",
        "Per trajectory each controller's value is the mean over its seeds; errors: median paired "
        "difference and Wilcoxon signed-rank p; failures: mean difference of failure fractions, its 95 % "
        "bootstrap interval and p; then each kind of failure the same way.",
        "",
        "| condition | B vs A | "
        + " | ".join(f"Δ {m} (p)" for m in names)
        + " | Δ failure [95 % CI] (p) | Δ by kind (p) |",
        "|" + "---|" * (len(names) + 4),
    ]
    for cond in result.conditions:
        for comp in comparisons.get(cond.key, {}).values():
            cells = [
                "no pairs"
                if comp[m]["median_difference"] is None
                else f"{comp[m]['median_difference']:+.3g} ({_p(comp[m]['p'])})"
                for m in names
            ]
            fail = comp["failure"]
            ci = f"[{fail['ci95'][0]:+.0%}, {fail['ci95'][1]:+.0%}]" if fail.get("ci95") else ""
            label = f"{comp['b']} vs {comp['a']}"
            by_kind = ", ".join(
                f"{kind.replace('_', ' ')} {test['mean_difference']:+.0%} ({_p(test['p'])})"
                for kind, test in comp.get("failure_kinds", {}).items()
                if test["mean_difference"] is not None
            )
            lines.append(
                f"| {cond.key} | {label} | "
                + " | ".join(cells)
                + f" | {fail['mean_difference']:+.0%} {ci} ({_p(fail['p'])}) | {by_kind or '–'} |"
            )
    lines += ["", "## Figures", ""]
    for name, fig in figures.items():
        lines.append(f"![{name}]({fig.name})")
    return "\n".join(lines) + "\n"


def _p(p: float | None) -> str:
    return "–" if p is None else f"p = {p:.2g}"


def condition_keys(conditions: Sequence[Condition]) -> list[str]:
    return [c.key for c in conditions]
