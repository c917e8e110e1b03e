"""The sim's action collector: what counts for a step, when a step is complete, the ages it records."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.comm.messages import ActionMsg, MessageCounters, encode_fields
from swarm_runtime.runtime.sim_protocol import ActionCollector


def act(agent: int, step: int, ages: list[int], **changes: object) -> bytes:
    fields: dict[str, object] = {
        "step": step,
        "agent": agent,
        "action": [0.1, -0.2],
        "heard": sum(a >= 0 for a in ages),
        "expected": len(ages),
        "ages": ages,
        **changes,
    }
    return encode_fields(ActionMsg, **fields)


def collector() -> tuple[ActionCollector, MessageCounters]:
    counters = MessageCounters()
    c = ActionCollector(agents=3, action_size=2, max_age_steps=2, counters=counters)
    c.begin(5, {0: np.array([1, 2]), 1: np.array([0]), 2: np.array([0])})
    return c, counters


def test_a_step_completes_when_every_expected_agent_acted_once() -> None:
    c, counters = collector()
    assert c.awaited == 3 and not c.complete
    c.on_action("swarm/r/data/act/0", act(0, 5, [0, 2]))
    c.on_action("swarm/r/data/act/0", act(0, 5, [1, 1]))  # a second one for the same step
    assert counters.counts["actions_duplicate"] == 1 and c.awaited == 2
    c.on_action("swarm/r/data/act/1", act(1, 5, [-1]))
    c.agent_lost(2)
    assert c.complete
    ages = c.ages()
    assert ages[0].tolist() == [-1, 0, 2] and ages[1].tolist() == [-1, -1, -1]
    assert c.missing(live={0, 1}) == set() and c.missing(live={0, 1, 2}) == {2}
    assert set(c.close()) == {0, 1}
    c.on_action("swarm/r/data/act/2", act(2, 5, [0]))
    assert counters.counts["actions_late"] == 1


@pytest.mark.parametrize(
    ("key", "payload", "counter"),
    [
        ("swarm/r/data/act/1", act(0, 5, [0, 0]), "invalid_sender_mismatch"),
        ("swarm/r/data/act/0", act(0, 4, [0, 0]), "actions_late"),
        ("swarm/r/data/act/0", act(0, 6, [0, 0]), "actions_unexpected_step"),
        ("swarm/r/data/act/0", act(0, 5, [0]), "invalid_wrong_shape"),
        ("swarm/r/data/act/0", act(0, 5, [0, 3]), "invalid_invalid_fields"),
        ("swarm/r/data/act/0", act(0, 5, [0, 0], heard=1), "invalid_invalid_fields"),
        ("swarm/r/data/act/0", act(0, 5, [0, 0], action=[0.0]), "invalid_wrong_shape"),
    ],
)
def test_actions_that_do_not_fit_the_step_are_counted_and_ignored(
    key: str, payload: bytes, counter: str
) -> None:
    c, counters = collector()
    c.on_action(key, payload)
    assert counters.counts[counter] == 1
    assert c.actions == {} and c.awaited == 3


def test_an_agent_that_was_sent_no_observation_is_not_collected() -> None:
    counters = MessageCounters()
    c = ActionCollector(agents=3, action_size=2, max_age_steps=2, counters=counters)
    c.begin(0, {0: np.array([1])})
    c.on_action("swarm/r/data/act/1", act(1, 0, [0]))
    assert counters.counts["actions_not_expected"] == 1 and c.awaited == 1


def test_an_action_needs_the_token_of_its_agents_ack() -> None:
    c, counters = collector()
    c.tokens = {0: "a" * 32}
    c.on_action("swarm/r/data/act/0", act(0, 5, [0, 0]))  # no token: a forgery
    c.on_action("swarm/r/data/act/0", act(0, 5, [0, 0], token="b" * 32))
    assert counters.counts["invalid_wrong_token"] == 2 and 0 not in c.actions
    c.on_action("swarm/r/data/act/0", act(0, 5, [0, 0], token="a" * 32))
    assert 0 in c.actions
    c.on_action("swarm/r/data/act/1", act(1, 5, [0]))  # agent 1 has no token on record: as before
    assert 1 in c.actions


def test_actions_of_another_episode_are_ignored() -> None:
    c, counters = collector()
    c.on_action("swarm/r/data/act/0", act(0, 5, [0, 0], episode=1))
    assert counters.counts["actions_other_episode"] == 1 and c.awaited == 3


def test_agents_not_awaited_may_still_act() -> None:
    counters = MessageCounters()
    c = ActionCollector(agents=3, action_size=2, max_age_steps=2, counters=counters)
    c.begin(0, {0: np.array([1]), 1: np.array([0])}, not_awaited=[1])
    assert c.awaited == 1
    c.on_action("swarm/r/data/act/1", act(1, 0, [0]))
    assert 1 in c.actions and c.awaited == 1
