"""Mistakes users make get exit 2 and one line that names the field and the reason, no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarm_runtime.cli import main

MODEL = Path(__file__).resolve().parents[2] / "models" / "flocking_sggnn.safetensors"


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = int(exc.code or 0)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert "Traceback" not in "\n".join(err)
    return err[-1]


@pytest.mark.parametrize(
    ("argv", "wanted"),
    [
        (["run", "--model", str(MODEL), "--steps", "0"], "steps: Input should be greater than or equal to 1"),
        (["run", "--model", str(MODEL), "--slowdown", "0"], "realtime_slowdown"),
        (["run", "--model", str(MODEL), "--drop-per-metre", "5"], "drop_per_metre"),
        (["run", "--model", str(MODEL), "--burst", "0.5", "0"], "leave_bad"),
        (["dataset", "flocking", "--out", "d.npz", "--agents", "0"], "team_sizes"),
        (["dataset", "flocking", "--out", "d.npz", "--trajectories", "0"], "trajectories"),
        (["dataset", "flocking", "--out", "d.npz", "--split", "0.5", "0.5", "0.5"], "split"),
        (["model", "init", "--task", "flocking", "--seed", "-1", "--out", "m.safetensors"], "--seed"),
        (["certify", "."], "is a folder"),
        (["router", "--listen", "nonsense"], "Endpoints must be of the form"),
        (["router", "--listen", "tcp/127.0.0.1:1", "--zenoh-config", "missing.json5"], "no such file"),
    ],
)
def test_bad_options_say_what_is_wrong_in_one_line(
    argv: list[str],
    wanted: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    assert wanted in one_line_error(capsys, argv)


def test_run_refuses_a_file_as_out_and_a_model_that_does_not_fit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "afile"
    target.write_text("x")
    assert "is a file" in one_line_error(capsys, ["run", "--model", str(MODEL), "--out", str(target)])
    from swarm_runtime.model.config import flocking_default_architecture
    from swarm_runtime.model.weights import random_weights

    wrong = tmp_path / "wrong.safetensors"
    random_weights(flocking_default_architecture().replace(input_features=12), seed=0).save(wrong)
    line = one_line_error(capsys, ["run", "--model", str(wrong), "--out", str(tmp_path / "r")])
    assert "takes 12 input features, the flocking task gives 10" in line
    assert not (tmp_path / "r").exists()  # refused before anything started


def test_a_malformed_zenoh_config_is_named_with_its_position(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{bad json")
    line = one_line_error(capsys, ["router", "--listen", "tcp/127.0.0.1:1", "--zenoh-config", str(bad)])
    assert "bad.json5" in line and "line:column 1:1" in line


def test_train_config_mistakes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    typo = tmp_path / "typo.yaml"
    typo.write_text("task: flocking\ntask_config: {durationn: 1}\n")
    assert "task_config: durationn" in one_line_error(
        capsys, ["train", "flocking", "--config", str(typo), "--out", str(tmp_path / "o")]
    )
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")
    config = tmp_path / "c.yaml"
    config.write_text("task: flocking\nepochs: 2\n")
    line = one_line_error(
        capsys, ["train", "flocking", "--config", str(config), "--out", str(broken), "--resume"]
    )
    assert "not a checkpoint written by swarm train" in line
