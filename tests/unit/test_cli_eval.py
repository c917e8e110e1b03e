"""``swarm eval`` and ``swarm dataset`` / ``swarm train`` option handling through the entry point."""

from __future__ import annotations

import csv
import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from swarm_runtime.cli import main


@pytest.fixture(scope="module")
def two_models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("models")
    paths = (folder / "tiny_ggnn.safetensors", folder / "tiny_sggnn.safetensors")
    for seed, path in enumerate(paths):
        assert main(["model", "init", "--task", "flocking", "--seed", str(seed), "--out", str(path)]) == 0
    return paths


def test_eval_writes_every_promised_output(
    tmp_path: Path,
    two_models: tuple[Path, Path],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    out = tmp_path / "eval"
    args = [
        "eval",
        "flocking",
        "--model",
        str(two_models[0]),
        "--model",
        str(two_models[1]),
        "--agents",
        "3",
        "--agents",
        "4",
        "--range",
        "2",
        "--trajectories",
        "2",
        "--out",
        str(out),
        "--json",
        "--quiet",
    ]
    assert main([*args, "--measure-trajectories", "3", "--animate"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for f in (
        "results.csv",
        "summary.json",
        "report.md",
        "trajectories.png",
        "trajectories.gif",
        "boxplot_custom.png",
    ):
        assert (out / f).is_file(), f
    summary = json.loads((out / "summary.json").read_text())
    assert printed["results"] == summary["results"]
    entry = summary["results"]["tiny_sggnn"]["custom: N=3, R=2 m"]
    assert set(entry) >= {"flocking_error", "leader_error", "failure", "failure_kinds"}
    assert set(entry["flocking_error"]) >= {"median", "q1", "q3", "per_seed"}
    assert set(entry["failure"]) >= {"rate", "ci95", "per_seed"}
    assert set(summary["results"]) == {"expert", "tiny_ggnn", "tiny_sggnn"}
    # measured contraction and memory beside every model's certificate
    assert set(summary["dynamics"]) == {"tiny_ggnn", "tiny_sggnn"}
    assert "rate_per_step" in summary["dynamics"]["tiny_ggnn"][0]["contraction"]
    rows = (out / "results.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3 * 2 * 2  # header + controllers × conditions × trajectories
    report = (out / "report.md").read_text()
    assert "The paper's claims" in report and "boxplot_custom.png" in report
    # both untrained models are uncertified: no stable/unstable pair, claims not evaluated
    assert summary["roles"] == {"expert": "expert", "tiny_ggnn": "unstable", "tiny_sggnn": "unstable"}
    assert {c["verdict"] for c in summary["claims"]} == {"not evaluated"}
    # The same command again resumes from OUT/parts: no rollout runs, the same records come out.
    from swarm_runtime.evaluation import evaluate as sweep

    def no_rollout(*_: object) -> None:
        raise AssertionError("a finished part was recomputed")

    monkeypatch.setattr(sweep, "run_part", no_rollout)
    before = (out / "results.csv").read_text()
    assert main([*args, "--no-measure"]) == 0
    assert (out / "results.csv").read_text() == before
    assert len(list((out / "parts").glob("*.json"))) == 3 * 2  # controllers × conditions (one chunk each)


def test_files_with_one_name_are_seeds_of_one_model(
    tmp_path: Path, two_models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "seeds"
    common = ["--agents", "3", "--trajectories", "2", "--no-measure", "--quiet"]
    args = ["eval", "flocking", "--model", f"m={two_models[0]}", "--model", f"m={two_models[1]}", *common]
    assert main([*args, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    entry = summary["results"]["m"]["custom: N=3, R=4 m"]
    assert entry["seeds"] == 2 and len(entry["flocking_error"]["per_seed"]) == 2
    assert summary["models"]["m"] == [str(two_models[0]), str(two_models[1])]
    assert len(summary["certificates"]["m"]) == 2
    pattern = str(two_models[0].parent / "tiny_*.safetensors")
    glob_out = tmp_path / "glob"
    glob_args = ["eval", "flocking", "--model", f"m={pattern}", *common, "--out", str(glob_out)]
    assert main(glob_args) == 0
    written = json.loads((glob_out / "summary.json").read_text())
    assert written["models"]["m"] == sorted(str(p) for p in two_models)
    # The command as called, the glob quoted as one word: pasted into a shell it runs the same study.
    assert written["command"] == "swarm " + shlex.join(glob_args)
    assert shlex.split(written["command"])[1:] == glob_args


def test_metric_adds_a_column_of_the_results_to_the_summary_and_rejects_a_flag(
    tmp_path: Path, two_models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "metric"
    args = ["eval", "flocking", "--model", f"m={two_models[0]}", "--agents", "3", "--trajectories", "3"]
    args += ["--no-measure", "--quiet", "--out", str(out)]
    assert main([*args, "--metric", "min_distance"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    entry = summary["results"]["m"]["custom: N=3, R=4 m"]
    assert set(entry) >= {"flocking_error", "leader_error", "min_distance"}
    with (out / "results.csv").open() as f:
        ours = sorted(float(r["min_distance"]) for r in csv.DictReader(f) if r["controller"] == "m")
    assert entry["min_distance"]["median"] == pytest.approx(ours[1])
    assert "Δ min_distance (p)" in (out / "report.md").read_text()
    capsys.readouterr()
    # A flag (collision) and a run's coordinate (trajectory) are not metrics to take medians of.
    for wrong in ("collision", "trajectory", "nonsense"):
        assert main([*args, "--metric", wrong]) == 2
        error = capsys.readouterr().err
        assert f"--metric {wrong!r}" in error and "min_distance" in error and "collision," not in error


def test_eval_delayed_and_support_override_take_effect(tmp_path: Path, two_models: tuple[Path, Path]) -> None:
    def evaluate(out: Path, *extra: str) -> dict:  # type: ignore[type-arg]
        args = ["eval", "flocking", "--model", f"m={two_models[0]}", "--agents", "3", "--trajectories", "2"]
        assert main([*args, "--no-measure", "--out", str(out), "--quiet", *extra]) == 0
        return json.loads((out / "summary.json").read_text())  # type: ignore[no-any-return]

    plain = evaluate(tmp_path / "plain")
    changed = evaluate(tmp_path / "changed", "--delayed", "--support", "normalized_laplacian")
    assert changed["certificates"]["m"][0]["support"] == "normalized_laplacian"
    assert plain["certificates"]["m"][0]["support"] == "random_walk_laplacian"
    a = plain["results"]["m"]["custom: N=3, R=4 m"]["flocking_error"]["median"]
    b = changed["results"]["m"]["custom: N=3, R=4 m, delayed"]["flocking_error"]["median"]
    assert a != b  # same initial states (same condition index), another filter form and support


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--support", "banana"], "unknown support"),
        (["--agents", "1"], "agents.0: Input should be greater than or equal to 2"),
        (["--range", "-1"], "ranges.0: Input should be greater than 0"),
        (["--trajectories", "0"], "trajectories: Input should be greater than or equal to 1"),
        (["--measure-trajectories", "2"], "measure_trajectories must be at least 3, got 2"),
        (["--model", "NOT_A_MODEL"], "no such file"),
        (["--suite", "nonsense"], "unknown suite"),
        (["--model", "m=nothing_*.safetensors"], "no file matches"),
        (["--set", "max_acceleration"], "FIELD=VALUE"),
        (["--suite", "paper", "--set-only", "nowhere"], "unknown set 'nowhere'"),
        (["--workers", "0"], "workers must be at least 1 without a coordinator, got 0"),
        (["--set", "max_acceleration=-1"], "max_acceleration"),
        (["--set", "no_such_field=1"], "no_such_field"),
    ],
)
def test_eval_bad_options_give_one_line_errors(
    tmp_path: Path,
    extra: list[str],
    message: str,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # In-process (a subprocess per case cost seconds of imports each); the entry point as a
    # process is test_eval_rejects_a_file_that_is_not_a_model's.
    monkeypatch.chdir(tmp_path)
    try:
        code = main(["eval", "flocking", "--out", str(tmp_path / "x"), *extra])
    except SystemExit as exited:  # argparse's own refusals
        code = exited.code  # type: ignore[assignment]
    assert code == 2
    error = capsys.readouterr().err
    assert len(error.strip().splitlines()) == 1 and message in error


def test_eval_rejects_a_file_that_is_not_a_model(tmp_path: Path) -> None:
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "swarm_runtime.cli",
            "eval",
            "flocking",
            "--model",
            str(junk),
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_dataset_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d.npz"
    assert (
        main(["dataset", "flocking", "--out", str(out), "--trajectories", "5", "--agents", "3", "--quiet"])
        == 0
    )
    assert out.is_file() and "5 flocking expert trajectories" in capsys.readouterr().out


def test_dataset_rejects_teams_of_one(tmp_path: Path) -> None:
    assert main(["dataset", "flocking", "--out", str(tmp_path / "d.npz"), "--agents", "1", "--quiet"]) == 2


def test_train_rejects_a_bad_config(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("task: flocking\nepochs: 3\nlearning_rate_typo: 1\n")
    assert main(["train", "flocking", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2


def test_dataset_set_changes_the_task_and_train_refuses_a_dataset_of_another_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "d.npz"
    # six: the default split's 10 % must leave a validation trajectory
    args = ["dataset", "flocking", "--out", str(data), "--trajectories", "6", "--agents", "3", "--quiet"]
    assert main([*args, "--set", "max_acceleration=2.5"]) == 0
    from swarm_runtime.train.dataset import ExpertDataset

    assert ExpertDataset.load(data).meta["task_config"]["max_acceleration"] == 2.5
    config = tmp_path / "c.yaml"
    config.write_text("task: flocking\nepochs: 1\ndagger_every: 0\n")
    capsys.readouterr()
    train = ["train", "flocking", "--config", str(config), "--dataset", str(data), "--quiet"]
    assert main([*train, "--out", str(tmp_path / "o")]) == 2
    assert "max_acceleration: dataset 2.5, config 5.0" in capsys.readouterr().err
    config.write_text("task: flocking\ntask_config: {max_acceleration: 2.5}\nepochs: 1\ndagger_every: 0\n")
    assert main([*train, "--out", str(tmp_path / "o2")]) == 0
    assert main(["dataset", "flocking", "--out", str(data), "--set", "max_acceleration=-1", "--quiet"]) == 2


def test_a_dataset_without_validation_trajectories_is_noted_then_refused_by_train(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "d.npz"
    made = ["dataset", "flocking", "--out", str(data), "--agents", "3", "--set", "duration=0.2", "--quiet"]
    assert main([*made, "--trajectories", "3"]) == 0
    captured = capsys.readouterr()
    assert "(2/0/1 train/val/test)" in captured.out
    assert "note: no validation trajectories in this split" in captured.err
    config = tmp_path / "c.yaml"
    config.write_text("task: flocking\ntask_config: {duration: 0.2}\nepochs: 1\ndagger_every: 0\n")
    train = ["train", "flocking", "--config", str(config), "--dataset", str(data), "--quiet"]
    assert main([*train, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"{data}: the dataset holds no validation trajectories (2/0/1 train/val/test)" in err
    assert len(err.strip().splitlines()) == 1
    assert main([*made, "--trajectories", "6"]) == 0  # 4/1/1: no note, and it trains
    assert "note" not in capsys.readouterr().err
    assert main([*train, "--out", str(tmp_path / "o2")]) == 0


def test_eval_prints_only_the_claims_it_judged(
    tmp_path: Path, two_models: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["eval", "flocking", "--model", str(two_models[0]), "--model", str(two_models[1])]
    args += ["--agents", "3", "--trajectories", "1", "--measure-trajectories", "3", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "e")]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((tmp_path / "e" / "summary.json").read_text())
    skipped = [c for c in summary["claims"] if c["verdict"] == "not evaluated"]
    assert skipped  # a custom condition: none of the paper's sets ran
    assert "not evaluated" not in printed.replace("not evaluated here", "")
    assert f"({len(skipped)} paper claims not evaluated here: see the report)" in printed
    assert "(2 model files and the expert)" in printed  # the expert is no model file


def test_a_set_alone_has_the_initial_states_it_has_in_the_whole_suite(tmp_path: Path) -> None:
    def rows(out: Path, *extra: str) -> list[dict[str, str]]:
        argv = ["eval", "flocking", "--suite", "paper", *extra, "--trajectories", "1", "--no-measure"]
        assert main([*argv, "--quiet", "--out", str(out)]) == 0
        with (out / "results.csv").open() as handle:
            return list(csv.DictReader(handle))

    later = "communication range"  # not the suite's first set: its conditions' places change alone
    alone = rows(tmp_path / "alone", "--set-only", later)
    whole = [r for r in rows(tmp_path / "whole") if r["sweep"] == later]
    assert alone == whole and len(alone) > 1


def test_the_report_gives_each_seeds_validation_loss_where_its_file_records_one(
    tmp_path: Path, two_models: tuple[Path, Path]
) -> None:
    import dataclasses

    from swarm_runtime.model.weights import load_weights

    trained = tmp_path / "trained.safetensors"
    weights = load_weights(two_models[0])
    record = {**weights.extra_metadata, "training": {"selected_val_loss": 0.01234, "selected_epoch": 7}}
    dataclasses.replace(weights, extra_metadata=record).save(trained)
    out = tmp_path / "e"
    args = ["eval", "flocking", "--model", f"m={trained}", "--model", f"m={two_models[1]}", "--agents", "3"]
    assert main([*args, "--trajectories", "2", "--no-measure", "--quiet", "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["validation_losses"] == {"m": [0.01234, None]}
    rows = [line for line in (out / "report.md").read_text().splitlines() if line.startswith("| m |")]
    assert len(rows) == 2
    assert rows[0].split(" | ")[5] == "0.01234" and rows[1].split(" | ")[5] == "–"
