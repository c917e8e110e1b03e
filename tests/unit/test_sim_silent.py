"""The sim's waits: for an agent whose token stays but which no longer acts (lockstep), and for a
team that is still starting."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.model.weights import random_weights
from swarm_runtime.nodes.sim import SILENT_AFTER_STEPS, SimServer
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.run_config import RunConfig, RunMode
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


class ScriptedInbox:
    """An inbox that hands out scripted deliveries on a fake clock (a delivery due later than the
    wait allows is not handed out; the clock moves to the end of the wait instead)."""

    def __init__(self, clock: list[float], script: list[tuple[float, object]]) -> None:
        self.clock = clock
        self.script = script

    def get(self, timeout: float) -> object | None:
        if self.script and self.script[0][0] <= self.clock[0] + timeout:
            due, delivery = self.script.pop(0)
            self.clock[0] = max(self.clock[0], due)
            return delivery
        self.clock[0] += timeout
        return None


def test_each_agent_that_becomes_ready_restarts_the_ready_timeout_and_a_flapping_one_does_not(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from swarm_runtime.nodes.inbox import Delivery

    model = tmp_path / "m.safetensors"
    random_weights(paper_architecture(), seed=0).save(model)
    config = RunConfig(
        run_id="r", task="flocking", agents=3, model=str(model), mode=RunMode.LOCKSTEP, ready_timeout_s=10.0
    )
    sim = SimServer(config, ZenohOptions(), tmp_path / "out")

    def alive(agent: int, live: bool = True) -> Delivery:
        return Delivery(EventKind.AGENT_ALIVE, sim.keys.alive_agent(agent), b"", 0.0, live=live)

    clock = [0.0]
    monkeypatch.setattr("swarm_runtime.nodes.sim.time.monotonic", lambda: clock[0])
    sim.inbox = ScriptedInbox(  # type: ignore[assignment]
        clock,
        [
            (8.0, alive(0)),
            (17.0, alive(1)),  # past the first 10 s, within 10 s of agent 0: still waited for
            (20.0, alive(1, live=False)),  # its token flaps: gone (the check finds none) …
            (21.0, alive(1)),  # … and back: no one new, so the deadline stays at 27
            (27.5, alive(2)),  # too late
        ],
    )
    monkeypatch.setattr("swarm_runtime.nodes.sim.token_alive", lambda *args, **kwargs: False)
    sim._session = object()  # type: ignore[assignment]  # so a vanished token is checked (and not found)
    assert sim._wait_ready() == [2]
    assert clock[0] == pytest.approx(27.0)


def test_agents_not_ready_under_an_access_controlled_config_name_the_likely_cause(tmp_path: Path) -> None:
    model = tmp_path / "m.safetensors"
    random_weights(paper_architecture(), seed=0).save(model)
    config = RunConfig(run_id="acl", task="flocking", agents=2, model=str(model), mode=RunMode.LOCKSTEP)
    plain = SimServer(config, ZenohOptions(), tmp_path / "plain")
    assert plain._not_ready_hint() == ""
    secured = SimServer(config, ZenohOptions(config_file=tmp_path / "sim.json5"), tmp_path / "secured")
    hint = secured._not_ready_hint()
    assert "run_id 'acl'" in hint and "swarm deploy check" in hint and "denials" in hint
