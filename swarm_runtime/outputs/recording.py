"""``swarm run --record``: one MCAP file per run that generic tools read and ``swarm replay`` replays.

What is recorded, as JSON messages under declared JSON schemas (``SCHEMAS``):

- ``/agents/{i}/calls``: every input of agent i's protocol core, in the order it came: each
  observation and aggregate received (key, raw payload, arrival time, the sender's ``sent_at``),
  each neighbour's liveliness change, each poll and resync, with every clock reading the core
  made during the call and every message it sent in answer. The first call of an episode,
  ``start``, holds what built the core (run config, weights digest, token, resume step, nonce).
- ``/agents/{i}/links``: each emulated link decision the core made (delay, drop and its reason),
  once per (sender, step).
- ``/sim/received``: every sample the simulation server took (actions, acks, reports, liveliness),
  raw, with its arrival time;
- ``/world``: per step, the world state (a field left out is unchanged since the step before),
  the range graph as edges, the actions applied, which agents were alive or missed their action,
  and the age of every aggregate combined.
- Metadata ``run`` (the run config as YAML, the exit code) and ``certificate`` (the model's δISS
  certificate as the agents reported it); attachments ``weights-<sha256>``: the model files.

Each process writes its own part (``record/agent_{i}.mcap``, ``record/sim.mcap``); the launcher
merges them into ``run.mcap`` by log time once every process has ended. Kept in our own module
on the maintained ``mcap`` writer: the format is the library's, only the content is ours.
"""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import msgspec
import numpy as np

from swarm_runtime.comm.impairment import LinkDecision
from swarm_runtime.model.weights import ModelWeights
from swarm_runtime.protocol.agent import AgentProtocol, Send
from swarm_runtime.run_config import RunConfig

PROFILE = "swarm_runtime"
RECORD_FOLDER = "record"
RUN_FILE = "run.mcap"

_SEND = {
    "type": "object",
    "properties": {
        "kind": {"type": "string", "description": "agg (own aggregate) or act (own action)"},
        "step": {"type": "integer"},
        "payload": {"type": "string", "contentEncoding": "base64"},
        "to": {
            "type": ["array", "null"],
            "items": {"type": "integer"},
            "description": "addressed routing: the agents an aggregate went to (null: broadcast)",
        },
    },
}
SCHEMAS: dict[str, dict[str, Any]] = {
    "swarm_runtime.AgentCall": {
        "title": "swarm_runtime.AgentCall",
        "description": "One input of an agent's protocol core, the clock readings it made and what it sent.",
        "type": "object",
        "properties": {
            "agent": {"type": "integer"},
            "episode": {"type": "integer"},
            "seq": {"type": "integer", "description": "position among this agent's calls"},
            "call": {"enum": ["start", "observation", "aggregate", "peer", "poll", "resync"]},
            "key": {"type": "string", "description": "Zenoh key the payload came on"},
            "payload": {"type": "string", "contentEncoding": "base64"},
            "arrived_at": {"type": "number", "description": "receive time [s since the epoch]"},
            "sent_at": {"type": "number", "description": "the sender's send time, where it says"},
            "peer": {"type": "integer"},
            "live": {"type": "boolean"},
            "step": {"type": "integer"},
            "clock": {"type": "array", "items": {"type": "number"}},
            "sends": {"type": "array", "items": _SEND},
            "start": {"type": "object", "description": "what built the core (call = start)"},
        },
    },
    "swarm_runtime.LinkDecision": {
        "title": "swarm_runtime.LinkDecision",
        "description": "The emulated link's decision for one aggregate (sender → this agent, one step).",
        "type": "object",
        "properties": {
            "agent": {"type": "integer"},
            "episode": {"type": "integer"},
            "sender": {"type": "integer"},
            "step": {"type": "integer"},
            "distance_m": {"type": "number"},
            "delay_s": {"type": "number"},
            "dropped": {"type": "boolean"},
            "reason": {"type": ["string", "null"], "description": "why it was lost (null: delivered)"},
        },
    },
    "swarm_runtime.Received": {
        "title": "swarm_runtime.Received",
        "description": "One sample the simulation server received (actions, acks, reports, liveliness).",
        "type": "object",
        "properties": {
            "kind": {"type": "string", "description": "act, ack, report, alive, …"},
            "key": {"type": "string"},
            "payload": {"type": "string", "contentEncoding": "base64"},
            "arrived_at": {"type": "number"},
            "sent_at": {"type": "number"},
            "live": {"type": "boolean", "description": "liveliness: the token appeared (true) or went"},
        },
    },
    "swarm_runtime.World": {
        "title": "swarm_runtime.World",
        "description": "The simulated world after one step's observations were sent, and what acted on it.",
        "type": "object",
        "properties": {
            "episode": {"type": "integer"},
            "step": {"type": "integer"},
            "time_s": {"type": "number", "description": "simulated time t·T"},
            "state": {"type": "object", "description": "the task state's arrays (batch 1), changed ones"},
            "edges": {"type": "array", "items": {"type": "array", "items": {"type": "integer"}}},
            "actions": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
            "alive": {"type": "array", "items": {"type": "boolean"}},
            "action_missing": {"type": "array", "items": {"type": "boolean"}},
            "action_age": {
                "type": "array",
                "items": {"type": "integer"},
                "description": "steps since the action a robot applied was computed for (-1: zero control)",
            },
            "aggregate_age": {"type": "array", "items": {"type": "array", "items": {"type": "integer"}}},
        },
    },
}


_JSON = msgspec.json.Encoder()


def encode_bytes(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def decode_bytes(text: str) -> bytes:
    return base64.b64decode(text.encode("ascii"))


def _ns(seconds: float) -> int:
    return max(0, int(seconds * 1e9))


class McapLog:
    """One MCAP part: channels declared on first use, JSON messages, attachments, metadata."""

    def __init__(self, path: Path) -> None:
        from mcap.writer import Writer

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed by close(), a context's exit
        self._writer = Writer(self._file)
        self._writer.start(profile=PROFILE, library="swarm_runtime")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._attached: set[str] = set()
        self._sequence = 0

    def write(self, topic: str, schema: str, message: dict[str, Any], log_time: float) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            if schema not in self._schemas:
                data = json.dumps(SCHEMAS[schema]).encode()
                self._schemas[schema] = self._writer.register_schema(schema, "jsonschema", data)
            channel = self._writer.register_channel(topic, "json", self._schemas[schema])
            self._channels[topic] = channel
        self._sequence += 1
        stamp = _ns(log_time)
        # msgspec's encoder (C, shortest round-trip floats) rather than json's: this runs for
        # every input of every agent, and a payload's base64 text is kilobytes.
        data = _JSON.encode(message)
        self._writer.add_message(channel, stamp, data, stamp, self._sequence)

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        if name in self._attached:
            return
        self._attached.add(name)
        now = _ns(time.time())
        self._writer.add_attachment(now, now, name, media_type, data)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def close(self) -> None:
        if self._file.closed:
            return
        try:
            self._writer.finish()
        finally:
            self._file.close()


def weights_attachment(digest: str) -> str:
    return f"weights-{digest}"


# ---------------------------------------------------------------------- agents
class RecordingProtocol(AgentProtocol):
    """An :class:`AgentProtocol` that logs every input, its clock readings and its sends.

    The protocol core is untouched: this subclass only wraps its public inputs, reads the clock
    through a counter and hears the link decisions, so a replay of the log through a plain core
    must give the same bytes.
    """

    def __init__(
        self,
        log: McapLog,
        weights_sha256: str,
        config: RunConfig,
        agent_id: int,
        weights: ModelWeights,
        time_step: float,
        horizon_steps: int,
        *,
        clock: Callable[[], float],
        episode: int = 0,
        token: str = "",
        resume_step: int = 0,
        nonce: str = "",
    ) -> None:
        self._reads: list[float] = []
        self._depth = 0
        self._seq = 0

        def reading() -> float:
            value = clock()
            self._reads.append(value)
            return value

        super().__init__(
            config,
            agent_id,
            weights,
            time_step,
            horizon_steps,
            clock=reading,
            episode=episode,
            token=token,
            resume_step=resume_step,
            nonce=nonce,
        )
        self._log = log
        self._topic = f"/agents/{agent_id}"
        log.attach(weights_attachment(weights_sha256), "application/x-safetensors", weights.to_bytes())
        start = {
            "config": config.model_dump_json(),
            "weights_sha256": weights_sha256,
            "time_step": time_step,
            "horizon_steps": horizon_steps,
            "token": token,
            "nonce": nonce,
            "resume_step": resume_step,
        }
        self._emit({"call": "start", "start": start}, [], time.time())

    def _emit(self, fields: dict[str, Any], sends: list[Send], log_time: float) -> None:
        message = {
            "agent": self.agent_id,
            "episode": self.episode,
            "seq": self._seq,
            **fields,
            "clock": self._reads,
            "sends": [
                {
                    "kind": s.kind,
                    "step": s.step,
                    "payload": encode_bytes(s.payload),
                    "to": None if s.to is None else list(s.to),
                }
                for s in sends
            ],
        }
        self._seq += 1
        self._reads = []
        self._log.write(f"{self._topic}/calls", "swarm_runtime.AgentCall", message, log_time)

    def _logged(self, fields: dict[str, Any], call: Callable[[], list[Send] | None]) -> list[Send]:
        """Run one input of the core and log it with what it sent (inputs that send nothing give [])."""
        if self._depth:  # a call made by another input (resync → observation) is part of it
            return call() or []
        self._depth += 1
        try:
            sends = call() or []
        finally:
            self._depth -= 1
        # Logged at the call's time, not the arrival's: the inbox may hold a message a while, and
        # the log's time order must be the order the core took its inputs.
        self._emit(fields, sends, time.time())
        return sends

    def on_observation(self, payload: bytes, arrived_at: float) -> list[Send]:
        fields = {"call": "observation", "payload": encode_bytes(payload), "arrived_at": arrived_at}
        fields.update(_sent_at(payload))
        return self._logged(fields, lambda: AgentProtocol.on_observation(self, payload, arrived_at))

    def on_aggregate(self, key: str, payload: bytes, arrived_at: float) -> None:
        fields = {"call": "aggregate", "key": key, "payload": encode_bytes(payload), "arrived_at": arrived_at}
        fields.update(_sent_at(payload))
        self._logged(fields, lambda: AgentProtocol.on_aggregate(self, key, payload, arrived_at))

    def on_peer(self, peer: int, live: bool) -> None:
        self._logged(
            {"call": "peer", "peer": peer, "live": live}, lambda: AgentProtocol.on_peer(self, peer, live)
        )

    def poll(self) -> list[Send]:
        return self._logged({"call": "poll"}, lambda: AgentProtocol.poll(self))

    def resync(self, step: int) -> list[Send]:
        return self._logged({"call": "resync", "step": step}, lambda: AgentProtocol.resync(self, step))

    def _decision(self, sender: int, step: int, distance: float) -> LinkDecision:
        new = sender not in self._decisions.get(step, {})
        decision = super()._decision(sender, step, distance)
        if new:
            self._log.write(
                f"{self._topic}/links",
                "swarm_runtime.LinkDecision",
                {
                    "agent": self.agent_id,
                    "episode": self.episode,
                    "sender": sender,
                    "step": step,
                    "distance_m": distance,
                    "delay_s": decision.delay_s,
                    "dropped": decision.dropped,
                    "reason": decision.reason,
                },
                time.time(),
            )
        return decision


def _sent_at(payload: bytes) -> dict[str, float]:
    """The sender's ``sent_at``, read leniently (a malformed payload is recorded as it came)."""
    try:
        value = msgspec.msgpack.decode(payload)
    except Exception:
        return {}
    found = value.get("sent_at") if isinstance(value, dict) else None
    return {"sent_at": float(found)} if isinstance(found, int | float) else {}


# ---------------------------------------------------------------------- the world (sim)
def write_received(log: McapLog, kind: str, key: str, payload: bytes, arrived_at: float, live: bool) -> None:
    """One sample the sim took from its inbox, as it came (in a keyed run its tag follows: comm/auth.py)."""
    message: dict[str, Any] = {
        "kind": kind,
        "key": key,
        "payload": encode_bytes(payload),
        "arrived_at": arrived_at,
        "live": live,
        **_sent_at(payload),
    }
    log.write("/sim/received", "swarm_runtime.Received", message, time.time())


def _listed(value: np.ndarray) -> Any:
    return np.asarray(value).tolist()


def write_world(
    log: McapLog,
    episode: int,
    time_step: float,
    states: list[Any],
    graphs: list[np.ndarray],
    actions: list[np.ndarray],
    alive: list[np.ndarray],
    missing: list[np.ndarray],
    ages: list[np.ndarray],
    action_ages: list[np.ndarray],
    started_at: float,
) -> None:
    """One ``/world`` message per step of a finished (or interrupted) episode of batch 1."""
    previous: dict[str, np.ndarray] = {}
    for t, state in enumerate(states[: len(actions)]):
        changed = {}
        for name, value in state.arrays().items():
            value = np.asarray(value)[0]
            if name not in previous or not np.array_equal(previous[name], value):
                changed[name] = _listed(value)
                previous[name] = value
        edges = np.argwhere(np.asarray(graphs[t])[0] > 0)
        message = {
            "episode": episode,
            "step": t,
            "time_s": t * time_step,
            "state": changed,
            "edges": edges.tolist(),
            "actions": _listed(actions[t][0]),
            "alive": _listed(alive[t][0]),
            "action_missing": _listed(missing[t][0]),
            "action_age": _listed(action_ages[t][0]),
            "aggregate_age": _listed(ages[t][0]),
        }
        log.write("/world", "swarm_runtime.World", message, started_at + t * time_step)


# ---------------------------------------------------------------------- merging and reading
def merge_parts(parts: Iterable[Path], out: Path, metadata: dict[str, dict[str, str]]) -> dict[str, int]:
    """Merge MCAP parts into ``out`` by log time; returns messages per topic. A part that cannot
    be read to its end (its process was killed) contributes what it holds."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    records: list[tuple[int, int, str, str, bytes]] = []
    schemas: dict[str, bytes] = {}
    attachments: dict[str, tuple[str, bytes]] = {}
    extra: dict[str, dict[str, str]] = {}
    for part in sorted(parts):
        with open(part, "rb") as stream:
            reader = make_reader(stream)
            try:
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    assert schema is not None
                    schemas[schema.name] = schema.data
                    records.append((message.log_time, len(records), channel.topic, schema.name, message.data))
                for attachment in reader.iter_attachments():
                    attachments[attachment.name] = (attachment.media_type, bytes(attachment.data))
                for item in reader.iter_metadata():
                    extra[item.name] = dict(item.metadata)
            except Exception as exc:
                print(f"swarm run: record part {part.name} is incomplete ({exc})")
    records.sort()
    counts: dict[str, int] = {}
    with open(out, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile=PROFILE, library="swarm_runtime")
        schema_ids = {
            name: writer.register_schema(name, "jsonschema", data) for name, data in schemas.items()
        }
        channel_ids: dict[str, int] = {}
        for sequence, (stamp, _, topic, schema_name, data) in enumerate(records):
            if topic not in channel_ids:
                channel_ids[topic] = writer.register_channel(topic, "json", schema_ids[schema_name])
            writer.add_message(channel_ids[topic], stamp, data, stamp, sequence)
            counts[topic] = counts.get(topic, 0) + 1
        now = _ns(time.time())
        for name, (media_type, data) in sorted(attachments.items()):
            writer.add_attachment(now, now, name, media_type, data)
        for name, fields in {**extra, **metadata}.items():
            writer.add_metadata(name, fields)
        writer.finish()
    return counts


@contextmanager
def opened(path: Path) -> Iterator[Any]:
    """An MCAP reader of ``path``."""
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        yield make_reader(stream)
