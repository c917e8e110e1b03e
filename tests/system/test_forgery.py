"""Well-formed forged messages on an unsecured run: refused and counted, never a stall or a steer."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from swarm_runtime import exit_codes
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import (
    ActionMsg,
    AggregateMsg,
    ObservationMsg,
    ReportMsg,
    StopMsg,
    array_to_bytes,
    encode,
    encode_fields,
)
from swarm_runtime.comm.session import ZenohOptions, open_session
from swarm_runtime.model.numpy_ggnn import DelayedAgent
from swarm_runtime.model.weights import load_weights
from tests.system.conftest import run_config

FORGED = (4.321, -4.321)


def test_forged_stop_actions_observations_aggregates_and_reports_are_refused(
    swarm_factory, model_file: Path
) -> None:  # type: ignore[no-untyped-def]
    steps = 400
    config = run_config(model_file, agents=3, steps=steps, run_id="forged", step_timeout_s=2.0)
    swarm = swarm_factory(config)
    keys = RunKeys(config.run_id)
    packed = DelayedAgent(load_weights(model_file)).packed_size
    huge = np.full(packed, 1e6)
    slices = DelayedAgent(load_weights(model_file)).signal_slices
    with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session, swarm.watching() as watcher:
        swarm.start_all()
        watcher.wait_for(20, timeout=120)
        started = time.monotonic()

        def put(key: str, payload: bytes) -> None:
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

        # First, while the run surely goes on: aggregates of 1e6 published for agent 2 in a band
        # around the watcher's step, wide ahead. The watcher (this process) lags the agents under
        # load, and a forged aggregate counts only while the genuine one of its step is held;
        # those too far ahead are refused as unexpected, harmlessly. (Sent after the other
        # forgeries, they once found the 400 steps over: nothing was injected.)
        taps = [array_to_bytes(huge[sl]) for sl in slices]
        injecting_until, first_step = time.monotonic() + 3.0, watcher.latest
        while time.monotonic() < injecting_until and watcher.latest < first_step + 100:
            for step in range(max(0, watcher.latest - 3), watcher.latest + 15):
                agg = {"step": step, "sender": 2, "degree": 2, "taps": taps, "sent_at": 0.0}
                put(keys.aggregate(2), encode_fields(AggregateMsg, **agg))
            time.sleep(0.05)  # pacing the injection, not waiting on an event
        put(keys.stop, encode(StopMsg(reason="forged")))  # no nonce
        put(keys.stop, encode(StopMsg(reason="forged", nonce="0" * 32)))  # a guessed one
        for step in range(watcher.latest, watcher.latest + 30):
            # an action for robot 0 that would steer it hard, without agent 0's token
            fields = {"step": step, "agent": 0, "action": list(FORGED), "heard": 0, "expected": 0, "ages": []}
            put(keys.action(0), encode_fields(ActionMsg, **fields))
        # an observation for step 10⁹ (made every later real one stale before)
        obs = {"step": 10**9, "features": [0.0] * 10, "neighbours": [], "distances": [], "sent_at": 0.0}
        put(keys.observation(1), encode_fields(ObservationMsg, **obs))
        # reports for an agent that is not in the team, and one claiming another agent's key
        put(keys.report(7), encode(ReportMsg(agent=7, counters={"x": 1}, latency_ms=[])))
        put(keys.report(1), encode(ReportMsg(agent=0, counters={"x": 1}, latency_ms=[])))
        assert swarm.sim is not None
        code = swarm.sim.process.wait(timeout=300)
        elapsed = time.monotonic() - started
    assert code == exit_codes.OK
    for i in range(3):
        assert swarm.agents[i].process.wait(timeout=30) == exit_codes.OK  # type: ignore[attr-defined]
    metrics = json.loads((swarm.folder / "metrics.json").read_text())
    messages = json.loads((swarm.folder / "messages.json").read_text())
    assert metrics["status"] == "finished" and metrics["last_step"] == steps - 1
    assert metrics["agents_lost"] == {} and metrics["agents_silent"] == {}
    # A stall would wait step_timeout_s (2 s) at every one of the 400 steps; a loaded machine
    # runs them in well under this.
    assert elapsed < 120, "a forged message stalled the run"
    # every forgery was refused and counted where it arrived
    agents = messages["per_agent"]
    assert all(agents[str(i)]["stops_refused"] == 2 for i in range(3))
    assert messages["sim"]["invalid_wrong_token"] == 30
    assert agents["1"]["observations_other_episode"] == 1  # without the episode's nonce
    assert messages["agents_reported"] == 3
    assert messages["sim"].get("invalid_sender_mismatch", 0) == 1  # agent 0's report on agent 1's key
    assert messages["sim"].get("reports_unexpected", 0) == 1  # agent 7 of 3
    out_of_range = sum(
        a.get("invalid_out_of_range", 0) + a.get("aggregates_conflicting", 0) for a in agents.values()
    )
    assert out_of_range >= 1, {i: {k: v for k, v in a.items() if "aggregate" in k} for i, a in agents.items()}
    # robot 0 was driven by its own agent only: the forged control was never applied
    with np.load(swarm.folder / "trajectory.npz") as data:
        applied = data["actions"][0, :, 0]
    assert not np.any(np.all(np.isclose(applied, FORGED), axis=-1))


@pytest.mark.slow  # CI time; the sim's silent-agent rule is covered by test_sim_episode (unit)
def test_a_forged_token_cannot_hide_a_dead_agent(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    steps = 300
    # neighbours give up on a missing aggregate before the sim gives up on their action (as the
    # defaults, 5 s and 10 s)
    config = run_config(
        model_file, agents=3, steps=steps, run_id="hidden", step_timeout_s=1.0, neighbour_timeout_s=0.5
    )
    swarm = swarm_factory(config)
    keys = RunKeys(config.run_id)
    with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session, swarm.watching() as watcher:
        swarm.start_all()
        watcher.wait_for(20, timeout=120)
        forged = session.liveliness().declare_token(keys.alive_agent(2))  # keeps agent 2 "alive"
        try:
            swarm.kill_agent(2)
            killed_at = watcher.latest
            assert swarm.sim is not None
            code = swarm.sim.process.wait(timeout=120)
        finally:
            forged.undeclare()
    assert code == exit_codes.OK
    metrics = json.loads((swarm.folder / "metrics.json").read_text())
    assert metrics["last_step"] == steps - 1
    # not awaited after 3 missed steps (each waiting step_timeout_s), instead of 2 s every step
    silent_at = metrics["agents_silent"].get("2")
    assert silent_at is not None, metrics["agents_silent"]
    assert killed_at <= silent_at <= killed_at + 6
    (silent_agent,) = metrics["agents_silent"]
    assert silent_agent == "2"  # the others kept acting on time
    with np.load(swarm.folder / "trajectory.npz") as data:
        missing = data["action_missing"][0, :, 2]
    assert missing[-1] and missing.sum() >= steps - silent_at - 1
    messages = json.loads((swarm.folder / "messages.json").read_text())
    neighbours_gave_up = [messages["per_agent"][i].get("peers_silent", 0) for i in ("0", "1")]
    assert sum(neighbours_gave_up) >= 1  # whoever had agent 2 as a neighbour stopped waiting for it
