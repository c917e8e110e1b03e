"""The benchmarks' floor (benchmarks/skeleton.py) runs to its end under both routings.

A skeleton that stalls or skips steps would make every ratio against it meaningless; the
coordinator counts only actions of the step it is on, so finishing means every step closed.
"""

from __future__ import annotations

import pytest

from benchmarks.bench_runtime import skeleton
from swarm_runtime.runtime.config import AggregateRouting


@pytest.mark.parametrize("routing", [AggregateRouting.BROADCAST, AggregateRouting.ADDRESSED])
def test_the_skeleton_closes_every_step(routing: AggregateRouting) -> None:
    steps_per_second = skeleton(5, 40, routing)
    assert steps_per_second > 0
