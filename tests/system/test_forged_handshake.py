"""Forged handshakes on a real swarm: acks, RESETs, observations, STOPs, reports and tokens.

A keyed run (``swarm run``: the launcher hands out message keys) ends exactly as a clean run of
the same seed, whatever a forger on its router sends, even one that reads every message; an
unkeyed swarm refuses what can be told apart without keys, and stops with exit code 9 where
two messages claim one agent's part of one exchange.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import zenoh

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import TAG_BYTES
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import (
    ObservationMsg,
    ReportMsg,
    ResetMsg,
    StopMsg,
    decode,
    encode,
    encode_fields,
)
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, open_session
from swarm_runtime.run_config import RunConfig
from swarm_runtime.supervise.launcher import free_port, run_local
from tests.system.conftest import run_config
from tests.unit.test_handshake import ack as forged_ack

AGENTS = 3
TIMING = {"step_seconds"}  # wall-clock figures: the only arrays two equal runs may differ in


def open_reset(payload: bytes) -> ResetMsg | None:
    """What an eavesdropper reads of a RESET (a keyed one carries its tags after it)."""
    for cut in [0] + [2 + TAG_BYTES * n for n in range(1, 9)]:
        try:
            return decode(payload[: len(payload) - cut] if cut else payload, ResetMsg)
        except Exception:  # not this many tags
            continue
    return None


class Forger:
    """A session on the run's router that forges every control message it can, all run long: acks
    laid in wait before the RESET and raced after it with its nonce, other RESETs for this episode
    and far ahead, observations with the nonce, STOPs with the nonce, reports, a flapping token."""

    def __init__(self, endpoint: str, keys: RunKeys, digest: str) -> None:
        self.endpoint = endpoint
        self.keys = keys
        self.digest = digest
        self.nonce = "0" * 32
        self.sent = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with contextlib.ExitStack() as stack:
            deadline = time.monotonic() + 60
            while True:
                try:
                    session = stack.enter_context(open_session(ZenohOptions(connect=(self.endpoint,))))
                    break
                except ZenohSetupError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)  # the router is starting: retry its port
            self._forge(session)

    def _forge(self, session: zenoh.Session) -> None:
        keys = self.keys
        block = zenoh.CongestionControl.BLOCK

        def sniff(sample: zenoh.Sample) -> None:
            found = open_reset(sample.payload.to_bytes())
            if found is not None and found.nonce != self.nonce:
                self.nonce = found.nonce

        subscriber = session.declare_subscriber(keys.reset, sniff)
        try:
            step = 0
            while not self.stop.is_set():
                nonce = self.nonce
                for agent in range(AGENTS):
                    for refused in (None, "forged refusal"):
                        payload = forged_ack(agent, nonce, self.digest, "e" * 32, refused=refused)
                        session.put(keys.ack(agent), payload, congestion_control=block)
                    report = ReportMsg(agent=agent, counters={"forged": 1}, latency_ms=[1e6], nonce=nonce)
                    session.put(keys.report(agent), encode(report), congestion_control=block)
                    obs = {"features": [9.0] * 10, "neighbours": [], "distances": [], "sent_at": 0.0}
                    for ahead in range(3):
                        fields = {**obs, "step": step + ahead, "nonce": nonce}
                        session.put(
                            keys.observation(agent),
                            encode_fields(ObservationMsg, **fields),
                            congestion_control=block,
                        )
                session.put(
                    keys.stop, encode(StopMsg(reason="forged", nonce=nonce)), congestion_control=block
                )
                token = session.liveliness().declare_token(keys.alive_agent(1))
                token.undeclare()  # a flap of agent 1's token, beside the real one
                self.sent += 1
                step += 1
                self.stop.wait(0.02)
        finally:
            subscriber.undeclare()

    def forge_resets(self, session: zenoh.Session, template: ResetMsg) -> None:
        for episode, nonce in ((0, "d" * 32), (1, "d" * 32), (2**40, "d" * 32)):
            fake = ResetMsg(
                episode=episode,
                config={**template.config, "seed": 99},
                weights_version=template.weights_version,
                weights_sha256=template.weights_sha256,
                nonce=nonce,
            )
            session.put(self.keys.reset, encode(fake), congestion_control=zenoh.CongestionControl.BLOCK)


@contextmanager
def forging(endpoint: str, config: RunConfig, digest: str) -> Iterator[Forger]:
    forger = Forger(endpoint, RunKeys(config.run_id), digest)
    forger.thread.start()
    try:
        yield forger
    finally:
        forger.stop.set()
        forger.thread.join(timeout=30)


def trajectory(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "trajectory.npz") as data:
        return {k: data[k] for k in data.files if k not in TIMING}


def test_a_keyed_run_under_forgery_ends_exactly_as_a_clean_run(tmp_path: Path, model_file: Path) -> None:
    from swarm_runtime.comm.blobs import sha256

    config = run_config(model_file, agents=AGENTS, steps=80, run_id="keyed")
    clean = run_local(config, tmp_path / "clean", progress=False)
    assert clean.exit_code == exit_codes.OK
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with forging(endpoint, config, sha256(model_file.read_bytes())) as forger:
        attacked = run_local(config, tmp_path / "attacked", progress=False, endpoint=endpoint)
        sent = forger.sent
    assert attacked.exit_code == exit_codes.OK
    assert sent > 10, "the forger never got going"
    expected, got = trajectory(tmp_path / "clean"), trajectory(tmp_path / "attacked")
    assert expected.keys() == got.keys()
    for name in expected:
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)
    messages = json.loads((tmp_path / "attacked" / "messages.json").read_text())
    metrics = json.loads((tmp_path / "attacked" / "metrics.json").read_text())
    # refused where they arrived, for the reason that they carry no tag of a key of the run
    assert messages["sim"]["invalid_unauthenticated"] > 0
    assert all(a["invalid_unauthenticated"] > 0 for a in messages["per_agent"].values())
    assert messages["agents_reported"] == AGENTS
    assert all("forged" not in a for a in messages["per_agent"].values())  # no forged report kept
    assert messages["latency_ms"] is None or messages["latency_ms"]["max"] < 1e6
    assert metrics["certificate_reported"]["diss_values"] != [0.5]  # the agents' own certificate
    assert metrics["agents_lost"] == {} and metrics["agents_silent"] == {}


def test_unkeyed_acks_laid_in_wait_before_the_reset_are_refused(swarm_factory, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    from swarm_runtime.comm.blobs import sha256

    config = run_config(model_file, agents=AGENTS, steps=60, run_id="unkeyed")
    clean = swarm_factory(config)
    clean.start_all()
    assert clean.sim.process.wait(timeout=180) == exit_codes.OK
    swarm = swarm_factory(config)
    digest = sha256(model_file.read_bytes())
    keys = RunKeys(config.run_id)
    with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session:
        block = zenoh.CongestionControl.BLOCK
        # acks for the episode before its RESET exists: a guessed nonce, the served weights,
        # a refusal that would end the run blaming a real agent, and a weak certificate
        for agent in range(AGENTS):
            for refused in (None, "forged refusal"):
                session.put(keys.ack(agent), forged_ack(agent, "0" * 32, digest, "e" * 32, refused=refused),
                            congestion_control=block)  # fmt: skip
        swarm.start_all()
        deadline = time.monotonic() + 60
        while not list(session.liveliness().get(keys.alive_sim, timeout=1.0)):
            assert time.monotonic() < deadline, "the sim never came up"
        for agent in range(AGENTS):  # and once more while the sim waits for its team
            session.put(
                keys.ack(agent), forged_ack(agent, "0" * 32, digest, "e" * 32), congestion_control=block
            )
        assert swarm.sim.process.wait(timeout=180) == exit_codes.OK
    expected, got = trajectory(clean.folder), trajectory(swarm.folder)
    for name in expected:
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)
    messages = json.loads((swarm.folder / "messages.json").read_text())
    assert messages["sim"]["acks_unexpected"] >= AGENTS


def test_an_unkeyed_ack_raced_with_the_sniffed_nonce_ends_the_run_as_forged(
    swarm_factory, model_file: Path
) -> None:  # type: ignore[no-untyped-def]
    from swarm_runtime.comm.blobs import sha256

    config = run_config(model_file, agents=AGENTS, steps=60, run_id="raced")
    swarm = swarm_factory(config)
    digest = sha256(model_file.read_bytes())
    keys = RunKeys(config.run_id)
    with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session:

        def race(sample: zenoh.Sample) -> None:
            found = open_reset(sample.payload.to_bytes())
            if found is not None:
                session.put(keys.ack(0), forged_ack(0, found.nonce, digest, "e" * 32))

        subscriber = session.declare_subscriber(keys.reset, race)
        swarm.start_all()
        code = swarm.sim.process.wait(timeout=180)
        subscriber.undeclare()
    assert code == exit_codes.FORGED
    log = (swarm.folder / "sim.log").read_text()
    assert "two different acks from agent 0 for episode 0" in log
    metrics = swarm.folder / "metrics.json"  # the race may be lost after step 0: then it is named
    assert not metrics.exists() or json.loads(metrics.read_text())["exit_code"] == exit_codes.FORGED


def test_an_unkeyed_second_reset_for_the_episode_ends_the_run_as_forged(
    swarm_factory, model_file: Path
) -> None:  # type: ignore[no-untyped-def]
    config = run_config(model_file, agents=AGENTS, steps=400, run_id="reset2")
    swarm = swarm_factory(config)
    keys = RunKeys(config.run_id)
    resets: list[ResetMsg] = []
    with open_session(ZenohOptions(connect=(swarm.endpoint,))) as session, swarm.watching() as watcher:
        subscriber = session.declare_subscriber(
            keys.reset, lambda sample: resets.append(decode(sample.payload.to_bytes(), ResetMsg))
        )
        swarm.start_all()
        watcher.wait_for(5, timeout=120)
        forger = Forger(swarm.endpoint, keys, resets[0].weights_sha256)
        forger.forge_resets(session, resets[0])  # the episode's, with another config; one far ahead
        code = swarm.sim.process.wait(timeout=180)
        subscriber.undeclare()
    assert code == exit_codes.FORGED
    assert "agent" in (swarm.folder / "sim.log").read_text()
    assert "two different RESETs" in (swarm.folder / "sim.log").read_text()
