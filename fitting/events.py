"""Snap times of measured series (DESIGN.md section 4).

A strip cell snaps when its |lateral strain| first reaches the snap threshold after the reference
frame; a unit cell snaps when psi crosses zero. The snap is slow against the frame rate, so the
two frames around a raw crossing of a noisy series are several frames off. Here the crossing is
found with hysteresis on a lightly smoothed copy of the series (so noise cannot fake or hide a
crossing), and its time is then estimated from a least-squares polynomial fitted to the raw
samples over a window chosen from the series' own rise: the samples whose smoothed value lies
within a fixed fraction of the step on either side of the level. The crossing's standard error
comes from the fit's covariance (residual-based noise level) divided by the local slope, and is
at least the one that allows for residuals correlated in time (`_stats.time_correlated_covariance`,
as the chain and truss fits: the noise whose expected residual autocovariance after the fit
matches theirs). Measured on chain snaps at 10 fps in AR(1) noise of lag-one 0.9 (tests): rms z
1.79 with the lag-one inflation used before, 1.00 with this; white noise unchanged. A tracker's
error that is a smooth function of a dot's position (static texture under a slowly moving dot)
is an offset over the whole window, which no fit of the window can see: over a dot's travel
it is a scale error of the series (the strain read 1 + kappa times the true one, the tracker's
``strain_gain_stderr``), which `detect_snap(gain_sigma=)` counts as an offset of
gain_sigma x |level| at the crossing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from ._stats import nan_moving_mean, noise_sigma, time_correlated_covariance

# Fraction of the full step (plateau to plateau) that the fit window spans on each side of the
# level, and the fraction of the distance to the nearer plateau it may use at most: hundreds of
# frames for a slow snap, where a quintic follows the (asymmetric) snap well inside the noise.
# Measured on chain solutions (tau 6 s, 10 fps, strain noise 0.001): a band of 0.3 with degree 5
# gives 0.34 frames RMS with a 0.13-frame bias; a cubic needs a band of 0.15 (0.40 frames RMS).
_BAND_OF_STEP = 0.3
_BAND_OF_PLATEAU = 0.6
# Hysteresis: a crossing counts once the smoothed series is this many of its own noise levels
# past the level, and does not come back this far below within the confirmation span.
_HYSTERESIS_SIGMAS = 4.0
_SMOOTH_WIDTH = 7
_MIN_SAMPLES = 8
# A crossing unseen in a gap is taken from the local fit only while the gap spans at most this
# share of the fit's window: beyond it the polynomials of every degree bridge the hole alike
# (a fast snap: 10 frames missing of a 12-frame rise put 1 in 5 truths beyond 2 stderr).
_GAP_OF_WINDOW = 0.25


@dataclass(frozen=True)
class SnapEvent:
    """One series' snap.

    `t_snap` and `stderr` are in seconds (NaN when the series never snapped, or for `stderr`
    when it cannot be estimated); `index` is the position in the input arrays of the sample
    nearest the snap; `slope` is dy/dt at the crossing in series units per second; `window` is
    the time span (s) of the local fit, `n_fit` its sample count and `degree` its polynomial
    degree; `sign` is +1 when the series rises through the level, -1 when it falls;
    `shared_stderr` (s) is the part of `stderr` common to every snap of the clip (one shift of
    them all, such as an unmeasured codec lag's prior): it moves a kink's onset, not its speed.
    """

    t_snap: float
    stderr: float
    snapped: bool
    message: str
    index: int | None = None
    slope: float = math.nan
    window: tuple[float, float] | None = None
    n_fit: int = 0
    degree: int = 0
    sign: int = 0
    shared_stderr: float = 0.0


def _not_snapped(message: str) -> SnapEvent:
    return SnapEvent(t_snap=math.nan, stderr=math.nan, snapped=False, message=message)


def _first_crossing(z_s: np.ndarray, hysteresis: float, confirm: int) -> int | None:
    """Index of the last sample at or below 0 before the first lasting rise of `z_s` past
    +hysteresis, or None. A rise that falls back below -hysteresis within `confirm` samples is
    noise or a tracking glitch, not a snap, and the search goes on after it."""
    finite = np.isfinite(z_s)
    above = np.flatnonzero(finite & (z_s > hysteresis))
    start = 0
    while True:
        above = above[above >= start]
        if above.size == 0:
            return None
        j = int(above[0])
        ahead = z_s[j : j + confirm]
        fell = np.flatnonzero(np.isfinite(ahead) & (ahead < -hysteresis))
        if fell.size:
            start = j + int(fell[0]) + 1
            continue
        below = np.flatnonzero(finite[:j] & (z_s[:j] <= 0.0))
        if below.size == 0:
            return None  # beyond the level from the first sample: no crossing after the reference
        return int(below[-1])


def _fit_window(z_s: np.ndarray, i0: int, band_lo: float, band_hi: float) -> tuple[int, int]:
    """Inclusive index span around the crossing at i0 where -band_lo < z_s < band_hi (NaN
    samples do not end the span)."""
    n = z_s.size
    left = i0
    while left > 0 and not (z_s[left - 1] <= -band_lo):
        left -= 1
    right = i0 + 1 if i0 + 1 < n else i0
    while right < n - 1 and not (z_s[right + 1] >= band_hi):
        right += 1
    return left, right


def _degree(n: int) -> int:
    """The local fit's polynomial degree for n samples."""
    return 5 if n >= 24 else 3 if n >= 16 else 2 if n >= 8 else 1


def _local_crossing(
    t: np.ndarray, z: np.ndarray, t_guess: float, sigma: float,
    sample_sigma: np.ndarray | None = None, degree: int | None = None,
    index: np.ndarray | None = None,
) -> tuple[float, float, float, int] | None:
    """Zero of a least-squares polynomial through (t, z): (time, stderr, dz/dt, degree).

    sample_sigma: each sample's own noise (n,); the fit is then weighted by it and the stderr
    scaled by the weighted residuals, never below what the stated noise gives. degree: the
    polynomial's (None: `_degree` of the sample count), lowered while no rising root is
    found. index: each sample's frame number (n,) ints (None: consecutive), so that missing
    frames keep the lags of the residuals' autocorrelation right: the stderr is at least the
    one that allows for errors correlated in time (`_stats.time_correlated_covariance`)."""
    n = t.size
    index = np.arange(n) if index is None else np.asarray(index, dtype=int) - int(index[0])
    degree = _degree(n) if degree is None else min(degree, max(n - 1, 0))
    t_c = 0.5 * (t[0] + t[-1])
    scale = max(0.5 * (t[-1] - t[0]), 1e-12)
    x = (t - t_c) / scale
    x_guess = (t_guess - t_c) / scale
    weighted = sample_sigma is not None
    root_w = 1.0 / sample_sigma if weighted else np.ones(n)
    while degree >= 1:
        design = np.vander(x, degree + 1, increasing=True) * root_w[:, None]
        coef, *_ = np.linalg.lstsq(design, z * root_w, rcond=None)
        resid = z * root_w - design @ coef
        dof = n - (degree + 1)
        if weighted:
            # residuals in units of the stated noise: their variance scales the covariance
            s2 = max(float(resid @ resid) / dof, 1.0) if dof >= 5 else 1.0
        else:
            # With a handful of samples the residual variance is itself too noisy to trust.
            s2 = float(resid @ resid) / dof if dof >= 5 else sigma**2
            if not np.isfinite(s2) or s2 <= 0.0:
                s2 = sigma**2 if np.isfinite(sigma) and sigma > 0 else 0.0
        roots = np.polynomial.polynomial.polyroots(coef)
        deriv = np.polynomial.polynomial.polyder(coef)
        real = roots[np.abs(roots.imag) < 1e-9].real
        real = real[(real >= x[0] - 1e-9) & (real <= x[-1] + 1e-9)]
        rising = real[np.polynomial.polynomial.polyval(real, deriv) > 0]
        if rising.size:
            x0 = float(rising[np.argmin(np.abs(rising - x_guess))])
            slope = float(np.polynomial.polynomial.polyval(x0, deriv))
            gram_inv = np.linalg.pinv(design.T @ design)
            jac = x0 ** np.arange(degree + 1)
            var_z = s2 * float(jac @ gram_inv @ jac)
            # Tracked errors persist from frame to frame (a codec's GOP, a dot moving over
            # texture): the window then holds fewer independent samples than frames.
            timed = time_correlated_covariance(design, resid, index, np.zeros(n, dtype=int))
            if timed is not None and timed.covariance is not None:
                var_z = max(var_z, float(jac @ timed.covariance @ jac))
            stderr = math.sqrt(max(var_z, 0.0)) / slope * scale
            return t_c + x0 * scale, stderr, slope / scale, degree
        degree -= 1
    return None


def _gap_bracket(t: np.ndarray, z: np.ndarray, t_est: float, sigma: float, min_missing: int
                 ) -> tuple[int, int] | None:
    """The finite samples (a, b) on either side of ``t_est`` when at least ``min_missing``
    samples are missing between them and z[a], z[b] lie on the level's two sides (within two
    noise levels): the crossing then happened unseen between t[a] and t[b] (a dot lost in the
    snap's blur, a covered frame; or between two frames, with ``min_missing`` 0). None
    otherwise."""
    finite = np.flatnonzero(np.isfinite(z))
    k = int(np.searchsorted(t[finite], t_est, side="right"))
    if k == 0 or k == finite.size:
        return None
    a, b = int(finite[k - 1]), int(finite[k])
    if b - a < 1 + min_missing or z[a] > 2.0 * sigma or z[b] < -2.0 * sigma:
        return None
    return a, b


def _within_gap(t: np.ndarray, z: np.ndarray, a: int, b: int, sigma: float,
                fit: tuple[float, float, float] | None) -> tuple[float, float]:
    """Crossing time and stderr (s) for a crossing unseen between samples a and b, from the
    fit's estimate ``fit`` = (time, stderr, slope) inside the gap, or None: its Gaussian
    truncated to the gap (uniform: the midpoint and gap / sqrt(12) without a fit). The gap's
    ends are widened by the time the series takes to move by what its edge samples leave
    uncertain (within two noise levels of the level, on a slow snap), so a noisy edge sample
    cannot shut the truth out."""
    slope = fit[2] if fit is not None else (z[b] - z[a]) / (t[b] - t[a])
    lo, hi = float(t[a]), float(t[b])
    if slope > 0:
        lo -= max(z[a] + 2.0 * sigma, 0.0) / slope
        hi += max(2.0 * sigma - z[b], 0.0) / slope
    if fit is not None and fit[1] > 0:
        lo_z, hi_z = (lo - fit[0]) / fit[1], (hi - fit[0]) / fit[1]
        # a fit far outside the gap contradicts the data's sides: the gap alone then
        if stats.norm.cdf(hi_z) - stats.norm.cdf(lo_z) > 1e-3:
            mean, var = stats.truncnorm.stats(lo_z, hi_z, loc=fit[0], scale=fit[1],
                                              moments="mv")
            return float(mean), math.sqrt(float(var))
    return 0.5 * (lo + hi), (hi - lo) / math.sqrt(12.0)


def _oriented_snap(
    t: np.ndarray, z: np.ndarray, sigma: float, orientation: int, offset: int,
    offset_sigma: float = 0.0, sample_sigma: np.ndarray | None = None,
) -> SnapEvent:
    """Snap of the series z (rising through 0) with samples t; indices shifted by `offset`;
    `offset_sigma` is the uncertainty of the series' zero, common to all samples;
    `sample_sigma` (n,) each sample's noise, when it varies along the series."""
    z_s = nan_moving_mean(z, _SMOOTH_WIDTH)
    sigma_s = sigma / math.sqrt(_SMOOTH_WIDTH)
    hysteresis = _HYSTERESIS_SIGMAS * sigma_s
    i0 = _first_crossing(z_s, hysteresis, confirm=3 * _SMOOTH_WIDTH)
    if i0 is None:
        first = z_s[np.isfinite(z_s)][:1]
        if first.size and first[0] > hysteresis:
            return _not_snapped("already past the level at the reference frame")
        return _not_snapped("never crossed (with hysteresis against noise)")
    z_lo = float(np.nanpercentile(z_s, 1.0))
    z_hi = float(np.nanpercentile(z_s, 99.0))
    d_lo, d_hi = max(-z_lo, 0.0), max(z_hi, 0.0)
    band_lo = max(min(_BAND_OF_STEP * (d_lo + d_hi), _BAND_OF_PLATEAU * d_lo), 2.0 * sigma_s)
    band_hi = max(min(_BAND_OF_STEP * (d_lo + d_hi), _BAND_OF_PLATEAU * d_hi), 2.0 * sigma_s)
    left, right = _fit_window(z_s, i0, band_lo, band_hi)
    keep = np.arange(left, right + 1)
    keep = keep[np.isfinite(z[keep])]
    if keep.size < 4:
        # A fast snap: the two finite samples on each side of the crossing.
        finite = np.flatnonzero(np.isfinite(z))
        k = int(np.searchsorted(finite, i0, side="right"))
        keep = finite[max(k - 2, 0) : k + 2]
    # First guess: where the smoothed series passes 0 between i0 and the next finite sample.
    nxt = i0 + 1
    while nxt < z_s.size - 1 and not np.isfinite(z_s[nxt]):
        nxt += 1
    a, b = z_s[i0], z_s[nxt] if nxt < z_s.size else np.nan
    frac = a / (a - b) if np.isfinite(b) and b != a else 0.0
    t_guess = t[i0] + float(np.clip(frac, 0.0, 1.0)) * (t[min(nxt, t.size - 1)] - t[i0])
    keep_sigma = None if sample_sigma is None else sample_sigma[keep]
    local = _local_crossing(t[keep], z[keep], t_guess, sigma, keep_sigma, index=keep)
    # without a local fit, even a crossing between two neighbouring samples is timed by them
    gap = _gap_bracket(t, z, t_guess if local is None else local[0], sigma,
                       min_missing=0 if local is None else 1)
    if gap is not None:
        return _gap_snap(t, z, gap, sigma, local, keep, keep_sigma, t_guess, orientation,
                         offset, offset_sigma)
    if local is None:
        return SnapEvent(
            t_snap=t_guess,
            stderr=math.nan,
            snapped=True,
            message="crossing from the smoothed series; the local fit found no rising root",
            index=offset + i0,
            window=(float(t[keep[0]]), float(t[keep[-1]])),
            n_fit=int(keep.size),
            sign=orientation,
        )
    t_snap, stderr, slope, degree = local
    if offset_sigma > 0.0:
        # an error common to the whole series shifts the crossing by offset / slope
        stderr = math.hypot(stderr, offset_sigma / abs(slope))
    if keep.size < _MIN_SAMPLES:
        # A snap within a frame or two: the curve between the frames is not seen, so the
        # crossing is known only to within the frame interval (uniform: dt / sqrt(12)).
        dt = float(np.median(np.diff(t[keep])))
        stderr = math.hypot(stderr, dt / math.sqrt(12.0))
    nearest = int(np.argmin(np.abs(t - t_snap)))
    return SnapEvent(
        t_snap=float(t_snap),
        stderr=float(stderr),
        snapped=True,
        message="ok",
        index=offset + nearest,
        slope=float(orientation * slope),
        window=(float(t[keep[0]]), float(t[keep[-1]])),
        n_fit=int(keep.size),
        degree=degree,
        sign=orientation,
    )


def _gap_snap(t: np.ndarray, z: np.ndarray, gap: tuple[int, int], sigma: float,
              local: tuple[float, float, float, int] | None, keep: np.ndarray,
              keep_sigma: np.ndarray | None, t_guess: float, orientation: int, offset: int,
              offset_sigma: float) -> SnapEvent:
    """The snap of a series whose crossing lies in the gap between samples ``gap`` = (a, b).

    The local fit's curve is not seen inside the gap: its crossing there counts only with the
    spread of the next higher degree's crossing added (a polynomial's course through a hole
    in its data is what its degree makes it), and not at all from a straight line, when the
    gap spans over `_GAP_OF_WINDOW` of the window or when the higher degree has no crossing;
    either way the estimate is kept inside the gap (`_within_gap`). On a chain's snaps at
    10 fps (rise 12 to 300 frames, strain noise 0.001) with 1 to 10 frames missing over the
    crossing, the plain local fit gave no stderr in up to 31 of 40 events and, where it gave
    one, rms pulls up to 4.5 (2-stderr coverage 0 to 0.36 on the fast snaps); with this,
    every event has a stderr, coverage 0.93 to 1.00 and rms pull 0.88 to 1.22."""
    a, b = gap
    fit = None
    # the degree the window's span would have without the gap: fewer samples are no reason
    # for a stiffer curve across it
    span = int(keep[-1] - keep[0]) + 1
    degree = _degree(span)
    local = _local_crossing(t[keep], z[keep], t_guess if local is None else local[0], sigma,
                            keep_sigma, degree=degree, index=keep) if degree >= 2 else local
    if local is not None and local[3] >= 2 and b - a <= _GAP_OF_WINDOW * span:
        higher = _local_crossing(t[keep], z[keep], local[0], sigma, keep_sigma,
                                 degree=local[3] + 1, index=keep)
        if higher is not None and higher[3] > local[3]:
            fit = (local[0], math.hypot(local[1], local[0] - higher[0]), local[2])
    if fit is not None and offset_sigma > 0.0:
        fit = (fit[0], math.hypot(fit[1], offset_sigma / abs(fit[2])), fit[2])
    t_snap, stderr = _within_gap(t, z, a, b, sigma, fit)
    missing = b - a - 1
    how = "the local fit" if fit is not None else "the gap alone (no usable local fit)"
    where = (f"within a gap of {missing} missing samples" if missing else
             "between two samples, the local fit finding no rising root")
    return SnapEvent(
        t_snap=t_snap,
        stderr=stderr,
        snapped=True,
        message=f"crossing unseen, {where}: from {how}",
        index=offset + int(np.argmin(np.abs(t - t_snap))),
        slope=float(orientation * local[2]) if local is not None else math.nan,
        window=(float(t[keep[0]]), float(t[keep[-1]])),
        n_fit=int(keep.size),
        degree=local[3] if local is not None else 0,
        sign=orientation,
    )


def detect_snap(
    t: np.ndarray,
    y: np.ndarray,
    *,
    threshold: float | None = None,
    level: float | None = None,
    reference_index: int = 0,
    sigma: float | np.ndarray | None = None,
    offset_sigma: float = 0.0,
    gain_sigma: float = 0.0,
) -> SnapEvent:
    """Snap time of one series.

    t: sample times in seconds, shape (n,), increasing (NaN times drop their samples).
    y: the series, shape (n,); NaN gaps are tolerated.
    threshold: strip mode, the |y| (strain) that counts as a snap, reached from either side.
    level: cell mode, the value whose crossing is the snap (0.0 for psi); it wins over
      `threshold` when both are given. The crossing's direction is read from the series' start.
    reference_index: samples before it are ignored (the strain's reference frame).
    sigma: the series' noise level; estimated from second differences when omitted. An array
      (n,) gives each sample's own noise (where it varies along the series, as psi's does
      near a face-on crossing): the local fit is then weighted by it.
    offset_sigma: uncertainty of the series' zero common to all samples, added to the stderr
      as offset_sigma / |slope|. A strain measured against a single reference frame carries
      that frame's noise in every sample (about the per-frame strain noise): pass it here to
      have t_snap_stderr_s cover the crossing of the true strain (default 0: an exact zero).
    gain_sigma: relative uncertainty of the series' scale, common to all samples (a strain
      read 1 + kappa times the true one over the whole clip, kappa of this sd: a static
      texture under the tracked dots, ``tracking.dots.track_strip``'s strain_gain_stderr):
      the crossing of the level (the threshold) is then off by gain_sigma x |level| in the
      series' units, an offset added to offset_sigma in quadrature (nothing for psi's 0).
    Never raises on data: a series that never snaps (or has too few samples) gives
    `snapped=False` with the reason in `.message`.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != y.shape:
        raise ValueError(f"t and y must be 1-D of equal length, got {t.shape} and {y.shape}")
    if threshold is None and level is None:
        raise ValueError("detect_snap needs a threshold (strip) or a level (cell)")
    start = max(int(reference_index), 0)
    tt, yy = t[start:], y[start:].copy()
    yy[~np.isfinite(tt)] = np.nan
    good = np.isfinite(yy)
    if np.count_nonzero(good) < _MIN_SAMPLES:
        return _not_snapped(f"only {np.count_nonzero(good)} finite samples after the reference")
    if np.any(np.diff(tt[np.isfinite(tt)]) <= 0):
        raise ValueError("sample times must increase")
    # Interpolate NaN times from their neighbours so that index and time stay aligned.
    if not np.all(np.isfinite(tt)):
        idx = np.arange(tt.size)
        ok = np.isfinite(tt)
        tt = np.interp(idx, idx[ok], tt[ok])
    sample_sigma = None
    if sigma is not None and np.ndim(sigma) == 1:
        per_sample = np.asarray(sigma, dtype=float)
        if per_sample.shape != t.shape:
            raise ValueError(f"sigma per sample must match t, got {per_sample.shape} and {t.shape}")
        per_sample = per_sample[start:]
        ok = np.isfinite(per_sample) & (per_sample > 0)
        sigma = float(np.median(per_sample[ok])) if ok.any() else None
        if ok.any():
            sample_sigma = np.where(ok, per_sample, sigma)
    noise = float(sigma) if sigma is not None else noise_sigma(yy)
    if not np.isfinite(noise) or noise <= 0.0:
        noise = 1e-12 * max(float(np.nanmax(np.abs(yy))), 1.0)

    if gain_sigma > 0:
        # a scale error moves the series at its crossing by gain x level: an offset there
        crossed = float(level) if level is not None else float(threshold)
        offset_sigma = math.hypot(offset_sigma, gain_sigma * crossed)
    if level is not None:
        z = yy - float(level)
        head = z[good][:_SMOOTH_WIDTH]
        tail = z[good][-_SMOOTH_WIDTH:]
        margin = _HYSTERESIS_SIGMAS * noise / math.sqrt(_SMOOTH_WIDTH)
        start_side = np.median(head)
        if abs(start_side) > margin:
            orientation = -1 if start_side > 0 else 1
        elif abs(np.median(tail)) > margin:
            orientation = 1 if np.median(tail) > 0 else -1
        else:
            return _not_snapped(f"never leaves the level {level:g} beyond the noise")
        return _oriented_snap(tt, orientation * z, noise, orientation, start, offset_sigma,
                              sample_sigma)

    thr = float(threshold)
    if not thr > 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    found = [_oriented_snap(tt, s * yy - thr, noise, s, start, offset_sigma, sample_sigma)
             for s in (1, -1)]
    snapped = [ev for ev in found if ev.snapped]
    if not snapped:
        past = [ev.message for ev in found if ev.message.startswith("already")]
        return _not_snapped(
            f"|y| already at or past the threshold {thr:g} at the reference frame" if past
            else f"|y| never reached the threshold {thr:g}"
        )
    return min(snapped, key=lambda ev: ev.t_snap)


def detect_snaps(
    t: np.ndarray,
    Y: np.ndarray,
    *,
    threshold: float | None = None,
    level: float | None = None,
    reference_index: int = 0,
    sigma: float | np.ndarray | None = None,
    offset_sigma: float | np.ndarray = 0.0,
    gain_sigma: float | np.ndarray = 0.0,
) -> list[SnapEvent]:
    """`detect_snap` for each column of Y (n_t, n_series); sigma scalar, one per column or one
    per sample (n_t, n_series); offset_sigma and gain_sigma scalar or one per column (NaN:
    0)."""
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 2:
        raise ValueError(f"Y must be (n_t, n_series), got shape {Y.shape}")
    if sigma is not None and np.ndim(sigma) == 2:
        per_sample = np.asarray(sigma, dtype=float)
        if per_sample.shape != Y.shape:
            raise ValueError(f"sigma per sample must match Y, got {per_sample.shape}")
        sigmas = list(per_sample.T)
    else:
        levels = np.broadcast_to(
            np.asarray(np.nan if sigma is None else sigma, dtype=float), (Y.shape[1],)
        )
        sigmas = [float(v) if np.isfinite(v) else None for v in levels]
    offsets = np.broadcast_to(np.asarray(offset_sigma, dtype=float), (Y.shape[1],))
    gains = np.broadcast_to(np.asarray(gain_sigma, dtype=float), (Y.shape[1],))
    return [
        detect_snap(
            t,
            Y[:, j],
            threshold=threshold,
            level=level,
            reference_index=reference_index,
            sigma=sigmas[j],
            offset_sigma=float(offsets[j]) if np.isfinite(offsets[j]) else 0.0,
            gain_sigma=float(gains[j]) if np.isfinite(gains[j]) else 0.0,
        )
        for j in range(Y.shape[1])
    ]
