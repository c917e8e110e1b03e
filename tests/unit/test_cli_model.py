"""``swarm model init`` and ``swarm certify`` through the real entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from swarm_runtime.cli import main
from swarm_runtime.model.weights import load_weights


def test_model_init_writes_the_flocking_architecture(tmp_path: Path) -> None:
    out = tmp_path / "m.safetensors"
    assert main(["model", "init", "--task", "flocking", "--seed", "4", "--out", str(out)]) == 0
    weights = load_weights(out)
    cfg = weights.config
    assert (cfg.input_features, cfg.output_features, cfg.ggnn_features, cfg.taps) == (10, 2, [50], 2)
    assert cfg.support.value == "random_walk_laplacian"
    assert weights.tensors["ggnn.0.A"].shape == (3, 50, 50)
    assert weights.tensors["ggnn.0.B"].shape == (3, 128, 50)


def test_same_seed_same_model(tmp_path: Path) -> None:
    for name in ("a", "b"):
        main(
            [
                "model",
                "init",
                "--task",
                "flocking",
                "--seed",
                "1",
                "--out",
                str(tmp_path / f"{name}.safetensors"),
            ]
        )
    a, b = (load_weights(tmp_path / f"{n}.safetensors") for n in ("a", "b"))
    assert all((a.tensors[k] == b.tensors[k]).all() for k in a.tensors)


def test_certify_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m.safetensors"
    main(["model", "init", "--task", "flocking", "--out", str(out)])
    capsys.readouterr()
    assert main(["certify", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["layers"][0]["layer"] == 0 and summary["layers"][0]["S_norm"] == 7.0
    assert summary["diss"] is False  # an untrained model is far from δISS
    assert main(["certify", str(out), "--require", "diss"]) == 1


def test_certify_table_is_readable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m.safetensors"
    main(["model", "init", "--task", "flocking", "--out", str(out)])
    capsys.readouterr()
    assert main(["certify", str(out)]) == 0
    text = capsys.readouterr().out
    assert "random_walk_laplacian" in text and "δISS" in text
    assert main(["certify", str(out), "--require", "diss"]) == 1  # an untrained model is not certified


def test_certify_paper_shows_the_printed_theorems_beside_ours(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from swarm_runtime.stability.certificate import printed_certificate

    out = tmp_path / "m.safetensors"
    main(["model", "init", "--task", "flocking", "--out", str(out)])
    capsys.readouterr()
    assert main(["certify", str(out), "--json"]) == 0
    assert "paper_printed" not in json.loads(capsys.readouterr().out)  # only when asked
    assert main(["certify", str(out), "--json", "--paper"]) == 0
    summary = json.loads(capsys.readouterr().out)
    want = printed_certificate(load_weights(out))[0]
    assert summary["paper_printed"][0]["diss"] == pytest.approx(want.diss, rel=1e-12)
    assert summary["diss"] is False  # the verdict stays ours
    assert main(["certify", str(out), "--paper"]) == 0
    text = capsys.readouterr().out
    assert "printed" in text and "not a bound" in text and f"{want.diss:.4f}" in text


def test_certify_rejects_a_file_that_is_not_a_model(tmp_path: Path) -> None:
    junk = tmp_path / "notes.txt"
    junk.write_text("hello")
    proc = subprocess.run(
        [sys.executable, "-m", "swarm_runtime.cli", "certify", str(junk)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "error" in proc.stderr


def test_help_lists_subcommands() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarm_runtime.cli", "--help"], capture_output=True, text=True, check=True
    )
    for command in ("model", "certify", "demo"):
        assert command in proc.stdout


@pytest.mark.parametrize("command", ["sim", "agent", "run", "router", "eval", "train", "dataset", "demo"])
def test_every_subcommand_has_help(command: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarm_runtime.cli", command, "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0 and "usage:" in proc.stdout


def test_certify_measure_reports_contraction_and_memory(
    capsys: pytest.CaptureFixture[str],
) -> None:
    model = Path(__file__).resolve().parents[2] / "models" / "flocking_sggnn.safetensors"
    assert main(["certify", str(model), "--measure", "--measure-trajectories", "3"]) == 0
    out = capsys.readouterr().out
    assert "measured on 3 expert trajectories" in out and "contraction" in out and "memory" in out
    assert "(standard)" in out and "(tight)" in out  # the rate beside both bounds, not one


def test_a_model_made_for_another_task_is_refused_by_run_eval_and_sweep(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Both tasks take 10 features and give 2 outputs: only the file's record tells them apart.
    motion = tmp_path / "motion.safetensors"
    assert main(["model", "init", "--task", "motion", "--seed", "0", "--out", str(motion)]) == 0
    assert load_weights(motion).task == "motion"
    out = str(tmp_path / "o")
    refused = {
        "run": ["run", "--agents", "3", "--model", str(motion), "--steps", "2", "--out", out, "--quiet"],
        "eval": ["eval", "flocking", "--model", f"m={motion}", "--agents", "3", "--trajectories", "1",
                 "--no-measure", "--quiet", "--out", out],
        "sweep": ["sweep", "flocking", "--model", f"m={motion}", "--agents", "3", "--latency", "0ms",
                  "--drop", "0", "--trajectories", "1", "--quiet", "--out", out],
    }  # fmt: skip
    for command, argv in refused.items():
        capsys.readouterr()
        assert main(argv) == 2, command
        err = capsys.readouterr().err.strip()
        assert err.endswith(f"{motion}: the model was made for the motion task, not flocking"), (command, err)
        assert len(err.splitlines()) == 1
    assert not Path(out).exists()  # refused before anything ran
    shipped = Path(__file__).resolve().parents[2] / "models" / "flocking_sggnn.safetensors"
    assert load_weights(shipped).task == "flocking"  # a trained file: from its training config
    argv = ["run", "--task", "motion", "--agents", "3", "--model", str(shipped), "--steps", "2", "--out", out]
    assert main(argv) == 2
    assert "made for the flocking task, not motion" in capsys.readouterr().err


def test_a_model_that_records_no_task_runs_on_any_task_of_its_sizes() -> None:
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks import get_task, task_class

    bare = random_weights(get_task("flocking").default_architecture(), seed=0)
    assert bare.task is None
    task_class("flocking").check_weights(bare)
    task_class("motion").check_weights(bare)
    bare.extra_metadata["task"] = "motion"
    task_class("motion").check_weights(bare)
    with pytest.raises(ValueError, match="made for the motion task, not flocking"):
        task_class("flocking").check_weights(bare)
