"""The sim's waits, on an injected clock: for a team that is still starting, and what it says when
agents never show up under an access-controlled config. (An agent whose token stays but that no
longer acts: tests/unit/test_sim_episode.py.) And the message figures, read as often as asked."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.model.weights import random_weights
from swarm_runtime.nodes.inbox import Delivery
from swarm_runtime.nodes.sim import Outlets, SimCore, initial_state, make_task
from swarm_runtime.protocol.events import EventKind
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.tasks.flocking import paper_architecture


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


def scripted_core(
    config: RunConfig,
    script: list[tuple[float, object]] | None = None,
    zenoh: ZenohOptions | None = None,
    **options: object,
) -> tuple[SimCore, list[float], list[bytes]]:
    """A sim core for ``config``'s first episode on a fake clock, its inbox scripted, its RESETs
    and STOPs recorded (returned: the core, the clock, what it published)."""
    clock = [0.0]
    core = SimCore(
        RunKeys(config.run_id), config.agents, zenoh or ZenohOptions(), clock=lambda: clock[0], **options
    )  # type: ignore[arg-type]
    core.begin(config, initial_state(config, make_task(config)))
    core.inbox = ScriptedInbox(clock, script or [])  # type: ignore[assignment]
    published: list[bytes] = []
    core.outlets = Outlets(observations={}, reset=published.append, stop=published.append)
    return core, clock, published


def flocking_config(tmp_path: Path, **fields: object) -> RunConfig:
    model = tmp_path / "m.safetensors"
    if not model.exists():
        random_weights(paper_architecture(), seed=0).save(model)
    return RunConfig(
        **{
            "run_id": "r",
            "task": "flocking",
            "agents": 3,
            "model": str(model),
            "mode": RunMode.LOCKSTEP,
            **fields,
        }  # type: ignore[arg-type]
    )


def test_each_agent_that_becomes_ready_restarts_the_ready_timeout_and_a_flapping_one_does_not(
    tmp_path: Path,
) -> None:
    config = flocking_config(tmp_path, ready_timeout_s=10.0)
    keys = RunKeys(config.run_id)

    def alive(agent: int, live: bool = True) -> Delivery:
        return Delivery(EventKind.AGENT_ALIVE, keys.alive_agent(agent), b"", 0.0, live=live)

    core, clock, _ = scripted_core(
        config,
        [
            (8.0, alive(0)),
            (17.0, alive(1)),  # past the first 10 s, within 10 s of agent 0: still waited for
            (20.0, alive(1, live=False)),  # its token flaps: gone (no session to find it in) …
            (21.0, alive(1)),  # … and back: no one new, so the deadline stays at 27
            (27.5, alive(2)),  # too late
        ],
    )
    assert core.wait_ready() == [2]
    assert clock[0] == pytest.approx(27.0)


@pytest.mark.parametrize(("due", "missing"), [(10.0, []), (10.001, [1])])
def test_an_agent_ready_at_the_deadline_counts_and_one_just_after_does_not(
    tmp_path: Path, due: float, missing: list[int]
) -> None:
    config = flocking_config(tmp_path, agents=2, ready_timeout_s=10.0)
    keys = RunKeys("r")
    alive = [Delivery(EventKind.AGENT_ALIVE, keys.alive_agent(i), b"", 0.0, live=True) for i in (0, 1)]
    core, clock, _ = scripted_core(config, [(0.0, alive[0]), (due, alive[1])])
    assert core.wait_ready() == missing
    assert clock[0] == pytest.approx(10.0)


def test_agents_not_ready_under_an_access_controlled_config_name_the_likely_cause(tmp_path: Path) -> None:
    config = flocking_config(tmp_path, run_id="acl", agents=2)
    plain, _, _ = scripted_core(config)
    assert plain.not_ready_hint() == ""
    secured, _, _ = scripted_core(config, zenoh=ZenohOptions(config_file=tmp_path / "sim.json5"))
    hint = secured.not_ready_hint()
    assert "run_id 'acl'" in hint and "swarm deploy check" in hint and "denials" in hint


def test_the_sims_message_figures_count_what_the_inbox_dropped_once_however_often_read(
    tmp_path: Path,
) -> None:
    config = flocking_config(tmp_path)
    core = SimCore(RunKeys(config.run_id), config.agents, ZenohOptions())
    core.begin(config, initial_state(config, make_task(config)))
    core.inbox.dropped["oversized"] = 2
    first, second = core.sim_counters(), core.sim_counters()
    assert first == second and first["inbox_dropped_oversized"] == 2
    assert "inbox_dropped_oversized" not in core.counters.counts  # the episode's own stay its own
