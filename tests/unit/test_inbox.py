"""The inbox holds bulk deliveries back and wakes the main loop only when asked to."""

from __future__ import annotations

import math
from dataclasses import dataclass

from swarm_runtime.nodes.inbox import Inbox


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data

    def __len__(self) -> int:
        return len(self.data)


@dataclass
class _Sample:
    """The two attributes of a zenoh.Sample the inbox reads."""

    key_expr: str
    payload: _Payload


def sample(i: int) -> _Sample:
    return _Sample(f"swarm/run/agg/{i}", _Payload(bytes([i % 256])))


def test_held_deliveries_do_not_wake_the_loop_until_taken() -> None:
    inbox = Inbox()
    hold = inbox.held_sink("agg")
    for i in range(3):
        hold(sample(i))
    assert inbox.get(timeout=0.05) is None
    held = inbox.take_held()
    assert [d.payload for d in held] == [b"\x00", b"\x01", b"\x02"]
    assert all(d.kind == "agg" for d in held)
    assert inbox.take_held() == []


def test_wake_marker_once_the_awaited_count_is_held() -> None:
    inbox = Inbox()
    hold = inbox.held_sink("act")
    assert inbox.take_held(wake_after=2) == []
    hold(sample(0))
    assert inbox.get(timeout=0.05) is None
    hold(sample(1))
    marker = inbox.get(timeout=1.0)
    assert marker is not None and marker.kind == Inbox.WAKE
    hold(sample(2))  # one marker per arming
    assert inbox.get(timeout=0.05) is None
    assert len(inbox.take_held(wake_after=math.inf)) == 3


def test_a_flood_wakes_the_loop_even_when_nothing_is_awaited() -> None:
    inbox = Inbox()
    hold = inbox.held_sink("agg")
    for i in range(Inbox.MAX_HELD):
        hold(sample(i))
    marker = inbox.get(timeout=1.0)
    assert marker is not None and marker.kind == Inbox.WAKE
    assert len(inbox.take_held()) == Inbox.MAX_HELD


def test_plain_sink_wakes_on_every_sample() -> None:
    inbox = Inbox()
    inbox.sink("obs")(sample(5))
    delivery = inbox.get(timeout=1.0)
    assert delivery is not None and delivery.kind == "obs" and delivery.key == "swarm/run/agg/5"


def test_a_flood_is_capped_by_bytes_and_oversized_payloads_are_never_held() -> None:
    from swarm_runtime.comm.messages import MAX_MESSAGE_BYTES

    inbox = Inbox()
    sink = inbox.held_sink("agg")
    sink(_Sample("swarm/run/agg/1", _Payload(b"x" * (MAX_MESSAGE_BYTES + 1))))
    assert inbox.dropped["oversized"] == 1 and inbox.take_held() == []
    chunk = b"y" * (MAX_MESSAGE_BYTES // 2)
    fits = Inbox.MAX_HELD_BYTES // len(chunk)
    for _ in range(fits + 10):
        sink(_Sample("swarm/run/agg/1", _Payload(chunk)))
    assert inbox.dropped["over_capacity"] == 10
    assert len(inbox.take_held()) == fits  # taking them frees the budget
    sink(_Sample("swarm/run/agg/1", _Payload(chunk)))
    assert len(inbox.take_held()) == 1 and inbox.dropped["over_capacity"] == 10
    direct = inbox.sink("stop")
    direct(_Sample("swarm/run/ctl/stop", _Payload(b"z" * (MAX_MESSAGE_BYTES + 1))))
    assert inbox.dropped["oversized"] == 2 and inbox.get(timeout=0.01) is None
