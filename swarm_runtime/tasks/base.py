"""The small base class every task implements, one file per task (``tasks/{name}.py``).

A task owns, vectorized over (trajectories × agents) in NumPy:
the world state and its dynamics, the centralized expert, each agent's local
observation (what its own sensors give), the metrics of a finished rollout, and what is
particular to it elsewhere: its default controller architecture, headline metrics, paper
claims and evaluation suites, and what its trajectory pictures show (:class:`Scene`).
Everything else (datasets, DAgger, evaluation sweeps, the simulation server, the CLI)
works through this interface and never names a task.

A task's module is imported by agent processes too (they read the config's time step and
check a model's inputs and outputs, without building the task): it must not import torch, a
planner or a solver at module level (import them where the expert needs them).
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Generic, Literal, Self, TypeVar

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from swarm_runtime.config import FrozenModel
from swarm_runtime.model.config import FilterForm, ModelConfig
from swarm_runtime.model.support import disk_adjacency

if TYPE_CHECKING:
    from swarm_runtime.model.weights import ModelWeights

Array = NDArray[np.float64]


class TaskConfig(FrozenModel):
    """Fields every task's config has (each task sets its own defaults)."""

    time_step: float = Field(gt=0, description="Sampling time T [s] (action and communication clock).")
    duration: float = Field(gt=0, description="Episode length [s].")
    communication_range: float = Field(gt=0, description="Range R of the communication graph [m].")

    @property
    def horizon_steps(self) -> int:
        """Steps in one episode."""
        return round(self.duration / self.time_step)


@dataclasses.dataclass(frozen=True)
class ScenePoint:
    """A marker in a trajectory picture (a target, a goal)."""

    xy: tuple[float, float]
    label: str
    marker: str = "x"
    colour: str = "#1f3fbf"


@dataclasses.dataclass(frozen=True)
class Scene:
    """What a trajectory picture shows beside the robots' paths, for one trajectory of a rollout."""

    highlight: int | None = None
    """An agent drawn apart (the leader), or None."""
    highlight_label: str = ""
    points: tuple[ScenePoint, ...] = ()
    polygons: tuple[Array, ...] = ()
    """Filled shapes (obstacles), each (K, 2) vertices in metres."""


@dataclasses.dataclass(frozen=True)
class WorldState:
    """Base of every task's state: arrays whose leading dims are (batch[, time]).

    Subclasses add their own arrays; every field must be a NumPy array whose
    first axis is the batch axis, so states can be sliced, stacked and saved
    generically.
    """

    positions: Array
    """(B, N, 2) agent positions, used for the communication graph."""

    def arrays(self) -> dict[str, Array]:
        """Field name → array, for saving."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def select(self, index: Any) -> Self:
        """The same state restricted to batch entries ``index`` (a slice or index array)."""
        return type(self)(**{k: v[index] for k, v in self.arrays().items()})

    @classmethod
    def stack_time(cls, states: Sequence[Self]) -> Self:
        """Stack per-step states (B, …) into one state with a time axis (B, T, …)."""
        names = [f.name for f in dataclasses.fields(cls)]
        return cls(**{n: np.stack([getattr(s, n) for s in states], axis=1) for n in names})

    @classmethod
    def concat(cls, states: Sequence[Self]) -> Self:
        """Concatenate along the batch axis."""
        names = [f.name for f in dataclasses.fields(cls)]
        return cls(**{n: np.concatenate([getattr(s, n) for s in states], axis=0) for n in names})

    @classmethod
    def from_arrays(cls, arrays: dict[str, Array]) -> Self:
        """Inverse of :meth:`arrays`. A field with a default may be absent (a file saved before the
        field existed): the default fills it; any other missing field is a KeyError."""
        return cls(
            **{
                f.name: np.asarray(arrays[f.name])
                for f in dataclasses.fields(cls)
                if f.name in arrays
                or (f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
            }
        )

    @property
    def batch(self) -> int:
        """Number of trajectories held."""
        return int(self.positions.shape[0])

    @property
    def num_agents(self) -> int:
        """Number of agents per trajectory."""
        return int(self.positions.shape[-2])


StateT = TypeVar("StateT", bound=WorldState)
ConfigT = TypeVar("ConfigT", bound=TaskConfig)


@dataclasses.dataclass(frozen=True)
class Rollout(Generic[StateT]):
    """A batch of closed-loop trajectories of equal length and team size."""

    states: StateT
    """Visited states with a time axis, (B, T+1, …): initial state first."""
    observations: Array
    """(B, T, N, G0) local observations at each visited state before acting."""
    actions: Array
    """(B, T, N, out) actions applied."""
    expert_actions: Array | None
    """(B, T, N, out) the expert's action at every visited state, when recorded."""
    adjacency: Array
    """(B, T, N, N) communication graph used at each step."""

    def to_arrays(self) -> dict[str, Array]:
        """Its arrays by name, the states' as ``state.<field>`` (the expert's labels left out)."""
        arrays: dict[str, Array] = {f"state.{k}": v for k, v in self.states.arrays().items()}
        arrays.update(observations=self.observations, actions=self.actions, adjacency=self.adjacency)
        return arrays

    @classmethod
    def from_arrays(cls, state_type: type[StateT], arrays: dict[str, Array]) -> Rollout[StateT]:
        """The rollout that :meth:`to_arrays` (or a run's trajectory) holds, without expert labels."""
        return cls(
            states=state_type.from_arrays(
                {k.removeprefix("state."): v for k, v in arrays.items() if k.startswith("state.")}
            ),
            observations=arrays["observations"],
            actions=arrays["actions"],
            expert_actions=None,
            adjacency=arrays["adjacency"],
        )


@dataclasses.dataclass(frozen=True)
class Condition:
    """One evaluation setting: team size, communication range, filter form, and the set it belongs to."""

    agents: int
    communication_range: float
    form: FilterForm
    sweep: str = "custom"
    """Name of the set this condition belongs to (one box-plot figure per set)."""
    overrides: tuple[tuple[str, Any], ...] = ()
    """Task config fields this condition changes (an obstacle density, a guidance mode), as pairs."""
    tag: str = ""
    """Words for ``overrides`` in the label ("30 % obstacles")."""

    @property
    def label(self) -> str:
        delay = ", delayed" if self.form is FilterForm.DELAYED else ""
        tag = f", {self.tag}" if self.tag else ""
        return f"N={self.agents}, R={self.communication_range:g} m{delay}{tag}"

    def setting(self, name: str) -> float:
        """The value this condition gives a numeric axis: ``agents``, ``communication_range`` or
        one of its ``overrides`` (what a trend claim orders conditions by)."""
        if name == "agents":
            return float(self.agents)
        if name == "communication_range":
            return float(self.communication_range)
        found = dict(self.overrides)
        if name not in found:
            raise KeyError(f"condition {self.key!r} does not set {name!r}")
        return float(found[name])

    @property
    def key(self) -> str:
        """Unique within an evaluation: the same label may appear in two sets (other initial states)."""
        return f"{self.sweep}: {self.label}"


ClaimKind = Literal["lower", "no_difference", "never_fails", "closer_to_expert", "decreasing", "increasing"]


@dataclasses.dataclass(frozen=True)
class PaperClaim:
    """A statement of the paper about a task's evaluation, checked against ours with statistics.

    Kinds (the report's evaluation/study.py decides each with a test, see docs/flocking.md):
    ``lower``: ``lower`` ("stable" or "unstable") has the lower ``metric`` in ``conditions``;
    ``no_difference``: stable and unstable do not differ; ``never_fails``: the stable controller
    has no failure; ``closer_to_expert``: the stable controller's ``metric`` is closer to the
    expert's than the unstable one's; ``decreasing`` / ``increasing``: ``metric`` falls / rises
    along ``axis`` over ``conditions``, for both controllers.
    ``metric`` is a per-trajectory metric or "failure".
    """

    text: str
    kind: ClaimKind
    metric: str
    conditions: tuple[str, ...]
    """Condition keys (:attr:`Condition.key`)."""
    lower: Literal["stable", "unstable"] = "stable"
    paper: str = ""
    """The paper's own figures for the claim."""
    axis: str = "communication_range"
    """What a trend claim orders its conditions by (:meth:`Condition.setting`)."""


PolicyFn = Callable[[WorldState, Array, Array, int], Array]
"""(state, observations, adjacency, t) → actions for a batch; called once per step."""


class Task(ABC, Generic[StateT, ConfigT]):
    """A multi-robot task: dynamics, expert, local features and metrics."""

    name: ClassVar[str]
    state_type: ClassVar[type[WorldState]]
    config_type: ClassVar[type[TaskConfig]]
    input_features: ClassVar[int]
    """Per-agent observation size G0 a controller of this task takes."""
    output_features: ClassVar[int]
    """Per-agent control size it gives."""
    RANGE_FIELD: ClassVar[str] = "communication_range"
    """Every task's config names its communication range R so (sweeps override it by name)."""
    headline_metrics: ClassVar[dict[str, str]] = {}
    """Per-trajectory metrics that summarize the task, first the one sweeps map → axis label."""
    selection_metrics: ClassVar[tuple[tuple[str, Literal["min", "max"]], ...]] = (("failure", "min"),)
    """What closed-loop model selection compares (``swarm train``, ``selection: closed_loop``): per
    metric its mean over the selection rollouts, to minimize or maximize, compared in this order
    (the second breaks ties of the first)."""
    dataset_defaults: ClassVar[dict[str, Any]] = {}
    """The paper's dataset for this task (:class:`~swarm_runtime.train.dataset.DatasetConfig`
    fields), what ``swarm dataset TASK`` generates when not told otherwise."""

    def __init__(self, config: ConfigT) -> None:
        self.config = config

    # ------------------------------------------------------------ required by every task
    @abstractmethod
    def default_architecture(self) -> ModelConfig:
        """The controller architecture the paper uses for this task."""

    @property
    def time_step(self) -> float:
        """Sampling time T in seconds (action and communication clock)."""
        return self.config.time_step

    @property
    def horizon_steps(self) -> int:
        """Steps in one episode."""
        return self.config.horizon_steps

    @property
    def communication_range(self) -> float:
        """Radius R of the range graph used by the controller."""
        return self.config.communication_range

    @abstractmethod
    def sample_initial_states(self, num_agents: int, count: int, rng: np.random.Generator) -> StateT:
        """``count`` random initial conditions for teams of ``num_agents``."""

    def draw_initial_states(self, num_agents: int, count: int, seed: Sequence[int]) -> StateT:
        """``count`` initial states, trajectory k drawn from its own stream ``[*seed, k]``: it is
        the same start whatever ``count`` is, so a study with more trajectories extends one with
        fewer (evaluations and sweeps draw this way)."""
        draws = [
            self.sample_initial_states(num_agents, 1, np.random.default_rng([*seed, k])) for k in range(count)
        ]
        return self.state_type.concat(draws)  # type: ignore[return-value]

    @abstractmethod
    def step(self, state: StateT, actions: Array) -> StateT:
        """Apply (saturated) actions (B, N, out) for one time step."""

    @abstractmethod
    def expert_actions(self, state: StateT) -> Array:
        """Centralized expert action (B, N, out) at ``state``."""

    @abstractmethod
    def observations(self, state: StateT) -> Array:
        """Each agent's local input features (B, N, G0), from its own sensing only."""

    @abstractmethod
    def metrics(self, rollout: Rollout[StateT]) -> list[dict[str, float | bool]]:
        """One metrics record per trajectory of a finished rollout (documented per task)."""

    # ------------------------------------------------------------ shared behaviour
    def step_reach(self, state: StateT) -> Array | None:
        """Per agent (B, N), the farthest [m] it can move in the step from ``state``, whatever its
        action; None when the task does not bound it. The runtime sends an agent's aggregate for
        the next step only to the agents within R plus both reaches, the only ones that can be
        its neighbours then (None: to every agent)."""
        return None

    def adjacency(self, state: WorldState, radius: float | None = None) -> Array:
        """Range graph (B, N, N) at ``state`` with radius R (or ``radius``)."""
        return disk_adjacency(state.positions, self.communication_range if radius is None else radius)

    def rollout(
        self,
        initial: StateT,
        policy: PolicyFn,
        steps: int | None = None,
        record_expert: bool = True,
        radius: float | None = None,
        progress: Callable[[int], None] | None = None,
    ) -> Rollout[StateT]:
        """Run ``policy`` in closed loop from ``initial``; O(T), one policy call per step."""
        steps = self.horizon_steps if steps is None else steps
        state = initial
        visited, observations, actions, experts, graphs = [state], [], [], [], []
        for t in range(steps):
            obs = self.observations(state)
            adj = self.adjacency(state, radius)
            action = policy(state, obs, adj, t)
            observations.append(obs)
            graphs.append(adj)
            actions.append(action)
            if record_expert:
                experts.append(self.expert_actions(state))
            state = self.step(state, action)
            visited.append(state)
            if progress is not None:
                progress(t)
        return Rollout(
            states=type(initial).stack_time(visited),
            observations=np.stack(observations, axis=1),
            actions=np.stack(actions, axis=1),
            expert_actions=np.stack(experts, axis=1) if record_expert else None,
            adjacency=np.stack(graphs, axis=1),
        )

    @classmethod
    def check_io(cls, config: ModelConfig) -> None:
        """Raise ValueError (one line) unless a model of ``config`` fits this task's inputs and
        outputs; a class method, so an agent checks without building the task."""
        if config.input_features != cls.input_features:
            raise ValueError(
                f"the model takes {config.input_features} input features, the {cls.name} task gives "
                f"{cls.input_features}"
            )
        if config.output_features != cls.output_features:
            raise ValueError(
                f"the model gives {config.output_features} outputs, the {cls.name} task needs "
                f"{cls.output_features}"
            )

    @classmethod
    def check_weights(cls, weights: ModelWeights) -> None:
        """:meth:`check_io`, and ValueError for a model its file says was made for another task
        (both tasks may take 10 features and give 2 outputs, so the sizes alone let a motion model
        steer a flock without a word)."""
        cls.check_io(weights.config)
        if weights.task is not None and weights.task != cls.name:
            raise ValueError(f"the model was made for the {weights.task} task, not {cls.name}")

    def with_overrides(self, overrides: dict[str, Any]) -> Self:
        """This task with some config fields changed, validated by its config model."""
        if not overrides:
            return self
        merged = {**self.config.model_dump(), **overrides}
        return type(self)(self.config_type.model_validate(merged))  # type: ignore[arg-type]

    def relative_to_expert(
        self, metrics: dict[str, float | bool], expert: dict[str, float | bool]
    ) -> dict[str, float]:
        """Metrics of a trajectory measured against the expert's run from the same initial state
        (a travel-time increase); evaluation adds them to every controller's record, the expert's
        own included. Values that do not apply (an unsuccessful run) are NaN."""
        return {}

    def rewards(self, state: StateT, actions: Array, next_state: StateT) -> Array:
        """Per-agent reward (B, N) of the step ``state`` → ``next_state`` under ``actions``, for
        reinforcement-learning users of :mod:`swarm_runtime.envs` (imitation learning ignores it).
        Each task documents its own; a task without one says so here."""
        raise NotImplementedError(f"the {self.name} task defines no reward")

    def step_metrics(self, state: StateT) -> dict[str, float]:
        """A few numbers about one state of batch 1 that a live view plots over time (the
        flocking error); none unless a task says."""
        return {}

    def controlled_agent(self, state: StateT) -> NDArray[np.int64]:
        """(B,) the agent a single-agent wrapper hands to its user in each trajectory (a task's
        distinguished agent, such as the flocking leader); agent 0 unless a task says otherwise."""
        return np.zeros(state.batch, dtype=np.int64)

    def scene(self, states: WorldState, index: int) -> Scene:
        """What a picture of trajectory ``index`` of ``states`` shows beside the paths."""
        return Scene()

    @classmethod
    def summary_line(cls, metrics: dict[str, Any]) -> str:
        """One line of a run's headline metrics, for ``swarm run``'s summary."""
        shown = [
            f"{label.split(' [')[0]} {float(metrics[name]):.3f}"
            for name, label in cls.headline_metrics.items()
            if isinstance(metrics.get(name), int | float)
        ]
        return ", ".join([*shown, f"failure {metrics.get('failure')}"])

    def evaluation_suites(self) -> dict[str, list[Condition]]:
        """The paper's evaluation sets for this task, by suite name (``swarm eval --suite``)."""
        return {}

    def paper_claims(self) -> list[PaperClaim]:
        """The paper's statements about those sets, to check against ours."""
        return []

    def expert_policy(self) -> PolicyFn:
        """The expert as a closed-loop policy."""

        def act(state: WorldState, observations: Array, adjacency: Array, t: int) -> Array:
            return np.asarray(self.expert_actions(state), dtype=np.float64)  # type: ignore[arg-type]

        return act
