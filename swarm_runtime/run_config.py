"""The run config shared by the simulation server, every agent and the launcher (YAML)."""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from pydantic import Field, ValidationError, field_validator, model_validator

from swarm_runtime.comm.auth import MAX_RECIPIENTS
from swarm_runtime.comm.impairment import MAX_SEED, ImpairmentConfig
from swarm_runtime.comm.keys import check_run_id
from swarm_runtime.comm.messages import DecodeError
from swarm_runtime.config import FrozenModel


class RunMode(StrEnum):
    """How the simulation server paces the run."""

    LOCKSTEP = "lockstep"
    """The sim waits for every live agent's action each step: deterministic, as fast as the slowest."""
    REALTIME = "realtime"
    """The sim steps on a wall clock every T; agents act on what has arrived."""


class AggregateRouting(StrEnum):
    """How an agent's aggregate reaches its neighbours (docs/runtime.md, "Aggregate routing")."""

    BROADCAST = "broadcast"
    """One put on the sender's key; every agent subscribes to the team's: N² deliveries a step,
    the cheapest for a team that is nearly complete."""
    ADDRESSED = "addressed"
    """One put per agent that can be the sender's neighbour at the aggregate's step (the sim
    names them with each observation), each subscribed to its own: N × degree deliveries."""
    AUTO = "auto"
    """Addressed for teams above :data:`ADDRESSED_FROM_AGENTS` agents, else broadcast."""


class LateActions(StrEnum):
    """Realtime: what a robot does in a step whose action is not in by the step's tick."""

    HOLD = "hold"
    """As a motor controller does: it applies the latest action it has received (a late one from
    the step after it arrives), up to ``action_hold_s`` old; then zero control."""
    ZERO = "zero"
    """The earlier rule: zero control for the step, and an action that comes late is dropped."""


MAX_AGENTS = MAX_RECIPIENTS
"""The largest team a run takes: a keyed broadcast (RESET, STOP) carries one tag per agent."""

ADDRESSED_FROM_AGENTS = 100
"""AUTO routes a team larger than this addressed: the measured crossover on two cores lies between
100 and 150 flocking agents (docs/runtime.md, "Aggregate routing")."""


class RunConfig(FrozenModel):
    """One distributed run: task, team, model, pacing, link impairment and timeouts."""

    run_id: str = Field(description="Namespace of the run's Zenoh keys (swarm/{run_id}/…).")
    task: str = Field(description="Task name (swarm_runtime.tasks.REGISTRY).")
    task_config: dict[str, Any] = Field(default_factory=dict, description="Overrides of the task's config.")
    agents: int = Field(
        ge=1,
        le=MAX_AGENTS,
        description="Number of agent processes (robots); at most MAX_AGENTS, the tags one broadcast carries.",
    )
    model: str = Field(description="Path of the safetensors model every agent loads.")
    mode: RunMode = Field(description="lockstep or realtime.")
    steps: int | None = Field(default=None, ge=1, description="Steps to run (default: the task's horizon).")
    seed: int = Field(
        default=0,
        ge=0,
        le=MAX_SEED,
        description="Seed of the initial state (numpy takes no negative seed; messages carry 64 bits).",
    )
    initial_state: str | None = Field(
        default=None,
        description=(
            "An .npz of one world state (the task state's arrays, batch 1) to start from, "
            "e.g. a DAgger start; default: drawn from the seed."
        ),
    )
    impairment: ImpairmentConfig = Field(
        default_factory=ImpairmentConfig, description="Emulated link impairment."
    )
    max_age_steps: int = Field(
        default=5,
        ge=0,
        le=100,
        description=(
            "Oldest aggregate, in steps past its own, an agent still combines: each neighbour "
            "contributes its freshest usable one within this age, else it is left out for that "
            "step (0: only on-time aggregates, a late or lost one is a link down). See comm/links.py."
        ),
    )
    aggregate_routing: AggregateRouting = Field(
        default=AggregateRouting.AUTO,
        description=(
            "broadcast (every agent hears every aggregate and keeps its neighbours'), addressed "
            "(each aggregate goes only to the agents that can be the sender's neighbours) or auto "
            "(addressed above ADDRESSED_FROM_AGENTS agents); the results are the same."
        ),
    )
    require_diss: bool = Field(
        default=False,
        description=(
            "Every agent checks the model's δISS certificate when it loads it; with this set an "
            "agent refuses a model that is not certified and the run ends with exit code 7."
        ),
    )
    record_expert: bool = Field(
        default=False, description="Record the expert's action at every visited state."
    )
    probe: bool = Field(
        default=False,
        description=(
            "Live δISS probe: each agent also runs a shadow GGNN from another initial state on the "
            "same inputs and sends ‖x − x′‖∞ with every action; the run reports the measured "
            "contraction per step beside the certificate's 𝒜_δ."
        ),
    )
    record: bool = Field(
        default=False,
        description=(
            "Write run.mcap: every input of every agent's core with its clock readings and sends, "
            "every link decision, the world per step (swarm_runtime/outputs/recording.py); "
            "swarm replay checks it."
        ),
    )
    plot: bool = Field(
        default=True,
        description=(
            "Draw trajectory.png (and probe.png with the probe) in the run folder. Sweeps and "
            "DAgger rollouts turn it off: drawing is most of the CPU a short run spends after it "
            "ends, and their reports have their own plots."
        ),
    )
    ready_timeout_s: float = Field(
        default=60.0,
        gt=0,
        description=(
            "Longest wait for the next agent to become ready (each one that does restarts it, so "
            "a large team still starting is not cut off); agents wait as long for the sim."
        ),
    )
    step_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="Lockstep: longest wait for one step's actions; late agents hold zero control.",
    )
    neighbour_timeout_s: float = Field(
        default=5.0, gt=0, description="Lockstep: longest an agent waits for one neighbour's aggregate."
    )
    realtime_wait_fraction: float = Field(
        default=0.5,
        gt=0,
        lt=1,
        description="Realtime: agents wait this fraction of T for aggregates, then act.",
    )
    realtime_slowdown: float = Field(
        default=1.0,
        ge=1.0,
        description=(
            "Realtime: the wall-clock period is this many times T while the dynamics still "
            "integrate with T; for machines that cannot keep up with T itself."
        ),
    )
    late_actions: LateActions = Field(
        default=LateActions.HOLD,
        description=(
            "hold (a robot applies its newest command, a late or delayed one once it arrives, up "
            "to action_hold_s old, then zero control) or zero (a robot applies only the command "
            "that reaches it at the step, and a late one is dropped). Lockstep waits for every "
            "action, so the two differ there only with actuation delay or loss."
        ),
    )
    action_hold_s: float = Field(
        default=0.5,
        ge=0,
        le=60,
        description=(
            "late_actions hold: the oldest command a robot still applies, in the robots' time "
            "from the step it was computed for (0: only the step's own)."
        ),
    )
    sensing: ImpairmentConfig = Field(
        default_factory=ImpairmentConfig,
        description=(
            "Each robot's sensing link (observation delay, jitter and loss; the same models as "
            "the aggregates'): the controller uses its freshest reading, sampled at the ticks."
        ),
    )
    actuation: ImpairmentConfig = Field(
        default_factory=ImpairmentConfig,
        description=(
            "Each robot's actuation link (command delay, jitter and loss): a command reaches the "
            "actuator at the first tick after its delay, and late_actions says what it holds."
        ),
    )
    stop_grace_s: float = Field(default=3.0, gt=0, description="After STOP, how long processes get to exit.")
    sim_loss_grace_s: float = Field(
        default=3.0,
        gt=0,
        description=(
            "How long an agent waits for an unreachable simulation server to come back (a "
            "partition between hosts, a router that reconnects) before it exits as PEER_LOST."
        ),
    )

    @property
    def addressed(self) -> bool:
        """Whether aggregates are routed addressed in this run (AUTO resolved by team size)."""
        if self.aggregate_routing is AggregateRouting.AUTO:
            return self.agents > ADDRESSED_FROM_AGENTS
        return self.aggregate_routing is AggregateRouting.ADDRESSED

    def action_hold_steps(self, time_step: float) -> int | None:
        """With held actions: how many steps old an applied command may be; None when a robot
        applies only the command that reaches it at the step (``late_actions: zero``)."""
        return hold_steps(self.late_actions, self.action_hold_s, time_step)

    def wall_clock_period(self, time_step: float) -> float:
        """Realtime: seconds between two steps on the wall clock."""
        return time_step * self.realtime_slowdown

    @field_validator("run_id")
    @classmethod
    def _valid_run_id(cls, run_id: str) -> str:
        return check_run_id(run_id)

    @model_validator(mode="after")
    def _outages_of_this_team(self) -> RunConfig:
        """An outage window must name a robot of the team and begin within the run: one that
        cannot happen was accepted and did nothing."""
        for window in self.impairment.outages.windows:
            if window.robot >= self.agents:
                raise ValueError(
                    f"an outage for robot {window.robot}, but the team has {self.agents} robots "
                    f"(0 … {self.agents - 1})"
                )
            if self.steps is not None and window.start_step >= self.steps:
                raise ValueError(
                    f"an outage for robot {window.robot} from step {window.start_step}, but the run has "
                    f"{self.steps} steps (0 … {self.steps - 1})"
                )
        return self


def episode_config(fields: dict[str, Any], run_id: str) -> RunConfig:
    """The run config a RESET or a job carries; :class:`DecodeError` unless valid and for ``run_id``."""
    try:
        config = RunConfig.model_validate(fields)
    except ValidationError:
        raise DecodeError("invalid_fields", "config") from None
    if config.run_id != run_id:
        raise DecodeError("invalid_fields", "run_id")
    return config


def hold_steps(late_actions: LateActions, action_hold_s: float, time_step: float) -> int | None:
    """:meth:`RunConfig.action_hold_steps` of these fields."""
    if late_actions is LateActions.ZERO:
        return None
    return int(action_hold_s / time_step + 1e-9)


def default_hold_steps(time_step: float) -> int | None:
    """The hold of a run config that leaves ``late_actions`` and ``action_hold_s`` at their defaults."""
    fields = RunConfig.model_fields
    return hold_steps(fields["late_actions"].default, fields["action_hold_s"].default, time_step)
