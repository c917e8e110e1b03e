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
    modules = imported_after("import sim_server.main, swarm_runtime.runtime.sim_node")
    assert "torch" not in modules
    assert not modules & {"foxglove", "mcap"}  # only a sim that serves a live view or records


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


SOLVERS = {"torch", "zenoh", "ompl", "clarabel", "piqp", "cvxpy", "casadi"}


@pytest.mark.parametrize("name", __import__("swarm_runtime.tasks", fromlist=["task_names"]).task_names())
def test_a_tasks_class_loads_without_torch_zenoh_a_planner_or_a_solver(name: str) -> None:
    # agents read a task's config and class: its module may import the heavy parts only where used
    loaded = imported_after(f"import swarm_runtime.tasks as t; t.task_class({name!r}).config_type")
    assert not loaded & SOLVERS, loaded & SOLVERS


def test_the_agent_process_imports_no_planner_or_solver() -> None:
    modules = imported_after("import agent.main, swarm_runtime.runtime.agent_node")
    assert not modules & (SOLVERS - {"zenoh"})
    assert not modules & {"pettingzoo", "gymnasium", "swarm_runtime.envs"}
    # recording's libraries load only in an agent that records
    assert not modules & {"mcap", "zstandard", "lz4", "swarm_runtime.runtime.recording", "foxglove"}


def test_nothing_outside_tasks_names_a_task() -> None:
    """No string literal that is a task's name and no identifier that contains one, outside
    ``swarm_runtime/tasks/`` (the registry there is the one place that lists them)."""
    import io
    import tokenize
    from pathlib import Path

    from swarm_runtime.tasks import task_names

    root = Path(__file__).resolve().parents[2]
    files = [
        p
        for folder in ("swarm_runtime", "agent", "sim_server")
        for p in (root / folder).rglob("*.py")
        if "tasks" not in p.relative_to(root).parts
    ]
    found = []
    for path in files:
        for token in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
            for name in task_names():
                literal = token.type == tokenize.STRING and token.string.strip("'\"") == name
                if literal or (token.type == tokenize.NAME and name in token.string.lower()):
                    found.append(f"{path.relative_to(root)}:{token.start[0]}: {token.string}")
    assert not found, found
