"""``swarm demo``: ``swarm run`` with the shipped sGGNN, 10 agents, 10 ms latency, 5 % drop.

The shipped model and the command that trained it are documented in models/README.md.
"""

from __future__ import annotations

from pathlib import Path

SHIPPED_MODEL = Path(__file__).resolve().parent.parent / "models" / "flocking_sggnn.safetensors"
"""The stable GGNN flocking controller trained with configs/flocking_sggnn.yaml."""
