"""Writes on a full disk: the file there before is kept, nothing half-written is left (no torn file,
no temporary), for the run folder, a dataset, a checkpoint's model file and plain files.

A full disk is emulated by a writer that puts half its bytes down and then fails with ENOSPC, the
error a real one gives."""

from __future__ import annotations

import errno
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm_runtime.files import atomic_path, write_atomically


def full_disk(*args: Any, **kwargs: Any) -> None:
    raise OSError(errno.ENOSPC, "No space left on device")


def half_npz(file: Any, *args: Any, **arrays: Any) -> None:
    """np.savez on a full disk: the start of a zip goes down, then ENOSPC."""
    if isinstance(file, str | Path):
        Path(file).write_bytes(b"PK\x03\x04 half an archive")
    else:
        file.write(b"PK\x03\x04 half an archive")
    full_disk()


def test_an_atomic_write_that_fails_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "metrics.json"
    target.write_text("old")
    with pytest.raises(OSError, match="No space left"), atomic_path(target) as tmp:
        tmp.write_text("half of the new")
        full_disk()
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    with atomic_path(target) as tmp:  # the case that differs: it succeeds
        tmp.write_text("new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    with atomic_path(tmp_path / "plot.png", keep_suffix=True) as tmp:
        assert tmp.name == "plot.tmp.png"  # matplotlib reads the format from the suffix
        tmp.write_bytes(b"png")


def test_write_atomically_on_a_full_disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "config.yaml"
    target.write_text("old")

    def half(self: Path, data: str) -> None:
        with self.open("w") as handle:
            handle.write(data[: len(data) // 2])
        full_disk()

    monkeypatch.setattr(Path, "write_text", half)
    with pytest.raises(OSError, match="No space left"):
        write_atomically(target, "a new config")
    monkeypatch.undo()
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["config.yaml"]


def test_a_dataset_saved_on_a_full_disk_leaves_the_old_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from swarm_runtime.tasks import get_task
    from swarm_runtime.train.dataset import DatasetConfig, ExpertDataset, generate_expert_dataset

    task = get_task("flocking", get_task("flocking").config.replace(duration=0.1))
    path = tmp_path / "d.npz"
    dataset = generate_expert_dataset(task, DatasetConfig(trajectories=3, team_sizes=[3]))
    dataset.save(path)
    before = path.read_bytes()
    monkeypatch.setattr(np, "savez_compressed", half_npz)
    with pytest.raises(OSError, match="No space left"):
        dataset.save(path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["d.npz"]
    assert ExpertDataset.load(path).count() == 3


def test_a_model_file_saved_on_a_full_disk_leaves_the_old_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from swarm_runtime.model import weights as weights_module
    from swarm_runtime.model.weights import load_weights, random_weights
    from swarm_runtime.tasks.flocking import paper_architecture

    path = tmp_path / "m.safetensors"
    old = random_weights(paper_architecture(), seed=0)
    old.save(path)

    def half(arrays: Any, filename: str, metadata: Any = None) -> None:
        Path(filename).write_bytes(b"\0" * 100)
        full_disk()

    monkeypatch.setattr(weights_module, "save_file", half)
    with pytest.raises(OSError, match="No space left"):
        random_weights(paper_architecture(), seed=1).save(path)
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["m.safetensors"]
    assert load_weights(path).fingerprint() == old.fingerprint()


def test_a_run_folder_written_on_a_full_disk_keeps_what_was_complete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The trajectory fails to write: config.yaml (written before) is whole, no trajectory.npz nor
    its temporary exists, and nothing after it was started."""
    from swarm_runtime.comm.messages import MessageCounters
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.nodes.sim import initial_state, make_task
    from swarm_runtime.outputs import run_folder
    from swarm_runtime.outputs.run_result import StepTrace
    from swarm_runtime.protocol.sim_episode import SimEpisode
    from swarm_runtime.run_config import RunConfig, RunMode
    from swarm_runtime.tasks.flocking import paper_architecture

    model = tmp_path / "m.safetensors"
    random_weights(paper_architecture(), seed=0).save(model)
    config = RunConfig(
        run_id="disk", task="flocking", agents=3, model=str(model), mode=RunMode.LOCKSTEP, steps=2
    )
    task = make_task(config)
    state = initial_state(config, task)
    trace = StepTrace(visited=[state], started=0.0)
    for _ in range(2):
        obs = task.observations(state)
        control = np.zeros((1, 3, 2))
        nxt = task.step(state, control)
        none = np.full((1, 3), -1)
        alive = np.ones((1, 3), dtype=bool)
        graph = task.adjacency(state)
        trace.append(obs, graph, control, alive, ~alive, np.full((1, 3, 3), -1, dtype=np.int8), None, nxt,
                     0.01, none.astype(np.int16), np.zeros((1, 3), dtype=np.int64))  # fmt: skip
        state = nxt
    result = trace.result(planned=2, elapsed_s=0.02, period_s=None, actions_missed=0, observations_sent=6)
    episode = SimEpisode(0, range(3), MessageCounters(), "disk")
    out = tmp_path / "run"
    monkeypatch.setattr(run_folder.np, "savez_compressed", half_npz)
    with pytest.raises(OSError, match="No space left"):
        run_folder.write_run_folder(out, config, task, result, 0, episode, {})
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml"]
    assert "run_id: disk" in (out / "config.yaml").read_text()
    monkeypatch.undo()
    written = run_folder.write_run_folder(out, config, task, result, 0, episode, {})  # with space: whole
    assert written.metrics.last_step == 1
    assert sorted(p.name for p in out.iterdir()) == [
        "config.yaml", "messages.json", "metrics.json", "trajectory.npz", "trajectory.png"
    ]  # fmt: skip
