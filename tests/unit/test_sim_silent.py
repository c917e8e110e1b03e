"""The sim stops waiting for an agent whose token stays but which no longer acts (lockstep)."""

from __future__ import annotations

from pathlib import Path

from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.model.weights import random_weights
from swarm_runtime.runtime.config import RunConfig, RunMode
from swarm_runtime.runtime.sim_node import SILENT_AFTER_STEPS, SimServer
from swarm_runtime.tasks.flocking import paper_architecture


def test_silent_after_consecutive_missed_steps_and_awaited_again_once_it_acts(tmp_path: Path) -> None:
    model = tmp_path / "m.safetensors"
    random_weights(paper_architecture(), seed=0).save(model)
    config = RunConfig(
        run_id="s", task="flocking", agents=3, model=str(model), mode=RunMode.LOCKSTEP, steps=20
    )
    sim = SimServer(config, ZenohOptions(), tmp_path / "out")
    for t in range(SILENT_AFTER_STEPS - 1):
        sim._note_silent(t, acted={0: None, 1: None}, missing={2})
    assert sim.silent == {}  # the boundary: one step short
    sim._note_silent(5, acted={0: None}, missing={1, 2})  # 1 missed once: not silent
    assert sim.silent == {2: 5} and sim.counters.counts["agents_silent"] == 1
    sim._note_silent(6, acted={2: None, 1: None}, missing=set())
    assert sim.silent == {} and sim.went_silent == {2: 5} and sim.missed_in_a_row == {}
