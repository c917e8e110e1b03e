"""An agent's episode rules: which RESET, END and STOP it obeys. No network, no clock.

Episodes follow one another. A RESET counts once per episode and nonce: the next episode
starts one (or, for a process that was restarted and never RESET, the episode under way
that the sim resumes it in); the same RESET again is a no-op unless it resumes this agent at a
later step (a resync); a second, *different* RESET for the episode under way means traffic was
forged or two sims share the run id, and the agent runs neither and answers both
(:attr:`ResetVerdict.CONFLICT`); anything older or far ahead is refused, so a replayed or
forged RESET cannot make every genuine one stale. END and STOP count only with the episode's
nonce (a late forger cannot know it). :class:`~swarm_runtime.nodes.agent.AgentNode` decodes,
authenticates and acts; these rules decide. Tested in ``tests/unit/test_episode_rules.py``.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from enum import StrEnum


class ResetVerdict(StrEnum):
    """What a RESET means to this agent; the value is the counter the agent adds."""

    START = "resets"
    """A new episode this agent takes part in (the previous one, if running, ends)."""
    SIT_OUT = "episodes_sat_out"
    """A new episode whose team is smaller than this agent's index: it sits it out."""
    RESYNC = "resyncs"
    """The episode under way resumes this agent at a later step (it missed some). The sim repeats
    the offer every step until the agent acts; the agent counts a repeat of an offer it has not
    used yet as ``resyncs_repeated``."""
    REPEATED = "resets_repeated"
    """The same RESET again (for agents that rejoin), or a conflicting one already answered."""
    CONFLICT = "resets_conflicting"
    """A second, different RESET for the episode under way: run neither, answer both."""
    STALE = "resets_stale"
    """An older episode's."""
    OUT_OF_SEQUENCE = "resets_out_of_sequence"
    """An episode that does not follow this one."""


class EndVerdict(StrEnum):
    """What an END means to this agent; the value is the counter the agent adds."""

    END = "ends"
    """The episode this agent runs is over: report it and stop acting."""
    REFUSED = "ends_refused"
    """Not this episode's nonce."""
    UNEXPECTED = "ends_unexpected"
    """This episode's nonce, but not the episode it runs (or it runs none)."""


@dataclass
class AgentEpisodes:
    """The episode one agent is in, and the RESET, END and STOP it obeys."""

    agent_id: int
    episode: int = -1
    """The last episode this agent was RESET for (−1: none yet)."""
    nonce: str | None = None
    """That episode's nonce: END and STOP must carry it."""
    conflicting: set[str] = field(default_factory=set)
    """Nonces of a second, different RESET for the current episode."""

    def on_reset(self, episode: int, nonce: str, rejoining: Collection[int], team: int) -> ResetVerdict:
        """Judge a RESET (already authenticated) for ``episode`` with ``nonce`` whose team has
        ``team`` agents and resumes ``rejoining``; a new episode becomes this agent's."""
        if episode == self.episode:
            if nonce != self.nonce:
                if nonce in self.conflicting:
                    return ResetVerdict.REPEATED
                self.conflicting.add(nonce)
                return ResetVerdict.CONFLICT
            return ResetVerdict.RESYNC if self.agent_id in rejoining else ResetVerdict.REPEATED
        follows = episode == self.episode + 1 or (self.episode == -1 and self.agent_id in rejoining)
        if not follows:
            return ResetVerdict.STALE if episode < self.episode else ResetVerdict.OUT_OF_SEQUENCE
        self.episode, self.nonce, self.conflicting = episode, nonce, set()
        return ResetVerdict.SIT_OUT if self.agent_id >= team else ResetVerdict.START

    def conflict_answers(self, nonce: str) -> list[str]:
        """The nonces a conflicting RESET's refusal goes to: the episode's own and the other one."""
        return [n for n in (self.nonce, nonce) if n is not None]

    def on_end(self, episode: int, nonce: str, running: bool) -> EndVerdict:
        """Judge an END; ``running``: this agent is acting in its episode."""
        if nonce != self.nonce:
            return EndVerdict.REFUSED
        return EndVerdict.END if episode == self.episode and running else EndVerdict.UNEXPECTED

    def obeys_stop(self, nonce: str | None) -> bool:
        """A STOP ends the agent before any RESET, or with the episode's nonce (or a conflicting
        RESET's, whose sim is told to stop too)."""
        if self.nonce is None:
            return True
        return nonce is not None and (nonce == self.nonce or nonce in self.conflicting)
