"""``swarm sweep`` with the batched engine: grid, pairing, resumption, outputs, option errors."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from swarm_runtime.cli import main
from swarm_runtime.evaluation.sweep import Cell, SweepModel, SweepSpec, file_sha256
from swarm_runtime.model.weights import load_weights

GRID = [
    "--agents",
    "3",
    "--latency",
    "0ms",
    "30ms",
    "--drop",
    "0",
    "0.5",
    "--trajectories",
    "3",
    "--steps",
    "30",
]


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("sweep-models")
    paths = (folder / "a.safetensors", folder / "b.safetensors")
    for seed, path in enumerate(paths):
        assert main(["model", "init", "--task", "flocking", "--seed", str(seed), "--out", str(path)]) == 0
    return paths


def sweep(out: Path, models: tuple[Path, ...], *extra: str) -> int:
    args = ["sweep", "flocking", "--out", str(out), "--quiet", "--json"]
    for m in models:
        args += ["--model", str(m)]
    return main([*args, *GRID, *extra])


def test_the_grid_is_paired_resumable_and_written(
    tmp_path: Path, models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sweep"
    assert sweep(out, models) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["computed_cells"] == 8
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == 2 * 2 * 2 * 3
    for name in ("heatmap_failure_rate.png", "heatmap_flocking_error.png", "summary.json", "sweep.json"):
        assert (out / name).is_file()
    assert len(list((out / "cells").glob("*.json"))) == 8
    # 30 ms is 2 steps late: fewer aggregates on time, and a different trajectory than 0 ms
    cells = {(c["controller"], c["latency_ms"], c["drop"]): c for c in first["cells"]}
    assert cells[("a", 0.0, 0.0)]["fraction_aggregates_fresh"] == 1.0
    assert cells[("a", 30.0, 0.0)]["fraction_aggregates_fresh"] == 0.0
    assert cells[("a", 30.0, 0.0)]["mean_aggregate_age"] == pytest.approx(2.0)
    assert cells[("a", 0.0, 0.5)]["fraction_aggregates_fresh"] < 0.7
    assert cells[("a", 30.0, 0.0)]["flocking_error"] != cells[("a", 0.0, 0.0)]["flocking_error"]
    assert len(first["comparisons"]) == 4 and first["difference"] == {"a": "a", "b": "b"}
    assert all("mcnemar" in c["failure"] for c in first["comparisons"])  # one seed each: exact too

    # a rerun computes nothing and gives the same numbers; an extended grid computes only the new cells
    assert sweep(out, models) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["computed_cells"] == 0 and again["cells"] == first["cells"]
    assert sweep(out, models, "--drop", "0", "0.5", "0.2") == 0
    assert json.loads(capsys.readouterr().out)["computed_cells"] == 4


def test_the_same_model_twice_is_identical_cell_by_cell(
    tmp_path: Path, models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    twin = tmp_path / "twin.safetensors"
    twin.write_bytes(models[0].read_bytes())
    assert sweep(tmp_path / "out", (models[0], twin)) == 0
    summary = json.loads(capsys.readouterr().out)
    for comparison in summary["comparisons"]:
        assert comparison["flocking_error"]["median_difference"] == 0.0
        assert comparison["flocking_error"]["p"] is None and comparison["failure"]["p"] is None


def test_a_cell_key_follows_what_determines_the_result(models: tuple[Path, Path]) -> None:
    a = SweepModel(name="a", path=str(models[0]), sha256=file_sha256(models[0]))
    b = SweepModel(name="a", path=str(models[0]), sha256=file_sha256(models[1]))
    spec = SweepSpec(
        task="flocking", models=[a], agents=[3], ranges=[4.0], latency_ms=[0.0], drop=[0.0], trajectories=2
    )
    cell = Cell(a, 3, 4.0, 0.0, 0.0, 0.0)
    assert cell.key(spec) == Cell(a, 3, 4.0, 0.0, 0.0, 0.0).key(spec)
    assert cell.key(spec) != Cell(b, 3, 4.0, 0.0, 0.0, 0.0).key(spec)  # other weights
    assert cell.key(spec) != Cell(a, 3, 4.0, 10.0, 0.0, 0.0).key(spec)
    assert cell.key(spec) != cell.key(spec.replace(max_age_steps=1))
    assert cell.key(spec) != cell.key(spec.replace(engine="runtime"))
    assert cell.key(spec) == cell.key(spec.replace(latency_ms=[0.0, 5.0]))  # the grid around it may grow


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--drop", "1.5"], "drop"),
        (["--agents", "1"], "agents.0: Input should be greater than or equal to 2"),  # SweepSpec
        (["--workers", "0"], "--workers"),
        (["--burst", "0.1"], "--burst"),
        (["--reception", "-1"], "half_range_m"),
    ],
)
def test_bad_sweep_options_exit_2_with_one_line(
    tmp_path: Path,
    models: tuple[Path, Path],
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    message: str,
) -> None:
    assert sweep(tmp_path / "bad", models[:1], *extra) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "bad").exists()


def test_files_under_one_name_are_seeds_pooled_and_averaged_per_trajectory(
    tmp_path: Path, models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    third = tmp_path / "c.safetensors"
    assert main(["model", "init", "--task", "flocking", "--seed", "7", "--out", str(third)]) == 0
    capsys.readouterr()
    trained = load_weights(third)  # a file with a training record: its validation loss is reported
    record = {**trained.extra_metadata, "training": {"selected_val_loss": 0.5}}
    dataclasses.replace(trained, extra_metadata=record).save(third)
    out = tmp_path / "seeds"
    args = ["sweep", "flocking", "--out", str(out), "--quiet", "--json", *GRID]
    args += ["--model", f"pair={models[0]}", "--model", f"pair={models[1]}", "--model", f"one={third}"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["computed_cells"] == 3 * 4  # a cell per model file and condition
    with (out / "results.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert {(r["controller"], r["seed"]) for r in rows} == {("pair", "0"), ("pair", "1"), ("one", "0")}
    assert len(summary["certificates"]["pair"]["seeds"]) == 2
    assert summary["certificates"]["pair"]["validation_losses"] == [None, None]
    assert summary["certificates"]["one"]["validation_losses"] == [0.5]
    for cell in summary["cells"]:
        assert cell["seeds"] == (2 if cell["controller"] == "pair" else 1)
        mine = [
            r
            for r in rows
            if r["controller"] == cell["controller"]
            and float(r["latency_ms"]) == cell["latency_ms"]
            and float(r["drop"]) == cell["drop"]
        ]
        assert len(mine) == 3 * cell["seeds"]  # pooled: every seed's trajectories
        per_seed = [
            sum(r["failure"] == "True" for r in mine if r["seed"] == str(s)) / 3 for s in range(cell["seeds"])
        ]
        assert cell["failure_per_seed"] == pytest.approx(per_seed)
    # paired per trajectory: the mean over the seeds of each side, B − A
    for comparison in summary["comparisons"]:
        a, b = comparison["a"], comparison["b"]

        def per_trajectory(name: str, comparison: dict = comparison) -> list[float]:  # type: ignore[type-arg]
            values = []
            for t in range(3):
                picked = [
                    float(r["flocking_error"])
                    for r in rows
                    if r["controller"] == name
                    and r["trajectory"] == str(t)
                    and float(r["latency_ms"]) == comparison["latency_ms"]
                    and float(r["drop"]) == comparison["drop"]
                ]
                values.append(sum(picked) / len(picked))
            return values

        diffs = sorted(y - x for x, y in zip(per_trajectory(a), per_trajectory(b), strict=True))
        assert comparison["flocking_error"]["median_difference"] == pytest.approx(diffs[1])
        assert "mcnemar" not in comparison["failure"]  # one side has two seeds: the bootstrap only


def test_the_same_file_twice_under_one_name_is_refused(
    tmp_path: Path, models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["sweep", "flocking", "--out", str(tmp_path / "twice"), "--quiet", *GRID]
    assert main([*args, "--model", f"x={models[0]}", "--model", f"x={models[0]}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "same model file twice" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--zenoh-config", "z.json5"], "is for --engine runtime"),  # the batched engine computes here
        (["--transport", "tls"], "--transport is for --engine runtime's local runs"),
        (["--collector", "zenoh", "--transport", "tls"], "--transport is for --engine runtime's local runs"),
        (["--engine", "runtime", "--listen", "tcp/127.0.0.1:1"], "need --collector zenoh"),
        (["--engine", "runtime", "--key-file", "k.key"], "need --collector zenoh"),
        (
            ["--engine", "runtime", "--collector", "zenoh", "--transport", "tls"],
            "--transport is for --engine runtime's local runs",
        ),
        (["--engine", "runtime", "--collector", "zenoh", "--workers", "-1"], "at least 0"),
        (["--engine", "runtime", "--workers", "0"], "at least 1"),
        (["--engine", "runtime", "--collector", "zenoh", "--workers", "0"], "--workers 0 needs --listen"),
    ],
)
def test_coordinator_options_are_checked_before_anything_starts(
    tmp_path: Path,
    models: tuple[Path, Path],
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    message: str,
) -> None:
    args = ["sweep", "flocking", "--model", f"a={models[0]}", "--out", str(tmp_path / "o"), "--quiet", *GRID]
    assert main([*args, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o" / "coordinator").exists()


def test_degradation_compares_each_controllers_change_from_the_baseline_link(
    tmp_path: Path, models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "degradation"
    assert sweep(out, models) == 0
    summary = json.loads(capsys.readouterr().out)
    with (out / "results.csv").open() as handle:
        rows = list(csv.DictReader(handle))

    def values(name: str, latency: float, drop: float) -> list[float]:
        mine = [
            r
            for r in rows
            if r["controller"] == name and float(r["latency_ms"]) == latency and float(r["drop"]) == drop
        ]
        return [float(r["flocking_error"]) for r in sorted(mine, key=lambda r: int(r["trajectory"]))]

    degradation = summary["degradation"]
    # every condition but the baseline (0 ms, drop 0) of the 2 × 2 grid
    assert {(d["latency_ms"], d["drop"]) for d in degradation} == {(0.0, 0.5), (30.0, 0.0), (30.0, 0.5)}
    for d in degradation:
        assert d["baseline"] == {
            "latency_ms": 0.0,
            "jitter_ms": 0.0,
            "drop": 0.0,
            "sensing_latency_ms": 0.0,
            "actuation_latency_ms": 0.0,
        }
        changes = {
            name: [
                x - y
                for x, y in zip(values(name, d["latency_ms"], d["drop"]), values(name, 0.0, 0.0), strict=True)
            ]
            for name in ("a", "b")
        }
        change = d["flocking_error"]
        assert change["a_median_change"] == pytest.approx(sorted(changes["a"])[1])
        assert change["b_median_change"] == pytest.approx(sorted(changes["b"])[1])
        gap = sorted(y - x for x, y in zip(changes["a"], changes["b"], strict=True))[1]
        assert change["median_difference"] == pytest.approx(gap)
    assert any(abs(d["flocking_error"]["a_median_change"]) > 0 for d in degradation)  # delay does something


def test_the_difference_is_certified_minus_uncertified_whichever_is_listed_first() -> None:
    from types import SimpleNamespace

    from swarm_runtime.evaluation.sweep import comparison_pair

    def listed(*names: str) -> Any:
        return SimpleNamespace(controllers=lambda: {n: [] for n in names})

    certificates = {"sggnn": {"diss": True}, "ggnn": {"diss": False}}
    # (A, B) for B − A: the sign of every comparison and degradation in summary.json hangs on it
    assert comparison_pair(listed("ggnn", "sggnn"), certificates) == ("ggnn", "sggnn")
    assert comparison_pair(listed("sggnn", "ggnn"), certificates) == ("ggnn", "sggnn")
    both = {"a": {"diss": True}, "b": {"diss": True}}
    assert comparison_pair(listed("a", "b"), both) == ("a", "b")  # no such pair: second minus first
    assert comparison_pair(listed("a"), both) is None


def test_every_pair_of_three_controllers_is_compared_and_the_map_keeps_the_first_pair() -> None:
    from types import SimpleNamespace

    from swarm_runtime.evaluation.sweep import comparison_pairs

    def listed(*names: str) -> Any:
        return SimpleNamespace(controllers=lambda: {n: [] for n in names})

    certificates = {"ggnn": {"diss": False}, "sggnn": {"diss": True}, "tight": {"diss": True}}
    # a third arm against each of the others; certified minus uncertified, else later minus earlier
    assert comparison_pairs(listed("ggnn", "sggnn", "tight"), certificates) == [
        ("ggnn", "sggnn"),
        ("ggnn", "tight"),
        ("sggnn", "tight"),
    ]
    assert comparison_pairs(listed("tight", "ggnn", "sggnn"), certificates) == [
        ("ggnn", "tight"),
        ("tight", "sggnn"),
        ("ggnn", "sggnn"),
    ]
    assert comparison_pairs(listed("a"), certificates) == []


def test_a_sweep_of_three_controllers_reports_each_pair(
    tmp_path: Path, models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "three"
    args = ["sweep", "flocking", "--out", str(out), "--quiet", "--json"]
    for name, path in (("a", models[0]), ("b", models[1]), ("c", models[0])):
        args += ["--model", f"{name}={path}"]
    assert main([*args, *GRID]) == 0
    summary = json.loads(capsys.readouterr().out)
    pairs = {(c["a"], c["b"]) for c in summary["comparisons"]}
    assert pairs == {(d["a"], d["b"]) for d in summary["degradation"]} == {("a", "b"), ("a", "c"), ("b", "c")}
    assert summary["difference"] == {"a": "a", "b": "b"}
    # c is a's file: every one of their paired differences is zero
    same = [c for c in summary["comparisons"] if (c["a"], c["b"]) == ("a", "c")]
    assert same and all(c["flocking_error"]["median_difference"] == 0 for c in same)


def test_the_printed_degradation_says_which_degrades_less_and_when_no_test_can_tell(
    tmp_path: Path, models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "printed"
    args = ["sweep", "flocking", "--out", str(out), "--quiet", *GRID]
    for m in models:
        args += ["--model", str(m)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    rows = [line for line in printed.splitlines() if "degrades less" in line]
    assert len(rows) == 3  # the three conditions beside the baseline
    assert all(" of 3 trajectories" in line for line in rows)
    # three pairs allow p ≥ 0.25 at best: said once, with the size that could answer
    assert printed.count("warning: with 3 paired trajectories no test can reach p < 0.05") == 1
    assert "use --trajectories 6 or more" in printed
    assert (out / "heatmap_degradation_flocking_error.png").is_file()


@pytest.mark.parametrize(
    ("lower", "higher", "expected"),
    [
        (3, 1, "b degrades less on 3 of 4 trajectories, by 0.2 [0.1, 0.3]"),
        (1, 3, "a degrades less on 3 of 4 trajectories, by 0.2 [0.1, 0.3]"),
        (2, 2, "neither degrades less (2 of 4 trajectories each way)"),
    ],
)
def test_the_direction_names_the_controller_its_count_and_the_interval(
    lower: int, higher: int, expected: str
) -> None:
    from swarm_runtime.cli.sweep import direction

    sign = -1.0 if lower > higher else 1.0  # B − A: negative when B degrades less
    change = {
        "n": 4,
        "b_lower": lower,
        "b_higher": higher,
        "median_difference": sign * 0.2,
        "median_difference_ci95": sorted([sign * 0.3, sign * 0.1]),
    }
    assert direction(change, "a", "b") == expected


def test_the_degradation_map_puts_zero_only_where_the_baseline_lies() -> None:
    from swarm_runtime.evaluation.sweep import SweepModel, SweepSpec, _degradation_cells

    model = SweepModel(name="a", path="a.safetensors", sha256="0" * 64)
    spec = SweepSpec(
        task="flocking", models=[model], agents=[4], ranges=[4.0], latency_ms=[0.0, 30.0], drop=[0.0],
        trajectories=2,
    )  # fmt: skip

    def row(latency: float) -> dict[str, object]:
        change = {"a_median_change": 0.5, "b_median_change": 0.25, "median_difference": -0.25, "p": None}
        return {"agents": 4, "drop": 0.0, "latency_ms": latency, "a": "a", "b": "b", "flocking_error": change}

    # the baseline's page: its own cell is not a degradation row, and changes by 0
    cells, _ = _degradation_cells([row(30.0)], "flocking_error", spec)
    at_baseline = [c["change"]["median"] for c in cells if c["latency_ms"] == 0.0]
    assert at_baseline == [0.0, 0.0]
    # a page with robot delays: 0 ms is a degradation row itself, and keeps its change
    cells, _ = _degradation_cells([row(0.0), row(30.0)], "flocking_error", spec)
    assert sorted(c["change"]["median"] for c in cells if c["latency_ms"] == 0.0) == [0.25, 0.5]
