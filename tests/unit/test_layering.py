"""Layers point down: agents never import torch; model, stability and tasks never import zenoh."""

from __future__ import annotations

import subprocess
import sys

import pytest


def imported_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_agent_process_never_imports_torch() -> None:
    modules = imported_after("import agent.main, swarm_runtime.runtime.agent_node")
    assert "torch" not in modules and "zenoh" in modules


def test_sim_server_never_imports_torch() -> None:
    assert "torch" not in imported_after("import sim_server.main, swarm_runtime.runtime.sim_node")


@pytest.mark.parametrize(
    "module",
    [
        "swarm_runtime.model.numpy_ggnn",
        "swarm_runtime.stability.certificate",
        "swarm_runtime.tasks.flocking",
        "swarm_runtime.model.torch_ggnn",
        "swarm_runtime.train.dagger",
    ],
)
def test_lower_layers_never_import_zenoh(module: str) -> None:
    assert "zenoh" not in imported_after(f"import {module}")
