"""Emulated radio links: extra latency (fixed + jitter) and packet drop, at the receiver.

Kernel netem is not available here, and packet loss under TCP turns into
retransmission stalls rather than loss, so the runtime impairs links itself:
every aggregate message from sender j to receiver i for step t gets a
deterministic decision from (seed, j, i, t): dropped or not, and an extra delay.
The same run config therefore reproduces the same losses, whatever the real
timing. Real Zenoh latency comes on top of the emulated one.

Drop probability p(d) = clip(drop + drop_per_metre · d, 0, 1) for a link of
length d (the simulation server sends each agent its neighbours' distances).
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import Field

from swarm_runtime.config import FrozenModel

_MASK = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def uniform(*keys: int) -> float:
    """A deterministic uniform number in [0, 1) from integer keys."""
    h = 0
    for k in keys:
        h = _splitmix64(h ^ (k & _MASK))
    return (h >> 11) / float(1 << 53)


class ImpairmentConfig(FrozenModel):
    """Per-run link impairment; zero everywhere means ideal links."""

    latency_ms: float = Field(default=0.0, ge=0, description="Fixed extra one-way latency [ms].")
    jitter_ms: float = Field(
        default=0.0, ge=0, description="Extra latency uniform in ±jitter, floored at 0 [ms]."
    )
    drop: float = Field(default=0.0, ge=0, le=1, description="Drop probability of every aggregate message.")
    drop_per_metre: float = Field(default=0.0, ge=0, description="Extra drop probability per metre of link.")
    seed: int = Field(default=0, description="Seed of the drop and delay decisions.")


@dataclass(frozen=True)
class LinkDecision:
    """What happens to one message."""

    dropped: bool
    delay_s: float


class LinkImpairment:
    """Deterministic per-(sender, receiver, step) decisions for one run."""

    def __init__(self, config: ImpairmentConfig) -> None:
        self.config = config
        self.ideal = (
            config.latency_ms == 0
            and config.jitter_ms == 0
            and config.drop == 0
            and config.drop_per_metre == 0
        )

    def decide(self, sender: int, receiver: int, step: int, distance: float = 0.0) -> LinkDecision:
        if self.ideal:
            return LinkDecision(False, 0.0)
        c = self.config
        p = min(1.0, max(0.0, c.drop + c.drop_per_metre * distance))
        dropped = uniform(c.seed, sender, receiver, step, 1) < p
        jitter = (2.0 * uniform(c.seed, sender, receiver, step, 2) - 1.0) * c.jitter_ms
        return LinkDecision(dropped, max(0.0, c.latency_ms + jitter) / 1000.0)
