"""Real processes over real Zenoh on loopback: equivalence, drop, kills, malformed floods, Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zenoh

from swarm_runtime import exit_codes
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import MAX_MESSAGE_BYTES, ReportMsg, StopMsg, decode, encode
from swarm_runtime.comm.session import ZenohOptions, open_session
from swarm_runtime.model.support import SupportKind
from swarm_runtime.model.weights import ModelWeights, load_weights
from swarm_runtime.nodes.sim import initial_state, make_task
from swarm_runtime.supervise.launcher import run_local
from tests.system.conftest import ROOT, StepWatcher, run_config


def centralized_delayed_rollout(config, model: Path):  # type: ignore[no-untyped-def]
    """The same weights and initial state, run as one centralized unit-delayed torch model."""
    from swarm_runtime.model.torch_ggnn import GGNNPolicy
    from swarm_runtime.train.policy import torch_policy_fn

    task = make_task(config)
    weights = load_weights(model)
    policy = GGNNPolicy.from_weights(weights, dtype=torch.float64)
    fn = torch_policy_fn(policy, weights.config.support, "delayed", 1, config.agents)
    return task.rollout(initial_state(config, task), fn, steps=config.steps, record_expert=False)


def symmetric_support_model(model_file: Path, folder: Path) -> Path:
    """The same weights on the symmetric normalized Laplacian, whose messages need the sender's degree."""
    weights = load_weights(model_file)
    config = weights.config.model_copy(
        update={"support": SupportKind.NORMALIZED_LAPLACIAN, "certificate_max_degree": 24}
    )
    path = folder / "symmetric.safetensors"
    ModelWeights(config=config, tensors=weights.tensors).save(path)
    return path


# The default support lets agents send their aggregates for t+1 right after acting at t; the
# symmetric one makes them wait for the observation of t+1 (it carries the degree at t+1).
@pytest.mark.parametrize("support", ["random_walk_laplacian", "normalized_laplacian"])
def test_lockstep_run_equals_the_centralized_delayed_model(
    tmp_path: Path, model_file: Path, support: str
) -> None:
    model = (
        model_file if support == "random_walk_laplacian" else symmetric_support_model(model_file, tmp_path)
    )
    assert load_weights(model).config.support.value == support
    # R = 1.5 m makes the graph, and so the degrees, change within the run. The symmetric support
    # runs addressed: its aggregates go, with each observation, to the neighbours it names.
    config = run_config(
        model,
        agents=10,
        steps=60,
        run_id=f"equiv-{support}",
        task_config={"communication_range": 1.5},
        aggregate_routing="broadcast" if support == "random_walk_laplacian" else "addressed",
        plot=support == "random_walk_laplacian",  # and the plot is left out, as sweeps do
    )
    result = run_local(config, tmp_path, progress=False)
    assert result.exit_code == exit_codes.OK
    reference = centralized_delayed_rollout(config, model)
    data = np.load(tmp_path / "trajectory.npz")
    assert np.abs(reference.actions).max() > 0.1  # a real controller output, not zeros
    np.testing.assert_allclose(data["actions"], reference.actions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(data["state.positions"], reference.states.positions, rtol=0, atol=1e-9)
    assert result.messages is not None and result.messages.aggregate_delivery_ratio == 1.0
    for name in ("config.yaml", "metrics.json", "messages.json", "trajectory.npz"):
        assert (tmp_path / name).is_file()
    assert (tmp_path / "trajectory.png").is_file() == config.plot
    # opt-in outputs stay off: no recording, no probe
    assert not (tmp_path / "run.mcap").exists() and not (tmp_path / "record").exists()
    assert not (tmp_path / "probe.png").exists() and "probe_gap" not in data


def test_thirty_percent_drop_run_completes(tmp_path: Path, model_file: Path) -> None:
    from swarm_runtime.comm.impairment import ImpairmentConfig

    config = run_config(
        model_file,
        agents=6,
        steps=50,
        run_id="drop30",
        impairment=ImpairmentConfig(drop=0.3, latency_ms=2, jitter_ms=1, seed=1),
    )
    # Two agents starting at a time: the team of six still assembles and every agent reports.
    result = run_local(config, tmp_path, progress=False, agents_at_once=2)
    assert result.exit_code == exit_codes.OK
    assert result.metrics is not None and result.messages is not None
    messages = result.messages
    # 30 % of the step's own aggregates are lost; a lost one is replaced by the previous one
    # (max_age_steps 5), so almost every neighbour still contributes
    assert 0.6 < messages.fraction_aggregates_fresh < 0.8
    assert messages.fraction_aggregates_used > 0.95
    assert messages.aggregate_delivery_ratio == pytest.approx(messages.fraction_aggregates_used)
    ages = messages.aggregate_ages
    assert ages["1"] > ages.get("2", 0) > 0
    totals = messages.agents_total
    assert totals["aggregates_dropped_random"] == totals["aggregates_dropped_emulated"] > 0
    assert messages.agents_reported == 6


@pytest.mark.slow
def test_eighty_agents_lose_nobody(tmp_path: Path, model_file: Path) -> None:
    """Regression: with Zenoh's shared-memory transport on, 3.6 KB aggregates exhausted its
    pool from ~60 agents on, the router stalled and healthy agents were reported lost."""
    config = run_config(model_file, agents=80, steps=15, run_id="eighty", ready_timeout_s=120.0)
    result = run_local(config, tmp_path, progress=False, startup_timeout=60.0)
    assert result.exit_code == exit_codes.OK
    assert result.metrics is not None and result.messages is not None
    assert result.metrics.agents_lost == {}
    assert result.metrics.timing.actions_missed == 0
    assert result.messages.agents_reported == 80


def test_killed_agent_is_detected_and_holds_zero_control(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    from swarm_runtime.comm.impairment import ImpairmentConfig

    config = run_config(
        model_file, agents=5, steps=200, run_id="kill-agent", impairment=ImpairmentConfig(latency_ms=5)
    )
    swarm = swarm_factory(config)
    with swarm.watching() as watcher:
        swarm.start_all()
        watcher.wait_for(20, timeout=60)
        swarm.kill_agent(2)
        killed_at = watcher.latest
        assert swarm.sim.process.wait(timeout=120) == exit_codes.OK
    metrics = json.loads((swarm.folder / "metrics.json").read_text())
    detected = metrics["agents_lost"]["2"]
    assert detected - killed_at <= 3
    data = np.load(swarm.folder / "trajectory.npz")
    assert np.all(data["actions"][0, detected + 1 :, 2] == 0.0)  # holds zero control afterwards
    assert not data["alive"][0, detected + 1 :, 2].any()
    assert metrics["timing"]["steps"] == 200  # the run went on
    assert metrics["agents_rejoined"] == {}


@pytest.mark.slow  # the default suite's time: rejoining is covered by test_two_hosts' partition
def test_a_restarted_agent_rejoins_the_run(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    # The run is open-ended and ended by the test: with a fixed length, a run of 300 steps
    # (~2 s) could end before the restarted process was ready (1-3 s to start on a loaded
    # machine), which made this test fail about 1 run in 5.
    config = run_config(model_file, agents=4, steps=1_000_000, run_id="rejoin")
    swarm = swarm_factory(config)
    keys = RunKeys(config.run_id)
    with swarm.watching() as watcher:
        swarm.start_all()
        watcher.wait_for(20, timeout=60)
        swarm.kill_agent(1)
        killed_at = watcher.latest
        swarm.start_agent(1)  # same id, fresh GGNN state
        with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session:
            deadline = time.monotonic() + 60
            while not list(session.liveliness().get(keys.alive_agent(1), timeout=1.0)):
                assert time.monotonic() < deadline, "the restarted agent never became ready"
        watcher.wait_for(watcher.latest + 30, timeout=60)  # it has been acting for a while
        swarm.sim.process.send_signal(signal.SIGTERM)  # end the run: the sim writes what it simulated
        assert swarm.sim.process.wait(timeout=60) == exit_codes.TERMINATED
        assert swarm.agents[1].process.wait(timeout=20) == exit_codes.OK  # it got the STOP
    metrics = json.loads((swarm.folder / "metrics.json").read_text())
    assert metrics["status"] == "interrupted"
    lost, rejoined = metrics["agents_lost"]["1"], metrics["agents_rejoined"]["1"]
    assert killed_at <= lost + 3 and lost < rejoined < metrics["last_step"] - 20
    data = np.load(swarm.folder / "trajectory.npz")
    assert data["alive"][0, rejoined + 1 :, 1].all()
    assert np.abs(data["actions"][0, rejoined + 1 :, 1]).max() > 0  # it acts again


def test_agents_exit_when_the_sim_dies(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    from swarm_runtime.comm.impairment import ImpairmentConfig

    config = run_config(
        model_file, agents=4, steps=10_000, run_id="kill-sim", impairment=ImpairmentConfig(latency_ms=5)
    )
    swarm = swarm_factory(config)
    with swarm.watching() as watcher:
        swarm.start_all()
        watcher.wait_for(10, timeout=60)
        os.kill(swarm.sim.process.pid, signal.SIGKILL)
        killed = time.monotonic()
        codes = [swarm.agents[i].process.wait(timeout=10) for i in range(config.agents)]
        elapsed = time.monotonic() - killed
    # a dead sim looks like one out of reach: the agents wait out their grace, then leave
    assert config.sim_loss_grace_s <= elapsed < config.sim_loss_grace_s + 4.0
    assert codes == [exit_codes.PEER_LOST] * config.agents


def test_sim_names_the_agents_that_never_became_ready(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    config = run_config(model_file, agents=3, steps=10, run_id="not-ready", ready_timeout_s=4.0)
    swarm = swarm_factory(config)
    swarm.start_sim()
    swarm.start_agent(0)
    swarm.start_agent(1)
    assert swarm.sim.process.wait(timeout=60) == exit_codes.NOT_READY
    assert "[2]" in (swarm.folder / "sim.log").read_text()
    assert swarm.agents[0].process.wait(timeout=10) == exit_codes.OK  # STOP reached them


def malformed_payloads(count: int, seed: int) -> list[bytes]:
    """Garbage of every kind: random bytes, wrong versions and types, NaN, wrong shapes, oversized."""
    rng = np.random.default_rng(seed)
    nan_obs = {
        "type": "obs",
        "v": 1,
        "step": 1,
        "features": [float("nan")] * 10,
        "neighbours": [],
        "distances": [],
        "sent_at": 0.0,
    }
    bad_agg = {
        "type": "agg",
        "v": 1,
        "step": 1,
        "sender": 3,
        "degree": 1,
        "taps": [b"\x00" * 7],
        "sent_at": 0.0,
    }
    inf_act = {
        "type": "act",
        "v": 1,
        "step": 0,
        "agent": 0,
        "action": [float("inf"), 0.0],
        "heard": 0,
        "expected": 0,
    }
    kinds = [
        lambda: rng.bytes(int(rng.integers(0, 300))),
        lambda: msgpack.packb({"type": "stop", "v": 99, "reason": "x"}),
        lambda: msgpack.packb({"type": "nope", "v": 1}),
        lambda: msgpack.packb(nan_obs),
        lambda: msgpack.packb(bad_agg),
        lambda: msgpack.packb(inf_act),
        lambda: msgpack.packb([1, 2, 3]),
        lambda: b"",
    ]
    payloads = [kinds[i % len(kinds)]() for i in range(count - 2)]
    payloads += [b"\x01" * (1 << 20 + 1)] * 2  # oversized
    return payloads


# 2,000 per key in the default suite (its time), the full 10,000 with -m slow
@pytest.mark.parametrize("count", [2_000, pytest.param(10_000, marks=pytest.mark.slow)])
def test_thousands_of_malformed_messages_per_key_crash_nothing(
    swarm_factory, model_file: Path, count: int
) -> None:  # type: ignore[no-untyped-def]
    from swarm_runtime.comm.impairment import ImpairmentConfig

    # Long enough that every payload reaches the sim before its last step (checked below): with
    # delays in whole steps a lockstep run no longer waits out latency, and 150 steps ended first.
    steps = max(600, 3000 * count // 10_000)
    config = run_config(
        model_file, agents=2, steps=steps, run_id="fuzz", impairment=ImpairmentConfig(latency_ms=2)
    )
    swarm = swarm_factory(config)
    keys = RunKeys(config.run_id)
    payloads = malformed_payloads(count, seed=0)
    with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session:
        reports = []
        sub = session.declare_subscriber(keys.reports, lambda s: reports.append(s.payload.to_bytes()))
        watcher = StepWatcher(session, keys)
        swarm.start_agent(0)
        agent_keys = [keys.observation(0), keys.aggregate(5), keys.stop]
        # the agent is up once its liveliness token is visible
        deadline = time.monotonic() + 60
        while not list(session.liveliness().get(keys.alive_agent(0), timeout=1.0)):
            assert time.monotonic() < deadline, "agent never became ready"
        for key in agent_keys:
            for payload in payloads:
                session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        swarm.start_agent(1)
        swarm.start_sim()
        watcher.wait_for(5, timeout=60)
        for key in (keys.action(0), keys.report(0)):
            for payload in payloads:
                session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        watcher.wait_for(watcher.latest + 50, timeout=60)  # the run outlasts the flood
        assert swarm.sim.process.wait(timeout=120) == exit_codes.OK
        assert swarm.agents[0].process.wait(timeout=20) == exit_codes.OK
        assert swarm.agents[1].process.wait(timeout=20) == exit_codes.OK
        sub.undeclare()
        watcher.subscriber.undeclare()
    # Payloads larger than any valid message never reach the decoder: the inbox drops them first.
    oversized = sum(len(p) > MAX_MESSAGE_BYTES for p in payloads)
    assert oversized == 2
    agent_report = next(m for m in (decode(r, ReportMsg) for r in reports if decode_ok(r)) if m.agent == 0)
    assert agent_report.counters["invalid"] == 3 * (len(payloads) - oversized)
    assert agent_report.counters["inbox_dropped_oversized"] == 3 * oversized
    sim_messages = json.loads((swarm.folder / "messages.json").read_text())
    # every payload on act/* and report/* is refused, by the decoder or, when oversized, the inbox
    assert sim_messages["sim"]["invalid"] == 2 * (len(payloads) - oversized)
    assert sim_messages["sim"]["inbox_dropped_oversized"] == 2 * oversized
    metrics = json.loads((swarm.folder / "metrics.json").read_text())
    assert metrics["timing"]["steps"] == steps


def decode_ok(payload: bytes) -> bool:
    try:
        decode(payload, ReportMsg)
    except Exception:
        return False
    return True


def _processes_mentioning(text: str) -> list[int]:
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmdline = (
                Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\x00", b" ").decode(errors="replace")
            )
        except OSError:
            continue
        if text in cmdline and int(pid) != os.getpid():
            found.append(int(pid))
    return found


def test_ctrl_c_of_swarm_run_leaves_no_process(tmp_path: Path, model_file: Path) -> None:
    out = tmp_path / "sigint-run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swarm_runtime.cli",
            "run",
            "--agents",
            "4",
            "--model",
            str(model_file),
            "--steps",
            "100000",
            "--latency",
            "5ms",
            "--out",
            str(out),
            "--quiet",
        ],
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while len(_processes_mentioning(str(out / "run.yaml"))) < 5:  # sim + 4 agents
            assert time.monotonic() < deadline, "the swarm never started"
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        from tests.system.conftest import descendants, still_running

        children = descendants(proc.pid)
        assert len(children) >= 6  # router, sim and 4 agents
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=30) == exit_codes.INTERRUPTED
        assert still_running(children) == set()  # the router included: its command line names no folder
        assert _processes_mentioning(str(out)) == []
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for pid in _processes_mentioning(str(out)):
            os.kill(pid, signal.SIGKILL)


def test_stop_message_ends_an_agent_cleanly(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    config = run_config(model_file, agents=1, steps=10, run_id="stop")
    swarm = swarm_factory(config)
    keys = RunKeys(config.run_id)
    with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session:
        swarm.start_agent(0)
        deadline = time.monotonic() + 60
        while not list(session.liveliness().get(keys.alive_agent(0), timeout=1.0)):
            assert time.monotonic() < deadline
        session.put(keys.stop, encode(StopMsg(reason="test")))
        assert swarm.agents[0].process.wait(timeout=20) == exit_codes.OK


@pytest.mark.parametrize(("slowdown", "steps"), [(1.0, 100), (5.0, 40)])
def test_realtime_run_keeps_the_wall_clock_and_counts_what_it_misses(
    tmp_path: Path, model_file: Path, slowdown: float, steps: int
) -> None:
    from swarm_runtime.run_config import RunMode

    config = run_config(
        model_file,
        agents=4,
        steps=steps,
        run_id=f"realtime-{slowdown:g}",
        mode=RunMode.REALTIME,
        realtime_slowdown=slowdown,
    )
    result = run_local(config, tmp_path, progress=False)
    assert result.exit_code == exit_codes.OK and result.metrics is not None
    timing = result.metrics.timing
    assert timing.steps == steps
    assert timing.wall_clock_period_ms == pytest.approx(10.0 * slowdown)
    expected = steps * 0.01 * slowdown  # a fixed schedule: every period is waited out
    assert 0.98 * expected <= timing.seconds <= expected + 4.0
    assert 0.0 <= timing.fraction_actions_missed <= timing.fraction_steps_missing_actions <= 1.0
    arrays = np.load(tmp_path / "trajectory.npz")
    missing, age, control = arrays["action_missing"], arrays["action_age"], arrays["actions"]
    assert missing.shape == age.shape == (1, steps, 4) and missing.sum() == timing.actions_missed
    assert result.messages is not None and result.messages.agents_reported == 4
    # a robot applies its step's action (age 0) exactly when it was in by the tick; otherwise a
    # held one (age > 0) or none: zero control
    assert ((age == 0) == ~missing).all() and (age >= -1).all()
    assert (control[age == -1] == 0).all()
    histogram = result.messages.action_ages
    assert sum(histogram.values()) == 4 * steps and histogram["none"] == int((age == -1).sum())
    assert histogram["0"] == int((age == 0).sum())
    assert result.messages.fraction_actions_on_time == pytest.approx((age == 0).mean())


def test_agents_and_sim_behind_two_chained_routers(swarm_factory, model_file: Path, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """As on two hosts: sim on router A, agents on router B, B connected to A."""
    from swarm_runtime.supervise.launcher import free_port, start_router

    config = run_config(model_file, agents=3, steps=30, run_id="two-routers")
    swarm = swarm_factory(config)  # router A at swarm.endpoint
    endpoint_b = f"tcp/127.0.0.1:{free_port()}"
    start_router(swarm.group, endpoint_b, connect=(swarm.endpoint,), env=swarm.env)
    swarm.start_sim()
    for i in range(config.agents):
        swarm.group.start(
            f"agent {i}",
            [
                sys.executable,
                "-m",
                "agent",
                "--config",
                str(swarm.config_path),
                "--id",
                str(i),
                "--connect",
                endpoint_b,
            ],
            log_path=swarm.folder / f"agent_{i}.log",
            env=swarm.env,
        )
    assert swarm.sim.process.wait(timeout=120) == exit_codes.OK
    reference = centralized_delayed_rollout(config, model_file)
    data = np.load(swarm.folder / "trajectory.npz")
    np.testing.assert_allclose(data["actions"], reference.actions, rtol=0, atol=1e-9)


def memory_mb(pid: int, field: str) -> float:
    """``VmRSS`` (now) or ``VmHWM`` (peak) of a process, from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no {field} for {pid}")


def test_a_flood_of_large_payloads_does_not_grow_an_agents_memory(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    config = run_config(model_file, agents=2, steps=100, run_id="memory")
    swarm = swarm_factory(config)
    keys = RunKeys(config.run_id)
    with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session:
        reports = []
        sub = session.declare_subscriber(keys.reports, lambda s: reports.append(s.payload.to_bytes()))
        watcher = StepWatcher(session, keys)
        swarm.start_agent(0)
        pid = swarm.agents[0].process.pid
        deadline = time.monotonic() + 60
        while not list(session.liveliness().get(keys.alive_agent(0), timeout=1.0)):
            assert time.monotonic() < deadline, "agent never became ready"
        before = memory_mb(pid, "VmRSS")
        # 400 MB at the agent before its run starts: larger than any message (dropped unread) and
        # just under the limit (held up to the inbox's byte cap, then dropped)
        for size in (10 << 20, MAX_MESSAGE_BYTES - 1024):
            chunk = b"\x00" * size
            for _ in range(40 if size > MAX_MESSAGE_BYTES else 60):
                session.put(keys.observation(0), chunk, congestion_control=zenoh.CongestionControl.BLOCK)
        swarm.start_agent(1)
        swarm.start_sim()
        watcher.wait_for(50, timeout=60)  # the flood went through the router before the run's messages
        grown = memory_mb(pid, "VmHWM") - before
        assert swarm.sim.process.wait(timeout=120) == exit_codes.OK
        assert swarm.agents[0].process.wait(timeout=20) == exit_codes.OK
        sub.undeclare()
        watcher.subscriber.undeclare()
    # The counters are the exact check; the bound on the peak catches a flood being kept (the
    # issue saw +420 MB) with room for Zenoh's transient reassembly buffers.
    assert grown < 120, f"the agent's peak memory grew by {grown:.0f} MB"
    report = next(m for m in (decode(r, ReportMsg) for r in reports if decode_ok(r)) if m.agent == 0)
    assert report.counters["inbox_dropped_oversized"] == 40
    held = report.counters["invalid"] + report.counters.get("inbox_dropped_over_capacity", 0)
    assert held == 60  # every payload under the limit was either decoded (and refused) or capped
