"""Tasks: one file per task behind the :class:`~swarm_runtime.tasks.base.Task` base class.

A new task is its file plus one line in :data:`REGISTRY`; nothing else in the library names it.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from swarm_runtime.tasks.base import Task, TaskConfig

REGISTRY: dict[str, str] = {
    "flocking": "swarm_runtime.tasks.flocking:FlockingTask",
    "motion": "swarm_runtime.tasks.motion:MotionTask",
}
"""Task name → ``module:class``; imported when first used."""

DEFAULT_TASK = "flocking"
"""What a command runs when none is named (and whose shipped model ``swarm demo`` runs)."""


def task_names() -> list[str]:
    """Every registered task."""
    return list(REGISTRY)


def task_class(name: str) -> type[Task[Any, Any]]:
    """The class of task ``name`` (its module imported, nothing built)."""
    if name not in REGISTRY:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(REGISTRY)}")
    module, _, attribute = REGISTRY[name].partition(":")
    found: type[Task[Any, Any]] = getattr(import_module(module), attribute)
    return found


def task_config(name: str, overrides: dict[str, Any] | None = None) -> TaskConfig:
    """Task ``name``'s config with ``overrides``, validated by the task's own config model."""
    return task_class(name).config_type.model_validate(overrides or {})


def get_task(name: str, config: Any = None) -> Task[Any, Any]:
    """The task called ``name`` with its default config (or ``config``)."""
    cls = task_class(name)
    return cls(config if config is not None else cls.config_type.model_validate({}))


def task_with_overrides(name: str, overrides: dict[str, Any]) -> Task[Any, Any]:
    """The task ``name`` with some config fields changed, validated by the task's own config model."""
    return get_task(name, task_config(name, overrides))
