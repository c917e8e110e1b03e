"""Per-feature input statistics computed on a training set, for the model file's input scaling.

The statistics travel in the model file (``input.shift``, ``input.scale``) and every
implementation (torch, the NumPy agent, hence the envs and evaluators that run either) applies
``(x − shift) / scale`` before the encoder, so a model sees the scaled features wherever it runs.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

from swarm_runtime.train.dataset import TrajectoryGroup

ScalingMethod = Literal["standardize", "robust"]

IQR_OF_A_GAUSSIAN = 1.349
"""Interquartile range of a unit Gaussian: IQR / 1.349 estimates a standard deviation."""


def feature_statistics(
    groups: list[TrajectoryGroup], method: ScalingMethod
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(shift, scale), each (G0,), over every (trajectory, step, agent) of ``groups``.

    ``standardize``: mean and standard deviation. ``robust``: median and IQR / 1.349, which a
    heavy tail (an inverse-power feature near a contact) does not inflate; where the IQR is 0
    (a feature that is mostly one value, like a role flag) the standard deviation stands in.
    A feature constant over the set keeps scale 1, so it passes through shifted only.
    """
    rows = np.concatenate([g.observations.reshape(-1, g.observations.shape[-1]) for g in groups])
    rows = rows.astype(np.float64)
    if rows.shape[0] == 0:
        raise ValueError("no observations to compute feature statistics from")
    deviation = rows.std(axis=0)
    # Relative to the feature's magnitude, so a spread that is zero up to rounding counts as zero.
    negligible = 1e-9 * np.maximum(np.abs(rows).max(axis=0), 1.0)
    if method == "standardize":
        shift, scale = rows.mean(axis=0), deviation
    elif method == "robust":
        low, shift, high = np.percentile(rows, [25.0, 50.0, 75.0], axis=0)
        scale = (high - low) / IQR_OF_A_GAUSSIAN
        scale = np.where(scale > negligible, scale, deviation)
    else:
        raise ValueError(f"unknown feature scaling {method!r}")
    scale = np.where(scale > negligible, scale, 1.0)
    return shift, scale
