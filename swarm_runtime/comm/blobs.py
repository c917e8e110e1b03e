"""Blobs larger than one message (model weights, trajectories): chunked, hashed, reassembled.

A blob travels as :class:`~swarm_runtime.comm.messages.ChunkMsg` pieces that each carry the
SHA-256 of the whole; :class:`Assembler` (no network, unit-tested) keeps the pieces of each
blob until all are in and the hash matches, and rejects and counts anything else. Served
blobs (weights) are pulled with a Zenoh query, so a process that joins late or reconnects
gets them without the publisher repeating anything; pushed blobs (results) are put.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import zenoh

from swarm_runtime.comm.messages import CHUNK_BYTES, ChunkMsg, DecodeError, MessageCounters, decode, encode


def sha256(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


def chunk_payloads(blob_id: str, blob: bytes) -> list[bytes]:
    """The encoded chunks of ``blob`` (at least one, also for an empty blob)."""
    digest = sha256(blob)
    pieces = [blob[i : i + CHUNK_BYTES] for i in range(0, len(blob), CHUNK_BYTES)] or [b""]
    return [
        encode(ChunkMsg(blob=blob_id, sha256=digest, index=i, total=len(pieces), data=piece))
        for i, piece in enumerate(pieces)
    ]


@dataclass
class _Partial:
    sha256: str
    total: int
    pieces: dict[int, bytes] = field(default_factory=dict)


class Assembler:
    """Collects chunks; :meth:`add` returns ``(blob_id, bytes)`` once a blob is whole and verified.

    Chunks of one blob must agree on hash and count; a repeated index is ignored; a blob whose
    bytes do not hash to the announced value is dropped whole (``blobs_corrupt``). At most
    ``max_open`` blobs are kept half-assembled (the oldest goes first), so a sender that never
    finishes cannot fill memory.
    """

    def __init__(self, counters: MessageCounters | None = None, max_open: int = 16) -> None:
        self.counters = counters or MessageCounters()
        self.max_open = max_open
        self._open: dict[str, _Partial] = {}

    def add(self, payload: bytes) -> tuple[str, bytes] | None:
        try:
            chunk = decode(payload, ChunkMsg)
            if chunk.index >= chunk.total:
                raise DecodeError("invalid_fields", "index")
        except DecodeError as exc:
            self.counters.invalid(exc)
            return None
        partial = self._open.get(chunk.blob)
        if partial is not None and (partial.sha256, partial.total) != (chunk.sha256, chunk.total):
            # another version of the same blob id: the newer one replaces what was kept
            self.counters.add("chunks_superseded", len(partial.pieces))
            partial = None
        if partial is None:
            partial = self._open[chunk.blob] = _Partial(chunk.sha256, chunk.total)
            while len(self._open) > self.max_open:
                oldest = next(iter(self._open))
                self.counters.add("blobs_abandoned")
                del self._open[oldest]
        if chunk.index in partial.pieces:
            self.counters.add("chunks_repeated")
            return None
        partial.pieces[chunk.index] = chunk.data
        if len(partial.pieces) < partial.total:
            return None
        del self._open[chunk.blob]
        blob = b"".join(partial.pieces[i] for i in range(partial.total))
        if sha256(blob) != partial.sha256:
            self.counters.add("blobs_corrupt")
            return None
        return chunk.blob, blob

    def forget(self, blob_id: str) -> None:
        self._open.pop(blob_id, None)


class BlobServer:
    """Answers queries on ``key`` with the chunks of one blob (weights of one version)."""

    def __init__(self, session: zenoh.Session, key: str, blob_id: str, blob: bytes) -> None:
        self.key = key
        self._payloads = chunk_payloads(blob_id, blob)
        self._queryable = session.declare_queryable(f"{key}/*", self._answer)

    def _answer(self, query: zenoh.Query) -> None:
        for i, payload in enumerate(self._payloads):
            # one reply key per chunk: replies to one key would be consolidated to the last
            query.reply(f"{self.key}/{i}", payload)

    def close(self) -> None:
        self._queryable.undeclare()


class BlobUnavailable(RuntimeError):
    """Nobody answered a blob query with a whole, verified blob in time."""


def fetch_blob(session: zenoh.Session, key: str, blob_id: str, digest: str, timeout: float) -> bytes:
    """Query ``key`` for the chunks of ``blob_id`` and return it once whole with hash ``digest``."""
    deadline = time.monotonic() + timeout
    while True:
        assembler = Assembler()
        replies = session.get(
            f"{key}/*",
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=max(0.1, deadline - time.monotonic()),
        )
        for reply in replies:
            if reply.ok is None:
                continue
            whole = assembler.add(reply.ok.payload.to_bytes())
            if whole is not None and whole[0] == blob_id and sha256(whole[1]) == digest:
                return whole[1]
        if time.monotonic() >= deadline:
            raise BlobUnavailable(f"no whole copy of {blob_id} (sha256 {digest[:12]}…) on {key}")
        time.sleep(0.1)  # the server may not have declared its queryable yet
