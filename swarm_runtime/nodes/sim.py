"""The simulation server: owns the world through the task interface and paces the run.

:class:`SimCore` is one swarm's simulation (liveliness, the episode handshake, the steps) as a
thin loop over Zenoh; the rules it follows are ``protocol/sim.py`` (which actions count, what each
robot applies) and ``protocol/sim_episode.py`` (which acks and reports count, who is lost or
silent), and the run folder is ``outputs/run_folder.py``. :class:`SimServer` runs one episode
with it; a trainer's worker (``nodes/worker.py``) runs one per job.

Before step 0 it RESETs the team for the episode (run config, weights version and hash;
it serves the weights to agents that lack them) and waits for every agent's ack. Per step
it computes the range graph (dead robots' radios are off: they leave the
graph), sends every live agent its local observation and neighbour set, collects
actions (lockstep: all live agents; realtime: what arrived by the next tick), lets each robot
apply the newest command that has reached it (held; zero control when there is none), and
applies the task's dynamics.
At the end it sends STOP, gathers the agents' message reports and writes the run
folder: ``config.yaml``, ``trajectory.npz``, ``metrics.json``, ``messages.json``,
``trajectory.png``.
"""

from __future__ import annotations

import contextlib
import json
import math
import secrets
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

import numpy as np
from tqdm import tqdm
from zenoh import Session

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key, TeamKeys
from swarm_runtime.comm.blobs import BlobServer
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.links import SensingLinks
from swarm_runtime.comm.messages import (
    DecodeError,
    EpisodeAckMsg,
    MessageCounters,
    ObservationMsg,
    ReportMsg,
    ResetMsg,
    StopMsg,
    decode,
    encode,
    encode_fields,
)
from swarm_runtime.comm.session import ZenohOptions, data_publisher, open_session, token_alive
from swarm_runtime.files import read_npz
from swarm_runtime.nodes.inbox import Delivery, Inbox
from swarm_runtime.outputs.run_folder import WrittenRun, probe_gaps, write_run_folder, write_sim_record
from swarm_runtime.outputs.run_result import BEHIND_WINDOW_STEPS, RunResult, StepTrace, behind_warning
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.protocol.sim import ActionCollector, candidate_receivers
from swarm_runtime.protocol.sim_episode import ForgedTraffic, ReadyDeadline, SimEpisode
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.supervise.signals import Terminated, raise_terminated
from swarm_runtime.tasks import task_with_overrides
from swarm_runtime.tasks.base import Task, WorldState

AgentMessageT = TypeVar("AgentMessageT", ReportMsg, EpisodeAckMsg)

RESET_REPEAT_S = 1.0
"""While acks are missing, the episode's RESET is sent again this often."""

RECEIVERS_MAX_ENTRIES = 200_000
"""A RESET carries the agents' first receivers only up to this many in all (each at most 3 bytes of
msgpack), so it stays well inside MAX_MESSAGE_BYTES; beyond, publishers are declared on first use."""


@dataclass
class _Held:
    code: int | None = None


@contextlib.contextmanager
def _signals_held() -> Iterator[_Held]:
    """SIGINT and SIGTERM only noted (their exit code kept) while the block runs."""
    held = _Held()

    def note(signum: int, frame: FrameType | None) -> None:
        held.code = exit_codes.INTERRUPTED if signum == signal.SIGINT else exit_codes.TERMINATED

    previous = {sig: signal.signal(sig, note) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield held
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def make_task(config: RunConfig) -> Task[Any, Any]:
    """The run's task with its config overrides (validated by the task's config model)."""
    return task_with_overrides(config.task, config.task_config)


def read_initial_state(task: Task[Any, Any], source: bytes | Path, agents: int) -> WorldState:
    """An initial state from .npz bytes (a worker's job) or a file (``--initial-state``);
    ValueError unless it is one readable, finite start of ``agents``."""
    try:
        initial = task.state_type.from_arrays(read_npz(source))
    except (ValueError, KeyError) as exc:
        raise ValueError(f"the initial state is not readable: {exc}") from exc
    if initial.batch != 1 or initial.num_agents != agents:
        raise ValueError(
            f"the initial state holds {initial.batch} starts of {initial.num_agents} agents, "
            f"not one of {agents}"
        )
    if not all(np.isfinite(v).all() for v in initial.arrays().values() if v.dtype.kind == "f"):
        raise ValueError("the initial state holds values that are not finite")
    return initial


def initial_state(config: RunConfig, task: Task[Any, Any]) -> Any:
    """The run's initial world state: from ``config.initial_state``, else one team drawn from the seed."""
    if config.initial_state is not None:
        try:
            return read_initial_state(task, Path(config.initial_state), config.agents)
        except ValueError as exc:
            raise ValueError(f"{config.initial_state}: {exc}") from None
    return task.sample_initial_states(config.agents, 1, np.random.default_rng(config.seed))


@dataclass
class Outlets:
    """Where the sim's control traffic goes (``SimCore.declare`` makes them from a session)."""

    observations: dict[int, Any]
    """Agent → the publisher of its observations."""
    reset: Callable[[bytes], None]
    stop: Callable[[bytes], None]


class SimCore:
    """One swarm's simulation: its agents' liveliness, each episode's handshake and stepping.

    The single-run server (:class:`SimServer`) and a trainer's worker (nodes/worker.py) each hold
    one. ``clock`` (monotonic seconds) paces every wait; ``on_other`` takes deliveries of kinds the
    core does not handle (a worker's jobs).
    """

    def __init__(
        self,
        keys: RunKeys,
        agents_max: int,
        zenoh: ZenohOptions,
        key: Key | None = None,
        progress: bool = False,
        clock: Callable[[], float] = time.monotonic,
        on_other: Callable[[Delivery], None] | None = None,
    ) -> None:
        self.team_keys = None if key is None else TeamKeys(key)
        """A keyed run (comm/auth.py): what the sim sends is tagged for its agents, and what an agent
        sends counts only with that agent's tag; None: unauthenticated."""
        self.keys = keys
        self.agents_max = agents_max
        """Agent processes of this swarm; an episode's team is agents 0 … config.agents − 1."""
        self.zenoh = zenoh
        self.progress = progress
        self.clock = clock
        self.on_other = on_other
        self.inbox = Inbox()
        self.alive: set[int] = set()
        self.ever_alive: set[int] = set()
        self.session: Session | None = None
        """Open while the sim runs: a token that vanishes is checked against it."""
        self.outlets: Outlets | None = None
        self.live: Any = None
        """The live Foxglove view (``swarm run --live``), fed each step; None: none."""
        self.record: Any = None
        """The sim's part of the run's recording (``config.record``), open while it runs."""
        self.next_episode = 0
        """The episode number the next RESET carries: episodes follow one another without a gap."""
        self.episode = SimEpisode(-1, range(0), MessageCounters(), keys.run_id)
        """The episode under way (before the first: none, with no team)."""
        self._tasks: dict[str, Task[Any, Any]] = {}
        self._weight_servers: dict[int, tuple[str, BlobServer]] = {}
        """Weights version → (SHA-256, the queryable serving its chunks)."""
        self.step_index = 0
        self.trace: StepTrace | None = None

    @property
    def counters(self) -> MessageCounters:
        """The current episode's message counters."""
        return self.episode.counters

    @property
    def team(self) -> range:
        """The agents of the current episode (none before the first)."""
        return self.episode.team

    def begin(self, config: RunConfig, initial: Any) -> None:
        """The state the next episode starts from (its rules, counters, collector and links)."""
        if config.agents > self.agents_max:
            raise ValueError(
                f"a team of {config.agents} needs more than this swarm's {self.agents_max} agents"
            )
        self.config = config
        key = json.dumps([config.task, config.task_config], sort_keys=True)
        if key not in self._tasks:
            self._tasks[key] = make_task(config)
        self.task = self._tasks[key]
        self.initial = initial
        counters = MessageCounters()
        self.episode = SimEpisode(self.next_episode, range(config.agents), counters, self.keys.run_id)
        self.collector = ActionCollector(
            config.agents,
            self.task.output_features,
            config.max_age_steps,
            counters,
            self.episode.episode,
            self.team_keys,
            hold_steps=config.action_hold_steps(self.task.time_step),
            actuation=config.actuation,
            period_s=self.task.time_step,
        )
        self.sensing = SensingLinks(config.sensing, config.agents, self.task.time_step)
        self.step_index = 0
        self.trace = None

    # ------------------------------------------------------------------ inbox
    def handle(self, delivery: Delivery) -> None:
        """Act on one delivery (liveliness, action, report, ack; other kinds go to ``on_other``)."""
        if self.record is not None:
            from swarm_runtime.outputs.recording import write_received

            d = delivery
            write_received(self.record, d.kind, d.key, d.payload, d.arrived_at, d.live)
        if delivery.kind == EventKind.AGENT_ALIVE:
            self._on_token(delivery)
        elif delivery.kind == EventKind.ACTION:
            self.collector.on_action(delivery.key, delivery.payload)
        elif delivery.kind == EventKind.REPORT:
            report = self._from_agent(delivery, ReportMsg)
            if report is not None and (note := self.episode.on_report(report)) is not None:
                print(f"sim: {note}", file=sys.stderr)
        elif delivery.kind == EventKind.ACK:
            ack = self._from_agent(delivery, EpisodeAckMsg)
            if ack is not None and self.episode.on_ack(ack) and ack.refused is None:
                self.collector.tokens[ack.agent] = ack.token
                # The ack (the agent's own, with the RESET's nonce) proves that it runs now, which
                # a token cannot: a forger's token may have stood in for it until its own arrives
                # after this ack, and the forger's undeclare taken it off the live set meanwhile.
                self.alive.add(ack.agent)
                self.ever_alive.add(ack.agent)
        elif self.on_other is not None:
            self.on_other(delivery)
        else:
            self.counters.add(f"unhandled_{delivery.kind}")

    def _on_token(self, delivery: Delivery) -> None:
        agent = self.keys.agent_of_token(delivery.key)
        if agent is None or agent >= self.agents_max:
            self.counters.add("unknown_agent_tokens")
            return
        episode = self.episode
        if delivery.live:
            if episode.token_back(agent, self.step_index, self.alive):
                # Its session dropped and came back (a stalled link, a partition) or it was
                # restarted: the RESET again (a no-op for a process already in the episode).
                print(f"sim: agent {agent} rejoined at step {self.step_index}", file=sys.stderr)
            self.alive.add(agent)
            self.ever_alive.add(agent)
        elif agent in self.alive:
            if episode.finished:
                self.alive.discard(agent)
                return  # agents leave after STOP: that is not a loss
            if self.session is not None and token_alive(
                self.session, self.keys.alive_agent(agent), timeout=0.5
            ):
                self.counters.add("liveliness_false_alarms")
                return
            self.alive.discard(agent)
            if agent not in self.team or self.trace is None:
                return  # before the episode steps, a token that goes is no loss (yet) of a robot
            self.collector.agent_lost(agent)
            episode.agent_lost(agent, self.step_index)
            print(
                f"sim: agent {agent} lost at step {self.step_index}; its robot holds zero control",
                file=sys.stderr,
            )

    def _from_agent(self, delivery: Delivery, kind: type[AgentMessageT]) -> AgentMessageT | None:
        """A message that names its agent, valid, from the key of that agent and, in a keyed run,
        with its tag; else counted."""
        try:
            sender = RunKeys.last_index(delivery.key)
            payload = delivery.payload
            if self.team_keys is not None:
                payload = self.team_keys.open_from(sender, self.agents_max, delivery.key, payload)
            msg = decode(payload, kind)
            if sender != msg.agent:
                raise DecodeError("sender_mismatch")
        except DecodeError as exc:
            self.counters.invalid(exc)
            return None
        return msg

    def wait_ready(self, wanted: range | None = None, timeout: float | None = None) -> list[int]:
        """Wait for the liveliness token of every agent in ``wanted`` (default: the team);
        returns the missing ones (empty when ready). ``timeout`` (default ``ready_timeout_s``)
        is the longest wait for the *next* agent (``protocol.sim_episode.ReadyDeadline``)."""
        limit = self.config.ready_timeout_s if timeout is None else timeout
        wait = ReadyDeadline(wanted if wanted is not None else self.team, limit, self.clock(), self.alive)
        while not wait.ready(self.alive) and (now := self.clock()) < wait.deadline:
            delivery = self.inbox.get(timeout=wait.deadline - now)
            if delivery is not None:
                self.handle(delivery)
                wait.update(self.alive, self.clock())
        return wait.missing(self.alive)

    def candidates(self, state: Any, link_lengths: np.ndarray | None = None) -> list[list[int]]:
        """Addressed routing: per agent, whom its aggregate for the step after ``state`` goes to.
        Dead robots are candidates too: one that comes back at t + 1 needs our aggregate."""
        if link_lengths is None:
            positions = state.positions[0]
            link_lengths = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
        reach = self.task.step_reach(state)
        return candidate_receivers(
            link_lengths, None if reach is None else reach[0], self.task.communication_range
        )

    def reset_agents(self, weights_version: int, weights_sha256: str) -> tuple[int, str] | None:
        """RESET the team for this episode and wait for every ack; None when all run the weights,
        else (exit code, reason)."""
        assert self.outlets is not None
        fields: dict[str, Any] = {
            "episode": self.episode.episode,
            "config": self.config.model_dump(mode="json"),
            "weights_version": weights_version,
            "weights_sha256": weights_sha256,
            "nonce": secrets.token_hex(16),
        }
        self.episode.reset_sent(fields)
        receivers = None
        if self.config.addressed:
            receivers = self.candidates(self.initial)
            if sum(map(len, receivers)) > RECEIVERS_MAX_ENTRIES:
                receivers = None  # the agents declare their publishers on first use instead
        # Not in the fields a rejoin's RESET repeats: an agent resuming later needs other ones.
        reset = self.broadcast(self.keys.reset, encode(ResetMsg(**fields, receivers=receivers)))
        self.outlets.reset(reset)
        self.next_episode = self.episode.episode + 1
        started = self.clock()
        deadline = started + self.config.ready_timeout_s
        repeat_at = started + RESET_REPEAT_S
        while self.episode.missing_acks and (now := self.clock()) < deadline:
            if now >= repeat_at:
                # Again for agents that were not listening yet: a token is no proof of readiness
                # (a forged one, or a session up before its subscriptions); a repeat is a no-op
                # for an agent that has it.
                self.outlets.reset(reset)
                repeat_at = now + RESET_REPEAT_S
            delivery = self.inbox.get(timeout=min(deadline, repeat_at) - now)
            if delivery is not None:
                self.handle(delivery)
        return self.episode.refusal(self.config.ready_timeout_s)

    def not_ready_hint(self) -> str:
        """Why agents that run may still never show up here: with a Zenoh config (a plan's TLS,
        credentials and access control), a router refuses a process of another run id silently."""
        if self.zenoh.config_file is None:
            return ""
        return (
            f"; with an access-controlled config the likely cause is a refused agent: check that "
            f"every host's run config has run_id {self.keys.run_id!r} and its plan's credentials "
            "(swarm deploy check HOST_DIR RUN_YAML; swarm deploy denials on a router log)"
        )

    # ------------------------------------------------------------------ stepping
    def take_held_actions(self, wake_after: float = math.inf) -> int:
        """Handle the actions the inbox holds (all, or once more than ``wake_after`` are in)."""
        return self.inbox.process_held(self.handle, wake_after)

    def _collect(self, deadline: float, lockstep: bool) -> None:
        """Lockstep: until every live agent acted (woken once all could have); realtime: until the tick."""
        while True:
            self.take_held_actions()
            if lockstep and self.collector.complete:
                return
            remaining = deadline - self.clock()
            if remaining <= 0:
                return
            if lockstep and self.take_held_actions(wake_after=self.collector.awaited):
                continue
            delivery = self.inbox.get(timeout=remaining)
            if delivery is not None and delivery.kind != EventKind.WAKE:
                self.handle(delivery)

    def run_steps(self) -> None:
        """Step the world; everything is appended to :attr:`trace` as it happens, so a run that is
        stopped halfway still has what it simulated."""
        task, cfg = self.task, self.config
        steps = cfg.steps or task.horizon_steps
        lockstep = cfg.mode is RunMode.LOCKSTEP
        trace = self.trace = StepTrace(visited=[self.initial], started=self.clock())
        state = self.initial
        period = cfg.wall_clock_period(task.time_step)
        bar = tqdm(
            total=steps, desc=f"{cfg.mode.value} run", unit="step", disable=not self.progress, file=sys.stderr
        )
        for t in range(steps):
            self.step_index = t
            if lockstep:
                tick = self.clock()
            else:
                # A fixed schedule, so the sim's own work does not stretch the period; a step
                # that starts after its whole period has passed is an overrun.
                tick = trace.started + t * period
                if (ahead := tick - self.clock()) > 0:
                    time.sleep(ahead)
                elif -ahead > period:
                    trace.overrun_steps += 1
            adjacency = task.adjacency(state)
            alive = np.array([i in self.alive for i in self.team])
            if not alive.all():
                adjacency[0, ~alive, :] = 0.0  # a dead robot's radio is off
                adjacency[0, :, ~alive] = 0.0
            obs = task.observations(state)
            sensed = self.sensing.read(obs[0], t)  # each robot's freshest reading (its sensing link)
            self._send_observations(t, state, adjacency, sensed, lockstep)
            deadline = tick + (cfg.step_timeout_s if lockstep else period)
            self._collect(deadline, lockstep)
            missing = self.collector.missing(self.alive)
            ages = self.collector.ages()[None]
            actions = self.collector.close()
            self.episode.acted(actions)
            if lockstep:
                for note in self.episode.note_silent(t, actions, missing):
                    print(f"sim: {note}", file=sys.stderr)
            applied, action_ages = self.collector.applied(t)
            control = applied[None]
            if missing:
                trace.missed_steps += 1
                self.counters.add("actions_missed", len(missing))
            if not lockstep and (behind := trace.behind(len(missing), int(alive.sum()))) is not None:
                window = min(len(trace.recent), BEHIND_WINDOW_STEPS)
                warning = behind_warning(behind, period, window, cfg.agents, cfg.realtime_slowdown)
                print(warning, file=sys.stderr)
            missed = np.zeros(cfg.agents, dtype=bool)
            missed[list(missing)] = True
            if self.live is not None:
                self.live.publish(t, state, adjacency[0], ages[0], alive, missed, action_ages)
            experts = task.expert_actions(state) if cfg.record_expert else None
            next_state = task.step(state, control)
            # appended together, so an interruption between two lines cannot leave ragged lists
            trace.append(
                obs,
                adjacency,
                control,
                alive[None],
                missed[None],
                ages,
                experts,
                next_state,
                self.clock() - tick,
                action_ages[None],
                (t - self.sensing.used)[None],
                probe_gaps(actions, cfg.agents)[None] if cfg.probe else None,
            )
            state = next_state
            bar.update(1)
        bar.close()

    def _send_observations(
        self, t: int, state: Any, adjacency: np.ndarray, sensed: np.ndarray, lockstep: bool
    ) -> None:
        """Step ``t``'s observation to every live agent (and the RESET again to those that resume);
        begins collecting its actions."""
        assert self.outlets is not None
        cfg, episode = self.config, self.episode
        positions = state.positions[0]
        link_lengths = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
        now = time.time()
        # Every agent's neighbours from one nonzero over the matrix (row-major, so each row's
        # columns are contiguous and ascending), as arrays for the collector and lists to send.
        rows, columns = np.nonzero(adjacency[0])
        bounds = np.searchsorted(rows, np.arange(cfg.agents + 1)).tolist()
        neighbour_ids, lengths = columns.tolist(), link_lengths[rows, columns].tolist()
        features = sensed.tolist()
        sent_to = {i: columns[bounds[i] : bounds[i + 1]] for i in self.team if i in self.alive}
        candidates: list[list[int]] | list[None] = [None] * cfg.agents
        if cfg.addressed:
            candidates = self.candidates(state, link_lengths)
        resuming = episode.resuming(sent_to, t)
        if resuming and episode.reset is not None:
            # They missed steps (lost and back, or restarted): they may resume at t. Sent at the
            # observations' priority, so it does not fall behind them.
            reset = encode(ResetMsg(**episode.reset, step=t, rejoining=resuming))
            self.outlets.reset(self.broadcast(self.keys.reset, reset))
        self.collector.begin(t, sent_to, not_awaited=episode.silent if lockstep else ())
        team_keys, publishers = self.team_keys, self.outlets.observations
        for i in sent_to:
            first, end = bounds[i], bounds[i + 1]
            payload = encode_fields(
                ObservationMsg,
                episode=episode.episode,
                step=t,
                features=features[i],
                neighbours=neighbour_ids[first:end],
                distances=lengths[first:end],
                sent_at=now,
                nonce=episode.nonce,
                candidates=candidates[i],
            )
            if team_keys is not None:
                payload = team_keys.agent(i).seal(self.keys.observation(i), payload)
            publishers[i].put(payload)
        self.counters.add("observations_sent", len(sent_to))

    def result(self) -> RunResult:
        """The rollout and statistics of what :attr:`trace` holds (all steps, or those done)."""
        trace, cfg = self.trace, self.config
        assert trace is not None
        lockstep = cfg.mode is RunMode.LOCKSTEP
        return trace.result(
            planned=cfg.steps or self.task.horizon_steps,
            elapsed_s=self.clock() - trace.started,
            period_s=None if lockstep else cfg.wall_clock_period(self.task.time_step),
            actions_missed=self.counters.counts["actions_missed"],
            observations_sent=self.counters.counts["observations_sent"],
        )

    def sim_counters(self) -> dict[str, int]:
        """messages.json's ``sim``: the episode's counters, what the inbox dropped, and the readings
        and commands the robots' emulated sensing and actuation links lost (when any)."""
        counters = MessageCounters()  # a copy: reading the figures twice must not count twice
        counters.counts.update(self.counters.counts)
        for why, count in self.inbox.dropped.items():
            counters.add(f"inbox_dropped_{why}", count)
        drops = {
            "observations_dropped_emulated": self.sensing.dropped,
            "commands_dropped_emulated": self.collector.actuators.dropped,
        }
        return {**counters.as_dict(), **{name: count for name, count in drops.items() if count}}

    # ------------------------------------------------------------------ Zenoh
    def declare(self, session: Session, stack: contextlib.ExitStack) -> None:
        """Subscribers, the sim's liveliness token and publishers of one swarm (:attr:`outlets`).
        Everything is undeclared when ``stack`` closes."""
        self.session = session
        keys = self.keys
        for sub in (
            session.declare_subscriber(keys.actions, self.inbox.held_sink(EventKind.ACTION)),
            session.declare_subscriber(keys.reports, self.inbox.sink(EventKind.REPORT)),
            session.declare_subscriber(keys.acks, self.inbox.sink(EventKind.ACK)),
            session.liveliness().declare_subscriber(
                keys.alive_agents, self.inbox.liveliness_sink(EventKind.AGENT_ALIVE), history=True
            ),
        ):
            stack.callback(sub.undeclare)
        # Observations are the simulator's own traffic, not radio: never dropped.
        publishers = {
            i: data_publisher(session, keys.observation(i), lossless=True, control_loop=True)
            for i in range(self.agents_max)
        }
        reset = data_publisher(session, keys.reset, lossless=True, control_loop=True)
        stop = session.declare_publisher(keys.stop)
        self.outlets = Outlets(observations=publishers, reset=reset.put, stop=stop.put)
        token = session.liveliness().declare_token(keys.alive_sim)
        stack.callback(token.undeclare)
        stack.callback(self.close_weight_servers)

    def broadcast(self, key_expr: str, payload: bytes) -> bytes:
        """A message for every agent of the swarm: tagged for each in a keyed run."""
        if self.team_keys is None:
            return payload
        return self.team_keys.broadcast(key_expr, payload, self.agents_max)

    def send_stop(self, reason: str) -> None:
        """STOP, with the episode's nonce (agents obey no other once RESET); reports count from now."""
        assert self.outlets is not None
        self.episode.reports_open = True
        stop = encode(StopMsg(reason=reason, nonce=self.episode.nonce or None))
        self.outlets.stop(self.broadcast(self.keys.stop, stop))

    def serve_weights(self, session: Session, version: int, blob: bytes) -> None:
        """Answer the agents' queries for weights ``version`` (the latest two versions stay served).

        A version served with other bytes (a resumed coordinator re-saves the same weights, and
        safetensors' bytes differ from save to save) replaces the old copy, whose hash the agents
        would no longer accept.
        """
        from swarm_runtime.comm.blobs import sha256

        digest = sha256(blob)
        served = self._weight_servers.get(version)
        if served is not None and served[0] != digest:
            self._weight_servers.pop(version)[1].close()
            served = None
        if served is None:
            server = BlobServer(session, self.keys.weights(version), f"weights-{version}", blob)
            self._weight_servers[version] = (digest, server)
            for old in sorted(self._weight_servers)[:-2]:
                self._weight_servers.pop(old)[1].close()

    @property
    def weights_served(self) -> dict[int, str]:
        """Weights version → the SHA-256 of the bytes served for it."""
        return {version: digest for version, (digest, _) in self._weight_servers.items()}

    def close_weight_servers(self) -> None:
        for _, server in self._weight_servers.values():
            server.close()
        self._weight_servers.clear()

    def gather_reports(self, still_alive: bool = False) -> None:
        """Wait up to ``stop_grace_s`` for the report of every agent that ran the episode (with
        ``still_alive``: of those alive now, as agents stopped by the same signal send none)."""
        deadline = self.clock() + self.config.stop_grace_s
        wanted = self.episode.reports_wanted(self.alive if still_alive else self.ever_alive)
        while not wanted <= set(self.episode.reports) and (now := self.clock()) < deadline:
            delivery = self.inbox.get(timeout=deadline - now)
            if delivery is not None:
                self.handle(delivery)


class SimServer:
    """The simulation server of one run (``swarm run``'s sim, ``swarm sim``); :meth:`run` returns
    the exit code."""

    def __init__(
        self,
        config: RunConfig,
        zenoh: ZenohOptions,
        out: Path,
        progress: bool = False,
        live_port: int | None = None,
        key: Key | None = None,
        summary_json: bool = False,
    ) -> None:
        self.core = SimCore(RunKeys(config.run_id), config.agents, zenoh, key, progress)
        self.out = Path(out)
        self.live_port = live_port
        """Serve the run to the Foxglove app on this port (``swarm run --live``); None: no live view."""
        self.summary_json = summary_json
        """Print the finished run's summary as one JSON object instead of ``swarm run``'s lines."""
        self.config = config
        self.core.begin(config, initial=None)
        from swarm_runtime.model.weights import load_weights

        self.core.task.check_weights(load_weights(config.model))  # a model that cannot run here: exit 2
        self.core.initial = initial_state(config, self.core.task)  # fails early on an impossible team

    def run(self) -> int:
        """Wait for the agents, run one episode, stop them, write the run folder; returns an exit code."""
        previous = signal.signal(signal.SIGTERM, raise_terminated)
        core = self.core
        try:
            code = self._session()
            trace = core.trace
            if trace is None or not trace.steps:
                return code
            # What was simulated is written, whatever stopped the run; a second signal must not
            # leave half a folder, so signals are held until the files are in place.
            with _signals_held() as held:
                written = self._write(code)
            from swarm_runtime.outputs.summary import print_run_summary

            print_run_summary(code, self.out, written.metrics, written.messages, self.summary_json)
            return held.code if held.code is not None and code == exit_codes.OK else code
        finally:
            if core.record is not None:
                core.record.close()  # a run that simulated nothing still leaves a readable part
            signal.signal(signal.SIGTERM, previous)

    def _session(self) -> int:
        """Open the session, serve the weights, run the episode; returns the episode's exit code.

        A signal before the episode (while the session opens or the weights are declared) is an
        exit code like one during it, never a traceback: a launcher may stop a run at any time."""
        from swarm_runtime.comm.blobs import sha256

        core = self.core
        try:
            blob = Path(self.config.model).read_bytes()
            if self.config.record:
                from swarm_runtime.outputs.recording import RECORD_FOLDER, McapLog

                core.record = McapLog(self.out / RECORD_FOLDER / "sim.mcap")
            with open_session(core.zenoh) as session, contextlib.ExitStack() as stack:
                core.declare(session, stack)
                if self.live_port is not None:
                    self._start_live_view(stack)
                core.serve_weights(session, 0, blob)
                return self._episode(sha256(blob))
        except Terminated:
            return exit_codes.TERMINATED
        except KeyboardInterrupt:
            return exit_codes.INTERRUPTED

    def _episode(self, weights_sha256: str) -> int:
        """The one episode, from waiting for the agents to their reports; returns the exit code."""
        core = self.core
        code, reason = exit_codes.FAILED, "finished"
        try:
            missing = core.wait_ready()
            if missing:
                reason = (
                    f"agents not ready: {missing} (no further agent became ready for "
                    f"{self.config.ready_timeout_s:g} s)" + core.not_ready_hint()
                )
                print(f"sim: error: {reason}", file=sys.stderr)
                return exit_codes.NOT_READY
            refusal = core.reset_agents(0, weights_sha256)
            if refusal is not None:
                code, reason = refusal
                print(f"sim: error: {reason}", file=sys.stderr)
                return code
            core.run_steps()
            core.take_held_actions()  # actions that came after the last step count as late
            code = exit_codes.OK
            if core.ever_alive and not core.alive:
                reason = "every agent was lost"
                print(f"sim: error: {reason}; the run controlled nothing since", file=sys.stderr)
                code = exit_codes.AGENTS_LOST
        except ForgedTraffic as exc:
            reason, code = str(exc), exit_codes.FORGED
            print(f"sim: error: {reason}; the run stops", file=sys.stderr)
        except Terminated:
            reason, code = "simulation server terminated", exit_codes.TERMINATED
        except KeyboardInterrupt:
            reason, code = "simulation server interrupted", exit_codes.INTERRUPTED
        finally:
            with contextlib.suppress(Exception):
                core.take_held_actions()  # count what arrived, however the run ended
            core.episode.finished = True
            core.send_stop(reason)
            if code in (exit_codes.OK, exit_codes.AGENTS_LOST, exit_codes.FORGED):
                core.gather_reports()
            elif code in (exit_codes.TERMINATED, exit_codes.INTERRUPTED):
                # An interrupted run's counters are those of the agents still there to report
                # (a second signal ends this wait); without them its summary would read zero.
                core.gather_reports(still_alive=True)
        return code

    def _write(self, code: int) -> WrittenRun:
        core = self.core
        result = core.result()
        written = write_run_folder(
            self.out, self.config, core.task, result, code, core.episode, core.sim_counters()
        )
        if self.config.record:
            assert core.trace is not None
            started_at = time.time() - (core.clock() - core.trace.started)
            write_sim_record(
                core.record,
                self.config,
                core.task,
                result,
                core.episode.episode,
                started_at,
                code,
                written.metrics,
            )
        return written

    def _start_live_view(self, stack: contextlib.ExitStack) -> None:
        from swarm_runtime.outputs.live_view import LiveView

        assert self.live_port is not None
        live = self.core.live = LiveView(self.core.task, self.live_port)
        stack.callback(live.close)
        # A line a launcher or a test can wait for (the port may have been 0: any free one).
        print(
            f"sim: live view at ws://127.0.0.1:{live.port} (Foxglove: Open connection)",
            file=sys.stderr,
            flush=True,
        )
