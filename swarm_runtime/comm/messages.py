"""Typed wire messages: pydantic models, msgpack on the wire, a protocol version.

Every received payload goes through :func:`decode`, which drops (and names the
reason for) anything oversized, not msgpack, of another version or type, not
matching the model, or carrying NaN/inf; array payloads are then checked for
shape by the receiver. Nothing a peer sends can crash a process.

Arrays travel as raw little-endian float64 bytes (exact, and ~50× faster than
lists of floats); their shapes are implied by the model file both ends load.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, ValidationError

from swarm_runtime.config import FrozenModel

PROTOCOL_VERSION = 3
MAX_MESSAGE_BYTES = 1 << 20

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class Message(FrozenModel):
    """Base of every wire message."""

    TYPE: ClassVar[str]
    v: Literal[3] = Field(default=3, description="Protocol version (PROTOCOL_VERSION).")


class ObservationMsg(Message):
    """Simulation server → agent, once per step: what the robot senses and who it hears."""

    TYPE: ClassVar[str] = "obs"
    episode: int = Field(default=0, ge=0, description="Episode the step belongs to (RESET).")
    step: int = Field(ge=0, description="Step index t.")
    features: list[FiniteFloat] = Field(description="The agent's local input features w_i(t).")
    neighbours: list[Annotated[int, Field(ge=0)]] = Field(description="Agents within range R at step t.")
    distances: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] = Field(
        description="Distance to each neighbour [m], for distance-dependent packet loss."
    )
    sent_at: FiniteFloat = Field(description="Sender's wall clock (time.time()) when sent.")


class AggregateMsg(Message):
    """Agent → neighbours, once per step: taps 0..K−1 of every filter input from step t−1."""

    TYPE: ClassVar[str] = "agg"
    episode: int = Field(default=0, ge=0, description="Episode the step belongs to.")
    step: int = Field(ge=0, description="Step t at which the receiver combines these.")
    sender: int = Field(ge=0, description="Sending agent.")
    degree: int = Field(
        ge=0,
        description="The sender's degree: at step t when the support needs it (symmetric normalized "
        "Laplacian), else the latest it knew when sending (informational).",
    )
    taps: list[bytes] = Field(description="One float64 array (K, width) per filter input, as raw bytes.")
    sent_at: FiniteFloat = Field(description="Sender's wall clock when sent.")


class ActionMsg(Message):
    """Agent → simulation server, once per step."""

    TYPE: ClassVar[str] = "act"
    episode: int = Field(default=0, ge=0, description="Episode the step belongs to.")
    step: int = Field(ge=0, description="Step the action is for.")
    agent: int = Field(ge=0, description="Acting agent.")
    action: list[FiniteFloat] = Field(description="Control u_i(t).")
    token: str = Field(
        default="",
        max_length=32,
        description="The agent's secret of this episode (sent once, in its ack): the sim takes "
        "actions only with it.",
    )
    heard: int = Field(ge=0, description="Neighbour aggregates combined this step.")
    expected: int = Field(ge=0, description="Neighbours listed by the observation.")
    ages: list[Annotated[int, Field(ge=-1)]] = Field(
        description="Per listed neighbour (observation order): age in steps of the aggregate combined, "
        "−1 when none was usable (comm/links.py)."
    )


class StopMsg(Message):
    """Ends a run: every process that receives it finishes and exits."""

    TYPE: ClassVar[str] = "stop"
    reason: str = Field(max_length=200, description="Why the run stops.")
    nonce: str | None = Field(
        default=None,
        max_length=32,
        description="The episode's nonce (from its RESET): after a RESET an agent obeys only a "
        "STOP that carries it.",
    )


class ReportMsg(Message):
    """An agent's message statistics for one episode, sent at its end (END or STOP)."""

    TYPE: ClassVar[str] = "report"
    episode: int = Field(default=0, ge=0, description="Episode the statistics are of.")
    agent: int = Field(ge=0)
    counters: dict[str, int] = Field(
        description="Counts of received, dropped, late, missed, invalid … messages."
    )
    latency_ms: list[FiniteFloat] = Field(description="Sampled one-way latencies of aggregates heard [ms].")


class ResetMsg(Message):
    """Simulation server → agents: episode ``episode`` starts; reset the GGNN state, load these weights.

    Agents ``0 … config.agents − 1`` take part; an agent with a higher id (a worker sized for
    larger teams) sits the episode out. A RESET for the episode an agent is already in is a
    no-op (the sim repeats it for an agent that rejoins).
    """

    TYPE: ClassVar[str] = "reset"
    episode: int = Field(ge=0, description="Episode number, increasing within a process's life.")
    config: dict[str, Any] = Field(description="The episode's RunConfig (its JSON fields).")
    weights_version: int = Field(ge=0, description="Version of the weights to run.")
    weights_sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="SHA-256 of the safetensors bytes.")
    nonce: str = Field(
        pattern=r"^[0-9a-f]{32}$", description="The episode's random nonce; END and STOP must carry it."
    )
    step: int = Field(
        default=0, ge=0, description="With ``rejoining``: the first step those agents are sent."
    )
    rejoining: list[Annotated[int, Field(ge=0)]] = Field(
        default_factory=list,
        description="Agents already in the episode that may resume at ``step`` (they missed steps).",
    )


class EpisodeAckMsg(Message):
    """Agent → simulation server: ready for ``episode`` with these weights, or refusing them."""

    TYPE: ClassVar[str] = "ack"
    episode: int = Field(ge=0)
    agent: int = Field(ge=0)
    weights_version: int = Field(ge=0, description="The version now loaded.")
    weights_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    diss: bool = Field(description="Whether the agent's own certificate check found the model δISS.")
    diss_values: list[FiniteFloat] = Field(description="𝒜_δ per GGNN layer, as the agent computed it.")
    refused: str | None = Field(
        default=None, max_length=300, description="Why the agent will not run these weights (None: runs)."
    )
    token: str = Field(
        pattern=r"^[0-9a-f]{32}$", description="The agent's random secret for this episode's actions."
    )


class EpisodeEndMsg(Message):
    """Simulation server → agents: ``episode`` is over; report and wait for the next RESET."""

    TYPE: ClassVar[str] = "end"
    episode: int = Field(ge=0)
    nonce: str = Field(pattern=r"^[0-9a-f]{32}$", description="The episode's nonce, as in its RESET.")


CHUNK_BYTES = 256 * 1024
"""Payload bytes per :class:`ChunkMsg`, well under :data:`MAX_MESSAGE_BYTES`."""


class ChunkMsg(Message):
    """One piece of a blob too large for one message (weights, a trajectory), with the whole's hash."""

    TYPE: ClassVar[str] = "chunk"
    blob: str = Field(max_length=120, description="What the blob is (a weights version, a job attempt).")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="SHA-256 of the whole blob.")
    index: int = Field(ge=0)
    total: int = Field(ge=1, le=4096, description="Number of chunks in the blob.")
    data: bytes = Field(max_length=CHUNK_BYTES)


class JobMsg(Message):
    """Coordinator → worker: run one episode and send back its trajectory."""

    TYPE: ClassVar[str] = "job"
    job: str = Field(max_length=120, description="Job id, unique within a training (e.g. r3-g0-b7).")
    attempt: int = Field(ge=0, description="How many times the job was handed out before.")
    config: dict[str, Any] = Field(description="The episode's RunConfig (its JSON fields).")
    initial_state: bytes = Field(description="An .npz of the world state to start from (batch 1).")
    weights_version: int = Field(ge=0)
    weights_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class WorkerInfoMsg(Message):
    """A worker's answer to the coordinator's query: what it can run."""

    TYPE: ClassVar[str] = "worker_info"
    worker: str = Field(max_length=64)
    agents_max: int = Field(ge=1, description="Largest team the worker runs (its agent processes).")
    host: str = Field(max_length=200, description="Host name, for the coordinator's log.")
    pid: int = Field(ge=0, description="Process id of the worker's simulation server.")


class JobFailedMsg(Message):
    """Worker → coordinator: a job could not be run (the reason is for the log)."""

    TYPE: ClassVar[str] = "job_failed"
    job: str = Field(max_length=120)
    attempt: int = Field(ge=0)
    reason: str = Field(max_length=300)


MessageT = TypeVar("MessageT", bound=Message)


class DecodeError(ValueError):
    """A payload was rejected; ``reason`` is a short counter name."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encode(message: Message) -> bytes:
    """msgpack of the model's fields plus its type tag."""
    return msgpack.packb({"type": message.TYPE, **message.model_dump()}, use_bin_type=True)


def encode_fields(kind: type[Message], **fields: Any) -> bytes:
    """:func:`encode` of ``kind(**fields)`` for per-step traffic, without validating on send.

    The fields are the model's own (a misspelt or missing one raises), and the receiver's
    :func:`decode` validates everything, as it must for any peer. Skipping the sender's
    copy of that work matters at hundreds of messages per step on two cores.
    """
    known = kind.model_fields.keys() - {"v"}
    required = {name for name in known if kind.model_fields[name].is_required()}
    if not required <= set(fields) <= known:
        raise TypeError(
            f"{kind.__name__} fields {sorted(known)} (required {sorted(required)}), got {sorted(fields)}"
        )
    defaults = {name: kind.model_fields[name].default for name in known - set(fields)}
    ordered = {
        name: fields[name] if name in fields else defaults[name] for name in kind.model_fields if name != "v"
    }
    return msgpack.packb({"type": kind.TYPE, "v": PROTOCOL_VERSION, **ordered}, use_bin_type=True)


def decode(payload: bytes, expected: type[MessageT]) -> MessageT:
    """Validate ``payload`` as ``expected``; raises :class:`DecodeError` on anything wrong."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise DecodeError("oversized", f"{len(payload)} bytes")
    try:
        raw: Any = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many unrelated types on garbage
        raise DecodeError("not_msgpack", type(exc).__name__) from None
    if not isinstance(raw, dict):
        raise DecodeError("not_a_map")
    if raw.get("v") != PROTOCOL_VERSION:
        raise DecodeError("wrong_version", repr(raw.get("v"))[:40])
    if raw.pop("type", None) != expected.TYPE:
        raise DecodeError("wrong_type")
    try:
        return expected.model_validate(raw)
    except ValidationError as exc:
        raise DecodeError("invalid_fields", str(exc.errors()[0]["loc"])) from None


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
