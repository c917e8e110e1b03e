"""Tasks: one file per task behind the :class:`~swarm_runtime.tasks.base.Task` base class."""

from __future__ import annotations

from typing import Any

from swarm_runtime.tasks.base import Task


def get_task(name: str, config: Any = None) -> Task[Any, Any]:
    """The task called ``name`` with its default config (or ``config``)."""
    if name == "flocking":
        from swarm_runtime.tasks.flocking import FlockingConfig, FlockingTask

        return FlockingTask(config if config is not None else FlockingConfig())
    raise ValueError(f"unknown task {name!r}; known tasks: flocking")


def task_with_overrides(name: str, overrides: dict[str, Any]) -> Task[Any, Any]:
    """The task ``name`` with some config fields changed, validated by the task's own config model."""
    default = get_task(name)
    return get_task(name, type(default.config).model_validate({**default.config.model_dump(), **overrides}))


TASK_NAMES = ("flocking",)
