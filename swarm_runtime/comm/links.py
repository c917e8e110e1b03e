"""Which aggregate a receiver combines: delays in steps and the freshest-within-max-age rule.

The unit-delayed filter (Sect. V) combines, at step t, what each neighbour held at
t−1: the aggregate for step t, sent once step t−1 is done. With delays, agent i
combines for each neighbour j ∈ N_i(t) the *freshest* aggregate (j, s) it holds that is

- receivable: j was i's neighbour at step s (j ∈ N_i(s): out of range, nothing is
  heard) and the emulated link did not drop it;
- usable by t: in lockstep, s + d ≤ t with d its delay in whole steps
  (:func:`delay_steps`); in realtime, released by the emulated link
  (arrival + delay ≤ the receiver's clock) when the agent acts;
- at most ``max_age_steps`` old: age a = t − s ≤ A.

Its taps are j's from step s−1 = t−1−a, so (S^k z)_i(t) = a_i z_i^{(k−1)}(t−1) +
Σ_j c_ij z_j^{(k−1)}(t−1−a_ij(t)); the coefficients are the support's local form over
the neighbours used (the agent normalizes by them, as if the others' links were down),
and with every age 0 this is exactly the unit-delayed filter. A neighbour with no
usable aggregate is left out for that step.

Rounding (lockstep): an aggregate is sent at the end of step s−1 and the unit delay
already allows one period T for the exchange, so a delay δ ≤ T is on time and each
further started period adds a step: d = max(0, ⌈δ/T⌉ − 1) (δ = 10 ms at T = 10 ms → 0,
10.5 ms → 1, 30 ms → 2). A tolerance of 1e-9 periods keeps 30 ms / 10 ms at 2.

:class:`LinkAgeTracker` applies the rule to every link of a batch of teams at once;
the agent process applies it to its own links, message by message, with the same
decisions (tests check that they agree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarm_runtime.comm.impairment import REASONS, BatchLinkImpairment, ImpairmentConfig

NO_AGGREGATE = -1
"""Age recorded for a link whose neighbour had no usable aggregate (and for non-links)."""

_TOLERANCE = 1e-9


def delay_steps(delay_s: float, period_s: float) -> int:
    """Whole steps an aggregate delayed by ``delay_s`` arrives late in lockstep (see module doc)."""
    return max(0, math.ceil(delay_s / period_s - _TOLERANCE) - 1)


def delay_steps_array(delay_s: NDArray[np.float64], period_s: float) -> NDArray[np.int64]:
    """:func:`delay_steps` elementwise, with the same floating-point operations."""
    steps: NDArray[np.int64] = np.maximum(0, np.ceil(delay_s / period_s - _TOLERANCE) - 1).astype(np.int64)
    return steps


@dataclass(frozen=True)
class LinkStep:
    """What each receiver combines at one step, for a batch; arrays (B, N receivers, N senders)."""

    ages: NDArray[np.int64]
    """Age of the aggregate used, or :data:`NO_AGGREGATE`."""
    degrees: NDArray[np.float64]
    """The degree carried by the aggregate used (the sender's |N_j(s)|; 0 where none)."""
    dropped: NDArray[np.int64]
    """(B, len(REASONS)) messages of this step lost on links of the graph, per trajectory and reason."""


class LinkAgeTracker:
    """The freshest-within-max-age rule over every link of B teams (centralized, lockstep timing).

    Call :meth:`step` once per step with the range graph and link lengths; it decides the
    step's messages (through :class:`BatchLinkImpairment`) and returns which aggregate
    every receiver combines.
    """

    def __init__(
        self,
        config: ImpairmentConfig,
        seeds: list[int],
        agents: int,
        max_age_steps: int,
        period_s: float,
    ) -> None:
        if max_age_steps < 0:
            raise ValueError(f"max_age_steps must be ≥ 0, got {max_age_steps}")
        self.impairment = BatchLinkImpairment(config, seeds, agents)
        self.max_age = max_age_steps
        self.period = period_s
        self.batch, self.agents = len(seeds), agents
        # Ring buffers over the last A+1 steps: receivable, the step from which usable, degree.
        self._receivable: list[NDArray[np.bool_]] = []
        self._usable_from: list[NDArray[np.int64]] = []
        self._degrees: list[NDArray[np.float64]] = []
        self._t = 0

    def step(self, adjacency: NDArray[np.float64], distances: NDArray[np.float64]) -> LinkStep:
        """Ages at the next step; ``adjacency`` and ``distances`` (B, N, N) are the graph at it."""
        t = self._t
        self._t += 1
        graph = adjacency > 0
        decided = self.impairment.decide(t, distances)
        self._receivable.insert(0, graph & ~decided.dropped)
        self._usable_from.insert(0, t + delay_steps_array(decided.delay_s, self.period))
        self._degrees.insert(
            0, np.broadcast_to(graph.sum(axis=-1)[:, None, :], graph.shape).astype(np.float64)
        )
        del self._receivable[self.max_age + 1 :], self._usable_from[self.max_age + 1 :]
        del self._degrees[self.max_age + 1 :]
        ages = np.full(graph.shape, NO_AGGREGATE, dtype=np.int64)
        degrees = np.zeros(graph.shape)
        for age, (receivable, usable_from, degree) in enumerate(
            zip(self._receivable, self._usable_from, self._degrees, strict=True)
        ):
            use = graph & (ages == NO_AGGREGATE) & receivable & (usable_from <= t)
            ages[use] = age
            degrees[use] = degree[use]
        lost = np.stack(
            [(graph & (decided.reason == code)).sum(axis=(1, 2)) for code in range(len(REASONS))], axis=1
        ).astype(np.int64)
        return LinkStep(ages=ages, degrees=degrees, dropped=lost)


# ---------------------------------------------------------------- a robot's own links
ROBOT_LINK_PEER = -1
"""The far end of a robot's sensing link (sender) and actuation link (receiver) in the link
decisions: no robot index, so their numbers are never an aggregate link's."""


def tick_steps(delay_s: float, period_s: float) -> int:
    """Steps after its own step that a sensor reading or a command delayed by ``delay_s`` is first
    used: the controller reads its sensors, and the actuator takes a command, at the ticks (every
    T), so anything delayed at all waits for the next one: d = ⌈δ/T⌉ (0 → 0, 1 ms → 1 at T = 10 ms,
    10 ms → 1, 10.5 ms → 2), with the aggregates' tolerance."""
    return max(0, math.ceil(delay_s / period_s - _TOLERANCE))


class SensingLinks:
    """Which step's reading each robot's controller uses, through its emulated sensing link.

    The reading of step s reaches robot i's controller from step s + ⌈δ/T⌉ unless the link loses
    it (decisions of ``LinkImpairment(config)`` for ``ROBOT_LINK_PEER → i`` at s); at each step the
    controller uses the freshest reading it has. The reading of step 0 is taken before the run
    starts: never delayed or lost. The same in both clocks: the sensing delay is emulated in the
    robots' time and sampled at the ticks.
    """

    def __init__(self, config: ImpairmentConfig, agents: int, period_s: float) -> None:
        from swarm_runtime.comm.impairment import LinkImpairment

        self.links = LinkImpairment(config)
        self.agents, self.period = agents, period_s
        self.used = np.zeros(agents, dtype=np.int64)
        """The step of the reading each robot used last."""
        self._pending: list[list[tuple[int, int]]] = [[] for _ in range(agents)]
        self._readings: dict[int, NDArray[np.float64]] = {}
        """Step → the (N, F) readings of that step still in some robot's link (:meth:`read`)."""
        self.dropped = 0
        """Readings the links lost."""

    def read(self, observations: NDArray[np.float64], t: int) -> NDArray[np.float64]:
        """(N, F) what each robot's controller reads at step ``t``, from the step's (N, F)
        ``observations``: each robot's row of the reading it uses (call once per step, in order)."""
        used = self.step(t)
        if self.links.ideal:
            return observations
        self._readings[t] = observations
        for old in [s for s in self._readings if s < used.min()]:
            del self._readings[old]
        return np.stack([self._readings[int(s)][i] for i, s in enumerate(used)])

    def step(self, t: int) -> NDArray[np.int64]:
        """(N,) the step of the reading each robot uses at step ``t`` (call once per step, in order)."""
        if t == 0 or self.links.ideal:
            self.used[:] = t  # the reading of step 0 is taken before the run; an ideal link is instant
            return self.used.copy()
        for i in range(self.agents):
            pending = self._pending[i]
            decision = self.links.decide(ROBOT_LINK_PEER, i, t)
            if decision.dropped:
                self.dropped += 1
            else:
                pending.append((t + tick_steps(decision.delay_s, self.period), t))
            released = [s for ready, s in pending if ready <= t]
            if released:
                self.used[i] = max(self.used[i], *released)
                self._pending[i] = [(ready, s) for ready, s in pending if ready > t]
        return self.used.copy()


class Actuators:
    """What each robot's actuator applies at each step, through its emulated actuation link.

    A command computed for step s that the simulator has by step a (a = s when on time) is lost
    by the link (decisions of ``LinkImpairment(config)`` for ``i → ROBOT_LINK_PEER`` at s) or
    reaches the actuator from step max(s + ⌈δ/T⌉, a). The actuator applies the newest command it
    has while it is at most ``hold_steps`` old (None: only at the step it arrives), else zero
    control; a robot whose agent is gone applies zero and forgets its command.
    """

    def __init__(
        self, config: ImpairmentConfig, agents: int, action_size: int, period_s: float, hold_steps: int | None
    ) -> None:
        from swarm_runtime.comm.impairment import LinkImpairment

        self.links = LinkImpairment(config)
        self.agents, self.action_size, self.period = agents, action_size, period_s
        self.hold_steps = hold_steps
        self._pending: list[list[tuple[int, int, NDArray[np.float64]]]] = [[] for _ in range(agents)]
        self._held: list[tuple[int, NDArray[np.float64]] | None] = [None] * agents
        self.dropped = 0
        """Commands the links lost."""

    def deliver(self, robot: int, step: int, action: NDArray[np.float64], arrived: int) -> None:
        """The command robot ``robot``'s agent computed for ``step``, in the simulator's hands by
        step ``arrived``."""
        decision = self.links.decide(robot, ROBOT_LINK_PEER, step)
        if decision.dropped:
            self.dropped += 1
            return
        ready = max(step + tick_steps(decision.delay_s, self.period), arrived)
        self._pending[robot].append((ready, step, np.asarray(action, dtype=np.float64)))

    def apply(self, t: int, alive: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.int16]]:
        """(N, A) the control each robot applies at step ``t`` and (N,) its age in steps (−1: zero)."""
        control = np.zeros((self.agents, self.action_size))
        ages = np.full(self.agents, NO_AGGREGATE, dtype=np.int16)
        for i in range(self.agents):
            pending = self._pending[i]
            if not alive[i]:
                self._pending[i], self._held[i] = [], None
                continue
            arrived = [(step, action) for ready, step, action in pending if ready <= t]
            fresh = False
            if arrived:
                self._pending[i] = [p for p in pending if p[0] > t]
                newest = max(arrived, key=lambda p: p[0])
                held = self._held[i]
                if held is None or newest[0] > held[0]:
                    self._held[i], fresh = newest, True
            held = self._held[i]
            if held is None:
                continue
            age = t - held[0]
            if fresh or (self.hold_steps is not None and age <= self.hold_steps):
                control[i], ages[i] = held[1], age
        return control, ages
