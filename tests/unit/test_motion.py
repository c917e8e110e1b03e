"""The motion task: path geometry, features, dynamics, maps, the RRT + MPC expert, metrics, and
the paper's suites and claims."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from swarm_runtime.tasks import get_task
from swarm_runtime.tasks.base import Rollout
from swarm_runtime.tasks.motion import (
    FAR,
    MotionState,
    MotionTask,
    obstacle_offsets,
    path_lengths,
    point_at,
    project_progress,
)

L_PATH = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])  # 4 m, a right angle at s = 2


def task(**overrides: object) -> MotionTask:
    found = get_task("motion").with_overrides(dict(overrides))
    assert isinstance(found, MotionTask)
    return found


def state(
    positions: list[list[float]],
    goals: list[list[float]],
    obstacles: list[list[float]] | None = None,
    paths: np.ndarray | None = None,
) -> MotionState:
    """One trajectory by hand; paths default to the straight segments start → goal."""
    p, g = np.array([positions], dtype=float), np.array([goals], dtype=float)
    obs = np.array([obstacles if obstacles else [[FAR, FAR, 0.0]]], dtype=float)
    if paths is None:
        paths = np.stack([p, g], axis=2)
    return MotionState(positions=p, progress=np.zeros(p.shape[:2]), goals=g, obstacles=obs, paths=paths)


# ---------------------------------------------------------------------- path geometry
def test_point_at_follows_the_polyline_and_clamps_to_its_ends() -> None:
    lengths = path_lengths(L_PATH)
    np.testing.assert_allclose(lengths, [0.0, 2.0, 4.0])
    s = np.array([-1.0, 0.5, 2.0, 3.0, 9.0])
    points = point_at(np.broadcast_to(L_PATH, (5, 3, 2)), np.broadcast_to(lengths, (5, 3)), s)
    np.testing.assert_allclose(points, [[0, 0], [0.5, 0], [2, 0], [2, 1], [2, 2]], atol=1e-12)


def test_progress_never_goes_back_and_cannot_jump_past_its_window() -> None:
    paths, lengths = L_PATH[None], path_lengths(L_PATH)[None]
    # Beside the second leg, but progress is at 0.5 with a 1 m window: it may reach 1.5 only.
    s = project_progress(paths, lengths, np.array([[2.2, 1.0]]), np.array([0.5]), ahead=1.0)
    assert s[0] == pytest.approx(1.5)
    # Behind the current progress: progress stays.
    s = project_progress(paths, lengths, np.array([[0.1, 0.3]]), np.array([1.0]), ahead=1.0)
    assert s[0] == pytest.approx(1.0)
    # Within the window on the second leg: the nearest point there.
    s = project_progress(paths, lengths, np.array([[2.3, 0.6]]), np.array([2.0]), ahead=1.0)
    assert s[0] == pytest.approx(2.6)


# ---------------------------------------------------------------------- features and dynamics
def test_features_follow_the_papers_sums_within_the_sensing_range() -> None:
    t = task()
    # Robot 0 at 0.5 m from an obstacle's surface (+x side), robot 1 at 0.8 m above robot 0,
    # robot 2 far away; a padding obstacle (radius 0) is never sensed.
    s = state(
        [[5.0, 5.0], [5.0, 5.8], [15.0, 15.0]],
        [[6.0, 9.0], [1.0, 1.0], [15.0, 16.0]],
        obstacles=[[4.0, 5.0, 0.5], [FAR, FAR, 0.0]],
    )
    obs = t.observations(s)[0]
    np.testing.assert_allclose(obs[0, 0:2], [-1.0, -4.0])  # r_i − goal
    np.testing.assert_allclose(obs[0, 2:4], [0.5**-3, 0.0])  # Σ r_io/‖r_io‖⁴ points away from it
    np.testing.assert_allclose(obs[0, 4:6], [0.5**-1, 0.0])
    np.testing.assert_allclose(obs[0, 6:8], [0.0, -(0.8**-3)])  # robot 1 is above: pushed down
    np.testing.assert_allclose(obs[0, 8:10], [0.0, -(0.8**-1)])
    np.testing.assert_allclose(obs[1, 6:8], [0.0, 0.8**-3])
    assert np.all(obs[2, 2:] == 0.0)  # nothing within R_C = 1 m
    # Robot 1's obstacle surface is √(1 + 0.64) − 0.5 ≈ 0.78 m away: sensed.
    assert obs[1, 2] > 0


def test_a_robot_inside_an_obstacle_gets_finite_features_that_push_it_out() -> None:
    s = state([[4.1, 5.0], [9.0, 9.0]], [[9.0, 1.0], [1.0, 1.0]], obstacles=[[4.0, 5.0, 0.5]])
    obs = task().observations(s)[0, 0]
    assert np.all(np.isfinite(obs)) and obs[2] > 0 and obs[4] > 0  # +x: out of the disc
    direction, surface = obstacle_offsets(s.positions, s.obstacles)
    assert surface[0, 0, 0] == pytest.approx(-0.4)
    np.testing.assert_allclose(direction[0, 0, 0], [1.0, 0.0])


def test_guided_features_point_at_the_path_one_sensing_range_ahead() -> None:
    s = dataclasses.replace(
        state([[0.0, 0.0], [9.0, 9.0]], [[2.0, 2.0], [9.0, 12.0]]),
        paths=np.stack([L_PATH, np.array([[9.0, 9.0], [9.0, 10.5], [9.0, 12.0]])])[None],
    )
    obs = task(rrt_guidance=True).observations(s)[0]
    np.testing.assert_allclose(obs[0, 0:2], [-1.0, 0.0])  # the point at s = 1 m is (1, 0)
    np.testing.assert_allclose(obs[1, 0:2], [0.0, -1.0])
    plain = task().observations(s)[0]
    np.testing.assert_allclose(plain[0, 0:2], [-2.0, -2.0])


def test_step_bounds_the_speed_in_norm_and_leaves_slower_actions_alone() -> None:
    t = task()
    s = state([[5.0, 5.0], [8.0, 8.0]], [[9.0, 5.0], [8.0, 12.0]])
    nxt = t.step(s, np.array([[[3.0, 4.0], [0.3, 0.4]]]))
    np.testing.assert_allclose(nxt.positions[0, 0], [5.0 + 0.1 * 0.6, 5.0 + 0.1 * 0.8])
    np.testing.assert_allclose(nxt.positions[0, 1], [8.03, 8.04])
    assert nxt.progress[0, 0] == pytest.approx(0.06) and nxt.progress[0, 1] > 0


# ---------------------------------------------------------------------- maps and paths
@pytest.fixture(scope="module")
def sampled() -> tuple[MotionTask, MotionState]:
    t = task(obstacle_density=0.2, planner_iterations=300)
    return t, t.sample_initial_states(5, 2, np.random.default_rng(3))


def test_maps_reach_their_density_and_place_robots_with_clearance(sampled) -> None:  # type: ignore[no-untyped-def]
    from swarm_runtime.tasks._motion_expert import occupancy

    t, s = sampled
    c = t.config
    for b in range(s.batch):
        real = s.obstacles[b][s.obstacles[b, :, 2] > 0]
        covered = occupancy(real, c.map_size).mean()
        assert c.obstacle_density <= covered < c.obstacle_density + 0.02
        for points in (s.positions[b], s.goals[b]):
            _, surface = obstacle_offsets(points, real)
            assert surface.min() >= c.start_clearance
            gaps = np.linalg.norm(points[:, None] - points[None], axis=-1)[~np.eye(len(points), dtype=bool)]
            assert gaps.min() >= c.start_separation
            assert np.all((points >= c.start_clearance) & (points <= c.map_size - c.start_clearance))


def test_paths_join_start_to_goal_clear_of_the_inflated_obstacles(sampled) -> None:  # type: ignore[no-untyped-def]
    t, s = sampled
    c = t.config
    lengths = path_lengths(s.paths)
    for b in range(s.batch):
        real = s.obstacles[b][s.obstacles[b, :, 2] > 0]
        np.testing.assert_allclose(s.paths[b, :, 0], s.positions[b])
        np.testing.assert_allclose(s.paths[b, :, -1], s.goals[b])
        along = np.linspace(0.0, 1.0, 400)[None, :] * lengths[b, :, -1:]
        points = point_at(s.paths[b][:, None], lengths[b][:, None], along)  # (N, 400, 2)
        _, surface = obstacle_offsets(points.reshape(-1, 2), real)
        # The raster checks every 0.2 m with a cell of slack: a chord cuts a disc by < 1 cm.
        assert surface.min() >= c.robot_radius + c.obstacle_clearance - 0.01


def test_the_same_seed_gives_the_same_maps_starts_and_paths(sampled) -> None:  # type: ignore[no-untyped-def]
    t, s = sampled
    again = t.sample_initial_states(5, 2, np.random.default_rng(3))
    for name, array in s.arrays().items():
        np.testing.assert_array_equal(array, getattr(again, name), err_msg=name)
    other = t.sample_initial_states(5, 2, np.random.default_rng(4))
    assert not np.array_equal(other.positions, s.positions)


def test_states_stack_over_time_without_copying_the_episodes_arrays(sampled) -> None:  # type: ignore[no-untyped-def]
    t, s = sampled
    stacked = MotionState.stack_time([s, t.step(s, np.zeros_like(s.positions))])
    assert stacked.positions.shape == (2, 2, 5, 2) and stacked.progress.shape == (2, 2, 5)
    assert stacked.stall.shape == stacked.retreat.shape == stacked.anchor.shape == (2, 2, 5)
    assert stacked.obstacles.shape == s.obstacles.shape and stacked.paths.shape == s.paths.shape
    joined = MotionState.concat([s.select(slice(0, 1)), s.select(slice(1, 2))])
    assert joined.positions.shape == s.positions.shape and joined.obstacles.shape[1] >= 1


def test_in_a_jam_the_longest_path_goes_on_then_the_lowest_index_and_the_others_give_way() -> None:
    t = task(coordination=True)
    # Three robots 0.5 m apart (linked: under the separation plus 0.25 m), none moving: a jam once
    # the stall clock runs out. Paths are the straight segments to the goals.
    starts = [[10.0, 10.0], [10.5, 10.0], [11.0, 10.0]]
    for goals, winner in (
        ([[14.0, 10.0], [6.0, 10.0], [6.0, 12.0]], 2),  # lengths 4, 4.5, 5.39: the longest
        ([[14.0, 10.0], [4.0, 10.0], [6.0, 12.0]], 1),  # 4, 6.5, 5.39
        ([[13.0, 10.0], [7.5, 10.0], [14.0, 10.0]], 0),  # 3, 3, 3: the lowest index
    ):
        s = dataclasses.replace(state(starts, goals), stall=np.full((1, 3), t.config.deadlock_stall_s))
        after = t.step(s, np.zeros((1, 3, 2)))
        giving_way = after.retreat[0] > 0
        assert not giving_way[winner] and giving_way.sum() == 2, (goals, after.retreat)
        assert (after.stall == 0).all()  # the jam's clocks restart
        # After their retreats, the losers come back one by one in the same order: the second waits.
        first, second = sorted(
            np.flatnonzero(giving_way), key=lambda i: (-np.linalg.norm(np.subtract(goals[i], starts[i])), i)
        )
        assert after.hold[0, first] == 0.0 and after.hold[0, second] == t.config.deadlock_release_s
        assert after.hold[0, winner] == 0.0
    one_short = dataclasses.replace(s, stall=np.full((1, 3), t.config.deadlock_stall_s - 0.2))
    assert (t.step(one_short, np.zeros((1, 3, 2))).retreat == 0).all()  # not stalled long enough yet


def test_by_remaining_priority_the_robot_with_the_longer_way_left_goes_on() -> None:
    # Robot 0's path is the longer (14 m) but it is 10 m along it (4 m to go); robot 1 has 6 m to go.
    starts, goals = [[10.0, 10.0], [10.5, 10.0]], [[14.0, 10.0], [4.5, 10.0]]
    paths = np.array([[[0.0, 10.0], [10.0, 10.0], [14.0, 10.0]], [[10.5, 10.0], [4.5, 10.0], [4.5, 10.0]]])
    for priority, winner in (("path", 0), ("remaining", 1)):
        t = task(coordination=True, deadlock_priority=priority)
        s = dataclasses.replace(
            state(starts, goals, paths=paths[None]),
            progress=np.array([[10.0, 0.0]]),
            stall=np.full((1, 2), t.config.deadlock_stall_s),
        )
        after = t.step(s, np.zeros((1, 2, 2)))
        assert after.retreat[0, winner] == 0.0 and after.retreat[0, 1 - winner] > 0, (priority, after.retreat)
        # The winner holds the right of way (by remaining priority only), the loser has none.
        expected = [0.0, t.config.deadlock_lead_s] if priority == "remaining" else [0.0, 0.0]
        np.testing.assert_array_equal(after.lead[0], expected)
    # The right of way outranks the longer way left, and runs down with time.
    t = task(coordination=True, deadlock_priority="remaining")
    led = dataclasses.replace(
        state(starts, goals, paths=paths[None]),
        progress=np.array([[10.0, 0.0]]),
        stall=np.full((1, 2), t.config.deadlock_stall_s),
        lead=np.array([[0.5, 0.0]]),
    )
    after = t.step(led, np.zeros((1, 2, 2)))
    assert after.retreat[0, 0] == 0.0 and after.retreat[0, 1] > 0
    np.testing.assert_array_equal(after.lead[0], [t.config.deadlock_lead_s, 0.0])
    quiet = dataclasses.replace(led, stall=np.zeros((1, 2)))  # no jam: the lead only runs down
    np.testing.assert_allclose(t.step(quiet, np.zeros((1, 2, 2))).lead[0], [0.5 - t.config.time_step, 0.0])


def test_robots_at_their_goals_wait_longest_and_a_release_of_zero_sends_all_back_at_once() -> None:
    # Robot 0 has arrived (at its goal, the longest path of the three); 1 and 2 have not.
    starts = [[10.0, 10.0], [10.5, 10.0], [11.0, 10.0]]
    goals = [[10.0, 10.0], [7.0, 10.0], [6.0, 10.0]]
    paths = np.stack(
        [
            np.array([[0.0, 10.0], [10.0, 10.0]]),
            *(np.array([s_, g]) for s_, g in zip(starts[1:], goals[1:], strict=True)),
        ]
    )[None]
    for release in (1.5, 0.0):
        t = task(coordination=True, deadlock_release_s=release)
        s = dataclasses.replace(
            state(starts, goals, paths=paths), stall=np.full((1, 3), t.config.deadlock_stall_s)
        )
        after = t.step(s, np.zeros((1, 3, 2)))
        assert after.retreat[0, 2] == 0.0 and (after.retreat[0, :2] > 0).all()  # 2: the longer way left
        np.testing.assert_array_equal(after.hold[0], [release, 0.0, 0.0])  # the parked robot last


def test_a_robot_backs_first_then_holds_where_it_backed_to_then_goes_on() -> None:
    t = task(coordination=True, deadlock_release_s=1.0)
    dt = t.config.time_step
    paths = np.array([[[10.0, 10.0], [16.0, 10.0]], [[3.0, 3.0], [3.0, 5.0]]])[None]
    s = state([[12.0, 10.0], [3.0, 3.0]], [[16.0, 10.0], [3.0, 5.0]], paths=paths)
    s = dataclasses.replace(
        s,
        progress=np.array([[2.0, 0.0]]),
        retreat=np.array([[2 * dt, 0.0]]),
        hold=np.array([[3 * dt, 0.0]]),
        anchor=np.array([[1.5, 0.0]]),
    )
    zero = np.zeros((1, 2, 2))
    # Backing: the anchor goes back at full speed; the hold waits for the retreat to end.
    s = t.step(s, zero)
    assert abs(s.retreat[0, 0] - dt) < 1e-12 and s.hold[0, 0] == 3 * dt and abs(s.anchor[0, 0] - 1.4) < 1e-12
    s = t.step(s, zero)
    assert s.retreat[0, 0] == 0.0 and s.hold[0, 0] == 3 * dt and abs(s.anchor[0, 0] - 1.4) < 1e-12
    # Holding: the anchor stays, progress stays at it, no stall counts; the expert heads back to it.
    action = t.expert_actions(s)[0, 0]
    assert action[0] < -0.5, action  # from 2.0 m along the path back towards 1.4 m, not on
    held = t.step(s, zero)
    assert abs(held.hold[0, 0] - 2 * dt) < 1e-12 and held.anchor[0, 0] == s.anchor[0, 0]
    assert held.progress[0, 0] <= s.anchor[0, 0] and held.stall[0, 0] == 0.0
    for _ in range(2):
        held = t.step(held, zero)
    assert held.hold[0, 0] == 0.0
    held = dataclasses.replace(held, positions=np.array([[[11.4, 10.0], [3.0, 3.0]]]))  # it went back
    assert t.expert_actions(held)[0, 0, 0] > 0.5  # released: on towards the goal
    assert t.step(held, zero).stall[0, 0] > 0  # and stalling counts again


def test_a_state_saved_before_the_jam_bookkeeping_loads_with_it_at_zero(sampled) -> None:  # type: ignore[no-untyped-def]
    _, s = sampled
    saved = {k: v for k, v in s.arrays().items() if k not in MotionState.BOOKKEEPING}
    loaded = MotionState.from_arrays(saved)
    for name in MotionState.BOOKKEEPING:
        np.testing.assert_array_equal(getattr(loaded, name), np.zeros(s.progress.shape), err_msg=name)
    again = MotionState.from_arrays(s.arrays())
    np.testing.assert_array_equal(again.positions, s.positions)
    with pytest.raises(KeyError):
        MotionState.from_arrays({k: v for k, v in saved.items() if k != "goals"})  # only those may be missing


# ---------------------------------------------------------------------- the expert
def test_the_expert_passes_two_robots_meeting_head_on_at_the_separation() -> None:
    t = task(duration=14.0)
    s = state([[5.0, 10.0], [15.0, 10.02]], [[15.0, 10.0], [5.0, 10.02]])
    rollout = t.rollout(s, t.expert_policy(), record_expert=False)
    p = rollout.states.positions[0]
    gap = np.linalg.norm(p[:, 0] - p[:, 1], axis=-1)
    assert gap.min() >= t.config.robot_separation - 0.02
    record = t.metrics(rollout)[0]
    assert record["success"] == 1.0, record
    assert np.all(
        np.linalg.norm(np.diff(p, axis=0), axis=-1) <= t.config.max_speed * t.config.time_step + 1e-9
    )


def test_the_expert_follows_its_rrt_path_round_an_obstacle_in_the_way() -> None:
    from swarm_runtime.tasks._motion_expert import PathPlanner

    t = task(duration=16.0)
    starts, goals, obstacle = (
        np.array([[5.0, 10.0], [5.0, 3.0]]),
        np.array([[15.0, 10.1], [15.0, 3.0]]),
        [10.0, 10.0, 1.0],
    )
    planner = PathPlanner(np.array([obstacle]), 20.0, t.config.robot_radius + t.config.obstacle_clearance)
    planned = [planner.plan(a, b, seed=1, iterations=500) for a, b in zip(starts, goals, strict=True)]
    assert len(planned[0]) > 2 and len(planned[1]) == 2  # round the obstacle; straight where nothing is
    width = max(len(p) for p in planned)
    paths = np.stack([np.concatenate([p, np.repeat(p[-1:], width - len(p), axis=0)]) for p in planned])[None]
    s = state(starts.tolist(), goals.tolist(), obstacles=[obstacle], paths=paths)
    rollout = t.rollout(s, t.expert_policy(), record_expert=False)
    record = t.metrics(rollout)[0]
    margin = t.config.robot_radius + t.config.obstacle_clearance
    assert record["min_clearance"] >= margin - 0.02 and record["success"] == 1.0, record


def test_paths_keep_inside_the_mpc_s_walls_so_no_gap_the_walls_close_holds_a_robot() -> None:
    from swarm_runtime.tasks._motion_expert import WALL_MARGIN, PathPlanner

    # An obstacle 0.4 m from the bottom edge: with the inflation (0.3 m) the gap under it is open to
    # a planner searching all of [0, 20]², closed for the MPC, whose wall sits 0.2 m inside the edge.
    # A robot sent under it stopped there for the rest of the episode (seen at N = 30).
    t = task(duration=12.0)
    obstacle = [10.0, 1.0, 0.6]
    start, goal = np.array([8.5, 0.5]), np.array([11.5, 0.5])
    planner = PathPlanner(np.array([obstacle]), 20.0, t.config.robot_radius + t.config.obstacle_clearance)
    assert not planner.valid(10.0, 0.05) and not planner.valid(5.0, WALL_MARGIN) and planner.valid(5.0, 0.5)
    path = planner.plan(start, goal, seed=3, iterations=500)
    assert path[:, 1].min() >= WALL_MARGIN and path[:, 1].max() > 1.9  # over the obstacle, not under
    other = np.array([[3.0, 10.0]] + [[3.0, 12.0]] * (len(path) - 1))  # a second robot far away
    paths = np.stack([path, other])[None]
    s = state([start.tolist(), [3.0, 10.0]], [goal.tolist(), [3.0, 12.0]], obstacles=[obstacle], paths=paths)
    record = t.metrics(t.rollout(s, t.expert_policy(), record_expert=False))[0]
    assert record["success"] == 1.0, record


def test_a_one_lane_corridor_deadlocks_independent_plans_and_the_coordinated_expert_passes() -> None:
    # Two rows of discs leave a band 0.2 m wide for the robots' centres: one lane, less than the
    # separation, so two robots meeting head-on cannot pass inside it.
    radius, band = 0.5, 0.1
    offset = radius + 0.3 + band
    obstacles = [[x, 10.0 + side * offset, radius] for x in np.arange(7.0, 13.01, 0.5) for side in (1, -1)]
    starts, goals = [[5.0, 10.0], [15.0, 10.0]], [[15.0, 10.0], [5.0, 10.0]]
    records = {}
    # By remaining priority too: without the winner's right of way the two took turns at giving
    # way, four times each, and never got through.
    for arm in ("independent", "path", "remaining"):
        t = task(
            duration=30.0,
            coordination=arm != "independent",
            deadlock_priority="remaining" if arm == "remaining" else "path",
        )
        rollout = t.rollout(state(starts, goals, obstacles=obstacles), t.expert_policy(), record_expert=False)
        records[arm] = t.metrics(rollout)[0]
        if arm != "independent":  # someone gave way, and never both at once: each jam has one winner
            giving_way = rollout.states.retreat[0] > 0
            assert giving_way.any() and not giving_way.all(axis=1).any()
    assert records["independent"]["deadlock"] and records["independent"]["arrived"] == 0.0, records
    assert records["path"]["success"] == 1.0 and records["remaining"]["success"] == 1.0, records
    for record in records.values():  # neither collides: the jam is resolved, not run through
        assert not record["robot_collision"] and not record["obstacle_collision"]


def test_a_narrow_passage_the_sampling_planner_misses_is_found_on_the_raster() -> None:
    from swarm_runtime.tasks._motion_expert import PathPlanner

    # A wall of discs across the map with one gap; with 10 iterations Informed RRT* finds no path.
    wall = [[10.0, y, 0.5] for y in np.arange(0.0, 20.01, 0.5) if abs(y - 10.0) > 0.9]
    planner = PathPlanner(np.array(wall), 20.0, 0.3)
    start, goal = np.array([5.0, 3.0]), np.array([15.0, 17.0])
    assert planner._solve(start, goal, seed=1, budget=10) is None
    path = planner.plan(start, goal, seed=1, iterations=10)
    assert len(path) > 2 and np.allclose(path[0], start) and np.allclose(path[-1], goal)
    assert all(planner._visible(a, b) for a, b in itertools.pairwise(path))
    crossing = path[np.argmin(np.abs(path[:, 0] - 10.0))]
    assert abs(crossing[1] - 10.0) < 0.5  # through the gap
    closed = PathPlanner(np.array([*wall, [10.0, 10.0, 0.5]]), 20.0, 0.3)  # the gap shut: no path
    np.testing.assert_array_equal(closed.plan(start, goal, seed=1, iterations=10), np.stack([start, goal]))


def test_a_sampled_detour_gives_way_to_the_shorter_raster_path_and_a_short_sampled_path_stays(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from swarm_runtime.tasks._motion_expert import PathPlanner, polyline_length

    # One disc between start and goal: the way round it is about 10.5 m; a sampled path that
    # went round by the map's corner is some 30 m (what Informed RRT* returned within its
    # budget for some robots at N = 50: 43.8 m where 6.1 m suffice).
    planner = PathPlanner(np.array([[10.0, 10.0, 1.0]]), 20.0, 0.3)
    start, goal = np.array([5.0, 10.0]), np.array([15.0, 10.0])
    detour = np.array([start, [5.0, 1.0], [15.0, 1.0], goal])
    assert planner._visible(detour[0], detour[1]) and planner._visible(detour[1], detour[2])
    monkeypatch.setattr(PathPlanner, "_solve", lambda self, a, b, seed, budget: detour)
    path = planner.plan(start, goal, seed=1, iterations=10)
    assert polyline_length(path) < 11.0 and all(planner._visible(a, b) for a, b in itertools.pairwise(path))
    assert np.allclose(path[0], start) and np.allclose(path[-1], goal)
    off = planner.plan(start, goal, seed=1, iterations=10, raster_shortest=False)
    np.testing.assert_array_equal(off, detour)  # the earlier expert: the sampled path, detour or not
    # A sampled path shorter than the raster's (here the raster's made the detour) is kept as sampled.
    short = np.array([start, [7.0, 11.6], [13.0, 11.6], goal])
    assert all(planner._visible(a, b) for a, b in itertools.pairwise(short))
    monkeypatch.setattr(PathPlanner, "_solve", lambda self, a, b, seed, budget: short)
    monkeypatch.setattr(PathPlanner, "_grid_path", lambda self, a, b: detour)
    np.testing.assert_array_equal(planner.plan(start, goal, seed=1, iterations=10), short)


def test_the_expert_acts_from_a_state_that_violates_its_constraints() -> None:
    t = task()
    s = state([[10.2, 10.0], [10.25, 10.0]], [[15.0, 10.0], [5.0, 10.0]], obstacles=[[10.0, 10.0, 0.5]])
    action = t.expert_actions(s)[0]
    assert np.all(np.isfinite(action)) and np.all(np.linalg.norm(action, axis=-1) <= 1.0 + 1e-9)
    assert action[0, 0] > 0.1  # out of the obstacle, away from its centre


# ---------------------------------------------------------------------- metrics
def rollout_of(t: MotionTask, s: MotionState, trajectory: np.ndarray) -> Rollout[MotionState]:
    """A rollout whose robots visit ``trajectory`` (T+1, N, 2) on the map of ``s``."""
    steps = trajectory.shape[0]
    states = dataclasses.replace(s, positions=trajectory[None], progress=np.zeros((1, steps, s.num_agents)))
    zeros = np.zeros((1, steps - 1, s.num_agents, 2))
    return Rollout(states, zeros, zeros, None, np.zeros((1, steps - 1, s.num_agents, s.num_agents)))


def test_metrics_name_each_failure_and_time_the_arrivals() -> None:
    t = task()
    s = state([[2.0, 2.0], [8.0, 2.0]], [[4.0, 2.0], [8.0, 4.0]], obstacles=[[6.0, 6.0, 0.5]])
    x = np.linspace(0.0, 1.0, 31)[:, None]
    good = np.stack([[2.0, 2.0] + x * [2.0, 0.0], [8.0, 2.0] + np.minimum(2 * x, 1.0) * [0.0, 2.0]], axis=1)
    record = t.metrics(rollout_of(t, s, good))[0]
    # Robot 1 arrives at step 14 (1.8 m of 2 m), robot 0 at step 28: 1.4 s + 2.8 s.
    assert record["success"] == 1.0 and not record["failure"]
    assert record["flow_time"] == pytest.approx(4.2) and record["makespan"] == pytest.approx(2.8)
    late = good.copy()
    late[:, 0] = [2.0, 2.0]
    record = t.metrics(rollout_of(t, s, late))[0]
    assert (
        record["deadlock"]
        and not record["late"]
        and record["failure"]
        and np.isnan(record["flow_time"])
        and record["arrived"] == 0.5
    )
    # Short of the goal but still on its way: late, not deadlocked. Over the 30-step (3 s) window
    # the line is a tenth of full speed's distance, 0.3 m.
    for moved, is_late in ((0.31, True), (0.29, False)):
        slow = good.copy()
        slow[:, 0] = [2.0, 2.0] + x * [moved, 0.0]
        record = t.metrics(rollout_of(t, s, slow))[0]
        assert (record["late"], record["deadlock"], record["failure"]) == (is_late, not is_late, True)
    crash = good.copy()
    crash[10, 1] = crash[10, 0] + [0.15, 0.0]
    record = t.metrics(rollout_of(t, s, crash))[0]
    assert record["robot_collision"] and not record["obstacle_collision"] and record["failure"]
    touch = good.copy()
    touch[10, 1] = [6.0, 6.55]
    record = t.metrics(rollout_of(t, s, touch))[0]
    assert record["obstacle_collision"] and not record["robot_collision"]
    near = good.copy()
    near[10, 1] = [6.0, 6.65]  # 0.15 m from the surface: no collision
    assert not t.metrics(rollout_of(t, s, near))[0]["failure"]


def test_travel_time_increase_needs_both_runs_to_succeed() -> None:
    t = task()
    ok = {"failure": False, "flow_time": 12.0}
    expert = {"failure": False, "flow_time": 10.0}
    assert t.relative_to_expert(ok, expert)["travel_time_increase"] == pytest.approx(0.2)
    assert np.isnan(t.relative_to_expert({"failure": True, "flow_time": 9.0}, expert)["travel_time_increase"])
    assert np.isnan(t.relative_to_expert(ok, {"failure": True, "flow_time": 9.0})["travel_time_increase"])


# ---------------------------------------------------------------------- the paper's evaluation
def test_suites_and_claims_match_the_papers_sets() -> None:
    t = task()
    conditions = t.evaluation_suites()["paper"]
    keys = [c.key for c in conditions]
    assert len(set(keys)) == len(keys)
    by_sweep: dict[str, list[object]] = {}
    for c in conditions:
        by_sweep.setdefault(c.sweep, []).append(c)
        assert c.form.value == "delayed"
        t.with_overrides(dict(c.overrides))  # every override is a valid config
    assert [c.agents for c in by_sweep["team size"]] == [10, 30, 50]  # type: ignore[attr-defined]
    assert [c.setting("obstacle_density") for c in by_sweep["obstacle density"]] == [0.1, 0.2, 0.3]  # type: ignore[attr-defined]
    (guided,) = by_sweep["RRT guidance"]
    assert dict(guided.overrides)["rrt_guidance"] is True and guided.agents == 50  # type: ignore[attr-defined]
    for claim in t.paper_claims():
        assert claim.conditions and set(claim.conditions) <= set(keys), claim.text
        if claim.kind in ("increasing", "decreasing"):
            for key in claim.conditions:
                next(c for c in conditions if c.key == key).setting(claim.axis)


def test_the_architecture_is_the_papers() -> None:
    arch = task().default_architecture()
    assert arch.ggnn_features == [30, 30] and arch.taps == 2 and arch.input_features == 10
    assert arch.encoder_hidden == [128] and arch.readout_hidden == [128, 128] and arch.max_output == 1.0
