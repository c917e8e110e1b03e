"""The sim's RESET under addressed routing: it names every agent's first receivers, so a large
team declares its publishers while the sim waits for the acks, not inside the first step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm_runtime.comm.messages import ResetMsg, decode
from swarm_runtime.model.weights import random_weights
from swarm_runtime.nodes import sim as sim_node
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.tasks.flocking import paper_architecture
from tests.unit.test_sim_silent import scripted_core


def sent_reset(tmp_path: Path, routing: str, agents: int = 60) -> ResetMsg:
    model = tmp_path / "m.safetensors"
    random_weights(paper_architecture(), seed=0).save(model)
    config = RunConfig(
        run_id="r",
        task="flocking",
        agents=agents,
        model=str(model),
        mode=RunMode.LOCKSTEP,
        ready_timeout_s=1.0,
        aggregate_routing=routing,
    )
    core, _, published = scripted_core(config)  # no agent acknowledges
    assert core.reset_agents(0, "0" * 64) is not None  # refused: nobody acked
    (payload,) = published
    return decode(payload, ResetMsg)


def test_an_addressed_reset_names_the_candidates_of_the_first_observation(tmp_path: Path) -> None:
    reset = sent_reset(tmp_path, "addressed")
    model = tmp_path / "m.safetensors"
    config = RunConfig(
        run_id="r",
        task="flocking",
        agents=60,
        model=str(model),
        mode=RunMode.LOCKSTEP,
        aggregate_routing="addressed",
    )
    task = sim_node.make_task(config)
    state = sim_node.initial_state(config, task)
    # within R plus both agents' reach in one step, computed here apart from the sim's code
    positions = state.positions[0]
    distances = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    reach = task.step_reach(state)
    assert reach is not None
    bound = task.communication_range + reach[0][:, None] + reach[0][None, :]
    expected = [[j for j in range(60) if j != i and distances[i, j] <= bound[i, j]] for i in range(60)]
    assert reset.receivers is not None
    # the candidates' slack may add agents on the bound's edge, never drop one
    for i, row in enumerate(reset.receivers):
        assert set(expected[i]) <= set(row) and i not in row
    assert sum(map(len, reset.receivers)) < 60 * 59  # not everyone: the addressing means something


def test_a_broadcast_reset_names_no_receivers(tmp_path: Path) -> None:
    assert sent_reset(tmp_path, "broadcast").receivers is None


def test_receivers_beyond_the_reset_budget_are_left_to_first_use(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    full = sent_reset(tmp_path, "addressed").receivers
    assert full is not None
    entries = sum(map(len, full))
    monkeypatch.setattr(sim_node, "RECEIVERS_MAX_ENTRIES", entries)
    assert sent_reset(tmp_path, "addressed").receivers == full  # the boundary: in
    monkeypatch.setattr(sim_node, "RECEIVERS_MAX_ENTRIES", entries - 1)
    assert sent_reset(tmp_path, "addressed").receivers is None
