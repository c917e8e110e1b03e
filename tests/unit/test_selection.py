"""Model selection by closed-loop performance or the last epoch, the loss's units, DAgger's cost.

Which epoch a training exports decides what every study measures: these tests hold both rules
(and that they differ where the scores say so), the certified-only rule of an sGGNN, that the
closed-loop score is the task's metrics of real rollouts, and the loss in the paper's raw units.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import load_weights
from swarm_runtime.train.dagger import DaggerTrainer, _tensorize
from swarm_runtime.train.dataset import initial_state_of
from swarm_runtime.train.policy import torch_policy_fn
from tests.unit.test_training import shrunk


def _scripted(trainer: DaggerTrainer, scores: dict[int, float]) -> list[int]:
    """Replace the closed-loop rollouts by a given score per epoch; returns the epochs scored."""
    scored: list[int] = []

    def score(val_loss: float) -> tuple[dict[str, float], tuple[float, ...]]:
        scored.append(trainer.epoch)
        return {"failure": scores[trainer.epoch]}, (scores[trainer.epoch], val_loss)

    trainer.closed_loop_score = score  # type: ignore[method-assign]
    return scored


@pytest.mark.parametrize("rule", ["closed_loop", "last"])
def test_each_rule_exports_its_epoch_and_both_candidates_are_kept(tmp_path: Path, rule: str) -> None:
    config = shrunk("flocking_ggnn.yaml", epochs=4, dagger_every=0, selection=rule, selection_every=1)
    trainer = DaggerTrainer(config, tmp_path, progress=False)
    _scripted(trainer, {1: 0.5, 2: 0.1, 3: 0.3, 4: 0.2})  # epoch 2 scores best, epoch 4 is last
    exported = trainer.run()
    closed, last = (load_weights(tmp_path / f"model_{n}.safetensors") for n in ("closed_loop", "last"))
    assert closed.extra_metadata["training"]["selected_epoch"] == 2
    assert last.extra_metadata["training"]["selected_epoch"] == 4
    assert closed.extra_metadata["training"]["selected_closed_loop"] == {"failure": 0.1}
    model = load_weights(tmp_path / "model.safetensors")
    chosen = closed if rule == "closed_loop" else last
    other = last if rule == "closed_loop" else closed
    assert model.extra_metadata["training"]["selection"] == rule
    assert all(np.array_equal(model.tensors[k], chosen.tensors[k]) for k in model.tensors)
    assert any(not np.array_equal(model.tensors[k], other.tensors[k]) for k in model.tensors)
    assert exported.extra_metadata["training"]["selected_epoch"] == (2 if rule == "closed_loop" else 4)
    assert [h["selected_epoch"] for h in trainer.history] == (
        [1, 2, 2, 2] if rule == "closed_loop" else [1, 2, 3, 4]
    )


def test_a_tie_on_the_task_s_metrics_goes_to_the_lower_validation_loss(tmp_path: Path) -> None:
    config = shrunk("flocking_ggnn.yaml", epochs=3, dagger_every=0, selection_every=1)
    trainer = DaggerTrainer(config, tmp_path, progress=False)
    _scripted(trainer, {1: 0.0, 2: 0.0, 3: 0.0})  # a tie on the task's metrics
    trainer.run()
    losses = {h["epoch"]: h["val_loss"] for h in trainer.history}
    assert trainer.candidates["closed_loop"]["epoch"] == min(losses, key=losses.__getitem__)


def test_only_certified_epochs_are_candidates_and_a_due_evaluation_waits_for_one(tmp_path: Path) -> None:
    config = shrunk("flocking_sggnn.yaml", epochs=6, dagger_every=0, selection_every=2)
    trainer = DaggerTrainer(config, tmp_path, progress=False)
    certified = {1: True, 2: False, 3: True, 4: True, 5: False, 6: False}
    trainer.eligible = lambda: certified[trainer.epoch]  # type: ignore[method-assign]
    scored = _scripted(trainer, {3: 0.2, 4: 0.4})
    trainer.run()
    assert scored == [3, 4]  # due at 2 (uncertified) → scored at 3; due at 4 → 4; due at 6: none certified
    model = load_weights(tmp_path / "model.safetensors")
    assert model.extra_metadata["training"]["selected_epoch"] == 3
    assert load_weights(tmp_path / "model_last.safetensors").extra_metadata["training"]["selected_epoch"] == 4
    assert [h["eligible"] for h in trainer.history] == [certified[e] for e in range(1, 7)]


def test_an_epoch_certified_only_before_the_first_evaluation_is_scored_at_export(tmp_path: Path) -> None:
    config = shrunk("flocking_sggnn.yaml", epochs=4, dagger_every=0, selection_every=2)
    trainer = DaggerTrainer(config, tmp_path, progress=False)
    trainer.eligible = lambda: trainer.epoch == 1  # type: ignore[method-assign]
    scored = _scripted(trainer, {4: 0.3})  # keyed by the epoch counter, at 4 when export scores
    trainer.run()
    assert scored == [4]  # scored once, at export, with epoch 1's weights
    assert load_weights(tmp_path / "model.safetensors").extra_metadata["training"]["selected_epoch"] == 1
    assert trainer.history[0]["closed_loop"] == {"failure": 0.3}


def test_no_certified_epoch_exports_nothing(tmp_path: Path) -> None:
    config = shrunk("flocking_sggnn.yaml", epochs=2, dagger_every=0)
    trainer = DaggerTrainer(config, tmp_path, progress=False)
    trainer.eligible = lambda: False  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="no epoch met the training's stability requirement"):
        trainer.run()
    assert not (tmp_path / "model.safetensors").exists()


def test_the_closed_loop_score_is_the_task_s_metrics_of_rollouts_from_the_validation_starts(
    tmp_path: Path,
) -> None:
    config = shrunk("flocking_ggnn.yaml", epochs=2, dagger_every=0, selection_every=1)
    trainer = DaggerTrainer(config, tmp_path, progress=False)
    trainer.run()
    record = trainer.history[-1]
    policy = GGNNPolicy.from_weights(load_weights(tmp_path / "model_last.safetensors"), dtype=torch.float32)
    records: list[dict[str, Any]] = []
    for group in trainer.val_groups:
        initial = initial_state_of(trainer.task, group)
        fn = torch_policy_fn(
            policy, config.architecture.support, config.filter_form, group.size, group.num_agents
        )
        records += trainer.task.metrics(trainer.task.rollout(initial, fn, record_expert=False))
    assert record["closed_loop"]["flocking_error"] == pytest.approx(
        np.mean([r["flocking_error"] for r in records]), rel=1e-9
    )
    assert record["closed_loop"]["failure"] == pytest.approx(np.mean([r["failure"] for r in records]))
    assert record["closed_loop_seconds"] > 0


def test_fresh_selection_starts_are_their_own_draw_and_reproducible(tmp_path: Path) -> None:
    config = shrunk("flocking_ggnn.yaml", selection_trajectories=5)
    a = DaggerTrainer(config, tmp_path / "a", progress=False).selection_starts
    b = DaggerTrainer(config, tmp_path / "b", progress=False).selection_starts
    assert sum(s.batch for s in a) == 5 and sorted({s.num_agents for s in a}) == [3, 4]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.positions, y.positions)
    val = DaggerTrainer(config.replace(selection_trajectories=None), tmp_path / "c", progress=False)
    assert sum(s.batch for s in val.selection_starts) == sum(g.size for g in val.val_groups)
    starts = {tuple(np.round(s.positions.reshape(-1), 6)) for s in a for s in [s.select(slice(0, 1))]}
    train = {tuple(np.round(g.positions[:1, 0].reshape(-1), 6)) for g in val.train_groups}
    assert not starts & train  # not the training set's starts


def test_the_loss_is_in_raw_action_units_unless_normalized(tmp_path: Path) -> None:
    raw = DaggerTrainer(shrunk("flocking_ggnn.yaml", normalize_loss=False), tmp_path / "r", progress=False)
    normalized = DaggerTrainer(
        shrunk("flocking_ggnn.yaml", normalize_loss=True), tmp_path / "n", progress=False
    )
    group = raw.train_groups[0]
    batch = _tensorize(group, raw.architecture.support, raw.task.communication_range)
    with torch.no_grad():
        a = float(raw._loss(batch, slice(None)))
        b = float(normalized._loss(batch, slice(None)))
    u_max = raw.architecture.max_output
    assert u_max == 5.0
    # The same initial weights, so normalized = raw / u_max²: Π weighs u_max² = 25 times more against it.
    assert a == pytest.approx(b * u_max**2, rel=1e-6)


def test_each_dagger_round_s_cost_is_in_the_history(tmp_path: Path) -> None:
    trainer = DaggerTrainer(shrunk("flocking_ggnn.yaml", epochs=4, dagger_every=2), tmp_path, progress=False)
    trainer.run()
    rounds = [h for h in trainer.history if "dagger_added" in h]
    assert [h["epoch"] for h in rounds] == [2]
    assert rounds[0]["dagger_seconds"] > 0 and "dagger_seconds" not in trainer.history[0]


def test_train_set_changes_nested_fields_validated_like_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from swarm_runtime.cli import main
    from swarm_runtime.config import load_yaml_config
    from swarm_runtime.train.config import TrainConfig

    config = "configs/flocking_sggnn.yaml"
    small = [
        "--set", "epochs=1",
        "--set", "dataset.trajectories=4",
        "--set", "dataset.team_sizes=[3]",
        "--set", "dataset.split=[0.5, 0.25, 0.25]",
        "--set", "task_config.duration=0.1",
        "--set", "architecture.ggnn_features=[4]",
        "--set", "stability.rho_plus=2.0",
        "--set", "ggnn_init_gain=0.05",  # one epoch: start inside δISS
    ]  # fmt: skip
    out = tmp_path / "o"
    assert main(["train", "flocking", "--config", config, "--out", str(out), "--quiet", *small]) == 0
    written = load_yaml_config(out / "config.yaml", TrainConfig)
    assert (
        written.epochs == 1 and written.dataset.team_sizes == [3] and written.task_config == {"duration": 0.1}
    )
    assert written.architecture.ggnn_features == [4] and written.stability is not None
    assert written.stability.rho_plus == 2.0 and written.stability.rho_minus == 0.01  # the rest kept
    printed = capsys.readouterr().out
    assert "epoch 1 of 1 (closed_loop)" in printed and "model_last.safetensors" in printed
    for bad, says in (
        ("epocs=3", "epocs"),
        ("epochs=0", "epochs"),
        ("epochs.count=3", "'epochs' is not a section"),
        ("stability.rho_plus=[1", "--set"),
    ):
        code = main(["train", "flocking", "--config", config, "--out", str(tmp_path / "x"), "--set", bad])
        err = capsys.readouterr().err.strip()
        assert code == 2 and says in err and len(err.splitlines()) == 1, (bad, err)
