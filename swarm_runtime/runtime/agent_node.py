"""One agent process: a robot's GGNN controller exchanging unit-delayed aggregates over Zenoh.

Per step t (see docs/runtime.md for the full protocol):

1. the simulation server sends ``obs/{i}``: features w_i(t), neighbours N_i(t), link lengths;
2. the agent's ``agg/{i}`` for step t carries its taps 0..K−1 of every filter input from
   step t−1 (one message per step: the unit-delayed filter of Sect. V). Those are known as
   soon as step t−1 is done, so the agent publishes them right after its action for t−1,
   while the sim integrates; only a support that needs the sender's degree |N_i(t)|
   (the symmetric normalized Laplacian) makes it wait for the observation of step t;
3. it collects its neighbours' ``agg`` for step t, each passed through the emulated link
   (dropped or delayed, deterministically per (sender, receiver, t));
4. it steps its own GGNN state with what it heard and publishes ``act/{i}``.

Missing aggregates. In lockstep mode the agent waits until every live neighbour's message
has arrived (or been dropped by the emulated link), at most ``neighbour_timeout_s``. In
realtime mode it waits ``realtime_wait_fraction · T`` after the observation. A neighbour
not heard by then is left out of the filter for that step and the agent normalizes by the
neighbours it did hear, as if that link were down (the support stays a support of a
subgraph, so the δISS certificate still holds); messages that come later are counted late.
"""

from __future__ import annotations

import math
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from types import FrameType

import numpy as np
from zenoh import Session

from swarm_runtime.comm.impairment import LinkImpairment
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import (
    ActionMsg,
    AggregateMsg,
    DecodeError,
    MessageCounters,
    ObservationMsg,
    ReportMsg,
    StopMsg,
    array_to_bytes,
    decode,
    encode,
    encode_fields,
)
from swarm_runtime.comm.session import ZenohOptions, data_publisher, open_session, token_alive
from swarm_runtime.model.numpy_ggnn import DelayedAgent
from swarm_runtime.model.weights import ModelWeights, load_weights
from swarm_runtime.runtime import exit_codes
from swarm_runtime.runtime.config import RunConfig, RunMode
from swarm_runtime.runtime.inbox import Delivery, Inbox

LATENCY_SAMPLES = 2000


class Terminated(Exception):
    """SIGTERM arrived: leave the main loop through the ``finally`` blocks."""


def _raise_terminated(signum: int, frame: FrameType | None) -> None:
    raise Terminated


@dataclass
class _Heard:
    message: AggregateMsg
    arrived_at: float
    released_at: float | None = None
    dropped: bool = False


@dataclass
class _StepBuffer:
    by_sender: dict[int, _Heard] = field(default_factory=dict)


class AgentNode:
    """The agent process's logic; :meth:`run` returns the exit code."""

    def __init__(
        self,
        config: RunConfig,
        agent_id: int,
        zenoh: ZenohOptions,
        time_step: float,
        horizon_steps: int,
        weights: ModelWeights | None = None,
    ) -> None:
        if not 0 <= agent_id < config.agents:
            raise ValueError(f"agent id {agent_id} outside 0..{config.agents - 1}")
        self.config = config
        self.agent_id = agent_id
        self.zenoh = zenoh
        self.period = config.wall_clock_period(time_step)
        """Realtime: seconds between two observations on the wall clock."""
        self.final_step = (config.steps or horizon_steps) - 1
        self.weights = weights if weights is not None else load_weights(config.model)
        self.controller = DelayedAgent(self.weights)
        self.keys = RunKeys(config.run_id)
        self.impairment = LinkImpairment(config.impairment)
        self.counters = MessageCounters()
        self.latencies: list[float] = []
        self._latency_rng = random.Random(agent_id)
        self._seen_latencies = 0
        self.inbox = Inbox()
        self.buffers: dict[int, _StepBuffer] = {}
        self.dead: set[int] = set()
        self.last_step = -1
        self.sim_seen = False
        self.sim_alive = False
        self._session: Session | None = None
        self._neighbours_at: dict[int, set[int]] = {}
        self._pending_obs: Delivery | None = None
        self._aggregate_sent_for = -1
        self._tap_shapes = [(self.weights.config.taps, w) for w in self.controller.widths]

    # ------------------------------------------------------------------ decoding
    def _decode_aggregate(self, delivery: Delivery) -> AggregateMsg | None:
        try:
            msg = decode(delivery.payload, AggregateMsg)
            if RunKeys.last_index(delivery.key) != msg.sender:
                raise DecodeError("sender_mismatch")
            if msg.sender >= self.config.agents:
                raise DecodeError("unknown_sender")
            if len(msg.taps) != len(self._tap_shapes):
                raise DecodeError("wrong_shape", "number of filter inputs")
            for blob, (k, width) in zip(msg.taps, self._tap_shapes, strict=True):
                # sizes now; values (NaN/inf) when used, so the aggregates of non-neighbours,
                # most of what a wildcard subscription brings, cost no array work
                if len(blob) != 8 * k * width:
                    raise DecodeError("wrong_shape", f"{len(blob)} bytes for ({k}, {width})")
        except DecodeError as exc:
            self.counters.invalid(exc)
            return None
        return msg

    def _on_aggregate(self, delivery: Delivery) -> None:
        msg = self._decode_aggregate(delivery)
        if msg is None:
            return
        if msg.sender == self.agent_id:
            return  # our own message comes back through the wildcard subscription
        if msg.step <= self.last_step:
            was_neighbour = msg.sender in self._neighbours_at.get(msg.step, ())
            self.counters.add("aggregates_late" if was_neighbour else "aggregates_not_neighbour")
            return
        if msg.step > self.last_step + 3:
            self.counters.add("aggregates_unexpected_step")
            return
        self.counters.add("aggregates_received")
        buffer = self.buffers.setdefault(msg.step, _StepBuffer())
        buffer.by_sender.setdefault(msg.sender, _Heard(msg, delivery.arrived_at))

    def _record_latency(self, seconds: float) -> None:
        # Reservoir sampling keeps a uniform sample of every latency seen.
        self._seen_latencies += 1
        if len(self.latencies) < LATENCY_SAMPLES:
            self.latencies.append(seconds * 1000.0)
        else:
            j = self._latency_rng.randrange(self._seen_latencies)
            if j < LATENCY_SAMPLES:
                self.latencies[j] = seconds * 1000.0

    # ------------------------------------------------------------------ one step
    def _resolve(self, step: int, required: dict[int, float], now: float) -> tuple[bool, float | None, int]:
        """Apply link decisions to what arrived; returns (all resolved?, next release, not yet arrived)."""
        buffer = self.buffers.setdefault(step, _StepBuffer())
        next_release: float | None = None
        done = True
        missing = 0
        for sender, distance in required.items():
            if sender in self.dead:
                continue
            heard = buffer.by_sender.get(sender)
            if heard is None:
                done = False
                missing += 1
                continue
            if heard.dropped or (heard.released_at is not None and heard.released_at <= now):
                continue
            if heard.released_at is None:
                decision = self.impairment.decide(sender, self.agent_id, step, distance)
                if decision.dropped:
                    heard.dropped = True
                    self.counters.add("aggregates_dropped_emulated")
                    continue
                heard.released_at = heard.arrived_at + decision.delay_s
                if heard.released_at <= now:
                    continue
            done = False
            next_release = heard.released_at if next_release is None else min(next_release, heard.released_at)
        return done, next_release, missing

    def _publish_aggregate(self, step: int, degree: int, publish_agg) -> None:  # type: ignore[no-untyped-def]
        """Send taps 0..K−1 of every signal (the state after step−1) for use at ``step``."""
        publish_agg(
            encode_fields(
                AggregateMsg,
                step=step,
                sender=self.agent_id,
                degree=degree,
                taps=self._outgoing_blobs(),
                sent_at=time.time(),
            )
        )
        self._aggregate_sent_for = step

    def _outgoing_blobs(self) -> list[bytes]:
        packed = self.controller.outgoing_packed()
        return [array_to_bytes(packed[sl]) for sl in self.controller.signal_slices]

    def _stack(self, heard: list[_Heard]) -> tuple[np.ndarray, np.ndarray]:
        """The heard messages as (m, packed) taps and (m,) degrees; non-finite ones dropped, counted."""
        rows = b"".join(b"".join(h.message.taps) for h in heard)
        taps = np.frombuffer(rows, dtype="<f8").reshape(len(heard), self.controller.packed_size)
        degrees = np.array([h.message.degree for h in heard], dtype=np.float64)
        finite = np.isfinite(taps).all(axis=1)
        if not finite.all():
            for _ in range(int((~finite).sum())):
                self.counters.invalid(DecodeError("not_finite"))
            taps, degrees = taps[finite], degrees[finite]
            heard = [h for h, ok in zip(heard, finite, strict=True) if ok]
        for h in heard:
            released = h.released_at if h.released_at is not None else h.arrived_at
            self._record_latency(released - h.message.sent_at)
        return taps, degrees

    def _take_held_aggregates(self, wake_after: float = math.inf) -> int:
        """Process the aggregates the inbox held back; returns how many there were."""
        return self.inbox.process_held(self._on_aggregate, wake_after)

    def _handle(self, delivery: Delivery) -> int | None:
        """Process one non-observation delivery; returns an exit code to stop with, if any."""
        if delivery.kind == Inbox.WAKE:
            self._take_held_aggregates()
        elif delivery.kind == "alive_agent":
            peer = RunKeys.last_index(delivery.key)
            if peer is not None:
                (self.dead.discard if delivery.live else self.dead.add)(peer)
        elif delivery.kind == "alive_sim":
            self.sim_alive = delivery.live
            if delivery.live:
                self.sim_seen = True
            elif self.sim_seen:
                # A sim that ends normally sends STOP just before its token goes; the two travel
                # as different resources and may arrive in either order.
                if self._stop_follows(grace=0.5):
                    return exit_codes.OK
                if self._session is not None and token_alive(self._session, self.keys.alive_sim, 1.0):
                    self.counters.add("liveliness_false_alarms")
                    self.sim_alive = True
                    return None
                print(f"agent {self.agent_id}: simulation server lost; exiting", file=sys.stderr)
                return exit_codes.PEER_LOST
        elif delivery.kind == "stop":
            try:
                decode(delivery.payload, StopMsg)
            except DecodeError as exc:
                self.counters.invalid(exc)
                return None
            return exit_codes.OK
        return None

    def _stop_follows(self, grace: float) -> bool:
        deadline = time.time() + grace
        while (remaining := deadline - time.time()) > 0:
            delivery = self.inbox.get(timeout=remaining)
            if delivery is None:
                break
            if delivery.kind == "stop":
                try:
                    decode(delivery.payload, StopMsg)
                    return True
                except DecodeError as exc:
                    self.counters.invalid(exc)
        return False

    def _step(self, obs: ObservationMsg, obs_arrived: float, publish_agg, publish_act) -> int | None:  # type: ignore[no-untyped-def]
        step = obs.step
        neighbours = dict(zip(obs.neighbours, obs.distances, strict=True))
        if self._aggregate_sent_for != step:
            self._publish_aggregate(step, len(neighbours), publish_agg)
        lockstep = self.config.mode is RunMode.LOCKSTEP
        wait = (
            self.config.neighbour_timeout_s if lockstep else self.config.realtime_wait_fraction * self.period
        )
        deadline = obs_arrived + wait
        while True:
            self._take_held_aggregates()
            now = time.time()
            done, next_release, missing = self._resolve(step, neighbours, now)
            if done or now >= deadline:
                break
            # Woken once the missing aggregates could all be here, not by each one.
            if self._take_held_aggregates(wake_after=missing or math.inf):
                continue
            until = deadline if next_release is None else min(deadline, next_release)
            delivery = self.inbox.get(timeout=until - now)
            if delivery is None:
                continue
            if delivery.kind == "obs":
                self.counters.add("observations_overrun")  # the sim moved on while we waited
                self._pending_obs = delivery
                break
            code = self._handle(delivery)
            if code is not None:
                return code
        now = time.time()
        buffer = self.buffers.get(step, _StepBuffer())
        heard: list[_Heard] = []
        for sender in sorted(neighbours):
            h = buffer.by_sender.get(sender)
            if h is None or h.dropped or h.released_at is None or h.released_at > now:
                if sender not in self.dead and not (h is not None and h.dropped):
                    self.counters.add("aggregates_missed")
                continue
            heard.append(h)
        neighbour_taps, degrees = self._stack(heard)
        action = self.controller.step_packed(np.asarray(obs.features), neighbour_taps, degrees)
        publish_act(
            encode_fields(
                ActionMsg,
                step=step,
                agent=self.agent_id,
                action=action.tolist(),
                heard=len(degrees),
                expected=len(neighbours),
            )
        )
        self.counters.add("actions_sent")
        self.counters.add("aggregates_not_neighbour", len(set(buffer.by_sender) - set(neighbours)))
        self._neighbours_at[step] = set(neighbours)
        self._neighbours_at.pop(step - 3, None)
        self.last_step = step
        if step < self.final_step and not self.controller.support.needs_neighbour_degrees:
            # The taps for t+1 are known now; sending them while the sim integrates takes
            # the exchange off the step's critical path. A support that needs the
            # sender's degree at t+1 must wait for the observation of t+1 instead.
            self._publish_aggregate(step + 1, len(neighbours), publish_agg)
        for old in [s for s in self.buffers if s <= step]:
            del self.buffers[old]
        self._take_held_aggregates()  # and hold the next ones quietly until the next observation
        return None

    def _observation(self, delivery: Delivery) -> ObservationMsg | None:
        try:
            obs = decode(delivery.payload, ObservationMsg)
            if len(obs.features) != self.weights.config.input_features:
                raise DecodeError("wrong_shape", "features")
            if len(obs.distances) != len(obs.neighbours):
                raise DecodeError("wrong_shape", "distances")
            if any(n >= self.config.agents or n == self.agent_id for n in obs.neighbours):
                raise DecodeError("invalid_neighbour")
        except DecodeError as exc:
            self.counters.invalid(exc)
            return None
        if obs.step <= self.last_step:
            self.counters.add("observations_stale")
            return None
        self.counters.add("observations_received")
        return obs

    # ------------------------------------------------------------------ lifecycle
    def run(self) -> int:
        """Join the run, signal readiness, act until STOP; returns an exit code."""
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
        self._pending_obs = None
        try:
            with open_session(self.zenoh) as session:
                self._session = session
                keys = self.keys
                subscribers = [
                    session.declare_subscriber(keys.observation(self.agent_id), self.inbox.sink("obs")),
                    session.declare_subscriber(keys.aggregates, self.inbox.held_sink("agg")),
                    session.declare_subscriber(keys.stop, self.inbox.sink("stop")),
                    session.liveliness().declare_subscriber(
                        keys.alive_agents, self.inbox.liveliness_sink("alive_agent"), history=True
                    ),
                    session.liveliness().declare_subscriber(
                        keys.alive_sim, self.inbox.liveliness_sink("alive_sim"), history=True
                    ),
                ]
                lossless = self.config.mode is RunMode.LOCKSTEP
                agg_pub = data_publisher(session, keys.aggregate(self.agent_id), lossless)
                act_pub = data_publisher(session, keys.action(self.agent_id), True, control_loop=True)
                # Blocking, not dropped: the report is sent once, into a network that may still
                # be busy with the last step's traffic.
                report_pub = data_publisher(session, keys.report(self.agent_id), lossless=True)
                self._warm_up()
                # Readiness: declared last, after every subscriber, so a peer that sees it can reach us.
                token = session.liveliness().declare_token(keys.alive_agent(self.agent_id))
                try:
                    code = self._loop(agg_pub.put, act_pub.put)
                    self._take_held_aggregates()  # so the report counts everything received
                    self._report(report_pub)
                    return code
                finally:
                    token.undeclare()
                    for sub in subscribers:
                        sub.undeclare()
        except Terminated:
            return exit_codes.TERMINATED
        except KeyboardInterrupt:
            return exit_codes.INTERRUPTED
        finally:
            signal.signal(signal.SIGTERM, previous)

    def _report(self, report_pub) -> None:  # type: ignore[no-untyped-def]
        """Send the message statistics, then keep the session until the sim has left.

        Closing a session drops what it has not sent yet, so the agent stays (at most
        ``stop_grace_s``) until the sim, which leaves once it has every report, is gone.
        """
        report_pub.put(
            encode(
                ReportMsg(
                    agent=self.agent_id,
                    counters=self.counters.as_dict(),
                    latency_ms=self.latencies,
                )
            )
        )
        deadline = time.time() + self.config.stop_grace_s
        while self.sim_alive and (remaining := deadline - time.time()) > 0:
            delivery = self.inbox.get(timeout=remaining)
            if delivery is not None and delivery.kind == "alive_sim":
                self.sim_alive = delivery.live

    def _warm_up(self) -> None:
        """Run every per-step code path once before declaring readiness, then reset.

        First calls (NumPy's BLAS set-up, msgpack and pydantic paths) cost tens of ms each;
        paid during the first realtime steps they made every agent miss them.
        """
        payload = encode_fields(
            AggregateMsg, step=0, sender=0, degree=1, taps=self._outgoing_blobs(), sent_at=0.0
        )
        decode(payload, AggregateMsg)
        features = np.zeros(self.weights.config.input_features)
        obs = encode_fields(
            ObservationMsg, step=0, features=features.tolist(), neighbours=[], distances=[], sent_at=0.0
        )
        decode(obs, ObservationMsg)
        self.controller.step_packed(features, np.zeros((2, self.controller.packed_size)), np.ones(2))
        self.controller.reset()

    def _expired(self, delivery: Delivery) -> bool:
        """Realtime: an observation that arrived over a period ago cannot be answered in time.

        The sim closed that step at most one period after sending it, so an agent that fell
        behind skips to fresher observations instead of working through a backlog (its robot
        holds zero control meanwhile, as the sim records). Judged on this agent's own clock.
        """
        if self.config.mode is RunMode.LOCKSTEP:
            return False
        if time.time() - delivery.arrived_at <= self.period:
            return False
        self.counters.add("observations_expired")
        return True

    def _loop(self, publish_agg, publish_act) -> int:  # type: ignore[no-untyped-def]
        started = time.time()
        while True:
            delivery: Delivery | None
            if self._pending_obs is not None:
                delivery, self._pending_obs = self._pending_obs, None
            else:
                delivery = self.inbox.get(timeout=1.0)
            if delivery is None:
                if not self.sim_seen and time.time() - started > self.config.ready_timeout_s:
                    print(
                        f"agent {self.agent_id}: no simulation server after "
                        f"{self.config.ready_timeout_s:g} s; exiting",
                        file=sys.stderr,
                    )
                    return exit_codes.NOT_READY
                continue
            if delivery.kind == "obs":
                obs = self._observation(delivery)
                if obs is None:
                    continue
                if self._expired(delivery):
                    continue
                code = self._step(obs, delivery.arrived_at, publish_agg, publish_act)
            else:
                code = self._handle(delivery)
            if code is not None:
                return code
