"""The sim's episode rules without a network (protocol/sim_episode.py): silence, losses and
rejoins, resyncs, which reports are waited for, and the verdict on missing or refusing acks."""

from __future__ import annotations

import pytest

from swarm_runtime import exit_codes
from swarm_runtime.comm.messages import EpisodeAckMsg, MessageCounters, ReportMsg
from swarm_runtime.protocol.sim_episode import SILENT_AFTER_STEPS, ForgedTraffic, SimEpisode

NONCE = "a" * 32
DIGEST = "d" * 64


def episode(team: int = 3) -> SimEpisode:
    e = SimEpisode(0, range(team), MessageCounters(), "run")
    e.reset_sent({"episode": 0, "weights_version": 0, "weights_sha256": DIGEST, "nonce": NONCE})
    return e


def ack(agent: int, **changes: object) -> EpisodeAckMsg:
    fields: dict[str, object] = {
        "episode": 0,
        "agent": agent,
        "weights_version": 0,
        "weights_sha256": DIGEST,
        "diss": True,
        "diss_values": [0.5],
        "token": "1" * 32,
        "nonce": NONCE,
    }
    return EpisodeAckMsg(**{**fields, **changes})  # type: ignore[arg-type]


def test_silent_after_consecutive_missed_steps_and_awaited_again_once_it_acts() -> None:
    e = episode()
    for t in range(SILENT_AFTER_STEPS - 1):
        assert e.note_silent(t, acted=[0, 1], missing=[2]) == []
    assert e.silent == {}  # the boundary: one step short
    (note,) = e.note_silent(5, acted=[0], missing=[1, 2])  # 1 missed once: not silent
    assert "agent 2 missed" in note and e.silent == {2: 5} and e.counters.counts["agents_silent"] == 1
    assert e.note_silent(6, acted=[2, 1], missing=[]) == ["agent 2 acts again at step 6"]
    assert e.silent == {} and e.went_silent == {2: 5} and e.missed_in_a_row == {}


def test_a_lost_agent_rejoins_once_and_only_while_the_episode_runs() -> None:
    e = episode()
    assert not e.token_back(1, 3, alive={0, 2})  # never lost: a first token is no rejoin
    e.agent_lost(1, 4)
    e.agent_lost(1, 9)  # the first loss counts
    assert not e.token_back(1, 6, alive={0, 1, 2})  # already alive again: nothing new
    assert e.token_back(1, 6, alive={0, 2}) and e.rejoined == {1: 6}
    e.finished = True
    e.agent_lost(0, 7)
    assert not e.token_back(0, 8, alive={2})  # after STOP: no rejoin
    assert e.agents_summary() == {
        "agents_lost": {"0": 7, "1": 4},
        "agents_rejoined": {"1": 6},
        "agents_silent": {},
    }


def test_an_agent_resumes_after_a_gap_and_not_at_step_zero_or_in_sequence() -> None:
    e = episode()
    assert e.resuming([0, 1, 2], 0) == []  # step 0: nothing to resume
    assert e.resuming([0, 2], 1) == []  # 1 was not sent this step
    assert e.resuming([0, 1, 2], 2) == [1]  # 1 missed step 1
    e.acted([0, 1, 2])
    assert e.resuming([0, 1, 2], 3) == []


def test_a_resume_is_offered_again_every_step_until_the_agent_acts() -> None:
    """After a partition an agent's token can come back before the routes that carry the RESET:
    an offer made once was lost, and the agent ignored every observation until it gave up."""
    e = episode()
    e.resuming([0, 1, 2], 0)
    e.acted([0, 1, 2])
    assert e.resuming([0, 2], 1) == []  # 1 lost for a step
    assert e.resuming([0, 1, 2], 2) == [1]
    e.acted([0, 2])  # 1 did not act: its RESET may have been lost
    assert e.resuming([0, 1, 2], 3) == [1]
    assert e.resuming([0, 2], 4) == []  # not sent this step: nothing to offer it now
    e.acted([0, 2])
    assert e.resuming([0, 1, 2], 5) == [1]  # a gap again, and still not resumed
    e.acted([1])
    assert e.resuming([0, 1, 2], 6) == []


def test_reports_are_awaited_from_agents_that_ran_and_were_not_lost_for_good() -> None:
    e = episode(team=4)
    e.agent_lost(1, 2)
    e.agent_lost(2, 2)
    e.token_back(2, 5, alive=set())
    assert e.reports_wanted(ever_alive={0, 1, 2, 5}) == {0, 2}  # 3 never ran; 5 is not in the team


def test_a_report_counts_only_with_the_nonce_once_reports_are_open() -> None:
    e = episode()
    report = ReportMsg(agent=0, counters={"x": 1}, latency_ms=[1.0], nonce=NONCE)
    assert e.on_report(report) is None and e.reports == {}  # before END or STOP
    e.reports_open = True
    e.on_report(ReportMsg(agent=0, counters={"x": 1}, latency_ms=[1.0], nonce="b" * 32))
    assert e.reports == {} and e.counters.counts["reports_unexpected"] == 2
    e.on_report(report)
    assert e.reports[0].counters == {"x": 1} and e.reports[0].latency_ms == [1.0]
    note = e.on_report(ReportMsg(agent=0, counters={"x": 2}, latency_ms=[1.0], nonce=NONCE))
    assert note is not None and "agent 0" in note and e.reports == {} and e.report_conflicts == {0}


def test_acks_decide_the_refusal_missing_first_then_a_refused_model() -> None:
    e = episode(team=2)
    assert e.refusal(1.0) == (exit_codes.NOT_READY, "agents did not acknowledge episode 0 within 1 s: [0, 1]")
    assert not e.on_ack(ack(0, nonce="b" * 32)) and e.acks == {}
    assert e.on_ack(ack(0))
    e.counters.add("invalid_unauthenticated", 2)
    code, reason = e.refusal(1.0) or (None, "")
    assert code == exit_codes.NOT_READY and "[1]" in reason and "2 message(s) failed authentication" in reason
    assert e.on_ack(ack(1, refused="3 outputs"))
    assert e.refusal(1.0) == (exit_codes.MODEL_REFUSED, "1 agent(s) refused the model (agent 1: 3 outputs)")
    e.acks.pop(1)
    assert e.on_ack(ack(1)) and e.refusal(1.0) is None


def test_a_second_different_ack_is_forgery_until_stop_and_only_counted_after() -> None:
    e = episode(team=2)
    assert e.on_ack(ack(0))
    with pytest.raises(ForgedTraffic, match=r"two different acks from agent 0 for episode 0.*run id run"):
        e.on_ack(ack(0, token="2" * 32))
    e.finished = True
    assert not e.on_ack(ack(0, token="3" * 32))  # after STOP it stops nothing; it is still counted
    assert e.counters.counts["forgeries_detected"] == 2


def test_the_reported_certificate_says_whether_the_agents_agree() -> None:
    e = episode(team=2)
    assert e.reported_certificate() is None
    e.on_ack(ack(0))
    e.on_ack(ack(1, diss_values=[0.7]))
    certificate = e.reported_certificate()
    assert certificate is not None and certificate["agents"] == 2 and certificate["agree"] is False


# ---------------------------------------------------------------- pinned by surviving mutants
def test_an_ack_that_does_not_count_says_so_whatever_its_reason() -> None:
    """Each refusal returns False (the sim counts the agent as acknowledged only on True), also
    after STOP, when a forgery is only counted."""
    e = episode(team=2)
    assert not e.on_ack(ack(0, weights_sha256="e" * 64))  # another model's hash
    assert e.counters.counts["invalid_wrong_weights"] == 1 and e.acks == {}
    assert not e.on_ack(ack(0, weights_version=1))
    assert e.counters.counts["invalid_wrong_weights"] == 2
    assert e.on_ack(ack(0))
    assert not e.on_ack(ack(0))  # the same ack again: a duplicate
    assert e.counters.counts["acks_duplicate"] == 1
    e.finished = True
    assert not e.on_ack(ack(1, conflict=True))  # two RESETs reported, after STOP: counted only
    assert not e.on_ack(ack(0, token="2" * 32))
    assert e.counters.counts["forgeries_detected"] == 2 and set(e.acks) == {0}
    assert not e.on_ack(ack(5)) and e.counters.counts["acks_unexpected"] == 1  # not of the team


def test_a_report_of_an_agent_outside_the_team_never_counts_and_one_kept_is_whole() -> None:
    e = episode(team=2)
    e.reports_open = True
    e.on_report(ReportMsg(agent=7, counters={"x": 1}, latency_ms=[1.0], nonce=NONCE))
    assert e.reports == {} and e.counters.counts["reports_unexpected"] == 1
    e.on_report(ReportMsg(agent=1, counters={"x": 1}, latency_ms=[2.0], nonce=NONCE, episode=1))
    assert e.reports == {} and e.counters.counts["reports_unexpected"] == 2
    full = ReportMsg(agent=1, counters={"x": 1}, latency_ms=[2.0], nonce=NONCE, diss_values=[0.25],
                     weights_sha256=DIGEST)  # fmt: skip
    e.on_report(full)
    kept = e.reports[1]
    assert (kept.diss_values, kept.weights_sha256, kept.latency_ms) == ([0.25], DIGEST, [2.0])


def test_an_agent_first_sent_at_step_one_resumes_there() -> None:
    e = episode()
    assert e.resuming([0, 1], 0) == []
    assert e.resuming([0, 1, 2], 1) == [2]  # 2 missed step 0: a gap even this early


def test_the_summary_names_silent_agents_and_the_certificate_is_whole() -> None:
    e = episode()
    for t in range(SILENT_AFTER_STEPS):
        e.note_silent(t, acted=[0, 1], missing=[2])
    assert e.agents_summary()["agents_silent"] == {"2": SILENT_AFTER_STEPS - 1}
    e.on_ack(ack(0, diss_tight_values=[0.25]))
    assert e.reported_certificate() == {
        "diss": True,
        "diss_values": [0.5],
        "diss_tight_values": [0.25],
        "agents": 1,
        "agree": True,
        "weights_sha256": DIGEST,
    }
