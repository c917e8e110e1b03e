"""A thread-safe inbox fed by Zenoh callbacks and drained by the process's main loop.

Zenoh calls subscriber callbacks on its own threads; they only enqueue
(kind, key, payload, arrival time) so the main loop owns all state and can wait
with deadlines (``queue.Queue.get(timeout=…)``), which Zenoh's own channels lack.
"""

from __future__ import annotations

import contextlib
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Delivery:
    """One received sample."""

    kind: str
    key: str
    payload: bytes
    arrived_at: float
    """Receiver's wall clock (time.time()) at arrival."""
    live: bool = True
    """For liveliness samples: True when the token appeared, False when it went away."""


class Inbox:
    """The queue between Zenoh's threads and the main loop."""

    def __init__(self) -> None:
        self._queue: queue.Queue[Delivery] = queue.Queue()

    def sink(self, kind: str) -> Callable[[Any], None]:
        """A subscriber callback that enqueues samples as ``kind``; it never raises."""

        def callback(sample: Any) -> None:
            # A callback that raises would only be logged inside Zenoh: never let one escape.
            with contextlib.suppress(Exception):
                self._queue.put(Delivery(kind, str(sample.key_expr), sample.payload.to_bytes(), time.time()))

        return callback

    def liveliness_sink(self, kind: str) -> Callable[[Any], None]:
        """A liveliness-subscriber callback: PUT → live, DELETE → gone."""
        import zenoh

        def callback(sample: Any) -> None:
            with contextlib.suppress(Exception):
                live = sample.kind == zenoh.SampleKind.PUT
                self._queue.put(Delivery(kind, str(sample.key_expr), b"", time.time(), live=live))

        return callback

    def get(self, timeout: float) -> Delivery | None:
        """The next delivery, or None after ``timeout`` seconds."""
        try:
            return self._queue.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
