"""One agent process: the Zenoh adapter around :class:`~swarm_runtime.runtime.agent_protocol.AgentProtocol`.

Everything the agent decides per step (what to wait for, which aggregate is fresh enough,
when to act, what to count) lives in the protocol core, which has no network; this module
subscribes, publishes, keeps the process's lifecycle (readiness token, STOP, a lost
simulation server, SIGTERM) and feeds the core what arrives. The step protocol is
described in ``agent_protocol.py`` and docs/runtime.md.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable
from types import FrameType

from zenoh import Session

from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import DecodeError, ReportMsg, StopMsg, decode, encode
from swarm_runtime.comm.session import ZenohOptions, data_publisher, open_session, token_alive
from swarm_runtime.model.weights import ModelWeights, load_weights
from swarm_runtime.runtime import exit_codes
from swarm_runtime.runtime.agent_protocol import AgentProtocol, Send
from swarm_runtime.runtime.config import RunConfig, RunMode
from swarm_runtime.runtime.inbox import Delivery, Inbox


class Terminated(Exception):
    """SIGTERM arrived: leave the main loop through the ``finally`` blocks."""


def _raise_terminated(signum: int, frame: FrameType | None) -> None:
    # The first SIGTERM starts the shutdown; a second (a launcher's, after a user's) must not
    # interrupt it halfway.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated


class AgentNode:
    """The agent process's I/O; :meth:`run` returns the exit code."""

    def __init__(
        self,
        config: RunConfig,
        agent_id: int,
        zenoh: ZenohOptions,
        time_step: float,
        horizon_steps: int,
        weights: ModelWeights | None = None,
    ) -> None:
        self.config = config
        self.agent_id = agent_id
        self.zenoh = zenoh
        self.weights = weights if weights is not None else load_weights(config.model)
        self.core = AgentProtocol(config, agent_id, self.weights, time_step, horizon_steps)
        self.keys = RunKeys(config.run_id)
        self.inbox = Inbox()
        self.sim_seen = False
        self.sim_alive = False
        self._session: Session | None = None

    @property
    def counters(self):  # type: ignore[no-untyped-def]
        """The core's message counters (what the report sends)."""
        return self.core.counters

    def _on_aggregate(self, delivery: Delivery) -> None:
        self.core.on_aggregate(delivery.key, delivery.payload, delivery.arrived_at)

    def _handle(self, delivery: Delivery) -> int | None:
        """Process one non-observation delivery; returns an exit code to stop with, if any."""
        if delivery.kind == "alive_agent":
            peer = RunKeys.last_index(delivery.key)
            if peer is not None:
                self.core.on_peer(peer, delivery.live)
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

    # ------------------------------------------------------------------ lifecycle
    def run(self) -> int:
        """Join the run, signal readiness, act until STOP; returns an exit code."""
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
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
                publishers = {"agg": agg_pub.put, "act": act_pub.put}

                def publish(sends: list[Send]) -> None:
                    for send in sends:
                        publishers[send.kind](send.payload)

                self.core.warm_up()
                # Readiness: declared last, after every subscriber, so a peer that sees it can reach us.
                token = session.liveliness().declare_token(keys.alive_agent(self.agent_id))
                try:
                    code = self._loop(publish)
                    self.inbox.process_held(self._on_aggregate)  # so the report counts everything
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
        for reason, count in self.inbox.dropped.items():
            self.counters.add(f"inbox_dropped_{reason}", count)
        report_pub.put(
            encode(
                ReportMsg(
                    agent=self.agent_id, counters=self.counters.as_dict(), latency_ms=self.core.latencies
                )
            )
        )
        deadline = time.time() + self.config.stop_grace_s
        while self.sim_alive and (remaining := deadline - time.time()) > 0:
            delivery = self.inbox.get(timeout=remaining)
            if delivery is not None and delivery.kind == "alive_sim":
                self.sim_alive = delivery.live

    def _loop(self, publish: Callable[[list[Send]], None]) -> int:
        core = self.core
        started = time.time()
        while True:
            timeout = 1.0
            if core.pending is not None:
                self.inbox.process_held(self._on_aggregate)
                publish(core.poll())
                if core.pending is not None:
                    # Woken once the awaited aggregates could all be here, not by each one.
                    if self.inbox.process_held(self._on_aggregate, wake_after=core.awaited() or math.inf):
                        continue
                    wake = core.wake_at()
                    timeout = 1.0 if wake is None else wake - time.time()
            delivery = self.inbox.get(timeout=timeout)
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
                # Aggregates held so far may belong to this step: hand them over first.
                self.inbox.process_held(self._on_aggregate)
                publish(core.on_observation(delivery.payload, delivery.arrived_at))
                continue
            if delivery.kind == Inbox.WAKE:
                continue
            code = self._handle(delivery)
            if code is not None:
                return code
