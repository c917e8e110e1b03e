"""Statistics for comparing controllers: interval estimates and paired tests (SciPy underneath).

- :func:`wilson_interval`: a 95 % confidence interval of a failure rate (Wilson score; it
  behaves at 0 and 1 failures, where the normal approximation gives nonsense).
- :func:`paired_errors`: Wilcoxon signed-rank test of paired errors (same initial states).
- :func:`paired_failures`: exact McNemar test of paired failures (binomial on discordant pairs).
- :func:`mean_over_seeds` and :func:`paired_failure_fractions`: the pairing when each controller
  has several training seeds (per trajectory, the mean over seeds; failures as fractions).

Each returns a plain dict that goes into JSON as is; ``p`` is None where no test is possible
(e.g. every pair identical).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

ALPHA = 0.05
"""The significance level of every test this project reports."""


def wilson_interval(failures: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when there are no trials."""
    if trials == 0:
        return 0.0, 1.0
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    p = failures / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_summary(failed: ArrayLike) -> dict[str, Any]:
    """Failure count, rate and its 95 % Wilson interval."""
    flags = np.asarray(failed, dtype=bool)
    n, k = int(flags.size), int(flags.sum())
    low, high = wilson_interval(k, n)
    return {"failures": k, "trials": n, "rate": k / n if n else None, "ci95": [low, high]}


def paired_errors(a: ArrayLike, b: ArrayLike) -> dict[str, Any]:
    """B − A over the same trials: median difference, how often B is lower, Wilcoxon p (two-sided)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired samples need equal lengths, got {x.shape} and {y.shape}")
    # A metric that does not apply to a trial (NaN, e.g. a travel time of a failed run) drops the pair.
    both = np.isfinite(x) & np.isfinite(y)
    x, y = x[both], y[both]
    diff = y - x
    out: dict[str, Any] = {
        "n": int(diff.size),
        "median_difference": float(np.median(diff)) if diff.size else None,
        "median_difference_ci95": median_interval(diff),
        "b_lower": int((diff < 0).sum()),
        "b_higher": int((diff > 0).sum()),
        "p": None,
    }
    nonzero = diff[diff != 0]
    if nonzero.size >= 1:
        # Exact null distribution without ties up to 50 pairs; otherwise the normal approximation
        # with tie correction (SciPy's "auto" falls back to a slow permutation test on ties).
        ties = np.unique(np.abs(nonzero)).size < nonzero.size
        method = "exact" if nonzero.size <= 50 and not ties else "asymptotic"
        out["p"] = float(
            stats.wilcoxon(x, y, zero_method="wilcox", alternative="two-sided", method=method).pvalue
        )
    return out


def median_interval(values: ArrayLike, resamples: int = 2000, seed: int = 0) -> list[float] | None:
    """95 % percentile-bootstrap interval of the median of ``values`` (seeded: the same values give
    the same interval); None for fewer than two values."""
    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return None
    draws = np.random.default_rng(seed).integers(0, x.size, size=(resamples, x.size))
    medians = np.median(x[draws], axis=1)
    return [float(np.percentile(medians, 2.5)), float(np.percentile(medians, 97.5))]


def smallest_wilcoxon_p(pairs: int) -> float:
    """The smallest two-sided p the exact signed-rank test can give on ``pairs`` pairs (every
    difference one way): below it no data of that size can show a difference."""
    return 1.0 if pairs <= 0 else min(1.0, 2.0 / 2.0**pairs)


def paired_failures(a: ArrayLike, b: ArrayLike) -> dict[str, Any]:
    """Exact McNemar test: of the pairs where exactly one failed, is B's share different from ½?"""
    x, y = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if x.shape != y.shape:
        raise ValueError(f"paired samples need equal lengths, got {x.shape} and {y.shape}")
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    discordant = only_a + only_b
    p = float(stats.binomtest(only_b, discordant, 0.5).pvalue) if discordant else None
    return {"n": int(x.size), "only_a_failed": only_a, "only_b_failed": only_b, "p": p}


def mean_over_seeds(rows: Iterable[Mapping[str, Any]], field: str) -> np.ndarray:
    """Per trajectory (in trajectory order) the mean of ``field`` over the rows of a controller's
    seeds; for a boolean ``failure``, the fraction of seeds that failed. Seeds of one trajectory
    where the metric does not apply (NaN) are left out; NaN where it applies to none."""
    total: dict[int, float] = {}
    count: dict[int, int] = {}
    for r in rows:
        t = int(r["trajectory"])
        value = float(r[field])
        total.setdefault(t, 0.0)
        count.setdefault(t, 0)
        if np.isfinite(value):
            total[t] += value
            count[t] += 1
    return np.array([total[t] / count[t] if count[t] else np.nan for t in sorted(total)], dtype=float)


def paired_failure_fractions(a: ArrayLike, b: ArrayLike, one_seed_each: bool) -> dict[str, Any]:
    """Failure fractions over seeds, B − A by :func:`paired_bootstrap`; with one seed on each side
    the fractions are 0/1 outcomes, and the exact McNemar test is added under ``mcnemar``."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    out = paired_bootstrap(x, y)
    if one_seed_each:
        out["mcnemar"] = paired_failures(x > 0.5, y > 0.5)
    return out


def pairs_needed(alpha: float = ALPHA) -> int:
    """The fewest pairs whose exact signed-rank test can give p < ``alpha`` (6 at 0.05)."""
    pairs = 1
    while smallest_wilcoxon_p(pairs) >= alpha:
        pairs += 1
    return pairs


def significance(p: float | None, alpha: float = ALPHA) -> str:
    """Words for a p-value: 'differs (p = 0.003)' or 'no significant difference (p = 0.4)'."""
    if p is None:
        return "no test possible (identical pairs)"
    return f"differs (p = {p:.2g})" if p < alpha else f"no significant difference (p = {p:.2g})"


def paired_bootstrap(a: ArrayLike, b: ArrayLike, resamples: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """Mean of B − A over paired trials, its 95 % percentile interval and a two-sided p-value,
    resampling the pairs (for failure fractions averaged over seeds, where McNemar does not apply)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired samples need equal lengths, got {x.shape} and {y.shape}")
    diff = y - x
    out: dict[str, Any] = {"n": int(diff.size), "mean_difference": float(diff.mean()) if diff.size else None}
    if not diff.size or not np.any(diff):
        return {**out, "ci95": [0.0, 0.0] if diff.size else None, "p": None}
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, diff.size, size=(resamples, diff.size))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    # two-sided: how often a resample lands on the other side of zero (plus one, so p > 0)
    tail = min((means <= 0).sum(), (means >= 0).sum())
    p = min(1.0, 2 * (tail + 1) / (resamples + 1))
    return {**out, "ci95": [float(low), float(high)], "p": float(p)}


def trend(positions: ArrayLike, values: ArrayLike) -> dict[str, Any]:
    """Spearman rank correlation of ``values`` with ``positions`` (e.g. the range of each trial);
    trials whose value is NaN are left out; ``p`` and ``spearman_rho`` are None when either is
    constant (every run failed, say), as no test is possible."""
    x, y = np.asarray(positions, dtype=float), np.asarray(values, dtype=float)
    keep = np.isfinite(y)
    n = int(keep.sum())
    if n < 3 or np.ptp(x[keep]) == 0 or np.ptp(y[keep]) == 0:
        # Every value (or every position) equal: a rank correlation is undefined, so no test.
        return {"n": n, "spearman_rho": None, "p": None}
    rho, p = stats.spearmanr(x[keep], y[keep])
    return {"n": n, "spearman_rho": float(rho), "p": float(p)}


def oriented_pairs(names: Sequence[str], certified: Callable[[str], bool]) -> list[tuple[str, str]]:
    """Every pair of controllers as (A, B) for differences B − A, in listing order: the certified
    one as B when only one of the two is, else the later listed (so a third arm is compared with
    each of the others, every sign read the same way)."""
    return [
        (b, a) if certified(a) and not certified(b) else (a, b)
        for i, a in enumerate(names)
        for b in names[i + 1 :]
    ]


def records_problem(records: Any, count: int, what: str) -> str | None:
    """Why ``records`` (a worker's metrics or rows) are not ``count`` records of one shape: each
    a mapping of the same names to finite numbers, booleans or null (None: they are)."""
    if not isinstance(records, list) or len(records) != count:
        return f"its {what} are not {count}"
    for record in records:
        if not isinstance(record, dict) or not record:
            return f"one of its {what} is not a mapping"
        for name, value in record.items():
            if not isinstance(name, str) or not (value is None or isinstance(value, bool | int | float)):
                return f"{name!r} is not a number"
            if isinstance(value, float) and math.isinf(value):
                return f"{name!r} is infinite"
    if any(set(r) != set(records[0]) for r in records):
        return f"its {what} do not name the same fields"
    return None
