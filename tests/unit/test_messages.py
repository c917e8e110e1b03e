"""Wire messages, keys and link impairment (no network)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from swarm_runtime.comm.impairment import ImpairmentConfig, LinkImpairment, uniform
from swarm_runtime.comm.keys import RunKeys, check_run_id
from swarm_runtime.comm.messages import (
    MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    ActionMsg,
    AggregateMsg,
    DecodeError,
    ObservationMsg,
    StopMsg,
    array_to_bytes,
    bytes_to_array,
    decode,
    encode,
)


def obs(**changes: object) -> ObservationMsg:
    fields = {
        "step": 3,
        "features": [0.5] * 10,
        "neighbours": [1, 2],
        "distances": [0.5, 1.5],
        "sent_at": 1.0,
    }
    return ObservationMsg(**{**fields, **changes})


def test_round_trip_keeps_every_field() -> None:
    taps = np.arange(6.0).reshape(2, 3)
    msg = AggregateMsg(step=7, sender=2, degree=3, taps=[array_to_bytes(taps)], sent_at=2.5)
    back = decode(encode(msg), AggregateMsg)
    assert back == msg
    np.testing.assert_array_equal(bytes_to_array(back.taps[0], (2, 3)), taps)
    assert decode(encode(obs()), ObservationMsg) == obs()


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1\xc1\xc1", "not_msgpack"),
        (b"\x91" * 100_000 + b"\xc0", "not_msgpack"),  # nested past any parser's depth
        (msgpack.packb([1, 2, 3]), "not_a_map"),
        (msgpack.packb({"type": "obs", "v": PROTOCOL_VERSION + 1}), "wrong_version"),
        (msgpack.packb({"type": "obs", "v": PROTOCOL_VERSION - 1}), "wrong_version"),
        (msgpack.packb({"type": "act", "v": PROTOCOL_VERSION}), "wrong_type"),
        (msgpack.packb({"type": "obs", "v": PROTOCOL_VERSION, "step": 1}), "invalid_fields"),
        (encode(obs()).replace(b"sent_at", b"sent_xx"), "invalid_fields"),
        (b"\x00" * (MAX_MESSAGE_BYTES + 1), "oversized"),
    ],
)
def test_malformed_payloads_are_rejected_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(DecodeError) as info:
        decode(payload, ObservationMsg)
    assert info.value.reason == reason


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_numbers_are_rejected(bad: float) -> None:
    raw = msgpack.unpackb(encode(obs()))
    raw["features"][4] = bad
    with pytest.raises(DecodeError, match="invalid_fields"):
        decode(msgpack.packb(raw), ObservationMsg)
    with pytest.raises(DecodeError, match="not_finite"):
        bytes_to_array(array_to_bytes(np.array([1.0, bad])), (2,))


def test_wrong_array_size_is_rejected() -> None:
    with pytest.raises(DecodeError, match="wrong_shape"):
        bytes_to_array(array_to_bytes(np.zeros(5)), (2, 3))


def test_unknown_fields_and_negative_steps_are_rejected() -> None:
    action = ActionMsg(step=1, agent=0, action=[0.0, 1.0], heard=1, expected=1, ages=[0])
    raw = msgpack.unpackb(encode(action))
    with pytest.raises(DecodeError):
        decode(msgpack.packb({**raw, "extra": 1}), ActionMsg)
    with pytest.raises(DecodeError):
        decode(msgpack.packb({**raw, "step": -1}), ActionMsg)
    assert decode(encode(StopMsg(reason="done")), StopMsg).reason == "done"


def test_keys_are_namespaced_and_separate_control_from_data() -> None:
    keys = RunKeys("exp-1")
    assert keys.aggregate(3) == "swarm/exp-1/data/agg/3"
    assert keys.alive_agent(3).startswith("swarm/exp-1/ctl/")
    assert keys.stop.startswith("swarm/exp-1/ctl/")
    assert RunKeys.last_index(keys.action(12)) == 12
    assert RunKeys.last_index("swarm/exp-1/data/agg/x") is None
    with pytest.raises(ValueError, match="run id"):
        check_run_id("bad/id")
    from swarm_runtime.comm.keys import CoordinatorKeys

    coord = CoordinatorKeys("exp-1")
    assert coord.worker("host-2_a") == "swarm/exp-1/coord/worker/host-2_a"
    # a worker id is one key chunk: "*" or "a/b" would name (or subscribe to) other workers' keys
    for forged in ("*", "a/b", "**", ""):
        with pytest.raises(ValueError, match="worker id"):
            coord.worker(forged)


def test_impairment_is_deterministic_and_has_the_requested_rate() -> None:
    link = LinkImpairment(ImpairmentConfig(latency_ms=10, jitter_ms=2, drop=0.3, seed=5))
    decisions = [link.decide(s, r, t) for s in range(10) for r in range(10) for t in range(100) if s != r]
    again = [link.decide(s, r, t) for s in range(10) for r in range(10) for t in range(100) if s != r]
    assert decisions == again
    rate = np.mean([d.dropped for d in decisions])
    assert 0.28 < rate < 0.32
    delays = np.array([d.delay_s for d in decisions])
    assert delays.min() >= 0.008 and delays.max() <= 0.012 and abs(delays.mean() - 0.010) < 2e-4
    other = LinkImpairment(ImpairmentConfig(drop=0.3, seed=6))
    assert [d.dropped for d in decisions[:200]] != [
        other.decide(s, r, t).dropped for s in range(10) for r in range(10) for t in range(100) if s != r
    ][:200]


def test_drop_grows_with_distance() -> None:
    link = LinkImpairment(ImpairmentConfig(drop=0.0, drop_per_metre=0.1))
    near = np.mean([link.decide(0, 1, t, distance=0.5).dropped for t in range(5000)])
    far = np.mean([link.decide(0, 1, t, distance=4.0).dropped for t in range(5000)])
    assert near < 0.08 and 0.35 < far < 0.45


def test_ideal_links_drop_nothing() -> None:
    link = LinkImpairment(ImpairmentConfig())
    assert not any(link.decide(0, 1, t).dropped or link.decide(0, 1, t).delay_s for t in range(100))
    assert 0.0 <= uniform(1, 2, 3) < 1.0


def test_encode_fields_matches_encode_and_refuses_wrong_fields() -> None:
    from swarm_runtime.comm.messages import ActionMsg, encode_fields

    fields = {"step": 3, "agent": 1, "action": [0.5, -1.0], "heard": 2, "expected": 3, "ages": [0, 1, -1]}
    assert encode_fields(ActionMsg, **fields) == encode(ActionMsg(**fields))
    with pytest.raises(TypeError, match="fields"):
        encode_fields(ActionMsg, **{k: v for k, v in fields.items() if k != "ages"})
    with pytest.raises(TypeError, match="fields"):
        encode_fields(ActionMsg, **fields, extra=1)
