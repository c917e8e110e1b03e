"""Emulated radio links: extra latency (fixed + jitter) and four kinds of loss, at the receiver.

Kernel netem is not available here, and packet loss under TCP turns into
retransmission stalls rather than loss, so the runtime impairs links itself:
every aggregate message from sender j to receiver i for step s gets a
deterministic decision from (seed, j, i, s): dropped or not (and why), and an
extra delay. The same run config therefore reproduces the same losses, whatever
the real timing. Real Zenoh latency comes on top of the emulated one in realtime.

Delay: ``latency ± jitter`` (uniform, floored at 0). Loss, checked in this order
(the first that applies names the reason; each draws its own uniform number):

1. ``outage``: the sender's or the receiver's radio is off at step s: an explicit
   window (robot, first step, steps) or a seeded per-robot on/off chain
   (a working radio fails with probability ``rate`` per step, a failed one comes
   back with probability 1/``mean_steps``).
2. ``burst``: a two-state Gilbert–Elliott channel per directed link (good → bad
   with probability ``enter_bad`` per step, bad → good with ``leave_bad``; a
   message is lost with ``loss_bad`` in the bad state and ``loss_good`` in the good
   one). Mean burst length 1/``leave_bad`` steps, stationary bad fraction
   enter_bad/(enter_bad + leave_bad).
3. ``reception``: a logistic reception curve of the link length d:
   P(lost) = 1 / (1 + exp(−(d − half_range)/width)).
4. ``random``: independent loss with P = clip(drop + drop_per_metre · d, 0, 1).

The chains of 1 and 2 advance every step from step 0 whatever is sent, so the
state at step s depends on (seed, link or robot, s) only. :class:`LinkImpairment`
decides one message at a time (what an agent does); :class:`BatchLinkImpairment`
decides every link of a batch of teams per step with the same numbers, bit for bit
(what the centralized delayed model and ``swarm sweep --engine batched`` use).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from swarm_runtime.config import FrozenModel

_MASK = (1 << 64) - 1

# Tags of the independent uniform numbers drawn per message or chain step.
_TAG_DROP, _TAG_JITTER, _TAG_BURST_CHAIN, _TAG_BURST_LOSS, _TAG_OUTAGE, _TAG_RECEPTION = 1, 2, 3, 4, 5, 6
_OUTAGE_KEY = 0x0DA6E  # keeps the per-robot chain's numbers apart from any link's

MAX_SEED = 2**63 - 1
"""The largest seed of a run: seeds travel in messages (msgpack) as 64-bit integers."""

REASONS = ("outage", "burst", "reception", "random")
"""Loss reasons, in the order they are checked; counters are ``aggregates_dropped_<reason>``."""


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def _prefix(*keys: int) -> int:
    h = 0
    for k in keys:
        h = _splitmix64(h ^ (k & _MASK))
    return h


def _draw(prefix: int, *keys: int) -> float:
    """:func:`uniform` of (keys behind ``prefix``, then ``keys``): a link's prefix is hashed once."""
    h = prefix
    for k in keys:
        h = _splitmix64(h ^ (k & _MASK))
    return (h >> 11) / float(1 << 53)


def uniform(*keys: int) -> float:
    """A deterministic uniform number in [0, 1) from integer keys."""
    return _draw(0, *keys)


def _splitmix64_array(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    # uint64 arithmetic wraps modulo 2⁶⁴, exactly like the masked Python ints above.
    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def uniform_array(*keys: int | NDArray[np.uint64]) -> NDArray[np.float64]:
    """:func:`uniform` over broadcast integer arrays, bit for bit the same numbers."""
    h = np.zeros((), dtype=np.uint64)
    for k in keys:
        key = np.uint64(k & _MASK) if isinstance(k, int) else k
        h = _splitmix64_array(h ^ key)
    return np.asarray((h >> np.uint64(11)).astype(np.float64) / float(1 << 53))


def _as_keys(values: Sequence[int] | NDArray[np.int64]) -> NDArray[np.uint64]:
    return np.array([int(v) & _MASK for v in np.asarray(values).ravel()], dtype=np.uint64).reshape(
        np.shape(values)
    )


class BurstLoss(FrozenModel):
    """A Gilbert–Elliott channel per directed link (one step of the chain per time step)."""

    enter_bad: float = Field(ge=0, le=1, description="P(good → bad) per step.")
    leave_bad: float = Field(
        gt=0, le=1, description="P(bad → good) per step; the mean burst lasts 1/leave_bad steps."
    )
    loss_bad: float = Field(default=1.0, ge=0, le=1, description="Loss probability in the bad state.")
    loss_good: float = Field(default=0.0, ge=0, le=1, description="Loss probability in the good state.")


class ReceptionCurve(FrozenModel):
    """Logistic loss over link length: P(lost | d) = 1 / (1 + exp(−(d − half_range_m) / width_m))."""

    half_range_m: float = Field(gt=0, description="Link length at which half the messages are lost [m].")
    width_m: float = Field(
        default=0.5, gt=0, description="Steepness: loss goes from 27 % to 73 % over ±width_m [m]."
    )


class OutageWindow(FrozenModel):
    """A robot's radio is off (every link, both ways) for a window of steps."""

    robot: int = Field(ge=0, description="Robot (agent) index.")
    start_step: int = Field(ge=0, description="First step without radio.")
    steps: int = Field(ge=1, description="Length of the outage in steps.")


class Outages(FrozenModel):
    """Per-robot radio outages: explicit windows and a seeded random on/off process."""

    windows: list[OutageWindow] = Field(default_factory=list, description="Outages at fixed steps.")
    rate: float = Field(default=0.0, ge=0, le=1, description="P(a working radio fails) per robot and step.")
    mean_steps: float = Field(
        default=20.0, ge=1, description="Mean length of a random outage [steps] (it ends w.p. 1/mean_steps)."
    )


class ImpairmentConfig(FrozenModel):
    """Per-run link impairment; the defaults mean ideal links."""

    latency_ms: float = Field(default=0.0, ge=0, description="Fixed extra one-way latency [ms].")
    jitter_ms: float = Field(
        default=0.0, ge=0, description="Extra latency uniform in ±jitter, floored at 0 [ms]."
    )
    drop: float = Field(default=0.0, ge=0, le=1, description="Independent drop probability of a message.")
    drop_per_metre: float = Field(
        default=0.0, ge=0, le=1, description="Extra independent drop probability per metre of link."
    )
    burst: BurstLoss | None = Field(default=None, description="Bursty (Gilbert–Elliott) loss per link.")
    reception: ReceptionCurve | None = Field(default=None, description="Logistic loss over link length.")
    outages: Outages = Field(default_factory=Outages, description="Per-robot radio outages.")
    seed: int = Field(
        default=0,
        ge=0,
        le=MAX_SEED,
        description="Seed of every drop and delay decision (numpy takes no negative seed).",
    )

    @model_validator(mode="after")
    def _windows_are_listed_once(self) -> ImpairmentConfig:
        seen = {(w.robot, w.start_step) for w in self.outages.windows}
        if len(seen) != len(self.outages.windows):
            raise ValueError("outage windows repeat a (robot, start_step)")
        return self

    @property
    def ideal(self) -> bool:
        """No delay and no loss of any kind."""
        return (
            self.latency_ms == 0
            and self.jitter_ms == 0
            and self.drop == 0
            and self.drop_per_metre == 0
            and self.burst is None
            and self.reception is None
            and not self.outages.windows
            and self.outages.rate == 0
        )


@dataclass(frozen=True)
class LinkDecision:
    """What happens to one message."""

    dropped: bool
    delay_s: float
    reason: str | None = None
    """Why it was lost (one of :data:`REASONS`), None when delivered."""


DELIVERED = LinkDecision(False, 0.0)
"""The decision of every message over an ideal link (shared: an agent asks once per link and step)."""


def reception_loss(curve: ReceptionCurve, distance: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """P(lost) of the logistic curve; NumPy's exp in both deciders, so both get the same bits."""
    return np.asarray(
        1.0 / (1.0 + np.exp(-(np.asarray(distance, dtype=np.float64) - curve.half_range_m) / curve.width_m))
    )


class _Chain:
    """A two-state chain over steps 0, 1, …, from a bad-at-start-False state, advanced lazily.

    ``bad(s)`` is a function of (keys, s): the transition at s draws uniform(*keys, s, tag).
    Only a window of recent states is kept; a query older than it recomputes from step 0.
    """

    KEEP = 1024

    def __init__(self, keys: tuple[int, ...], tag: int, enter: float, leave: float) -> None:
        self.prefix, self.tag, self.enter, self.leave = _prefix(*keys), tag, enter, leave
        self._reset()

    def _reset(self) -> None:
        self.base = 0
        self.states = bytearray()
        self.last = False

    def bad(self, step: int) -> bool:
        if step < self.base:
            self._reset()
        while self.base + len(self.states) <= step:
            s = self.base + len(self.states)
            u = _draw(self.prefix, s, self.tag)
            self.last = (u >= self.leave) if self.last else (u < self.enter)
            self.states.append(self.last)
            if len(self.states) > 2 * self.KEEP:
                del self.states[: self.KEEP]
                self.base += self.KEEP
        return bool(self.states[step - self.base])


class LinkImpairment:
    """Deterministic per-(sender, receiver, step) decisions, one message at a time."""

    def __init__(self, config: ImpairmentConfig) -> None:
        self.config = config
        self.ideal = config.ideal
        self._links: dict[tuple[int, int], _Chain] = {}
        self._prefixes: dict[tuple[int, int], int] = {}
        self._robots: dict[int, _Chain] = {}
        self._windows: dict[int, list[tuple[int, int]]] = {}
        for w in config.outages.windows:
            self._windows.setdefault(w.robot, []).append((w.start_step, w.start_step + w.steps))

    def radio_off(self, robot: int, step: int) -> bool:
        """Whether ``robot``'s radio is off at ``step`` (a window or the random outage chain)."""
        if any(a <= step < b for a, b in self._windows.get(robot, ())):
            return True
        o = self.config.outages
        if o.rate == 0:
            return False
        chain = self._robots.get(robot)
        if chain is None:
            chain = self._robots[robot] = _Chain(
                (self.config.seed, _OUTAGE_KEY, robot), _TAG_OUTAGE, o.rate, 1.0 / o.mean_steps
            )
        return chain.bad(step)

    def decide(self, sender: int, receiver: int, step: int, distance: float = 0.0) -> LinkDecision:
        """Drop (and why) and extra delay of the message ``sender`` → ``receiver`` for ``step``."""
        if self.ideal:
            return DELIVERED
        c = self.config
        link = self._prefixes.get((sender, receiver))
        if link is None:
            link = self._prefixes[(sender, receiver)] = _prefix(c.seed, sender, receiver)
        jitter = (2.0 * _draw(link, step, _TAG_JITTER) - 1.0) * c.jitter_ms if c.jitter_ms else 0.0
        delay = max(0.0, c.latency_ms + jitter) / 1000.0
        reason = self._loss(link, sender, receiver, step, distance)
        return LinkDecision(reason is not None, delay, reason)

    def _loss(self, link: int, sender: int, receiver: int, step: int, distance: float) -> str | None:
        c = self.config
        if self.radio_off(sender, step) or self.radio_off(receiver, step):
            return "outage"
        if c.burst is not None:
            chain = self._links.get((sender, receiver))
            if chain is None:
                chain = self._links[(sender, receiver)] = _Chain(
                    (c.seed, sender, receiver), _TAG_BURST_CHAIN, c.burst.enter_bad, c.burst.leave_bad
                )
            p = c.burst.loss_bad if chain.bad(step) else c.burst.loss_good
            if _draw(link, step, _TAG_BURST_LOSS) < p:
                return "burst"
        if c.reception is not None:
            p_far = float(reception_loss(c.reception, distance))
            if _draw(link, step, _TAG_RECEPTION) < p_far:
                return "reception"
        p = min(1.0, max(0.0, c.drop + c.drop_per_metre * distance))
        if p > 0 and _draw(link, step, _TAG_DROP) < p:
            return "random"
        return None


@dataclass(frozen=True)
class BatchDecisions:
    """Every link's decision at one step, for a batch of teams; arrays (B, N receivers, N senders)."""

    dropped: NDArray[np.bool_]
    delay_s: NDArray[np.float64]
    reason: NDArray[np.int8]
    """Index into :data:`REASONS` of the first loss that applied, −1 when delivered."""


class BatchLinkImpairment:
    """:class:`LinkImpairment` for every link of B teams of N at once, one step after another.

    Trajectory b uses ``seeds[b]`` (one run per trajectory, each with its own seed). Arrays
    are indexed [b, receiver i, sender j], like the rows of a support matrix.
    :meth:`decide` must be called for steps 0, 1, 2, … in order (the chains advance).
    """

    def __init__(self, config: ImpairmentConfig, seeds: Sequence[int], agents: int) -> None:
        self.config = config
        self.agents = agents
        self.seeds = _as_keys(list(seeds))[:, None, None]
        ids = _as_keys(list(range(agents)))
        self.senders = ids[None, None, :]
        self.receivers = ids[None, :, None]
        self.robots = ids[None, :]
        batch = len(seeds)
        self._burst_bad = np.zeros((batch, agents, agents), dtype=bool)
        self._radio_off = np.zeros((batch, agents), dtype=bool)
        self._next_step = 0

    def _chain_step(
        self, bad: NDArray[np.bool_], u: NDArray[np.float64], enter: float, leave: float
    ) -> NDArray[np.bool_]:
        return np.where(bad, u >= leave, u < enter)

    def decide(self, step: int, distances: NDArray[np.float64]) -> BatchDecisions:
        """Decisions for the messages of ``step``; ``distances`` (B, N, N) is every link's length at it."""
        if step != self._next_step:
            raise ValueError(f"steps must be decided in order: expected {self._next_step}, got {step}")
        self._next_step += 1
        c = self.config
        shape = (self.seeds.shape[0], self.agents, self.agents)
        jitter = (
            2.0 * uniform_array(self.seeds, self.senders, self.receivers, step, _TAG_JITTER) - 1.0
        ) * c.jitter_ms
        delay = np.broadcast_to(np.maximum(0.0, c.latency_ms + jitter) / 1000.0, shape).copy()
        reason = np.full(shape, -1, dtype=np.int8)
        o = c.outages
        off = np.zeros((shape[0], self.agents), dtype=bool)
        if o.rate > 0:
            u = uniform_array(self.seeds[:, :, 0], _OUTAGE_KEY, self.robots, step, _TAG_OUTAGE)
            self._radio_off = self._chain_step(self._radio_off, u, o.rate, 1.0 / o.mean_steps)
            off |= self._radio_off
        for w in o.windows:
            if w.start_step <= step < w.start_step + w.steps and w.robot < self.agents:
                off[:, w.robot] = True
        self._mark(reason, off[:, :, None] | off[:, None, :], 0)
        if c.burst is not None:
            u = uniform_array(self.seeds, self.senders, self.receivers, step, _TAG_BURST_CHAIN)
            self._burst_bad = self._chain_step(self._burst_bad, u, c.burst.enter_bad, c.burst.leave_bad)
            p = np.where(self._burst_bad, c.burst.loss_bad, c.burst.loss_good)
            self._mark(
                reason, uniform_array(self.seeds, self.senders, self.receivers, step, _TAG_BURST_LOSS) < p, 1
            )
        if c.reception is not None:
            p_far = reception_loss(c.reception, distances)
            u = uniform_array(self.seeds, self.senders, self.receivers, step, _TAG_RECEPTION)
            self._mark(reason, u < p_far, 2)
        p = np.clip(c.drop + c.drop_per_metre * distances, 0.0, 1.0)
        self._mark(reason, uniform_array(self.seeds, self.senders, self.receivers, step, _TAG_DROP) < p, 3)
        return BatchDecisions(dropped=reason >= 0, delay_s=delay, reason=reason)

    @staticmethod
    def _mark(reason: NDArray[np.int8], lost: NDArray[np.bool_], code: int) -> None:
        reason[(reason < 0) & lost] = code
