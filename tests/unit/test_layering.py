"""Layers point down: agents never import torch; model, stability and tasks never import zenoh;
and the layout's rules (docs/architecture.md) hold: zenoh only in comm/ and nodes/, protocol/
without clock or network, no private imports, short command modules, one table of exit codes."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest


def imported_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_agent_process_never_imports_torch() -> None:
    modules = imported_after("import agent.main, swarm_runtime.nodes.agent")
    assert "torch" not in modules and "zenoh" in modules


def test_sim_server_never_imports_torch() -> None:
    modules = imported_after("import sim_server.main, swarm_runtime.nodes.sim")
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
        "swarm_runtime.train.coordinator",
        "swarm_runtime.protocol.agent",
        "swarm_runtime.protocol.sim",
        "swarm_runtime.protocol.sim_episode",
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
    modules = imported_after("import agent.main, swarm_runtime.nodes.agent")
    assert not modules & (SOLVERS - {"zenoh"})
    assert not modules & {"pettingzoo", "gymnasium", "swarm_runtime.envs"}
    # recording's libraries load only in an agent that records
    assert not modules & {"mcap", "zstandard", "lz4", "swarm_runtime.outputs.recording", "foxglove"}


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


# ---------------------------------------------------------------- the layout's rules (static)
ROOT = Path(__file__).resolve().parents[2]
LIBRARY = ROOT / "swarm_runtime"


def _modules() -> list[tuple[str, ast.Module]]:
    found = []
    for folder in ("swarm_runtime", "agent", "sim_server"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            found.append((path.relative_to(ROOT).as_posix(), ast.parse(path.read_text())))
    return found


def _imported(tree: ast.Module) -> set[str]:
    """Every module an import statement of ``tree`` names (also inside functions)."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def _names_a_module(imported: set[str], module: str) -> bool:
    return any(name == module or name.startswith(module + ".") for name in imported)


def test_zenoh_is_imported_only_by_comm_and_nodes() -> None:
    allowed = ("swarm_runtime/comm/", "swarm_runtime/nodes/")
    found = [path for path, tree in _modules() if _names_a_module(_imported(tree), "zenoh")]
    assert found and not [p for p in found if not p.startswith(allowed)], found


@pytest.mark.parametrize(
    "forbidden",
    ["time", "threading", "zenoh", "swarm_runtime.nodes", "swarm_runtime.outputs", "swarm_runtime.supervise"],
)
def test_protocol_rules_have_no_clock_thread_network_or_process(forbidden: str) -> None:
    rules = [(p, t) for p, t in _modules() if p.startswith("swarm_runtime/protocol/")]
    assert len(rules) >= 3
    assert not [p for p, t in rules if _names_a_module(_imported(t), forbidden)]


def test_the_rule_checker_sees_an_import_inside_a_function() -> None:
    tree = ast.parse("def f():\n    import time\n    from zenoh import Session\n")
    assert _names_a_module(_imported(tree), "time") and _names_a_module(_imported(tree), "zenoh")
    assert not _names_a_module(_imported(ast.parse("import timeit")), "time")


def test_no_module_imports_another_modules_private_names() -> None:
    found = []
    for path, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                ("swarm_runtime", "agent", "sim_server")
            ):
                found += [f"{path}: {node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
    assert not found, found


def test_every_command_module_registers_and_runs_and_stays_short() -> None:
    import importlib

    from swarm_runtime.cli.app import COMMANDS

    folder = LIBRARY / "cli"
    shared = {
        "__init__",
        "__main__",
        "app",
        "common",
        "coordination",
        "parsing",
        "links",
        "render",
        "worker_hosts",
    }
    command_files = {p.stem for p in folder.glob("*.py")} - shared
    assert command_files == {c.__name__.rsplit(".", 1)[1] for c in COMMANDS}  # none left out
    for name in command_files:
        module = importlib.import_module(f"swarm_runtime.cli.{name}")
        assert callable(module.register) and callable(module.run), name
        assert len((folder / f"{name}.py").read_text().splitlines()) < 300, name


LONG_FUNCTIONS = {
    "swarm_runtime/cli/eval.py": {"register", "run"},
    "swarm_runtime/cli/run.py": {"add_run_arguments"},
    "swarm_runtime/cli/sweep.py": {"run"},
    "swarm_runtime/deploy/plan.py": {"write_plan"},
    "swarm_runtime/evaluation/study.py": {"check_claim", "_report"},
    "swarm_runtime/evaluation/evaluate.py": {"run_evaluation"},
    "swarm_runtime/nodes/worker.py": {"run_worker"},
    "swarm_runtime/outputs/live_view.py": {"publish"},
    "swarm_runtime/plots.py": {"plot_sweep_heatmaps"},
    "swarm_runtime/protocol/agent.py": {"__init__"},
    "swarm_runtime/supervise/launcher.py": {"_run_in"},
    "swarm_runtime/tasks/_motion_expert.py": {"_solve_convex"},
    "swarm_runtime/tasks/flocking.py": {"_paper_claims"},
}
"""Functions over 80 lines that exist today: this list may only shrink (remove an entry when its
function is cut; the test fails on an entry that is no longer long, so that it is removed)."""


def test_no_function_is_over_80_lines_except_the_shrinking_allow_list() -> None:
    long: dict[str, set[str]] = {}
    for path, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                assert node.end_lineno is not None
                if node.end_lineno - node.lineno + 1 > 80:
                    long.setdefault(path, set()).add(node.name)
    assert long == LONG_FUNCTIONS


def test_integer_exit_codes_are_defined_only_in_exit_codes() -> None:
    """No second table: no ``EXIT_…`` constant, no ``sys.exit``/``SystemExit`` of a literal other
    than 0, outside ``swarm_runtime/exit_codes.py``."""
    found = []
    for path, tree in _modules():
        if path == "swarm_runtime/exit_codes.py":
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign | ast.AnnAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                found += [f"{path}: {t.id}" for t in targets if isinstance(t, ast.Name) and "EXIT" in t.id]
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute | ast.Name):
                called = node.func.attr if isinstance(node.func, ast.Attribute) else node.func.id
                literal = node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value != 0
                if (
                    called in {"exit", "_exit", "SystemExit"}
                    and literal
                    and isinstance(node.args[0].value, int)
                ):
                    found.append(f"{path}:{node.lineno}: {ast.unparse(node)}")
    assert not found, found


def test_inbox_kinds_are_the_enum_in_every_node() -> None:
    """Every subscription names its kind as ``EventKind.X`` and every test of a delivery's kind
    compares with one, so a misspelled kind is an AttributeError and a mypy error, not silence."""
    from swarm_runtime.protocol.events import EventKind

    def is_member(node: ast.expr) -> bool:
        return (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id == "EventKind"
            and node.attr in EventKind.__members__
        )

    bad, subscriptions = [], 0
    sinks = {"sink", "held_sink", "liveliness_sink"}
    for path, tree in _modules():
        if not path.startswith("swarm_runtime/nodes/"):
            continue
        for node in ast.walk(tree):
            calls = isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
            if calls and node.func.attr in sinks:
                subscriptions += 1
                if not (node.args and is_member(node.args[0])):
                    bad.append(f"{path}:{node.lineno}: {ast.unparse(node)}")
            tests_kind = isinstance(node, ast.Compare) and ast.unparse(node.left).endswith("delivery.kind")
            if tests_kind and not all(is_member(c) for c in node.comparators):
                bad.append(f"{path}:{node.lineno}: {ast.unparse(node)}")
    assert subscriptions >= 12 and not bad, bad


def _private_names(in_nodes: bool) -> set[str]:
    """Private methods and ``self._…`` attributes of the classes in ``swarm_runtime/nodes/``
    (``in_nodes``), or of every other library class."""
    names: set[str] = set()
    for path, tree in _modules():
        if path.startswith("swarm_runtime/nodes/") != in_nodes:
            continue
        for cls in (n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)):
            for node in ast.walk(cls):
                if isinstance(node, ast.FunctionDef) and node.name.startswith("_"):
                    names.add(node.name)
                if (
                    isinstance(node, ast.Attribute)
                    and isinstance(node.value, ast.Name)
                    and node.value.id == "self"
                    and node.attr.startswith("_")
                ):
                    names.add(node.attr)
    return {n for n in names if not n.startswith("__")}


def test_tests_use_nodes_through_their_public_methods_and_never_patch_a_nodes_time() -> None:
    """A node's rules are tested through its public methods (its clock injected), so a test that
    reaches a private attribute or patches ``time`` inside a node fails here. Names bound by an
    import (a module's private function), and private names other classes have too, are not
    told apart from a node's, so they are not checked."""
    private = _private_names(in_nodes=True) - _private_names(in_nodes=False)
    assert {"_on_reset", "_send_observations"} <= private  # the scan sees the nodes' privates
    found = []
    root = Path(__file__).resolve().parents[2]
    for path in sorted((root / "tests").rglob("*.py")):
        tree = ast.parse(path.read_text())
        imported = {
            (alias.asname or alias.name).split(".")[0]
            for node in ast.walk(tree)
            if isinstance(node, ast.Import | ast.ImportFrom)
            for alias in node.names
        }
        where = path.relative_to(root)
        for node in ast.walk(tree):
            owner = getattr(node, "value", None)
            exempt = isinstance(owner, ast.Name) and owner.id in imported | {"self"}
            if isinstance(node, ast.Attribute) and node.attr in private and not exempt:
                found.append(f"{where}:{node.lineno}: {ast.unparse(node)}")
            text = node.value if isinstance(node, ast.Constant) else None
            if isinstance(text, str) and text.startswith("swarm_runtime.nodes.") and ".time." in text:
                found.append(f"{where}:{node.lineno}: patches {text}")
    assert found == []
