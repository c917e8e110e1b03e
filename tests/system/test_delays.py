"""Delay as a study axis in real processes: lockstep is deterministic and equals the centralized
delayed model with the same per-link delays and drops; realtime uses aggregates that missed their step."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarm_runtime import exit_codes
from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.evaluation.delayed import delayed_links_rollout
from swarm_runtime.model.weights import load_weights
from swarm_runtime.nodes.sim import initial_state, make_task
from swarm_runtime.protocol.sim import candidate_receivers
from swarm_runtime.supervise.launcher import run_local
from tests.system.conftest import run_config

IMPAIRED = ImpairmentConfig(latency_ms=30, jitter_ms=15, drop=0.2, drop_per_metre=0.05, seed=5)


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "trajectory.npz") as data:
        return {k: data[k] for k in data.files}


def test_lockstep_with_latency_jitter_and_drop_is_reproducible_under_both_routings_and_centralized(
    tmp_path: Path, model_file: Path
) -> None:
    # R = 1.5 m: the graph changes during the run, so neighbours come and go between sends.
    # Addressed, each aggregate goes only to the candidates the sim named a step before.
    task_config = {"communication_range": 1.5}
    config = run_config(
        model_file,
        agents=10,
        steps=60,
        run_id="delay-equiv",
        task_config=task_config,
        impairment=IMPAIRED,
        max_age_steps=4,
        aggregate_routing="addressed",
    )
    first = run_local(config, tmp_path / "first", progress=False)
    assert first.exit_code == exit_codes.OK
    task = make_task(config)
    reference, links = delayed_links_rollout(
        task, load_weights(model_file), initial_state(config, task), IMPAIRED, [IMPAIRED.seed], 4, steps=60
    )
    run = _arrays(tmp_path / "first")
    np.testing.assert_allclose(run["actions"], reference.actions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(run["state.positions"], reference.states.positions, rtol=0, atol=1e-9)
    # the same aggregate, of the same age, was combined on every link at every step
    np.testing.assert_array_equal(run["aggregate_age"], links.age_array())
    ages = run["aggregate_age"][run["adjacency"] > 0]
    # 30 ± 15 ms is 1 to 4 steps late: no aggregate is on time, and some links get none
    assert set(np.unique(ages).tolist()) == {-1, 1, 2, 3, 4}

    broadcast = config.replace(run_id="delay-equiv-2", aggregate_routing="broadcast")
    again = run_local(broadcast, tmp_path / "again", progress=False)
    assert again.exit_code == exit_codes.OK
    rerun = _arrays(tmp_path / "again")
    for name in ("actions", "state.positions", "aggregate_age"):
        assert np.array_equal(rerun[name], run[name]), name  # bit for bit
    # ... though addressed, fewer aggregates travelled: none to an agent out of reach
    assert first.messages is not None and again.messages is not None
    received = [r.messages.agents_total["aggregates_received"] for r in (first, again)]
    # Step 0's aggregates go to the neighbours at 0, each later one to the candidates a step before.
    visited = reference.states.select(0)  # the time axis as the batch
    reach = task.step_reach(visited)
    assert reach is not None
    addressed = int(reference.adjacency[0, 0].sum()) + sum(
        len(to)
        for t in range(59)
        for to in candidate_receivers(
            np.linalg.norm(visited.positions[t][:, None] - visited.positions[t][None], axis=-1),
            reach[t],
            task.communication_range,
        )
    )
    assert received[0] <= addressed < 0.8 * 9 * 10 * 60 <= received[1] + 10 * 9

    undelayed = run_local(
        config.replace(run_id="delay-none", impairment=ImpairmentConfig()), tmp_path / "none", progress=False
    )
    assert undelayed.exit_code == exit_codes.OK
    plain = _arrays(tmp_path / "none")
    assert np.all(plain["aggregate_age"][plain["adjacency"] > 0] == 0)
    assert np.abs(plain["actions"] - run["actions"]).max() > 1e-3  # the delay changes control

    messages = first.messages
    assert messages is not None
    dropped = messages.agents_total["aggregates_dropped_emulated"]
    assert links.dropped is not None and dropped == int(links.dropped.sum()) > 0
    histogram = messages.aggregate_ages
    assert sum(histogram.values()) == int((run["adjacency"] > 0).sum())
    assert histogram["none"] == int((ages == -1).sum())


SENSING = ImpairmentConfig(latency_ms=12, jitter_ms=10, drop=0.15, seed=5)
ACTUATION = ImpairmentConfig(latency_ms=9, jitter_ms=9, drop=0.15, seed=5)


def test_lockstep_with_all_three_links_delayed_equals_the_centralized_model(
    tmp_path: Path, model_file: Path
) -> None:
    """Sensing, communication and actuation delayed, jittered and lossy, on a changing graph:
    the agent processes compute what the centralized model does, every age included."""
    config = run_config(
        model_file,
        agents=8,
        steps=50,
        run_id="three-links",
        task_config={"communication_range": 1.5},
        impairment=IMPAIRED,
        sensing=SENSING,
        actuation=ACTUATION,
        max_age_steps=4,
        action_hold_s=0.02,  # 2 steps: some commands expire before the next one arrives
    )
    result = run_local(config, tmp_path, progress=False)
    assert result.exit_code == exit_codes.OK and result.messages is not None
    task = make_task(config)
    reference, links = delayed_links_rollout(
        task,
        load_weights(model_file),
        initial_state(config, task),
        IMPAIRED,
        [IMPAIRED.seed],
        4,
        steps=50,
        sensing=SENSING,
        actuation=ACTUATION,
        hold_steps=config.action_hold_steps(task.time_step),
    )
    run = _arrays(tmp_path)
    np.testing.assert_allclose(run["actions"], reference.actions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(run["state.positions"], reference.states.positions, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(run["aggregate_age"], links.age_array())
    np.testing.assert_array_equal(run["observation_age"][0], np.stack(links.observation_ages, axis=1)[0])
    np.testing.assert_array_equal(run["action_age"][0], np.stack(links.action_ages, axis=1)[0])
    # every rule was exercised: stale readings, late and held commands, expired ones (zero control)
    observation_ages, action_ages = run["observation_age"][0], run["action_age"][0]
    assert observation_ages.max() >= 2 and (observation_ages == 0).any()
    assert {-1, 1, 2} <= set(np.unique(action_ages).tolist())
    assert (run["actions"][0][action_ages == -1] == 0).all()
    histogram = result.messages.action_ages
    assert histogram["none"] == int((action_ages == -1).sum()) and sum(histogram.values()) == 8 * 50
    # what the robots' own links lost is counted: every reading after step 0, every command
    from swarm_runtime.comm.impairment import LinkImpairment
    from swarm_runtime.comm.links import ROBOT_LINK_PEER

    sensing, actuation = LinkImpairment(SENSING), LinkImpairment(ACTUATION)
    lost_readings = sum(sensing.decide(ROBOT_LINK_PEER, i, s).dropped for i in range(8) for s in range(1, 50))
    lost_commands = sum(actuation.decide(i, ROBOT_LINK_PEER, s).dropped for i in range(8) for s in range(50))
    assert result.messages.sim["observations_dropped_emulated"] == lost_readings > 0
    assert result.messages.sim["commands_dropped_emulated"] == lost_commands > 0


def test_realtime_with_latency_above_the_period_still_uses_aggregates(
    tmp_path: Path, model_file: Path
) -> None:
    from swarm_runtime.run_config import RunMode

    # A 50 ms period (slowdown 5) that 4 agents on two cores keep; 16 ms of emulated latency, in
    # the robots' time (80 ms of wall time at slowdown 5), means no aggregate can serve its own
    # 10 ms step.
    config = run_config(
        model_file,
        agents=4,
        steps=60,
        run_id="realtime-late",
        mode=RunMode.REALTIME,
        realtime_slowdown=5.0,
        impairment=ImpairmentConfig(latency_ms=16, seed=2),
    )
    result = run_local(config, tmp_path, progress=False)
    assert result.exit_code == exit_codes.OK and result.messages is not None
    messages = result.messages
    histogram = messages.aggregate_ages
    assert histogram.get("0", 0) == 0
    assert histogram.get("1", 0) + histogram.get("2", 0) > 0.5 * sum(histogram.values())
    assert messages.fraction_aggregates_used > 0.7


def test_max_age_zero_means_a_late_aggregate_is_a_link_down(tmp_path: Path, model_file: Path) -> None:
    config = run_config(
        model_file,
        agents=4,
        steps=30,
        run_id="max-age-0",
        impairment=ImpairmentConfig(latency_ms=30, seed=1),
        max_age_steps=0,
    )
    result = run_local(config, tmp_path, progress=False)
    assert result.exit_code == exit_codes.OK and result.messages is not None
    assert result.messages.fraction_aggregates_used == 0.0
    links = int((_arrays(tmp_path)["adjacency"] > 0).sum())
    assert result.messages.aggregate_ages == {"none": links} and links > 0


def test_the_symmetric_support_combines_the_degree_each_stale_aggregate_carries(
    tmp_path: Path, model_file: Path
) -> None:
    from tests.system.test_runtime import symmetric_support_model

    model = symmetric_support_model(model_file, tmp_path)
    config = run_config(
        model,
        agents=6,
        steps=40,
        run_id="delay-symmetric",
        task_config={"communication_range": 1.5},
        impairment=IMPAIRED,
        max_age_steps=4,
    )
    result = run_local(config, tmp_path / "run", progress=False)
    assert result.exit_code == exit_codes.OK
    task = make_task(config)
    reference, links = delayed_links_rollout(
        task, load_weights(model), initial_state(config, task), IMPAIRED, [IMPAIRED.seed], 4, steps=40
    )
    run = _arrays(tmp_path / "run")
    np.testing.assert_array_equal(run["aggregate_age"], links.age_array())
    np.testing.assert_allclose(run["actions"], reference.actions, rtol=0, atol=1e-9)
