"""Statistics for comparing controllers: interval estimates and paired tests (SciPy underneath).

- :func:`wilson_interval`: a 95 % confidence interval of a failure rate (Wilson score; it
  behaves at 0 and 1 failures, where the normal approximation gives nonsense).
- :func:`paired_errors`: Wilcoxon signed-rank test of paired errors (same initial states).
- :func:`paired_failures`: exact McNemar test of paired failures (binomial on discordant pairs).

Each returns a plain dict that goes into JSON as is; ``p`` is None where no test is possible
(e.g. every pair identical).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats


def wilson_interval(failures: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when there are no trials."""
    if trials == 0:
        return 0.0, 1.0
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    p = failures / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_summary(failed: Sequence[bool]) -> dict[str, Any]:
    """Failure count, rate and its 95 % Wilson interval."""
    n, k = len(failed), int(np.sum(failed))
    low, high = wilson_interval(k, n)
    return {"failures": k, "trials": n, "rate": k / n if n else None, "ci95": [low, high]}


def paired_errors(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """B − A over the same trials: median difference, how often B is lower, Wilcoxon p (two-sided)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired samples need equal lengths, got {x.shape} and {y.shape}")
    diff = y - x
    out: dict[str, Any] = {
        "n": int(diff.size),
        "median_difference": float(np.median(diff)) if diff.size else None,
        "b_lower": int((diff < 0).sum()),
        "b_higher": int((diff > 0).sum()),
        "p": None,
    }
    if np.count_nonzero(diff) >= 1:
        out["p"] = float(stats.wilcoxon(x, y, zero_method="wilcox", alternative="two-sided").pvalue)
    return out


def paired_failures(a: Sequence[bool], b: Sequence[bool]) -> dict[str, Any]:
    """Exact McNemar test: of the pairs where exactly one failed, is B's share different from ½?"""
    x, y = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if x.shape != y.shape:
        raise ValueError(f"paired samples need equal lengths, got {x.shape} and {y.shape}")
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    discordant = only_a + only_b
    p = float(stats.binomtest(only_b, discordant, 0.5).pvalue) if discordant else None
    return {"n": int(x.size), "only_a_failed": only_a, "only_b_failed": only_b, "p": p}


def significance(p: float | None, alpha: float = 0.05) -> str:
    """Words for a p-value: 'differs (p = 0.003)' or 'no significant difference (p = 0.4)'."""
    if p is None:
        return "no test possible (identical pairs)"
    return f"differs (p = {p:.2g})" if p < alpha else f"no significant difference (p = {p:.2g})"
