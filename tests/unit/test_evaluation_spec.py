"""``swarm eval``'s bounds live in EvaluationSpec: each at its boundary, and the two that depend
on another field (workers on the coordinator, the measurement's size on the measurement)."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from swarm_runtime.evaluation.spec import EvaluationSpec


@pytest.mark.parametrize(
    ("accepted", "refused"),
    [
        ({"agents": [2]}, {"agents": [3, 1]}),
        ({"ranges": [1e-9]}, {"ranges": [0.0]}),
        ({"trajectories": 1}, {"trajectories": 0}),
        ({"workers": 1}, {"workers": 0}),
        ({"workers": 0, "coordinated": True}, {"workers": -1, "coordinated": True}),
        ({"measure_trajectories": 3}, {"measure_trajectories": 2}),
        ({"measure_trajectories": 1, "measure": False}, {"measure_trajectories": 0, "measure": False}),
    ],
)
def test_each_bound_holds_at_its_boundary(accepted: dict[str, Any], refused: dict[str, Any]) -> None:
    EvaluationSpec(**accepted)
    with pytest.raises(ValidationError):
        EvaluationSpec(**refused)


def test_the_spec_is_frozen_and_refuses_unknown_fields() -> None:
    spec = EvaluationSpec()
    with pytest.raises(ValidationError):
        spec.trajectories = 3  # type: ignore[misc]
    with pytest.raises(ValidationError):
        EvaluationSpec(trajectory=3)  # type: ignore[call-arg]
