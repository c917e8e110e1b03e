"""Shared fixtures: small but real configs, shrunk from the shipped ones."""

from __future__ import annotations

import pytest

from swarm_runtime.model.config import ModelConfig
from swarm_runtime.tasks.flocking import paper_architecture


@pytest.fixture
def small_architecture() -> ModelConfig:
    """The flocking architecture shrunk to tiny widths (two GGNN layers to exercise stacking)."""
    return paper_architecture().replace(
        **{
            "encoder_hidden": [8],
            "encoder_output": 5,
            "ggnn_features": [6, 4],
            "output_filter_features": 7,
            "readout_hidden": [9],
        }
    )
