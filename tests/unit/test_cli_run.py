"""``swarm run`` option parsing and validation (no processes are started)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from swarm_runtime.cli import main
from swarm_runtime.cli.parsing import parse_duration_ms
from swarm_runtime.run_config import RunConfig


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


def test_help_shows_true_defaults_and_plain_percent(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "5 % packet drop" in text and "%%" not in text
    assert "run folder (default: runs/demo)" in text
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "run folder (default: runs/latest)" in " ".join(capsys.readouterr().out.split())


def test_the_old_mode_option_of_run_still_works_with_a_deprecation(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["run", "--mode", "realtime", "--model", "missing.safetensors"]) == 2
    err = capsys.readouterr().err
    assert "--mode is deprecated" in err and "use --clock" in err
    assert main(["run", "--mode", "realtime", "--clock", "lockstep", "--model", "missing.safetensors"]) == 2
    assert "disagree" in capsys.readouterr().err


def launched_with(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flags: list[str]
) -> tuple[RunConfig, dict[str, object]]:
    """What ``swarm run --agents 4 … FLAGS`` hands the launcher (the run itself is not started)."""
    import swarm_runtime.supervise.launcher as launcher

    class Captured(Exception):
        pass

    seen: list[tuple[RunConfig, dict[str, object]]] = []

    def capture(config: RunConfig, *args: object, **kwargs: object) -> None:
        seen.append((config, kwargs))
        raise Captured

    monkeypatch.setattr(launcher, "run_local", capture)
    model = tmp_path / "m.safetensors"
    main(["model", "init", "--task", "flocking", "--out", str(model)])
    with pytest.raises(Captured):
        main(["run", "--agents", "4", "--model", str(model), "--out", str(tmp_path / "run"), *flags])
    (launched,) = seen
    return launched


@pytest.mark.parametrize(("flag", "addressed"), [([], False), (["--routing", "addressed"], True)])
def test_the_routing_option_reaches_the_run_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flag: list[str], addressed: bool
) -> None:
    config, _ = launched_with(tmp_path, monkeypatch, flag)
    assert config.aggregate_routing.value == (flag[1] if flag else "auto")
    assert config.addressed == addressed  # auto: 4 agents are broadcast


@pytest.mark.parametrize(("flag", "spawn"), [([], False), (["--spawn-agents"], True)])
def test_spawn_agents_reaches_the_launcher(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flag: list[str], spawn: bool
) -> None:
    _, options = launched_with(tmp_path, monkeypatch, flag)
    assert options["spawn_agents"] is spawn
