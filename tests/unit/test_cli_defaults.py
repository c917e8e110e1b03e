"""Every CLI option that sets a config field has that field's default: the CLI and a YAML file
that leaves the field out mean the same run."""

from __future__ import annotations

import argparse
from typing import Any

import pytest

from swarm_runtime.cli import build_parser
from swarm_runtime.comm.impairment import ImpairmentConfig, Outages
from swarm_runtime.evaluation.spec import EvaluationSpec
from swarm_runtime.evaluation.sweep import SweepSpec
from swarm_runtime.run_config import RunConfig

RUN_OPTIONS: dict[str, tuple[Any, str]] = {
    "seed": (RunConfig, "seed"),
    "steps": (RunConfig, "steps"),
    "slowdown": (RunConfig, "realtime_slowdown"),
    "max_age_steps": (RunConfig, "max_age_steps"),
    "routing": (RunConfig, "aggregate_routing"),
    "record_expert": (RunConfig, "record_expert"),
    "record": (RunConfig, "record"),
    "probe": (RunConfig, "probe"),
    "require_diss": (RunConfig, "require_diss"),
    "late_actions": (RunConfig, "late_actions"),
    "latency": (ImpairmentConfig, "latency_ms"),
    "jitter": (ImpairmentConfig, "jitter_ms"),
    "drop": (ImpairmentConfig, "drop"),
    "drop_per_metre": (ImpairmentConfig, "drop_per_metre"),
    "outage_rate": (Outages, "rate"),
    "outage_mean_steps": (Outages, "mean_steps"),
}
"""``swarm run`` option (its dest) → the config field it sets."""

SWEEP_OPTIONS: dict[str, tuple[Any, str]] = {
    "max_age_steps": (SweepSpec, "max_age_steps"),
    "seed": (SweepSpec, "seed"),
    "drop_per_metre": (ImpairmentConfig, "drop_per_metre"),
    "outage_rate": (Outages, "rate"),
    "outage_mean_steps": (Outages, "mean_steps"),
}

EVAL_OPTIONS: dict[str, tuple[Any, str]] = {
    "trajectories": (EvaluationSpec, "trajectories"),
    "seed": (EvaluationSpec, "seed"),
    "workers": (EvaluationSpec, "workers"),
    "measure_trajectories": (EvaluationSpec, "measure_trajectories"),
}


def command(name: str) -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    chosen: argparse.ArgumentParser = sub.choices[name]
    return chosen


def field_default(model: Any, field: str) -> Any:
    default = model.model_fields[field].get_default(call_default_factory=True)
    return getattr(default, "value", default)


def differences(name: str, table: dict[str, tuple[Any, str]]) -> dict[str, tuple[Any, Any]]:
    defaults = {a.dest: a.default for a in command(name)._actions}
    assert set(table) <= set(defaults), set(table) - set(defaults)
    return {
        dest: (defaults[dest], field_default(model, field))
        for dest, (model, field) in table.items()
        if defaults[dest] != field_default(model, field)
    }


@pytest.mark.parametrize(
    ("name", "table"), [("run", RUN_OPTIONS), ("sweep", SWEEP_OPTIONS), ("eval", EVAL_OPTIONS)]
)
def test_an_option_that_sets_a_config_field_has_its_default(name: str, table: dict[str, Any]) -> None:
    assert not differences(name, table)


def test_the_routing_choices_are_the_configs() -> None:
    from swarm_runtime.run_config import AggregateRouting

    routing = next(a for a in command("run")._actions if a.dest == "routing")
    assert set(routing.choices or ()) == {r.value for r in AggregateRouting}


def test_the_check_sees_an_option_whose_default_is_not_the_fields() -> None:
    # --seed (0) read against max_age_steps (5): the comparison is of values, not of names
    assert differences("run", {"seed": (RunConfig, "max_age_steps")}) == {"seed": (0, 5)}


def test_the_action_hold_option_is_the_configs_in_milliseconds() -> None:
    hold = next(a for a in command("run")._actions if a.dest == "action_hold")
    assert hold.default == field_default(RunConfig, "action_hold_s") * 1000.0


def test_no_plot_is_the_negation_of_the_plot_field() -> None:
    no_plot = next(a for a in command("run")._actions if a.dest == "no_plot")
    assert no_plot.default is (not field_default(RunConfig, "plot"))
