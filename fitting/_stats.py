"""Small numerical helpers shared by the fitting modules (noise level, smoothing, a covariance
robust to residuals correlated in time)."""

from __future__ import annotations

from collections.abc import Callable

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


def _residual_acf(r: np.ndarray, max_lag: int) -> np.ndarray:
    """Autocorrelation along axis 0 of a residual grid r (n_t, n; 0 where no sample), pooled
    over its columns, for lags 0..max_lag."""
    r0 = float(np.sum(r * r))
    if not r0 > 0:
        return np.zeros(max_lag + 1)
    return np.array([1.0] + [float(np.sum(r[k:] * r[:-k])) / r0 for k in range(1, max_lag + 1)])


def _noise_weighted_gram(j_grid: np.ndarray, autocov: np.ndarray) -> np.ndarray:
    """J^T C J for a Jacobian grid j_grid (n_t, n, k), C the residuals' autocovariance in time
    (autocov, lags 0..K, zero beyond), within each series."""
    gram = autocov[0] * np.einsum("tjk,tjm->km", j_grid, j_grid)
    for lag in range(1, autocov.size):
        g = np.einsum("tjk,tjm->km", j_grid[lag:], j_grid[:-lag])
        gram += autocov[lag] * (g + g.T)
    return gram


def _acf_model(acf: np.ndarray, first: int, n_t: int) -> np.ndarray:
    """A white-plus-AR(1) autocorrelation ``a phi**k`` (k >= 1) fitted to the residuals' own
    over lags 1..2 first, out to where it falls below 1e-3 (at most half the samples).

    The residuals' empirical autocorrelation is biased low at long lags (the fit absorbs part
    of the slow noise, and few independent stretches remain), and a truncated one undercounts
    the tail; the model is positive definite, so J^T C J is too."""
    lags = np.arange(1, min(2 * first, acf.size - 1) + 1)
    ok = acf[lags] > 0.02
    if ok.sum() >= 2:
        slope, icpt = np.polyfit(lags[ok], np.log(acf[lags[ok]]), 1, w=acf[lags[ok]])
        phi = float(np.clip(np.exp(slope), 1e-3, 0.998))
        a = float(np.clip(np.exp(icpt), 0.0, 1.0))
    else:  # a plain AR(1) from the lag-one value
        phi, a = float(np.clip(acf[1], 1e-3, 0.998)), 1.0
    reach = int(min(max(np.log(1e-3 / max(a, 1e-3)) / np.log(phi), first), n_t // 2))
    return np.concatenate([[1.0], a * phi ** np.arange(1, reach + 1)])


def _central_jacobian(residual: Callable, fit, resid: np.ndarray) -> np.ndarray | None:
    """d residual / d parameter (m, k) at the fit by central differences, steps a thousandth
    of each stderr (well above the model's own numerical error); None if a bound or the
    model gets in the way."""
    names = list(fit.var_names)
    jac = np.zeros((resid.size, len(names)))
    params = fit.params.copy()
    for i, name in enumerate(names):
        p = params[name]
        x = float(p.value)
        sd = p.stderr if p.stderr is not None and p.stderr > 0 else 1e-6 * max(abs(x), 1e-8)
        h = max(1e-3 * sd, 3e-5 * abs(x), 1e-12)
        hi, lo = min(x + h, p.max), max(x - h, p.min)
        if not hi > lo:
            return None
        p.value = hi
        r_hi = residual(params)
        p.value = lo
        r_lo = residual(params)
        p.value = x
        if r_hi.shape != resid.shape or r_lo.shape != resid.shape:
            return None
        jac[:, i] = (r_hi - r_lo) / (hi - lo)
    return jac if np.all(np.isfinite(jac)) else None


def correlated_noise_covariance(
    fit, residual: Callable, time_index: np.ndarray, series_index: np.ndarray
) -> tuple[int, int] | None:
    """Replace an lmfit result's covariance by one that allows for residuals correlated in
    time; returns (first lag with autocorrelation below 0.1, the last lag modelled) in samples,
    or None (white residuals, or no covariance to replace).

    The white-noise covariance (J^T J)^-1 counts every sample as independent. Compression, a
    tracker's slow errors and a misfit make neighbouring frames' residuals alike, so the data
    hold fewer independent samples. The estimator's covariance is then B J^T C J B with
    B = (J^T J)^-1 and C the noise covariance in time, here the residuals' variance times a
    white-plus-AR(1) autocorrelation fitted to theirs (`_acf_model`), within each series. On
    AR(1) noise (rho 0.7 to 0.95) this gives rms z 1.2 to 1.5 per parameter, where the true C
    gives 1.0 to 1.4; Newey-West's tapered sum of the scores' autocovariances gave 1.5 to 2.2
    (the scores of a least-squares fit sum to zero, which biases long lags towards it). Each
    stderr is the larger of the two estimates (this never makes one smaller), the correlations
    those of the sandwich.

    residual: params -> weighted residual vector (m,), as minimised. time_index, series_index:
    (n_data,) integer sample number in time and series number of its first n_data entries;
    entries past n_data (priors) count as independent.
    """
    if not getattr(fit, "errorbars", False) or fit.covar is None:
        return None
    resid = np.asarray(residual(fit.params), dtype=float)
    ti = np.asarray(time_index, dtype=int)
    si = np.asarray(series_index, dtype=int)
    n_data = ti.size
    n_t = int(ti.max()) + 1 if n_data else 0
    if n_t < 8 or resid.size < n_data:
        return None
    r_grid = np.zeros((n_t, int(si.max()) + 1))
    r_grid[ti, si] = resid[:n_data]
    max_lag = max(n_t // 4, 1)
    acf = _residual_acf(r_grid, max_lag)
    low = np.flatnonzero(acf[1:] < 0.1)
    first = int(low[0]) + 1 if low.size else max_lag
    if first <= 1:
        return None
    jac = _central_jacobian(residual, fit, resid)
    if jac is None:
        return None
    try:
        bread = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    k = jac.shape[1]
    j_grid = np.zeros(r_grid.shape + (k,))
    j_grid[ti, si] = jac[:n_data]
    model = _acf_model(acf, first, n_t)
    meat = _noise_weighted_gram(j_grid, model * float(np.sum(r_grid**2)) / n_data)
    prior = jac[n_data:]
    meat += prior.T @ prior
    sandwich = bread @ meat @ bread
    d_hac = np.diag(sandwich)
    if not (np.all(np.isfinite(sandwich)) and np.all(d_hac > 0)):
        return None
    names = list(fit.var_names)
    sd = np.sqrt(np.maximum(d_hac, np.diag(np.asarray(fit.covar))))
    corr = sandwich / np.sqrt(np.outer(d_hac, d_hac))
    fit.covar = corr * np.outer(sd, sd)
    for i, name in enumerate(names):
        fit.params[name].stderr = float(sd[i])
        fit.params[name].correl = {m: float(corr[i, j]) for j, m in enumerate(names) if j != i}
    return first, model.size - 1
