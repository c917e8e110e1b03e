"""``swarm replay``: feed an agent's recorded inputs to a fresh protocol core and check every byte.

A recording (:mod:`swarm_runtime.outputs.recording`) holds, per agent, every input its core
took in the order it came, with the clock readings the core made during each. The replay
builds a plain :class:`~swarm_runtime.protocol.agent.AgentProtocol` from the recorded
``start`` (config, weights from the file's attachment, token, resume step), answers its clock
with the recorded readings, calls it with the recorded inputs in the recorded order (a realtime
recording too: order, not wall time, decides) and compares what it sends, byte for byte, with
what the agent sent. The first difference is named: agent, episode, step, message.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from swarm_runtime.comm.messages import ActionMsg, AggregateMsg, DecodeError, decode
from swarm_runtime.model.weights import ModelWeights, weights_from_bytes
from swarm_runtime.outputs.recording import decode_bytes, opened
from swarm_runtime.protocol.agent import AgentProtocol, Send
from swarm_runtime.run_config import RunConfig


@dataclasses.dataclass(frozen=True)
class Mismatch:
    """Where a replay first differed from the recording."""

    agent: int
    episode: int
    seq: int
    call: str
    step: int | None
    what: str

    def __str__(self) -> str:
        step = f", step {self.step}" if self.step is not None else ""
        return (
            f"agent {self.agent}, episode {self.episode}{step}: {self.what} (input {self.seq}, {self.call})"
        )


@dataclasses.dataclass(frozen=True)
class AgentReplay:
    """The outcome of one agent's replay."""

    agent: int
    episodes: int
    inputs: int
    actions: int
    """Actions reproduced (before the mismatch, if any)."""
    mismatch: Mismatch | None


class ReplayClock:
    """Answers a core's clock with the readings recorded for the current input."""

    def __init__(self) -> None:
        self.readings: list[float] = []
        self.used = 0
        self.extra = 0

    def load(self, readings: Sequence[float]) -> None:
        self.readings, self.used, self.extra = list(readings), 0, 0

    def __call__(self) -> float:
        if self.used < len(self.readings):
            self.used += 1
            return self.readings[self.used - 1]
        self.extra += 1
        return self.readings[-1] if self.readings else 0.0


def read_recording(path: Path) -> tuple[dict[int, list[dict[str, Any]]], dict[str, ModelWeights]]:
    """Per agent, its recorded inputs in order; and the weights attached, by digest."""
    calls: dict[int, list[dict[str, Any]]] = {}
    weights: dict[str, ModelWeights] = {}
    with opened(path) as reader:
        for _, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic.startswith("/agents/") and channel.topic.endswith("/calls"):
                record = json.loads(message.data)
                calls.setdefault(int(record["agent"]), []).append(record)
        for attachment in reader.iter_attachments():
            if attachment.name.startswith("weights-"):
                digest = attachment.name.removeprefix("weights-")
                weights[digest] = weights_from_bytes(bytes(attachment.data), attachment.name)
    for records in calls.values():
        records.sort(key=lambda r: (r["episode"], r["seq"]))  # each episode's core counts from 0
    return calls, weights


_Sent = tuple[str, int, bytes, tuple[int, ...] | None]
"""A send as compared: kind, step, payload and, addressed, its receivers."""


def _describe(send: _Sent) -> str:
    kind, _step, payload, to = send
    try:
        if kind == "act":
            return f"action {decode(payload, ActionMsg).action}"
        sent = "" if to is None else f" to {list(to)}"
        return f"aggregate of degree {decode(payload, AggregateMsg).degree}{sent}"
    except DecodeError:
        return f"{kind} ({len(payload)} bytes)"


def _receivers(recorded: Any) -> tuple[int, ...] | None:
    return None if recorded is None else tuple(int(r) for r in recorded)


class _Differs(Exception):
    def __init__(self, what: str, step: int | None = None) -> None:
        super().__init__(what)
        self.what, self.step = what, step


def _compare(recorded: list[_Sent], replayed: list[_Sent]) -> int:
    """Raise :class:`_Differs` at the first send that differs; returns the actions matched."""
    actions = 0
    for i in range(max(len(recorded), len(replayed))):
        want = recorded[i] if i < len(recorded) else None
        got = replayed[i] if i < len(replayed) else None
        if want is None and got is not None:
            raise _Differs(f"sent {_describe(got)} that the agent did not", got[1])
        if got is None and want is not None:
            raise _Differs(f"did not send the recorded {_describe(want)}", want[1])
        assert want is not None and got is not None
        if want != got:
            raise _Differs(f"sent {_describe(got)}, the agent {_describe(want)}", want[1])
        actions += want[0] == "act"
    return actions


class _Replayer:
    """One agent's core, rebuilt at every recorded start and fed the recorded inputs."""

    def __init__(self, agent: int, weights: Mapping[str, ModelWeights]) -> None:
        self.agent = agent
        self.weights = weights
        self.clock = ReplayClock()
        self.core: AgentProtocol | None = None
        self.previous_seq = -1
        self.episodes = self.inputs = self.actions = 0

    def start(self, record: Mapping[str, Any]) -> None:
        start = record["start"]
        digest = start["weights_sha256"]
        if digest not in self.weights:
            raise _Differs(f"the recording lacks the weights {digest[:12]}…")
        self.core = AgentProtocol(
            RunConfig.model_validate_json(start["config"]),
            self.agent,
            self.weights[digest],
            float(start["time_step"]),
            int(start["horizon_steps"]),
            clock=self.clock,
            episode=int(record["episode"]),
            token=str(start["token"]),
            resume_step=int(start["resume_step"]),
            nonce=str(start.get("nonce", "")),  # recordings before protocol version 7 have none
        )
        self.core.warm_up()
        self.episodes += 1
        self.previous_seq = int(record["seq"])

    def feed(self, record: Mapping[str, Any]) -> None:
        core, kind, seq = self.core, str(record["call"]), int(record["seq"])
        if core is None:
            raise _Differs("an input before the episode's start")
        if seq != self.previous_seq + 1:
            raise _Differs(f"inputs {self.previous_seq + 1}..{seq - 1} are missing from the recording")
        self.previous_seq = seq
        self.clock.load(record["clock"])
        sends: list[Send] = []
        if kind == "observation":
            sends = core.on_observation(decode_bytes(record["payload"]), float(record["arrived_at"]))
        elif kind == "aggregate":
            payload = decode_bytes(record["payload"])
            core.on_aggregate(str(record["key"]), payload, float(record["arrived_at"]))
        elif kind == "peer":
            core.on_peer(int(record["peer"]), bool(record["live"]))
        elif kind == "poll":
            sends = core.poll()
        elif kind == "resync":
            sends = core.resync(int(record["step"]))
        else:
            raise _Differs(f"unknown input {kind!r}")
        self.inputs += 1
        read = self.clock.used + self.clock.extra
        if read != len(self.clock.readings):
            raise _Differs(f"the core read the clock {read} times, the agent {len(self.clock.readings)}")
        recorded = [
            (s["kind"], int(s["step"]), decode_bytes(s["payload"]), _receivers(s.get("to")))
            for s in record["sends"]
        ]
        self.actions += _compare(recorded, [(s.kind, s.step, s.payload, s.to) for s in sends])


def replay_agent(
    agent: int, records: Iterable[Mapping[str, Any]], weights: Mapping[str, ModelWeights]
) -> AgentReplay:
    """Replay one agent's recorded inputs; stops at the first difference."""
    replayer = _Replayer(agent, weights)
    for record in records:
        try:
            if record["call"] == "start":
                replayer.start(record)
            else:
                replayer.feed(record)
        except _Differs as exc:
            found = Mismatch(
                agent, int(record["episode"]), int(record["seq"]), str(record["call"]), exc.step, exc.what
            )
            return AgentReplay(agent, replayer.episodes, replayer.inputs, replayer.actions, found)
    return AgentReplay(agent, replayer.episodes, replayer.inputs, replayer.actions, None)


def replay_run(path: Path, agents: Sequence[int] | None = None) -> list[AgentReplay]:
    """Replay the agents of a recording (all, or ``agents``); raises ValueError for one it lacks."""
    calls, weights = read_recording(path)
    wanted = sorted(calls) if not agents else list(agents)
    absent = [a for a in wanted if a not in calls]
    if absent:
        raise ValueError(f"{path} holds no inputs of agent(s) {absent}; it has {sorted(calls)}")
    return [replay_agent(a, calls[a], weights) for a in wanted]
