"""Claims judged by paired statistics on hand-made sweeps: verdicts, seeds pooled, roles from certificates."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from swarm_runtime.evaluation.evaluate import EXPERT, EvaluationResult
from swarm_runtime.evaluation.study import (
    all_comparisons,
    check_claim,
    comparison_pair,
    roles,
    summarize,
    trajectory_values,
)
from swarm_runtime.model.config import FilterForm
from swarm_runtime.tasks.base import Condition, PaperClaim

CONDS = [Condition(25, r, FilterForm.INSTANTANEOUS, "range") for r in (2.0, 4.0, 8.0)]
TRAJ = 12


def record(ctrl: str, seed: int, cond: Condition, traj: int, error: float, failure: bool) -> dict[str, Any]:
    return {
        "controller": ctrl,
        "seed": seed,
        "sweep": cond.sweep,
        "condition": cond.label,
        "condition_key": cond.key,
        "agents": cond.agents,
        "range": cond.communication_range,
        "delayed": False,
        "trajectory": traj,
        "error": error,
        "collision": failure,
        "failure": failure,
    }


def sweep(
    stable: dict[str, np.ndarray],
    unstable: dict[str, np.ndarray],
    expert: dict[str, np.ndarray] | None = None,
    stable_fail: dict[str, np.ndarray] | None = None,
    unstable_fail: dict[str, np.ndarray] | None = None,
    seeds: int = 1,
) -> EvaluationResult:
    """Errors per condition key (per trajectory); seed s adds 0.001·s so seeds differ a little."""
    result = EvaluationResult(conditions=CONDS, controllers=[EXPERT, "plain", "certified"])
    result.certificates = {"plain": [{"diss": False}] * seeds, "certified": [{"diss": True}] * seeds}
    result.seeds = {"plain": ["p.safetensors"] * seeds, "certified": ["c.safetensors"] * seeds}
    for cond in CONDS:
        for b in range(TRAJ):
            if expert is not None:
                result.records.append(record(EXPERT, 0, cond, b, float(expert[cond.key][b]), False))
            for s in range(seeds):
                for name, values, fails in (
                    ("plain", unstable, unstable_fail),
                    ("certified", stable, stable_fail),
                ):
                    fail = bool(fails[cond.key][b]) if fails is not None else False
                    result.records.append(
                        record(name, s, cond, b, float(values[cond.key][b]) + 0.001 * s, fail)
                    )
    return result


def per_condition(fn) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    return {c.key: np.asarray(fn(c), dtype=float) for c in CONDS}


BASE = per_condition(lambda c: np.linspace(1.0, 2.0, TRAJ))
LOWER = per_condition(lambda c: np.linspace(1.0, 2.0, TRAJ) - 0.3)
KEYS = tuple(c.key for c in CONDS)


def claim(
    kind: str, lower: str = "stable", metric: str = "error", keys: tuple[str, ...] = KEYS
) -> PaperClaim:
    return PaperClaim("t", kind, metric, keys, lower=lower)  # type: ignore[arg-type]


def test_roles_come_from_certificates_not_names() -> None:
    result = sweep(LOWER, BASE)
    assert roles(result) == {EXPERT: "expert", "plain": "unstable", "certified": "stable"}
    assert comparison_pair(result) == ("plain", "certified")
    result.certificates["certified"] = [{"diss": True}, {"diss": False}]
    assert roles(result)["certified"] == "mixed" and comparison_pair(result) is None
    assert check_claim(claim("lower"), result, None).verdict == "not evaluated"


@pytest.mark.parametrize(
    ("stable", "unstable", "lower", "verdict"),
    [
        (LOWER, BASE, "stable", "reproduced"),  # stable lower in every trajectory: p = 2/2^12 each
        (BASE, LOWER, "stable", "not reproduced"),  # significantly the other way
        (LOWER, BASE, "unstable", "not reproduced"),
        (BASE, LOWER, "unstable", "reproduced"),
    ],
)
def test_lower_claims_follow_the_sign_and_the_test(stable, unstable, lower: str, verdict: str) -> None:  # type: ignore[no-untyped-def]
    result = sweep(stable, unstable)
    assert check_claim(claim("lower", lower), result, comparison_pair(result)).verdict == verdict


def test_a_difference_hidden_in_noise_is_not_significant_and_mixed_conditions_are_partly() -> None:
    noise = per_condition(lambda c: np.linspace(1.0, 2.0, TRAJ) + 0.05 * np.resize([1, -1, -1, 1], TRAJ))
    result = sweep(noise, BASE)
    assert check_claim(claim("lower"), result, comparison_pair(result)).verdict == "not significant"
    mixed = {**noise, CONDS[0].key: LOWER[CONDS[0].key]}
    result = sweep(mixed, BASE)
    assert check_claim(claim("lower"), result, comparison_pair(result)).verdict == "partly reproduced"
    missing = check_claim(claim("lower", keys=("nowhere: N=1",)), result, comparison_pair(result))
    assert missing.verdict == "not evaluated"


def test_no_difference_holds_only_without_a_significant_one() -> None:
    noise = per_condition(lambda c: np.linspace(1.0, 2.0, TRAJ) + 0.05 * np.resize([1, -1, -1, 1], TRAJ))
    result = sweep(noise, BASE)
    verdict = check_claim(claim("no_difference"), result, comparison_pair(result)).verdict
    assert verdict == "reproduced (no significant difference)"
    result = sweep(LOWER, BASE)
    assert check_claim(claim("no_difference"), result, comparison_pair(result)).verdict == "not reproduced"


def test_no_difference_on_too_few_pairs_is_inconclusive_and_six_pairs_can_decide() -> None:
    """Five pairs cannot reach p < 0.05 (exact Wilcoxon: at best 2/32), so they say nothing;
    six pairs all one way can (2/64), and then the verdict is a real "not reproduced"."""

    def applies_to(pairs: int, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: np.where(np.arange(TRAJ) < pairs, v, np.nan) for k, v in values.items()}

    result = sweep(applies_to(5, LOWER), applies_to(5, BASE))
    verdict = check_claim(claim("no_difference"), result, comparison_pair(result))
    assert verdict.verdict == "inconclusive (too few pairs)"
    assert "5 pairs (too few to show a difference)" in verdict.ours
    result = sweep(applies_to(6, LOWER), applies_to(6, BASE))
    assert check_claim(claim("no_difference"), result, comparison_pair(result)).verdict == "not reproduced"
    # Where some conditions have enough pairs, the verdict rests on those alone.
    mixed_stable = {**applies_to(3, LOWER), CONDS[0].key: LOWER[CONDS[0].key]}
    mixed_unstable = {**applies_to(3, BASE), CONDS[0].key: BASE[CONDS[0].key]}
    result = sweep(mixed_stable, mixed_unstable)
    assert check_claim(claim("no_difference"), result, comparison_pair(result)).verdict == "not reproduced"


def test_failures_are_compared_by_fractions_and_never_fails_is_broken_by_one_failure() -> None:
    none = per_condition(lambda c: np.zeros(TRAJ))
    half = per_condition(lambda c: np.arange(TRAJ) % 2)
    result = sweep(BASE, BASE, stable_fail=none, unstable_fail=half)
    pair = comparison_pair(result)
    assert check_claim(claim("lower", metric="failure"), result, pair).verdict == "reproduced"
    assert check_claim(claim("never_fails", metric="failure"), result, pair).verdict == "reproduced"
    one = {**none, CONDS[1].key: np.eye(1, TRAJ)[0]}
    result = sweep(BASE, BASE, stable_fail=one, unstable_fail=half)
    verdict = check_claim(claim("never_fails", metric="failure"), result, comparison_pair(result))
    assert verdict.verdict == "not reproduced" and "1 failures in 36 runs" in verdict.ours


def test_closer_to_expert_uses_distances_to_the_expert_per_trajectory() -> None:
    expert = per_condition(lambda c: np.linspace(1.0, 2.0, TRAJ) - 0.35)
    result = sweep(LOWER, BASE, expert=expert)  # stable is 0.05 from the expert, unstable 0.35
    assert check_claim(claim("closer_to_expert"), result, comparison_pair(result)).verdict == "reproduced"
    result = sweep(BASE, LOWER, expert=expert)
    assert check_claim(claim("closer_to_expert"), result, comparison_pair(result)).verdict == "not reproduced"


def test_decreasing_needs_both_controllers_to_fall_along_the_conditions() -> None:
    falling = per_condition(lambda c: np.linspace(1.0, 2.0, TRAJ) / c.communication_range)
    rising = per_condition(lambda c: np.linspace(1.0, 2.0, TRAJ) * c.communication_range)
    result = sweep(falling, falling)
    assert check_claim(claim("decreasing"), result, comparison_pair(result)).verdict == "reproduced"
    result = sweep(falling, rising)
    assert check_claim(claim("decreasing"), result, comparison_pair(result)).verdict == "not reproduced"


def test_seeds_are_pooled_in_summaries_and_averaged_per_trajectory_in_comparisons() -> None:
    result = sweep(LOWER, BASE, seeds=3)
    key = CONDS[0].key
    values = trajectory_values(result, "certified", key, "error")
    np.testing.assert_allclose(values, LOWER[key] + 0.001)  # mean of +0, +0.001, +0.002
    summary = summarize(result, ["error"])
    entry = summary["certified"][key]
    assert entry["seeds"] == 3 and len(entry["error"]["per_seed"]) == 3
    assert entry["error"]["per_seed"][2]["median"] == pytest.approx(np.median(LOWER[key]) + 0.002)
    assert entry["failure"]["trials"] == 3 * TRAJ and entry["failure"]["per_seed"] == [0.0, 0.0, 0.0]
    comparison = all_comparisons(result, ["error"])[key]["stable vs unstable"]
    assert comparison["error"]["median_difference"] == pytest.approx(-0.3)
    assert "mcnemar" not in comparison["failure"]  # several seeds: the bootstrap only


def test_increasing_orders_conditions_by_the_claims_axis_not_the_range() -> None:
    # Ranges grow along CONDS while the override "density" falls: a trend on density is the opposite.
    dense = [
        Condition(
            25, c.communication_range, c.form, c.sweep, overrides=(("density", 0.3 - 0.1 * i),), tag=f"d{i}"
        )
        for i, c in enumerate(CONDS)
    ]
    rising_with_range = {d.key: np.linspace(1.0, 2.0, TRAJ) * d.communication_range for d in dense}
    result = EvaluationResult(conditions=dense, controllers=[EXPERT, "plain", "certified"])
    result.certificates = {"plain": [{"diss": False}], "certified": [{"diss": True}]}
    for d in dense:
        for b in range(TRAJ):
            for name in ("plain", "certified"):
                result.records.append(record(name, 0, d, b, float(rising_with_range[d.key][b]), False))
    keys = tuple(d.key for d in dense)
    along_range = PaperClaim("t", "increasing", "error", keys)
    along_density = PaperClaim("t", "increasing", "error", keys, axis="density")
    assert check_claim(along_range, result, comparison_pair(result)).verdict == "reproduced"
    assert check_claim(along_density, result, comparison_pair(result)).verdict == "not reproduced"
    falling = PaperClaim("t", "decreasing", "error", keys, axis="density")
    assert check_claim(falling, result, comparison_pair(result)).verdict == "reproduced"
    assert dense[0].setting("density") == pytest.approx(0.3) and dense[0].setting("agents") == 25.0
    assert dense[0].label.endswith(", d0")
    with pytest.raises(KeyError):
        dense[0].setting("speed")


def test_a_metric_that_does_not_apply_is_left_out_of_summaries_and_pairs() -> None:
    nan_half = per_condition(
        lambda c: np.where(np.arange(TRAJ) % 2 == 0, np.nan, np.linspace(1.0, 2.0, TRAJ))
    )
    result = sweep(LOWER, nan_half)
    key = CONDS[0].key
    summary = summarize(result, ["error"])
    assert summary["plain"][key]["error"]["n"] == TRAJ // 2
    assert np.isfinite(summary["plain"][key]["error"]["median"])
    comparison = all_comparisons(result, ["error"])[key]["stable vs unstable"]["error"]
    assert comparison["n"] == TRAJ // 2 and comparison["median_difference"] == pytest.approx(-0.3)


def test_a_controller_that_fails_everywhere_gives_no_trend_and_no_verdict_from_it() -> None:
    every = per_condition(lambda c: np.ones(TRAJ))
    # The stable one's failures do not follow the range either (the same pattern in each).
    mixed = per_condition(lambda c: np.arange(TRAJ) % 2)
    result = sweep(BASE, BASE, stable_fail=mixed, unstable_fail=every)
    verdict = check_claim(claim("increasing", metric="failure"), result, comparison_pair(result))
    assert verdict.verdict == "not significant"
    assert "unstable: every run alike (no test possible)" in verdict.ours
    rising = per_condition(lambda c: (np.arange(TRAJ) < 4 * c.communication_range / 2).astype(float))
    result = sweep(BASE, BASE, stable_fail=rising, unstable_fail=every)
    verdict = check_claim(claim("increasing", metric="failure"), result, comparison_pair(result))
    assert verdict.verdict == "partly reproduced"  # the stable one's failures rise; the other: no test


def test_a_comparison_without_a_test_is_not_a_difference() -> None:
    every = per_condition(lambda c: np.ones(TRAJ))
    result = sweep(BASE, BASE, stable_fail=every, unstable_fail=every)
    pair = comparison_pair(result)
    assert check_claim(claim("no_difference", metric="failure"), result, pair).verdict.startswith(
        "reproduced"
    )
    assert check_claim(claim("lower", metric="failure"), result, pair).verdict == "not significant"


def test_each_kind_of_failure_is_compared_even_where_the_failure_rates_are_equal() -> None:
    half = per_condition(lambda c: np.arange(TRAJ) % 2)
    result = sweep(BASE, BASE, stable_fail=half, unstable_fail=half)
    for r in result.records:  # the same runs fail, the plain one by collisions, the certified one by stalls
        stalled = r["controller"] == "certified" and r["failure"]
        r["collision"], r["stall"] = r["failure"] and not stalled, stalled
    comp = all_comparisons(result, ["error"])[KEYS[0]]["stable vs unstable"]
    assert comp["failure"]["mean_difference"] == 0.0 and comp["failure"]["p"] is None
    kinds = comp["failure_kinds"]
    assert set(kinds) == {"collision", "stall"}
    assert kinds["collision"]["mean_difference"] == pytest.approx(-0.5)
    assert kinds["stall"]["mean_difference"] == pytest.approx(0.5) and kinds["stall"]["p"] < 0.05


def test_failure_claims_show_and_compare_the_failure_fractions() -> None:
    none = per_condition(lambda c: np.zeros(TRAJ))
    half = per_condition(lambda c: np.arange(TRAJ) % 2)
    result = sweep(BASE, BASE, stable_fail=none, unstable_fail=half)
    verdict = check_claim(claim("lower", metric="failure"), result, comparison_pair(result))
    assert "unstable 50%, stable 0%" in verdict.ours and "median" not in verdict.ours


def test_a_metric_that_applies_to_no_pair_is_inconclusive_not_a_null_result() -> None:
    nowhere = per_condition(lambda c: np.full(TRAJ, np.nan))  # e.g. a travel time where nobody arrived
    result = sweep(nowhere, nowhere)
    verdict = check_claim(claim("lower"), result, comparison_pair(result))
    assert verdict.verdict == "inconclusive (too few pairs)"
    assert verdict.ours.count("no pair where the metric applies") == len(CONDS)


def test_expert_comparisons_need_the_experts_runs() -> None:
    with_expert = sweep(LOWER, BASE, expert=BASE)
    assert set(all_comparisons(with_expert, ["error"])[KEYS[0]]) == {
        "stable vs unstable",
        "plain vs expert",
        "certified vs expert",
    }
    without = sweep(LOWER, BASE)
    assert set(all_comparisons(without, ["error"])[KEYS[0]]) == {"stable vs unstable"}
    verdict = check_claim(claim("closer_to_expert"), without, comparison_pair(without))
    assert verdict.verdict == "not evaluated"
    assert check_claim(claim("closer_to_expert"), with_expert, comparison_pair(with_expert)).verdict != (
        "not evaluated"
    )


def test_summaries_leave_out_controllers_that_did_not_run_and_metrics_that_never_applied() -> None:
    nowhere = per_condition(lambda c: np.full(TRAJ, np.nan))
    summary = summarize(sweep(nowhere, BASE), ["error"])
    assert summary.get(EXPERT, {}) == {}  # the expert ran no condition: no entries, not empty ones
    stable = summary["certified"][KEYS[0]]["error"]
    assert stable["n"] == 0 and np.isnan(stable["median"])
    assert summary["plain"][KEYS[0]]["error"]["n"] == TRAJ


def test_a_third_model_is_compared_with_each_of_the_others_and_the_claims_keep_the_first_pair() -> None:
    from swarm_runtime.evaluation.study import model_pairs

    result = sweep(LOWER, BASE)
    result.controllers = [EXPERT, "plain", "certified", "tight"]
    result.certificates["tight"] = [{"diss": True}]
    result.seeds["tight"] = ["t.safetensors"]
    lowest = per_condition(lambda c: np.linspace(1.0, 2.0, TRAJ) - 0.5)
    for cond in CONDS:
        for b in range(TRAJ):
            result.records.append(record("tight", 0, cond, b, float(lowest[cond.key][b]), False))
    # the stable one as B against the unstable one, else the later listed
    assert model_pairs(result) == [("plain", "certified"), ("plain", "tight"), ("certified", "tight")]
    entry = all_comparisons(result, ["error"])[KEYS[0]]
    assert set(entry) == {"stable vs unstable", "tight vs plain", "tight vs certified"}
    assert (entry["stable vs unstable"]["a"], entry["stable vs unstable"]["b"]) == ("plain", "certified")
    assert entry["tight vs certified"]["error"]["median_difference"] == pytest.approx(-0.2)
    assert entry["tight vs plain"]["error"]["median_difference"] == pytest.approx(-0.5)
    assert comparison_pair(result) == ("plain", "certified")  # what the paper's claims are judged on
