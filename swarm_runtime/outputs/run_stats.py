"""What a run folder's two JSON files hold, typed: :class:`RunMetrics` (``metrics.json``) and
:class:`MessageStats` (``messages.json``).

The sim builds them (outputs/run_folder.py) and writes their :meth:`~RunMetrics.to_json`; whoever
reads a run folder back (``swarm run``'s summary, the sweep's runtime engine, the distributed
trainer) parses the file into the same class, so a field's name and type are in one place.
docs/runtime.md ("The run folder") says what each field means.

A float that is not finite is written as null (RFC 8259 JSON), so the fields that can hold one
(a rate over zero seconds, a task's time that never came) read back as None.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal, Self

from pydantic import BaseModel, ConfigDict, ValidationError, model_serializer, model_validator

from swarm_runtime.files import strict_json

TaskValue = bool | int | float | None
"""A task's metric: a flag, a count or a measure (None: not finite, or not defined for this run)."""


class _Record(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    def to_json(self) -> str:
        """The file's text: strict JSON (non-finite floats as null), indented."""
        return strict_json(self.model_dump())

    @classmethod
    def read(cls, path: Path) -> Self | None:
        """The file parsed, or None when it is missing or not this record (a run that wrote none)."""
        try:
            return cls.model_validate(json.loads(path.read_text()))
        except (OSError, ValueError, ValidationError):
            return None


class Timing(_Record):
    """How the stepping went on this machine (``metrics.json`` ``timing``)."""

    steps: int
    planned_steps: int
    seconds: float
    steps_per_second: float | None
    median_step_ms: float
    wall_clock_period_ms: float | None
    """Realtime: the wall-clock period; None in lockstep."""
    overrun_steps: int
    steps_with_missing_actions: int
    fraction_steps_missing_actions: float
    actions_missed: int
    fraction_actions_missed: float


class ReportedCertificate(_Record):
    """What the agents' own certificate checks said in their acks."""

    diss: bool
    diss_values: list[float]
    diss_tight_values: list[float]
    agents: int
    agree: bool
    """Whether every agent reported the same certificate (they load the same weights)."""
    weights_sha256: str


class ProbeSummary(_Record):
    """A probed run's measured contraction beside the certificate (``--probe``)."""

    steps: int
    gap_first_step: float | None
    gap_last_step: float | None
    rate_per_step: float | None
    worst_rate_per_step: float | None
    diss: list[float] | None
    diss_tight: list[float] | None
    certified_diss: bool | None


FIRST_FIELDS = ("task", "agents", "mode", "status", "exit_code", "last_step")
"""The run's own fields, written before the task's metrics."""


class RunMetrics(_Record):
    """``metrics.json``: the run, its task's metrics (flat in the file, beside the run's own
    fields), the agents lost, rejoined and silent, the certificate they reported, the timing."""

    task: str
    agents: int
    mode: Literal["lockstep", "realtime"]
    status: Literal["finished", "interrupted"]
    exit_code: int
    last_step: int
    task_metrics: dict[str, TaskValue]
    """The task's metrics of the trajectory (``Task.metrics``), by name."""
    agents_lost: dict[str, int]
    """Agent → the step it was lost at."""
    agents_rejoined: dict[str, int]
    agents_silent: dict[str, int]
    certificate_reported: ReportedCertificate | None
    timing: Timing
    probe: ProbeSummary | None = None

    @model_validator(mode="before")
    @classmethod
    def _task_metrics_from_the_file(cls, data: Any) -> Any:
        """The file keeps the task's metrics at the top level: every key that is no field is one."""
        if isinstance(data, dict) and "task_metrics" not in data:
            own = set(cls.model_fields)
            data = {
                **{k: v for k, v in data.items() if k in own},
                "task_metrics": {k: v for k, v in data.items() if k not in own},
            }
        return data

    @model_serializer(mode="wrap")
    def _task_metrics_flat(self, handler: Any) -> dict[str, Any]:
        fields: dict[str, Any] = handler(self)
        task_metrics = fields.pop("task_metrics")
        ordered = {k: fields.pop(k) for k in FIRST_FIELDS}
        if fields.get("probe") is None:
            fields.pop("probe", None)
        return {**ordered, **task_metrics, **fields}


class LatencySummary(_Record):
    """Send to use of the aggregates combined, in the robots' time [ms]."""

    median: float
    p95: float
    max: float
    samples: int


class AgentCertificate(_Record):
    """One agent's reported certificate (``messages.json`` ``certificates_reported``)."""

    diss_values: list[float]
    weights_sha256: str


class MessageStats(_Record):
    """``messages.json``: the sim's and agents' counters, and the ages and latencies of the links."""

    sim: dict[str, int]
    """The sim's own counters."""
    agents_total: dict[str, int]
    """Every counter summed over the agents' reports."""
    agents_reported: int
    """How many agents sent their end-of-run report (the counts above are theirs)."""
    aggregate_delivery_ratio: float | None
    aggregate_ages: dict[str, int]
    """Ages in steps of the aggregates combined over the links of the steps acted on ("none": left out)."""
    fraction_aggregates_used: float | None
    fraction_aggregates_fresh: float | None
    mean_aggregate_age: float | None
    action_ages: dict[str, int]
    fraction_actions_on_time: float | None
    fraction_actions_zeroed: float | None
    observation_ages: dict[str, int]
    latency_ms: LatencySummary | None
    per_agent: dict[str, dict[str, int]]
    """Agent → its report's counters."""
    certificates_reported: dict[str, AgentCertificate]
