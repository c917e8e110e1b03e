"""An agent's episode rules without a node: which RESET, END and STOP it obeys."""

from __future__ import annotations

import pytest

from swarm_runtime.protocol.episodes import AgentEpisodes, EndVerdict, ResetVerdict

A, B = "a" * 32, "b" * 32


def started(episode: int = 0, nonce: str = A, agent: int = 1) -> AgentEpisodes:
    rules = AgentEpisodes(agent)
    for e in range(episode + 1):
        assert rules.on_reset(e, nonce if e == episode else f"{e:032d}", (), team=4) is ResetVerdict.START
    return rules


def test_the_first_reset_starts_episode_zero_and_the_next_one_follows() -> None:
    rules = AgentEpisodes(1)
    assert rules.on_reset(0, A, (), team=4) is ResetVerdict.START
    assert (rules.episode, rules.nonce) == (0, A)
    assert rules.on_reset(1, B, (), team=4) is ResetVerdict.START and rules.nonce == B


@pytest.mark.parametrize(("episode", "verdict"), [(0, ResetVerdict.STALE), (3, ResetVerdict.OUT_OF_SEQUENCE)])
def test_only_the_next_episode_follows(episode: int, verdict: ResetVerdict) -> None:
    rules = started(episode=1, nonce=A)
    assert rules.on_reset(episode, B, (), team=4) is verdict
    assert (rules.episode, rules.nonce) == (1, A)  # unchanged


def test_a_restarted_agent_joins_the_episode_under_way_only_when_named_rejoining() -> None:
    assert AgentEpisodes(2).on_reset(5, A, (), team=4) is ResetVerdict.OUT_OF_SEQUENCE
    rules = AgentEpisodes(2)
    assert rules.on_reset(5, A, (2,), team=4) is ResetVerdict.START and rules.episode == 5


def test_the_same_reset_again_is_a_no_op_unless_it_resumes_this_agent() -> None:
    rules = started()
    assert rules.on_reset(0, A, (), team=4) is ResetVerdict.REPEATED
    assert rules.on_reset(0, A, (0, 2), team=4) is ResetVerdict.REPEATED  # resumes others
    assert rules.on_reset(0, A, (1,), team=4) is ResetVerdict.RESYNC


def test_a_second_different_reset_is_a_conflict_once_then_a_repeat() -> None:
    rules = started()
    assert rules.on_reset(0, B, (), team=4) is ResetVerdict.CONFLICT
    assert rules.conflict_answers(B) == [A, B]  # both sims hear the refusal
    assert rules.on_reset(0, B, (), team=4) is ResetVerdict.REPEATED
    assert (rules.episode, rules.nonce) == (0, A)
    assert rules.on_reset(1, "c" * 32, (), team=4) is ResetVerdict.START and rules.conflicting == set()


def test_an_agent_beyond_the_team_sits_the_episode_out_at_the_boundary() -> None:
    assert AgentEpisodes(3).on_reset(0, A, (), team=4) is ResetVerdict.START
    sitting = AgentEpisodes(4)
    assert sitting.on_reset(0, A, (), team=4) is ResetVerdict.SIT_OUT
    assert sitting.episode == 0  # it is in the episode's sequence, only not acting


def test_an_end_needs_the_nonce_and_the_episode_it_runs() -> None:
    rules = started()
    assert rules.on_end(0, B, running=True) is EndVerdict.REFUSED
    assert rules.on_end(0, A, running=True) is EndVerdict.END
    assert rules.on_end(0, A, running=False) is EndVerdict.UNEXPECTED
    assert rules.on_end(1, A, running=True) is EndVerdict.UNEXPECTED


def test_a_stop_needs_the_nonce_once_reset() -> None:
    fresh = AgentEpisodes(0)
    assert fresh.obeys_stop(None) and fresh.obeys_stop(B)  # before any RESET, any STOP ends it
    rules = started()
    assert rules.obeys_stop(A) and not rules.obeys_stop(B) and not rules.obeys_stop(None)
    rules.on_reset(0, B, (), team=4)  # conflicting: its sim is told to stop as well
    assert rules.obeys_stop(B)
