"""A thread-safe inbox fed by Zenoh callbacks and drained by the process's main loop.

Zenoh calls subscriber callbacks on its own threads; they only enqueue
(kind, key, payload, arrival time) so the main loop owns all state and can wait
with deadlines (``queue.Queue.get(timeout=…)``), which Zenoh's own channels lack.

Bulk data (an agent's neighbour aggregates, the sim's actions) goes through a
*held* sink instead: it is buffered without waking the main loop until the loop
has said how many it is waiting for (:meth:`Inbox.take_held`). With a dozen
processes on two cores, a wake-up per message costs more than the work it does.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from swarm_runtime.comm.messages import MAX_MESSAGE_BYTES
from swarm_runtime.protocol.events import EventKind


class Delivery(NamedTuple):
    """One received sample (a named tuple: one is made per message, and a frozen dataclass costs
    twice as much to build)."""

    kind: EventKind
    key: str
    payload: bytes
    arrived_at: float
    """Receiver's wall clock (time.time()) at arrival."""
    live: bool = True
    """For liveliness samples: True when the token appeared, False when it went away."""


class Inbox:
    """The queue between Zenoh's threads and the main loop."""

    WAKE = EventKind.WAKE
    """Kind of the marker delivery that says held deliveries are waiting (see :meth:`take_held`)."""

    MAX_HELD = 4096
    """Held deliveries beyond which the main loop is woken anyway (it drains them)."""

    MAX_HELD_BYTES = 32 << 20
    """Bytes held at most: a flood beyond this is dropped (counted), so it cannot grow memory."""

    MAX_PAYLOAD_BYTES = MAX_MESSAGE_BYTES
    """A payload larger than any valid message is dropped before it is copied or held."""

    def __init__(self) -> None:
        self._queue: queue.Queue[Delivery] = queue.Queue()
        self._lock = threading.Lock()
        self._held: list[Delivery] = []
        self._held_bytes = 0
        self._wake_at: float = math.inf
        self.dropped: dict[str, int] = {"oversized": 0, "over_capacity": 0}
        """Payloads the inbox refused (reported with the process's counters)."""

    def held_sink(self, kind: EventKind) -> Callable[[Any], None]:
        """A subscriber callback that holds samples until :meth:`take_held`; it never raises."""

        def callback(sample: Any) -> None:
            with contextlib.suppress(Exception):
                size = len(sample.payload)
                if size > self.MAX_PAYLOAD_BYTES:
                    self.dropped["oversized"] += 1
                    return
                with self._lock:
                    if self._held_bytes + size > self.MAX_HELD_BYTES:
                        self.dropped["over_capacity"] += 1
                        return
                    self._held_bytes += size
                delivery = Delivery(kind, str(sample.key_expr), sample.payload.to_bytes(), time.time())
                with self._lock:
                    self._held.append(delivery)
                    wake = len(self._held) >= min(self._wake_at, self.MAX_HELD)
                    if wake:
                        self._wake_at = math.inf  # one marker per arming
                if wake:
                    self._queue.put(Delivery(EventKind.WAKE, "", b"", time.time()))

        return callback

    def take_held(self, wake_after: float = math.inf) -> list[Delivery]:
        """Every held delivery, oldest first; then wake the loop once ``wake_after`` more are held.

        The loop calls it with the number of messages it still needs (``math.inf``: it needs
        none now) and, when :attr:`WAKE` arrives, calls it again.
        """
        with self._lock:
            held, self._held = self._held, []
            self._held_bytes = 0
            self._wake_at = wake_after
        return held

    def process_held(self, handle: Callable[[Delivery], object], wake_after: float = math.inf) -> int:
        """:meth:`take_held`, then ``handle`` each delivery in order; returns how many there were."""
        held = self.take_held(wake_after)
        for delivery in held:
            handle(delivery)
        return len(held)

    def sink(self, kind: EventKind) -> Callable[[Any], None]:
        """A subscriber callback that enqueues samples as ``kind``; it never raises."""

        def callback(sample: Any) -> None:
            # A callback that raises would only be logged inside Zenoh: never let one escape.
            with contextlib.suppress(Exception):
                if len(sample.payload) > self.MAX_PAYLOAD_BYTES:
                    self.dropped["oversized"] += 1
                    return
                self._queue.put(Delivery(kind, str(sample.key_expr), sample.payload.to_bytes(), time.time()))

        return callback

    def liveliness_sink(self, kind: EventKind) -> Callable[[Any], None]:
        """A liveliness-subscriber callback: PUT → live, DELETE → gone."""
        import zenoh

        def callback(sample: Any) -> None:
            with contextlib.suppress(Exception):
                live = sample.kind == zenoh.SampleKind.PUT
                self._queue.put(Delivery(kind, str(sample.key_expr), b"", time.time(), live=live))

        return callback

    def put(self, delivery: Delivery) -> None:
        """Queue a delivery made elsewhere (a test's, or a node's own marker)."""
        self._queue.put(delivery)

    def get(self, timeout: float) -> Delivery | None:
        """The next delivery, or None after ``timeout`` seconds."""
        try:
            return self._queue.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
