"""Typed wire messages: msgspec structs, msgpack on the wire, a protocol version.

Every received payload goes through :func:`decode`, which drops (and names the
reason for) anything oversized, not msgpack, of another version or type, not
matching the struct, or carrying NaN/inf; array payloads are then checked for
shape by the receiver. Nothing a peer sends can crash a process.

msgspec rather than pydantic (which the configs use): the agent and the sim decode hundreds
of messages per step, and msgspec validates in C with the same constraints (bounds, lengths,
patterns, unknown fields refused); it also imports in a fraction of the time.

Arrays travel as raw little-endian float64 bytes (exact, and ~50× faster than
lists of floats); their shapes are implied by the model file both ends load.
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgspec
import numpy as np
from msgspec import Meta
from numpy.typing import NDArray

PROTOCOL_VERSION = 9
MAX_MESSAGE_BYTES = 1 << 20

FiniteFloat = Annotated[float, Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
"""A float that is not NaN or ±inf (the bounds exclude both, checked in C)."""
NonNegative = Annotated[int, Meta(ge=0)]
SHA256 = Annotated[str, Meta(pattern=r"^[0-9a-f]{64}$")]
NONCE = Annotated[str, Meta(pattern=r"^[0-9a-f]{32}$")]
Count = Annotated[int, Meta(ge=0, le=2**53)]
"""A message counter: what JSON holds exactly."""
LatencyMs = Annotated[float, Meta(ge=-1e9, le=1e9)]
"""A one-way latency [ms]; negative between hosts whose clocks differ, never beyond ±11 days."""


Str32 = Annotated[str, Meta(max_length=32)]
Str64 = Annotated[str, Meta(max_length=64)]
Str120 = Annotated[str, Meta(max_length=120)]
Str200 = Annotated[str, Meta(max_length=200)]
Str300 = Annotated[str, Meta(max_length=300)]


class Message(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="type"):
    """Base of every wire message; its ``type`` tag on the wire is the subclass's ``TYPE``.

    A payload must carry the tag of the struct it is decoded as. ``v`` defaults to this
    version: every version so far sends it, and one that sends another is refused.
    """

    TYPE: ClassVar[str]
    v: Literal[9] = 9
    """Protocol version (PROTOCOL_VERSION)."""


class ObservationMsg(Message, tag="obs", frozen=True):
    """Simulation server → agent, once per step: what the robot senses and who it hears."""

    step: NonNegative
    """Step index t."""
    features: list[FiniteFloat]
    """The agent's local input features w_i(t)."""
    neighbours: list[NonNegative]
    """Agents within range R at step t."""
    distances: list[Annotated[float, Meta(ge=0, le=sys.float_info.max)]]
    """Distance to each neighbour [m], for distance-dependent packet loss."""
    sent_at: FiniteFloat
    """Sender's wall clock (time.time()) when sent."""
    episode: NonNegative = 0
    """Episode the step belongs to (RESET)."""
    nonce: Str32 = ""
    """The episode's nonce (its RESET's): an observation of another run or episode is refused."""
    candidates: list[NonNegative] | None = None
    """Addressed routing: every agent that can be a neighbour at t + 1 (within R plus both agents'
    reach in one step), those the aggregate for t + 1 goes to; None under broadcast routing."""


class AggregateMsg(Message, tag="agg", frozen=True):
    """Agent → neighbours, once per step: taps 0..K−1 of every filter input from step t−1."""

    step: NonNegative
    """Step t at which the receiver combines these."""
    sender: NonNegative
    """Sending agent."""
    degree: NonNegative
    """The sender's degree: at step t when the support needs it (symmetric normalized
    Laplacian), else the latest it knew when sending (informational)."""
    taps: list[bytes]
    """One float64 array (K, width) per filter input, as raw bytes."""
    sent_at: FiniteFloat
    """Sender's wall clock when sent."""
    episode: NonNegative = 0
    """Episode the step belongs to."""


class ActionMsg(Message, tag="act", frozen=True):
    """Agent → simulation server, once per step."""

    step: NonNegative
    """Step the action is for."""
    agent: NonNegative
    """Acting agent."""
    action: list[FiniteFloat]
    """Control u_i(t)."""
    heard: NonNegative
    """Neighbour aggregates combined this step."""
    expected: NonNegative
    """Neighbours listed by the observation."""
    ages: list[Annotated[int, Meta(ge=-1)]]
    """Per listed neighbour (observation order): age in steps of the aggregate combined, −1 when
    none was usable (comm/links.py)."""
    token: Str32 = ""
    """The agent's secret of this episode (sent once, in its ack): the sim takes actions only with it."""
    episode: NonNegative = 0
    """Episode the step belongs to."""
    probe_gap: Annotated[float, Meta(ge=0, le=sys.float_info.max)] | None = None
    """With ``--probe``: ‖x(t) − x′(t)‖∞ over layers between the agent's GGNN state and its shadow's
    (the same inputs from another initial state) after this step; None without a probe."""


class StopMsg(Message, tag="stop", frozen=True):
    """Ends a run: every process that receives it finishes and exits."""

    reason: Str200
    """Why the run stops."""
    nonce: Str32 | None = None
    """The episode's nonce (from its RESET): after a RESET an agent obeys only a STOP that carries it."""


class ReportMsg(Message, tag="report", frozen=True):
    """An agent's message statistics for one episode, sent at its end (END or STOP)."""

    agent: NonNegative
    counters: Annotated[dict[Str64, Count], Meta(max_length=512)]
    """Counts of received, dropped, late, missed, invalid … messages."""
    latency_ms: Annotated[list[LatencyMs], Meta(max_length=10_000)]
    """Sampled one-way latencies of aggregates heard [ms]."""
    episode: NonNegative = 0
    """Episode the statistics are of."""
    nonce: Str32 = ""
    """That episode's nonce (empty: the agent was never RESET)."""
    diss_values: list[FiniteFloat] = msgspec.field(default_factory=list)
    """𝒜_δ per layer of the weights the agent ran the episode with, as it computed them when it
    loaded them (empty: it ran none)."""
    weights_sha256: Str64 = ""
    """Those weights' digest."""


class ResetMsg(Message, tag="reset", frozen=True):
    """Simulation server → agents: episode ``episode`` starts; reset the GGNN state, load these weights.

    Agents ``0 … config.agents − 1`` take part; an agent with a higher id (a worker sized for
    larger teams) sits the episode out. A RESET for the episode an agent is already in is a
    no-op (the sim repeats it for an agent that rejoins).
    """

    episode: NonNegative
    """Episode number, increasing within a process's life."""
    config: dict[str, Any]
    """The episode's RunConfig (its JSON fields)."""
    weights_version: NonNegative
    """Version of the weights to run."""
    weights_sha256: SHA256
    """SHA-256 of the safetensors bytes."""
    nonce: NONCE
    """The episode's random nonce; END and STOP must carry it."""
    step: NonNegative = 0
    """With ``rejoining``: the first step those agents are sent."""
    rejoining: list[NonNegative] = msgspec.field(default_factory=list)
    """Agents already in the episode that may resume at ``step`` (they missed steps)."""
    receivers: list[list[NonNegative]] | None = None
    """Addressed routing, at an episode's start: per agent, the candidates that the observation of
    step 0 will name, so that each agent declares its publishers to them before the first step
    rather than all at once inside it; None under broadcast routing."""


class EpisodeAckMsg(Message, tag="ack", frozen=True):
    """Agent → simulation server: ready for ``episode`` with these weights, or refusing them."""

    episode: NonNegative
    agent: NonNegative
    weights_version: NonNegative
    """The version now loaded."""
    weights_sha256: SHA256
    diss: bool
    """Whether the agent's own certificate check found the model δISS (by either bound)."""
    diss_values: list[FiniteFloat]
    """𝒜_δ per GGNN layer by the standard bound, as the agent computed it."""
    token: NONCE
    """The agent's random secret for this episode's actions."""
    nonce: NONCE
    """The nonce of the RESET this answers: the sim takes no ack for a RESET it did not send."""
    refused: Str300 | None = None
    """Why the agent will not run these weights (None: runs)."""
    diss_tight_values: list[FiniteFloat] = msgspec.field(default_factory=list)
    """𝒜_δ per GGNN layer by the per-tap, per-feature bound (``diss`` holds when either is below 1
    in every layer)."""
    conflict: bool = False
    """The agent was sent two different RESETs for this episode (one is forged, or two sims share
    the run id): it runs neither, and the sim ends the run (exit code 9)."""


class EpisodeEndMsg(Message, tag="end", frozen=True):
    """Simulation server → agents: ``episode`` is over; report and wait for the next RESET."""

    episode: NonNegative
    nonce: NONCE
    """The episode's nonce, as in its RESET."""


CHUNK_BYTES = 256 * 1024
"""Payload bytes per :class:`ChunkMsg`, well under :data:`MAX_MESSAGE_BYTES`."""


class ChunkMsg(Message, tag="chunk", frozen=True):
    """One piece of a blob too large for one message (weights, a trajectory), with the whole's hash."""

    blob: Str120
    """What the blob is (a weights version, a job attempt)."""
    sha256: SHA256
    """SHA-256 of the whole blob."""
    index: NonNegative
    total: Annotated[int, Meta(ge=1, le=4096)]
    """Number of chunks in the blob."""
    data: Annotated[bytes, Meta(max_length=CHUNK_BYTES)]


class JobMsg(Message, tag="job", frozen=True):
    """Coordinator → worker: run one episode and send back its trajectory."""

    job: Str120
    """Job id, unique within a training (e.g. r3-g0-b7)."""
    attempt: NonNegative
    """How many times the job was handed out before."""
    config: dict[str, Any]
    """The episode's RunConfig (its JSON fields)."""
    initial_state: bytes
    """An .npz of the world state to start from (batch 1)."""
    weights_version: NonNegative
    weights_sha256: SHA256


class WorkerInfoMsg(Message, tag="worker_info", frozen=True):
    """A worker's answer to the coordinator's query: what it can run."""

    worker: Str64
    nonce: Str32
    """The nonce the coordinator's query carried: a recorded answer replayed to a later query
    (a worker that has gone, a coordinator run again) registers nothing."""
    agents_max: Annotated[int, Meta(ge=1, le=4096)]
    """Largest team the worker runs (its agent processes; at most as many as a broadcast tags)."""
    host: Str200
    """Host name, for the coordinator's log."""
    pid: NonNegative
    """Process id of the worker's simulation server (of the worker itself, for a compute worker)."""
    kind: Literal["swarm", "compute"] = "swarm"
    """What it runs: a swarm's episodes (a sim and its agents) or computations only (no agents)."""


class JobFailedMsg(Message, tag="job_failed", frozen=True):
    """Worker → coordinator: a job could not be run (the reason is for the log)."""

    job: Str120
    attempt: NonNegative
    reason: Str300


class HostInfoMsg(Message, tag="host_info", frozen=True):
    """A host daemon's answer to the launcher's query (sealed with the host's key)."""

    host: Str64
    nonce: Str32
    """What the next launch must carry: a recorded launch replayed later is refused."""
    machine: Str200
    """The machine's host name, for the launcher's log."""
    pid: NonNegative


class HostLaunchMsg(Message, tag="host_launch", frozen=True):
    """Launcher → host daemon: start these processes (sealed with the host's key): a run's sim
    and agents (``config`` and ``model_sha256``), or a coordinator's workers (``workers``)."""

    launch: Str64
    """The launch's id (the run id, or the coordinator's): the keys of its model, result and events."""
    nonce: Str32
    """The nonce of the daemon's info answer."""
    secrets: bytes
    """The processes' message keys, encrypted for this host (comm/auth.py ``Key.encrypt``)."""
    config: dict[str, Any] | None = None
    """A run's RunConfig (its JSON fields); ``model`` is replaced by the host's copy."""
    model_sha256: SHA256 | None = None
    sim: bool = False
    """Start the simulation server here."""
    agents: list[Annotated[int, Meta(ge=0, le=4095)]] = []
    """The agents to start here."""
    workers: list[Str64] = []
    """Instead of a run: the ids of the coordinator workers (``swarm worker``) to start here; they
    join the coordinator of run ``launch`` on the daemon's router."""
    compute: bool = False
    """The workers are compute workers (``swarm worker --compute``)."""
    agents_max: Annotated[int, Meta(ge=0, le=4095)] = 0
    """A swarm worker's agent processes (the largest team of the coordinator's jobs)."""

    def __post_init__(self) -> None:
        if self.workers:
            if self.config is not None or self.model_sha256 is not None or self.sim or self.agents:
                raise ValueError("a launch of workers starts no sim or agent and carries no run")
            if not self.compute and self.agents_max < 1:
                raise ValueError("a swarm worker runs at least one agent (agents_max)")
        elif self.config is None or self.model_sha256 is None:
            raise ValueError("a launch of a run carries its config and its model's hash")


class HostStopMsg(Message, tag="host_stop", frozen=True):
    """Launcher → host daemon: end the launch's processes (STOP, SIGTERM, SIGKILL)."""

    launch: Str64
    nonce: Str32
    reason: Str300


class HostEventMsg(Message, tag="host_event", frozen=True):
    """Host daemon → launcher: one of its launch's process events (sealed with the host's key)."""

    launch: Str64
    nonce: Str32
    """The launch's nonce: an event of another launch is refused."""
    seq: NonNegative
    """Events of one launch are numbered: a replayed or reordered one is refused."""
    process: Str32
    """``sim``, ``agent 3``, or ``host`` (the daemon itself)."""
    kind: Literal["started", "log", "exit", "done"]
    """``done``: every process of the launch has ended (``result_sha256``: the run folder's zip,
    from the sim's host)."""
    code: int | None = None
    """``exit``: the process's exit code (exit_codes.py)."""
    line: Annotated[str, Meta(max_length=1000)] = ""
    result_sha256: SHA256 | None = None


for _kind in Message.__subclasses__():
    _kind.TYPE = str(_kind.__struct_config__.tag)


class _NoMessage(Message, tag="\x00", frozen=True):
    """Never sent: decoding as (``kind`` | this) makes the ``type`` tag required on the wire."""


MessageT = TypeVar("MessageT", bound=Message)


class DecodeError(ValueError):
    """A payload was rejected; ``reason`` is a short counter name."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type[Message], Any] = {}


def _decoder(kind: type[Message]) -> Any:
    found = _DECODERS.get(kind)
    if found is None:
        found = _DECODERS[kind] = msgspec.msgpack.Decoder(kind | _NoMessage)
    return found


def encode(message: Message) -> bytes:
    """msgpack of the message's fields plus its type tag, checked as a receiver would check it
    (control messages are few; a sender's mistake shows here, not as a peer's counter)."""
    payload = _ENCODER.encode(message)
    decode(payload, type(message))
    return payload


def encode_fields(kind: type[Message], **fields: Any) -> bytes:
    """:func:`encode` of ``kind(**fields)`` for per-step traffic, without validating on send.

    The fields are the struct's own (a misspelt or missing one raises), and the receiver's
    :func:`decode` validates everything, as it must for any peer. Skipping the sender's
    copy of that work matters at hundreds of messages per step on two cores.
    """
    try:
        message = kind(**fields)
    except TypeError as exc:
        raise TypeError(f"{kind.__name__} fields {sorted(kind.__struct_fields__)}: {exc}") from None
    return _ENCODER.encode(message)


def decode(payload: bytes, expected: type[MessageT]) -> MessageT:
    """Validate ``payload`` as ``expected``; raises :class:`DecodeError` on anything wrong."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise DecodeError("oversized", f"{len(payload)} bytes")
    try:
        message = _decoder(expected).decode(payload)
    except Exception:  # msgspec's own errors, or whatever else garbage provokes (nesting depth)
        raise _reason(payload, expected) from None  # the rare bad payload: why, the slower way
    if not isinstance(message, expected):
        raise DecodeError("wrong_type")
    return message


def _reason(payload: bytes, expected: type[Message]) -> DecodeError:
    """Why ``payload`` is not a valid ``expected`` (the checks in the order a reader would make them)."""
    try:
        raw: Any = msgspec.msgpack.decode(payload)
    except Exception as exc:  # any failure to parse is one reason
        return DecodeError("not_msgpack", type(exc).__name__)
    if not isinstance(raw, dict):
        return DecodeError("not_a_map")
    if raw.get("v") != PROTOCOL_VERSION:
        return DecodeError("wrong_version", repr(raw.get("v"))[:40])
    if raw.get("type") != expected.TYPE:
        return DecodeError("wrong_type")
    try:
        msgspec.convert(raw, expected)
    except msgspec.ValidationError as exc:
        where = str(exc).rsplit(" - at ", 1)
        return DecodeError("invalid_fields", where[-1] if len(where) == 2 else str(exc)[:80])
    return DecodeError("invalid_fields", "not as msgpack of this struct")


def array_to_bytes(array: NDArray[np.float64]) -> bytes:
    """Raw little-endian float64 bytes."""
    return np.ascontiguousarray(array, dtype="<f8").tobytes()


def bytes_to_array(blob: bytes, shape: tuple[int, ...]) -> NDArray[np.float64]:
    """Inverse of :func:`array_to_bytes`; raises :class:`DecodeError` on wrong size or NaN/inf."""
    expected = 8 * math.prod(shape)
    if len(blob) != expected:
        raise DecodeError("wrong_shape", f"{len(blob)} bytes for shape {shape}")
    array = np.frombuffer(blob, dtype="<f8").reshape(shape).astype(np.float64)
    if not np.all(np.isfinite(array)):
        raise DecodeError("not_finite")
    return array


class MessageCounters:
    """Named counters of a process's traffic (received, dropped by reason, late, missed …)."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()

    def add(self, name: str, amount: int = 1) -> None:
        self.counts[name] += amount

    def invalid(self, error: DecodeError) -> None:
        self.counts["invalid"] += 1
        self.counts[f"invalid_{error.reason}"] += 1

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))
