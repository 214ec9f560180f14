"""Small numerical helpers shared by the fitting modules (noise level, smoothing)."""

from __future__ import annotations

import numpy as np

# 1.4826 * MAD estimates a Gaussian standard deviation.
_MAD_TO_SIGMA = 1.482602218505602


def robust_sigma(values: np.ndarray) -> float:
    """Gaussian-equivalent spread of `values` from the median absolute deviation (NaN ignored)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan")
    return float(_MAD_TO_SIGMA * np.median(np.abs(v - np.median(v))))


def noise_sigma(y: np.ndarray) -> float:
    """White-noise level of a slowly varying series, from its second differences.

    The second difference of a smooth signal sampled densely is far below the noise, while white
    noise of standard deviation s gives second differences of standard deviation s * sqrt(6);
    the median absolute deviation keeps the few frames of a fast transition from counting.
    Only differences of three consecutive finite samples are used, so NaN gaps are tolerated.
    Returns NaN when fewer than five such triples exist.
    """
    y = np.asarray(y, dtype=float)
    if y.size < 3:
        return float("nan")
    d2 = y[2:] - 2.0 * y[1:-1] + y[:-2]
    d2 = d2[np.isfinite(d2)]
    if d2.size < 5:
        return float("nan")
    return robust_sigma(d2) / np.sqrt(6.0)


def nan_moving_mean(y: np.ndarray, width: int) -> np.ndarray:
    """Centred moving mean over `width` samples (odd), ignoring NaN; NaN where a window is empty."""
    y = np.asarray(y, dtype=float)
    width = max(1, int(width) | 1)
    finite = np.isfinite(y)
    values = np.where(finite, y, 0.0)
    kernel = np.ones(width)
    total = np.convolve(values, kernel, mode="same")
    count = np.convolve(finite.astype(float), kernel, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        out = total / count
    out[count == 0] = np.nan
    return out


def lag1_autocorrelation(r: np.ndarray) -> float:
    """Lag-one autocorrelation of a residual series (0.0 when it cannot be estimated)."""
    r = np.asarray(r, dtype=float)
    r = r - r.mean() if r.size else r
    denom = float(np.dot(r, r))
    if r.size < 3 or denom <= 0.0:
        return 0.0
    return float(np.dot(r[1:], r[:-1]) / denom)
