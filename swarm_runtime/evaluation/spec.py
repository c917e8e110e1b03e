"""What ``swarm eval`` is asked to evaluate, validated in one place (the CLI builds it from its
flags and reports its error in one line; each flag's default is the field's)."""

from __future__ import annotations

from typing import Annotated, Self

from pydantic import Field, model_validator

from swarm_runtime.config import FrozenModel


class EvaluationSpec(FrozenModel):
    """The sizes and bounds of one evaluation: team sizes and ranges of its custom conditions,
    trajectories per condition, processes, and the dynamics measurement's data."""

    agents: list[Annotated[int, Field(ge=2)]] = Field(
        default_factory=list,
        description="Team sizes of the custom conditions.",
    )
    ranges: list[Annotated[float, Field(gt=0)]] = Field(
        default_factory=list, description="Communication ranges (m) of the custom conditions."
    )
    trajectories: int = Field(default=40, ge=1, description="Trajectories per condition and controller.")
    seed: int = Field(default=0, description="Seed of the initial states.")
    workers: int = Field(
        default=1,
        ge=0,
        description=(
            "Conditions evaluated at a time, one process each; with a coordinator, local compute "
            "workers (0: remote ones only)."
        ),
    )
    coordinated: bool = Field(
        default=False, description="Parts go to a coordinator's compute workers (--collector zenoh)."
    )
    measure: bool = Field(default=True, description="Measure each model's contraction and memory.")
    measure_trajectories: int = Field(
        default=10, ge=1, description="Expert trajectories the contraction and memory are measured on (≥ 3)."
    )

    @model_validator(mode="after")
    def _bounds_that_depend_on_others(self) -> Self:
        if not self.coordinated and self.workers < 1:
            raise ValueError(f"workers must be at least 1 without a coordinator, got {self.workers}")
        if self.measure and self.measure_trajectories < 3:
            # checked only for a measurement that runs: skipping it needs no trajectories
            raise ValueError(f"measure_trajectories must be at least 3, got {self.measure_trajectories}")
        return self
