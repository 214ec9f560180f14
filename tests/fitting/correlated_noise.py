"""Noise models shared by the fitting tests."""

from __future__ import annotations

import math

import numpy as np


def ar1(shape, rho: float, sd: float, seed: int) -> np.ndarray:
    """AR(1) noise along axis 0 with marginal sd ``sd`` and lag-one correlation ``rho`` (how
    compressed video's tracking errors persist from frame to frame), stationary from the start."""
    rng = np.random.default_rng(seed)
    e = rng.standard_normal(shape)
    out = np.empty(shape)
    out[0] = e[0]
    for i in range(1, shape[0]):
        out[i] = rho * out[i - 1] + math.sqrt(1 - rho**2) * e[i]
    return sd * out
