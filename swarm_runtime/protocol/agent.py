"""An agent's per-step protocol, without a network: what to wait for, what is fresh, when to act.

:class:`AgentProtocol` takes what arrives (observation, aggregate or liveliness payloads,
with their arrival times) and returns what to send; its clock is injected, so every rule
is unit-tested without Zenoh (``tests/unit/test_agent_protocol.py``). The Zenoh node
(:mod:`swarm_runtime.nodes.agent`) only moves bytes between the two.

Per step t:

1. the observation ``obs`` for t arrives: features, neighbours N_i(t), link lengths. Unless
   already sent, the agent's aggregate for t (its taps from t−1) goes out now;
2. for every live neighbour j it picks the freshest usable aggregate within
   ``max_age_steps`` (rule and rounding in :mod:`swarm_runtime.comm.links`). Lockstep
   waits (at most ``neighbour_timeout_s``) until every aggregate the emulated link makes
   usable by t has arrived, so a run is reproducible bit for bit; realtime waits at most
   ``realtime_wait_fraction · period`` for the neighbours' step-t aggregates and then
   combines whatever has been released by then;
3. it steps its GGNN with those aggregates, normalizing by the neighbours it used, and
   sends the action with the age of every aggregate combined (−1: none); then, for the
   supports that do not need the sender's degree at t+1, its aggregate for t+1 right away,
   off the next step's critical path.

Under addressed routing an aggregate for step s goes only to the agents that can be neighbours
at s: those the observation of s names when it is sent with that observation, else the
*candidates* the observation of s − 1 names (within R plus both agents' reach in one step). No
other agent can combine it: an aggregate is used only by a receiver that had its sender in range
at its step (see ``_choose``).
"""

from __future__ import annotations

import functools
import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from swarm_runtime.comm.impairment import LinkDecision, LinkImpairment
from swarm_runtime.comm.keys import KeyIndex, RunKeys
from swarm_runtime.comm.links import NO_AGGREGATE, delay_steps
from swarm_runtime.comm.messages import (
    ActionMsg,
    AggregateMsg,
    DecodeError,
    MessageCounters,
    ObservationMsg,
    array_to_bytes,
    decode,
    encode_fields,
)
from swarm_runtime.model.numpy_ggnn import DelayedAgent
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.run_config import RunConfig, RunMode

LATENCY_SAMPLES = 2000
"""Aggregate latencies kept (a uniform reservoir sample of all those used)."""

UNEXPECTED_STEPS_AHEAD = 3
"""Aggregates for steps this far beyond the last one acted on are rejected (not buffered)."""

SILENT_PEER_STEPS = 3
"""Lockstep: steps a live neighbour's aggregate may be waited for in vain before it no longer is."""

REALTIME_MAX_SKIP = 50
"""Realtime: an observation may skip at most this many steps past the next one (the agent fell
behind, or some were lost); lockstep observations come one step after the other."""

PROBE_SEED = 0x5EED
"""Mixed with the run seed and the agent id into the seed of the probe's shadow initial state."""

TAP_BOUND_TOLERANCE = 1e-9
"""Slack on the bound ‖S‖∞^k of tap k (every filter input is a tanh output, in [−1, 1])."""


def check_peers(ids: list[int], agent_id: int, agents: int, reason: str) -> None:
    """Raise ``DecodeError(reason)`` unless ``ids`` name other members of the team, each once
    (neighbours and candidates in an observation, first receivers in a RESET)."""
    if len(set(ids)) != len(ids):
        raise DecodeError(reason, "repeated")
    if any(n >= agents or n == agent_id for n in ids):
        raise DecodeError(reason)


@dataclass(frozen=True)
class Send:
    """A payload to publish: ``kind`` is "agg" (own aggregate key) or "act" (own action key)."""

    kind: str
    payload: bytes
    step: int
    to: tuple[int, ...] | None = None
    """Addressed routing: the agents an aggregate goes to, each on its own key (None: broadcast)."""


@dataclass(slots=True)
class _Held:
    message: AggregateMsg
    arrived_at: float


@dataclass(slots=True)
class _Pending:
    obs: ObservationMsg
    deadline: float
    neighbours: dict[int, float]


@dataclass(slots=True)
class _Choice:
    chosen: dict[int, tuple[_Held, int]] = field(default_factory=dict)
    """Neighbour → (aggregate, age)."""
    unresolved: bool = False
    """Whether something better may still come for some neighbour (the wait goes on)."""
    awaited: int = 0
    """Of those, messages not yet arrived (the inbox wakes the loop once they could all be here)."""
    next_release: float = math.inf
    """Realtime: the earliest emulated release of a held aggregate not yet released."""
    waiting_for: set[int] = field(default_factory=set)
    """Lockstep: neighbours whose aggregate, usable by now, has not arrived."""


class AgentProtocol:
    """One agent's decisions; ``clock`` (wall seconds, like ``time.time``) is the only time source."""

    def __init__(
        self,
        config: RunConfig,
        agent_id: int,
        weights: ModelWeights,
        time_step: float,
        horizon_steps: int,
        *,
        clock: Callable[[], float],
        episode: int = 0,
        token: str = "",
        resume_step: int = 0,
        nonce: str = "",
    ) -> None:
        if not 0 <= agent_id < config.agents:
            raise ValueError(f"agent id {agent_id} outside 0..{config.agents - 1}")
        self.config = config
        self.episode = episode
        """Messages of another episode (an earlier one's late traffic) are counted and ignored."""
        self.nonce = nonce
        """The episode's nonce (its RESET's): observations carry it, so one of another run is refused."""
        self.token = token
        """Sent with every action: the sim takes this agent's actions only with the token of its ack."""
        self._expect_from = resume_step
        self._jump_allowed = resume_step > 0
        """Whether the next observation may skip ahead (a rejoin that the sim announced in a RESET)."""
        self._parked: tuple[bytes, float] | None = None
        """The latest observation refused as ahead of time, reconsidered if a resync follows."""
        self._conflicted: set[tuple[int, int]] = set()
        """(sender, step) for which two different valid aggregates came: neither is used."""
        self.silent_peers: set[int] = set()
        """Live neighbours no longer waited for (see :meth:`_note_silent_peers`)."""
        self._missed_in_a_row: dict[int, int] = {}
        """Lockstep: neighbour → steps in a row its usable aggregate was waited for in vain."""
        self.agent_id = agent_id
        self.weights = weights
        self.clock = clock
        self.lockstep = config.mode is RunMode.LOCKSTEP
        self.time_step = time_step
        self.period = config.wall_clock_period(time_step)
        self.wall_per_robot_s = 1.0 if self.lockstep else config.realtime_slowdown
        """Wall seconds per second of the robots' time: an emulated delay is robot time, so under
        ``--slowdown S`` a 10 ms link holds an aggregate S·10 ms of wall time (one time base)."""
        """Realtime: seconds between two observations on the wall clock."""
        self.max_age = config.max_age_steps
        self.final_step = (config.steps or horizon_steps) - 1
        self.controller = DelayedAgent(weights)
        self.shadow: DelayedAgent | None = None
        """With ``config.probe``: the same GGNN from a state drawn in [−1, 1], fed the same inputs."""
        if config.probe:
            self.shadow = DelayedAgent(weights)
            rng = np.random.default_rng([PROBE_SEED, config.seed, agent_id])
            self.shadow.states = [rng.uniform(-1.0, 1.0, f) for f in weights.config.ggnn_features]
        self.impairment = LinkImpairment(config.impairment)
        self.counters = MessageCounters()
        self.latencies: list[float] = []
        self._latency_rng = random.Random(agent_id)
        self._seen_latencies = 0
        self._age_counters = [f"aggregate_age_{age}" for age in range(self.max_age + 1)]
        self._tap_sizes = [8 * weights.config.taps * w for w in self.controller.widths]
        self._tap_bound = self._tap_bounds(config.agents)
        self.held: dict[int, dict[int, _Held]] = {}
        """Step → sender → the first valid aggregate received for that step."""
        self.seen: dict[int, dict[int, float]] = {}
        """Step → this agent's neighbours at that step → link length (from its observations)."""
        self._decisions: dict[int, dict[int, LinkDecision]] = {}
        """Step → sender → the emulated link's decision (by step, so old ones go in one deletion)."""
        self.dead: set[int] = set()
        self.alive_since: dict[int, int] = {}
        """A peer that came back: the first step it can have sent an aggregate for since."""
        self.last_step = -1
        self.pending: _Pending | None = None
        self._open = _Choice()
        """What the last :meth:`poll` left open (read by :meth:`wake_at` and :meth:`awaited`)."""
        self._aggregate_sent_for = -1
        self.addressed = config.addressed
        """Addressed routing: aggregates come on ``agg/{sender}/{this agent}`` and go to the
        candidates; else on the broadcast keys ``agg/{sender}``."""
        self._senders = KeyIndex(
            functools.partial(RunKeys.aggregate_sender, receiver=agent_id if self.addressed else None),
            config.agents,
            capacity=2 * config.agents,
        )
        """The sender an aggregate key names (a key of the other routing, or addressed to another
        agent, names none)."""

    def _tap_bounds(self, agents: int) -> np.ndarray:
        """Per packed column, the largest |value| a genuine aggregate can hold: ‖S‖∞^k at tap k."""
        from swarm_runtime.model.support import support_norm_bound

        norm = support_norm_bound(self.weights.config.support, max(1, agents - 1))
        blocks = [
            np.repeat(norm ** np.arange(self.weights.config.taps, dtype=np.float64), w)
            for w in self.controller.widths
        ]
        return np.concatenate(blocks) * (1.0 + TAP_BOUND_TOLERANCE) + TAP_BOUND_TOLERANCE

    # ------------------------------------------------------------------ inputs
    def resume_is_new(self, step: int) -> bool:
        """Whether a resume at ``step`` lets this agent skip steps it has not seen. The sim
        repeats its offer every step until the agent acts: an offer made while an earlier one is
        unused, or for no later step than the next, is such a repeat."""
        seen = self.pending.obs.step if self.pending is not None else self.last_step
        return not self._jump_allowed and step > seen + 1

    def resync(self, step: int) -> list[Send]:
        """The sim announced (in a repeated RESET) that this agent resumes at ``step``."""
        self._expect_from = max(step, self.last_step + 1)
        self._jump_allowed = True
        parked, self._parked = self._parked, None
        if parked is not None:
            return self.on_observation(*parked)
        return []

    def on_observation(self, payload: bytes, arrived_at: float) -> list[Send]:
        """A payload from ``obs/{i}``; returns what to send now (the step's aggregate, if due)."""
        obs = self._decode_observation(payload, arrived_at)
        if obs is None:
            return []
        sends: list[Send] = []
        if self.pending is not None:
            # The sim moved on while we waited (lockstep timeout, realtime overrun): act now.
            self.counters.add("observations_overrun")
            sends += self._act()
        if not self.lockstep and self.clock() - arrived_at > self.period:
            # Realtime: the sim closed that step at most a period after sending it; skipping to
            # fresher observations beats working through a backlog (the robot holds zero control).
            self.counters.add("observations_expired")
            return sends
        neighbours = dict(zip(obs.neighbours, obs.distances, strict=True))
        self.seen[obs.step] = neighbours
        wait = (
            self.config.neighbour_timeout_s
            if self.lockstep
            else self.config.realtime_wait_fraction * self.period
        )
        self.pending = _Pending(obs, arrived_at + wait, neighbours)
        self._open = _Choice()
        if self._aggregate_sent_for != obs.step:
            sends.append(self._aggregate(obs.step, len(neighbours), obs.neighbours))
        return sends

    def on_aggregate(self, key: str, payload: bytes, arrived_at: float) -> None:
        """A payload from ``agg/*``: validated, then held for the steps it can still serve."""
        msg = self._decode_aggregate(key, payload)
        if msg is None or msg.sender == self.agent_id:
            return  # our own message comes back through the wildcard subscription
        counts = self.counters.counts
        if msg.step > self.last_step + UNEXPECTED_STEPS_AHEAD:
            counts["aggregates_unexpected_step"] += 1
            return
        if msg.step <= self.last_step:
            # after this agent acted on its step: a neighbour's may still serve a later step; one
            # from an agent that was no neighbour then (broadcast routing hears every agent) never
            self.counters.add("aggregates_late")
            if msg.step in self.seen and msg.sender not in self.seen[msg.step]:
                self.counters.add("aggregates_late_not_neighbour")
            if msg.step < self.last_step + 1 - self.max_age:
                self.counters.add("aggregates_too_old")
                return
        counts["aggregates_received"] += 1
        if msg.sender in self.silent_peers:
            self.silent_peers.discard(msg.sender)  # heard again: waited for again
            self._missed_in_a_row.pop(msg.sender, None)
        if (msg.sender, msg.step) in self._conflicted:
            self.counters.add("aggregates_conflicting")
            return
        at_step = self.held.setdefault(msg.step, {})
        first = at_step.get(msg.sender)
        if first is None:
            at_step[msg.sender] = _Held(msg, arrived_at)
        elif first.message.taps != msg.taps or first.message.degree != msg.degree:
            # Values first: an aggregate no genuine sender can send (out of range, not finite) is
            # invalid, and must not void a genuine one by conflicting with it.
            if not self._plausible(msg):
                self.counters.invalid(DecodeError("out_of_range"))
                return
            if not self._plausible(first.message):
                self.counters.invalid(DecodeError("out_of_range"))
                at_step[msg.sender] = _Held(msg, arrived_at)
                return
            # Two different aggregates claim the same sender and step: without an assured
            # identity neither is trusted (the first could be a forgery sent early).
            del at_step[msg.sender]
            self._conflicted.add((msg.sender, msg.step))
            self.counters.add("aggregates_conflicting", 2)
        else:
            self.counters.add("aggregates_duplicate")

    def _plausible(self, msg: AggregateMsg) -> bool:
        """Whether every tap value is one a genuine sender can hold (finite, within ‖S‖∞^k)."""
        taps = np.frombuffer(b"".join(msg.taps), dtype="<f8")
        return bool((np.abs(taps) <= self._tap_bound).all())

    def on_peer(self, peer: int, live: bool) -> None:
        """A neighbour's liveliness token appeared (``live``) or went away."""
        if not 0 <= peer < self.config.agents or peer == self.agent_id:
            return
        if live:
            if peer in self.dead:
                self.alive_since[peer] = self.last_step + 1  # a restart sent nothing for older steps
            self.dead.discard(peer)
        else:
            self.dead.add(peer)

    # ------------------------------------------------------------------ deciding
    def poll(self) -> list[Send]:
        """Act on the pending step if everything awaited is in or its deadline has passed."""
        if self.pending is None:
            return []
        now = self.clock()
        choice = self._choose(self.pending, now)
        if choice.unresolved and now < self.pending.deadline:
            self._open = choice
            return []
        return self._act(choice)

    def wake_at(self) -> float | None:
        """As of the last :meth:`poll`: when it may decide differently without new input."""
        if self.pending is None:
            return None
        return min(self.pending.deadline, self._open.next_release)

    def awaited(self) -> int:
        """As of the last :meth:`poll`: aggregates still awaited that have not arrived."""
        return 0 if self.pending is None else self._open.awaited

    def _decision(self, sender: int, step: int, distance: float) -> LinkDecision:
        at_step = self._decisions.setdefault(step, {})
        decision = at_step.get(sender)
        if decision is None:
            decision = at_step[sender] = self.impairment.decide(sender, self.agent_id, step, distance)
            if decision.dropped:
                self.counters.add("aggregates_dropped_emulated")
                self.counters.add(f"aggregates_dropped_{decision.reason}")
        return decision

    def _choose(self, pending: _Pending, now: float) -> _Choice:
        """The freshest usable aggregate per live neighbour (comm/links.py), and what is still open."""
        t = pending.obs.step
        choice = _Choice()
        # Locals: this loop runs for every neighbour at every step.
        dead, seen, held_at, conflicted = self.dead, self.seen, self.held, self._conflicted
        alive_since, lockstep, ages = self.alive_since, self.lockstep, range(self.max_age + 1)
        nothing: dict[int, _Held] = {}
        for j in sorted(pending.neighbours):
            if j in dead:
                continue
            for age in ages:
                s = t - age
                if s < 0 or (alive_since and s < alive_since.get(j, 0)):
                    break
                at_s = seen.get(s)
                if at_s is None or j not in at_s:
                    continue  # out of range (or unobserved) when it was sent: never heard
                decision = self._decision(j, s, at_s[j])
                if decision.dropped or (conflicted and (j, s) in conflicted):
                    continue
                held = held_at.get(s, nothing).get(j)
                if lockstep:
                    if decision.delay_s > 0 and s + delay_steps(decision.delay_s, self.time_step) > t:
                        continue  # the emulated link releases it at a later step
                    if held is None:
                        if j in self.silent_peers:
                            continue  # not waited for; an older one serves, if held
                        choice.unresolved = True
                        choice.awaited += 1
                        choice.waiting_for.add(j)
                        continue  # used only if the wait times out: an older one, if held
                elif held is None:
                    if age == 0:
                        choice.unresolved = True
                        choice.awaited += 1
                    continue
                else:
                    release = held.arrived_at + decision.delay_s * self.wall_per_robot_s
                    if release > now:
                        choice.unresolved = True
                        choice.next_release = min(choice.next_release, release)
                        continue
                choice.chosen[j] = (held, age)
                break
        return choice

    def _stack(self, pending: _Pending, choice: _Choice, now: float) -> tuple[_Choice, np.ndarray]:
        """The chosen aggregates' taps as rows; one with NaN/inf is discarded and an older one serves.

        Values are checked here, once per step for all rows, not on receipt: most aggregates a
        wildcard subscription brings are never combined.
        """
        t = pending.obs.step
        while True:
            used = sorted(choice.chosen)
            rows = b"".join(b"".join(choice.chosen[j][0].message.taps) for j in used)
            taps = np.frombuffer(rows, dtype="<f8").reshape(len(used), self.controller.packed_size)
            # One comparison rejects NaN, ±inf and out-of-range values alike; which and why,
            # only on failure.
            if (np.abs(taps) <= self._tap_bound).all():
                return choice, taps
            plausible = (np.abs(taps) <= self._tap_bound).all(axis=1)
            finite = np.isfinite(taps).all(axis=1)
            for j, ok, fin in zip(used, plausible, finite, strict=True):
                if not ok:
                    self.counters.invalid(DecodeError("not_finite" if not fin else "out_of_range"))
                    del self.held[t - choice.chosen[j][1]][j]
            choice = self._choose(pending, now)

    # ------------------------------------------------------------------ acting
    def _act(self, choice: _Choice | None = None) -> list[Send]:
        pending = self.pending
        assert pending is not None
        now = self.clock()
        if choice is None:
            choice = self._choose(pending, now)
        obs, t = pending.obs, pending.obs.step
        choice, taps = self._stack(pending, choice, now)
        used = sorted(choice.chosen)
        degrees = np.array([choice.chosen[j][0].message.degree for j in used], dtype=np.float64)
        action = self.controller.step_packed(np.asarray(obs.features), taps, degrees)
        probe_gap = None
        if self.shadow is not None:
            self.shadow.step_packed(np.asarray(obs.features), taps, degrees)
            probe_gap = max(
                float(np.max(np.abs(x - y)))
                for x, y in zip(self.controller.states, self.shadow.states, strict=True)
            )
        ages = [choice.chosen[j][1] if j in choice.chosen else NO_AGGREGATE for j in obs.neighbours]
        counts, latencies = self.counters.counts, []
        for j in used:
            held, age = choice.chosen[j]
            counts[self._age_counters[age]] += 1
            released = held.arrived_at
            if not self.lockstep:
                released += self._decisions[t - age][j].delay_s * self.wall_per_robot_s
            # in the robots' time, like the emulated delay it includes
            latencies.append((released - held.message.sent_at) / self.wall_per_robot_s)
        self._record_latencies(latencies)
        self._note_silent_peers(choice)
        unused = pending.neighbours.keys() - choice.chosen.keys()
        counts["aggregates_missed"] += len(unused - self.dead)
        counts["aggregates_not_neighbour"] += len(self.held.get(t, {}).keys() - pending.neighbours.keys())
        sends = [
            Send(
                "act",
                encode_fields(
                    ActionMsg,
                    episode=self.episode,
                    step=t,
                    agent=self.agent_id,
                    action=action.tolist(),
                    token=self.token,
                    heard=len(used),
                    expected=len(pending.neighbours),
                    ages=ages,
                    probe_gap=probe_gap,
                ),
                t,
            )
        ]
        counts["actions_sent"] += 1
        self.last_step = t
        self.pending = None
        self._forget_before(t + 1 - self.max_age)
        if t < self.final_step and not self.controller.support.needs_neighbour_degrees:
            # The taps for t+1 are known now; a support that needs the sender's degree at
            # t+1 must wait for the observation of t+1 instead.
            sends.append(self._aggregate(t + 1, len(pending.neighbours), obs.candidates))
        return sends

    def _note_silent_peers(self, choice: _Choice) -> None:
        """Lockstep: a live neighbour waited for in vain ``SILENT_PEER_STEPS`` times in a row (its
        token may be forged, its process dead) is no longer waited for, until it is heard again."""
        if self._missed_in_a_row:
            for j in choice.chosen:
                self._missed_in_a_row.pop(j, None)
        for j in choice.waiting_for.difference(choice.chosen):
            self._missed_in_a_row[j] = self._missed_in_a_row.get(j, 0) + 1
            if self._missed_in_a_row[j] >= SILENT_PEER_STEPS and j not in self.silent_peers:
                self.silent_peers.add(j)
                self.counters.add("peers_silent")

    def _aggregate(self, step: int, degree: int, receivers: list[int] | None) -> Send:
        """Own taps 0..K−1 of every signal (the state after step−1), for use at ``step``; under
        addressed routing for ``receivers`` only."""
        self._aggregate_sent_for = step
        payload = encode_fields(
            AggregateMsg,
            episode=self.episode,
            step=step,
            sender=self.agent_id,
            degree=degree,
            taps=self.outgoing_blobs(),
            sent_at=self.clock(),
        )
        return Send("agg", payload, step, tuple(receivers or ()) if self.addressed else None)

    def outgoing_blobs(self) -> list[bytes]:
        packed = self.controller.outgoing_packed()
        return [array_to_bytes(packed[sl]) for sl in self.controller.signal_slices]

    def _forget_before(self, step: int) -> None:
        for old in [s for s in self.held if s < step]:
            del self.held[old]
        for old in [s for s in self.seen if s < step]:
            del self.seen[old]
        for old in [s for s in self._decisions if s < step]:
            del self._decisions[old]
        if self._conflicted:
            self._conflicted = {k for k in self._conflicted if k[1] >= step}

    def _record_latencies(self, seconds: list[float]) -> None:
        """Keep each latency (in ms) in :attr:`latencies` with probability LATENCY_SAMPLES / seen, so
        that it stays a uniform sample of all of them (reservoir sampling)."""
        kept, rng = self.latencies, self._latency_rng
        for value in seconds:
            self._seen_latencies += 1
            if len(kept) < LATENCY_SAMPLES:
                kept.append(value * 1000.0)
            else:
                j = int(rng.random() * self._seen_latencies)
                if j < LATENCY_SAMPLES:
                    kept[j] = value * 1000.0

    # ------------------------------------------------------------------ validation
    def _decode_observation(self, payload: bytes, arrived_at: float) -> ObservationMsg | None:
        try:
            obs = decode(payload, ObservationMsg)
            if len(obs.features) != self.weights.config.input_features:
                raise DecodeError("wrong_shape", "features")
            if len(obs.distances) != len(obs.neighbours):
                raise DecodeError("wrong_shape", "distances")
            check_peers(obs.neighbours, self.agent_id, self.config.agents, "invalid_neighbour")
            if self.addressed:
                # Whom our next aggregate reaches is the sim's word; it must at least be a team.
                candidates = obs.candidates
                if candidates is None:
                    raise DecodeError("candidates", "missing")
                check_peers(candidates, self.agent_id, self.config.agents, "candidates")
            elif obs.candidates is not None:
                raise DecodeError("candidates", "not addressed")
        except DecodeError as exc:
            self.counters.invalid(exc)
            return None
        if obs.episode != self.episode or obs.nonce != self.nonce:
            self.counters.add("observations_other_episode")
            return None
        if obs.step > self.final_step:
            self.counters.invalid(DecodeError("beyond_horizon", str(obs.step)))
            return None
        after = self.pending.obs.step if self.pending is not None else self.last_step
        if obs.step <= after:
            self.counters.add("observations_stale")
            return None
        # One step after the other (lockstep), a bounded skip (realtime), or where a resync
        # said: an observation far ahead (a stale sim, a forgery) must not make the real ones stale.
        expected = max(after + 1, self._expect_from)
        if self._jump_allowed:
            ahead = obs.step < expected
        elif self.lockstep:
            ahead = obs.step != expected
        else:
            ahead = not expected <= obs.step <= expected + REALTIME_MAX_SKIP
        if ahead:
            self.counters.add("observations_unexpected_step")
            self._parked = (payload, arrived_at)
            return None
        self._jump_allowed = False
        self.counters.add("observations_received")
        return obs

    def _decode_aggregate(self, key: str, payload: bytes) -> AggregateMsg | None:
        try:
            msg = decode(payload, AggregateMsg)
            if self._senders.of(key) != msg.sender:
                raise DecodeError("sender_mismatch")
            if msg.sender >= self.config.agents:
                raise DecodeError("unknown_sender")
            if list(map(len, msg.taps)) != self._tap_sizes:  # one comparison; why, only on failure
                if len(msg.taps) != len(self._tap_sizes):
                    raise DecodeError("wrong_shape", "number of filter inputs")
                sizes = ", ".join(map(str, map(len, msg.taps)))
                raise DecodeError("wrong_shape", f"{sizes} bytes, expected {self._tap_sizes}")
        except DecodeError as exc:
            self.counters.invalid(exc)
            return None
        if msg.episode != self.episode:
            self.counters.add("aggregates_other_episode")
            return None
        return msg

    # ------------------------------------------------------------------ lifecycle
    def warm_up(self) -> None:
        """Run every per-step path once (first calls cost tens of ms), then reset all state."""
        payload = encode_fields(
            AggregateMsg, step=0, sender=0, degree=1, taps=self.outgoing_blobs(), sent_at=0.0
        )
        decode(payload, AggregateMsg)
        features = np.zeros(self.weights.config.input_features)
        obs = encode_fields(
            ObservationMsg, step=0, features=features.tolist(), neighbours=[], distances=[], sent_at=0.0
        )
        decode(obs, ObservationMsg)
        self.controller.step_packed(features, np.zeros((2, self.controller.packed_size)), np.ones(2))
        self.controller.reset()
