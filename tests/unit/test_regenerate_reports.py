"""reports/regenerate.py compares a rerun's rows with a report's: identical rows, rows whose
numbers moved by rounding, and rows that differ in a flag or are missing are told apart."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def regenerate() -> ModuleType:
    spec = importlib.util.spec_from_file_location("regenerate", ROOT / "reports" / "regenerate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["regenerate"] = module
    spec.loader.exec_module(module)
    return module


EVAL = ["controller", "seed", "condition_key", "trajectory", "flocking_error", "failure"]
SWEEP = ["controller", "seed", "latency_ms", "trajectory", "engine", "flocking_error", "failure"]


def write(folder: Path, columns: list[str], rows: list[list[object]]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "results.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        writer.writerows(rows)
    return folder


def test_identical_rounded_and_mismatched_rows_are_told_apart(regenerate: ModuleType, tmp_path: Path) -> None:
    report = write(
        tmp_path / "report", EVAL, [["m", 0, "N=4", 0, "0.5", "False"], ["m", 0, "N=4", 1, "0.25", "False"]]
    )
    same = write(tmp_path / "same", EVAL, [["m", 0, "N=4", 0, "0.5", "False"]])
    assert regenerate.compare(report, same) == (1, 1, 0.0, [])
    rounded = write(tmp_path / "rounded", EVAL, [["m", 0, "N=4", 1, "0.2500001", "False"]])
    compared, identical, largest, mismatched = regenerate.compare(report, rounded)
    assert (compared, identical, mismatched) == (1, 0, []) and largest == pytest.approx(4e-7)
    flipped = write(tmp_path / "flipped", EVAL, [["m", 0, "N=4", 1, "0.25", "True"]])
    assert regenerate.compare(report, flipped)[3] == [
        "('m', '0', 'N=4', '1'): failure is 'True', the report's 'False'"
    ]
    missing = write(tmp_path / "missing", EVAL, [["m", 0, "N=4", 2, "0.25", "False"]])
    assert regenerate.compare(report, missing)[3] == ["('m', '0', 'N=4', '2'): not in the report"]
    assert regenerate.compare(report, write(tmp_path / "empty", EVAL, []))[3] == ["the rerun wrote no rows"]


def test_a_sweep_row_is_named_by_its_grid_coordinates(regenerate: ModuleType, tmp_path: Path) -> None:
    # two rows that differ only in latency: a key of controller, seed and trajectory would mix them
    rows = [["m", 0, "0.0", 0, "batched", "0.5", "False"], ["m", 0, "30.0", 0, "batched", "0.7", "False"]]
    report = write(tmp_path / "report", SWEEP, rows)
    assert regenerate.compare(report, write(tmp_path / "rerun", SWEEP, rows[::-1])) == (2, 2, 0.0, [])


def test_a_campaign_path_without_the_campaign_is_the_shipped_arm(regenerate: ModuleType) -> None:
    pattern = "runs/nowhere/flocking_sggnn_tight_seed*/model.safetensors"
    assert [p.name for p in regenerate.campaign_models(pattern)] == [
        "flocking_tight_sggnn.safetensors",
        "flocking_tight_sggnn_seed1.safetensors",
        "flocking_tight_sggnn_seed2.safetensors",
    ]
    assert regenerate.campaign_models("runs/nowhere/unknown_arm_seed0/model.safetensors") == []


def test_columns_added_since_the_report_are_named_and_left_out(
    regenerate: ModuleType, tmp_path: Path
) -> None:
    report = write(tmp_path / "report", EVAL, [["m", 0, "N=4", 0, "0.5", "False"]])
    rerun = write(tmp_path / "rerun", [*EVAL, "arrived"], [["m", 0, "N=4", 0, "0.5", "False", "0.9"]])
    assert regenerate.new_columns(report, rerun) == ["arrived"]
    assert regenerate.compare(report, rerun) == (1, 1, 0.0, [])


def test_the_verdict_names_the_other_rows_only_when_there_are_some(regenerate: ModuleType) -> None:
    assert regenerate.verdict_line("r", 480, 480, 0.0, 0) == "r: 480 of 480 rows identical"
    assert regenerate.verdict_line("r", 96, 62, 8.7e-16, 0) == (
        "r: 62 of 96 rows identical; the others differ in no flag "
        "and in numbers by at most 8.7e-16 (relative)"
    )
    assert regenerate.verdict_line("r", 96, 90, 0.0, 2) == "r: 2 of 96 rows differ beyond their numbers"
    beyond = regenerate.verdict_line("r", 20, 11, 0.058, 0, 1e-4)
    assert beyond.endswith("(relative), more than the 0.0001 allowed")
    assert regenerate.verdict_line("r", 20, 11, 1e-5, 0, 1e-4).endswith("(relative)")


def test_a_report_made_before_a_default_changed_is_rerun_with_the_setting_it_was_made_with(
    regenerate: ModuleType,
) -> None:
    changes = [commit for commit, task, _ in regenerate.DEFAULTS_CHANGED if task == "motion"]
    assert len(changes) == 2
    before_both = regenerate.settings_made_with("motion", lambda commit: True)
    assert before_both == ["--set", "deadlock_release_s=0", "--set", "raster_shortest=false"]
    between = regenerate.settings_made_with("motion", lambda commit: commit == changes[1])
    assert between == ["--set", "raster_shortest=false"]
    assert regenerate.settings_made_with("motion", lambda commit: False) == []  # made after both
    assert regenerate.settings_made_with("flocking", lambda commit: True) == []  # another task's
    assert regenerate.written_before("")(changes[0]) is False  # never committed: today's code


def test_a_rerun_with_restored_settings_is_compared_under_the_reports_condition_names(
    regenerate: ModuleType, tmp_path: Path
) -> None:
    named = "custom: N=10, R=4 m, deadlock_release_s=0, raster_shortest=False"
    fields = ["deadlock_release_s", "raster_shortest"]
    assert regenerate.without_settings(named, fields) == "custom: N=10, R=4 m"
    assert regenerate.without_settings(named, ["raster_shortest"]).endswith("deadlock_release_s=0")
    assert regenerate.without_settings("custom: N=10, R=4 m", fields) == "custom: N=10, R=4 m"
    report = write(tmp_path / "report", EVAL, [["m", 0, "custom: N=10, R=4 m", 0, "0.5", "False"]])
    rerun = write(tmp_path / "rerun", EVAL, [["m", 0, named, 0, "0.5", "False"]])
    assert regenerate.compare(report, rerun, fields) == (1, 1, 0.0, [])
    assert regenerate.compare(report, rerun)[3] == [f"('m', '0', '{named}', '0'): not in the report"]
