"""``swarm demo``: ``swarm run`` with the shipped sGGNN, 10 agents, 10 ms latency, 5 % drop.

The demo runs the default task (:data:`swarm_runtime.tasks.DEFAULT_TASK`). Its model travels
inside the package (``swarm_runtime/assets/{task}_sggnn.safetensors``), so the demo also runs
from a plain ``pip install`` without the repository; it is the same file as
``models/{task}_sggnn.safetensors`` (a test keeps them equal), documented in models/README.md.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from swarm_runtime.tasks import DEFAULT_TASK

SHIPPED_MODEL = Path(str(files("swarm_runtime") / "assets" / f"{DEFAULT_TASK}_sggnn.safetensors"))
"""The default task's stable GGNN controller, trained with configs/{task}_sggnn.yaml."""
