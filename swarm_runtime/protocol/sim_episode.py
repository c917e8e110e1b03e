"""The simulation server's episode rules: which acks and reports count, who is lost, back or silent.

One :class:`SimEpisode` per episode. An ack counts only once the episode's RESET is out, with its
nonce and the weights it named; an agent's second, *different* ack is forgery (but for one re-ack
of an agent that was lost and came back), and so is an agent's report that it was sent two
different RESETs. Reports count once the episode's END or STOP is out, one per agent; two
different ones void each other. A lockstep agent whose token stays but that missed
:data:`SILENT_AFTER_STEPS` steps in a row is no longer awaited until it acts again.
:class:`ReadyDeadline` is the wait for a team that is still starting. No network, no clock: the
node (``nodes/sim.py``) decodes, authenticates, waits and prints; these rules decide. Tested in
``tests/unit/test_sim_episode.py``.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable
from dataclasses import dataclass, field
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.comm.messages import DecodeError, EpisodeAckMsg, MessageCounters, ReportMsg

SILENT_AFTER_STEPS = 3
"""Lockstep: consecutive steps without an action after which a live agent is no longer awaited."""


class ForgedTraffic(Exception):
    """Two different messages claim one agent's part of one exchange; the message names them."""


@dataclass
class AgentReport:
    """What one agent reported at the end of an episode."""

    counters: dict[str, int]
    latency_ms: list[float]
    diss_values: list[float] | None
    weights_sha256: str | None


@dataclass
class SimEpisode:
    """One episode as the sim keeps it: its RESET, acks, reports, and its agents' losses."""

    episode: int
    team: range
    counters: MessageCounters
    run_id: str
    """For the forgery message: two sims on one run id look the same as a forger."""
    nonce: str = ""
    reset: dict[str, Any] | None = None
    """The RESET's fields once it is sent (repeated, with a resume step, for agents that rejoin);
    None: no ack counts yet."""
    acks: dict[int, EpisodeAckMsg] = field(default_factory=dict)
    reports: dict[int, AgentReport] = field(default_factory=dict)
    reports_open: bool = False
    """Reports are taken once the episode's END or STOP is sent, not before."""
    report_conflicts: set[int] = field(default_factory=set)
    """Agents that sent two different reports: neither is kept."""
    finished: bool = False
    """STOP or END is out: agents that leave now are not lost, and forgery no longer stops anything."""
    lost: dict[int, int] = field(default_factory=dict)
    """Agent → step at which its loss was detected."""
    rejoined: dict[int, int] = field(default_factory=dict)
    """Agent → step at which a lost agent's token came back."""
    reacked: set[int] = field(default_factory=set)
    last_sent: dict[int, int] = field(default_factory=dict)
    """Agent → last step it was sent an observation for (a gap means it must resync)."""
    unresumed: set[int] = field(default_factory=set)
    """Agents offered a resume that have not acted since: the offer is repeated every step (after
    a partition a token can come back before the routes that carry the RESET, which is lost)."""
    missed_in_a_row: dict[int, int] = field(default_factory=dict)
    silent: dict[int, int] = field(default_factory=dict)
    """Agent → step since which it is not awaited: alive by its token, yet it stopped acting."""
    went_silent: dict[int, int] = field(default_factory=dict)
    """Agent → first step it went silent in this episode (for metrics.json)."""

    # ------------------------------------------------------------------ RESET and acks
    def reset_sent(self, fields: dict[str, Any]) -> None:
        """The episode's RESET is out with these fields (episode, config, weights, nonce)."""
        self.reset = fields
        self.nonce = fields["nonce"]

    def on_ack(self, ack: EpisodeAckMsg) -> bool:
        """Whether ``ack`` (decoded, from its own agent) counts; raises :class:`ForgedTraffic` for
        a second, different one or an agent's report of two RESETs."""
        reset = self.reset
        if (
            reset is None
            or ack.episode != self.episode
            or ack.agent not in self.team
            or ack.nonce != self.nonce
        ):
            self.counters.add("acks_unexpected")  # before the RESET, for another one, or outside the team
            return False
        if (ack.weights_version, ack.weights_sha256) != (reset["weights_version"], reset["weights_sha256"]):
            self.counters.invalid(DecodeError("wrong_weights", f"agent {ack.agent}"))
            return False
        if ack.conflict:
            self._forged(f"agent {ack.agent} was sent two different RESETs for episode {self.episode}")
            return False
        earlier = self.acks.get(ack.agent)
        if earlier is not None:
            if earlier == ack:
                self.counters.add("acks_duplicate")
                return False
            if ack.agent not in self.rejoined or ack.agent in self.reacked:
                self._forged(f"two different acks from agent {ack.agent} for episode {self.episode}")
                return False
            self.reacked.add(ack.agent)  # a restarted agent acknowledges again, with a new token
        self.acks[ack.agent] = ack
        return True

    def _forged(self, what: str) -> None:
        self.counters.add("forgeries_detected")
        if not self.finished:
            raise ForgedTraffic(
                f"{what}: forged control traffic, or two simulation servers on run id {self.run_id}"
            )

    @property
    def missing_acks(self) -> list[int]:
        return sorted(set(self.team) - set(self.acks))

    def refusal(self, ready_timeout_s: float) -> tuple[int, str] | None:
        """None when every agent acked and runs the weights, else (exit code, reason)."""
        missing = self.missing_acks
        if missing:
            unauthenticated = self.counters.counts["invalid_unauthenticated"]
            hint = (
                f"; {unauthenticated} message(s) failed authentication (an agent without this run's key?)"
                if unauthenticated
                else ""
            )
            return exit_codes.NOT_READY, (
                f"agents did not acknowledge episode {self.episode} within "
                f"{ready_timeout_s:g} s: {missing}{hint}"
            )
        refused = {i: a.refused for i, a in sorted(self.acks.items()) if a.refused is not None}
        if refused:
            first = next(iter(refused))
            return exit_codes.MODEL_REFUSED, (
                f"{len(refused)} agent(s) refused the model (agent {first}: {refused[first]})"
            )
        return None

    def reported_certificate(self) -> dict[str, Any] | None:
        """What the agents' own certificate checks said in their acks (they all load the same weights)."""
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

    # ------------------------------------------------------------------ reports
    def on_report(self, report: ReportMsg) -> str | None:
        """Keep ``report`` (decoded, from its own agent) if it counts; returns a line to print
        when two different reports void each other."""
        agent = report.agent
        if (
            not self.reports_open
            or report.episode != self.episode
            or agent not in self.team
            or report.nonce != self.nonce
        ):
            self.counters.add("reports_unexpected")
            return None
        entry = AgentReport(report.counters, report.latency_ms, report.diss_values, report.weights_sha256)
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
            return f"two different reports claim agent {agent}; neither is kept"
        return None

    def reports_wanted(self, ever_alive: Collection[int]) -> set[int]:
        """The agents whose report the episode waits for: those of the team that ever ran and
        were not lost for good."""
        return (set(ever_alive) & set(self.team)) - (set(self.lost) - set(self.rejoined))

    # ------------------------------------------------------------------ losses and silence
    def token_back(self, agent: int, step: int, alive: Collection[int]) -> bool:
        """An agent's token appeared; True when it is a lost agent that rejoins (it gets the RESET again)."""
        if agent in self.lost and agent not in alive and not self.finished:
            self.rejoined.setdefault(agent, step)
            return True
        return False

    def agent_lost(self, agent: int, step: int) -> None:
        self.lost.setdefault(agent, step)

    def resuming(self, sent_to: Iterable[int], step: int) -> list[int]:
        """Of the agents sent step ``step``'s observation, those that missed steps (lost and back,
        or restarted) and those offered a resume that have not acted since: they may resume at
        ``step``. Marks them all as sent."""
        agents = list(sent_to)
        gaps = {i for i in agents if step > 0 and self.last_sent.get(i) != step - 1}
        for i in agents:
            self.last_sent[i] = step
        self.unresumed |= gaps
        return sorted(self.unresumed & set(agents))

    def acted(self, agents: Iterable[int]) -> None:
        """These agents' actions for a step arrived: those that were resuming have resumed."""
        if self.unresumed:  # every step: nothing to do unless an agent is resuming
            self.unresumed -= set(agents)

    def note_silent(self, step: int, acted: Iterable[int], missing: Iterable[int]) -> list[str]:
        """Lockstep: an agent whose token stays but that missed ``SILENT_AFTER_STEPS`` steps in a
        row is no longer awaited (each step would otherwise wait ``step_timeout_s`` for it); it
        is awaited again once it acts. Returns the lines to print."""
        notes = []
        for i in acted:
            self.missed_in_a_row.pop(i, None)
            if self.silent.pop(i, None) is not None:
                notes.append(f"agent {i} acts again at step {step}")
        for i in missing:
            self.missed_in_a_row[i] = self.missed_in_a_row.get(i, 0) + 1
            if self.missed_in_a_row[i] >= SILENT_AFTER_STEPS and i not in self.silent:
                self.silent[i] = step
                self.went_silent.setdefault(i, step)
                self.counters.add("agents_silent")
                notes.append(
                    f"agent {i} missed {SILENT_AFTER_STEPS} steps in a row while its token stays; "
                    "not waiting for it until it acts again"
                )
        return notes

    def agents_summary(self) -> dict[str, dict[str, int]]:
        """metrics.json's ``agents_lost``, ``agents_rejoined`` and ``agents_silent`` (agent → step)."""
        return {
            "agents_lost": {str(k): v for k, v in sorted(self.lost.items())},
            "agents_rejoined": {str(k): v for k, v in sorted(self.rejoined.items())},
            "agents_silent": {str(k): v for k, v in sorted(self.went_silent.items())},
        }


class ReadyDeadline:
    """The wait for a team's liveliness tokens: each agent that becomes ready (more than were ever
    ready before) restarts the ``limit``; a token that flaps extends nothing.

    A launcher starts a large team a window at a time (minutes for hundreds of agents on a few
    cores), and a team still assembling must not be cut off; one that has stopped assembling still
    fails after ``limit``.
    """

    def __init__(self, wanted: Iterable[int], limit_s: float, now: float, alive: Collection[int]) -> None:
        self.wanted = set(wanted)
        self.limit_s = limit_s
        self.deadline = now + limit_s
        self._most_ready = len(self.wanted & set(alive))

    def ready(self, alive: Collection[int]) -> bool:
        return self.wanted <= set(alive)

    def update(self, alive: Collection[int], now: float) -> None:
        """After a delivery at ``now``: a new most-ready count restarts the deadline."""
        ready = len(self.wanted & set(alive))
        if ready > self._most_ready:
            self._most_ready = ready
            self.deadline = now + self.limit_s

    def missing(self, alive: Collection[int]) -> list[int]:
        return sorted(self.wanted - set(alive))
