"""Chunked blobs: split under the message cap, reassembled only whole and with the right hash."""

from __future__ import annotations

import os

import msgspec

from swarm_runtime.comm.blobs import Assembler, chunk_payloads, sha256
from swarm_runtime.comm.messages import CHUNK_BYTES, MAX_MESSAGE_BYTES, ChunkMsg, decode, encode


def test_a_blob_is_split_under_the_cap_and_comes_back_whole_in_any_order() -> None:
    blob = os.urandom(2 * CHUNK_BYTES + 17)
    payloads = chunk_payloads("w-3", blob)
    assert len(payloads) == 3 and all(len(p) < MAX_MESSAGE_BYTES for p in payloads)
    assembler = Assembler()
    assert assembler.add(payloads[2]) is None
    assert assembler.add(payloads[0]) is None
    assert assembler.add(payloads[0]) is None and assembler.counters.counts["chunks_repeated"] == 1
    assert assembler.add(payloads[1]) == ("w-3", blob)


def test_an_empty_blob_is_one_chunk() -> None:
    (payload,) = chunk_payloads("empty", b"")
    assert Assembler().add(payload) == ("empty", b"")


def test_a_corrupted_chunk_drops_the_blob() -> None:
    blob = os.urandom(CHUNK_BYTES + 1)
    first, second = chunk_payloads("b", blob)
    chunk = decode(second, ChunkMsg)
    # every byte flipped: a fixed filler equals the random original one time in 256 (it did once)
    forged = encode(msgspec.structs.replace(chunk, data=bytes(b ^ 0xFF for b in chunk.data)))
    assembler = Assembler()
    assembler.add(first)
    assert assembler.add(forged) is None
    assert assembler.counters.counts["blobs_corrupt"] == 1


def test_a_new_version_under_the_same_id_replaces_the_half_received_one() -> None:
    old, new = os.urandom(CHUNK_BYTES + 5), os.urandom(CHUNK_BYTES + 9)
    old_chunks, new_chunks = chunk_payloads("job#0", old), chunk_payloads("job#0", new)
    assembler = Assembler()
    assembler.add(old_chunks[0])
    assert assembler.add(new_chunks[0]) is None
    assert assembler.counters.counts["chunks_superseded"] == 1
    assert assembler.add(new_chunks[1]) == ("job#0", new)


def test_garbage_and_out_of_range_indices_are_counted_invalid() -> None:
    assembler = Assembler()
    assert assembler.add(b"\x00garbage") is None
    bad = encode(ChunkMsg(blob="b", sha256=sha256(b"x"), index=0, total=1, data=b"x"))
    bad = bad.replace(b"\xa5index\x00", b"\xa5index\x05")  # index 5 of 1
    assert assembler.add(bad) is None
    assert assembler.counters.counts["invalid"] == 2


def test_senders_that_never_finish_cannot_fill_memory() -> None:
    assembler = Assembler(max_open=2)
    for i in range(5):
        assembler.add(chunk_payloads(f"b{i}", os.urandom(CHUNK_BYTES + 1))[0])
    assert len(assembler._open) == 2 and assembler.counters.counts["blobs_abandoned"] == 3


def test_a_models_fingerprint_is_its_content_not_its_file_bytes() -> None:
    from swarm_runtime.model.weights import random_weights, weights_from_bytes
    from swarm_runtime.tasks.flocking import paper_architecture

    weights = random_weights(paper_architecture(), seed=0)
    copies = [weights_from_bytes(weights.to_bytes(), "copy") for _ in range(4)]
    assert {c.fingerprint() for c in copies} == {weights.fingerprint()}
    other = random_weights(paper_architecture(), seed=1)
    assert other.fingerprint() != weights.fingerprint()
