"""What contraction a run shows, to set beside what the certificate promises (torch-free: the
simulation server summarizes a probed run with it)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def contraction_rate(gap: NDArray[np.float64], floor: float = 1e-12, window: int = 25) -> float:
    """The one contraction estimator (``swarm run --probe`` and ``swarm certify --measure``).

    ``gap``: ‖x − x′‖∞ of two copies of the controller on the same inputs *after* each step,
    from the first. Geometric-mean per-step ratio over the first ``window`` steps, or until the
    gap falls below ``floor`` (float64 states round to about 1e-16, so a gap under 1e-12 is
    noise): (gap[t]/gap[0])^(1/t) at the last usable t; 0 when it vanishes at once. Over a window,
    not step by step: in the unit-delayed filter a difference rides the K-tap pipeline and the
    gap falls in steps of K, not every step."""
    usable = [t for t in range(1, min(window, len(gap) - 1) + 1) if gap[t] > floor]
    if not usable or gap[0] <= floor:
        return 0.0
    last = usable[-1]
    return float((gap[last] / gap[0]) ** (1.0 / last))
