"""The simulation server's per-step protocol, without a network: which actions count, when a step closes.

:class:`ActionCollector` is told, per step, which agents were sent an observation (and how
many neighbours each was given); it takes action payloads as they arrive and says when the
step is complete. Lockstep closes a step once every expected live agent has acted (or at
``step_timeout_s``); realtime at the next tick. An action is accepted once per agent and
step, only for the episode and step being collected, only from the agent its key names, with the
task's action size, the token of the agent's ack, the agent's tag when the run is keyed
(comm/auth.py), and one age per neighbour listed (each −1 … ``max_age_steps``);
anything else is counted and ignored. Tested in ``tests/unit/test_sim_protocol.py``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from swarm_runtime.comm.auth import TeamKeys
from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.comm.keys import KeyIndex, RunKeys
from swarm_runtime.comm.links import NO_AGGREGATE, Actuators
from swarm_runtime.comm.messages import ActionMsg, DecodeError, MessageCounters, decode


class ActionCollector:
    """Collects one step's actions at a time."""

    def __init__(
        self,
        agents: int,
        action_size: int,
        max_age_steps: int,
        counters: MessageCounters,
        episode: int = 0,
        team_keys: TeamKeys | None = None,
        hold_steps: int | None = None,
        actuation: ImpairmentConfig | None = None,
        period_s: float = 1.0,
    ) -> None:
        self.agents = agents
        self.hold_steps = hold_steps
        """Held actions (``late_actions: hold``): a late action is kept, and each robot applies its
        newest command up to this many steps old (None: a late action is dropped and a robot
        applies only the command that reaches it at the step)."""
        self.actuators = Actuators(actuation or ImpairmentConfig(), agents, action_size, period_s, hold_steps)
        """The robots' actuation links and what each applies (comm/links.py)."""
        self._last_begun = -1
        self._latest: dict[int, int] = {}
        """Agent → the newest step it sent a valid action for, on time or late."""
        self._late: list[ActionMsg] = []
        """Valid late actions received since the last step closed (held actions only)."""
        self._recent: dict[int, dict[int, NDArray[np.int64]]] = {}
        """Step → the neighbours each agent was sent: a late action is checked against its step's."""
        self.team_keys = team_keys
        """A keyed run: an action counts only with its agent's tag (``invalid_unauthenticated``)."""
        self.episode = episode
        self.action_size = action_size
        self.max_age = max_age_steps
        self.counters = counters
        self.step: int | None = None
        self.tokens: dict[int, str] = {}
        """Agent → the secret of its ack; an action without it is refused (``invalid_wrong_token``)."""
        self.actions: dict[int, ActionMsg] = {}
        self._senders = KeyIndex(RunKeys.last_index, agents, capacity=agents)
        self._expected: set[int] = set()
        self._neighbours: dict[int, NDArray[np.int64]] = {}

    def begin(
        self, step: int, neighbours: dict[int, NDArray[np.int64]], not_awaited: Iterable[int] = ()
    ) -> None:
        """Start collecting ``step``; ``neighbours`` maps each agent sent an observation to its list.

        ``not_awaited`` agents (silent ones) are sent observations and may act, but the step does
        not wait for them.
        """
        self.step = self._last_begun = step
        self.actions = {}
        self._neighbours = neighbours
        self._expected = set(neighbours) - set(not_awaited)
        if self.hold_steps is not None:
            self._recent[step] = neighbours
            for old in [s for s in self._recent if s < step - self.hold_steps]:
                del self._recent[old]  # an action that old is never applied

    def close(self) -> dict[int, ActionMsg]:
        """End the step; later actions for it count as late. Returns the accepted actions."""
        self.step = None
        return self.actions

    def agent_lost(self, agent: int) -> None:
        """A lost agent is no longer waited for."""
        self._expected.discard(agent)

    @property
    def awaited(self) -> int:
        """Expected actions not in yet."""
        return len(self._expected - set(self.actions))

    @property
    def complete(self) -> bool:
        """Every expected agent acted (lockstep may close the step)."""
        return self.awaited == 0

    def missing(self, live: Iterable[int]) -> set[int]:
        """Live agents that were sent an observation and did not act."""
        return (set(self._neighbours) & set(live)) - set(self.actions)

    def on_action(self, key: str, payload: bytes) -> None:
        """Validate and maybe accept one payload from ``act/*``."""
        try:
            sender = self._senders.of(key)
            if self.team_keys is not None:
                payload = self.team_keys.open_from(sender, self.agents, key, payload)
            msg = decode(payload, ActionMsg)
            if sender != msg.agent or msg.agent >= self.agents:
                raise DecodeError("sender_mismatch")
            if len(msg.action) != self.action_size:
                raise DecodeError("wrong_shape", "action")
            if msg.agent in self.tokens and msg.token != self.tokens[msg.agent]:
                raise DecodeError("wrong_token")
        except DecodeError as exc:
            self.counters.invalid(exc)
            return
        if msg.episode != self.episode:
            self.counters.add("actions_other_episode")
            return
        if self.step is None or msg.step != self.step:
            # between two steps, every step up to the one just closed is past
            late = msg.step < (self.step if self.step is not None else self._last_begun + 1)
            self.counters.add("actions_late" if late else "actions_unexpected_step")
            if late and self.hold_steps is not None:
                self._keep_late(msg)
            return
        if msg.agent not in self._neighbours:
            self.counters.add("actions_not_expected")
            return
        if msg.agent in self.actions:
            self.counters.add("actions_duplicate")
            return
        if not self._ages_fit(msg, self._neighbours[msg.agent]):
            return
        counts = self.counters.counts
        counts["actions_received"] += 1
        counts["aggregates_heard"] += msg.heard
        counts["aggregates_expected"] += msg.expected
        self.actions[msg.agent] = msg
        self._latest[msg.agent] = msg.step

    def _ages_fit(self, msg: ActionMsg, listed: NDArray[np.int64]) -> bool:
        """One age per neighbour listed, each at most ``max_age``, and the count it claims heard."""
        if len(msg.ages) != len(listed) or msg.expected != len(listed):
            self.counters.invalid(DecodeError("wrong_shape", "ages"))
            return False
        heard = len(msg.ages) - msg.ages.count(NO_AGGREGATE)  # msgspec has checked every age ≥ −1
        if max(msg.ages, default=NO_AGGREGATE) > self.max_age or msg.heard != heard:
            self.counters.invalid(DecodeError("invalid_fields", "ages"))
            return False
        return True

    def _keep_late(self, msg: ActionMsg) -> None:
        """A late action of a step still in reach of the hold, newer than the agent's last one:
        handed to its actuator when the step closes."""
        listed = self._recent.get(msg.step, {}).get(msg.agent)
        if listed is None:
            self.counters.add("actions_late_too_old")  # or never sent that step's observation
            return
        newest = self._latest.get(msg.agent, -1)
        if newest >= msg.step:
            self.counters.add("actions_late_superseded" if newest > msg.step else "actions_duplicate")
            return
        if self._ages_fit(msg, listed):
            self._latest[msg.agent] = msg.step
            self._late.append(msg)

    def applied(self, step: int) -> tuple[NDArray[np.float64], NDArray[np.int16]]:
        """(N, A) the control each robot applies at ``step`` and (N,) its age in steps (−1: zero).

        Call after :meth:`close`. The step's own actions and the late ones received since the last
        step go to the robots' actuators (:class:`~swarm_runtime.comm.links.Actuators`): a robot
        applies the newest command that has reached it, held up to ``hold_steps`` old; a robot
        that was sent no observation (its agent is gone) applies zero.
        """
        for agent, msg in self.actions.items():
            self.actuators.deliver(agent, msg.step, np.asarray(msg.action), arrived=step)
        for msg in self._late:
            self.actuators.deliver(msg.agent, msg.step, np.asarray(msg.action), arrived=step)
        self._late = []
        alive = np.zeros(self.agents, dtype=bool)
        alive[list(self._neighbours)] = True
        control, ages = self.actuators.apply(step, alive)
        late = int((ages > 0).sum())
        if late:
            self.counters.add("actions_applied_late", late)
        self.counters.add("actions_zeroed", int((alive & (ages < 0)).sum()))
        return control, ages

    def ages(self) -> NDArray[np.int8]:
        """(N, N) age of the aggregate each agent combined from each neighbour (−1: none or no link)."""
        out = np.full((self.agents, self.agents), NO_AGGREGATE, dtype=np.int8)
        for agent, msg in self.actions.items():
            out[agent, self._neighbours[agent]] = msg.ages
        return out


CANDIDATE_SLACK = 1e-9
"""Relative slack on R plus both reaches, against the rounding of positions advanced one step."""


def candidate_receivers(
    distances: NDArray[np.float64], reach: NDArray[np.float64] | None, radius: float
) -> list[list[int]]:
    """Per agent, every other agent that can be in its range R after one step: within R plus both
    agents' reach (the most each can move in the step; None: unbounded, every agent), from the
    (N, N) distances now (the sim has them for the link lengths). Addressed routing sends an
    agent's next aggregate to these, a superset of its next neighbours."""
    n = len(distances)
    if reach is None:
        return [[j for j in range(n) if j != i] for i in range(n)]
    bound = (radius + reach[:, None] + reach[None, :]) * (1.0 + CANDIDATE_SLACK)
    within = distances <= bound
    np.fill_diagonal(within, False)
    return [row.nonzero()[0].tolist() for row in within]
