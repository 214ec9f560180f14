"""Dots to cells, frame-to-frame linking and lateral strain (DESIGN section 4).

Cells and pairs come from the dot cloud of one frame: its principal axis is the strip's long
axis; dots sorted along it pair up two by two, each pair's joining line roughly perpendicular
to the axis; the line through the pairs' mid-points is then the axis that numbers the cells.
Cell 1 is the end nearest the image's left edge when the strip runs more horizontally than
vertically, the end nearest the top edge otherwise. At 45 degrees the strip counts as
horizontal (cell 1 the left end), and so does anything within TIE_DEG = 0.5 degrees of 45:
a measured axis is never exactly 45 degrees, and its noise must not flip the numbering.

Linking keeps one identity per dot for the whole clip (the strip carries a fixed number of
dots): a constant-velocity prediction (the dot's steps between sightings, averaged with
weight VELOCITY_GAIN on the newest) places the search window; a lost dot follows the common
motion of the dots found in the same frame when the tracker gives it
(``DotLinker.update(carried=)``: a camera that shakes moves them all), else it keeps its last
velocity for up to ``memory`` frames, then stays put until it is found again.
A detection is assigned to a lost dot only within a gate of 0.4 times the smallest distance
between dots, so it can never be taken for a neighbour.

The strain's stated error starts from the dots' centroid errors (the image noise measured
around each dot) and is scaled up, never down, to what the clip shows: the scatter of each
cell's d about local trends (``jitter_scale``: fast errors) or, where larger, the scatter of
the cells' mid-points across the strip's axis, which carry no strain signal
(``midline_scale``: errors on every time scale, as a codec's are). Apart from it, the
mid-points' drift with each cell's own strain gives the spread of the cells' strain scales
(``gain_error``: a static pattern under the moving dots, one error for a whole clip).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d
from scipy.signal import savgol_coeffs, savgol_filter

__all__ = ["PairingError", "VELOCITY_GAIN", "MIDLINE_SCALE", "DotLinker", "assign_cells",
           "strip_axis", "cell_strain", "match_nearest", "jitter_scale", "midline_scale",
           "gain_error", "Readout", "READOUT_Z", "rolling_readout", "rolling_corrected",
           "readout_ref_error"]


class PairingError(ValueError):
    """The dot cloud cannot be split into cells of two dots across the strip's axis."""


TIE_DEG = 0.5  # strips within this of 45 degrees count as horizontal
# The strain's stated error is scaled by the cells' mid-points' scatter across the axis where
# that exceeds d's own scatter (midline_scale; off: jitter_scale alone, as before it). Through
# H.264 on the lab look and the team's renderer (benchmarks/tracking.py strip_h264_cover) the
# 95 % interval covered 0.66 to 0.95 without it, 0.86 to 0.99 with it; lossless clips the same.
MIDLINE_SCALE = True
# Keyframes take their own scale where they hold this many degrees of freedom per cell of
# the mid-points' fit (see midline_scale). A clip's first keyframe alone (3 to 9 of them)
# is too few: on 20 lab-look and renderer H.264 clips its own scale covered 0.79 to 0.96,
# mean 0.90, against 0.89 to 0.985, mean 0.95, with the clip's.
KEY_DOF = 4
MIDLINE_CUT = 6.0  # robust sd beyond which a mid-point is an outlier (see midline_scale)
# Weight of each new frame-to-frame step in a dot's velocity (exponential average): 1 would
# extrapolate the last step alone. On a sample clip shaken by 3 px a frame (AR(1) camera
# jitter) the last step alone lost every dot within 120 frames and never recovered.
VELOCITY_GAIN = 0.5


def _orient(u: np.ndarray) -> np.ndarray:
    """``u`` or ``-u``: right for a horizontal strip, down for a vertical one (DESIGN 4)."""
    horizontal = np.degrees(np.arctan2(abs(u[1]), abs(u[0]))) <= 45.0 + TIE_DEG
    if (horizontal and u[0] < 0) or (not horizontal and u[1] < 0):
        u = -u
    return u


def strip_axis(xy: np.ndarray) -> np.ndarray:
    """Unit vector (2,) of the principal axis of the points ``xy`` (n, 2), oriented towards
    higher cell numbers.

    Horizontal strips (axis at most 45.5 degrees from the image's x axis: within TIE_DEG of 45
    counts as horizontal, so that the noise of a measured axis cannot flip the numbering of a
    45 degree strip) point right (+x), the others down (+y, image rows grow downwards), so cell
    1 is the left or the top end.
    """
    xy = np.asarray(xy, dtype=float)
    c = xy - xy.mean(0)
    w, v = np.linalg.eigh(c.T @ c)
    return _orient(v[:, np.argmax(w)])


def assign_cells(xy: np.ndarray, n_cells: int, *, max_tilt_deg: float = 40.0) -> np.ndarray:
    """Indices (n_cells, 2) into ``xy`` (2 n_cells, 2) of each cell's two dots, cell 1 first.

    Raises PairingError when the count is wrong or a pair's joining line is tilted by more than
    ``max_tilt_deg`` from the perpendicular of the axis.
    """
    xy = np.asarray(xy, dtype=float)
    if xy.shape != (2 * n_cells, 2):
        raise PairingError(f"{len(xy)} dots for {n_cells} cells (need {2 * n_cells})")
    if n_cells == 1:
        return np.array([[0, 1]])
    u = strip_axis(xy)
    s = (xy - xy.mean(0)) @ u
    p = (xy - xy.mean(0)) @ np.array([-u[1], u[0]])
    order = np.lexsort((p, s))
    pairs = order.reshape(n_cells, 2)
    ds = np.abs(s[pairs[:, 1]] - s[pairs[:, 0]])
    dp = np.abs(p[pairs[:, 1]] - p[pairs[:, 0]])
    tilt = np.degrees(np.arctan2(ds, dp))
    if np.any(tilt > max_tilt_deg):
        k = int(np.argmax(tilt)) + 1
        raise PairingError(f"cell {k}: its two dots are joined at {tilt[k - 1]:.0f} deg from "
                           f"the perpendicular of the strip axis (at most {max_tilt_deg:g})")
    # The cells' mid-points lie on the axis itself, whatever the strains: number along it.
    mid = 0.5 * (xy[pairs[:, 0]] + xy[pairs[:, 1]])
    u = strip_axis(mid)
    pairs = pairs[np.argsort(mid @ u, kind="stable")]
    # Within a pair, the dot on the axis' left (negative p) first: a fixed, documented order.
    p = (xy - xy.mean(0)) @ np.array([-u[1], u[0]])
    flip = p[pairs[:, 0]] > p[pairs[:, 1]]
    pairs[flip] = pairs[flip][:, ::-1]
    return pairs


def match_nearest(pred: np.ndarray, cand: np.ndarray, gate: float) -> np.ndarray:
    """Greedy one-to-one assignment by increasing distance: index into ``cand`` per row of
    ``pred`` (-1 where nothing lies within ``gate`` px)."""
    out = np.full(len(pred), -1)
    if len(pred) == 0 or len(cand) == 0:
        return out
    d = np.linalg.norm(pred[:, None, :] - cand[None, :, :], axis=2)
    i, j = np.nonzero(d <= gate)
    used_i, used_j = set(), set()
    for k in np.argsort(d[i, j], kind="stable"):
        if i[k] not in used_i and j[k] not in used_j:
            out[i[k]] = j[k]
            used_i.add(i[k])
            used_j.add(j[k])
    return out


class DotLinker:
    """Identity, last sighting and velocity of each of a fixed set of dots.

    xy0: (n, 2) positions in the first frame (all found). memory: frames a lost dot keeps
    moving at its last velocity.
    """

    def __init__(self, xy0: np.ndarray, frame0: int, *, memory: int = 5):
        self.last = np.asarray(xy0, dtype=float).copy()
        self.seen = np.full(len(self.last), frame0)
        self.vel = np.zeros_like(self.last)
        self.moved = np.zeros(len(self.last), dtype=bool)  # has a velocity been measured
        self.memory = memory
        d = np.linalg.norm(self.last[:, None] - self.last[None], axis=2)
        d[np.diag_indices_from(d)] = np.inf
        self.gate = 0.4 * float(d.min()) if len(self.last) > 1 else np.inf

    def predict(self, frame: int) -> np.ndarray:
        """Predicted positions (n, 2) at ``frame``."""
        gap = np.minimum(frame - self.seen, self.memory)[:, None]
        return self.last + self.vel * gap

    def update(self, frame: int, xy: np.ndarray, found: np.ndarray,
               carried: np.ndarray | None = None) -> None:
        """Record the dots ``found`` (bool (n,)) at ``xy`` (n, 2) in ``frame``. carried:
        optional (n, 2) positions of every dot as moved with the ones found (the strip's
        common motion); a lost dot then follows it as if seen there, instead of coasting."""
        pos, upd = xy, found
        if carried is not None:
            pos, upd = np.where(found[:, None], xy, carried), np.ones_like(found)
        gap = (frame - self.seen[upd])[:, None]
        step = (pos[upd] - self.last[upd]) / np.maximum(gap, 1)
        # The first step is the velocity; later ones are averaged in: a shaking camera's
        # steps reverse from frame to frame, and extrapolating the last one doubles them.
        gain = np.where(self.moved[upd], VELOCITY_GAIN, 1.0)[:, None]
        self.vel[upd] += gain * (step - self.vel[upd])
        self.moved[upd] = True
        self.last[upd] = pos[upd]
        self.seen[upd] = frame


def _trend_scatter(d: np.ndarray, var_d: np.ndarray, window: int) -> float:
    """Median over cells of (robust scatter of d about a local polynomial over ``window``
    frames) / (predicted standard error); NaN when no cell has enough frames."""
    n_t = d.shape[0]
    order = 2 if window <= 21 else 3
    h0 = savgol_coeffs(window, order)[window // 2]
    t = np.arange(n_t)
    ratios = []
    for j in range(d.shape[1]):
        ok = np.isfinite(d[:, j])
        if ok.sum() < 2 * window:
            continue
        filled = np.interp(t, t[ok], d[ok, j])  # gaps only bridge the trend, never the output
        res = (filled - savgol_filter(filled, window, order, mode="interp"))[ok]
        obs = 1.4826 * np.median(np.abs(res - np.median(res))) / np.sqrt(1 - h0)
        pred = np.sqrt(np.median(var_d[ok, j]))
        if pred > 0:
            ratios.append(obs / pred)
    return float(np.median(ratios)) if ratios else np.nan


def jitter_scale(d: np.ndarray, var_d: np.ndarray) -> float:
    """Ratio (>= 1) of the observed scatter of d about its local trend to the predicted one.

    d, var_d: (n_t, n_cells) distances and their predicted variances. The strain of a kink
    moves slowly against the frame rate, so the residual of d about a local polynomial
    (Savitzky-Golay) is noise. Compression (H.264) hides part of the sensor noise from the
    image, and its inter-frame prediction makes the errors of frames near each other alike,
    over tens to hundreds of frames; so the scatter is taken about trends over 21 frames (fewer
    in clips under 63 frames), and over 51, 101 and 201 frames in clips at least four times as
    long, and the largest ratio (a robust median over cells) puts back what the image does not
    show. It never shrinks the prediction.
    """
    n_t = d.shape[0]
    first = max(7, min(21, (n_t // 3) | 1))
    windows = [first] + [w for w in (51, 101, 201) if n_t >= 4 * w]
    ratios = [_trend_scatter(d, var_d, w) for w in windows if n_t >= 2 * w]
    ratios = [r for r in ratios if np.isfinite(r)]
    return float(max(1.0, *ratios)) if ratios else 1.0


def _second_difference_rms(x: np.ndarray, var: np.ndarray) -> float:
    """RMS of the second differences over time of the columns of x (n_t, k), each over its
    predicted standard deviation sqrt(6 var) (white noise of variance var); NaN if none."""
    z = (x[2:] - 2.0 * x[1:-1] + x[:-2]) / np.sqrt(6.0 * var[1:-1])
    z = z[np.isfinite(z)]
    return float(np.sqrt(np.mean(z**2))) if z.size else np.nan


def _midline_residuals(p0: np.ndarray, w: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Residuals (n_t, n_cells) of the mid-points ``p0`` (0 where the weight ``w`` is 0) about
    a curve per frame (design V (n_cells, k)) and a fixed offset per cell."""
    # the per-frame curves and the per-cell offsets by alternating least squares (both
    # weighted; they converge to the joint fit: 20 passes leave a few 1e-3 of chi2)
    # a pseudo-inverse: a frame with fewer usable cells than the curve has terms (two cells
    # left of six) is rank-deficient, and precise dots (weights ~1e6) defeat any fixed ridge
    G_inv = np.linalg.pinv(np.einsum("tn,ni,nj->tij", w, V, V), rcond=1e-10, hermitian=True)
    offset = np.zeros(p0.shape[1])
    for _ in range(20):
        rhs = np.einsum("tn,ni,tn->ti", w, V, p0 - offset)
        line = np.einsum("tij,tj->ti", G_inv, rhs) @ V.T
        offset = (w * (p0 - line)).sum(0) / np.maximum(w.sum(0), 1e-300)
    return np.where(w > 0, p0 - line - offset, 0.0)


def _midline_fit(xy: np.ndarray, err: np.ndarray, pairs: np.ndarray,
                 usable: np.ndarray | None = None):
    """The cells' mid-points across the strip's axis fitted by a curve per frame and a fixed
    offset per cell (see midline_scale): residuals r (n_t, n_cells) px (0 where unused), their
    weights w (1 / var, 0 where unused), which mid-points were used (ok, bool: both dots
    found, ``usable`` where given, not an outlier), the curve's design V (n_cells, k: a line;
    a quadratic with five cells or more) and the variances var from the dots' errors
    ``err``. None when a cell is never seen."""
    n_cells = len(pairs)
    a, b = xy[:, pairs[:, 0]], xy[:, pairs[:, 1]]
    mid = 0.5 * (a + b)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m0 = np.nanmean(mid, axis=0)
    if not np.isfinite(m0).all():
        return None
    u = strip_axis(m0)
    across = np.array([-u[1], u[0]])
    s = (m0 - m0.mean(0)) @ u
    s = s / max(float(np.abs(s).max()), 1e-9)
    p = mid @ across
    var = 0.25 * (err[:, pairs[:, 0]] ** 2 + err[:, pairs[:, 1]] ** 2) @ across**2
    ok = np.isfinite(p) & np.isfinite(var) & (var > 0)
    if usable is not None:
        ok &= usable
    w = np.where(ok, 1.0 / np.where(ok, var, 1.0), 0.0)
    p0 = np.where(ok, p, 0.0)
    # per frame a shift, a turn and (with five cells or more) a bend: a strip drifting
    # through a lens' distortion bends in the image (barrel k1 -0.2 on the lab look: a line
    # alone read 1.3 on lossless clips)
    k = 3 if n_cells >= 5 else 2
    V = np.vander(s, k, increasing=True)  # (n_cells, k)
    # a frame with no more usable cells than the curve's terms fits them exactly: its zero
    # residuals are no degrees of freedom (midline_scale) and no travel (gain_error)
    ok &= (ok.sum(1) > k)[:, None]
    w = np.where(ok, w, 0.0)
    r = _midline_residuals(p0, w, V)
    # A dot the tracker took but that is off (a probe's tip at its edge, a speck in a frame)
    # is no codec: beyond MIDLINE_CUT robust sd of all it is left out and the fit redone
    # (one dot 0.3 px off in 5 frames of 60 made a lossless clip's scale 2.1, now 1.0; a
    # cut at 5 sd took the codec's own tails too: the lab look's crf 28 covered 0.86, 0.90
    # at 6 as with no cut).
    z = np.abs(r) * np.sqrt(w)
    off = ok & (z > MIDLINE_CUT * 1.4826 * np.median(z[ok])) if ok.any() else ok
    if off.any():
        ok &= ~off
        ok &= (ok.sum(1) > k)[:, None]
        w = np.where(ok, w, 0.0)
        r = _midline_residuals(p0, w, V)
    return r, w, ok, V, var


def midline_scale(xy: np.ndarray, err: np.ndarray, pairs: np.ndarray, d: np.ndarray,
                  var_d: np.ndarray, *, keyframe: np.ndarray | None = None,
                  min_cells: int = 3) -> tuple[float, float | None]:
    """Ratios (each >= 1) of the cells' errors to their predicted ones over the whole clip,
    in its inter frames and in its keyframes, from where the cells' mid-points sit across
    the strip's axis.

    xy, err: (n_t, n_dots, 2) positions and standard errors (px, NaN where lost); pairs:
    (n_cells, 2); d, var_d: (n_t, n_cells) the pairs' distances and their predicted
    variances; keyframe: (n_t,) bool, the frames coded on their own (None: all alike).
    A cell's two dots move apart or together across the axis as it strains, their mid-point
    stays on the axis; so the mid-points' positions across the axis, less a line (a
    quadratic, with five cells or more) through them per frame (the strip's shift and turn,
    a shaking camera) and a fixed offset per cell (the axis' own curvature, a lens), are the
    dots' errors alone, with the signal gone, and on every time scale. That is what H.264
    needs: its errors are alike over many frames of a group of pictures (lag-one correlation
    0.45 at crf 18 to 0.9 at crf 28 on the tests' lab look), so they hide in any local trend
    of d that ``jitter_scale`` can fit, and its stated errors (the ring's scatter, which the
    codec smooths) are 3 to 8 times too small over a clip where ``jitter_scale`` finds 2 to
    4.5. Its keyframes are coded better (on the team's sample clip their mid-points scatter
    0.6 times as much as the other frames'), and the reference frame is usually one: their
    ratio is their own where they hold at least ``KEY_DOF n_cells`` of the fit's degrees of
    freedom (else None, and the first ratio is the whole clip's, which then overstates the
    reference frame's error). The mid-point sums the two dots' errors where d takes their
    difference: errors that the two dots share (the codec moves neighbouring blocks alike)
    raise the mid-point's and not d's, so both ratios are taken down by the one of d's
    second differences to the mid-points' (fast errors, where neither holds any signal),
    never up. (1.0, None) with fewer than ``min_cells`` cells (a line through two points
    leaves nothing to measure).
    """
    n_t, n_cells = xy.shape[0], len(pairs)
    if n_cells < min_cells or n_t < 3:
        return 1.0, None
    fit = _midline_fit(xy, err, pairs)
    if fit is None:
        return 1.0, None
    r, w, ok, V, var = fit
    k = V.shape[1]
    frames = np.count_nonzero(ok.sum(1) > k)
    n_ok = np.count_nonzero(ok)
    dof = n_ok - k * frames - n_cells + k
    if dof < 2 * n_cells:
        return 1.0, None
    chi = w * r**2
    # d's fast errors against the mid-points' (both over their predictions; the fit's
    # shrinking of the residuals undone): below 1 where the dots' errors are shared
    q = _second_difference_rms(d, var_d) / (
        _second_difference_rms(2.0 * np.where(ok, r, np.nan), 4.0 * np.where(ok, var, np.nan))
        * math.sqrt(n_ok / dof))
    q = min(q, 1.0) if np.isfinite(q) else 1.0

    def ratio(rows: np.ndarray) -> float:
        # chi2 per degree of freedom (the rows' share of them), less twice its own sampling
        # sd: on a clip whose errors are as predicted it scatters about 1 (0.9 to 1.08 on
        # lossless lab-look clips), and only what stands beyond that is the codec's
        n_dof = dof * np.count_nonzero(ok[rows]) / n_ok
        chi2 = float(chi[rows].sum()) / n_dof
        return max(1.0, q * math.sqrt(max(chi2 - 2.0 * math.sqrt(2.0 / n_dof), 1.0)))

    key = np.zeros(n_t, bool) if keyframe is None else np.asarray(keyframe, bool)
    if key.all() or dof * np.count_nonzero(ok[key]) / n_ok < KEY_DOF * n_cells:
        return ratio(np.ones(n_t, bool)), None
    return ratio(~key), ratio(key)


def gain_error(xy: np.ndarray, err: np.ndarray, pairs: np.ndarray, d: np.ndarray, ref: int,
               *, min_cells: int = 3, block: int = 32) -> float:
    """Relative standard error (dimensionless) of each cell's strain scale: the spread of
    the cells' strain gains (strain read / strain true - 1) that the clip's mid-points show.

    xy, err: (n_t, n_dots, 2) positions and standard errors (px, NaN where lost); pairs:
    (n_cells, 2); d: (n_t, n_cells) the pairs' distances (px); ref: the reference row.
    A pattern that stays put while a dot moves over it (texture on the plate, the light's
    fine structure, a sensor's fixed pattern, a backing through a translucent sheet) pulls
    each centre by an amount that changes as the dot moves; over the dot's travel in a clip
    (a pixel or two) that change is close to linear in the travel, so each dot reads its
    motion along the pair's line a fraction g off, and d's change a fraction (g_a + g_b) / 2:
    a strain scaled by 1 + kappa for the whole clip, a fixed share of the strain that no
    frame-to-frame scatter and no local fit shows (the lab look's 4 % plate texture: kappa
    0.7 % RMS over 18 cells, snaps at the 0.06 threshold up to 3 frames off at 30 fps,
    each the same seconds at 10, 25 and 30 fps). The cell's mid-point across the strip's
    axis moves by (g_b - g_a) / 4 of d's change instead: for dots that sit on independent
    patches the same spread, half as large (the tracker's strains against the truth there:
    2 tau 0.65 % against kappa 0.72 % RMS; without the texture 0.0 against 0.03 %). So the
    mid-points' residuals about a curve per frame and a fixed offset per cell (the fit of
    ``midline_scale``) are regressed, cell by cell, on the cell's own d - d_ref; the spread
    tau of those slopes beyond their own errors (cluster-robust over blocks of ``block``
    frames: a codec's errors are alike over a group of pictures), pooled over the cells with
    weights from their white-noise errors (noisy error estimates then do not bias the pool)
    and undone for what the per-frame curves take of a pattern of independent slopes, gives
    kappa's standard error, 2 tau. 0.0 where the slopes spread no more than their errors
    (the pool's own noise, clipped at 0, leaves 0 to 0.3 % on codec-like errors of 0.04 px;
    errors of 0.06 px at lag-one 0.9 read 0.6 to 1.2 %), NaN with fewer than ``min_cells``
    cells or too little travel to measure it. A cell whose mid-point truly moves across the
    axis as it strains reads as a gain error too (the stated error then grows, it does not
    shrink).
    """
    n_t, n_cells = xy.shape[0], len(pairs)
    if n_cells < min_cells or n_t < 8:
        return np.nan
    x = d - d[ref]
    fit = _midline_fit(xy, err, pairs, usable=np.isfinite(x))
    if fit is None:
        return np.nan
    r, w, ok, V, _ = fit
    # each cell's residuals against its own travel (d - d_ref, about its weighted mean)
    sw = np.maximum(w.sum(0), 1e-300)
    xc = np.where(ok, x - (w * np.nan_to_num(x)).sum(0) / sw, 0.0)
    sxx = (w * xc**2).sum(0)
    # travel resolved beyond d's own noise (about four times a mid-point's variance): noise
    # alone on a still cell reads as a spread of slopes
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        noise_d = 4.0 * np.nanmedian(np.where(ok, 1.0 / np.where(ok, w, 1.0), np.nan), axis=0)
    moved = sxx / sw > 100.0 * np.nan_to_num(noise_d, nan=np.inf)
    sxx = np.where(moved, sxx, 1.0)
    beta = (w * xc * r).sum(0) / sxx
    # the slope's error, cluster-robust over blocks of frames (a codec's errors are alike
    # over a group of pictures), and the white one it would have (the pooling's weights)
    e = r - beta * xc
    score = w * xc * e
    # at least 8 clusters: over one block the scores sum to 0 by construction
    blocks = np.add.reduceat(score, np.arange(0, n_t, max(1, min(block, n_t // 8))), axis=0)
    n_b = len(blocks)
    v = (blocks**2).sum(0) / sxx**2 * n_b / max(n_b - 1, 1)
    v_white = 1.0 / sxx
    # What of a slope pattern beta_true the per-frame curves and offsets leave in beta: with
    # H the curves' hat matrix (the clip's mean weights), cell j keeps
    # beta_j - sum_i H_ji c_ij beta_i, c_ij = sum_t w_jt xc_it xc_jt / sxx_j; for slopes
    # independent from cell to cell of variance tau^2, E beta_j^2 = f_j tau^2 + v_j.
    wm = w.mean(0)
    H = V @ np.linalg.pinv((V * wm[:, None]).T @ V) @ (V * wm[:, None]).T
    c = np.einsum("tj,ti,tj->ji", w, xc, xc) / sxx[:, None]
    keep = np.eye(n_cells) - H * c
    f = (keep**2).sum(1)
    use = moved & np.isfinite(beta) & np.isfinite(v) & (f > 0)
    if np.count_nonzero(use) < min_cells:
        return np.nan
    a = 1.0 / v_white[use]  # weights the sandwich's own noise does not enter
    tau2 = float(np.sum(a * (beta[use] ** 2 - v[use])) / np.sum(a * f[use]))
    return 2.0 * math.sqrt(max(tau2, 0.0))


# A rolling shutter's readout is kept only beyond this many standard errors of its estimate
# (else 0: a global shutter, or a camera too still for the readout to matter or to show).
READOUT_Z = 5.0
READOUT_CUT = 5.0  # robust sd beyond which a frame step is left out of the fit (a snap)


@dataclass(frozen=True)
class Readout:
    """A rolling shutter's readout as a clip shows it, in frame intervals (top row to bottom
    row): ``frames`` the one applied (``estimate`` where beyond READOUT_Z ``stderr``, else 0),
    ``estimate`` and ``stderr`` as fitted, ``z`` their ratio."""

    frames: float
    estimate: float
    stderr: float
    z: float


def _velocity(xy: np.ndarray, frame: np.ndarray, order: int = 4) -> np.ndarray:
    """(n_t, n_dots, 2) px per frame interval, NaN next to a lost dot: the five-point
    derivative (the quartic through five frames; at the ends the quartic through the first or
    last five; ``order`` a lower one fitted to them). A camera's vibration is fast: at 5 Hz
    filmed at 30 fps central differences read 0.83 of its velocity, five points 0.97."""
    f = np.asarray(frame, float)
    if len(f) < 5 or np.any(np.diff(f) != 1):
        return (np.gradient(xy, f, axis=0) if len(f) >= 2 else np.full_like(xy, np.nan))
    bad = ~np.isfinite(xy)
    v = savgol_filter(np.where(bad, 0.0, xy), 5, order, deriv=1, axis=0, mode="interp")
    # NaN where the five frames used hold a lost dot (the ends use the first or last five)
    near = maximum_filter1d(bad, 5, axis=0, mode="nearest")
    near[:2] |= bad[:5].any(0)
    near[-2:] |= bad[-5:].any(0)
    return np.where(near, np.nan, v)


def _pair_velocity(xy: np.ndarray, pairs: np.ndarray, frame: np.ndarray, order: int = 4
                   ) -> np.ndarray:
    """(n_t, n_cells, 2) each cell's common velocity (its two dots' mean), px per interval.
    Not each dot's own: their difference is the cell's strain rate, which the shutter's own
    error of d swamps on a vibrating camera (its rate of 0.3 px amplitude at 5 Hz is as large
    as the error it would correct)."""
    v = _velocity(xy, frame, order)
    return 0.5 * (v[:, pairs[:, 0]] + v[:, pairs[:, 1]])


def _readout_lever(xy: np.ndarray, vc: np.ndarray, pairs: np.ndarray, height: float
                   ) -> np.ndarray:
    """(n_t, n_cells): what a readout of one frame interval adds to each pair's distance, px
    (to first order: each dot is seen y / height of an interval after the top row, displaced
    by its cell's velocity ``vc`` times that)."""
    a, b = xy[:, pairs[:, 0]], xy[:, pairs[:, 1]]
    sep = b - a
    e = sep / np.linalg.norm(sep, axis=2)[..., None]
    return (vc * e).sum(2) * (b[..., 1] - a[..., 1]) / height


def rolling_readout(xy: np.ndarray, pairs: np.ndarray, frame: np.ndarray, height: float, *,
                    z_min: float = READOUT_Z) -> Readout:
    """A rolling shutter's readout (frame intervals, top to bottom) fitted to the clip.

    xy: (n_t, n_dots, 2) positions (px, NaN where lost); pairs: (n_cells, 2);
    frame: (n_t,) frame numbers; height: the image's height, px. A row y is exposed
    readout * y / height after the top one, so a moving dot is seen displaced by its
    velocity times that; a cell's two dots, at different rows, read a distance off by the
    difference (``_readout_lever`` times the readout), mostly the same in every cell of a
    frame (a camera's vibration). The readout is the least-squares slope of each cell's
    frame-to-frame change of distance on the change of its lever (the slow strain drops out
    of the steps; steps beyond READOUT_CUT robust sd, snaps, are left out), its error from
    the frames' sums (cells of a frame share their errors). Applied (``frames``) only beyond
    ``z_min`` stderr: on a still camera or a global shutter it is 0 and nothing changes.
    """
    none = Readout(0.0, np.nan, np.nan, 0.0)
    if len(xy) < 4 or len(pairs) == 0:
        return none
    lever = _readout_lever(xy, _pair_velocity(xy, pairs, frame), pairs, height)
    d = np.linalg.norm(xy[:, pairs[:, 1]] - xy[:, pairs[:, 0]], axis=2)
    step = np.diff(np.asarray(frame, float))[:, None]
    dd, dx = np.diff(d, axis=0) / step, np.diff(lever, axis=0)
    ok = np.isfinite(dd) & np.isfinite(dx) & (step == 1)
    dd, dx = np.where(ok, dd, 0.0), np.where(ok, dx, 0.0)
    use = ok
    for _ in range(3):
        sxx = float((dx * dx)[use].sum())
        if sxx <= 0:
            return none
        r = float((dx * dd)[use].sum()) / sxx
        res = dd - r * dx
        spread = 1.4826 * float(np.median(np.abs(res[use])))
        use = ok & (np.abs(res) <= READOUT_CUT * spread) if spread > 0 else ok
    # cells of one frame share errors (a codec, the camera's blur): the frame is the unit
    g = np.where(use, dx * res, 0.0).sum(1)
    n = int(use.any(1).sum())
    sxx = float((dx * dx)[use].sum())
    if n < 3 or sxx <= 0:
        return none
    se = math.sqrt(float((g**2).sum()) * n / (n - 1)) / sxx
    z = abs(r) / se if se > 0 else 0.0
    return Readout(r if z > z_min else 0.0, r, se, z)


def readout_ref_error(xy: np.ndarray, pairs: np.ndarray, frame: np.ndarray, height: float,
                      readout: float, ref: int) -> np.ndarray:
    """(n_cells,) px: the uncertainty of the correction of each pair's distance in the
    reference frame (row ``ref``), the quartic's velocity against the cubic's through the
    same five frames. Every frame's strain shares it; at a clip's first frame the one-sided
    derivative is far from exact on a fast vibration (helper D's 5 Hz at 30 fps: 0.045 px
    off, this 0.06)."""
    if readout == 0:
        return np.zeros(len(pairs))
    sl = slice(max(ref - 4, 0), ref + 5)
    part, f = xy[sl], np.asarray(frame)[sl]
    at = ref - sl.start
    levers = [_readout_lever(part, _pair_velocity(part, pairs, f, o), pairs, height)[at]
              for o in (4, 3)]
    return np.nan_to_num(abs(readout) * np.abs(levers[0] - levers[1]))


def rolling_corrected(xy: np.ndarray, pairs: np.ndarray, frame: np.ndarray, height: float,
                      readout: float) -> np.ndarray:
    """Positions (n_t, n_dots, 2) moved to the time of each frame's top row: less their
    cell's velocity times readout (frame intervals) times y / height. A cell without a
    velocity (a dot lost next to the frame) keeps its positions; ``readout`` 0 returns
    ``xy`` itself."""
    if readout == 0:
        return xy
    vc = np.nan_to_num(_pair_velocity(xy, pairs, frame), nan=0.0)
    v = np.empty_like(xy)
    v[:, pairs[:, 0]], v[:, pairs[:, 1]] = vc, vc
    return xy - v * (readout * xy[..., 1:] / height)


def cell_strain(xy: np.ndarray, err: np.ndarray, pairs: np.ndarray, ref: int, *,
                reference_part: bool = False, keyframe: np.ndarray | None = None):
    """Distances, strains and their standard errors per frame and cell.

    xy, err: (n_t, n_dots, 2) positions and their standard errors (px, NaN where a dot was
    lost); pairs: (n_cells, 2) dot indices; ref: row of the reference frame; keyframe:
    optional (n_t,) bool, the frames a video codes on their own (see midline_scale).
    Returns d_px, strain, strain_stderr, each (n_t, n_cells), and the scale applied to the
    errors (the larger of jitter_scale and midline_scale's; keyframes may take their own,
    smaller one). strain = d / d_ref - 1; its error
    combines the frame's and the reference frame's centroid errors (exactly 0 in the
    reference frame, whose strain is 0 by definition). With ``reference_part`` a fifth array
    (n_t, n_cells) follows: the part of strain_stderr that comes from d_ref alone,
    (d / d_ref) sd(d_ref) / d_ref. That part is common to every frame of a cell (one offset
    per cell, fully correlated in time), unlike the rest, which the scale treats as
    independent from frame to frame (through H.264 it is not: midline_scale sizes it by the
    errors' whole variance, not their fast part); it is also reported in the reference
    frame itself.
    """
    a, b = xy[:, pairs[:, 0]], xy[:, pairs[:, 1]]
    sep = b - a
    d = np.linalg.norm(sep, axis=2)
    e = sep / d[..., None]
    # Only the error along the joining line moves d.
    var_d = ((e**2) * (err[:, pairs[:, 0]] ** 2 + err[:, pairs[:, 1]] ** 2)).sum(2)
    # the larger: the fast scatter of d itself, or the errors on every time scale that the
    # mid-points show (a codec's); each never shrinks the prediction. Keyframes, few and
    # better coded than the frames between them, which jitter_scale's scatter is about, keep
    # the mid-points' own figure for them.
    inter, key = (midline_scale(xy, err, pairs, d, var_d, keyframe=keyframe) if MIDLINE_SCALE
                  else (1.0, None))
    scale = max(jitter_scale(d, var_d), inter)
    factor = np.full(len(d), scale)
    if key is not None:
        factor[np.asarray(keyframe, bool)] = key
    var_d *= (factor**2)[:, None]
    d_ref, var_ref = d[ref], var_d[ref]
    strain = d / d_ref - 1.0
    var = (var_d + (d / d_ref) ** 2 * var_ref) / d_ref**2
    var[ref] = 0.0
    if not reference_part:
        return d, strain, np.sqrt(var), scale
    ref_part = np.abs(d / d_ref) * np.sqrt(var_ref) / d_ref
    return d, strain, np.sqrt(var), scale, ref_part
