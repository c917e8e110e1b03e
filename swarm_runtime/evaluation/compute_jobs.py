"""What a compute worker can compute: each kind of description and the function that runs it.

A compute job's ``config`` is a JSON description whose ``kind`` names its computation (an
evaluation's part, a batched sweep cell) and whose ``weights`` says whether it needs the round's
model; :func:`run_compute_job` runs it as a local evaluation or sweep would. One table, so that a
new kind of long job is one entry here and one module beside its command.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from swarm_runtime.evaluation.eval_jobs import EVAL_PART, run_described_part
from swarm_runtime.evaluation.sweep_jobs import SWEEP_CELL, run_described_cell
from swarm_runtime.model.weights import ModelWeights

Computation = Callable[
    [dict[str, Any], ModelWeights | None, bytes], tuple[dict[str, np.ndarray], dict[str, Any]]
]

COMPUTATIONS: dict[str, Computation] = {EVAL_PART: run_described_part, SWEEP_CELL: run_described_cell}
"""Description ``kind`` → the function that computes it (arrays and meta of its result)."""


def needs_weights(description: dict[str, Any]) -> bool:
    """Whether the described computation runs the round's model (the expert's parts do not)."""
    return bool(description.get("weights", True))


def run_compute_job(
    description: dict[str, Any], weights: ModelWeights | None, initial: bytes
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run a described computation; ValueError when its kind is none this worker knows."""
    computation = COMPUTATIONS.get(str(description.get("kind")))
    if computation is None:
        raise ValueError(
            f"no computation of kind {description.get('kind')!r} (known: {', '.join(COMPUTATIONS)})"
        )
    return computation(description, weights, initial)
