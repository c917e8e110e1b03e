"""``swarm demo``: ``swarm run`` with the shipped sGGNN, 10 agents, 10 ms latency, 5 % drop.

The model travels inside the package (``swarm_runtime/assets``), so the demo also runs from a
plain ``pip install`` without the repository; it is the same file as
``models/flocking_sggnn.safetensors`` (a test keeps them equal), documented in models/README.md.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

SHIPPED_MODEL = Path(str(files("swarm_runtime") / "assets" / "flocking_sggnn.safetensors"))
"""The stable GGNN flocking controller trained with configs/flocking_sggnn.yaml."""
