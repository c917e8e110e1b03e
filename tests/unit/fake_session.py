"""A stand-in for a Zenoh session that records which subscribers, queryables and publishers are declared."""

from __future__ import annotations

from typing import Any


class _Declared:
    def __init__(self, live: list[str], key: str, ever: list[str] | None = None) -> None:
        self._live, self._key = live, key
        live.append(key)
        if ever is not None:
            ever.append(key)

    def undeclare(self) -> None:
        self._live.remove(self._key)


class RecordingSession:
    """``live`` lists the keys of what is declared now, in declaration order; ``ever`` all that
    were ever declared."""

    def __init__(self) -> None:
        self.live: list[str] = []
        self.ever: list[str] = []

    def declare_subscriber(self, key: str, handler: Any) -> _Declared:
        return _Declared(self.live, key, self.ever)

    def declare_queryable(self, key: str, handler: Any) -> _Declared:
        return _Declared(self.live, key, self.ever)

    def declare_publisher(self, key: str, **options: Any) -> _Declared:
        return _Declared(self.live, key, self.ever)
