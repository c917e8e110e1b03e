"""One registry of tasks, and the contract each registered task keeps (checked for every task)."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.tasks import (
    DEFAULT_TASK,
    REGISTRY,
    get_task,
    task_class,
    task_config,
    task_names,
    task_with_overrides,
)
from swarm_runtime.tasks.base import Scene, Task, TaskConfig

NAMES = task_names()


def test_the_default_task_is_registered_and_an_unknown_one_lists_the_known() -> None:
    assert DEFAULT_TASK in REGISTRY and list(REGISTRY) == NAMES
    with pytest.raises(ValueError, match=f"unknown task 'nope'; known tasks: {NAMES[0]}"):
        task_class("nope")


@pytest.mark.parametrize("name", NAMES)
def test_a_task_declares_what_processes_read_without_building_it(name: str) -> None:
    cls = task_class(name)
    assert issubclass(cls, Task) and cls.name == name
    assert issubclass(cls.config_type, TaskConfig)
    config = task_config(name)
    assert config.horizon_steps == round(config.duration / config.time_step) > 0
    task = get_task(name)
    assert (task.time_step, task.horizon_steps) == (config.time_step, config.horizon_steps)
    architecture = task.default_architecture()
    assert (architecture.input_features, architecture.output_features) == (
        cls.input_features,
        cls.output_features,
    )
    cls.check_io(architecture)  # the task's own architecture fits
    for wrong in ({"input_features": cls.input_features + 1}, {"output_features": cls.output_features + 1}):
        with pytest.raises(ValueError, match=name):
            cls.check_io(architecture.replace(**wrong))


@pytest.mark.parametrize("name", NAMES)
def test_overrides_are_validated_by_the_tasks_own_config(name: str) -> None:
    changed = task_with_overrides(name, {"communication_range": 2.5, "duration": 0.5})
    assert changed.communication_range == 2.5 and changed.horizon_steps == round(0.5 / changed.time_step)
    with pytest.raises(ValueError, match="no_such_field"):
        task_config(name, {"no_such_field": 1})


@pytest.mark.parametrize("name", NAMES)
def test_a_rollout_has_metrics_a_scene_and_a_summary_line(name: str) -> None:
    step = task_config(name).time_step
    task = task_with_overrides(name, {"duration": 5 * step})
    initial = task.sample_initial_states(4, 2, np.random.default_rng(0))
    rollout = task.rollout(initial, task.expert_policy())
    records = task.metrics(rollout)
    assert len(records) == 2 and set(task.headline_metrics) <= set(records[0])
    scene = task.scene(rollout.states, 1)
    assert isinstance(scene, Scene)
    assert scene.highlight is None or 0 <= scene.highlight < 4
    line = task.summary_line({**records[0], "failure": False})
    assert isinstance(line, str) and line
    if type(task).summary_line.__func__ is not Task.summary_line.__func__:  # type: ignore[attr-defined]
        return  # the task words its own line
    for name_, label in task.headline_metrics.items():
        assert f"{label.split(' [')[0]} {float(records[0][name_]):.3f}" in line
