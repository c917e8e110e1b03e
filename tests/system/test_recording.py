"""``swarm run --record`` and ``swarm replay``: a recording read back with the plain ``mcap`` reader
(no project code), every agent replayed bit for bit (lockstep and realtime), and a recording
changed in one observation, or missing one input, named where it first differs."""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from swarm_runtime import exit_codes
from swarm_runtime.cli import main as swarm_main
from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.run_config import RunMode
from swarm_runtime.supervise.launcher import run_local
from tests.system.conftest import run_config

STEPS = 25


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory, model_file: Path) -> Path:
    """A lockstep run of 3 agents with latency, jitter and drops, recorded."""
    out = tmp_path_factory.mktemp("recorded")
    impairment = ImpairmentConfig(latency_ms=60.0, jitter_ms=40.0, drop=0.15, seed=4)
    # addressed, so the replay also checks whom every aggregate went to
    config = run_config(
        model_file,
        3,
        STEPS,
        "rec-lockstep",
        impairment=impairment,
        record=True,
        aggregate_routing="addressed",
    )
    assert run_local(config, out, progress=False).exit_code == exit_codes.OK
    return out


def plain_read(
    path: Path,
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any], dict[str, dict[str, str]], dict[str, bytes]]:
    """Messages by topic, schemas by name, metadata and attachments, with the mcap library only."""
    topics: dict[str, list[dict[str, Any]]] = {}
    schemas: dict[str, Any] = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        for schema, channel, message in reader.iter_messages():
            assert (
                schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            )
            schemas[schema.name] = json.loads(schema.data)
            topics.setdefault(channel.topic, []).append(json.loads(message.data))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
    return topics, schemas, metadata, attachments


def test_a_recording_reads_back_with_the_plain_mcap_reader(recorded: Path, model_file: Path) -> None:
    topics, schemas, metadata, attachments = plain_read(recorded / "run.mcap")
    assert not (recorded / "record").exists()  # the parts were merged and removed
    assert set(schemas) == {
        "swarm_runtime.AgentCall",
        "swarm_runtime.LinkDecision",
        "swarm_runtime.World",
        "swarm_runtime.Received",
    }
    # What the sim received: every action each agent sent, with its arrival time.
    received = topics["/sim/received"]
    acts = [r for r in received if r["kind"] == "act"]
    assert len(acts) >= 3 * STEPS and all(r["arrived_at"] > 0 and r["payload"] for r in acts)
    assert {r["kind"] for r in received} >= {"act", "ack", "alive_agent", "report"}
    assert all(s["type"] == "object" and "properties" in s for s in schemas.values())
    # The world per step equals what the sim wrote to trajectory.npz.
    world = topics["/world"]
    assert [w["step"] for w in world] == list(range(STEPS))
    data = np.load(recorded / "trajectory.npz")
    positions = [w["state"]["positions"] for w in world]
    np.testing.assert_array_equal(np.array(positions), data["state.positions"][0, :STEPS])
    np.testing.assert_array_equal(np.array([w["actions"] for w in world]), data["actions"][0])
    assert (
        world[0]["state"]["leader"] == int(data["state.leader"][0, 0]) and "leader" not in world[1]["state"]
    )
    edges = {tuple(e) for e in world[3]["edges"]}
    assert edges == {tuple(e) for e in np.argwhere(data["adjacency"][0, 3] > 0).tolist()}
    # Every agent: a start, then its inputs; each action it sent is the one the sim applied.
    for i in range(3):
        calls = topics[f"/agents/{i}/calls"]
        assert calls[0]["call"] == "start" and [c["seq"] for c in calls] == list(range(len(calls)))
        kinds = {c["call"] for c in calls}
        assert {"observation", "aggregate", "poll"} <= kinds
        observation = next(c for c in calls if c["call"] == "observation")
        assert observation["sent_at"] <= observation["arrived_at"]
        sent = [
            msgspec.msgpack.decode(base64.b64decode(s["payload"]))
            for c in calls
            for s in c["sends"]
            if s["kind"] == "act"
        ]
        assert [a["step"] for a in sent] == list(range(STEPS))
        np.testing.assert_array_equal(np.array([a["action"] for a in sent]), data["actions"][0, :, i])
    # The emulated drops the links channel holds are those the agents counted.
    messages = json.loads((recorded / "messages.json").read_text())
    dropped = sum(d["dropped"] for i in range(3) for d in topics[f"/agents/{i}/links"])
    assert dropped > 0 and dropped == messages["agents_total"]["aggregates_dropped_emulated"]
    assert all(d["delay_s"] >= 0.06 - 0.04 for i in range(3) for d in topics[f"/agents/{i}/links"])
    # The run config, the exit code, the certificate and the model itself.
    assert "rec-lockstep" in metadata["run"]["config"] and metadata["run"]["exit_code"] == "0"
    assert "diss" in json.loads(metadata["certificate"]["reported"])
    assert list(attachments.values()) == [model_file.read_bytes()]


def test_every_agent_of_a_lockstep_recording_replays_bit_for_bit(
    recorded: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert swarm_main(["replay", str(recorded)]) == exit_codes.OK
    out = capsys.readouterr().out
    for i in range(3):
        assert f"agent {i}: {STEPS} actions in 1 episode(s)" in out
    assert out.count("reproduced bit for bit") == 3
    assert swarm_main(["replay", str(recorded), "--agent", "1"]) == exit_codes.OK
    assert capsys.readouterr().out.count("reproduced") == 1
    assert swarm_main(["replay", str(recorded), "--agent", "7"]) == exit_codes.BAD_INPUT


def rewrite(source: Path, target: Path, change: Any) -> None:
    """Copy a recording, passing each (topic, message) through ``change`` (None drops it)."""
    with open(source, "rb") as stream, open(target, "wb") as out:
        reader = make_reader(stream)
        writer = Writer(out)
        writer.start()
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            record = change(channel.topic, json.loads(message.data))
            if record is None:
                continue
            if schema.name not in schemas:
                schemas[schema.name] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.topic not in channels:
                channels[channel.topic] = writer.register_channel(channel.topic, "json", schemas[schema.name])
            data = json.dumps(record).encode()
            writer.add_message(channels[channel.topic], message.log_time, data, message.publish_time)
        for attachment in reader.iter_attachments():
            writer.add_attachment(0, 0, attachment.name, attachment.media_type, bytes(attachment.data))
        writer.finish()


def test_a_changed_observation_is_named_by_agent_and_step(
    recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def nudge(topic: str, record: dict[str, Any]) -> dict[str, Any]:
        if topic == "/agents/1/calls" and record["call"] == "observation":
            obs = msgspec.msgpack.decode(base64.b64decode(record["payload"]))
            if obs["step"] == 7:
                obs["features"][0] += 0.5
                record["payload"] = base64.b64encode(msgspec.msgpack.encode(obs)).decode()
        return record

    rewrite(recorded / "run.mcap", tmp_path / "run.mcap", nudge)
    assert swarm_main(["replay", str(tmp_path)]) == exit_codes.REPLAY_MISMATCH
    lines = capsys.readouterr().out.splitlines()
    assert "agent 0" in lines[0] and "bit for bit" in lines[0]
    assert lines[1].startswith("agent 1: differs at agent 1, episode 0, step 7: sent action [")
    assert "the agent action [" in lines[1]


def test_a_missing_input_is_named(recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def drop_one(topic: str, record: dict[str, Any]) -> dict[str, Any] | None:
        return None if topic == "/agents/2/calls" and record["seq"] == 20 else record

    rewrite(recorded / "run.mcap", tmp_path / "run.mcap", drop_one)
    assert swarm_main(["replay", str(tmp_path), "--agent", "2"]) == exit_codes.REPLAY_MISMATCH
    assert "inputs 20..20 are missing from the recording" in capsys.readouterr().out


def test_a_folder_without_a_recording_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert swarm_main(["replay", str(tmp_path)]) == exit_codes.BAD_INPUT
    assert "no recording" in capsys.readouterr().err


def test_a_probed_realtime_recording_reports_its_contraction_and_replays_in_recorded_order(
    tmp_path: Path, model_file: Path
) -> None:
    # Realtime with latency, jitter and drops: the replay must follow the recorded order and
    # clock readings, not a wall clock; the probe's gaps ride in the recorded actions.
    impairment = ImpairmentConfig(latency_ms=15.0, jitter_ms=10.0, drop=0.1, seed=2)
    config = run_config(
        model_file,
        3,
        30,
        "rec-probe",
        mode=RunMode.REALTIME,
        realtime_slowdown=2.0,
        impairment=impairment,
        probe=True,
        plot=True,  # probe.png is checked
        record=True,
    )
    result = run_local(config, tmp_path, progress=False)
    assert result.exit_code == exit_codes.OK and result.metrics is not None
    gaps = np.load(tmp_path / "trajectory.npz")["probe_gap"]
    acted = ~np.load(tmp_path / "trajectory.npz")["action_missing"]
    assert gaps.shape == (1, 30, 3) and np.isfinite(gaps[acted]).all() and (gaps[acted] >= 0).all()
    probe = result.metrics.probe
    assert probe.diss == result.metrics.certificate_reported.diss_values
    assert (tmp_path / "probe.png").stat().st_size > 0
    # Every agent's report carries the certificate it computed when it loaded the weights.
    reports = json.loads((tmp_path / "messages.json").read_text())["certificates_reported"]
    assert sorted(reports) == ["0", "1", "2"]
    assert all(r["diss_values"] == probe.diss and len(r["weights_sha256"]) == 64 for r in reports.values())
    assert swarm_main(["replay", str(tmp_path)]) == exit_codes.OK
