"""The live δISS probe's summary: the measured contraction rate and what a run without data says."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.outputs.run_folder import probe_gaps, probe_summary
from swarm_runtime.outputs.run_stats import ReportedCertificate
from swarm_runtime.stability.measured import contraction_rate


def test_the_rate_of_a_geometric_gap_is_its_ratio_and_a_vanished_gap_stops_the_window() -> None:
    assert contraction_rate(0.5 ** np.arange(40)) == pytest.approx(0.5)
    assert contraction_rate(np.array([1.0, 0.1, 0.0, 0.0])) == pytest.approx(0.1)  # up to step 1
    assert contraction_rate(np.array([0.0, 0.0])) == 0.0
    assert contraction_rate(1.1 ** np.arange(10)) == pytest.approx(1.1)  # an expanding one too


def test_the_summary_takes_the_median_over_agents_and_skips_those_that_did_not_act() -> None:
    gaps = np.stack([0.8 ** np.arange(30), 0.5 ** np.arange(30), np.full(30, np.nan)], axis=1)
    gaps[:, 0] *= 2.0
    certificate = ReportedCertificate(
        diss=True, diss_values=[0.7, 0.9], diss_tight_values=[0.5, 0.6], agents=3, agree=True,
        weights_sha256="",
    )  # fmt: skip
    summary = probe_summary(gaps, certificate)
    # median of two agents is their mean: (2·0.8^t + 0.5^t)/2
    median = (2 * 0.8 ** np.arange(30) + 0.5 ** np.arange(30)) / 2
    assert summary.rate_per_step == pytest.approx(contraction_rate(median))
    assert summary.worst_rate_per_step == pytest.approx(0.8)
    assert summary.steps == 30 and summary.gap_first_step == pytest.approx(1.5)
    assert summary.diss == [0.7, 0.9] and summary.diss_tight == [0.5, 0.6] and summary.certified_diss is True
    empty = probe_summary(np.full((5, 2), np.nan), None)
    assert empty.steps == 0 and empty.rate_per_step is None and empty.diss is None


def test_an_agent_without_an_action_or_a_probe_is_nan() -> None:
    class Act:
        def __init__(self, gap: float | None) -> None:
            self.probe_gap = gap

    gaps = probe_gaps({0: Act(0.25), 2: Act(None)}, 3)
    assert gaps[0] == 0.25 and np.isnan(gaps[1]) and np.isnan(gaps[2])
