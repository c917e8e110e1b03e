"""The retraining campaign's job list (models/campaign.py): every arm and seed, nothing dangling."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _campaign():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("campaign", ROOT / "models" / "campaign.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["campaign"] = module  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module


def test_every_arm_has_three_seeds_and_every_job_s_inputs_exist() -> None:
    campaign = _campaign()
    jobs = campaign.jobs()
    names = [j.name for j in jobs]
    assert len(names) == len(set(names))
    for arm in ("ggnn", "sggnn", "sggnn_tight", "laplacian_ggnn", "laplacian_sggnn", "laplacian_sggnn_tight"):
        assert {f"flocking_{arm}_seed{s}" for s in (0, 1, 2)} <= set(names)
    for arm in ("ggnn", "sggnn", "sggnn_tight"):
        assert {f"motion_{arm}_seed{s}" for s in (0, 1, 2)} <= set(names)
    for job in jobs:
        assert set(job.needs) <= set(names), job.name
        if "--config" in job.args:
            assert (ROOT / job.args[job.args.index("--config") + 1]).is_file(), job.name
        if "--dataset" in job.args:  # a training on a dataset waits for the job that makes it
            assert Path(job.args[job.args.index("--dataset") + 1]).name in job.needs


def test_list_shows_the_state_of_each_job(tmp_path: Path) -> None:
    (tmp_path / "flocking_ggnn_seed0").mkdir()
    (tmp_path / "flocking_ggnn_seed0" / "model.safetensors").write_bytes(b"")
    (tmp_path / "flocking_sggnn_seed0").mkdir()
    listed = subprocess.run(
        [sys.executable, str(ROOT / "models" / "campaign.py"), "--list", "--root", str(tmp_path)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "    done  flocking_ggnn_seed0:" in listed and " started  flocking_sggnn_seed0:" in listed
    assert "   to do  motion_ggnn_seed0:" in listed and "--resume" in listed


def test_a_training_whose_dataset_is_left_out_by_only_is_not_started(tmp_path: Path) -> None:
    ran = subprocess.run(
        [
            sys.executable,
            str(ROOT / "models" / "campaign.py"),
            "--only",
            "motion_ggnn_seed0",
            "--root",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ran.returncode == 1, ran.stdout + ran.stderr
    assert "not started motion_ggnn_seed0: needs motion_data_d15.npz first" in ran.stdout
    assert not (tmp_path / "motion_ggnn_seed0").exists()
