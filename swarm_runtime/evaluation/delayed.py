"""The centralized delayed model: the GGNN with the runtime's per-link delays, drops and ages.

One torch rollout of B teams reproduces what B lockstep runs of agent processes compute
(each with its own impairment seed): the same link decisions
(:class:`~swarm_runtime.comm.impairment.BatchLinkImpairment`), the same
freshest-within-max-age rule (:class:`~swarm_runtime.comm.links.LinkAgeTracker`) and the
same per-agent normalization. Used as the reference of the equivalence tests and as the
fast engine of ``swarm sweep``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.comm.links import Actuators, LinkAgeTracker, SensingLinks
from swarm_runtime.model.support import SupportKind, aged_shift_coefficients
from swarm_runtime.model.torch_ggnn import GGNNPolicy
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.tasks.base import Array, PolicyFn, Rollout, Task, WorldState


def link_lengths(positions: Array) -> Array:
    """(B, N, N) distances, computed exactly as the simulation server does for its observations."""
    return np.stack([np.linalg.norm(p[:, None] - p[None], axis=-1) for p in positions])


@dataclass
class LinkRecord:
    """What the links did during a rollout: the ages used per step and the losses per reason."""

    ages: list[NDArray[np.int64]] = field(default_factory=list)
    """Per step, (B, N, N) ages (−1: no aggregate used, or no link)."""
    observation_ages: list[NDArray[np.int64]] = field(default_factory=list)
    """Per step, (B, N) how many steps old the reading each robot's controller used was."""
    action_ages: list[NDArray[np.int16]] = field(default_factory=list)
    """Per step, (B, N) the age of the command each robot applied (−1: zero control)."""
    dropped: NDArray[np.int64] | None = None
    """(B, len(REASONS)) aggregates lost on graph links over the rollout, per trajectory and reason."""

    def age_array(self) -> NDArray[np.int64]:
        """(B, T, N, N) ages."""
        return np.stack(self.ages, axis=1)


def delayed_links_policy(
    weights: ModelWeights,
    impairment: ImpairmentConfig,
    seeds: list[int],
    agents: int,
    max_age_steps: int,
    time_step: float,
    support: SupportKind | None = None,
    record: LinkRecord | None = None,
    sensing: ImpairmentConfig | None = None,
    actuation: ImpairmentConfig | None = None,
    hold_steps: int | None = None,
) -> PolicyFn:
    """A batched closed-loop policy (float64) for :meth:`Task.rollout`; trajectory b uses ``seeds[b]``
    for its aggregate, sensing and actuation links (:class:`~swarm_runtime.comm.links.SensingLinks`,
    :class:`~swarm_runtime.comm.links.Actuators`, as the simulation server applies them)."""
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    kind = SupportKind(support or weights.config.support)
    tracker = LinkAgeTracker(impairment, seeds, agents, max_age_steps, time_step)
    holder = {"state": policy.initial_aged_state(len(seeds), agents, max_age_steps)}
    sensed = _Sensing(sensing, seeds, agents, time_step, record)
    actuated = _Actuation(
        actuation, seeds, agents, weights.config.output_features, time_step, hold_steps, record
    )

    def act(state: WorldState, observations: Array, adjacency: Array, t: int) -> Array:
        observations = sensed.read(observations, t)
        links = tracker.step(adjacency, link_lengths(state.positions))
        own, coefficients = aged_shift_coefficients(kind, links.ages, links.degrees, max_age_steps)
        if record is not None:
            record.ages.append(links.ages)
            record.dropped = links.dropped if record.dropped is None else record.dropped + links.dropped
        with torch.no_grad():
            action, holder["state"] = policy.step_aged(
                holder["state"],
                torch.from_numpy(np.asarray(observations, dtype=np.float64)),
                torch.from_numpy(own),
                torch.from_numpy(coefficients),
            )
        return actuated.apply(action.numpy(), t)

    return act


class _Sensing:
    """What each robot's controller reads: its freshest reading through its sensing link."""

    def __init__(
        self,
        config: ImpairmentConfig | None,
        seeds: list[int],
        agents: int,
        time_step: float,
        record: LinkRecord | None,
    ) -> None:
        config = config or ImpairmentConfig()
        self.links = [SensingLinks(config.replace(seed=seed), agents, time_step) for seed in seeds]
        self.record = record

    def read(self, observations: Array, t: int) -> NDArray[np.float64]:
        """(B, N, F) what each robot's controller reads at ``t``."""
        obs = np.asarray(observations, dtype=np.float64)
        out = np.stack([links.read(obs[b], t) for b, links in enumerate(self.links)])
        if self.record is not None:
            self.record.observation_ages.append(t - np.stack([links.used for links in self.links]))
        return out


class _Actuation:
    """What each robot's actuator applies: the newest command that reached it, held."""

    def __init__(
        self,
        config: ImpairmentConfig | None,
        seeds: list[int],
        agents: int,
        size: int,
        time_step: float,
        hold_steps: int | None,
        record: LinkRecord | None,
    ) -> None:
        self.actuators = None
        if config is not None and not config.ideal:  # else every command reaches its robot at its step
            self.actuators = [
                Actuators(config.replace(seed=seed), agents, size, time_step, hold_steps) for seed in seeds
            ]
        self.alive = np.ones(agents, dtype=bool)
        self.record = record

    def apply(self, computed: NDArray[np.float64], t: int) -> NDArray[np.float64]:
        """(B, N, A) the control each robot applies at ``t``, from the commands computed for it."""
        if self.actuators is None:
            if self.record is not None:
                self.record.action_ages.append(np.zeros(computed.shape[:2], dtype=np.int16))
            return computed
        control, ages = np.empty_like(computed), np.empty(computed.shape[:2], dtype=np.int16)
        for b, robots in enumerate(self.actuators):
            for i in range(computed.shape[1]):
                robots.deliver(i, t, computed[b, i], arrived=t)
            control[b], ages[b] = robots.apply(t, self.alive)
        if self.record is not None:
            self.record.action_ages.append(ages)
        return control


def delayed_links_rollout(
    task: Task[Any, Any],
    weights: ModelWeights,
    initial: WorldState,
    impairment: ImpairmentConfig,
    seeds: list[int],
    max_age_steps: int,
    steps: int | None = None,
    radius: float | None = None,
    sensing: ImpairmentConfig | None = None,
    actuation: ImpairmentConfig | None = None,
    hold_steps: int | None = None,
) -> tuple[Rollout[Any], LinkRecord]:
    """Roll out B = len(seeds) teams from ``initial`` with the delayed model; returns the links' record."""
    record = LinkRecord()
    fn = delayed_links_policy(
        weights,
        impairment,
        seeds,
        initial.num_agents,
        max_age_steps,
        task.time_step,
        record=record,
        sensing=sensing,
        actuation=actuation,
        hold_steps=hold_steps,
    )
    rollout = task.rollout(initial, fn, steps=steps, record_expert=False, radius=radius)
    return rollout, record
