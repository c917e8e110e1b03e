"""``swarm run`` option parsing and validation (no processes are started)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from swarm_runtime.cli import main, parse_duration_ms
from swarm_runtime.runtime.config import RunConfig


@pytest.mark.parametrize(
    ("text", "ms"), [("10ms", 10.0), ("0.01s", 10.0), ("2 ms", 2.0), ("5", 5.0), ("0", 0.0)]
)
def test_durations(text: str, ms: float) -> None:
    assert parse_duration_ms(text) == pytest.approx(ms)


@pytest.mark.parametrize("text", ["fast", "-1ms", "10 parsecs"])
def test_bad_durations(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        parse_duration_ms(text)


@pytest.mark.parametrize(
    "extra",
    [["--agents", "1"], ["--drop", "1.5"], ["--slowdown", "0.5"], ["--model", "missing.safetensors"]],
)
def test_bad_run_options_exit_2_before_starting_anything(tmp_path: Path, extra: list[str]) -> None:
    model = tmp_path / "m.safetensors"
    main(["model", "init", "--task", "flocking", "--out", str(model)])
    args = ["run", "--model", str(model), "--out", str(tmp_path / "run"), *extra]
    assert main(args) == 2
    assert not (tmp_path / "run").exists()


def test_run_config_rejects_unknown_fields_and_bad_run_ids() -> None:
    base = {"run_id": "ok", "task": "flocking", "agents": 3, "model": "m", "mode": "lockstep"}
    assert RunConfig(**base).steps is None
    with pytest.raises(ValueError):
        RunConfig(**{**base, "agentz": 3})
    with pytest.raises(ValueError, match="run id"):
        RunConfig(**{**base, "run_id": "has/slash"})
