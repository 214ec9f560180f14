"""The lag of lossy inter-frame video behind the scene, measured at its keyframes, and snap
times freed of it.

H.264 (like MPEG-4 and HEVC) codes most frames as corrections to earlier ones, and at the rates
lab cameras use, the correction for a slow motion is partly quantised away: a dot that moves
0.01 to 0.05 px per frame is drawn where it was a few frames before until the encoder catches
up. A keyframe is coded from scratch and shows the scene where it is. So at every keyframe a
moving series jumps ahead by (delay x velocity): a quadratic through the inter-coded frames on
both sides of the keyframe falls short of the keyframe's own sample by that much. The
regression of those jumps on the series' velocities there (the quadratic's slope) measures the
delay, from the clip itself, whatever the encoder and its settings.

The quadratic runs through as many frames after the keyframe as before it. The codec's error
also wanders from frame to frame (blocks held, then updated, as the dots drift across the pixel
grid), and a line through the frames before the keyframe alone, extrapolated to it, moves its
value there against its slope by that wander's slope: on a 30 fps lab-look strip at crf 23 the
jumps then read a lag of -2.9 frames where the codec's is +0.7 (measured against the lossless
track of the same frames), and -0.3 to -2.8 frames on five more encodes of it where the codec's
is -0.1 to +0.9. A centred fit's value at its centre does not depend on its odd part; its
quadratic term follows a snap's curvature (a centred line missed it by twice the
extrapolated line's miss: 4.0 +- 0.9 frames on the 10 fps sample at crf 23, truth 2.8). On
twelve encodes of two 30 fps lab-look strips (crf 18 and 23, keyframes every 30, 60 and 250
frames) the quadratic reads within 0.9 of its stderr of the codec's lag (-0.55 to +1.17
frames), and on the 10 fps sample 1.4, 3.4, 3.5 and 4.7 frames where the truth is 1.3, 2.8,
3.4 and 4.6.

Measured on rendered 12-cell strips (dots moving about 0.03 px per frame, libx264 with keyframes
250 frames apart): snap times late by 1.2 frames at crf 18 and 2.7 to 4.5 frames at crf 23
(with and without B-frames, deblocking, zerolatency tuning), while an all-intra encode of the
same frames is unbiased (-0.2 frames). After each keyframe the delay grows by 0.7 to 1 frame per
frame (skipped blocks hold the keyframe's image), overshoots the clip's level and settles back
to it (measured per phase against lossless tracks of the same frames, 10 fps sample scene and 30
fps lab strip, crf 18 to 28: 1.15 to 1.4 times the level 7 to 12 frames after the keyframe at
10 fps, up to twice it 4 frames after at 30 fps and crf 23); where keyframes come so often that
it never settles (every 10 frames at crf 23) the snaps are timed from the keyframes alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from scipy.ndimage import correlate1d

from ._stats import noise_sigma
from .events import SnapEvent, detect_snaps

__all__ = ["KeyframeJumps", "CodecDrift", "CompressionLag", "PRIOR_LAG_FRAMES",
           "UNMEASURED_LAG_NOTE", "keyframe_jumps", "keyframe_drift", "measure_lag",
           "local_velocity", "lag_correction", "compensated_snaps"]

# Frames on each side of a keyframe that its quadratic uses (4.5 s at 10 fps, 1.5 s at 30 fps:
# 30 frames gave 1.2 and 3.3 frames on the 10 fps sample where the truth is 1.3 and 2.8).
_WINDOW = 45
_MIN_SAMPLES = 8
# A series counts as moving at a keyframe when its velocity is this many standard errors from 0.
_MOVING_SIGMAS = 3.0
_MIN_JUMPS = 3
# ... and at this many keyframes at least: the jumps at one keyframe share its coding
_MIN_JUMP_KEYFRAMES = 3
# Time the snaps from keyframes alone when keyframes come less than this many delays apart: the
# delay is then still building up at most frames, and no single value describes it.
_KEYFRAMES_ONLY_GOP_IN_DELAYS = 4.0
_MIN_KEYFRAMES = 16
# The delay at one snap scatters about the clip's mean delay by this share of it: measured on
# the 10 fps sample's six lossy encodes (crf 18 to 28, B-frames or not, zerolatency, keyframes
# every 10 or 250), each snap's own delay against the truth: 24 to 54 % (crf 23: 1.1 to 4.4
# frames about 2.8), the snap's speed and its place between keyframes. Knowing each snap's own
# delay, its time is right to 0.3 to 0.6 frames (within its detection stderr).
_DELAY_SCATTER = 0.4
# Where the lag cannot be measured (fewer than _MIN_JUMP_KEYFRAMES keyframes past the first),
# it is taken as 0 +- this many frames, so that 2 stderr span the lags measured on encodes of
# known truth: 0.8 to 4.5 frames on the 10 fps sample's seven libx264 encodes (crf 18 to 28,
# benchmarks/RESULTS.md "codec lag (compression)"), -0.55 to +1.17 on twelve encodes of the 30
# fps lab-look strips (this module's text), 0.8, 1.2 and 1.9 frames on a 20 fps 6-cell strip
# through libx264 crf 20, crf 23 and libx265 at their default keyframe spacing (tracked strain
# minus the lossless master's, regressed on its velocity; snaps there late by 0.4 to 0.8).
PRIOR_LAG_FRAMES = 2.5
# The codec's drift: the level the inter-coded frames reach above the keyframes' is read from a
# line through this many inter-coded frames before each keyframe past the first (after the
# keyframe before it), extrapolated to it, less the keyframe's sample; at least this many
# samples in that line, and this many jumps in all.
_DRIFT_WINDOW = 10
_MIN_DRIFT_SAMPLES = 4
_MIN_DRIFT_JUMPS = 3
# The drift's rise after a keyframe (see ``_rise``), measured on the team renderer's 6-cell strip
# (the share of the level at the interval's end reached p frames after its keyframe, pooled
# over cells): libx264 crf 23, keyframes 250 apart: 0.03, 0.23, 0.46, 0.64, 0.80 at p = 1, 4,
# 12, 40, 100 (this shape: 0.05, 0.15, 0.31, 0.56, 0.77); crf 20 alike; keyframes every 30:
# 0.09, 0.70, 0.73 at 1, 4, 12 (0.09, 0.30, 0.60); libx265 and zerolatency rise further through
# the interval (1.1 to 2.5 by its end).
_DRIFT_RISE_FRAMES = 5.0
# The words compensated_snaps adds to a snap's message when its stderr carries that prior.
UNMEASURED_LAG_NOTE = "unmeasured codec lag"


class KeyframeJumps(NamedTuple):
    """Per keyframe and series with a usable fit around it, arrays (m,): ``frame`` (index of
    the keyframe), ``series`` (column), ``jump`` (the keyframe's sample minus the fit's value
    there, series units), ``jump_var`` (its variance), ``velocity`` (the fit's slope there,
    units per second) and ``velocity_stderr``."""

    frame: np.ndarray
    series: np.ndarray
    jump: np.ndarray
    jump_var: np.ndarray
    velocity: np.ndarray
    velocity_stderr: np.ndarray


def _rise(phase: np.ndarray, length: np.ndarray | float) -> np.ndarray:
    """The share of a keyframe interval's drift reached ``phase`` frames after its keyframe,
    in an interval of ``length`` frames: log(1 + phase / a) / log(1 + length / a), a =
    _DRIFT_RISE_FRAMES (0 at the keyframe, 1 at the next)."""
    a = _DRIFT_RISE_FRAMES
    # rows before the first keyframe (a clip tracked from a later reference frame, a stream
    # cut mid-GOP) have a negative phase: no drift reached, and no log of a negative
    return np.clip(np.log1p(np.maximum(np.asarray(phase, float), 0.0) / a)
                   / np.log1p(np.maximum(np.asarray(length, float), 1.0) / a), 0.0, 1.0)


@dataclass(frozen=True)
class CodecDrift:
    """How far the inter-coded frames of a lossy video sit from its keyframes, alike in every
    series, per keyframe interval: ``keyframe`` (m,) the keyframes' frame indices, ``offset``
    (m,) the level (series units) of the inter-coded frames after each one up to the next,
    ``stderr`` (m,) its uncertainty, ``measured`` (m,) whether the interval's own end point
    (the jumps at the keyframe after it) measured it, and ``n_jumps`` the jumps used."""

    keyframe: np.ndarray
    offset: np.ndarray
    stderr: np.ndarray
    measured: np.ndarray
    n_jumps: int

    def per_frame(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The drift and its stderr at each of ``n`` frames (n,), 0 at the keyframes: each
        interval's level reached along ``_rise`` from its keyframe to the next, with half the
        level's part not yet reached in the stderr (the rise's shape is not measured)."""
        frames = np.arange(n)
        which = np.searchsorted(self.keyframe, frames, side="right") - 1
        inter = (which >= 0) & ~np.isin(frames, self.keyframe)
        idx = np.clip(which, 0, None)
        ends = np.r_[self.keyframe[1:], self.keyframe[-1]
                     + (np.median(np.diff(self.keyframe)) if self.keyframe.size > 1 else n)]
        start = self.keyframe[idx]
        r = _rise(frames - start, ends[idx] - start)
        level = self.offset[idx]
        sd = np.hypot(self.stderr[idx] * r, 0.5 * np.abs(level) * (1.0 - r))
        return np.where(inter, level * r, 0.0), np.where(inter, sd, 0.0)

    def removed(self, Y: np.ndarray) -> np.ndarray:
        """Y (n, k) with the offset taken out of the inter-coded frames."""
        return Y - self.per_frame(Y.shape[0])[0][:, None]


@dataclass(frozen=True)
class CompressionLag:
    """Delay of the inter-coded frames behind the scene.

    ``lag_s`` the mean delay (s; NaN when it cannot be measured), ``stderr_s`` its standard
    error, ``spread_s`` the scatter of single snaps' delays about it (the part of the delay that
    changes from snap to snap; at least 40 % of the delay and a frame), ``n_jumps`` the jumps of
    moving series that measured it, ``gop_frames`` the median spacing of keyframes (1 for
    intra-only video), ``keyframes_only`` True when snaps should be timed from the keyframes
    alone, ``message`` one line for the report, and ``drift`` the codec's drift (None where
    no keyframe past the first measures it), which the lag was measured without.
    """

    lag_s: float
    stderr_s: float
    spread_s: float
    n_jumps: int
    gop_frames: float
    keyframes_only: bool
    message: str
    drift: CodecDrift | None = None

    @property
    def measured(self) -> bool:
        return bool(np.isfinite(self.lag_s))


def keyframe_jumps(t_s: np.ndarray, Y: np.ndarray, keyframe: np.ndarray, *,
                   sigma: float | np.ndarray, window: int = _WINDOW) -> KeyframeJumps:
    """The jump of every series at every keyframe past the first: the keyframe's sample minus a
    quadratic's value there, fitted to the inter-coded frames among the ``window`` frames on
    either side of it (as many on each side: fewer near the clip's ends). Where keyframes come
    more often than ``window``, the fit runs through several keyframe intervals and the jump
    measures the delay averaged over them.

    t_s (n,) seconds, Y (n, k), keyframe (n,) bool, sigma: noise of each series (scalar or (k,)).
    """
    t = np.asarray(t_s, dtype=float)
    Y = np.asarray(Y, dtype=float)
    key = np.flatnonzero(np.asarray(keyframe, dtype=bool))
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), (Y.shape[1],))
    inter = ~np.asarray(keyframe, dtype=bool)
    rows = []
    for k in key[1:]:
        half = min(window, k, t.size - 1 - k)
        if half < 1 or not np.isfinite(t[k]):
            continue
        # centred on the keyframe, the fit's value there does not move with its slope: the
        # codec's wander tilts it without biasing the jump (see the module's text)
        span = np.r_[k - half:k, k + 1:k + half + 1]
        span = span[inter[span]]
        # a quadratic follows a snap's curvature (a centred line misses it)
        for j, coef, inv in _fits_at(t, Y, k, span, sig, 2, _MIN_SAMPLES):
            cov = inv * sig[j] ** 2
            rows.append((k, j, Y[k, j] - coef[0], sig[j] ** 2 + cov[0, 0], coef[1],
                         math.sqrt(cov[1, 1])))
    cols = np.array(rows, dtype=float).reshape(-1, 6).T
    return KeyframeJumps(cols[0].astype(int), cols[1].astype(int), *cols[2:])


def _fits_at(t: np.ndarray, Y: np.ndarray, k: int, span: np.ndarray, sig: np.ndarray,
             degree: int, min_samples: int):
    """Per series j with a finite sample at frame ``k`` and a positive noise ``sig[j]``: the
    polynomial of ``degree`` in time from frame k through its finite samples among the frames
    ``span`` (at least ``min_samples``), as (j, coefficients in increasing order, inverse of the
    design's normal matrix)."""
    dt = t[span] - t[k]
    for j in np.flatnonzero(np.isfinite(Y[k]) & np.isfinite(sig) & (sig > 0)):
        good = np.isfinite(Y[span, j]) & np.isfinite(dt)
        if np.count_nonzero(good) < min_samples:
            continue
        design = np.vander(dt[good], degree + 1, increasing=True)
        coef = np.linalg.lstsq(design, Y[span, j][good], rcond=None)[0]
        yield j, coef, np.linalg.inv(design.T @ design)


def keyframe_drift(t_s: np.ndarray, Y: np.ndarray, keyframe: np.ndarray, *,
                   sigma: float | np.ndarray) -> CodecDrift | None:
    """The codec's drift (see CodecDrift), from the jumps of the series at every keyframe past
    the first: a line through the ``_DRIFT_WINDOW`` inter-coded frames before it (after the
    keyframe ahead of them), extrapolated to it, less its sample. Each interval's level is the
    median of the jumps at its end (series clearly moving there left out: their lag x velocity
    jumps too), shrunk towards 0 by its own noise (by 1 - stderr^2 / median^2, never below 0:
    a level within its noise is mostly noise); an interval without a measured end (the last
    one) takes the mean of the measured levels, with a stderr of their scatter (the level
    itself while fewer than three measure it). None where no keyframe past the first has
    ``_MIN_DRIFT_JUMPS`` jumps.

    What it models, measured (the encode's strain minus the render's truth or a lossless track
    of the same frames): on a 20 fps 6-cell strip of the team renderer through libx264 crf 20
    to 28, zerolatency, veryfast, libx265 (keyframes 250 frames apart) and crf 23 with
    keyframes every 30 and 60 frames, every cell's inter-coded frames drift to a level of
    +0.0006 to +0.0021 (mean over cells and frames; within 4 to 60 frames of a keyframe) and
    fall back to 0 at the next, where the lossless track errs by 0.00024 RMS; lag x velocity
    is 24 to 54 % of the error's
    mean square, and the tracker's stated error (from the cells' mid-points, which a level
    common to every cell's two dots does not move) misses the level. On the tests'
    independent lab look (30 and 25 fps, 6 cells) the cells' errors before a keyframe are as
    large (0.001 to 0.004) but of either sign, with no common level: the shrinkage keeps
    those clips as they were (strain RMS within 4 %). The level rises slowly through a long
    interval (libx264 crf 23, keyframes 250 apart: 0.002 at its end, 0.0013 its mean), so it is
    taken out along ``_rise``, not as a step (which put the strain's RMS error at 0.00125
    where this gives 0.00106), the part not yet reached half in the stderr. Through the pipeline
    (benchmarks/compression.py ``codec_drift``, eight encodes of that strip) the strain's RMS
    error fell by 10 to 36 %, the snaps' mean lateness from -1.05..+1.89 frames to -0.53..+0.78
    and the chain fit's tau error from -10.6..-1.8 % to -3.8..+5.5 %.

    t_s (n,) seconds, Y (n, k), keyframe (n,) bool, sigma: noise of each series (scalar or (k,)).
    """
    t = np.asarray(t_s, dtype=float)
    Y = np.asarray(Y, dtype=float)
    key = np.flatnonzero(np.asarray(keyframe, dtype=bool))
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), (Y.shape[1],))
    lag_s = PRIOR_LAG_FRAMES * float(np.nanmedian(np.diff(t)))
    level = np.full(key.size, np.nan)
    level_sd = np.full(key.size, np.nan)
    used = 0
    for i in range(1, key.size):
        k = key[i]
        span = np.arange(max(key[i - 1] + 1, k - _DRIFT_WINDOW), k)
        if span.size < _MIN_DRIFT_SAMPLES or not np.isfinite(t[k]):
            continue
        jumps, noise = [], []
        for j, coef, inv in _fits_at(t, Y, k, span, sig, 1, _MIN_DRIFT_SAMPLES):
            var = sig[j] ** 2 * (1.0 + inv[0, 0])
            if abs(coef[1]) * lag_s < _MOVING_SIGMAS * math.sqrt(var):
                jumps.append(coef[0] - Y[k, j])
                noise.append(var)
        if len(jumps) < _MIN_DRIFT_JUMPS:
            continue
        jumps = np.array(jumps)
        median = float(np.median(jumps))
        # the median's stderr from the jumps' own spread (the cells' errors there), at least
        # their noise's
        sd = max(1.4826 * float(np.median(np.abs(jumps - median))), math.sqrt(np.mean(noise)))
        level[i - 1], level_sd[i - 1] = median, 1.2533 * sd / math.sqrt(jumps.size)
        used += jumps.size
    measured = np.isfinite(level)
    if not measured.any():
        return None
    mean = float(np.mean(level[measured]))
    spread = (float(np.std(level[measured], ddof=1)) if np.count_nonzero(measured) >= 3
              else abs(mean))
    mean_sd = math.hypot(math.sqrt(float(np.sum(level_sd[measured] ** 2))) / measured.sum(),
                         spread)
    level[~measured], level_sd[~measured] = mean, mean_sd
    shrink = np.clip(1.0 - level_sd**2 / np.maximum(level**2, 1e-300), 0.0, 1.0)
    return CodecDrift(key, level * shrink, level_sd, measured, used)


def measure_lag(t_s: np.ndarray, Y: np.ndarray, keyframe: np.ndarray, *,
                sigma: float | np.ndarray | None = None, window: int = _WINDOW
                ) -> CompressionLag:
    """The delay (s) of the non-key frames of ``Y`` (n, k) behind the scene, from the jumps of
    the moving series at the keyframes (see the module's text). sigma: noise of each series
    (scalar or (k,); None or NaN: estimated from the series' second differences). The codec's
    drift (keyframe_drift) is taken out of the inter-coded frames first: a level they share
    moves every jump alike, and the regression on the velocities (of one sign in a strip's
    snaps) read it as a lag."""
    t = np.asarray(t_s, dtype=float)
    Y = np.asarray(Y, dtype=float)
    key = np.asarray(keyframe, dtype=bool)
    n_key = int(np.count_nonzero(key))
    if n_key == key.size:
        return CompressionLag(0.0, 0.0, 0.0, 0, 1.0, False, "every frame is a keyframe")
    gop = float(np.median(np.diff(np.flatnonzero(key)))) if n_key > 1 else float(key.size)
    drift = None
    if n_key > 1:
        noise = _noise(Y, sigma)
        drift = keyframe_drift(t, Y, key, sigma=noise)
    unmeasured = ("inter-coded video with {} keyframes: its compression lag cannot be measured; "
                  f"assumed 0 +- {PRIOR_LAG_FRAMES:g} frames (lags of 0 to 5 frames measured on "
                  f"other encodes) in the snap times' and the strain's stderr, "
                  + _drift_note(drift, n_key))
    if n_key < 2:
        return CompressionLag(math.nan, math.nan, math.nan, 0, gop, False,
                              unmeasured.format(n_key))
    if drift is not None:
        Y = drift.removed(Y)
    jumps = keyframe_jumps(t, Y, key, sigma=noise, window=window)
    moving = np.abs(jumps.velocity) > _MOVING_SIGMAS * jumps.velocity_stderr
    used = np.unique(jumps.frame[moving]).size
    if np.count_nonzero(moving) < _MIN_JUMPS or used < _MIN_JUMP_KEYFRAMES:
        return CompressionLag(math.nan, math.nan, math.nan, int(np.count_nonzero(moving)), gop,
                              False, unmeasured.format(n_key), drift)
    jump, var, v = jumps.jump[moving], jumps.jump_var[moving], jumps.velocity[moving]
    w = 1.0 / var
    info = float(np.sum(w * v * v))
    lag = float(np.sum(w * jump * v)) / info
    resid = jump - lag * v
    n = resid.size
    chi2_red = float(np.sum(w * resid**2)) / (n - 1) if n > 1 else 1.0
    stderr = math.sqrt(max(chi2_red, 1.0) / info)
    # the jumps at one keyframe share its coding (a 27 s clip with one usable keyframe read -1.8
    # +- 0.2 frames from its 5 jumps, truth +0.4)
    stderr = max(stderr, _clustered_sd(jumps.frame[moving], w * v * resid, info))
    frame_s = float(np.nanmedian(np.diff(t)))
    # delays that differ from jump to jump add (delay scatter x velocity)^2 to each variance;
    # a handful of keyframes rarely shows it, so it is at least the scatter measured at the
    # snaps themselves (_DELAY_SCATTER), and a frame: the delay also changes through each
    # keyframe interval, unseen by the jumps (on the lab look at 10 fps, keyframes every 20
    # frames: 0.7 frames after a keyframe to 2.5 before the next; the 10 fps sample at crf 23:
    # 1.4 to 3.4, at crf 18: 0.4 to 1.8), which left the moving samples' strain interval
    # covering 0.87 of them (0.91 of the still ones)
    spread = math.sqrt(max(float(np.sum(resid**2 - var)) / float(np.sum(v * v)), 0.0))
    spread = max(spread, _DELAY_SCATTER * abs(lag), frame_s)
    only = bool(gop <= _KEYFRAMES_ONLY_GOP_IN_DELAYS * max(lag, 0.0) / frame_s
                and n_key >= _MIN_KEYFRAMES)
    message = (f"compression lag {lag:.3g} +- {stderr:.2g} s ({lag / frame_s:.2g} frames) "
               f"from {n} keyframe jumps, keyframes every {gop:.0f} frames")
    return CompressionLag(lag, stderr, spread, n, gop, only, message, drift)


def _drift_note(drift: CodecDrift | None, n_key: int) -> str:
    """The unmeasured-lag message's words on the codec's drift."""
    if n_key < 2:
        return "and no keyframe past the first to measure the codec's drift"
    if drift is None:
        return "with the codec's error at the keyframes past the first"
    level = float(np.mean(drift.offset[drift.measured]))
    return ("with the codec's drift measured at the keyframes past the first"
            + (f" (a level of {level:.2g} shared by the series, taken out)" if level else ""))


def _noise(Y: np.ndarray, sigma: float | np.ndarray | None) -> np.ndarray:
    """Noise of each column of Y (k,): ``sigma`` where given and finite, else estimated from
    the column's second differences."""
    noise = np.broadcast_to(np.asarray(np.nan if sigma is None else sigma, dtype=float),
                            (Y.shape[1],)).copy()
    unknown = ~np.isfinite(noise)
    noise[unknown] = [noise_sigma(Y[:, j]) for j in np.flatnonzero(unknown)]
    return noise


def _clustered_sd(frame: np.ndarray, scores: np.ndarray, information: float) -> float:
    """Standard error of a regression's slope from its per-jump ``scores`` (weight x regressor x
    residual), robust to jumps at one keyframe (``frame``) sharing that keyframe's coding."""
    keys, cluster = np.unique(frame, return_inverse=True)
    if keys.size < 2:
        return math.inf
    sums = np.bincount(cluster, weights=scores)
    return math.sqrt(float(np.sum(sums**2)) * keys.size / (keys.size - 1)) / information


def local_velocity(t_s: np.ndarray, Y: np.ndarray, width: int = 31) -> np.ndarray:
    """Slope (units per second) of a straight line through the ``width`` samples centred on
    each sample of each column of Y (n, k), NaN samples left out; 0 where it is undefined."""
    Y = np.asarray(Y, dtype=float)
    half = max(1, int(width) // 2)
    k = np.arange(-half, half + 1, dtype=float)
    finite = np.isfinite(Y)
    m = finite.astype(float)
    y = np.where(finite, Y, 0.0)
    s0 = correlate1d(m, np.ones_like(k), axis=0, mode="constant")
    s1 = correlate1d(m, k, axis=0, mode="constant")
    s2 = correlate1d(m, k * k, axis=0, mode="constant")
    sy = correlate1d(y, np.ones_like(k), axis=0, mode="constant")
    sky = correlate1d(y, k, axis=0, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        per_frame = (sky - s1 * sy / s0) / (s2 - s1 * s1 / s0)
    frame_s = float(np.nanmedian(np.diff(np.asarray(t_s, dtype=float))))
    return np.nan_to_num(per_frame / frame_s, nan=0.0, posinf=0.0, neginf=0.0)


def lag_correction(t_s: np.ndarray, Y: np.ndarray, keyframe: np.ndarray, lag: CompressionLag,
                   *, sigma: float | np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """What undoes the codec's lag and drift in each sample of Y (n, k), and its uncertainty.

    Returns ``correction`` (n, k), to be added to Y: at the inter-coded frames, minus the
    codec's drift (``lag.drift``: the level they share above the keyframes, CodecDrift.per_frame)
    and the lag times the series' local velocity (a series that trails the scene by ``lag_s``
    is brought back to it); and ``stderr`` (n, k): the drift's, and the lag's stderr and spread
    times |velocity|, in Y's units. Both are 0 at keyframes and on intra-only video. Where the
    lag was not measured on inter-coded video, its part of the correction is 0 and of
    ``stderr`` PRIOR_LAG_FRAMES frames times |velocity| and, in quadrature, the RMS of all
    series' jumps at the keyframes past the first once the drift is out (``sigma``: their
    noise, as in measure_lag): the codec's error there that is neither a delay nor common to
    the series (on the team renderer's 6-cell strip through libx265 the drift's stderr alone
    covered 0.85 of the samples, with it 0.97). Where the lag never settles between keyframes
    (``lag.keyframes_only``) its part of the correction is 0 and ``stderr`` holds the whole lag.

    Measured on the shipped sample's scene re-encoded at crf 23 (before the drift): strain
    RMS error 0.00065 before, 0.00048 after; the 95 % interval with the stderr added covers
    the truth at 0.94 of the samples (0.82 before). After the correction the keyframe jumps
    measure a lag of 0.00 +- 0.26 frames."""
    Y = np.asarray(Y, dtype=float)
    if lag.gop_frames == 1.0:
        return np.zeros_like(Y), np.zeros_like(Y)
    key = np.asarray(keyframe, dtype=bool)
    inter = ~key[:, None]
    drift = drift_sd = np.zeros(Y.shape[0])
    if lag.drift is not None:
        drift, drift_sd = lag.drift.per_frame(Y.shape[0])
        Y = Y - drift[:, None]
    v = local_velocity(t_s, Y) * inter
    if not lag.measured:
        frame_s = float(np.nanmedian(np.diff(np.asarray(t_s, dtype=float))))
        jumps = keyframe_jumps(t_s, Y, key, sigma=_noise(Y, sigma))
        rms = math.sqrt(float(np.mean(jumps.jump**2))) if jumps.jump.size else 0.0
        lagged = np.zeros_like(Y)
        lag_sd = np.hypot(PRIOR_LAG_FRAMES * frame_s * v, rms * inter)
    elif lag.keyframes_only:
        # the lag is still building up at most frames: no one value undoes it, so the samples
        # stay as they are, with the whole lag in their stderr (snaps come from the keyframes)
        lagged, lag_sd = np.zeros_like(Y), math.hypot(lag.lag_s, lag.stderr_s, lag.spread_s) \
            * np.abs(v)
    else:
        lagged, lag_sd = lag.lag_s * v, math.hypot(lag.stderr_s, lag.spread_s) * np.abs(v)
    return lagged - drift[:, None], np.hypot(lag_sd, drift_sd[:, None])


def compensated_snaps(t_s: np.ndarray, Y: np.ndarray, keyframe: np.ndarray | None, *,
                      sigma: float | np.ndarray | None = None, reference_index: int = 0,
                      **detect: object) -> tuple[list[SnapEvent], CompressionLag | None]:
    """``detect_snaps`` on series from lossy video, freed of the codec's lag.

    keyframe (n,) bool marks the intra-coded frames (None: not known, plain detect_snaps).
    When the lag builds up over most of each keyframe interval, the snaps are timed from the
    keyframes alone; otherwise each snap time is moved back by the measured lag and its stderr
    widened by the lag's stderr and spread. ``detect``: detect_snaps' other keywords
    (threshold, level, offset_sigma). Returns the events (``index`` into the full arrays) and
    the lag (None when keyframe is None).
    """
    t = np.asarray(t_s, dtype=float)
    Y = np.asarray(Y, dtype=float)
    if keyframe is None:
        return detect_snaps(t, Y, sigma=sigma, reference_index=reference_index, **detect), None
    key = np.asarray(keyframe, dtype=bool)
    lag = measure_lag(t, Y, key, sigma=sigma)
    if lag.drift is not None:
        Y = lag.drift.removed(Y)
    if lag.keyframes_only:
        rows = np.flatnonzero(key)
        found = detect_snaps(t[rows], Y[rows], sigma=sigma,
                             reference_index=int(np.count_nonzero(rows < reference_index)),
                             **detect)
        note = f"timed from the keyframes alone ({lag.message})"
        return [replace(ev, index=int(rows[ev.index]) if ev.index is not None else None,
                        message=_joined(ev.message, note)) for ev in found], lag
    found = detect_snaps(t, Y, sigma=sigma, reference_index=reference_index, **detect)
    if lag.gop_frames == 1.0:
        return found, lag
    if not lag.measured:
        prior_s = PRIOR_LAG_FRAMES * float(np.nanmedian(np.diff(t)))
        note = f"stderr widened by {PRIOR_LAG_FRAMES:g} frames for the {UNMEASURED_LAG_NOTE}"
        return [replace(ev, stderr=math.hypot(ev.stderr, prior_s), shared_stderr=prior_s,
                        message=_joined(ev.message, note)) if ev.snapped else ev
                for ev in found], lag
    note = f"moved back by the {lag.message}"
    return [replace(ev, t_snap=ev.t_snap - lag.lag_s,
                    stderr=math.sqrt(ev.stderr**2 + lag.stderr_s**2 + lag.spread_s**2),
                    message=_joined(ev.message, note)) if ev.snapped else ev
            for ev in found], lag


def _joined(message: str, note: str) -> str:
    return f"{message}; {note}" if message else note
