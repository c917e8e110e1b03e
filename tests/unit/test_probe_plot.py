"""The live probe's figure: drawn without a warning when gaps vanish, as a contracting layer's do."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from swarm_runtime.outputs.run_stats import ProbeSummary
from swarm_runtime.plots import plot_probe


@pytest.mark.parametrize("vanishing_from", [5, 0])
def test_the_probe_plot_draws_gaps_that_vanish_without_warnings(tmp_path: Path, vanishing_from: int) -> None:
    gaps = np.zeros((30, 4))
    decay = np.array([1.0, 0.5, 0.2, 0.1])[None] * 0.5 ** np.arange(vanishing_from)[:, None]
    gaps[:vanishing_from] = decay  # then exactly 0 at every agent (steps of all-NaN on a log axis)
    path = tmp_path / "probe.png"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "All-NaN slice" leaked to the user's terminal
        summary = ProbeSummary(
            steps=30, gap_first_step=1.0, gap_last_step=0.0, rate_per_step=0.5, worst_rate_per_step=0.5,
            diss=[0.9], diss_tight=None, certified_diss=True,
        )  # fmt: skip
        plot_probe(gaps, summary, path, time_step=0.01)
    assert path.is_file() and path.stat().st_size > 1000
