"""The DAgger training loop: imitation learning with periodic aggregation of on-policy data.

Every ``dagger_every`` epochs the learned policy is rolled out in closed loop
from the training trajectories' initial states, the expert labels every visited
state, and those trajectories join the training set (Ross et al., 2011).

Rollouts go through a :class:`RolloutCollector`, so collecting them in this
process (``LocalCollector``) or across sim-server and agent processes is a
choice of collector, not a change to the loop.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from swarm_runtime.config import dump_yaml_config
from swarm_runtime.files import atomic_path, write_atomically
from swarm_runtime.model.config import FilterForm, ModelConfig
from swarm_runtime.model.support import SupportKind, support_matrix
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.stability.certificate import certify
from swarm_runtime.stability.regularizer import layer_diss, stability_penalty
from swarm_runtime.tasks import task_with_overrides
from swarm_runtime.tasks.base import Task, WorldState
from swarm_runtime.train.config import TrainConfig
from swarm_runtime.train.dataset import (
    ExpertDataset,
    TrajectoryGroup,
    generate_expert_dataset,
    initial_state_of,
)
from swarm_runtime.train.feature_scaling import feature_statistics
from swarm_runtime.train.policy import torch_policy_fn

SELECTION_STREAM = 0x5E1EC7
"""Second word of the seed of fresh selection starts (the first is the dataset's seed)."""


def task_from_config(config: TrainConfig) -> Task[Any, Any]:
    """The task with the config's overrides applied (validated by the task's own config class)."""
    return task_with_overrides(config.task, config.task_config)


class RolloutCollector(Protocol):
    """Runs a policy from given initial states and returns expert-labelled trajectories."""

    def collect(
        self, weights: ModelWeights, starts: list[TrajectoryGroup], round_index: int
    ) -> list[TrajectoryGroup]:
        """One labelled trajectory per start, grouped like ``starts``."""
        ...


@dataclass
class LocalCollector:
    """DAgger rollouts in this process, batched per team size with the torch policy."""

    task: Task[Any, Any]
    form: FilterForm

    def collect(
        self, weights: ModelWeights, starts: list[TrajectoryGroup], round_index: int
    ) -> list[TrajectoryGroup]:
        policy = GGNNPolicy.from_weights(weights, dtype=torch.float32)
        out = []
        for group in starts:
            initial = initial_state_of(self.task, group)
            fn = torch_policy_fn(policy, weights.config.support, self.form, group.size, group.num_agents)
            rollout = self.task.rollout(initial, fn, record_expert=True)
            assert rollout.expert_actions is not None
            out.append(
                TrajectoryGroup(
                    observations=rollout.observations.astype(np.float32),
                    expert_actions=rollout.expert_actions.astype(np.float32),
                    positions=rollout.states.positions[:, :-1],
                    initial=group.initial,
                    split=np.array(["train"] * group.size),
                    origin=np.full(group.size, round_index, dtype=np.int64),
                )
            )
        return out


@dataclass
class _TensorGroup:
    features: torch.Tensor
    targets: torch.Tensor
    supports: torch.Tensor


def _tensorize(group: TrajectoryGroup, support: SupportKind, radius: float) -> _TensorGroup:
    from swarm_runtime.model.support import disk_adjacency

    supports = support_matrix(disk_adjacency(group.positions, radius), support).astype(np.float32)
    return _TensorGroup(
        features=torch.from_numpy(np.ascontiguousarray(group.observations)),
        targets=torch.from_numpy(np.ascontiguousarray(group.expert_actions)),
        supports=torch.from_numpy(supports),
    )


class TrainingDiverged(RuntimeError):
    """The training loss became NaN or infinite."""


class DatasetUnfit(ValueError):
    """The dataset cannot train a model: it holds no training or no validation trajectories."""


class CheckpointError(ValueError):
    """A checkpoint cannot be resumed (unreadable, or written by another config)."""


class DaggerTrainer:
    """Trains one model per :class:`TrainConfig`, writing everything into ``out``.

    Files: ``config.yaml``, ``checkpoint.pt`` (every epoch), ``dagger_data.npz``
    (after every DAgger round), ``history.json``, ``model_closed_loop.safetensors``
    and ``model_last.safetensors`` (the two selection rules' epochs, each with its
    certificate in the metadata), ``model.safetensors`` (the one ``selection`` names),
    its ``certificate.json`` and ``training_curves.png``.
    """

    def __init__(
        self,
        config: TrainConfig,
        out: Path,
        dataset: ExpertDataset | None = None,
        collector: RolloutCollector | None = None,
        progress: bool = True,
        command: str | None = None,
    ) -> None:
        self.config = config
        self.out = Path(out)
        self.task = task_from_config(config)
        architecture = config.architecture.apply(self.task.default_architecture())
        if config.feature_scaling != "none" or config.feature_clip is not None:
            architecture = architecture.replace(
                input_scaling=config.feature_scaling != "none", input_clip=config.feature_clip
            )
        self.architecture: ModelConfig = architecture
        self.collector = collector or LocalCollector(self.task, config.filter_form)
        self.progress = progress
        self.command = command
        torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        self.dataset = dataset if dataset is not None else generate_expert_dataset(self.task, config.dataset)
        self.dataset_fingerprint = self.dataset.fingerprint()
        self.train_groups = self.dataset.split("train")
        self.val_groups = self.dataset.split("val")
        # Without validation trajectories every epoch's validation loss would read 0 and the
        # first eligible epoch would be exported, silently.
        missing = self.dataset.missing_for_training()
        if missing:
            counts = "/".join(str(self.dataset.count(part)) for part in ("train", "val", "test"))
            raise DatasetUnfit(
                f"the dataset holds no {' and no '.join(missing)} trajectories ({counts} train/val/test): "
                "training fits the first and selects its epoch on the second; "
                "use more trajectories or other split fractions"
            )
        # The same initialization whatever the scaling: the statistics are data, not weights.
        self.policy = GGNNPolicy(self.architecture, seed=config.seed, ggnn_init_gain=config.ggnn_init_gain)
        if config.feature_scaling != "none":
            expert = [g.subset(g.origin == 0) for g in self.train_groups]
            self.policy.set_input_statistics(*feature_statistics(expert, config.feature_scaling))
        opt = config.optimizer
        trained = {name: p for name, p in self.policy.params.items() if p.requires_grad}
        ggnn = [p for name, p in trained.items() if name.startswith("ggnn__")]
        others = [p for name, p in trained.items() if not name.startswith("ggnn__")]
        groups: list[dict[str, Any]] = [
            {"params": others},
            {"params": ggnn, "lr": opt.ggnn_learning_rate or opt.learning_rate},
        ]
        self.optimizer = torch.optim.Adam(
            groups,
            lr=opt.learning_rate,
            betas=opt.betas,
        )
        self.selection_starts = self._selection_starts()
        self.history: list[dict[str, Any]] = []
        self.epoch = 0
        self.candidates: dict[str, dict[str, Any]] = {}
        """The epochs that may be exported, by rule ("closed_loop", "last"): {"epoch", "state",
        and for closed_loop "score"}; only eligible epochs (:meth:`eligible`)."""
        self.selection_due = False
        """A scheduled closed-loop evaluation waits for the next eligible epoch."""
        self.dagger_pending = False
        """The epoch is trained and its DAgger round not yet aggregated (saved in the checkpoint)."""
        self._cache: dict[int, list[_TensorGroup]] = {}
        self.last_round_seconds = 0.0

    # ------------------------------------------------------------------ data
    def _tensors(self, groups: list[TrajectoryGroup], key: int) -> list[_TensorGroup]:
        if key not in self._cache:
            radius = self.task.communication_range
            self._cache[key] = [_tensorize(g, self.architecture.support, radius) for g in groups]
        return self._cache[key]

    def training_size(self) -> int:
        return sum(g.size for g in self.train_groups)

    # ------------------------------------------------------------------ steps
    def _loss(self, batch: _TensorGroup, index: torch.Tensor | slice) -> torch.Tensor:
        pred = self.policy(batch.features[index], batch.supports[index], self.config.filter_form)
        error = pred - batch.targets[index]
        if self.config.normalize_loss:
            error = error / self.architecture.max_output
        return torch.mean(error**2)

    def train_epoch(self) -> dict[str, Any]:
        """One pass over the training set in shuffled same-team-size batches."""
        started = time.perf_counter()
        rng = np.random.default_rng([self.config.seed, self.epoch])
        tensors = self._tensors(self.train_groups, key=len(self.train_groups) * 1000 + self.training_size())
        sizes = [g.features.shape[0] for g in tensors]
        chosen = self._epoch_selection(rng, sizes)
        batches = []
        for gi, size in enumerate(sizes):
            order = rng.permutation(size)
            order = order[chosen[gi][order]]
            for s in range(0, len(order), self.config.batch_size):
                batches.append((gi, torch.from_numpy(order[s : s + self.config.batch_size])))
        rng.shuffle(batches)
        self.policy.train()
        total, weight, penalty_value = 0.0, 0, 0.0
        for gi, index in batches:
            loss = self._loss(tensors[gi], index)
            objective = loss
            if self.config.stability is not None:
                penalty = stability_penalty(self.policy, self.config.stability)
                objective = loss + penalty
                penalty_value = float(penalty.detach())
            if not torch.isfinite(objective):
                raise TrainingDiverged(
                    f"training diverged at epoch {self.epoch + 1}: the loss is {float(objective.detach())} "
                    "(lower the learning rate or the initial scale of the GGNN weights)"
                )
            self.optimizer.zero_grad()
            objective.backward()
            self.optimizer.step()
            total += float(loss.detach()) * len(index)
            weight += len(index)
        val = self.validation_loss()
        self.epoch += 1
        trained_s = time.perf_counter() - started
        diss = [float(v.detach()) for v in layer_diss(self.policy)]
        diss_tight = [float(v.detach()) for v in layer_diss(self.policy, bound="tight")]
        record = {
            "epoch": self.epoch,
            "train_loss": total / max(weight, 1),
            "val_loss": val,
            "penalty": penalty_value,
            "diss": diss,
            "diss_tight": diss_tight,
            "training_trajectories": self.training_size(),
            "epoch_trajectories": weight,
            "seconds": trained_s,
        }
        self._select(record, val)
        self.history.append(record)
        return record

    def _select(self, record: dict[str, Any], val: float) -> None:
        """Keep this epoch as a candidate where it is eligible: always as "last"; as "closed_loop"
        where a scheduled evaluation is due and its closed-loop score beats the best so far."""
        every = self.config.selection_every
        if self.epoch % every == 0 or self.epoch == self.config.epochs:
            self.selection_due = True
        eligible = self.eligible()
        record["eligible"] = eligible
        if eligible:
            state = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
            self.candidates["last"] = {"epoch": self.epoch, "state": state}
            if self.selection_due:
                started = time.perf_counter()
                means, score = self.closed_loop_score(val)
                record["closed_loop"] = means
                record["closed_loop_seconds"] = time.perf_counter() - started
                best = self.candidates.get("closed_loop")
                if best is None or score < tuple(best["score"]):
                    self.candidates["closed_loop"] = {
                        "epoch": self.epoch,
                        "state": state,
                        "score": list(score),
                    }
                self.selection_due = False
        chosen = self.candidates.get(self.config.selection)
        record["selected_epoch"] = chosen["epoch"] if chosen is not None else None

    # ------------------------------------------------------------------ selection
    def _selection_starts(self) -> list[WorldState]:
        """Initial states of the closed-loop selection rollouts, one batch per team size."""
        wanted = self.config.selection_trajectories
        if wanted is None:
            return [initial_state_of(self.task, g.subset(g.origin == 0)) for g in self.val_groups]
        sizes = sorted({g.num_agents for g in self.dataset.groups})
        # Their own stream: a function of the dataset's seed, apart from every stream that draws
        # the dataset's (or an evaluation's) initial states.
        rng = np.random.default_rng([self.config.dataset.seed, SELECTION_STREAM])
        counts = [wanted // len(sizes) + (1 if i < wanted % len(sizes) else 0) for i in range(len(sizes))]
        return [self.task.sample_initial_states(n, c, rng) for n, c in zip(sizes, counts, strict=True) if c]

    def closed_loop_score(self, val_loss: float) -> tuple[dict[str, float], tuple[float, ...]]:
        """Roll the current policy out from the selection starts (no expert labels) and score it:
        the means of the task's selection metrics, and the tuple compared (lower is better; the
        expert-imitation validation loss only breaks exact ties)."""
        records: list[dict[str, float | bool]] = []
        for initial in self.selection_starts:
            # The trainer's own policy (the rollout runs under no_grad and keeps its state apart).
            fn = torch_policy_fn(
                self.policy,
                self.architecture.support,
                self.config.filter_form,
                initial.batch,
                initial.num_agents,
            )
            records += self.task.metrics(self.task.rollout(initial, fn, record_expert=False))
        means: dict[str, float] = {}
        score: list[float] = []
        for name, direction in self.task.selection_metrics:
            values = np.array([float(r[name]) for r in records])
            mean = float(np.mean(values)) if np.all(np.isfinite(values)) else float("nan")
            means[name] = mean
            # A metric that is NaN (a run that blew up) ranks below every finite one.
            score.append(float("inf") if not np.isfinite(mean) else (mean if direction == "min" else -mean))
        return means, (*score, val_loss)

    def _epoch_selection(self, rng: np.random.Generator, sizes: list[int]) -> list[np.ndarray]:
        """Per group, which trajectories this epoch trains on (all, or ``epoch_trajectories`` of
        the aggregated set drawn uniformly without replacement)."""
        total = sum(sizes)
        wanted = self.config.epoch_trajectories
        keep = np.ones(total, dtype=bool)
        if wanted is not None and wanted < total:
            keep[:] = False
            keep[rng.permutation(total)[:wanted]] = True
        offsets = np.cumsum([0, *sizes])
        return [keep[offsets[i] : offsets[i + 1]] for i in range(len(sizes))]

    def _shown_bound(self) -> str:
        """The history entry of the bound the training penalizes (progress shows that one)."""
        stability = self.config.stability
        return "diss_tight" if stability is not None and stability.bound == "tight" else "diss"

    def eligible(self) -> bool:
        """Whether an epoch's weights may be exported: an sGGNN's must be certified δISS.

        Under Adam the hinge of Π keeps 𝒜_δ near 1 − |ε| but epoch-end values scatter
        around it, so both selection rules pick among the epochs that meet the requirement.
        """
        if self.config.stability is None:
            return True
        return bool(certify(self.weights()).diss)

    def validation_loss(self) -> float:
        """Expert-imitation MSE on the validation trajectories."""
        tensors = self._tensors(self.val_groups, key=-1)
        self.policy.eval()
        total, weight = 0.0, 0
        with torch.no_grad():
            for g in tensors:
                total += float(self._loss(g, slice(None))) * g.features.shape[0]
                weight += g.features.shape[0]
        return total / max(weight, 1)

    def _round_index(self) -> int:
        return self.epoch // max(self.config.dagger_every, 1)

    def dagger_round(self) -> int:
        """Roll out the current policy from the training starts, label with the expert, aggregate."""
        round_index = self._round_index()
        starts = [g.subset(g.origin == 0) for g in self.train_groups]
        wanted = self.config.dagger_trajectories
        total = sum(s.size for s in starts)
        if wanted is not None and wanted < total:
            rng = np.random.default_rng([self.config.seed, self.epoch, 1])
            chosen = rng.permutation(total)[:wanted]
            keep = np.zeros(total, dtype=bool)
            keep[chosen] = True
            offsets = np.cumsum([0] + [s.size for s in starts])
            starts = [s.subset(keep[offsets[i] : offsets[i + 1]]) for i, s in enumerate(starts)]
        if self.progress:
            print(
                f"DAgger round {round_index} (after epoch {self.epoch}): rolling out "
                f"{sum(s.size for s in starts)} starts, labelled by the expert",
                file=sys.stderr,
            )
        started = time.perf_counter()
        new = self.collector.collect(self.weights(), [s for s in starts if s.size > 0], round_index)
        self.last_round_seconds = time.perf_counter() - started
        if self.progress:
            print(
                f"DAgger round {round_index}: {sum(g.size for g in new)} trajectories added in "
                f"{self.last_round_seconds:.1f} s",
                file=sys.stderr,
            )
        by_size = {g.num_agents: g for g in new}
        self.train_groups = [
            g.extend(by_size[g.num_agents]) if g.num_agents in by_size else g for g in self.train_groups
        ]
        return sum(g.size for g in new)

    # ------------------------------------------------------------------ outputs
    def weights(self) -> ModelWeights:
        return self.policy.to_weights()

    def save_checkpoint(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.out / "checkpoint.pt") as tmp:
            torch.save(
                {
                    "epoch": self.epoch,
                    "model": self.policy.state_dict(),
                    "optimizer": self.optimizer.state_dict(),
                    "history": self.history,
                    "candidates": self.candidates,
                    "selection_due": self.selection_due,
                    "dagger_pending": self.dagger_pending,
                    "dataset": self.dataset_fingerprint,
                    "config": self.config.model_dump(mode="json"),
                },
                tmp,
            )

    def _save_dagger_data(self) -> None:
        data = ExpertDataset(task_name=self.task.name, meta=self.dataset.meta, groups=self.train_groups)
        data.save(self.out / "dagger_data.npz", compress=False)  # rewritten every round, read on --resume

    def resume(self) -> bool:
        """Continue from ``out/checkpoint.pt`` if present; returns whether it resumed."""
        path = self.out / "checkpoint.pt"
        if not path.is_file():
            return False
        try:
            # tensors and plain containers only: a checkpoint cannot run code when loaded
            state = torch.load(path, weights_only=True)
        except Exception:
            raise CheckpointError(f"{path}: not a checkpoint written by swarm train (corrupt?)") from None
        saved, wanted = dict(state["config"]), self.config.model_dump(mode="json")
        # More epochs extend a run (finished or not); any other change is another training.
        if {k: v for k, v in saved.items() if k != "epochs"} != {
            k: v for k, v in wanted.items() if k != "epochs"
        }:
            changed = sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))
            raise CheckpointError(
                f"{path} was written by another training config (changed: {', '.join(changed)}); "
                "only 'epochs' may grow on --resume: use another --out"
            )
        saved_dataset = state.get("dataset")  # absent in checkpoints written before it was recorded
        if saved_dataset is not None and saved_dataset != self.dataset_fingerprint:
            raise CheckpointError(
                f"{path} was trained on another expert dataset than this one (another --dataset, or "
                "one generated from another dataset config): resume with the dataset it started "
                "from, or use another --out"
            )
        if int(state["epoch"]) > self.config.epochs:
            raise CheckpointError(
                f"{path} is at epoch {state['epoch']}, beyond the config's {self.config.epochs} epochs"
            )
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.epoch = int(state["epoch"])
        self.history = list(state["history"])
        self.candidates = dict(state.get("candidates") or {})
        self.selection_due = bool(state.get("selection_due", False))
        dagger = self.out / "dagger_data.npz"
        if dagger.is_file():
            self.train_groups = ExpertDataset.load(dagger).groups
            self._cache.clear()
        self.dagger_pending = bool(state.get("dagger_pending", False))
        if self.dagger_pending and any(np.any(g.origin == self._round_index()) for g in self.train_groups):
            self.dagger_pending = False  # killed after the round's data was saved, before the checkpoint
        return True

    def run(self) -> ModelWeights:
        """Train to ``epochs`` (from a resumed epoch if any) and export the final model."""
        self.out.mkdir(parents=True, exist_ok=True)
        write_atomically(self.out / "config.yaml", dump_yaml_config(self.config))
        bar = tqdm(
            total=self.config.epochs,
            initial=self.epoch,
            desc="training",
            unit="epoch",
            disable=not self.progress,
        )
        while self.epoch < self.config.epochs or self.dagger_pending:
            trained = not self.dagger_pending
            if trained:
                self.train_epoch()
                every = self.config.dagger_every
                if every and self.epoch % every == 0 and self.epoch < self.config.epochs:
                    # Saved before the round: a trainer killed during it resumes with these very
                    # weights, so the trajectories a coordinator already stored are reused.
                    self.dagger_pending = True
                    self.save_checkpoint()
            record = self.history[-1]
            if self.dagger_pending:
                record["dagger_added"] = self.dagger_round()
                record["dagger_seconds"] = self.last_round_seconds
                self._save_dagger_data()
                self.dagger_pending = False
            self.save_checkpoint()
            bar.update(1 if trained else 0)
            bar.set_postfix(
                loss=f"{record['train_loss']:.4f}",
                val=f"{record['val_loss']:.4f}",
                diss=f"{max(record.get(self._shown_bound(), record['diss'])):.3f}",
                n=record["training_trajectories"],
            )
        bar.close()
        return self.export()

    def export(self) -> ModelWeights:
        """Write every candidate (``model_closed_loop``, ``model_last``) and, as ``model``, the one
        the selection rule names (certificate and provenance in each file's metadata), and the
        reports."""
        if "last" not in self.candidates:
            raise RuntimeError(
                "no epoch met the training's stability requirement (certified δISS); "
                "raise rho_plus or lower epsilon and train again"
            )
        if "closed_loop" not in self.candidates:
            # Every eligible epoch came before the first scheduled evaluation: score the last one.
            last = self.candidates["last"]
            self.policy.load_state_dict(last["state"])
            record = next(h for h in self.history if h["epoch"] == last["epoch"])
            record["closed_loop"], score = self.closed_loop_score(record["val_loss"])
            self.candidates["closed_loop"] = {**last, "score": list(score)}
        by_epoch = {record["epoch"]: record for record in self.history}
        exported: dict[str, ModelWeights] = {}
        certificates = {}
        for name, candidate in sorted(self.candidates.items()):
            self.policy.load_state_dict(candidate["state"])
            cert = certificates[name] = certify(self.weights())
            record = by_epoch.get(candidate["epoch"], {})
            meta = {
                "certificate": cert.summary(),
                "training": {
                    "config": self.config.model_dump(mode="json"),
                    "epochs": self.epoch,
                    "selection": name,
                    "selected_epoch": candidate["epoch"],
                    "selected_val_loss": record.get("val_loss"),
                    "selected_closed_loop": record.get("closed_loop"),
                    "command": self.command,
                    "final_val_loss": self.history[-1]["val_loss"] if self.history else None,
                },
            }
            exported[name] = self.policy.to_weights(extra_metadata=meta)
            exported[name].save(self.out / f"model_{name}.safetensors")
        weights = exported[self.config.selection]
        self.policy.load_state_dict(self.candidates[self.config.selection]["state"])
        weights.save(self.out / "model.safetensors")
        cert = certificates[self.config.selection]
        write_atomically(self.out / "certificate.json", json.dumps(cert.summary(), indent=2))
        write_atomically(self.out / "history.json", json.dumps(self.history, indent=2))
        if self.history:
            from swarm_runtime.plots import plot_training_curves

            plot_training_curves(self.history, self.out / "training_curves.png", title=self.out.name)
        return weights
