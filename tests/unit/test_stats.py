"""Interval estimates and paired tests against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.evaluation.stats import (
    mean_over_seeds,
    median_interval,
    oriented_pairs,
    paired_bootstrap,
    paired_errors,
    paired_failure_fractions,
    paired_failures,
    rate_summary,
    records_problem,
    significance,
    trend,
    wilson_interval,
)


@pytest.mark.parametrize(
    ("failures", "trials", "low", "high"),
    [(0, 10, 0.0, 0.2775), (5, 10, 0.2366, 0.7634), (10, 10, 0.7225, 1.0), (3, 40, 0.0258, 0.1989)],
)
def test_wilson_interval_matches_the_textbook_values(
    failures: int, trials: int, low: float, high: float
) -> None:
    got = wilson_interval(failures, trials)
    assert got == pytest.approx((low, high), abs=5e-4)


def test_rate_summary_counts_and_rates() -> None:
    summary = rate_summary([True, False, False, True])
    assert summary["failures"] == 2 and summary["trials"] == 4 and summary["rate"] == 0.5
    assert summary["ci95"][0] < 0.5 < summary["ci95"][1]


def test_paired_errors_all_one_way_is_the_exact_sign_rank_bound() -> None:
    a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    b = [x + d for x, d in zip(a, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], strict=True)]
    result = paired_errors(a, b)
    assert result["b_higher"] == 6 and result["b_lower"] == 0
    assert result["median_difference"] == pytest.approx(0.35)
    assert result["p"] == pytest.approx(2 / 2**6)  # exact two-sided: only the extreme ranking


def test_paired_errors_of_identical_samples_cannot_be_tested() -> None:
    result = paired_errors([1.0, 2.0], [1.0, 2.0])
    assert result["p"] is None and result["median_difference"] == 0.0
    assert "no test" in significance(result["p"])
    with pytest.raises(ValueError, match="equal lengths"):
        paired_errors([1.0], [1.0, 2.0])


def test_exact_mcnemar_uses_only_discordant_pairs() -> None:
    a = [False] * 6 + [True] * 4
    b = [True] * 6 + [True] * 4  # B fails 6 more times; the 4 shared failures do not count
    result = paired_failures(a, b)
    assert result["only_a_failed"] == 0 and result["only_b_failed"] == 6
    assert result["p"] == pytest.approx(2 * 0.5**6)
    assert paired_failures([True, False], [True, False])["p"] is None
    balanced = paired_failures([True, False, True, False], [False, True, False, True])
    assert balanced["p"] == pytest.approx(1.0)


def test_significance_words() -> None:
    assert significance(0.003) == "differs (p = 0.003)"
    assert significance(0.4) == "no significant difference (p = 0.4)"


def test_paired_bootstrap_finds_a_consistent_shift_and_not_noise() -> None:
    from swarm_runtime.evaluation.stats import paired_bootstrap

    a = [0.0] * 40
    shifted = paired_bootstrap(a, [1.0] * 12 + [0.0] * 28)
    assert shifted["mean_difference"] == pytest.approx(0.3)
    assert shifted["ci95"][0] > 0 and shifted["p"] < 0.01
    balanced = paired_bootstrap(a, [1.0, -1.0] * 20)
    assert balanced["ci95"][0] < 0 < balanced["ci95"][1] and balanced["p"] > 0.5
    assert paired_bootstrap(a, a)["p"] is None


def test_trend_sign_and_significance() -> None:
    from swarm_runtime.evaluation.stats import trend

    down = trend([1, 1, 2, 2, 3, 3, 4, 4], [9, 8, 7, 6, 5, 4, 3, 2])
    assert down["spearman_rho"] == pytest.approx(-0.976, abs=1e-3) and down["p"] < 0.001


def test_mean_over_seeds_averages_each_trajectory_in_trajectory_order() -> None:
    rows = [
        {"trajectory": 2, "seed": 0, "e": 1.0, "failure": True},
        {"trajectory": 0, "seed": 0, "e": 4.0, "failure": False},
        {"trajectory": 2, "seed": 1, "e": 3.0, "failure": False},
        {"trajectory": 0, "seed": 1, "e": 2.0, "failure": False},
        {"trajectory": 1, "seed": 0, "e": 5.0, "failure": True},
        {"trajectory": 1, "seed": 1, "e": 7.0, "failure": True},
    ]
    np.testing.assert_allclose(mean_over_seeds(rows, "e"), [3.0, 6.0, 2.0])
    np.testing.assert_allclose(mean_over_seeds(rows, "failure"), [0.0, 1.0, 0.5])
    assert mean_over_seeds([], "e").size == 0


def test_failure_fractions_add_mcnemar_only_with_one_seed_each() -> None:
    a, b = [0.0, 0.0, 1.0, 0.0], [1.0, 1.0, 1.0, 0.0]
    one = paired_failure_fractions(a, b, one_seed_each=True)
    assert one["mean_difference"] == pytest.approx(0.5)
    assert one["mcnemar"] == {"n": 4, "only_a_failed": 0, "only_b_failed": 2, "p": pytest.approx(0.5)}
    assert "mcnemar" not in paired_failure_fractions(a, [0.5, 1.0, 1.0, 0.0], one_seed_each=False)


def test_nan_values_are_left_out_per_seed_pair_and_trend() -> None:
    from swarm_runtime.evaluation.stats import mean_over_seeds, paired_errors, trend

    rows = [
        {"trajectory": 0, "t": 1.0},
        {"trajectory": 0, "t": float("nan")},
        {"trajectory": 1, "t": float("nan")},
        {"trajectory": 1, "t": float("nan")},
    ]
    values = mean_over_seeds(rows, "t")
    assert values[0] == 1.0 and np.isnan(values[1])
    test = paired_errors([1.0, np.nan, 3.0, 4.0], [2.0, 5.0, np.nan, 6.0])
    assert test["n"] == 2 and test["median_difference"] == 1.5
    assert trend([1, 2, 3, 4], [1.0, np.nan, 3.0, 4.0])["n"] == 3


def test_no_trials_give_the_whole_interval_and_unpaired_samples_are_refused() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for paired in (paired_failures, paired_bootstrap):
        with pytest.raises(ValueError, match="equal lengths"):
            paired([0, 1, 0], [1, 0])


def test_a_trend_needs_three_finite_values_that_vary() -> None:
    assert trend([1, 2, 3, 4], [0.1, 0.3, 0.2, 0.5])["p"] is not None
    untestable = {
        "constant values (every run failed)": ([1, 2, 3, 4], [1.0, 1.0, 1.0, 1.0]),
        "one position": ([2, 2, 2, 2], [0.1, 0.3, 0.2, 0.5]),
        "two finite values": ([1, 2, 3, 4], [0.1, np.nan, 0.2, np.nan]),
    }
    for why, (x, y) in untestable.items():
        result = trend(x, y)
        assert result["p"] is None and result["spearman_rho"] is None, why
    assert trend([1, 2, 3, 4], [0.1, np.nan, 0.2, 0.5])["n"] == 3  # the NaN trial is left out


def test_the_median_interval_holds_the_median_is_seeded_and_needs_two_values() -> None:
    from swarm_runtime.evaluation.stats import median_interval, pairs_needed

    values = [0.1, 0.4, 0.2, 0.9, 0.3, 0.5]
    low, high = median_interval(values)  # type: ignore[misc]
    assert low <= float(np.median(values)) <= high and low < high
    assert median_interval(values) == median_interval(values)
    assert median_interval([1.0]) is None and median_interval([]) is None
    assert pairs_needed(0.05) == 6 and pairs_needed(0.2) == 4  # 2/2⁶ < 0.05 ≤ 2/2⁵


def test_the_smallest_p_and_the_pairs_needed_at_their_boundaries() -> None:
    from swarm_runtime.evaluation.stats import pairs_needed, smallest_wilcoxon_p

    assert [smallest_wilcoxon_p(n) for n in (0, 1, 2, 4)] == [1.0, 1.0, 0.5, 0.125]
    assert pairs_needed(0.05) == 6  # 2/2^5 = 0.0625 ≥ 0.05; 2/2^6 = 0.03125 < 0.05
    assert pairs_needed(0.125) == 5  # exactly the smallest p of 4 pairs: not below it
    assert significance(0.05, alpha=0.05).startswith("no significant difference")  # p = α is not below
    assert significance(None) == "no test possible (identical pairs)"


def test_three_finite_values_are_enough_for_a_trend_and_an_untestable_one_keeps_its_count() -> None:
    three = trend([1, 2, 3, 4], [0.1, np.nan, 0.2, 0.5])
    assert three["n"] == 3 and three["p"] is not None and three["spearman_rho"] is not None
    assert trend([1, 2, 3, 4], [0.1, np.nan, 0.2, np.nan]) == {"n": 2, "spearman_rho": None, "p": None}


def test_a_trend_of_failures_given_as_booleans() -> None:
    """Pinned after a surviving mutant: failure flags (booleans, not fractions) are numbers to
    the rank test (numpy cannot take a range of booleans)."""
    found = trend([1, 2, 3, 4, 5, 6], [False, False, False, True, True, True])
    assert found["n"] == 6 and found["spearman_rho"] == pytest.approx(0.8783, abs=1e-4)


def test_mcnemar_counts_failures_given_as_numbers() -> None:
    # 0.0/1.0 flags (a CSV's column read as numbers) are failures as booleans are
    a, b = [1.0, 0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 1.0, 1.0, 0.0]
    got = paired_failures(a, b)
    assert (got["only_a_failed"], got["only_b_failed"]) == (1, 2)
    assert got == paired_failures(np.array(a, dtype=bool), np.array(b, dtype=bool))


def test_the_bootstrap_reports_its_size_its_resolution_and_no_mean_of_nothing() -> None:
    shifted = paired_bootstrap([0.0] * 8, [1.0, 2.0, 1.5, 0.5, 1.0, 2.0, 3.0, 1.0])
    assert shifted["n"] == 8 and shifted["mean_difference"] == pytest.approx(1.5)
    # every resample's mean is above zero: p is its floor, 2 (0 + 1) / (10 000 + 1)
    assert shifted["p"] == pytest.approx(2 / 10_001, rel=0, abs=1e-15)
    same = paired_bootstrap([1.0, 2.0], [1.0, 2.0])
    assert same == {"n": 2, "mean_difference": 0.0, "ci95": [0.0, 0.0], "p": None}
    assert paired_bootstrap([], []) == {"n": 0, "mean_difference": None, "ci95": None, "p": None}


def test_the_upper_wilson_bound_never_passes_one() -> None:
    # at 16 of 16 the formula gives 1 + 2e-16: the interval is clipped to a probability
    assert wilson_interval(16, 16)[1] == 1.0 and wilson_interval(0, 16)[0] == 0.0


def test_a_rate_of_no_trials_is_none() -> None:
    assert rate_summary([]) == {"failures": 0, "trials": 0, "rate": None, "ci95": [0.0, 1.0]}


def test_the_median_interval_is_the_seeded_percentile_bootstrap() -> None:
    import inspect

    values = np.random.default_rng(5).normal(size=12)
    # few resamples, so that the interval moves with every draw and with each percentile
    draws = np.random.default_rng(0).integers(0, values.size, size=(20, values.size))
    medians = np.median(values[draws], axis=1)
    expected = [float(np.percentile(medians, 2.5)), float(np.percentile(medians, 97.5))]
    assert median_interval(values, resamples=20) == expected == median_interval(values, resamples=20)
    assert median_interval(values, resamples=20, seed=1) != expected
    # what the shipped reports' intervals were drawn with: 2000 resamples from seed 0
    defaults = inspect.signature(median_interval).parameters
    assert (defaults["resamples"].default, defaults["seed"].default) == (2000, 0)
    pair = median_interval([1.0, 3.0])  # two values are enough
    assert pair is not None and 1.0 <= pair[0] <= pair[1] <= 3.0


def test_the_paired_bootstrap_is_the_seeded_percentile_bootstrap_of_the_mean() -> None:
    a = np.array([0.2, 0.5, 0.1, 0.9, 0.4, 0.3, 0.8, 0.6])
    b = a + np.array([0.3, -0.1, 0.2, 0.4, 0.0, 0.25, -0.05, 0.35])
    diff = b - a
    means = diff[np.random.default_rng(0).integers(0, diff.size, size=(10_000, diff.size))].mean(axis=1)
    tail = min((means <= 0).sum(), (means >= 0).sum())
    got = paired_bootstrap(a, b)
    assert got["ci95"] == [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]
    assert got["p"] == min(1.0, 2 * (tail + 1) / 10_001)
    assert paired_bootstrap(a, b, seed=1)["ci95"] != got["ci95"]
    assert paired_bootstrap(a, b) == got  # seeded: the same data give the same interval and p


def test_resampled_means_at_zero_count_on_both_sides_and_p_stays_a_probability() -> None:
    # half the resampled means of (+1, −1) are exactly 0: both tails hold them, so p is 1, not 1.5
    # (and not 0.5, as a strict comparison on either side would give)
    assert paired_bootstrap([0.0, 0.0], [1.0, -1.0])["p"] == 1.0


def test_paired_errors_count_ties_on_neither_side_and_give_the_median_interval() -> None:
    a = [1.0, 2.0, 3.0, 4.0, 5.0]
    b = [1.0, 2.5, 2.0, 4.5, 5.75]  # one tie, three higher, one lower
    got = paired_errors(a, b)
    assert (got["b_lower"], got["b_higher"], got["n"]) == (1, 3, 5)
    assert got["median_difference_ci95"] == median_interval(np.subtract(b, a))
    empty = paired_errors([np.nan], [1.0])
    assert empty["n"] == 0 and empty["median_difference"] is None and empty["p"] is None


def test_one_nonzero_difference_is_testable() -> None:
    assert paired_errors([1.0, 2.0], [1.0, 3.0])["p"] == 1.0  # the exact test on one pair


@pytest.mark.parametrize(
    ("differences", "method"),
    [
        (np.arange(1, 51) * np.where(np.arange(50) % 7 == 0, -1, 1), "exact"),  # 50 pairs, no ties
        (np.arange(1, 52) * np.where(np.arange(51) % 7 == 0, -1, 1), "asymptotic"),  # 51 pairs
        (np.array([1, 1, 2, 3, -1, 4, 5, 6, 2, 7]), "asymptotic"),  # ties, however few pairs
    ],
    ids=["50 without ties", "51", "ties"],
)
def test_the_signed_rank_test_is_exact_up_to_50_untied_pairs(differences: np.ndarray, method: str) -> None:
    from scipy import stats

    a = np.linspace(0.0, 1.0, differences.size)
    b = a + differences / 10.0
    expected = stats.wilcoxon(b - a, method=method).pvalue
    other = stats.wilcoxon(b - a, method="asymptotic" if method == "exact" else "exact").pvalue
    assert expected != pytest.approx(other, rel=1e-6)  # the two methods differ on these data
    assert paired_errors(a, b)["p"] == pytest.approx(expected, rel=1e-12)


def test_pairs_are_oriented_with_the_certified_controller_second() -> None:
    certified = {"sggnn", "tight"}.__contains__
    assert oriented_pairs(["ggnn", "sggnn", "tight"], certified) == [
        ("ggnn", "sggnn"),
        ("ggnn", "tight"),
        ("sggnn", "tight"),
    ]
    assert oriented_pairs(["sggnn", "ggnn"], certified) == [("ggnn", "sggnn")]
    assert oriented_pairs(["a", "b"], lambda _: False) == [("a", "b")]
    assert oriented_pairs(["solo"], certified) == []


@pytest.mark.parametrize(
    ("records", "problem"),
    [
        ([{"x": 1.0, "ok": True}, {"x": None, "ok": False}], None),
        ({"x": 1.0}, "its rows are not 2"),
        ([{"x": 1.0}], "its rows are not 2"),
        ([{"x": 1.0}, {}], "one of its rows is not a mapping"),
        ([{"x": 1.0}, [1.0]], "one of its rows is not a mapping"),
        ([{"x": 1.0}, {"x": "1"}], "'x' is not a number"),
        ([{"x": 1.0}, {3: 1.0}], "3 is not a number"),
        ([{"x": 1.0}, {"x": float("inf")}], "'x' is infinite"),
        ([{"x": 1.0}, {"y": 1.0}], "its rows do not name the same fields"),
    ],
)
def test_a_workers_records_are_checked_for_count_shape_and_values(
    records: object, problem: str | None
) -> None:
    assert records_problem(records, 2, "rows") == problem
    assert records_problem([{"x": 1.0}], 1, "rows") is None  # one record is one shape
