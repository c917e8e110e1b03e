"""The lines ``swarm run`` prints from a run's metrics and message statistics (README, "Reading the
output"): each figure from its field, and the lines that appear only when they have something to say."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from swarm_runtime import exit_codes
from swarm_runtime.outputs.run_stats import MessageStats, RunMetrics
from swarm_runtime.outputs.summary import print_run_summary

METRICS: dict[str, Any] = {
    "task": "flocking",
    "agents": 3,
    "mode": "lockstep",
    "status": "finished",
    "exit_code": 0,
    "last_step": 99,
    "flocking_error": 0.25,
    "leader_error": 0.5,
    "failure": False,
    "agents_lost": {},
    "agents_rejoined": {},
    "agents_silent": {},
    "certificate_reported": None,
    "timing": {
        "steps": 100,
        "planned_steps": 100,
        "seconds": 2.0,
        "steps_per_second": 50.0,
        "median_step_ms": 20.0,
        "wall_clock_period_ms": None,
        "overrun_steps": 0,
        "steps_with_missing_actions": 1,
        "fraction_steps_missing_actions": 0.01,
        "actions_missed": 2,
        "fraction_actions_missed": 0.0067,
    },
}
MESSAGES: dict[str, Any] = {
    "sim": {"aggregates_expected": 400, "aggregates_heard": 380, "invalid": 1, "actions_missed": 2},
    "agents_total": {
        "aggregates_dropped_emulated": 7,
        "aggregates_dropped_random": 7,
        "aggregates_missed": 5,
        "aggregates_late": 9,
        "aggregates_late_not_neighbour": 4,
        "invalid": 2,
    },
    "agents_reported": 3,
    "aggregate_delivery_ratio": 0.95,
    "aggregate_ages": {"0": 370, "1": 10, "none": 20},
    "fraction_aggregates_used": 0.95,
    "fraction_aggregates_fresh": 0.925,
    "mean_aggregate_age": 0.027,
    "action_ages": {"0": 300, "none": 0},
    "fraction_actions_on_time": 1.0,
    "fraction_actions_zeroed": 0.0,
    "observation_ages": {"0": 300, "none": 0},
    "latency_ms": {"median": 1.5, "p95": 3.25, "max": 4.0, "samples": 380},
    "per_agent": {str(i): {"actions_sent": 100} for i in range(3)},
    "certificates_reported": {str(i): {"diss_values": [0.5], "weights_sha256": "ab"} for i in range(3)},
}


def printed(capsys: pytest.CaptureFixture[str], code: int = exit_codes.OK, **changes: Any) -> list[str]:
    metrics, messages = copy.deepcopy(METRICS), copy.deepcopy(MESSAGES)
    for name, value in changes.items():
        target = messages if name in messages else metrics
        target[name] = value
    typed = RunMetrics.model_validate(metrics), MessageStats.model_validate(messages)
    print_run_summary(code, Path("runs/x"), *typed)
    return capsys.readouterr().out.splitlines()


def test_a_finished_run_prints_each_figure_from_its_field(capsys: pytest.CaptureFixture[str]) -> None:
    lines = printed(capsys)
    assert lines[0] == "flocking: 3 agent processes, lockstep, 100 steps in 2.0 s (50.0 steps/s)"
    assert lines[1] == "  flocking error J(v) 0.250, leader error e_f / e_s 0.500, failure False"
    assert lines[2] == (
        "  dropped (emulated) 7 (random 7), missed 5, late 9 (4 of them from non-neighbours), "
        "invalid 3, actions missed 2"
    )
    assert lines[3] == "  aggregates combined 95.0% (on time 92.5%); ages in steps {0: 370, 1: 10, none: 20}"
    assert lines[4] == "  aggregate latency median 1.50 ms, p95 3.25 ms"
    assert lines[5] == "  run folder: runs/x"  # no trajectory.png there: none is named
    assert len(lines) == 6  # nothing lost, nothing stale, lockstep on time: no further line


def test_the_plot_is_named_only_when_the_run_folder_has_it(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    typed = RunMetrics.model_validate(METRICS), MessageStats.model_validate(MESSAGES)
    print_run_summary(exit_codes.OK, tmp_path, *typed)
    assert capsys.readouterr().out.splitlines()[-1] == f"  run folder: {tmp_path}"
    (tmp_path / "trajectory.png").write_bytes(b"")
    print_run_summary(exit_codes.OK, tmp_path, *typed)
    last = capsys.readouterr().out.splitlines()[-1]
    assert last == f"  run folder: {tmp_path} (trajectory plot: {tmp_path / 'trajectory.png'})"


def test_fewer_reports_than_agents_are_named_before_the_counts(capsys: pytest.CaptureFixture[str]) -> None:
    lines = printed(capsys, agents_reported=2)
    assert lines[2] == "  agent reports: 2 of 3 (the agents' counts below are of those that reported)"
    assert lines[3].startswith("  dropped (emulated) 7")


def test_an_interrupted_or_failed_run_says_so_first(capsys: pytest.CaptureFixture[str]) -> None:
    lines = printed(
        capsys,
        code=exit_codes.TERMINATED,
        status="interrupted",
        timing={**METRICS["timing"], "steps": 40, "seconds": 1.0, "steps_per_second": 40.0},
    )
    assert lines[0].startswith("run FAILED: ") and "(exit code 143)" in lines[0]
    assert lines[1] == "  interrupted: 40 of 100 steps simulated and written"


def test_losses_rejoins_and_stale_readings_get_their_lines(capsys: pytest.CaptureFixture[str]) -> None:
    lines = printed(
        capsys,
        agents_lost={"2": 30},
        agents_rejoined={"2": 60},
        observation_ages={"0": 250, "1": 50, "none": 0},
    )
    assert "  agents lost (agent: step): {'2': 30}" in lines
    assert "  agents rejoined (agent: step): {'2': 60}" in lines
    assert "  sensing: readings used, by age in steps {0: 250, 1: 50}" in lines


def test_the_files_read_back_as_they_were_written(tmp_path: Path) -> None:
    metrics, messages = RunMetrics.model_validate(METRICS), MessageStats.model_validate(MESSAGES)
    assert metrics.task_metrics == {"flocking_error": 0.25, "leader_error": 0.5, "failure": False}
    (tmp_path / "metrics.json").write_text(metrics.to_json())
    (tmp_path / "messages.json").write_text(messages.to_json())
    # the task's metrics stay at the top level of the file, after the run's own fields, as before
    assert list(json.loads((tmp_path / "metrics.json").read_text())) == list(METRICS)
    assert RunMetrics.read(tmp_path / "metrics.json") == metrics
    assert MessageStats.read(tmp_path / "messages.json") == messages
    assert RunMetrics.read(tmp_path / "missing.json") is None
    (tmp_path / "bad.json").write_text('{"task": "flocking"}')
    assert RunMetrics.read(tmp_path / "bad.json") is None


def test_a_value_that_is_not_finite_is_written_as_null(tmp_path: Path) -> None:
    metrics = RunMetrics.model_validate({**METRICS, "flow_time": float("inf")})
    (tmp_path / "metrics.json").write_text(metrics.to_json())
    assert json.loads((tmp_path / "metrics.json").read_text())["flow_time"] is None
    read = RunMetrics.read(tmp_path / "metrics.json")
    assert read is not None and read.task_metrics["flow_time"] is None


def test_the_json_summary_is_one_object_with_both_files(capsys: pytest.CaptureFixture[str]) -> None:
    typed = RunMetrics.model_validate(METRICS), MessageStats.model_validate(MESSAGES)
    print_run_summary(exit_codes.OK, Path("runs/x"), *typed, json_output=True)
    (line,) = capsys.readouterr().out.splitlines()
    expected = {"exit_code": 0, "run_folder": "runs/x", "metrics": METRICS, "messages": MESSAGES}
    assert json.loads(line) == expected
