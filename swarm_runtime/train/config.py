"""Typed training configuration, loaded from YAML (configs/{task}_*.yaml)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field

from swarm_runtime.config import FrozenModel
from swarm_runtime.model.config import FilterForm, ModelConfig
from swarm_runtime.model.support import SupportKind
from swarm_runtime.stability.regularizer import RegularizerConfig
from swarm_runtime.train.dataset import DatasetConfig


class ArchitectureOverrides(FrozenModel):
    """Changes to the task's default architecture; unset fields keep the default."""

    support: SupportKind | None = Field(default=None, description="Graph shift operator of every filter.")
    taps: int | None = Field(default=None, ge=0, description="Filter length K.")
    ggnn_features: list[int] | None = Field(default=None, description="Hidden width of each GGNN layer.")
    certificate_max_degree: int | None = Field(
        default=None,
        ge=1,
        description="Maximum degree assumed by the certificate (degree-dependent supports).",
    )

    def apply(self, base: ModelConfig) -> ModelConfig:
        """The default architecture with these overrides, validated."""
        changes = {k: v for k, v in self.model_dump().items() if v is not None}
        return base.replace(**changes)


MAX_THREADS = 256
"""The most torch threads a config may ask for (a million crashes torch)."""


class OptimizerConfig(FrozenModel):
    """Adam, as in the paper."""

    learning_rate: float = Field(default=1e-3, gt=0, allow_inf_nan=False, description="Adam step size.")
    betas: tuple[Annotated[float, Field(ge=0, lt=1)], Annotated[float, Field(ge=0, lt=1)]] = Field(
        default=(0.9, 0.999), description="Adam forgetting factors, each in [0, 1)."
    )
    ggnn_learning_rate: float | None = Field(
        default=None,
        gt=0,
        description=(
            "Step size of the GGNN filters and biases if different from learning_rate. Adam moves "
            "every weight by about its step size, so weights that a certificate keeps near 1e-4 "
            "(Laplacian support) need a smaller one."
        ),
    )


class TrainConfig(FrozenModel):
    """Imitation learning of a GGNN controller with DAgger; with ``stability`` set it trains an sGGNN."""

    task: str = Field(description="Task name (swarm_runtime.tasks.REGISTRY).")
    task_config: dict[str, Any] = Field(
        default_factory=dict,
        description="Overrides of the task's config (validated by the task's own model).",
    )
    dataset: DatasetConfig = Field(default_factory=DatasetConfig, description="Expert dataset generation.")
    architecture: ArchitectureOverrides = Field(
        default_factory=ArchitectureOverrides, description="Changes to the task's default architecture."
    )
    epochs: int = Field(default=120, ge=1, description="Training epochs.")
    batch_size: int = Field(default=16, ge=1, description="Trajectories per gradient step (same team size).")
    optimizer: OptimizerConfig = Field(default_factory=OptimizerConfig, description="Optimizer settings.")
    normalize_loss: bool = Field(
        default=False,
        description=(
            "MSE of actions divided by the saturation (u / u_max) instead of the paper's MSE in the "
            "task's raw units. The normalized loss is the raw one over u_max², so against it Π weighs "
            "u_max² times more: normalized with ρ± trains as raw with u_max²·ρ± (docs/training.md)."
        ),
    )
    feature_scaling: Literal["none", "standardize", "robust"] = Field(
        default="none",
        description=(
            "Per-feature input statistics from the training set's expert trajectories, stored in the "
            "model file and applied by every implementation: 'standardize' (mean, standard "
            "deviation), 'robust' (median, interquartile range / 1.349, which heavy tails do not "
            "inflate) or 'none' (raw features)."
        ),
    )
    feature_clip: float | None = Field(
        default=None,
        gt=0,
        description="Clip every scaled feature to ±feature_clip before the encoder (None: no clip).",
    )
    selection: Literal["closed_loop", "last"] = Field(
        default="closed_loop",
        description=(
            "Which epoch model.safetensors holds: 'closed_loop', the one whose closed-loop rollouts "
            "from the selection starts score best on the task's selection metrics "
            "(Task.selection_metrics); 'last', the last epoch. An sGGNN's must be certified δISS "
            "either way. Both candidates are written (model_closed_loop / model_last)."
        ),
    )
    selection_every: int = Field(
        default=5,
        ge=1,
        description="Closed-loop selection rollouts after every this many epochs, and after the last.",
    )
    selection_trajectories: int | None = Field(
        default=None,
        ge=1,
        description=(
            "Selection starts: None, the validation split's initial states; a number, that many "
            "fresh initial states of the dataset's team sizes (their own seed, never the test set's)."
        ),
    )
    dagger_every: int = Field(
        default=20, ge=0, description="Run a DAgger round after every this many epochs (0: never)."
    )
    dagger_trajectories: int | None = Field(
        default=None,
        ge=1,
        description=(
            "On-policy rollouts per DAgger round, from a random subset of the training starts "
            "(None: one per training start, as DAgger is defined). Bounds the growth of the training "
            "set and so the epoch cost."
        ),
    )
    epoch_trajectories: int | None = Field(
        default=None,
        ge=1,
        description=(
            "Trajectories one epoch trains on, drawn anew each epoch from the whole aggregated set "
            "(expert data and every DAgger round), like a DAgger replay buffer; None: a full pass. "
            "Keeps the cost of an epoch fixed while DAgger grows the data (docs/flocking.md)."
        ),
    )
    filter_form: FilterForm = Field(
        default=FilterForm.INSTANTANEOUS, description="Filter form used in training and DAgger rollouts."
    )
    stability: RegularizerConfig | None = Field(
        default=None, description="The regularizer Π; absent for a plain GGNN, present for an sGGNN."
    )
    ggnn_init_gain: float = Field(
        default=1.0,
        gt=0,
        description=(
            "Scale of the GGNN filters' initial weights relative to ±1/√fan_in. Small values start "
            "near the δISS region (the norms' max makes Π's gradient sparse and slow from far away)."
        ),
    )
    seed: int = Field(default=0, description="Seed of initialization, batching and DAgger.")
    threads: int = Field(
        default=1,
        ge=1,
        le=MAX_THREADS,
        description="torch intra-op threads (1 lets two trainings share 2 cores).",
    )
