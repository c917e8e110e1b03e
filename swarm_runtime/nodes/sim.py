"""The simulation server: owns the world through the task interface and paces the run.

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
from collections.abc import Iterator
from dataclasses import dataclass, field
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
from swarm_runtime.comm.links import NO_AGGREGATE, SensingLinks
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
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.files import read_npz, strict_json, write_atomically
from swarm_runtime.nodes.inbox import Delivery, Inbox
from swarm_runtime.outputs.run_result import RunResult
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.protocol.sim import ActionCollector, candidate_receivers
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.supervise.signals import Terminated, raise_terminated
from swarm_runtime.tasks import task_with_overrides
from swarm_runtime.tasks.base import Rollout, Task, WorldState

AgentMessageT = TypeVar("AgentMessageT", ReportMsg, EpisodeAckMsg)

SILENT_AFTER_STEPS = 3
"""Lockstep: consecutive steps without an action after which a live agent is no longer awaited."""

RESET_REPEAT_S = 1.0
"""While acks are missing, the episode's RESET is sent again this often."""

RECEIVERS_MAX_ENTRIES = 200_000
"""A RESET carries the agents' first receivers only up to this many in all (each at most 3 bytes of
msgpack), so it stays well inside MAX_MESSAGE_BYTES; beyond, publishers are declared on first use."""


class ForgedTraffic(Exception):
    """Two different messages claim one agent's part of one exchange; the message names them."""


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


def probe_gaps(actions: dict[int, Any], agents: int) -> np.ndarray:
    """(N,) the probe gap each agent sent with its action this step (NaN: no action, no probe)."""
    gaps = np.full(agents, np.nan)
    for i, msg in actions.items():
        if msg.probe_gap is not None:
            gaps[i] = msg.probe_gap
    return gaps


def probe_summary(gaps: np.ndarray, certificate: dict[str, Any] | None) -> dict[str, Any]:
    """The measured contraction of a probed run beside the certificate.

    ``gaps`` (T, N): per step and agent ‖x − x′‖∞ after the step. The rate is the one estimator
    (stability/measured.py) over the median gap over agents: the unit-delayed filter's figure, which
    ``swarm certify --measure`` reports beside the instantaneous one.
    """
    from swarm_runtime.stability.measured import contraction_rate

    usable = ~np.isnan(gaps).all(axis=1)
    median = np.nanmedian(gaps[usable], axis=1) if usable.any() else np.array([])
    worst = np.nanmax(gaps[usable], axis=1) if usable.any() else np.array([])
    return {
        "steps": int(usable.sum()),
        "gap_first_step": float(median[0]) if len(median) else None,
        "gap_last_step": float(median[-1]) if len(median) else None,
        "rate_per_step": contraction_rate(median) if len(median) > 1 else None,
        "worst_rate_per_step": contraction_rate(worst) if len(worst) > 1 else None,
        "diss": certificate.get("diss_values") if certificate else None,
        "diss_tight": certificate.get("diss_tight_values") if certificate else None,
        "certified_diss": certificate.get("diss") if certificate else None,
    }


def age_summary(
    ages: np.ndarray, adjacency: np.ndarray, action_missing: np.ndarray, alive: np.ndarray
) -> dict[str, Any]:
    """Histogram of the aggregate ages agents combined, over the links of steps they acted on."""
    acted = alive & ~action_missing  # (B, T, N): the agents whose action (with its ages) came in
    links = (adjacency > 0) & acted[..., None]
    used = ages[links]
    total = int(links.sum())
    histogram = {str(a): int((used == a).sum()) for a in range(int(used.max()) + 1)} if used.size else {}
    histogram["none"] = int((used == NO_AGGREGATE).sum())
    return {
        "aggregate_ages": histogram,
        "fraction_aggregates_used": float((used >= 0).mean()) if total else None,
        "fraction_aggregates_fresh": float((used == 0).mean()) if total else None,
        "mean_aggregate_age": float(used[used >= 0].mean()) if (used >= 0).any() else None,
    }


def _histogram(ages: np.ndarray) -> dict[str, int]:
    """{"0": …, "1": …, …, "none": …} of ages in steps (−1: none)."""
    histogram = {str(a): int((ages == a).sum()) for a in range(int(ages.max(initial=0)) + 1)}
    histogram["none"] = int((ages == NO_AGGREGATE).sum())
    return histogram


def action_age_summary(action_age: np.ndarray, alive: np.ndarray) -> dict[str, Any]:
    """Histogram of the ages of the actions live robots applied ({"0": on time, "1": …, "none":
    zero control}), and the fraction on time and the fraction with no action at all."""
    applied = action_age[alive]
    return {
        "action_ages": _histogram(applied),
        "fraction_actions_on_time": float((applied == 0).mean()) if applied.size else None,
        "fraction_actions_zeroed": float((applied == NO_AGGREGATE).mean()) if applied.size else None,
    }


@dataclass
class _Trace:
    """What a run has simulated so far, step by step."""

    visited: list[Any]
    started: float
    observations: list[np.ndarray] = field(default_factory=list)
    graphs: list[np.ndarray] = field(default_factory=list)
    applied: list[np.ndarray] = field(default_factory=list)
    alive: list[np.ndarray] = field(default_factory=list)
    missing: list[np.ndarray] = field(default_factory=list)
    ages: list[np.ndarray] = field(default_factory=list)
    action_ages: list[np.ndarray] = field(default_factory=list)
    """Per step (1, N) the age in steps of the action each robot applied (−1: zero control)."""
    observation_ages: list[np.ndarray] = field(default_factory=list)
    """Per step (1, N) how many steps old the reading each robot's controller used was."""
    experts: list[np.ndarray] = field(default_factory=list)
    step_seconds: list[float] = field(default_factory=list)
    probe: list[np.ndarray] = field(default_factory=list)
    """Per step (1, N) the probe gaps the agents sent (NaN: none), when the run probes."""
    missed_steps: int = 0
    overrun_steps: int = 0
    recent: list[tuple[int, int]] = field(default_factory=list)
    warned: bool = False

    def append(
        self,
        obs: np.ndarray,
        graph: np.ndarray,
        control: np.ndarray,
        alive: np.ndarray,
        missing: np.ndarray,
        ages: np.ndarray,
        expert: np.ndarray | None,
        state: Any,
        seconds: float,
        action_ages: np.ndarray,
        observation_ages: np.ndarray,
        probe: np.ndarray | None = None,
    ) -> None:
        if probe is not None:
            self.probe.append(probe)
        self.action_ages.append(action_ages)
        self.observation_ages.append(observation_ages)
        self.observations.append(obs)
        self.graphs.append(graph)
        self.applied.append(control)
        self.alive.append(alive)
        self.missing.append(missing)
        self.ages.append(ages)
        if expert is not None:
            self.experts.append(expert)
        self.visited.append(state)
        self.step_seconds.append(seconds)


class SimServer:
    """The simulation server process's logic; :meth:`run` returns the exit code."""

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
        self._init_swarm(RunKeys(config.run_id), config.agents, zenoh, out, progress, key)
        self.live_port = live_port
        self.summary_json = summary_json
        """Print the finished run's summary as one JSON object instead of ``swarm run``'s lines."""
        self._begin(config, initial=None, episode=0)
        from swarm_runtime.model.weights import load_weights

        self.task.check_weights(load_weights(config.model))  # a model that cannot run here: exit 2
        self.initial = initial_state(config, self.task)  # fails early on an impossible team

    def _init_swarm(
        self,
        keys: RunKeys,
        agents_max: int,
        zenoh: ZenohOptions,
        out: Path,
        progress: bool,
        key: Key | None = None,
    ) -> None:
        """What lives as long as the process: the swarm's keys, its agents' liveliness, the inbox."""
        self.team_keys = None if key is None else TeamKeys(key)
        """A keyed run (comm/auth.py): what the sim sends is tagged for its agents, and what an agent
        sends counts only with that agent's tag; None: unauthenticated."""
        self.next_episode = 0
        """The episode number the next RESET carries: episodes follow one another without a gap."""
        self.reports_open = False
        """Reports are taken once the episode's END or STOP is sent, not before."""
        self.report_conflicts: set[int] = set()
        """Agents that sent two different reports for the episode: neither is kept."""
        self.zenoh = zenoh
        self.out = Path(out)
        self.progress = progress
        self.live_port = None
        """Serve the run to the Foxglove app on this port (``swarm run --live``); None: no live view."""
        self.live: Any = None
        self._record: Any = None
        """The sim's part of the run's recording (``config.record``), open while it runs; a
        trainer's worker records nothing."""
        self.keys = keys
        self.agents_max = agents_max
        """Agent processes of this swarm; an episode's team is agents 0 … config.agents − 1."""
        self.inbox = Inbox()
        self.alive: set[int] = set()
        self.ever_alive: set[int] = set()
        self._session: Session | None = None
        self._tasks: dict[str, Task[Any, Any]] = {}
        self.episode = -1
        self._team = range(0)
        self._reset_fields: dict[str, Any] | None = None
        """The current episode's RESET (repeated, with a resume step, for agents that rejoin)."""
        self._publish_reset: Any = None
        self._weight_servers: dict[int, tuple[str, BlobServer]] = {}
        """Weights version → (SHA-256, the queryable serving its chunks)."""
        self.nonce = ""
        self.last_sent: dict[int, int] = {}
        """Agent → last step it was sent an observation for (a gap means it must resync)."""
        self.reacked: set[int] = set()
        self.missed_in_a_row: dict[int, int] = {}
        self.silent: dict[int, int] = {}
        """Agent → step since which it is not awaited: alive by its token, yet it stopped acting."""
        self.went_silent: dict[int, int] = {}
        """Agent → first step it went silent in this episode (for metrics.json)."""
        self.counters = MessageCounters()
        self.lost: dict[int, int] = {}
        """Agent → step at which its loss was detected (this episode)."""
        self.rejoined: dict[int, int] = {}
        """Agent → step at which a lost agent's token came back."""
        self.reports: dict[int, dict[str, Any]] = {}
        self.acks: dict[int, EpisodeAckMsg] = {}
        self.step_index = 0
        self.trace: _Trace | None = None
        self.finished = False

    def _begin(self, config: RunConfig, initial: Any, episode: int) -> None:
        """The state one episode starts from (counters, collector, losses, reports)."""
        if config.agents > self.agents_max:
            raise ValueError(
                f"a team of {config.agents} needs more than this swarm's {self.agents_max} agents"
            )
        self.config = config
        self._team = range(config.agents)
        key = json.dumps([config.task, config.task_config], sort_keys=True)
        if key not in self._tasks:
            self._tasks[key] = make_task(config)
        self.task = self._tasks[key]
        self.initial = initial
        self.episode = episode
        self.counters = MessageCounters()
        self.lost = {}
        self.rejoined = {}
        self.reports = {}
        self.acks = {}
        self._reset_fields = None  # no ack counts before this episode's RESET is sent
        self.reports_open = False
        self.report_conflicts = set()
        self.last_sent = {}
        self.reacked = set()
        self.missed_in_a_row = {}
        self.silent = {}
        self.went_silent = {}
        self.collector = ActionCollector(
            config.agents,
            self._action_size,
            config.max_age_steps,
            self.counters,
            episode,
            self.team_keys,
            hold_steps=config.action_hold_steps(self.task.time_step),
            actuation=config.actuation,
            period_s=self.task.time_step,
        )
        self.sensing = SensingLinks(config.sensing, config.agents, self.task.time_step)
        self.step_index = 0
        self.trace = None
        self.finished = False

    @property
    def team(self) -> range:
        """The agents of the current episode (none before the first)."""
        return self._team

    # ------------------------------------------------------------------ inbox
    def _handle(self, delivery: Delivery) -> None:
        if self._record is not None:
            from swarm_runtime.outputs.recording import write_received

            d = delivery
            write_received(self._record, d.kind, d.key, d.payload, d.arrived_at, d.live)
        if delivery.kind == EventKind.AGENT_ALIVE:
            agent = self.keys.agent_of_token(delivery.key)
            if agent is None or agent >= self.agents_max:
                self.counters.add("unknown_agent_tokens")
                return
            if delivery.live:
                if agent in self.lost and agent not in self.alive and not self.finished:
                    # Its session dropped and came back (a stalled link, a partition) or it was
                    # restarted: the RESET again (a no-op for a process already in the episode).
                    self.rejoined.setdefault(agent, self.step_index)
                    print(f"sim: agent {agent} rejoined at step {self.step_index}", file=sys.stderr)
                self.alive.add(agent)
                self.ever_alive.add(agent)
            elif agent in self.alive:
                if self.finished:
                    self.alive.discard(agent)
                    return  # agents leave after STOP: that is not a loss
                if self._session is not None and token_alive(
                    self._session, self.keys.alive_agent(agent), timeout=0.5
                ):
                    self.counters.add("liveliness_false_alarms")
                    return
                self.alive.discard(agent)
                if agent not in self.team or self.trace is None:
                    return  # before the episode steps, a token that goes is no loss (yet) of a robot
                self.collector.agent_lost(agent)
                self.lost.setdefault(agent, self.step_index)
                print(
                    f"sim: agent {agent} lost at step {self.step_index}; its robot holds zero control",
                    file=sys.stderr,
                )
        elif delivery.kind == EventKind.ACTION:
            self.collector.on_action(delivery.key, delivery.payload)
        elif delivery.kind == EventKind.REPORT:
            self._on_report(delivery)
        elif delivery.kind == EventKind.ACK:
            self._on_ack(delivery)
        else:
            self._other(delivery)

    def _on_ack(self, delivery: Delivery) -> None:
        """An agent's answer to this episode's RESET: only once that RESET is sent, with its nonce and
        weights; an agent's second, different ack (but a restarted agent's one re-ack) is forgery."""
        ack = self._from_agent(delivery, EpisodeAckMsg)
        if ack is None:
            return
        reset = self._reset_fields
        if (
            reset is None
            or ack.episode != self.episode
            or ack.agent not in self.team
            or ack.nonce != self.nonce
        ):
            self.counters.add("acks_unexpected")  # before the RESET, for another one, or outside the team
            return
        if (ack.weights_version, ack.weights_sha256) != (reset["weights_version"], reset["weights_sha256"]):
            self.counters.invalid(DecodeError("wrong_weights", f"agent {ack.agent}"))
            return
        if ack.conflict:
            self._forged(f"agent {ack.agent} was sent two different RESETs for episode {self.episode}")
            return
        earlier = self.acks.get(ack.agent)
        if earlier is not None:
            if earlier == ack:
                self.counters.add("acks_duplicate")
                return
            if ack.agent not in self.rejoined or ack.agent in self.reacked:
                self._forged(f"two different acks from agent {ack.agent} for episode {self.episode}")
                return
            self.reacked.add(ack.agent)  # a restarted agent acknowledges again, with a new token
        self.acks[ack.agent] = ack
        if ack.refused is None:
            self.collector.tokens[ack.agent] = ack.token

    def _forged(self, what: str) -> None:
        self.counters.add("forgeries_detected")
        if not self.finished:
            raise ForgedTraffic(
                f"{what}: forged control traffic, or two simulation servers on run id {self.keys.run_id}"
            )

    def _on_report(self, delivery: Delivery) -> None:
        """An agent's statistics: once its episode's END or STOP is out, with that episode's nonce,
        one per agent (two different ones: neither is kept)."""
        report = self._from_agent(delivery, ReportMsg)
        if report is None:
            return
        agent = report.agent
        if (
            not self.reports_open
            or report.episode != self.episode
            or agent not in self.team
            or report.nonce != self.nonce
        ):
            self.counters.add("reports_unexpected")
            return
        entry = {
            "counters": report.counters,
            "latency_ms": report.latency_ms,
            "diss_values": report.diss_values,
            "weights_sha256": report.weights_sha256,
        }
        if agent in self.report_conflicts:
            self.counters.add("reports_conflicting")
        elif agent not in self.reports:
            self.reports[agent] = entry
        elif self.reports[agent] == entry:
            self.counters.add("reports_duplicate")
        else:
            del self.reports[agent]
            self.report_conflicts.add(agent)
            self.counters.add("reports_conflicting", 2)
            print(f"sim: two different reports claim agent {agent}; neither is kept", file=sys.stderr)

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

    def _other(self, delivery: Delivery) -> None:
        """Deliveries of a kind only a subclass subscribes to (a worker's jobs)."""
        self.counters.add(f"unhandled_{delivery.kind}")

    def _wait_ready(self, wanted: range | None = None, timeout: float | None = None) -> list[int]:
        """Wait for the liveliness token of every agent in ``wanted`` (default: the team);
        returns the missing ones (empty when ready).

        ``timeout`` (default ``ready_timeout_s``) is the longest wait for the *next* agent: each
        agent that becomes ready restarts it. A launcher starts a large team a window at a time
        (minutes for hundreds of agents on a few cores), and a team still assembling must not
        be cut off; one that has stopped assembling still fails after ``timeout``.
        """
        wanted_set = set(wanted if wanted is not None else self.team)
        limit = self.config.ready_timeout_s if timeout is None else timeout
        deadline = time.monotonic() + limit
        most_ready = len(wanted_set & self.alive)
        while not wanted_set <= self.alive and time.monotonic() < deadline:
            delivery = self.inbox.get(timeout=deadline - time.monotonic())
            if delivery is not None:
                self._handle(delivery)
                ready = len(wanted_set & self.alive)
                if ready > most_ready:  # more than ever before: a token that flaps extends nothing
                    most_ready = ready
                    deadline = time.monotonic() + limit
        return sorted(wanted_set - self.alive)

    def _candidates(self, state: Any, link_lengths: np.ndarray | None = None) -> list[list[int]]:
        """Addressed routing: per agent, whom its aggregate for the step after ``state`` goes to.
        Dead robots are candidates too: one that comes back at t + 1 needs our aggregate."""
        if link_lengths is None:
            positions = state.positions[0]
            link_lengths = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
        reach = self.task.step_reach(state)
        return candidate_receivers(
            link_lengths, None if reach is None else reach[0], self.task.communication_range
        )

    def _reset_agents(self, weights_version: int, weights_sha256: str) -> tuple[int, str] | None:
        """RESET the team for this episode and wait for every ack; None when all run the weights,
        else (exit code, reason)."""
        assert self._publish_reset is not None
        self.nonce = secrets.token_hex(16)
        self._reset_fields = {
            "episode": self.episode,
            "config": self.config.model_dump(mode="json"),
            "weights_version": weights_version,
            "weights_sha256": weights_sha256,
            "nonce": self.nonce,
        }
        receivers = None
        if self.config.addressed:
            receivers = self._candidates(self.initial)
            if sum(map(len, receivers)) > RECEIVERS_MAX_ENTRIES:
                receivers = None  # the agents declare their publishers on first use instead
        # Not in the fields a rejoin's RESET repeats: an agent resuming later needs other ones.
        reset = self._broadcast(self.keys.reset, encode(ResetMsg(**self._reset_fields, receivers=receivers)))
        self._publish_reset(reset)
        self.next_episode = self.episode + 1
        started = time.monotonic()
        deadline = started + self.config.ready_timeout_s
        repeat_at = started + RESET_REPEAT_S
        while len(self.acks) < self.config.agents and (now := time.monotonic()) < deadline:
            if now >= repeat_at:
                # Again for agents that were not listening yet: a token is no proof of readiness
                # (a forged one, or a session up before its subscriptions); a repeat is a no-op
                # for an agent that has it.
                self._publish_reset(reset)
                repeat_at = now + RESET_REPEAT_S
            delivery = self.inbox.get(timeout=min(deadline, repeat_at) - now)
            if delivery is not None:
                self._handle(delivery)
        missing = sorted(set(self.team) - set(self.acks))
        if missing:
            unauthenticated = self.counters.counts["invalid_unauthenticated"]
            hint = (
                f"; {unauthenticated} message(s) failed authentication (an agent without this run's key?)"
                if unauthenticated
                else ""
            )
            return exit_codes.NOT_READY, (
                f"agents did not acknowledge episode {self.episode} within "
                f"{self.config.ready_timeout_s:g} s: {missing}{hint}"
            )
        refused = {i: a.refused for i, a in sorted(self.acks.items()) if a.refused is not None}
        if refused:
            first = next(iter(refused))
            return exit_codes.MODEL_REFUSED, (
                f"{len(refused)} agent(s) refused the model (agent {first}: {refused[first]})"
            )
        return None

    # ------------------------------------------------------------------ stepping
    def _not_ready_hint(self) -> str:
        """Why agents that run may still never show up here: with a Zenoh config (a plan's TLS,
        credentials and access control), a router refuses a process of another run id silently."""
        if self.zenoh.config_file is None:
            return ""
        return (
            f"; with an access-controlled config the likely cause is a refused agent: check that "
            f"every host's run config has run_id {self.keys.run_id!r} and its plan's credentials "
            "(swarm deploy check HOST_DIR RUN_YAML; swarm deploy denials on a router log)"
        )

    def _take_held_actions(self, wake_after: float = math.inf) -> int:
        return self.inbox.process_held(self._handle, wake_after)

    def _collect(self, deadline: float, lockstep: bool) -> None:
        """Lockstep: until every live agent acted (woken once all could have); realtime: until the tick."""
        while True:
            self._take_held_actions()
            if lockstep and self.collector.complete:
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            if lockstep and self._take_held_actions(wake_after=self.collector.awaited):
                continue
            delivery = self.inbox.get(timeout=remaining)
            if delivery is not None and delivery.kind != EventKind.WAKE:
                self._handle(delivery)

    def _run_steps(self, publishers: dict[int, Any]) -> None:
        """Step the world; everything is appended to :attr:`trace` as it happens, so a run that is
        stopped halfway still has what it simulated."""
        task, cfg = self.task, self.config
        steps = cfg.steps or task.horizon_steps
        lockstep = cfg.mode is RunMode.LOCKSTEP
        trace = self.trace = _Trace(visited=[self.initial], started=time.monotonic())
        state = self.initial
        period = cfg.wall_clock_period(task.time_step)
        bar = tqdm(
            total=steps, desc=f"{cfg.mode.value} run", unit="step", disable=not self.progress, file=sys.stderr
        )
        for t in range(steps):
            self.step_index = t
            if lockstep:
                tick = time.monotonic()
            else:
                # A fixed schedule, so the sim's own work does not stretch the period; a step
                # that starts after its whole period has passed is an overrun.
                tick = trace.started + t * period
                if (ahead := tick - time.monotonic()) > 0:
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
            positions = state.positions[0]
            link_lengths = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
            now = time.time()
            sent_to = {i: np.flatnonzero(adjacency[0, i]) for i in self.team if i in self.alive}
            candidates: list[list[int]] | list[None] = [None] * cfg.agents
            if cfg.addressed:
                candidates = self._candidates(state, link_lengths)
            resuming = [i for i in sent_to if t > 0 and self.last_sent.get(i) != t - 1]
            if resuming and self._reset_fields is not None:
                # They missed steps (lost and back, or restarted): they may resume at t. Sent at the
                # observations' priority, so it does not fall behind them.
                reset = encode(ResetMsg(**self._reset_fields, step=t, rejoining=resuming))
                self._publish_reset(self._broadcast(self.keys.reset, reset))
            for i in sent_to:
                self.last_sent[i] = t
            self.collector.begin(t, sent_to, not_awaited=self.silent if lockstep else ())
            team_keys = self.team_keys
            for i, nbr in sent_to.items():
                payload = encode_fields(
                    ObservationMsg,
                    episode=self.episode,
                    step=t,
                    features=sensed[i].tolist(),
                    neighbours=nbr.tolist(),
                    distances=link_lengths[i, nbr].tolist(),
                    sent_at=now,
                    nonce=self.nonce,
                    candidates=candidates[i],
                )
                if team_keys is not None:
                    payload = team_keys.agent(i).seal(self.keys.observation(i), payload)
                publishers[i].put(payload)
            self.counters.add("observations_sent", len(sent_to))
            deadline = tick + (cfg.step_timeout_s if lockstep else period)
            self._collect(deadline, lockstep)
            missing = self.collector.missing(self.alive)
            ages = self.collector.ages()[None]
            actions = self.collector.close()
            if lockstep:
                self._note_silent(t, actions, missing)
            applied, action_ages = self.collector.applied(t)
            control = applied[None]
            if missing:
                trace.missed_steps += 1
                self.counters.add("actions_missed", len(missing))
            if not lockstep:
                self._warn_if_behind(trace, len(missing), len(sent_to), period)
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
                time.monotonic() - tick,
                action_ages[None],
                (t - self.sensing.used)[None],
                probe_gaps(actions, cfg.agents)[None] if cfg.probe else None,
            )
            state = next_state
            bar.update(1)
        bar.close()

    def _note_silent(self, t: int, acted: dict[int, Any], missing: set[int]) -> None:
        """Lockstep: an agent whose token stays but that missed ``SILENT_AFTER_STEPS`` steps in a
        row is no longer awaited (each step would otherwise wait ``step_timeout_s`` for it); it
        is awaited again once it acts."""
        for i in acted:
            self.missed_in_a_row.pop(i, None)
            if self.silent.pop(i, None) is not None:
                print(f"sim: agent {i} acts again at step {t}", file=sys.stderr)
        for i in missing:
            self.missed_in_a_row[i] = self.missed_in_a_row.get(i, 0) + 1
            if self.missed_in_a_row[i] >= SILENT_AFTER_STEPS and i not in self.silent:
                self.silent[i] = t
                self.went_silent.setdefault(i, t)
                self.counters.add("agents_silent")
                print(
                    f"sim: agent {i} missed {SILENT_AFTER_STEPS} steps in a row while its token stays; "
                    "not waiting for it until it acts again",
                    file=sys.stderr,
                )

    def _warn_if_behind(self, trace: _Trace, missed: int, expected: int, period: float) -> None:
        """Realtime: say so (once) when this machine cannot keep the period, and what to do."""
        trace.recent.append((missed, expected))
        window = trace.recent[-100:]
        total = sum(e for _, e in window)
        if trace.warned or len(window) < 50 or total == 0:
            return
        fraction = sum(m for m, _ in window) / total
        if fraction > 0.2:
            trace.warned = True
            suggestion = max(2, math.ceil(4 * self.config.realtime_slowdown))
            print(
                f"sim: warning: {fraction:.0%} of the actions missed their {period * 1000:g} ms tick over "
                f"the last {len(window)} steps; this machine cannot keep realtime at this period for "
                f"{self.config.agents} agents: try --slowdown {suggestion}",
                file=sys.stderr,
            )

    def _result(self) -> RunResult:
        """The rollout and statistics of what :attr:`trace` holds (all steps, or those done)."""
        trace, cfg = self.trace, self.config
        assert trace is not None and trace.observations
        # A signal between two appends of a step leaves one list longer: keep whole steps only.
        lists: tuple[list[np.ndarray], ...] = (
            trace.observations,
            trace.graphs,
            trace.applied,
            trace.alive,
            trace.missing,
            trace.ages,
            trace.action_ages,
            trace.observation_ages,
        )
        if trace.probe:
            lists = (*lists, trace.probe)
        steps = min(min(len(x) for x in lists), len(trace.visited) - 1, len(trace.step_seconds))
        if trace.experts:
            steps = min(steps, len(trace.experts))
        for values in lists:
            del values[steps:]
        del trace.step_seconds[steps:]
        del trace.visited[steps + 1 :]
        if trace.experts:
            del trace.experts[steps:]
        planned = cfg.steps or self.task.horizon_steps
        lockstep = cfg.mode is RunMode.LOCKSTEP
        elapsed = time.monotonic() - trace.started
        rollout = Rollout(
            states=type(trace.visited[0]).stack_time(trace.visited),
            observations=np.stack(trace.observations, axis=1),
            actions=np.stack(trace.applied, axis=1),
            expert_actions=np.stack(trace.experts, axis=1) if trace.experts else None,
            adjacency=np.stack(trace.graphs, axis=1),
        )
        return RunResult(
            rollout=rollout,
            alive=np.stack(trace.alive, axis=1),
            action_missing=np.stack(trace.missing, axis=1),
            step_seconds=np.array(trace.step_seconds)[None],
            aggregate_age=np.stack(trace.ages, axis=1),
            action_age=np.stack(trace.action_ages, axis=1),
            observation_age=np.stack(trace.observation_ages, axis=1),
            probe_gap=np.stack(trace.probe, axis=1) if trace.probe else None,
            interrupted=steps < planned,
            timing={
                "steps": steps,
                "planned_steps": planned,
                "seconds": elapsed,
                "steps_per_second": steps / elapsed if elapsed > 0 else float("inf"),
                "median_step_ms": float(np.median(trace.step_seconds) * 1000),
                "wall_clock_period_ms": None
                if lockstep
                else cfg.wall_clock_period(self.task.time_step) * 1000,
                "overrun_steps": trace.overrun_steps,
                "steps_with_missing_actions": trace.missed_steps,
                "fraction_steps_missing_actions": trace.missed_steps / steps,
                "actions_missed": self.counters.counts["actions_missed"],
                "fraction_actions_missed": self.counters.counts["actions_missed"]
                / max(1, self.counters.counts["observations_sent"]),
            },
        )

    # ------------------------------------------------------------------ outputs
    def _write(self, result: RunResult, code: int) -> dict[str, Any]:
        """The run folder's files, each written under a temporary name and renamed into place,
        so a folder holds complete files; an interrupted run is marked as such in metrics.json."""
        self.out.mkdir(parents=True, exist_ok=True)
        rollout = result.rollout
        write_atomically(self.out / "config.yaml", dump_yaml_config(self.config))
        tmp = self.out / "trajectory.tmp.npz"
        np.savez_compressed(tmp, **result.trajectory_arrays())
        tmp.replace(self.out / "trajectory.npz")
        timing = result.timing
        metrics = {
            "task": self.task.name,
            "agents": self.config.agents,
            "mode": self.config.mode.value,
            "status": "interrupted" if result.interrupted else "finished",
            "exit_code": code,
            "last_step": timing["steps"] - 1,
            **self.task.metrics(rollout)[0],
            "agents_lost": {str(k): v for k, v in sorted(self.lost.items())},
            "agents_rejoined": {str(k): v for k, v in sorted(self.rejoined.items())},
            "agents_silent": {str(k): v for k, v in sorted(self.went_silent.items())},
            "certificate_reported": self._reported_certificate(),
            "timing": timing,
        }
        if result.probe_gap is not None:
            metrics["probe"] = probe_summary(result.probe_gap[0], metrics["certificate_reported"])
        write_atomically(self.out / "metrics.json", strict_json(metrics))
        messages = self._messages(result)
        write_atomically(self.out / "messages.json", strict_json(messages))
        from swarm_runtime.plots import plot_trajectories

        tmp_png = self.out / "trajectory.tmp.png"
        plot_trajectories(
            {self._picture_label(): rollout},
            tmp_png,
            title=self._picture_title(metrics),
            scene=self.task.scene,
        )
        tmp_png.replace(self.out / "trajectory.png")
        if result.probe_gap is not None:
            from swarm_runtime.plots import plot_probe

            tmp_probe = self.out / "probe.tmp.png"
            plot_probe(result.probe_gap[0], metrics["probe"], tmp_probe, self.task.time_step)
            tmp_probe.replace(self.out / "probe.png")
        if self.config.record:
            self._write_record(code, metrics)
        return {"metrics": metrics, "messages": messages}

    def _robot_link_drops(self) -> dict[str, int]:
        """Readings and commands the robots' emulated sensing and actuation links lost (when any)."""
        drops = {
            "observations_dropped_emulated": self.sensing.dropped,
            "commands_dropped_emulated": self.collector.actuators.dropped,
        }
        return {name: count for name, count in drops.items() if count}

    def _messages(self, result: RunResult) -> dict[str, Any]:
        """``messages.json``: the sim's and agents' counters, ages and latencies of links and actions."""
        rollout = result.rollout
        totals: dict[str, int] = {}
        latencies: list[float] = []
        for report in self.reports.values():
            for name, value in report["counters"].items():
                totals[name] = totals.get(name, 0) + value
            latencies += report["latency_ms"]
        expected = self.counters.counts["aggregates_expected"]
        messages = {
            "sim": {**self.counters.as_dict(), **self._robot_link_drops()},
            "agents_total": totals,
            "agents_reported": len(self.reports),
            "aggregate_delivery_ratio": self.counters.counts["aggregates_heard"] / expected
            if expected
            else None,
            **age_summary(result.aggregate_age, rollout.adjacency, result.action_missing, result.alive),
            **action_age_summary(result.action_age, result.alive),
            "observation_ages": _histogram(result.observation_age[result.alive]),
            "latency_ms": (
                {
                    "median": float(np.median(latencies)),
                    "p95": float(np.percentile(latencies, 95)),
                    "max": float(np.max(latencies)),
                    "samples": len(latencies),
                }
                if latencies
                else None
            ),
            "per_agent": {str(k): v["counters"] for k, v in sorted(self.reports.items())},
            "certificates_reported": {
                str(k): {"diss_values": v["diss_values"], "weights_sha256": v["weights_sha256"]}
                for k, v in sorted(self.reports.items())
            },
        }
        return messages

    def _write_record(self, code: int, metrics: dict[str, Any]) -> None:
        """The sim's part of the recording: the world per step, the run, the certificate, the model."""
        from swarm_runtime.comm.blobs import sha256
        from swarm_runtime.outputs.recording import weights_attachment, write_world

        trace, log = self.trace, self._record
        assert trace is not None and log is not None
        try:
            blob = Path(self.config.model).read_bytes()
            log.attach(weights_attachment(sha256(blob)), "application/x-safetensors", blob)
            started_at = time.time() - (time.monotonic() - trace.started)
            write_world(
                log,
                self.episode,
                self.task.time_step,
                trace.visited,
                trace.graphs,
                trace.applied,
                trace.alive,
                trace.missing,
                trace.ages,
                trace.action_ages,
                started_at,
            )
            log.metadata(
                "run",
                {
                    "config": dump_yaml_config(self.config),
                    "exit_code": str(code),
                    "status": str(metrics["status"]),
                    "task": self.task.name,
                },
            )
            log.metadata("certificate", {"reported": json.dumps(metrics["certificate_reported"])})
        finally:
            log.close()

    def _reported_certificate(self) -> dict[str, Any] | None:
        """What the agents' own certificate checks said (they all load the same weights)."""
        if not self.acks:
            return None
        reports = {(a.diss, tuple(a.diss_values), tuple(a.diss_tight_values)) for a in self.acks.values()}
        diss, values, tight = next(iter(sorted(reports)))
        return {
            "diss": diss,
            "diss_values": list(values),
            "diss_tight_values": list(tight),
            "agents": len(self.acks),
            "agree": len(reports) == 1,
            "weights_sha256": next(iter(self.acks.values())).weights_sha256,
        }

    def _picture_label(self) -> str:
        c = self.config
        return f"{c.agents} agent processes, {c.mode.value}"

    def _picture_title(self, metrics: dict[str, Any]) -> str:
        c, imp = self.config, self.config.impairment
        try:
            from swarm_runtime.model.weights import load_weights
            from swarm_runtime.stability.certificate import certify

            cert = certify(load_weights(c.model))
            model = f"{Path(c.model).stem} ({cert.verdict()})"
        except Exception:  # the picture must not fail the run
            model = Path(c.model).stem
        status = "" if metrics["status"] == "finished" else f" — interrupted at step {metrics['last_step']}"
        return (
            f"{self.task.name}: N = {c.agents}, {c.mode.value}, "
            f"latency {imp.latency_ms:g} ± {imp.jitter_ms:g} ms, drop {imp.drop:g}{status}\n{model}"
        )

    # ------------------------------------------------------------------ lifecycle
    @property
    def _action_size(self) -> int:
        # The task's class constant, not its default architecture: that builds a pydantic model,
        # and this is read every step.
        return self.task.output_features

    def _declare(self, session: Session, stack: contextlib.ExitStack) -> dict[int, Any]:
        """Subscribers, the sim's liveliness token and publishers of one swarm; returns the
        observation publishers. Everything is undeclared when ``stack`` closes."""
        self._session = session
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
        self._publish_reset = data_publisher(session, keys.reset, lossless=True, control_loop=True).put
        self._stop_pub = session.declare_publisher(keys.stop)
        token = session.liveliness().declare_token(keys.alive_sim)
        stack.callback(token.undeclare)
        return publishers

    def _broadcast(self, key_expr: str, payload: bytes) -> bytes:
        """A message for every agent of the swarm: tagged for each in a keyed run."""
        if self.team_keys is None:
            return payload
        return self.team_keys.broadcast(key_expr, payload, self.agents_max)

    def _send_stop(self, reason: str) -> None:
        """STOP, with the episode's nonce (agents obey no other once RESET)."""
        self.reports_open = True
        stop = encode(StopMsg(reason=reason, nonce=self.nonce or None))
        self._stop_pub.put(self._broadcast(self.keys.stop, stop))

    def _serve_weights(self, session: Session, version: int, blob: bytes) -> None:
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

    def _close_weight_servers(self) -> None:
        for _, server in self._weight_servers.values():
            server.close()
        self._weight_servers.clear()

    def run(self) -> int:
        """Wait for the agents, run one episode, stop them, write the run folder; returns an exit code."""
        previous = signal.signal(signal.SIGTERM, raise_terminated)
        code = exit_codes.FAILED
        from swarm_runtime.comm.blobs import sha256

        blob = Path(self.config.model).read_bytes()
        if self.config.record:
            from swarm_runtime.outputs.recording import RECORD_FOLDER, McapLog

            self._record = McapLog(self.out / RECORD_FOLDER / "sim.mcap")
        try:
            with open_session(self.zenoh) as session, contextlib.ExitStack() as stack:
                publishers = self._declare(session, stack)
                stack.callback(self._close_weight_servers)
                if self.live_port is not None:
                    self._start_live_view(stack)
                self._serve_weights(session, 0, blob)
                reason = "finished"
                try:
                    missing = self._wait_ready()
                    if missing:
                        reason = (
                            f"agents not ready: {missing} (no further agent became ready for "
                            f"{self.config.ready_timeout_s:g} s)" + self._not_ready_hint()
                        )
                        print(f"sim: error: {reason}", file=sys.stderr)
                        code = exit_codes.NOT_READY
                        return code
                    refusal = self._reset_agents(0, sha256(blob))
                    if refusal is not None:
                        code, reason = refusal
                        print(f"sim: error: {reason}", file=sys.stderr)
                        return code
                    self._run_steps(publishers)
                    self._take_held_actions()  # actions that came after the last step count as late
                    code = exit_codes.OK
                    if self.ever_alive and not self.alive:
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
                        self._take_held_actions()  # count what arrived, however the run ended
                    self.finished = True
                    self._send_stop(reason)
                    if code in (exit_codes.OK, exit_codes.AGENTS_LOST, exit_codes.FORGED):
                        self._gather_reports()
            if self.trace is None or not self.trace.observations:
                return code
            for why, count in self.inbox.dropped.items():
                self.counters.add(f"inbox_dropped_{why}", count)
            # What was simulated is written, whatever stopped the run; a second signal must not
            # leave half a folder, so signals are held until the files are in place.
            with _signals_held() as held:
                written = self._write(self._result(), code)
            from swarm_runtime.outputs.summary import print_run_summary

            print_run_summary(code, self.out, written["metrics"], written["messages"], self.summary_json)
            return held.code if held.code is not None and code == exit_codes.OK else code
        finally:
            if self._record is not None:
                self._record.close()  # a run that simulated nothing still leaves a readable part
            signal.signal(signal.SIGTERM, previous)

    def _start_live_view(self, stack: contextlib.ExitStack) -> None:
        from swarm_runtime.outputs.live_view import LiveView

        assert self.live_port is not None
        self.live = LiveView(self.task, self.live_port)
        stack.callback(self.live.close)
        # A line a launcher or a test can wait for (the port may have been 0: any free one).
        print(
            f"sim: live view at ws://127.0.0.1:{self.live.port} (Foxglove: Open connection)",
            file=sys.stderr,
            flush=True,
        )

    def _gather_reports(self) -> None:
        deadline = time.monotonic() + self.config.stop_grace_s
        wanted = (self.ever_alive & set(self.team)) - (set(self.lost) - set(self.rejoined))
        while not wanted <= set(self.reports) and time.monotonic() < deadline:
            delivery = self.inbox.get(timeout=deadline - time.monotonic())
            if delivery is not None:
                self._handle(delivery)
