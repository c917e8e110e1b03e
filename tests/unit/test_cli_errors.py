"""Mistakes users make get exit 2 and one line that names the field and the reason, no traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from swarm_runtime.cli import main

MODEL = Path(__file__).resolve().parents[2] / "models" / "flocking_sggnn.safetensors"
CONFIG = Path(__file__).resolve().parents[2] / "configs" / "flocking_sggnn.yaml"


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
        (["run", "--steps", "5"], "--model is required (or --hosts FILE, a host map with a run: section)"),
        (["run", "--model", str(MODEL), "--slowdown", "0"], "realtime_slowdown"),
        (["run", "--model", str(MODEL), "--drop-per-metre", "5"], "drop_per_metre"),
        (["run", "--model", str(MODEL), "--burst", "0.5", "0"], "leave_bad"),
        (["dataset", "flocking", "--out", "d.npz", "--agents", "0"], "team_sizes"),
        (["dataset", "flocking", "--out", "d.npz", "--trajectories", "0"], "trajectories"),
        (["dataset", "flocking", "--out", "d.npz", "--split", "0.5", "0.5", "0.5"], "split"),
        (["model", "init", "--task", "flocking", "--seed", "-1", "--out", "m.safetensors"], "--seed"),
        (["eval", "flocking", "--model", str(MODEL), "--threads", "0", "--out", "e"], "--threads"),
        (["train", "flocking", "--config", str(CONFIG), "--out", "t", "--threads", "0"], "--threads"),
        (["sweep", "flocking", "--model", str(MODEL), "--threads", "0", "--out", "s"], "--threads"),
        (["certify", "."], "is a folder"),
        (["router", "--listen", "nonsense"], "'nonsense' is not a Zenoh endpoint"),
        (["router", "--listen", "tcp/127.0.0.1:99999"], "a port 0 … 65535"),
        (
            ["run", "--model", str(MODEL), "--listen", "garbage"],
            "--listen: 'garbage' is not a Zenoh endpoint",
        ),
        (["run", "--model", str(MODEL), "--live", "99999"], "a port is 0 … 65535, got 99999"),
        (
            ["run", "--model", str(MODEL), "--keep-serving"],
            "--keep-serving serves the live view after the run",
        ),
        (["run", "--model", str(MODEL), "--seed", str(2**70)], "less than or equal to 9223372036854775807"),
        (
            ["run", "--model", str(MODEL), "--agents", "1000000"],
            "agents: Input should be less than or equal to",
        ),
        (["run", "--model", str(MODEL), "--out", "/etc/passwd/run"], "cannot write the run folder there"),
        (["run", "--model", str(MODEL), "--obs-drop", "2"], "drop: Input should be less than or equal to 1"),
        (["dataset", "flocking", "--out", "d.npz", "--agents", "1000000"], "team_sizes.0"),
        (["sweep", "flocking", "--model", str(MODEL), "--seed", "-1", "--out", "s"], "seed"),
        # the sweep's bounds are its spec's (SweepSpec), reported in one line by field
        (
            ["sweep", "flocking", "--model", str(MODEL), "--agents", "4", "1", "--out", "s"],
            "agents.1: Input should be greater than or equal to 2",
        ),
        (
            ["sweep", "flocking", "--model", str(MODEL), "--range", "-1", "--out", "s"],
            "ranges.0: Input should be greater than 0",
        ),
        (["run", "--model", str(MODEL), "--agents", "1"], "--agents must be at least 2, got 1"),
        *[
            (["train", "flocking", "--config", str(CONFIG), "--out", "t", "--set", setting], wanted)
            for setting, wanted in (
                ("optimizer.learning_rate=.inf", "optimizer.learning_rate: Input should be a finite number"),
                ("optimizer.betas=[2, -1]", "optimizer.betas.0"),
                ("architecture.ggnn_features=[0]", "architecture: ggnn_features.0"),
                ("architecture.taps=1000000", "architecture: taps"),
                ("dataset.trajectories=1000000000000", "dataset.trajectories"),
                ("dataset.team_sizes=[1000000]", "dataset.team_sizes.0"),
                ("threads=1000000", "threads: Input should be less than or equal to 256"),
            )
        ],
        (["train", "flocking", "--config", str(CONFIG), "--out", "t", "--threads", "1000000"], "threads"),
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
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks.flocking import paper_architecture

    wrong = tmp_path / "wrong.safetensors"
    random_weights(paper_architecture().replace(input_features=12), seed=0).save(wrong)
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


def start_alone(process: str, model: Path, folder: Path) -> subprocess.CompletedProcess[str]:
    """``python -m agent`` (as agent 0) or ``python -m sim_server`` on a 2-agent run of ``model``,
    pointed at port 1 of loopback, where nothing listens."""
    from swarm_runtime.config import dump_yaml_config
    from swarm_runtime.run_config import RunConfig

    config = RunConfig(run_id="x", task="flocking", agents=2, model=str(model), mode="lockstep")
    (folder / "run.yaml").write_text(dump_yaml_config(config))
    extra = ["--id", "0"] if process == "agent" else ["--out", str(folder / "out")]
    nowhere = ["--connect", "tcp/127.0.0.1:1"]
    return subprocess.run(
        [sys.executable, "-m", process, "--config", str(folder / "run.yaml"), *extra, *nowhere],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[2],
    )


@pytest.mark.parametrize("process", ["agent", "sim_server"])
def test_a_process_refuses_a_model_that_does_not_fit_the_task(process: str, tmp_path: Path) -> None:
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks.flocking import paper_architecture

    wrong = tmp_path / "wrong.safetensors"
    random_weights(paper_architecture().replace(output_features=3), seed=0).save(wrong)
    proc = start_alone(process, wrong, tmp_path)
    assert proc.returncode == 2
    assert "gives 3 outputs, the flocking task needs 2" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_realtime_says_once_that_the_machine_cannot_keep_up() -> None:
    from swarm_runtime.outputs.run_result import BEHIND_MIN_STEPS, StepTrace, behind_warning

    trace = StepTrace(visited=[], started=0.0)
    early = [trace.behind(missed=6, expected=12) for _ in range(BEHIND_MIN_STEPS - 1)]
    assert early == [None] * (BEHIND_MIN_STEPS - 1)  # too few steps for a verdict
    trace = StepTrace(visited=[], started=0.0)
    assert {trace.behind(missed=1, expected=12) for _ in range(60)} == {None}  # 8 %: fine
    verdicts = [trace.behind(missed=6, expected=12) for _ in range(60)]
    (fraction,) = [v for v in verdicts if v is not None]  # once, not every step after
    assert 0.2 < fraction < 0.5
    trace = StepTrace(visited=[], started=0.0)
    assert {trace.behind(missed=12, expected=60) for _ in range(100)} == {None}  # 20 %: the boundary
    err = behind_warning(fraction, 0.01, 100, 12, 1.0)
    assert "warning" in err and "--slowdown 4" in err and "10 ms tick" in err and "12 agents" in err


def test_threads_option_sets_torchs_thread_count() -> None:
    import torch

    from swarm_runtime.cli.common import set_torch_threads

    before = torch.get_num_threads()
    try:
        set_torch_threads(1)
        assert torch.get_num_threads() == 1
        set_torch_threads(None)  # no option: torch's own choice is left alone
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("process", ["agent", "sim_server"])
def test_a_process_with_no_router_to_reach_exits_3_in_one_line(process: str, tmp_path: Path) -> None:
    proc = start_alone(process, MODEL, tmp_path)
    assert proc.returncode == 3, proc.stderr
    assert "cannot open a Zenoh session on tcp/127.0.0.1:1" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_a_model_whose_metadata_is_not_json_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(str(MODEL), framework="np") as handle:
        metadata = dict(handle.metadata())
        tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118 - safe_open has no __iter__
    metadata["certificate"] = "{not json"
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata=metadata)
    line = one_line_error(capsys, ["run", "--model", str(bad), "--out", str(tmp_path / "run")])
    assert "metadata that is not JSON" in line
    assert not (tmp_path / "run" / "trajectory.npz").exists()


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["run", "--model", "m.safetensors", "--agent", "3"], "--agent: did you mean --agents?"),
        (["run", "--model", "m.safetensors", "--lantency=10ms"], "--lantency: did you mean --latency?"),
        (["certify", "m.safetensors", "--jsn"], "--jsn: did you mean --json?"),
        (["deploy", "plan", "h.yaml", "--out", "o", "--overwrit"], "--overwrit: did you mean --overwrite?"),
        (["certify", "m.safetensors", "--zzzz"], "unrecognized arguments: --zzzz"),
    ],
)
def test_no_flag_is_abbreviated_and_a_typo_gets_the_closest_flag(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exited:
        main(argv)
    assert exited.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert says in err and "error: unrecognized arguments" in err
    if "zzzz" in says:
        assert "did you mean" not in err  # nothing close: no guess


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--agents", "3", "--outage", "5:10:20"], "an outage for robot 5, but the team has 3 robots"),
        (["--agents", "3", "--steps", "50", "--outage", "1:60:5"], "from step 60, but the run has 50 steps"),
        (
            ["--agents", "3", "--seed", "-1"],
            "seed: Input should be greater than or equal to 0",
        ),  # was 8 s later
    ],
)
def test_an_outage_that_cannot_happen_or_a_negative_seed_is_refused_before_start_up(
    extra: list[str], says: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    model = Path(__file__).resolve().parents[2] / "models" / "flocking_sggnn.safetensors"
    code = main(["run", "--model", str(model), "--out", str(tmp_path), *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and says in err and len(err.splitlines()) == 1 and "Value error" not in err


@pytest.mark.parametrize(
    ("hostmap", "extra", "says"),
    [
        (None, [], "--hosts, --launcher-key, --zenoh-config need --collector zenoh"),
        ("plan", ["--collector", "zenoh", "--workers", "0"], "not a plan with daemons and workers"),
        ("far", ["--collector", "zenoh", "--workers", "0"], "the coordinator must run on the hub, a"),
        ("near", ["--collector", "zenoh", "--workers", "0", "--run-id", "other"], "not the plan's run id, r"),
        ("plan", ["--collector", "zenoh", "--listen", "tcp/127.0.0.1:1"], "drop --listen"),
        ("plan", ["--collector", "zenoh", "--workers", "1"], "--hosts PLAN needs --workers 0"),
        ("plan", ["--collector", "zenoh", "--workers", "0", "--launcher-key", "KEY", "--key-file", "c"],
         "drop --key-file, --launcher-key"),
        ("map", ["--collector", "zenoh"], "--hosts needs --listen ENDPOINT"),
        ("map", ["--collector", "zenoh", "--listen", "tcp/127.0.0.1:1"], "--hosts needs --listen ENDPOINT"),
        ("none", ["--collector", "zenoh", "--listen", "tcp/127.0.0.1:1", "--launcher-key", "KEY"],
         "no host names a worker"),
        ("local", ["--collector", "zenoh", "--listen", "tcp/127.0.0.1:1", "--launcher-key", "KEY",
                   "--workers", "2"], "local1 is the id of a local worker; rename it"),
        ("bad", ["--collector", "zenoh", "--listen", "tcp/127.0.0.1:1", "--launcher-key", "KEY"],
         "must run on exactly one host"),
    ],
)  # fmt: skip
def test_workers_on_hosts_are_checked_before_anything_starts(
    hostmap: str | None, extra: list[str], says: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    maps = {
        "map": "run_id: r\nhosts: [{name: a, address: 127.0.0.1, coordinator: true, workers: [a0]}]\n",
        "none": "run_id: r\nhosts: [{name: a, address: 127.0.0.1, sim: true, agents: [0]}]\nagents: 1\n",
        "local": "run_id: r\nhosts: [{name: a, address: 127.0.0.1, coordinator: true, workers: [local1]}]\n",
        "bad": "run_id: r\nagents: 2\nhosts: [{name: a, address: 127.0.0.1, sim: true, agents: [0]}]\n",
    }
    from swarm_runtime.comm.auth import Key, write_key_file

    write_key_file(tmp_path / "launcher.key", Key.generate())
    extra = [str(tmp_path / "launcher.key") if a == "KEY" else a for a in extra]
    path = tmp_path / "hosts.yaml"
    if hostmap == "plan":
        path.mkdir()
    elif hostmap in ("far", "near"):  # a plan whose coordinator runs on another host than the hub, or on it
        (path / "a").mkdir(parents=True)
        write_key_file(path / "a" / "launcher.msgkey", Key.generate())
        where = {"far": "b", "near": "a"}[hostmap]
        hosts = {
            name: {
                "router": "tls/127.0.0.1:1",
                "processes": ["coordinator"] * (name == where) + [f"worker-{name}0"],
            }
            for name in ("a", "b")
        }
        (path / "plan.json").write_text(json.dumps({"run_id": "r", "hub": "a", "hosts": hosts}))
    elif hostmap is not None:
        path.write_text(maps[hostmap])
    out = tmp_path / "e"
    argv = ["eval", "flocking", "--model", str(MODEL), "--out", str(out), "--quiet", "--hosts", str(path)]
    if hostmap is None:
        argv += ["--launcher-key", str(tmp_path / "launcher.key")]
    assert says in one_line_error(capsys, [*argv, *extra])
    assert not (out / "coordinator").exists()
