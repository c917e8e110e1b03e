"""Dataset, training and DAgger on shrunk versions of the shipped configs."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from swarm_runtime.config import load_yaml_config
from swarm_runtime.model.weights import load_weights
from swarm_runtime.tasks import get_task
from swarm_runtime.train.config import TrainConfig
from swarm_runtime.train.dagger import DaggerTrainer
from swarm_runtime.train.dataset import DatasetConfig, ExpertDataset, generate_expert_dataset

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def shrunk(name: str, **changes: object) -> TrainConfig:
    """A shipped config with a 0.3 s horizon, 8 trajectories and tiny widths."""
    config = load_yaml_config(CONFIGS / name, TrainConfig)
    base = {
        "task_config": {"duration": 0.3},
        "dataset": {"trajectories": 8, "team_sizes": [3, 4], "split": [0.5, 0.25, 0.25], "seed": 1},
        "architecture": {**config.architecture.model_dump(), "ggnn_features": [6]},
        "epochs": 4,
        "batch_size": 2,
        "dagger_every": 2,
        "dagger_trajectories": None,
    }
    return config.replace(**{**base, **changes})


@pytest.mark.parametrize("name", sorted(p.name for p in CONFIGS.glob("*.yaml")))
def test_shipped_configs_load(name: str) -> None:
    config = load_yaml_config(CONFIGS / name, TrainConfig)
    # The paper's schedules: flocking 120 epochs, motion 200; DAgger every 20 in both.
    assert config.epochs == (200 if config.task == "motion" else 120) and config.dagger_every == 20
    assert (config.stability is not None) == ("sggnn" in name)
    if config.stability is not None:
        assert (config.stability.rho_plus, config.stability.rho_minus) == (1.0, 0.01)


def test_the_quick_try_config_is_the_shipped_sggnn_made_small() -> None:
    """configs/try/ (README's quick try) differs from the shipped sGGNN config only in sizes and in
    the initialization that lets Π certify within its 10 epochs."""
    shipped = load_yaml_config(CONFIGS / "flocking_sggnn.yaml", TrainConfig).model_dump()
    quick = load_yaml_config(CONFIGS / "try" / "flocking_sggnn.yaml", TrainConfig).model_dump()
    differ = {k for k in shipped if shipped[k] != quick[k]}
    assert differ == {"dataset", "epochs", "dagger_every", "epoch_trajectories", "ggnn_init_gain"}
    assert {k for k in shipped["dataset"] if shipped["dataset"][k] != quick["dataset"][k]} == {
        "trajectories",
        "team_sizes",
    }
    assert quick["epochs"] == 10 and quick["dataset"]["trajectories"] == 16


@pytest.mark.parametrize(
    ("plain", "stable"),
    [
        ("flocking_ggnn", "flocking_sggnn"),
        ("flocking_ggnn", "flocking_sggnn_tight"),
        ("flocking_laplacian_ggnn", "flocking_laplacian_sggnn"),
        ("flocking_laplacian_ggnn", "flocking_laplacian_sggnn_tight"),
        ("motion_ggnn", "motion_sggnn"),
        ("motion_ggnn", "motion_sggnn_tight"),
    ],
)
def test_the_arms_a_study_compares_differ_only_in_pi(plain: str, stable: str) -> None:
    # Equal arms (docs/training.md): the same initialization, data, schedule and selection rule.
    a, b = (load_yaml_config(CONFIGS / f"{name}.yaml", TrainConfig).model_dump() for name in (plain, stable))
    assert a.pop("stability") is None and b.pop("stability") is not None
    assert a == b


def test_dataset_is_deterministic_and_split(tmp_path: Path) -> None:
    task = get_task("flocking", get_task("flocking").config.replace(duration=0.2))
    config = DatasetConfig(trajectories=20, seed=3)
    a, b = generate_expert_dataset(task, config), generate_expert_dataset(task, config)
    for ga, gb in zip(a.groups, b.groups, strict=True):
        np.testing.assert_array_equal(ga.observations, gb.observations)
        np.testing.assert_array_equal(ga.split, gb.split)
    assert (a.count("train"), a.count("val"), a.count("test")) == (14, 2, 4)
    assert {g.num_agents for g in a.groups} <= {4, 6, 10, 12, 15}
    path = tmp_path / "d.npz"
    a.save(path)
    loaded = ExpertDataset.load(path)
    assert loaded.meta["config"]["seed"] == 3 and loaded.meta["task_config"]["duration"] == 0.2
    np.testing.assert_array_equal(loaded.groups[0].expert_actions, a.groups[0].expert_actions)
    raw = tmp_path / "raw.npz"  # DAgger's scratch copy: not compressed, read back alike
    a.save(raw, compress=False)
    assert raw.stat().st_size > path.stat().st_size
    for got, want in zip(ExpertDataset.load(raw).groups, a.groups, strict=True):
        np.testing.assert_array_equal(got.observations, want.observations)
        np.testing.assert_array_equal(got.origin, want.origin)
    other = generate_expert_dataset(task, config.replace(seed=4))
    assert not np.array_equal(other.groups[0].observations[:1], a.groups[0].observations[:1])


@pytest.mark.parametrize(
    ("change", "why"),
    [
        ({"g0.split": np.array(["train", "val"])}, "the split must give each of 3"),
        ({"g0.split": np.array(["train", "val", "nope"])}, "one of train, val, test"),
        ({"g0.observations": np.zeros(12, dtype=np.float32)}, "must be (B, T, N, ·)"),
        ({"g0.expert_actions": np.zeros((3, 2, 3, 2), dtype=np.float32)}, "disagree on"),
        ({"g0.origin": np.zeros(2, dtype=np.int64)}, None),  # an older file's: filled with zeros
        ({"g0.initial.positions": np.zeros((2, 3, 2))}, "'positions'"),
        ({"g0.positions": np.full((3, 0, 3, 2), 1.0)}, "disagree on"),
        ("nan", "finite floats"),
    ],
)
def test_a_dataset_whose_arrays_do_not_fit_is_refused_in_one_line(
    tmp_path: Path, change: dict[str, np.ndarray] | str, why: str | None
) -> None:
    task = get_task("flocking", get_task("flocking").config.replace(duration=0.1))
    path = tmp_path / "d.npz"
    generate_expert_dataset(task, DatasetConfig(trajectories=3, team_sizes=[3])).save(path, compress=False)
    with np.load(path) as data:
        arrays = dict(data.items())
    if change == "nan":
        arrays["g0.observations"] = arrays["g0.observations"].copy()
        arrays["g0.observations"][0, 0, 0, 0] = np.nan
    else:
        assert isinstance(change, dict)
        arrays.update(change)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)  # type: ignore[arg-type]
    if why is None:
        assert ExpertDataset.load(bad).groups[0].origin.tolist() == [0, 0, 0]
        return
    with pytest.raises(ValueError, match=r"not a swarm_runtime dataset \(group 0\)") as raised:
        ExpertDataset.load(bad)
    assert why in str(raised.value)


def test_not_a_dataset_is_reported(tmp_path: Path) -> None:
    junk = tmp_path / "x.npz"
    junk.write_text("nope")
    with pytest.raises(ValueError, match="not a swarm_runtime dataset"):
        ExpertDataset.load(junk)
    task = get_task("flocking", get_task("flocking").config.replace(duration=0.1))
    path = tmp_path / "d.npz"
    generate_expert_dataset(task, DatasetConfig(trajectories=3, team_sizes=[3])).save(path, compress=False)
    whole = path.read_bytes()
    member = whole.find(b"g0.observations.npy")  # damage that member's data, past its header
    damaged = tmp_path / "damaged.npz"
    damaged.write_bytes(whole[: member + 200] + bytes(64) + whole[member + 264 :])
    with pytest.raises(ValueError, match=r"not a swarm_runtime dataset.*CRC"):
        ExpertDataset.load(damaged)
    empty = tmp_path / "empty.npz"
    np.savez(empty, meta=np.array('{"task": "flocking"}'))
    with pytest.raises(ValueError, match="without trajectories"):
        ExpertDataset.load(empty)


@pytest.mark.parametrize(
    ("split", "missing"),
    [
        ((0.7, 0.1, 0.2), "no validation trajectories (2/0/1"),  # 3 trajectories: 0.3 rounds to 0
        ((0.0, 0.7, 0.3), "no training trajectories (0/2/1"),
        ((0.0, 0.0, 1.0), "no training and no validation trajectories"),
    ],
)
def test_training_refuses_a_dataset_without_training_or_validation_trajectories(
    tmp_path: Path, split: tuple[float, float, float], missing: str
) -> None:
    # with no validation trajectory every epoch's validation loss read 0 and the first eligible
    # epoch was exported without a word
    config = shrunk("flocking_ggnn.yaml", dataset={"trajectories": 3, "team_sizes": [3], "split": split})
    from swarm_runtime.train.dagger import DatasetUnfit

    with pytest.raises(DatasetUnfit, match=re.escape(missing)):
        DaggerTrainer(config, tmp_path, progress=False)
    one_each = config.replace(dataset={"trajectories": 3, "team_sizes": [3], "split": (0.34, 0.33, 0.33)})
    assert DaggerTrainer(one_each, tmp_path, progress=False).val_groups


@pytest.mark.parametrize("name", ["flocking_ggnn.yaml", "flocking_sggnn.yaml"])
def test_tiny_training_lowers_the_loss_and_dagger_grows_the_data(tmp_path: Path, name: str) -> None:
    # Six epochs are too few for Π to bring the default initialization inside δISS: start near it.
    gain = 0.05 if "sggnn" in name else 1.0
    trainer = DaggerTrainer(
        shrunk(name, epochs=6, dagger_every=3, ggnn_init_gain=gain), tmp_path, progress=False
    )
    start = trainer.training_size()
    weights = trainer.run()
    history = trainer.history
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    assert history[2]["dagger_added"] == start
    assert trainer.training_size() == 2 * start  # one DAgger round at epoch 3 (none after the last epoch)
    for f in (
        "model.safetensors",
        "certificate.json",
        "history.json",
        "training_curves.png",
        "checkpoint.pt",
    ):
        assert (tmp_path / f).is_file()
    saved = load_weights(tmp_path / "model.safetensors")
    assert saved.extra_metadata["certificate"]["layers"][0]["diss"] == pytest.approx(
        weights.extra_metadata["certificate"]["layers"][0]["diss"]
    )
    if "sggnn" in name:
        assert max(h["diss"][0] for h in history[1:]) < 1.0  # Π holds the layer inside the δISS region


def test_resume_gives_the_same_model_as_an_uninterrupted_run(tmp_path: Path) -> None:
    config = shrunk("flocking_ggnn.yaml", epochs=4, dagger_every=2)
    straight = DaggerTrainer(config, tmp_path / "straight", progress=False).run()
    interrupted = DaggerTrainer(config, tmp_path / "resumed", progress=False)
    for _ in range(3):  # stopped after epoch 3, past the DAgger round at epoch 2
        interrupted.train_epoch()
        if interrupted.epoch == 2:
            interrupted.dagger_round()
            interrupted._save_dagger_data()
        interrupted.save_checkpoint()
    resumed = DaggerTrainer(config, tmp_path / "resumed", progress=False)
    assert resumed.resume() and resumed.epoch == 3
    final = resumed.run()
    for name, value in straight.tensors.items():
        np.testing.assert_allclose(final.tensors[name], value, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="another training config"):
        DaggerTrainer(config.replace(seed=5), tmp_path / "resumed", progress=False).resume()


def test_dagger_subset_size(tmp_path: Path) -> None:
    trainer = DaggerTrainer(shrunk("flocking_ggnn.yaml", dagger_trajectories=2), tmp_path, progress=False)
    trainer.train_epoch()
    assert trainer.dagger_round() == 2


def test_an_epoch_budget_trains_on_that_many_trajectories_of_the_aggregated_set(tmp_path: Path) -> None:
    config = shrunk("flocking_ggnn.yaml", epochs=6, epoch_trajectories=3)
    trainer = DaggerTrainer(config, tmp_path / "budget", progress=False)
    trainer.run()
    used = [h["epoch_trajectories"] for h in trainer.history]
    sizes = [h["training_trajectories"] for h in trainer.history]
    assert used == [3] * 6
    assert sizes[0] == 4 and sizes[-1] > sizes[0]  # DAgger still grows the set it draws from
    full = DaggerTrainer(shrunk("flocking_ggnn.yaml", epochs=3), tmp_path / "full", progress=False)
    full.run()
    assert [h["epoch_trajectories"] for h in full.history] == [4, 4, 8]  # full passes; DAgger after epoch 2


def test_a_diverging_training_stops_with_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from swarm_runtime.cli import main

    config = shrunk("flocking_ggnn.yaml", optimizer={"learning_rate": 1e30, "betas": [0.9, 0.999]})
    path = tmp_path / "diverge.yaml"
    from swarm_runtime.config import dump_yaml_config

    path.write_text(dump_yaml_config(config))
    assert main(["train", "flocking", "--config", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert "training diverged at epoch" in err and len(err.splitlines()) == 1


def test_resume_extends_a_finished_run_when_only_epochs_grew(tmp_path: Path) -> None:
    from swarm_runtime.train.dagger import CheckpointError

    out = tmp_path / "extend"
    DaggerTrainer(shrunk("flocking_ggnn.yaml", epochs=2), out, progress=False).run()
    longer = DaggerTrainer(shrunk("flocking_ggnn.yaml", epochs=3), out, progress=False)
    assert longer.resume() and longer.epoch == 2
    longer.run()
    assert [h["epoch"] for h in longer.history] == [1, 2, 3]
    other = DaggerTrainer(shrunk("flocking_ggnn.yaml", epochs=3, batch_size=3), out, progress=False)
    with pytest.raises(CheckpointError, match="changed: batch_size"):
        other.resume()
    shorter = DaggerTrainer(shrunk("flocking_ggnn.yaml", epochs=1), out, progress=False)
    with pytest.raises(CheckpointError, match="beyond the config's 1 epochs"):
        shorter.resume()


def test_resume_refuses_another_dataset_and_takes_the_same_one(tmp_path: Path) -> None:
    from swarm_runtime.train.dagger import CheckpointError, task_from_config

    config = shrunk("flocking_ggnn.yaml", epochs=1)
    task = task_from_config(config)
    first = generate_expert_dataset(task, config.dataset)
    other = generate_expert_dataset(task, config.dataset.replace(seed=9))
    DaggerTrainer(config, tmp_path, dataset=first, progress=False).run()
    again = DaggerTrainer(config.replace(epochs=2), tmp_path, dataset=first, progress=False)
    assert again.resume()
    with pytest.raises(CheckpointError, match="another expert dataset"):
        DaggerTrainer(config.replace(epochs=2), tmp_path, dataset=other, progress=False).resume()
