"""The sim's action collector: what counts for a step, when a step is complete, the ages it records."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.comm.messages import ActionMsg, MessageCounters, encode_fields
from swarm_runtime.protocol.sim import ActionCollector, candidate_receivers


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
        # its key and its agent agree, but a team of 3 has no agent 3
        ("swarm/r/data/act/3", act(3, 5, [0]), "invalid_sender_mismatch"),
        # it claims to have expected 3 aggregates where it was sent 2 neighbours
        ("swarm/r/data/act/0", act(0, 5, [0, 0], expected=3), "invalid_wrong_shape"),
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


# ---------------------------------------------------------------- addressed routing's candidates


def _distances(positions: np.ndarray) -> np.ndarray:
    return np.linalg.norm(positions[:, None] - positions[None], axis=-1)


def _neighbour_pairs(adjacency: np.ndarray) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in zip(*np.nonzero(adjacency), strict=True)}


@pytest.mark.parametrize("name", ["flocking", "motion"])
def test_the_candidates_hold_every_neighbour_after_the_step_whatever_the_actions(name: str) -> None:
    from swarm_runtime.tasks import get_task

    overrides: dict[str, object] = {"communication_range": 2.0}
    if name == "motion":
        overrides["planner_iterations"] = 300
    task = get_task(name).with_overrides(overrides)
    rng = np.random.default_rng(11)
    state = task.sample_initial_states(12, 1, rng)
    entered = 0
    for _ in range(25):
        # actions far beyond the bounds: the step saturates them, the reach must still hold
        actions = rng.normal(scale=50.0, size=(1, 12, task.output_features))
        reach = task.step_reach(state)
        assert reach is not None and reach.shape == (1, 12)
        candidates = candidate_receivers(_distances(state.positions[0]), reach[0], task.communication_range)
        before = _neighbour_pairs(task.adjacency(state)[0])
        state = task.step(state, actions)
        after = _neighbour_pairs(task.adjacency(state)[0])
        assert after <= {(i, j) for i, to in enumerate(candidates) for j in to}
        entered += len(after - before)
    assert entered > 0  # pairs came into range: R alone would have missed them


def test_a_candidate_is_within_range_plus_both_reaches_boundary_included() -> None:
    reach = np.array([0.25, 0.5, 0.0])
    # agent 1 exactly at R + 0.25 + 0.5 from agent 0; agent 2 a hair beyond R + 0.25 from agent 0
    positions = np.array([[0.0, 0.0], [2.75, 0.0], [0.0, -2.25 * (1 + 1e-6)]])
    assert candidate_receivers(_distances(positions), reach, 2.0) == [[1], [0], []]
    assert candidate_receivers(_distances(positions), None, 2.0) == [[1, 2], [0, 2], [0, 1]]  # all


def test_the_reach_is_how_far_a_step_moves_an_agent_at_most() -> None:
    from swarm_runtime.tasks import get_task

    rng = np.random.default_rng(2)
    flocking = get_task("flocking")
    state = flocking.sample_initial_states(6, 2, rng)
    moved = np.linalg.norm(
        flocking.step(state, rng.normal(size=(2, 6, 2))).positions - state.positions, axis=-1
    )
    np.testing.assert_allclose(moved, flocking.step_reach(state), rtol=1e-12)  # exact: T·|v|

    motion = get_task("motion").with_overrides({"planner_iterations": 300})
    state = motion.sample_initial_states(4, 1, rng)
    reach = motion.step_reach(state)
    for scale, saturated in ((100.0, True), (0.01, False)):
        moved = np.linalg.norm(
            motion.step(state, rng.normal(scale=scale, size=(1, 4, 2))).positions - state.positions, axis=-1
        )
        assert np.all(moved <= reach * (1 + 1e-12))
        assert np.allclose(moved, reach) == saturated


def test_keys_are_checked_against_the_agent_every_time_and_forged_keys_do_not_grow_memory() -> None:
    c, counters = collector()
    c.on_action("swarm/r/data/act/1", act(1, 5, [0]))  # agent 1's key, now remembered
    c.on_action("swarm/r/data/act/1", act(2, 5, [0]))  # agent 2's action on it
    assert counters.counts["invalid_sender_mismatch"] == 1
    for zeros in range(1, 60):  # the same agent under ever new spellings of its key: none is its key
        c.on_action("swarm/r/data/act/" + "0" * zeros + "2", act(2, 5, [0]))
    assert len(c._senders) <= c.agents
    assert counters.counts["invalid_sender_mismatch"] == 60
    assert set(c.actions) == {1}
    c.on_action("swarm/r/data/act/2", act(2, 5, [0]))
    assert set(c.actions) == {1, 2}


# ---------------------------------------------------------------- realtime: held and late actions
TEAM = {0: np.array([1]), 1: np.array([0])}


def holding(hold_steps: int | None) -> tuple[ActionCollector, MessageCounters]:
    counters = MessageCounters()
    c = ActionCollector(agents=2, action_size=2, max_age_steps=2, counters=counters, hold_steps=hold_steps)
    return c, counters


def step(c: ActionCollector, t: int, *acts: tuple[int, int]) -> tuple[np.ndarray, list[int]]:
    """Open step t, deliver (agent, for_step) actions while it is open, close it, apply: the
    control and the ages."""
    c.begin(t, TEAM)
    for agent, s in acts:
        c.on_action(f"swarm/r/data/act/{agent}", act(agent, s, [0], action=[float(s), 0.0]))
    c.close()
    control, ages = c.applied(t)
    return control, ages.tolist()


def test_on_time_actions_apply_with_age_zero() -> None:
    c, counters = holding(hold_steps=3)
    control, ages = step(c, 0, (0, 0), (1, 0))
    assert ages == [0, 0] and control.tolist() == [[0.0, 0.0], [0.0, 0.0]]  # step 0's actions
    assert counters.counts["actions_applied_late"] == 0 and counters.counts["actions_zeroed"] == 0


def test_a_late_action_is_applied_from_the_next_step_with_its_age() -> None:
    c, counters = holding(hold_steps=3)
    step(c, 0, (1, 0))  # agent 0 misses step 0: zero control
    c.on_action("swarm/r/data/act/0", act(0, 0, [0], action=[9.0, 0.0]))  # between the steps
    control, ages = step(c, 1, (1, 1))  # and misses step 1 too: its late step-0 action serves
    assert ages == [1, 0] and control.tolist() == [[9.0, 0.0], [1.0, 0.0]]
    assert counters.counts["actions_late"] == 1 and counters.counts["actions_applied_late"] == 1
    assert counters.counts["actions_zeroed"] == 1  # step 0's


def test_the_hold_expires_after_hold_steps_boundary_included() -> None:
    c, counters = holding(hold_steps=2)
    step(c, 0, (0, 0), (1, 0))
    assert step(c, 1, (1, 1))[1] == [1, 0]
    assert step(c, 2, (1, 2))[1] == [2, 0]  # hold_steps old: still applied
    assert step(c, 3, (1, 3))[1] == [-1, 0]  # one more: zero control
    assert counters.counts["actions_zeroed"] == 1


def test_without_a_hold_a_late_action_is_dropped_and_the_step_is_zero() -> None:
    c, counters = holding(hold_steps=None)
    step(c, 0, (0, 0), (1, 0))
    assert step(c, 1, (1, 1))[1] == [-1, 0]  # no hold: agent 0's step-0 action does not serve
    c.on_action("swarm/r/data/act/0", act(0, 1, [0]))  # after step 1 closed: late
    assert step(c, 2, (1, 2))[1] == [-1, 0]
    assert counters.counts["actions_late"] == 1 and counters.counts["actions_applied_late"] == 0


def test_a_late_action_older_than_the_held_one_never_replaces_it() -> None:
    c, counters = holding(hold_steps=3)
    step(c, 0, (1, 0))
    c.on_action("swarm/r/data/act/0", act(0, 1, [0], action=[1.0, 0.0]))  # step 1's, before it opens
    assert counters.counts["actions_unexpected_step"] == 1  # a step not yet open is not held
    step(c, 1, (1, 1))
    c.on_action("swarm/r/data/act/0", act(0, 1, [0], action=[1.0, 0.0]))  # now late: held
    c.on_action("swarm/r/data/act/0", act(0, 0, [0], action=[7.0, 0.0]))  # older still: not taken
    control, ages = step(c, 2, (1, 2))
    assert ages == [1, 0] and control[0].tolist() == [1.0, 0.0]
    assert counters.counts["actions_late_superseded"] == 1


def test_a_late_action_is_checked_against_its_own_steps_neighbours_and_the_window() -> None:
    c, counters = holding(hold_steps=1)
    step(c, 0, (1, 0))
    c.begin(1, {0: np.array([]), 1: np.array([0])})  # at step 1 agent 0 had no neighbour
    c.close()
    c.applied(1)
    c.on_action("swarm/r/data/act/0", act(0, 1, [0]))  # one age for no neighbour listed
    assert counters.counts["invalid_wrong_shape"] == 1
    step(c, 2, (1, 2))
    step(c, 3, (1, 3))
    c.on_action("swarm/r/data/act/0", act(0, 1, [0]))  # step 1 is out of the hold's reach
    assert counters.counts["actions_late_too_old"] == 1
    assert step(c, 4, (1, 4))[1] == [-1, 0]


# ---------------------------------------------------------------- pinned by surviving mutants
def test_each_accepted_action_adds_its_counts() -> None:
    c, counters = collector()
    c.on_action("swarm/r/data/act/0", act(0, 5, [0, -1]))  # heard 1 of 2
    c.on_action("swarm/r/data/act/1", act(1, 5, [1]))  # heard 1 of 1
    assert counters.counts["actions_received"] == 2
    assert counters.counts["aggregates_heard"] == 2 and counters.counts["aggregates_expected"] == 3
    assert c.ages().dtype == np.int8  # one byte per pair in trajectory.npz


def test_a_late_copy_of_an_action_already_taken_is_a_duplicate_not_held() -> None:
    c, counters = holding(hold_steps=3)
    step(c, 0, (0, 0), (1, 0))
    c.on_action("swarm/r/data/act/0", act(0, 0, [0]))  # step 0's again, once step 0 closed
    assert counters.counts["actions_duplicate"] == 1 and counters.counts["actions_late_superseded"] == 0
    assert step(c, 1, (0, 1), (1, 1))[1] == [0, 0]


def test_a_step_not_yet_open_is_never_taken_for_a_late_one() -> None:
    c, counters = holding(hold_steps=3)
    step(c, 0, (0, 0), (1, 0))
    c.on_action("swarm/r/data/act/0", act(0, 3, [0]))  # far ahead
    assert counters.counts["actions_unexpected_step"] == 1
    assert counters.counts["actions_late"] == 0 and counters.counts["actions_late_too_old"] == 0


def test_an_action_hold_steps_old_still_arrives_in_time_to_serve() -> None:
    c, counters = holding(hold_steps=2)
    step(c, 0, (1, 0))
    step(c, 1, (1, 1))
    step(c, 2, (1, 2))
    c.begin(3, TEAM)
    c.on_action("swarm/r/data/act/1", act(1, 3, [0]))
    c.close()
    c.on_action("swarm/r/data/act/0", act(0, 1, [0], action=[5.0, 0.0]))  # step 1's: 2 old at step 3
    assert counters.counts["actions_late_too_old"] == 0  # still in the window: held
    control, ages = c.applied(3)
    assert ages.tolist() == [2, 0] and control[0].tolist() == [5.0, 0.0]
    c.begin(4, TEAM)
    c.close()
    c.on_action("swarm/r/data/act/0", act(0, 1, [0]))  # step 1's at step 4: past the hold
    assert counters.counts["actions_late_too_old"] == 1


def test_every_robot_applying_a_late_command_is_counted() -> None:
    c, counters = holding(hold_steps=3)
    step(c, 0)
    c.on_action("swarm/r/data/act/0", act(0, 0, [0]))
    c.on_action("swarm/r/data/act/1", act(1, 0, [0]))
    assert step(c, 1)[1] == [1, 1]
    assert counters.counts["actions_applied_late"] == 2


def test_a_candidate_exactly_at_the_slackened_bound_is_included() -> None:
    from swarm_runtime.protocol.sim import CANDIDATE_SLACK

    reach = np.array([0.25, 0.5])
    bound = (2.0 + 0.25 + 0.5) * (1.0 + CANDIDATE_SLACK)
    distances = np.array([[0.0, bound], [bound, 0.0]])
    assert candidate_receivers(distances, reach, 2.0) == [[1], [0]]
    beyond = np.nextafter(bound, np.inf)
    assert candidate_receivers(np.array([[0.0, beyond], [beyond, 0.0]]), reach, 2.0) == [[], []]
