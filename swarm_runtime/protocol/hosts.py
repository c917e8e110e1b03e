"""The rules between a launcher (``swarm run --hosts``) and its host daemons (``swarm host``).

No network, no clock. A daemon answers the launcher's query with a fresh nonce; a launch counts
only sealed with the host's key (the node checks the seal), carrying that nonce, while the daemon
runs nothing, so a recorded launch replayed later starts nothing. Once launched, the nonce is the
launch's: a stop counts with it, and every event the daemon sends carries it and a sequence number
one above the last, so the launcher takes no replayed, reordered or other launch's event. Tested
in ``tests/unit/test_host_rules.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from swarm_runtime.comm.messages import HostEventMsg, HostLaunchMsg, HostStopMsg


class LaunchVerdict(StrEnum):
    """What a launch means to a daemon; the value is the counter the daemon adds."""

    START = "launches"
    STALE = "launches_stale"
    """Not the nonce of the daemon's last answer (a replay, or the answer of another launcher)."""
    BUSY = "launches_busy"
    """The daemon runs a launch already."""


@dataclass
class DaemonLaunches:
    """A daemon's side: its current nonce and the launch it runs (at most one)."""

    nonce: str
    running: HostLaunchMsg | None = None

    def on_launch(self, launch: HostLaunchMsg) -> LaunchVerdict:
        if self.running is not None:
            return LaunchVerdict.BUSY
        if launch.nonce != self.nonce:
            return LaunchVerdict.STALE
        self.running = launch
        return LaunchVerdict.START

    def obeys_stop(self, stop: HostStopMsg) -> bool:
        """A stop of the running launch, with its nonce."""
        running = self.running
        return running is not None and (stop.launch, stop.nonce) == (running.launch, running.nonce)

    def finished(self, next_nonce: str) -> None:
        """The launch's processes have all ended: the daemon waits for the next, under a new nonce."""
        self.running = None
        self.nonce = next_nonce


@dataclass
class LaunchEvents:
    """A launcher's side for one host: the launch and nonce it sent, the events taken so far."""

    launch: str
    nonce: str
    next_seq: int = 0
    refused: int = 0
    exits: dict[str, int] = field(default_factory=dict)
    """Process → its exit code, as the host reported it."""
    done: HostEventMsg | None = None
    lost: bool = False
    """The host's daemon went before it was done."""

    @property
    def finished(self) -> bool:
        """Done, or lost: nothing more is waited for from this host."""
        return self.done is not None or self.lost

    def take(self, event: HostEventMsg) -> bool:
        """Whether ``event`` (from this host's key) is the next of this launch; records exits."""
        if (event.launch, event.nonce, event.seq) != (self.launch, self.nonce, self.next_seq):
            self.refused += 1
            return False
        self.next_seq += 1
        if event.kind == "exit" and event.code is not None:
            self.exits[event.process] = event.code
        if event.kind == "done":
            self.done = event
        return True
