"""Small numerical helpers shared by the fitting modules (noise level, smoothing, a covariance
robust to residuals correlated in time)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from scipy.fft import next_fast_len
from scipy.optimize import nnls
from scipy.signal import lfilter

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


def residual_acf(r: np.ndarray, max_lag: int) -> np.ndarray:
    """Autocorrelation along axis 0 of a residual grid r (n_t, n; 0 where no sample), pooled
    over its columns, for lags 0..max_lag."""
    r0 = float(np.sum(r * r))
    if not r0 > 0:
        return np.zeros(max_lag + 1)
    return np.array([1.0] + [float(np.sum(r[k:] * r[:-k])) / r0 for k in range(1, max_lag + 1)])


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


# residuals count as correlated in time when their lag-one autocorrelation stands this many
# of its own sampling errors (1 / sqrt(n_eff) for white noise) above zero
_WHITE_SIGMAS = 2.0


def residual_correlation(resid: np.ndarray, time_index: np.ndarray, series_index: np.ndarray,
                         weights: np.ndarray | None = None
                         ) -> tuple[int, np.ndarray] | None:
    """How long residuals stay alike: (the first lag at which their autocorrelation, pooled
    over series, falls below `white_level`; their modelled autocovariance per lag 0..K,
    `_acf_model`), or None when they are white (below it from lag one) or too few.

    resid (n_data,): weighted residuals; time_index, series_index (n_data,): each one's sample
    number in time and its series. weights (n_data,) >= 0: how much each residual counts in
    the estimate (None: alike), e.g. its influence on the fitted parameters
    (`influence_weights`), so that a long still stretch, where the parameters are not
    determined and a codec's noise is weaker and less correlated, cannot dilute the
    correlation and the variance of the stretch that determines them."""
    ti = np.asarray(time_index, dtype=int)
    si = np.asarray(series_index, dtype=int)
    n_t = int(ti.max()) + 1 if ti.size else 0
    if n_t < 8:
        return None
    w = np.ones(ti.size) if weights is None else np.clip(np.asarray(weights, float), 0, None)
    if not np.sum(w) > 0:
        return None
    r_grid = np.zeros((n_t, int(si.max()) + 1))
    r_grid[ti, si] = np.sqrt(w) * resid
    acf = residual_acf(r_grid, max(n_t // 4, 1))
    low = np.flatnonzero(acf[1:] < white_level(w))
    first = int(low[0]) + 1 if low.size else acf.size - 1
    if first <= 1:
        return None
    return first, _acf_model(acf, first, n_t) * float(np.sum(r_grid**2)) / float(np.sum(w))


def white_level(weights: np.ndarray) -> float:
    """The autocorrelation that residuals with these weights (n,) reach by chance when white:
    `_WHITE_SIGMAS` sampling errors, 1 / sqrt(n_eff), n_eff = (sum w)^2 / sum w^2 (Kish's
    effective sample size; n for equal weights). A fixed level (0.1) read correlation into
    chance on a few dozen samples and missed it on thousands."""
    w = np.asarray(weights, dtype=float)
    n_eff = float(np.sum(w)) ** 2 / max(float(np.sum(w * w)), 1e-300)
    return _WHITE_SIGMAS / np.sqrt(max(n_eff, 1.0))


def influence_weights(jac: np.ndarray, share: float = 0.999) -> np.ndarray:
    """Which residuals determine the fitted parameters (m,) 1.0 or 0.0, from the Jacobian jac
    (m, k): the fewest that hold ``share`` of every parameter's influence together, the
    influence of residual i on parameter p being (J B)_ip^2 / sum_i (J B)_ip^2 with
    B = (J^T J)^-1 (all of them when J^T J is singular). An estimate's variance under
    correlated noise is sum_ij (JB)_ip (JB)_jp C_ij: the noise counts where the influence
    is. Equal weights over that set, not the influence itself, because a fit absorbs the slow
    part of the noise most where its influence peaks (the residuals' correlation there is
    biased low: weighting by the influence itself put a 0D snap's rms z per parameter at
    1.28 to 1.94, against 1.15 to 1.66 unweighted and 1.13 to 1.64 over this set, on AR(1)
    noise of lag-one correlation 0.9; tests/fitting/test_truss_fit.py; measured with C
    matched to the residuals themselves, before `absorbed_noise_covariance`)."""
    try:
        infl = jac @ np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.ones(jac.shape[0])
    total = (infl**2 / np.maximum(np.sum(infl**2, axis=0), 1e-300)).sum(axis=1)
    order = np.argsort(total)[::-1]
    held = np.cumsum(total[order]) / max(float(total.sum()), 1e-300)
    w = np.zeros(total.size)
    w[order[: int(np.searchsorted(held, share)) + 1]] = 1.0
    return w


def _ar1_filter(grid: np.ndarray, phi: float) -> np.ndarray:
    """R grid along axis 0, R_ts = phi**|t - s| (an AR(1) correlation): a forward and a
    backward recursion, O(n) where the Toeplitz product is O(n^2)."""
    ahead = lfilter([1.0], [1.0, -phi], grid, axis=0)
    behind = lfilter([1.0], [1.0, -phi], grid[::-1], axis=0)[::-1]
    return ahead + behind - grid


class _LagSums:
    """Sums over pairs of samples k apart in time within a series, k = 0..max_lag, of grids
    (n_t, n_series, ...): ``cross(x, y)[k] = sum x[t + k] y[t]`` by FFT (zero-padded, so
    not circular)."""

    def __init__(self, n_t: int, max_lag: int):
        self.n = next_fast_len(n_t + max_lag + 1)
        self.max_lag = max_lag

    def spectrum(self, grid: np.ndarray) -> np.ndarray:
        return np.fft.rfft(grid, self.n, axis=0)

    def back(self, spectrum: np.ndarray) -> np.ndarray:
        return np.fft.irfft(spectrum, self.n, axis=0)[: self.max_lag + 1]


# the residuals' autocovariance is matched out to this many times the first lag at which it
# falls to chance (beyond it, mostly sampling noise)
_MATCHED_LAGS = 2


def _phi_grid() -> np.ndarray:
    """The AR(1) lag-one correlations C may mix, even in log(1 - phi) from 0.05 to 0.998."""
    return 1.0 - np.geomspace(0.95, 0.002, 28)


def absorbed_noise_covariance(jac: np.ndarray, resid: np.ndarray, time_index: np.ndarray,
                              series_index: np.ndarray, weights: np.ndarray, max_lag: int
                              ) -> tuple[np.ndarray, np.ndarray] | None:
    """The noise's autocovariance C (per lag within each series, zero across series), white
    plus a mixture of AR(1) processes, whose EXPECTED residual autocovariance after the fit,
    (I - H) C (I - H) with H = J B J^T and B = (J^T J)^-1, matches the residuals' measured
    one over lags 0..max_lag, and the parameters' covariance B J^T C J B (k, k) under it:
    (autocov out to where it falls below 1e-3 of its lag-0 value, covariance), None when J^T J
    is singular.

    A least-squares fit absorbs the part of the noise its parameters can follow: its residuals
    show less variance and less correlation than the noise (the slow part most), so a C
    matched to the residuals themselves made the stderr too small (a snap's stderr 0.80 of the
    true C's on AR(1) noise of lag-one 0.9; tests/fitting/test_stats.py). Here
    C = c_0 I + sum_i c_i R(phi_i), R(phi) the AR(1) correlation phi**|lag|, phi_i on a fixed
    grid (`_phi_grid`) and c >= 0 by non-negative least squares (the expectation is linear in
    them): positive definite, and able to hold a codec's fast error and a tracker's slow one
    together, which one AR(1) does not (9 rendered H.264 cell clips, crf 23 to 26: rms z of
    beta / tau 2.0 / 2.4 with C matched to the residuals, 1.5 / 2.0 with one AR(1) matched
    after the fit, 1.2 / 1.7 with the mixture; on pure AR(1) noise, lag-one 0.5 to 0.95, the
    mixture's stderr are 0.91 to 1.14 of the true C's, median). (I - H) C (I - H) =
    C - HC - CH + HCH is summed per lag from J and C J (a recursion per series) by FFT, never
    as an n x n matrix.

    jac (m, k): d residual / d parameter, its first n_data rows the samples at
    (time_index, series_index) (n_data,), further rows (priors) independent and of unit
    variance; resid (n_data,) those samples' residuals; weights (n_data,) >= 0 how much each
    counts in the measured autocovariance (`influence_weights`)."""
    ti = np.asarray(time_index, dtype=int)
    si = np.asarray(series_index, dtype=int)
    n_data, k = ti.size, jac.shape[1]
    try:
        bread = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    n_t = int(ti.max()) + 1
    lags = _LagSums(n_t, max_lag)
    root_w = np.zeros((n_t, int(si.max()) + 1))
    root_w[ti, si] = np.sqrt(np.clip(np.asarray(weights, dtype=float), 0.0, None))
    j_grid = np.zeros((*root_w.shape, k))
    j_grid[ti, si] = jac[:n_data]
    r_grid = np.zeros(root_w.shape)
    r_grid[ti, si] = resid[:n_data]
    r_spec = lags.spectrum(root_w * r_grid)
    measured = lags.back(np.sum(np.abs(r_spec) ** 2, axis=1))
    w_spec = lags.spectrum(root_w)
    pairs = lags.back(np.sum(np.abs(w_spec) ** 2, axis=1))  # weight of the pairs per lag
    wj = root_w[..., None] * j_grid
    wj_spec = lags.spectrum(wj)
    # P_k[a, b] = sum wJ[t + k, a] wJ[t, b]: HCH's sum over pairs is sum Q * P_k
    j_pairs = lags.back(np.einsum("fja,fjb->fab", wj_spec, wj_spec.conj()))
    wu_spec = lags.spectrum(wj @ bread)
    prior = jac[n_data:]

    def expected(cj: np.ndarray, lag_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For a noise covariance C with C J = cj (grid) and C's value per lag lag_cov: the
        expected weighted residual pair sums per lag, and B J^T C J B."""
        q = bread @ np.einsum("tja,tjb->ab", j_grid, cj) @ bread
        g_spec = lags.spectrum(root_w[..., None] * cj)
        hc = np.einsum("fja,fja->f", wu_spec, g_spec.conj())
        hc_ch = lags.back(hc + hc.conj())
        return lag_cov * pairs - hc_ch + np.einsum("kab,ab->k", j_pairs, q), q

    e_white, q_white = expected(j_grid, np.eye(1, max_lag + 1)[0])
    q_prior = bread @ prior.T @ prior @ bread
    target = measured - np.einsum("kab,ab->k", j_pairs, q_prior)

    phis = _phi_grid()
    columns, covs = [e_white], [q_white]
    for phi in phis:
        e_ar, q_ar = expected(_ar1_filter(j_grid, phi), phi ** np.arange(max_lag + 1))
        columns.append(e_ar)
        covs.append(q_ar)
    c, _ = nnls(np.column_stack(columns), target)
    total = float(c.sum())
    if not total > 0:
        return None
    lag = np.arange(1, n_t // 2 + 1)
    tail = (c[1:, None] * phis[:, None] ** lag).sum(axis=0)
    above = np.flatnonzero(tail > 1e-3 * total)
    reach = int(above[-1]) + 1 if above.size else 0
    return np.concatenate([[total], tail[:reach]]), np.einsum("i,iab->ab", c, covs) + q_prior


def central_jacobian(residual: Callable, fit, resid: np.ndarray) -> np.ndarray | None:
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


def widen_covariance(fit, candidates: list[np.ndarray], shape: np.ndarray) -> bool:
    """Give an lmfit result each parameter's largest stderr among the covariances
    ``candidates`` (its own included by the caller), with the correlations of ``shape``;
    False (nothing changed) when ``shape`` is not a usable covariance."""
    d = np.diag(shape)
    if not (np.all(np.isfinite(shape)) and np.all(d > 0)):
        return False
    names = list(fit.var_names)
    sd = np.sqrt(np.max([np.diag(c) for c in candidates], axis=0))
    corr = shape / np.sqrt(np.outer(d, d))
    fit.covar = corr * np.outer(sd, sd)
    for i, name in enumerate(names):
        fit.params[name].stderr = float(sd[i])
        fit.params[name].correl = {m: float(corr[i, j]) for j, m in enumerate(names) if j != i}
    return True


def correlated_warning(first: int, reach: int, unit: str) -> str:
    """The fit's warning when its stderr allow for residuals correlated in time."""
    return (f"residuals correlated in time (autocorrelation beyond chance out to {first} {unit}: "
            "compression, slow tracking errors or misfit): stderr from their autocorrelation, "
            f"modelled out to {reach} {unit}, where larger than the white-noise one")


class TimeCorrelated(NamedTuple):
    """What `time_correlated_covariance` found: ``first`` the first lag (samples) at which the
    residuals' autocorrelation fell to chance, ``autocov`` the noise's modelled autocovariance
    per lag 0..reach, ``covariance`` (k, k) the parameters' covariance under it (None when
    J^T J is singular: ``autocov`` is then the residuals' own model, `_acf_model`)."""

    first: int
    autocov: np.ndarray
    covariance: np.ndarray | None


def time_correlated_covariance(jac: np.ndarray, resid: np.ndarray, time_index: np.ndarray,
                               series_index: np.ndarray) -> TimeCorrelated | None:
    """The parameters' covariance (k, k) of a least-squares fit with Jacobian ``jac`` (m, k)
    and residuals ``resid`` (m,), allowing for noise correlated in time within each series;
    None when the residuals are white (`residual_correlation`).

    time_index, series_index (n_data,): sample number in time and series number of the first
    n_data residuals (rows past n_data, priors, count as independent). The residuals count
    where the parameters are determined (`influence_weights`) and the noise's covariance is
    the one whose expected residual autocovariance after the fit matches theirs
    (`absorbed_noise_covariance`), out to `_MATCHED_LAGS` times the first lag at chance (at
    most a quarter of the record)."""
    n_data = np.asarray(time_index).size
    weights = influence_weights(jac)[:n_data]
    timed = residual_correlation(resid[:n_data], time_index, series_index, weights)
    if timed is None:
        return None
    max_lag = min(_MATCHED_LAGS * timed[0], (int(np.max(time_index)) + 1) // 4)
    absorbed = absorbed_noise_covariance(jac, resid[:n_data], time_index, series_index,
                                         weights, max_lag)
    if absorbed is None:
        return TimeCorrelated(timed[0], timed[1], None)
    return TimeCorrelated(timed[0], absorbed[0], absorbed[1])


class Widened(NamedTuple):
    """What `correlated_noise_covariance` did: ``first`` the first lag (samples) at which the
    residuals' autocorrelation fell to chance (`white_level`) and ``reach`` the last lag
    modelled (both None when the residuals were white), ``extra`` the largest factor by which
    the caller's extra covariance raised a stderr above the other estimates (None when it
    raised none)."""

    first: int | None
    reach: int | None
    extra: float | None


def correlated_noise_covariance(
    fit, residual: Callable, time_index: np.ndarray, series_index: np.ndarray,
    *, extra: Callable[[np.ndarray, np.ndarray], np.ndarray | None] | None = None,
) -> Widened | None:
    """Replace an lmfit result's covariance by one that allows for residuals correlated in
    time (and, with ``extra``, for another source of error); None when nothing was replaced
    (white residuals and no ``extra``, or no covariance to replace).

    The white-noise covariance (J^T J)^-1 counts every sample as independent. Compression, a
    tracker's slow errors and a misfit make neighbouring frames' residuals alike, so the data
    hold fewer independent samples. The estimator's covariance is then B J^T C J B with
    B = (J^T J)^-1 and C the noise covariance in time within each series: white plus a
    mixture of AR(1)s, chosen so that the residuals' autocovariance it predicts after the
    fit, (I - H) C (I - H), matches theirs (`absorbed_noise_covariance`; the fit absorbs the
    slow part of the noise).
    On AR(1) noise (rho 0.5 to 0.95) the truss fit's rms z per parameter went from 0.9 to 1.9
    with C matched to the residuals themselves to 0.8 to 1.5, a snap's stderr from 0.80 to
    1.06 to 1.14 of the true C's (median, lag-one 0.9); Newey-West's tapered sum of the
    scores' autocovariances gave 1.5 to 2.2 (the scores of a least-squares fit sum to zero,
    which biases long lags towards it). Each
    stderr is the largest of the estimates (this never makes one smaller), the correlations
    those of the last one used (``extra``'s where it raised a stderr, else the sandwich's).

    residual: params -> weighted residual vector (m,), as minimised. time_index, series_index:
    (n_data,) integer sample number in time and series number of its first n_data entries;
    entries past n_data (priors) count as independent. extra: (jacobian (m, k), residuals (m,))
    -> a further covariance estimate (k, k) or None, e.g. a jackknife over series.
    """
    if not getattr(fit, "errorbars", False) or fit.covar is None:
        return None
    resid = np.asarray(residual(fit.params), dtype=float)
    n_data = np.asarray(time_index).size
    if resid.size < n_data:
        return None
    jac = central_jacobian(residual, fit, resid)
    if jac is None:
        return None
    timed = time_correlated_covariance(jac, resid, time_index, series_index)
    if timed is None and extra is None:
        return None
    candidates = [np.asarray(fit.covar)]
    if timed is not None and timed.covariance is not None:
        candidates.append(timed.covariance)
    more = extra(jac, resid) if extra is not None else None
    factor = None
    if more is not None:
        # used only where it raises a stderr: its correlations (a jackknife's, from a dozen
        # series) are noisier than the sandwich's
        others = np.max([np.diag(c) for c in candidates], axis=0)
        ratio = np.sqrt(np.diag(more) / others)
        if np.all(np.isfinite(ratio)) and np.max(ratio) > 1.0:
            candidates.append(more)
            factor = float(np.max(ratio))
    if len(candidates) == 1 or not widen_covariance(fit, candidates, candidates[-1]):
        return None
    if timed is None:
        return Widened(None, None, factor)
    return Widened(timed.first, timed.autocov.size - 1, factor)
