"""What contraction a run shows, to set beside what the certificate promises (torch-free: the
simulation server summarizes a probed run with it)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def contraction_rate(gap: NDArray[np.float64], floor: float = 1e-12, window: int = 25) -> float:
    """Geometric-mean per-step ratio of a gap series over its first ``window`` steps (or until the
    gap vanishes below ``floor``): (gap[t]/gap[0])^(1/t) at the last usable t; 0 when it vanishes
    at once."""
    usable = [t for t in range(1, min(window, len(gap) - 1) + 1) if gap[t] > floor]
    if not usable or gap[0] <= floor:
        return 0.0
    last = usable[-1]
    return float((gap[last] / gap[0]) ** (1.0 / last))
