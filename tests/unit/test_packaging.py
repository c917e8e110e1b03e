"""A plain `pip install` (not editable): the demo model inside the package, and a demo that runs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_the_packaged_demo_model_is_the_shipped_one() -> None:
    from swarm_runtime.demo import SHIPPED_MODEL

    assert SHIPPED_MODEL.read_bytes() == (ROOT / "models" / "flocking_sggnn.safetensors").read_bytes()


def test_a_built_wheel_runs_the_demo_without_the_repository(tmp_path: Path) -> None:
    import shutil

    # A copy, so the build's own folders (build/, *.egg-info) never land in the working tree.
    source = tmp_path / "source"
    skip = shutil.ignore_patterns(".git", ".venv", "runs", "build", "*.egg-info", "__pycache__", ".*_cache")
    shutil.copytree(ROOT, source, ignore=skip)
    wheels = tmp_path / "wheels"
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheels),
            str(source),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if build.returncode != 0 and "No module named" in build.stderr:
        pytest.skip(f"cannot build a wheel here: {build.stderr.strip().splitlines()[-1]}")
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("swarm_runtime-*.whl")
    site = tmp_path / "site"
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert install.returncode == 0, install.stderr
    # Run from elsewhere with only the installed copy first on the path: the repository's
    # sources (and models/) are not what the demo finds.
    env = {**os.environ, "PYTHONPATH": str(site)}
    demo = subprocess.run(
        [
            sys.executable,
            "-m",
            "swarm_runtime.cli",
            "demo",
            "--agents",
            "3",
            "--steps",
            "20",
            "--quiet",
            "--out",
            str(tmp_path / "demo"),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert (tmp_path / "demo" / "metrics.json").is_file()
    probe = subprocess.run(
        [sys.executable, "-c", "import swarm_runtime, agent; print(swarm_runtime.__file__, agent.__file__)"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert all(path.startswith(str(site)) for path in probe.stdout.split())
