"""One agent process: the Zenoh adapter around :class:`~swarm_runtime.protocol.agent.AgentProtocol`.

Everything the agent decides per step (what to wait for, which aggregate is fresh enough,
when to act, what to count) lives in the protocol core, which has no network; this module
subscribes, publishes, keeps the process's lifecycle (readiness token, RESET, END, STOP, a
lost simulation server, SIGTERM) and feeds the core what arrives.

A process serves many episodes. Each RESET names the episode, its run config and the
weights (version and SHA-256); the agent takes the weights from its cache or queries the
sim server for them (chunked, hash-checked), checks that they fit the task, computes their
δISS certificate, builds a fresh protocol core (GGNN state zero) and acknowledges. END
closes an episode (the agent reports and waits for the next RESET); STOP ends the process.
The step protocol is described in ``agent_protocol.py`` and docs/runtime.md.
"""

from __future__ import annotations

import contextlib
import functools
import math
import secrets
import signal
import sys
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from zenoh import Session

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key, open_broadcast
from swarm_runtime.comm.blobs import BlobUnavailable, fetch_blob, sha256
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import (
    AggregateMsg,
    DecodeError,
    EpisodeAckMsg,
    EpisodeEndMsg,
    Message,
    MessageCounters,
    ObservationMsg,
    ReportMsg,
    ResetMsg,
    StopMsg,
    decode,
    encode,
)
from swarm_runtime.comm.session import ZenohOptions, data_publisher, open_session, token_alive
from swarm_runtime.model.weights import ModelFileError, ModelWeights, weights_from_bytes
from swarm_runtime.nodes.inbox import Delivery, Inbox
from swarm_runtime.protocol.agent import AgentProtocol, Send, check_peers
from swarm_runtime.protocol.episodes import AgentEpisodes, EndVerdict, ResetVerdict
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.run_config import RunConfig, episode_config
from swarm_runtime.stability.certificate import ModelCertificate, certify
from swarm_runtime.supervise.signals import Terminated, raise_terminated
from swarm_runtime.tasks import task_class, task_config

WEIGHTS_CACHED = 2
"""Model versions an agent keeps (the current and the previous one)."""

WEIGHTS_FETCH_TIMEOUT_S = 10.0


class AgentNode:
    """The agent process's I/O; :meth:`run` returns the exit code.

    ``local_model`` (a file this host has) seeds the weights cache, so a RESET that names
    its hash needs no transfer; ``ready_timeout_s`` bounds the wait for a simulation server,
    ``stop_grace_s`` the stay after STOP (until the sim has the report) and ``sim_loss_grace_s``
    the wait for a sim whose token went (a partition heals; a dead sim stays gone).
    """

    def __init__(
        self,
        keys: RunKeys,
        agent_id: int,
        zenoh: ZenohOptions,
        local_model: Path | None = None,
        ready_timeout_s: float = 60.0,
        stop_grace_s: float = 3.0,
        sim_loss_grace_s: float = 3.0,
        record_to: Path | None = None,
        key: Key | None = None,
        clock: Callable[[], float] = time.time,
        fetch_weights: Callable[[int, str], bytes] | None = None,
    ) -> None:
        if agent_id < 0:
            raise ValueError(f"agent id {agent_id} is negative")
        self.key = key
        """This agent's secret (comm/auth.py): RESET, END, STOP and observations count only with its
        tag, and what it sends carries it; None: unauthenticated (the episode rules still hold)."""
        self.episodes = AgentEpisodes(agent_id)
        """Which RESET, END and STOP this agent obeys (protocol/episodes.py)."""
        self.keys = keys
        self.agent_id = agent_id
        self.zenoh = zenoh
        self.clock = clock
        self.fetch_weights = fetch_weights or self._fetch_from_sim
        """(version, SHA-256) → the bytes of weights this agent lacks; default: queried from the sim."""
        """Wall-clock seconds (messages carry wall-clock send times): every wait and grace, and the
        protocol core's clock."""
        self.ready_timeout_s = ready_timeout_s
        self.stop_grace_s = stop_grace_s
        self.sim_loss_grace_s = sim_loss_grace_s
        self.record_to = record_to
        """Where this agent writes its part of the run's recording (None: it records nothing)."""
        self._record: Any = None
        self._episode_diss: list[float] = []
        self._episode_weights = ""
        """The current episode's weights digest and certificate (𝒜_δ per layer), for the report."""
        self.sim_missing_since: float | None = None
        """When the sim's token went and no query found it; None while it is there."""
        self.weights_cache: OrderedDict[str, ModelWeights] = OrderedDict()
        self._certificates: dict[str, ModelCertificate] = {}
        self.local_weights: ModelWeights | None = None
        if local_model is not None:
            blob = Path(local_model).read_bytes() if Path(local_model).is_file() else b""
            self.local_weights = weights_from_bytes(blob, str(local_model)) if blob else None
            if self.local_weights is None:
                raise ModelFileError(f"{local_model}: no such file")
            digest = sha256(blob)
            self.weights_cache[digest] = self.local_weights
            self._certificate(digest, self.local_weights)  # at start: a bad model shows at once
        self.node_counters = MessageCounters()
        """What the node itself counts (RESETs, messages outside an episode); added to each report."""
        self.core: AgentProtocol | None = None
        self.send: Callable[[list[Send]], None] = lambda sends: None
        """Publishes what the protocol core returns (set once the session is open)."""
        self._progress = (0, clock())
        """(observations accepted, when that count last grew), for the stalled-sim watchdog."""
        self.dead_peers: set[int] = set()
        self.inbox = Inbox()
        self.sim_seen = False
        self.sim_alive = False
        self.session: Session | None = None
        """Open while the agent runs: weights are fetched and vanished tokens checked on it."""
        self._aggregates: Any = None
        """The subscriber to the episode's aggregates while this agent takes part (None otherwise)."""
        self._aggregates_key: str | None = None
        self.outlets: dict[str, Callable[[bytes], Any]] = {}
        """Where the agent's control traffic goes: ``act``, ``report`` and ``ack`` publishers' puts."""
        self._aggregate_publishers: dict[tuple[int | None, bool], Any] = {}
        """(receiver, lossless) → publisher; receiver None: the broadcast key."""

    @property
    def episode(self) -> int:
        """The last episode this agent was RESET for (−1: none yet)."""
        return self.episodes.episode

    @property
    def nonce(self) -> str | None:
        """The current episode's nonce: END and STOP must carry it (a late forger cannot know it)."""
        return self.episodes.nonce

    def aggregate_publisher(self, receiver: int | None, lossless: bool) -> Any:
        """Declared once; addressed, an agent sends to its candidates only."""
        found = self._aggregate_publishers.get((receiver, lossless))
        if found is None:
            assert self.session is not None
            key = (
                self.keys.aggregate(self.agent_id)
                if receiver is None
                else self.keys.aggregate_to(self.agent_id, receiver)
            )
            found = self._aggregate_publishers[(receiver, lossless)] = data_publisher(
                self.session, key, lossless=lossless
            )
        return found

    def _first_receivers(self, msg: ResetMsg, config: RunConfig) -> list[int]:
        """This agent's row of the RESET's ``receivers`` (empty without them); receivers under
        broadcast routing, a table that is not one row per agent of the team, or a row that names
        this agent, one outside the team or one twice, make a malformed RESET."""
        agents = config.agents
        if msg.receivers is None:
            return []
        if not config.addressed:
            raise DecodeError("receivers", "not addressed")
        if self.agent_id >= agents:
            return []
        if len(msg.receivers) != agents:
            raise DecodeError("receivers", "not one row per agent")
        row = msg.receivers[self.agent_id]
        check_peers(row, self.agent_id, agents, "receivers")
        return row

    @property
    def counters(self) -> MessageCounters:
        """The episode's counters (the node's own between episodes)."""
        return self.core.counters if self.core is not None else self.node_counters

    # ------------------------------------------------------------------ episodes
    def _fetch_from_sim(self, version: int, digest: str) -> bytes:
        assert self.session is not None
        return fetch_blob(
            self.session, self.keys.weights(version), f"weights-{version}", digest, WEIGHTS_FETCH_TIMEOUT_S
        )

    def _weights(self, version: int, digest: str) -> ModelWeights:
        if digest in self.weights_cache:
            self.weights_cache.move_to_end(digest)
            return self.weights_cache[digest]
        weights = weights_from_bytes(self.fetch_weights(version, digest), f"weights version {version}")
        self.weights_cache[digest] = weights
        while len(self.weights_cache) > WEIGHTS_CACHED:
            self.weights_cache.popitem(last=False)
        self.node_counters.add("weights_fetched")
        return weights

    def _certificate(self, digest: str, weights: ModelWeights) -> ModelCertificate:
        """The weights' certificate, computed once per version (not once per episode)."""
        cached = self._certificates.get(digest)
        if cached is None:
            cached = self._certificates[digest] = certify(weights)
            for old in [d for d in self._certificates if d not in self.weights_cache]:
                del self._certificates[old]
        return cached

    def from_sim(self, key_expr: str, payload: bytes, broadcast: bool) -> bytes:
        """A sim message's payload, its tag checked in a keyed run (DecodeError ``unauthenticated``)."""
        if self.key is None:
            return payload
        if broadcast:
            return open_broadcast(self.key, self.agent_id, key_expr, payload)
        return self.key.open(key_expr, payload)

    def _to_sim(self, key_expr: str, payload: bytes) -> bytes:
        return payload if self.key is None else self.key.seal(key_expr, payload)

    def _on_reset(self, payload: bytes) -> None:
        try:
            msg = decode(self.from_sim(self.keys.reset, payload, broadcast=True), ResetMsg)
            config = episode_config(msg.config, self.keys.run_id)
            receivers = self._first_receivers(msg, config)
        except DecodeError as exc:
            self.node_counters.invalid(exc)
            return
        previous = (self.episodes.episode, self.episodes.nonce)
        verdict = self.episodes.on_reset(msg.episode, msg.nonce, msg.rejoining, config.agents)
        repeated = (
            verdict is ResetVerdict.RESYNC and self.core is not None and not self.core.resume_is_new(msg.step)
        )
        self.node_counters.add("resyncs_repeated" if repeated else verdict.value)
        if verdict is ResetVerdict.CONFLICT:
            self._conflicting_reset(msg)
            return
        if verdict is ResetVerdict.RESYNC and self.core is not None:
            # the sim resumes us at a later step (we missed some): the next observation may skip
            self.send(self.core.resync(msg.step))
        if verdict not in (ResetVerdict.START, ResetVerdict.SIT_OUT):
            return
        if self.core is not None:
            self._send_report(*previous)  # a new episode ends the previous one, also without END
        self.core = None
        if verdict is ResetVerdict.SIT_OUT:
            # A smaller team: this agent sits the episode out, and stops hearing the team's
            # aggregates (the router need not copy every one of them to it).
            self.node_counters.add("resets")
            self.hear_aggregates(None)
            return
        self.hear_aggregates(config.addressed)  # before the ack: the router knows it before step 0
        weights, spec, cert, refused = self._episode_model(msg, config)
        token = secrets.token_hex(16)
        if refused is None:
            assert weights is not None and spec is not None
            # a process that joins an episode under way (it was restarted) starts where the sim says
            resume = msg.step if self.agent_id in msg.rejoining else 0
            build: Callable[..., AgentProtocol] = AgentProtocol
            if self._record is not None:
                from swarm_runtime.outputs.recording import RecordingProtocol

                build = functools.partial(RecordingProtocol, self._record, msg.weights_sha256)
            core = build(
                config,
                self.agent_id,
                weights,
                spec.time_step,
                spec.horizon_steps,
                clock=self.clock,
                episode=msg.episode,
                token=token,
                resume_step=resume,
                nonce=msg.nonce,
            )
            core.warm_up()
            # Declared now, before the ack: a large team's declarations (each one an interest the
            # router answers) then load the router while the sim waits for the acks, not inside
            # the first step, where they delayed aggregates past the neighbour timeout.
            for receiver in receivers:
                self.aggregate_publisher(receiver, lossless=core.lockstep)
            for peer in self.dead_peers:
                core.on_peer(peer, live=False)
            self.core = core
        else:
            print(f"agent {self.agent_id}: refusing episode {msg.episode}: {refused}", file=sys.stderr)
        self._send_ack(msg, msg.nonce, token, refused, cert)

    def _episode_model(
        self, msg: ResetMsg, config: RunConfig
    ) -> tuple[ModelWeights | None, Any, ModelCertificate | None, str | None]:
        """The episode's weights, task config and certificate, or why this agent refuses them."""
        weights, spec, cert, refused = None, None, None, None
        self._episode_diss, self._episode_weights = [], ""
        try:
            weights = self._weights(msg.weights_version, msg.weights_sha256)
            # The task's config and class say what the agent needs; the task itself is not built.
            spec = task_config(config.task, config.task_config)
            task_class(config.task).check_weights(weights)
            cert = self._certificate(msg.weights_sha256, weights)
            self._episode_diss = cert.diss_values
            self._episode_weights = msg.weights_sha256
            if config.require_diss and not cert.diss:
                details = cert.verdict().removeprefix("not δISS ")
                refused = f"the model is not certified δISS {details} and the run requires it"
        except (BlobUnavailable, ModelFileError, ValueError) as exc:
            refused = str(exc)[:300]
            self.node_counters.add("models_refused")  # unreadable, unfit or not served
        return weights, spec, cert, refused

    def _send_ack(
        self,
        msg: ResetMsg,
        nonce: str,
        token: str,
        refused: str | None,
        cert: ModelCertificate | None = None,
        conflict: bool = False,
    ) -> None:
        """The answer to RESET ``msg`` (the one of ``nonce``), tagged in a keyed run."""
        ack = EpisodeAckMsg(
            episode=msg.episode,
            agent=self.agent_id,
            weights_version=msg.weights_version,
            weights_sha256=msg.weights_sha256,
            diss=bool(cert.diss) if cert is not None else False,
            diss_values=cert.diss_values if cert is not None else [],
            diss_tight_values=cert.diss_tight_values if cert is not None else [],
            refused=refused,
            token=token,
            nonce=nonce,
            conflict=conflict,
        )
        self.outlets["ack"](self._to_sim(self.keys.ack(self.agent_id), encode(ack)))

    def _conflicting_reset(self, msg: ResetMsg) -> None:
        """A second, different RESET for the episode under way: one of the two is forged (or two sims
        share the run id), and nothing tells which. The agent runs neither and says so to both, so
        the genuine sim ends the run naming the cause (exit code 9) instead of running a forgery."""
        print(
            f"agent {self.agent_id}: two different RESETs for episode {msg.episode}; running neither",
            file=sys.stderr,
        )
        self.core = None
        for nonce in self.episodes.conflict_answers(msg.nonce):
            refusal = "two different RESETs for this episode"
            self._send_ack(msg, nonce, secrets.token_hex(16), refusal, conflict=True)

    def _send_report(self, episode: int | None = None, nonce: str | None = None) -> None:
        """The ending episode's statistics (with the node's and the inbox's counts); ``episode`` and
        ``nonce`` default to the current episode's."""
        if episode is None:
            episode, nonce = self.episode, self.nonce
        core = self.core
        counters = MessageCounters()
        if core is not None:
            self.inbox.process_held(self._on_aggregate)  # so the report counts everything
            counters.counts.update(core.counters.counts)
        counters.counts.update(self.node_counters.counts)
        for reason, count in self.inbox.dropped.items():
            counters.add(f"inbox_dropped_{reason}", count)
        self.inbox.dropped.clear()
        self.node_counters = MessageCounters()
        report = ReportMsg(
            episode=max(episode, 0),
            agent=self.agent_id,
            counters=counters.as_dict(),
            latency_ms=core.latencies if core is not None else [],
            diss_values=self._episode_diss,
            weights_sha256=self._episode_weights,
            nonce=nonce or "",
        )
        self.outlets["report"](self._to_sim(self.keys.report(self.agent_id), encode(report)))

    # ------------------------------------------------------------------ inbox
    def _on_aggregate(self, delivery: Delivery) -> None:
        if self.core is not None:
            self.core.on_aggregate(delivery.key, delivery.payload, delivery.arrived_at)
        else:
            self._outside_episode(delivery.payload, AggregateMsg, "aggregates_outside_episode")

    def _outside_episode(self, payload: bytes, kind: type[Message], counter: str) -> None:
        """Data with no episode to serve: still validated, so malformed traffic is counted as such."""
        try:
            decode(payload, kind)
        except DecodeError as exc:
            self.node_counters.invalid(exc)
            return
        self.node_counters.add(counter)

    def handle(self, delivery: Delivery) -> int | None:
        """Process one control delivery; returns an exit code to stop with, if any."""
        if delivery.kind == EventKind.AGENT_ALIVE:
            peer = self.keys.agent_of_token(delivery.key)
            if peer is None:
                self.node_counters.add("unknown_agent_tokens")
            elif peer != self.agent_id:
                if (
                    not delivery.live
                    and self.session is not None
                    and token_alive(self.session, delivery.key, timeout=0.5)
                ):
                    # The token is still there: a session that flapped, or a second (forged) one
                    # on the same key that went; the peer lives.
                    self.counters.add("liveliness_false_alarms")
                    return None
                (self.dead_peers.discard if delivery.live else self.dead_peers.add)(peer)
                if self.core is not None:
                    self.core.on_peer(peer, delivery.live)
        elif delivery.kind == EventKind.SIM_ALIVE:
            self.sim_alive = delivery.live
            if delivery.live:
                self.sim_seen = True
                if self.sim_missing_since is not None:
                    gone = self.clock() - self.sim_missing_since
                    print(
                        f"agent {self.agent_id}: simulation server back after {gone:.1f} s", file=sys.stderr
                    )
                    self.node_counters.add("sim_reconnected")
                    self.sim_missing_since = None
            elif self.sim_seen and self.sim_missing_since is None:
                # A sim that ends normally sends STOP just before its token goes; the two travel
                # as different resources and may arrive in either order.
                if self._stop_follows(grace=0.5):
                    return exit_codes.OK
                if self.session is not None and token_alive(self.session, self.keys.alive_sim, 1.0):
                    self.counters.add("liveliness_false_alarms")
                    self.sim_alive = True
                    return None
                # Gone, or out of reach for now: a partition between hosts looks the same. A sim
                # that does not come back within the grace is gone (checked in the main loop).
                print(
                    f"agent {self.agent_id}: simulation server unreachable; "
                    f"waiting {self._sim_grace_s():g} s for it",
                    file=sys.stderr,
                )
                self.sim_missing_since = self.clock()
        elif delivery.kind == EventKind.RESET:
            self._on_reset(delivery.payload)
        elif delivery.kind == EventKind.END:
            try:
                end = decode(self.from_sim(self.keys.end, delivery.payload, broadcast=True), EpisodeEndMsg)
            except DecodeError as exc:
                self.counters.invalid(exc)
                return None
            verdict = self.episodes.on_end(end.episode, end.nonce, running=self.core is not None)
            if verdict is EndVerdict.REFUSED:
                self.node_counters.add(verdict.value)
            elif verdict is EndVerdict.END:
                self._send_report()
                self.core = None
            else:
                self.counters.add(verdict.value)
        elif delivery.kind == EventKind.STOP:
            return exit_codes.OK if self.valid_stop(delivery.payload) else None
        return None

    def _stop_follows(self, grace: float) -> bool:
        deadline = self.clock() + grace
        while (remaining := deadline - self.clock()) > 0:
            delivery = self.inbox.get(timeout=remaining)
            if delivery is None:
                break
            if delivery.kind == EventKind.STOP and self.valid_stop(delivery.payload):
                return True
        return False

    def valid_stop(self, payload: bytes) -> bool:
        """A STOP ends the agent once RESET for an episode only if it carries that episode's nonce."""
        try:
            stop = decode(self.from_sim(self.keys.stop, payload, broadcast=True), StopMsg)
        except DecodeError as exc:
            self.counters.invalid(exc)
            return False
        if not self.episodes.obeys_stop(stop.nonce):
            self.counters.add("stops_refused")
            return False
        return True

    # ------------------------------------------------------------------ lifecycle
    def run(self) -> int:
        """Join, signal readiness, serve episodes until STOP; returns an exit code."""
        previous = signal.signal(signal.SIGTERM, raise_terminated)
        try:
            with open_session(self.zenoh) as session, contextlib.ExitStack() as stack:
                if self.record_to is not None:
                    from swarm_runtime.outputs.recording import McapLog

                    self._record = McapLog(self.record_to)
                    stack.callback(self._record.close)
                self.session = session
                keys = self.keys
                # Until the first RESET says the routing: the broadcast keys (a small team's).
                self.hear_aggregates(False)
                subscribers = [
                    session.declare_subscriber(
                        keys.observation(self.agent_id), self.inbox.sink(EventKind.OBSERVATION)
                    ),
                    session.declare_subscriber(keys.stop, self.inbox.sink(EventKind.STOP)),
                    session.declare_subscriber(keys.reset, self.inbox.sink(EventKind.RESET)),
                    session.declare_subscriber(keys.end, self.inbox.sink(EventKind.END)),
                    session.liveliness().declare_subscriber(
                        keys.alive_agents, self.inbox.liveliness_sink(EventKind.AGENT_ALIVE), history=True
                    ),
                    session.liveliness().declare_subscriber(
                        keys.alive_sim, self.inbox.liveliness_sink(EventKind.SIM_ALIVE), history=True
                    ),
                ]
                action_key = keys.action(self.agent_id)
                act_pub = data_publisher(session, action_key, True, control_loop=True)
                # Blocking, not dropped: sent once, into a network that may still be busy with
                # the last step's traffic.
                report_pub = data_publisher(session, keys.report(self.agent_id), lossless=True)
                ack_pub = data_publisher(session, keys.ack(self.agent_id), lossless=True)
                self.outlets = {"act": act_pub.put, "report": report_pub.put, "ack": ack_pub.put}

                def publish(sends: list[Send]) -> None:
                    for send in sends:
                        if send.kind == "agg":
                            lossless = self.core is None or self.core.lockstep
                            for receiver in (None,) if send.to is None else send.to:
                                self.aggregate_publisher(receiver, lossless).put(send.payload)
                        elif send.kind == "act":
                            self.outlets["act"](self._to_sim(action_key, send.payload))
                        else:
                            self.outlets[send.kind](send.payload)

                self.send = publish

                # Readiness: declared last, after every subscriber, so a peer that sees it can reach us.
                token = session.liveliness().declare_token(keys.alive_agent(self.agent_id))
                # For a launcher that bounds how many agents start at once (supervise/launcher.py).
                print(f"READY agent {self.agent_id}", flush=True)
                try:
                    code = self._loop(publish)
                    if code == exit_codes.OK:
                        self._send_report()
                        self._stay_until_sim_left()
                    return code
                finally:
                    token.undeclare()
                    for sub in subscribers:
                        sub.undeclare()
                    for publisher in self._aggregate_publishers.values():
                        publisher.undeclare()
                    self._aggregate_publishers.clear()
                    self.hear_aggregates(None)
        except Terminated:
            return exit_codes.TERMINATED
        except KeyboardInterrupt:
            return exit_codes.INTERRUPTED
        finally:
            signal.signal(signal.SIGTERM, previous)

    def _stalled(self) -> bool:
        """In an episode under way, no observation accepted for far longer than the sim takes
        between steps: the sim is gone or stuck, whatever its liveliness token says."""
        core = self.core
        if core is None:
            return False
        accepted = core.counters.counts["observations_received"]
        now = self.clock()
        if accepted != self._progress[0]:
            self._progress = (accepted, now)
            return False
        if accepted == 0 or core.last_step >= core.final_step:
            return False  # not started yet, or done: END comes next
        config = core.config
        limit = max(3 * config.step_timeout_s, 10.0) if core.lockstep else max(50 * core.period, 5.0)
        if now - self._progress[1] <= limit:
            return False
        print(
            f"agent {self.agent_id}: no observation for {limit:g} s in episode {self.episode}; "
            "the simulation server is gone or stalled; exiting",
            file=sys.stderr,
        )
        return True

    def hear_aggregates(self, addressed: bool | None) -> None:
        """Subscribe to the aggregates of an episode's routing: those addressed to this agent, or
        the team's broadcast ones; None leaves them (an agent that sits an episode out)."""
        if self.session is None:
            return
        key = None
        if addressed is not None:
            key = self.keys.aggregates_to(self.agent_id) if addressed else self.keys.aggregates
        if self._aggregates is not None:
            if key is not None and key == self._aggregates_key:
                return  # already subscribed to it
            self._aggregates.undeclare()
            self._aggregates = None
        if key is not None:
            self._aggregates = self.session.declare_subscriber(key, self.inbox.held_sink(EventKind.AGGREGATE))
        self._aggregates_key = key

    def _sim_grace_s(self) -> float:
        """How long a vanished sim is waited for: ``sim_loss_grace_s`` once this agent has been
        RESET; before that, ``ready_timeout_s``, as for a sim not yet seen.

        A team still assembling loses nothing by waiting, and while hundreds of processes start
        on a few cores sessions flap: an agent that left after the short grace was one the sim
        then waited for until its own ready timeout.
        """
        return self.sim_loss_grace_s if self.episode >= 0 else self.ready_timeout_s

    def sim_gone(self) -> bool:
        """The sim's token went more than :meth:`_sim_grace_s` ago and has not come back."""
        if self.sim_missing_since is None or self.clock() - self.sim_missing_since <= self._sim_grace_s():
            return False
        print(f"agent {self.agent_id}: simulation server lost; exiting", file=sys.stderr)
        return True

    def _stay_until_sim_left(self) -> None:
        """Closing a session drops what it has not sent yet, so after the last report the agent
        stays (at most ``stop_grace_s``) until the sim, which leaves once it has every report, is gone."""
        deadline = self.clock() + self.stop_grace_s
        while self.sim_alive and (remaining := deadline - self.clock()) > 0:
            delivery = self.inbox.get(timeout=remaining)
            if delivery is not None and delivery.kind == EventKind.SIM_ALIVE:
                self.sim_alive = delivery.live

    def _loop(self, publish: Callable[[list[Send]], None]) -> int:
        started = self.clock()
        observation_key = self.keys.observation(self.agent_id)
        while True:
            timeout = 1.0
            core = self.core
            if core is not None and core.pending is not None:
                self.inbox.process_held(self._on_aggregate)
                publish(core.poll())
                if core.pending is not None:
                    # Woken once the awaited aggregates could all be here, not by each one.
                    if self.inbox.process_held(self._on_aggregate, wake_after=core.awaited() or math.inf):
                        continue
                    wake = core.wake_at()
                    timeout = 1.0 if wake is None else wake - self.clock()
            if self._stalled() or self.sim_gone():
                return exit_codes.PEER_LOST
            delivery = self.inbox.get(timeout=min(timeout, 1.0))
            if delivery is None:
                if not self.sim_seen and self.clock() - started > self.ready_timeout_s:
                    print(
                        f"agent {self.agent_id}: no simulation server after "
                        f"{self.ready_timeout_s:g} s; exiting",
                        file=sys.stderr,
                    )
                    return exit_codes.NOT_READY
                continue
            if delivery.kind == EventKind.OBSERVATION:
                if self.core is None:
                    self._outside_episode(delivery.payload, ObservationMsg, "observations_outside_episode")
                    continue
                try:
                    payload = self.from_sim(observation_key, delivery.payload, broadcast=False)
                except DecodeError as exc:
                    self.counters.invalid(exc)
                    continue
                # Aggregates held so far may belong to this step: hand them over first.
                self.inbox.process_held(self._on_aggregate)
                publish(self.core.on_observation(payload, delivery.arrived_at))
                continue
            if delivery.kind == EventKind.WAKE:
                continue
            code = self.handle(delivery)
            if code is not None:
                return code
