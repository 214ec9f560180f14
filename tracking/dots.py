"""Dark round dots: detection at their own scale, sub-pixel centres, and the strip tracker.

Detection (`locate_dots`) works on a background-normalised contrast image: the background is a
morphological closing (the upper envelope of the grey levels, computed at reduced resolution),
so illumination gradients and flicker divide out. Connected components of the thresholded
contrast are kept when they look like the dot population: round (second-moment axis ratio),
solid (area against the moment ellipse), not touching the image border (clamps, cut-off dots),
of the common size and of comparable contrast. Without a diameter hint the scale comes from a
first pass with a generous background kernel, then a second pass at the estimated scale.

Sub-pixel centres (`refine_centres`) work on small patches around each dot, for every dot at
once: a plane fitted robustly to the patch's border ring is the local background (from the
ring's brighter half, refitted without what lies off it: the bench beyond a plate's edge, a
neighbour, a slit); darkness in the window that is not the dot's (a region apart from it, or
what its mirror image through the centre lacks: a speck of dust, the bench's edge) is taken
out; and the centre is either the intensity-weighted centroid, under a soft circular window
that follows the estimate, of the darkness above 10 % of the dot's own ("centroid"), or a
Gauss-Newton fit of a blurred disc to the darkness ("fit"), or Parthasarathy's
radial-symmetry centre ("radial"). Darkness is relative to the local light (1 - I /
background), so a dot is evenly dark under an illumination gradient and its centre is not
pulled towards the bright side.
"centroid" and "fit" return a per-dot standard error from the image noise (measured on the
border rings) propagated through the estimator. `benchmarks/tracking.py` compares them.

`track_strip` runs the whole chain over a video: full-frame detection in the first frame, then
windows around the predicted positions (tracking.link), with a full-frame search whenever a dot
is lost. A dot whose picture in a frame is not the dot's own (something in front of part of it:
a finger, a probe's tip, a hand) is lost in that frame: each dot's point asymmetry is judged
against its own history in the clip (`_SelfLikeness`), so its strain is empty there, never a
guess pulled towards the occluder.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree
from scipy.special import erfc

__all__ = [
    "DotError",
    "Centres",
    "locate_dots",
    "refine_centres",
    "to_gray",
    "track_strip",
]

METHODS = ("centroid", "fit", "radial")
# The centroid weighs darkness above this fraction of the dot's own: the background's noise and
# texture then stay out of the weights. Higher levels help more on texture but lock sharp, small
# dots to the pixel grid; 0.1 was best or near it over blur 0.3 to 2 px, 7 to 20 px dots and
# textured or plain backgrounds (benchmarks/tracking.py prints the study).
CENTROID_LEVEL = 0.1
# Refits of each patch's background without the pixels off the previous fit and their
# neighbours (see _Patches._fit_background). Measured on the lab look with its bench beyond the
# plate's edge, noise-free, strain 0.06: magnitudes 0.54 % low with a single fit, 0.03 % with
# 1 or 2 refits, 0.03 % when the bench has the plate's colour (a second refit made the lab
# look's strain RMS 2 to 6 % worse over its conditions).
BACKGROUND_REFITS = 1
# The background may curve (a quadratic over the ring) where the ring's residuals say so
# strongly (see _Patches._fit_background and _curved; off: a plane everywhere): the quadratic
# is refitted CURVED_REFITS times on its own kept pixels (under a soft shadow 50 % deep the
# plane's cut kept 73 to 76 % of a shaded dot's ring), and must gain CURVED_EVIDENCE in the
# BIC for even odds against the plane (at 5 it took weight on the lab look's textured plate
# and its strain RMS rose 2 to 7 % over four conditions; at 20 the lab look's figures are
# the plane's to 4 digits, and a plain plate's shadow still curves: dBIC -100 to -290).
CURVED_BACKGROUND = True
CURVED_REFITS = 2
CURVED_EVIDENCE = 20.0
# A dot's picture is its own while its point asymmetry stays within this many robust spreads
# (at least the noise's own) of the median of its last SELF_HISTORY accepted frames: see
# _SelfLikeness.
SELF_HISTORY = 64
SELF_SPREADS = 8.0
SELF_RATIO = 6.0  # and at least this many times the median (a codec's blocks: up to 14)
SELF_WARMUP = 8  # until a dot has this many frames, the median of all dots' is its floor
ASYMMETRY_SECTORS = 8  # sectors of the disc and of its rim in the point asymmetry


class DotError(ValueError):
    """The dots of a frame do not match what the strip needs (message names the frame)."""


def to_gray(image: np.ndarray) -> np.ndarray:
    """Grey uint8 (h, w) view of a grey or BGR(A) frame."""
    if image.ndim == 2:
        return image if image.dtype == np.uint8 else np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 1:
        return to_gray(image[:, :, 0])
    code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
    return cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), code)


# ----------------------------------------------------------------------------------------------
# detection


def _background(gray: np.ndarray, kernel_px: float) -> np.ndarray:
    """Upper envelope of the grey levels on the scale of ``kernel_px`` (float32, like gray)."""
    h, w = gray.shape
    # Closing with a disc several dots wide removes dots; at reduced resolution it is cheap.
    f = max(1, int(kernel_px // 12))
    small = gray if f == 1 else cv2.resize(gray, (max(1, w // f), max(1, h // f)),
                                           interpolation=cv2.INTER_AREA)
    k = max(3, int(round(kernel_px / f)) | 1)
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    bg = cv2.morphologyEx(small, cv2.MORPH_CLOSE, se).astype(np.float32)
    # Smoothed, but never below the envelope: beside a large dark area (the bench around the
    # plate) a plain blur would sink under the light level and shrink the dots there.
    bg = np.maximum(cv2.GaussianBlur(bg, (0, 0), k / 4), bg)
    if f > 1:
        bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
    return bg


def _contrast(gray: np.ndarray, kernel_px: float, smooth_px: float
              ) -> tuple[np.ndarray, float]:
    """Relative darkness (bg - I) / bg smoothed by a Gaussian of ``smooth_px``, and its noise.

    The noise is the sensor's (from differences of neighbouring pixels, which neither
    illumination nor texture on the scale of the dots moves much) over the typical light
    level, reduced by the smoothing.
    """
    bg = _background(gray, kernel_px)
    c = (bg - gray.astype(np.float32)) / np.maximum(bg, 1.0)
    # Brighter than the background is no darkness (noise above the envelope, glints).
    c = cv2.GaussianBlur(np.maximum(c, 0.0), (0, 0), smooth_px)
    rows = gray[::4].astype(np.int16)
    diff = (rows[:, 1:] - rows[:, :-1]).ravel()
    med = _int_median(diff)
    sigma = 1.4826 * _int_median(np.abs(2 * diff - int(round(2 * med)))) / 2 / math.sqrt(2.0)
    # quantisation leaves at least 1/sqrt(12) grey levels; white noise under a Gaussian of s
    # keeps 1 / (2 sqrt(pi) s) of its standard deviation
    sigma = max(sigma, 12**-0.5) / (2.0 * math.sqrt(math.pi) * max(smooth_px, 0.5))
    return c, sigma / max(float(np.median(bg[::8, ::8])), 1.0)


def _int_median(a: np.ndarray) -> float:
    """np.median of an integer array, from its histogram (exact, and linear in time)."""
    lo = int(a.min())
    cum = np.cumsum(np.bincount((a - lo).astype(np.intp)))
    n = a.size
    return lo + (int(np.searchsorted(cum, (n - 1) // 2, side="right"))
                 + int(np.searchsorted(cum, n // 2, side="right"))) / 2


@dataclass
class _Candidates:
    x: np.ndarray  # pixel-level centres of the half-peak regions
    y: np.ndarray
    size: np.ndarray  # equivalent diameter of the half-peak region, px
    peak: np.ndarray  # peak relative contrast (smoothed)
    axis_ratio: np.ndarray
    fill: np.ndarray  # area / area of the moment ellipse (1 for a filled ellipse)


def _candidates(c: np.ndarray, thr: float, open_px: int = 0,
                max_area: float = np.inf) -> _Candidates:
    """Connected regions of the contrast image above ``thr`` and their shape statistics.

    open_px: diameter of a morphological opening of the mask, which cuts thin slits away from
    the dots they touch. Regions touching the image border (clamps, cut-off dots) or larger
    than ``max_area`` px are no dots and are dropped before any per-pixel work.
    """
    mask = (c > thr).astype(np.uint8)
    if open_px >= 3:
        se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (open_px | 1, open_px | 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, se)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, 8, cv2.CV_32S)
    x0, y0, bw, bh, area0 = (stats[:, i] for i in range(5))
    h, w = c.shape
    good = ((area0 >= 3) & (area0 <= max_area) & (x0 > 0) & (y0 > 0) & (x0 + bw < w)
            & (y0 + bh < h))
    good[0] = False
    empty = np.zeros(0)
    if not good.any():
        return _Candidates(empty, empty, empty, empty, empty, empty)
    yy, xx = np.nonzero(good[labels])
    lab = labels[yy, xx]
    cv = c[yy, xx]
    peak = np.zeros(n, cv.dtype)  # the dtype of the values: ufunc.at's fast path
    np.maximum.at(peak, lab.astype(np.intp), cv)
    peak = peak.astype(np.float64)
    # The half-peak region has the dot's own size whatever the threshold and the blur.
    keep = cv > 0.5 * peak[lab]
    yy, xx, lab = yy[keep].astype(float), xx[keep].astype(float), lab[keep]
    area = np.bincount(lab, minlength=n).astype(float)
    ok = area >= 3
    a = np.where(ok, area, 1.0)
    mx = np.bincount(lab, xx, n) / a
    my = np.bincount(lab, yy, n) / a
    # +1/12: a pixel is a unit square, not a point
    sxx = np.bincount(lab, xx * xx, n) / a - mx**2 + 1 / 12
    syy = np.bincount(lab, yy * yy, n) / a - my**2 + 1 / 12
    sxy = np.bincount(lab, xx * yy, n) / a - mx * my
    tr, det = sxx + syy, np.maximum(sxx * syy - sxy**2, 1e-12)
    disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0.0))
    l1, l2 = tr / 2 + disc, np.maximum(tr / 2 - disc, 1e-6)
    fill = area / (4 * np.pi * np.sqrt(det))
    sel = np.flatnonzero(ok & good)
    return _Candidates(mx[sel], my[sel], 2 * np.sqrt(area[sel] / np.pi), peak[sel],
                       np.sqrt(l1[sel] / l2[sel]), fill[sel])


# Dots of one strip share a shape: round face-on, ellipses of one aspect when the strip is
# filmed obliquely (aspect 0.5, 60 deg off the normal, is an axis ratio of 2). The scale vote
# takes solid candidates up to this axis ratio, each voting for those of its own size and shape.
_VOTE_AXIS_RATIO = 2.2
_VOTE_SHAPE = np.log(1.15)  # shapes alike: axis ratios within 15 %


def _shape_group(cand: _Candidates, idx: np.ndarray) -> np.ndarray:
    """Of candidates ``idx``, those of the size and shape most share, the solid ones voting.

    Each candidate votes, by its squared signal-to-noise ratio (darkness times diameter), for
    the sizes within 20 % and axis ratios within 15 % of its own: the printed dots share one
    size and shape, specks of texture and pieces of slits do not, and a few small dark screw
    sockets do not outweigh them.
    """
    solid = idx[(cand.axis_ratio[idx] <= _VOTE_AXIS_RATIO) & (cand.fill[idx] >= 0.9)]
    solid = solid if solid.size else idx
    ls, la = np.log(cand.size[solid]), np.log(cand.axis_ratio[solid])
    near = ((np.abs(ls[:, None] - ls[None, :]) < np.log(1.2))
            & (np.abs(la[:, None] - la[None, :]) < _VOTE_SHAPE))
    centre = int(np.argmax(near @ (cand.peak[solid] * cand.size[solid]) ** 2))
    return solid[near[centre]]


def _common_size(cand: _Candidates, idx: np.ndarray) -> float:
    """The dots' diameter: the median size of the group of one size and shape."""
    return float(np.exp(np.median(np.log(cand.size[_shape_group(cand, idx)]))))


# A dot's half-darkness diameter against the common one. Printed dots vary (sd 15 % leaves the
# smallest of 20 at 0.62 and the largest at 1.4, and blur shrinks a small dot's half-darkness
# region further): where the dots' count is known, the wide range, whose extra candidates
# (slits' ends, specks) the ranking by likeness drops; else the narrow one. A tracker's
# full-frame search keeps to its strip's own sizes, within the narrow range at least: pieces
# of a hand sweeping over the strip are as dark and as round as the dots, often 0.55 d.
_SIZE_RANGE = (0.7, 1.45)
_SIZE_RANGE_COUNTED = (0.5, 1.6)


def _population(peak: np.ndarray) -> float:
    """Darkness of the dots among candidates of peak darkness ``peak``: the median of the
    darkest ones (within 0.6 of the 98th percentile). Dots are the darkest round things of
    their size in view, and a plain median would sink towards the clutter (bench texture,
    screw heads) when that outnumbers them."""
    return float(np.median(peak[peak >= 0.6 * np.percentile(peak, 98)]))


def _select(cand: _Candidates, d: float | None, max_axis_ratio: float,
            min_fill: float, n_expected: int | None = None,
            size_range: tuple[float, float] | None = None) -> tuple[np.ndarray, float]:
    """Indices of the candidates that are dots, and the dots' common diameter (``d`` if given).

    A dot is round and solid, off the image border, of the common size, and about as round
    and as dark as the others (the dots of a strip are printed alike; sizes within
    ``size_range`` times the common one, by default _SIZE_RANGE_COUNTED with ``n_expected``
    and _SIZE_RANGE without). With ``n_expected`` (the strip's dot count) and more
    candidates than that, the ones least like the dots' darkness, size and shape go first.
    """
    shape_ok = (cand.axis_ratio <= max_axis_ratio) & (cand.fill >= min_fill)
    shape_ok &= cand.size >= 2.5
    idx = np.flatnonzero(shape_ok)
    if idx.size == 0:
        return idx, float(np.nan if d is None else d)
    d = _common_size(cand, idx) if d is None else float(d)
    if size_range is None:
        size_range = _SIZE_RANGE if n_expected is None else _SIZE_RANGE_COUNTED
    idx = idx[(cand.size[idx] > size_range[0] * d) & (cand.size[idx] < size_range[1] * d)]
    if idx.size == 0:
        return idx, d
    many = n_expected is not None and idx.size > n_expected
    if many:
        # Likeness of shape is to the dots' own: round, or ellipses of one aspect on a strip
        # seen obliquely (where the round pieces a slit breaks into are the unlike ones).
        shape = float(np.median(np.log(cand.axis_ratio[_shape_group(cand, idx)])))
        shape = shape if shape > np.log(1.3) else 0.0
        # The darkest of the roundest n_expected set the dots' darkness and size: clutter of
        # the dots' size (bench texture, screw sockets) may be as dark, but is rarely as round.
        roundness = np.abs(np.log(cand.axis_ratio[idx]) - shape) + (1.0 - cand.fill[idx])
        seed = idx[np.argsort(roundness, kind="stable")[:n_expected]]
        ref = _population(cand.peak[seed])
        size = float(np.median(cand.size[seed][cand.peak[seed] >= 0.8 * ref]))
    else:
        ref, size = _population(cand.peak[idx]), d
    idx = idx[cand.peak[idx] >= 0.6 * ref]
    if idx.size:
        ar = cand.axis_ratio[idx]
        dark = cand.peak[idx] >= 0.8 * ref
        typical = float(np.median(ar[dark])) if dark.any() else 1.0
        idx = idx[ar <= min(max_axis_ratio, max(1.3, 1.25 * typical))]
    if many and idx.size > n_expected:
        unlike = (np.abs(np.log(cand.peak[idx] / ref)) + np.abs(np.log(cand.size[idx] / size))
                  + 3.0 * (np.abs(np.log(cand.axis_ratio[idx]) - shape) + 1.0 - cand.fill[idx]))
        idx = _gathered(cand, idx[np.argsort(unlike, kind="stable")], n_expected)
    return idx, d


def _gathered(cand: _Candidates, ranked: np.ndarray, n: int) -> np.ndarray:
    """The ``n`` best of ``ranked`` (candidate indices, best first) that lie together.

    A strip's dots each have a neighbour (the other dot of the cell, or the next cell's) at
    about the same distance; a round blob of bench texture far from the strip has none. Such
    a loner is swapped for the best remaining candidate near the others, while one is there.
    """
    xy = np.column_stack([cand.x[ranked], cand.y[ranked]])
    chosen, rest = list(range(n)), list(range(n, len(ranked)))
    for _ in range(len(ranked)):
        dist = np.linalg.norm(xy[chosen][:, None] - xy[chosen][None], axis=2)
        np.fill_diagonal(dist, np.inf)
        nn = dist.min(1)
        limit = 2.5 * float(np.median(nn))
        worst = int(np.argmax(nn))
        if nn[worst] <= limit:
            break
        others = [c for i, c in enumerate(chosen) if i != worst]
        near = [j for j in rest if np.linalg.norm(xy[others] - xy[j], axis=1).min() <= limit]
        if not near:
            break  # nothing better: keep the loner (the pairing judges it)
        chosen = others + [near[0]]
        rest.remove(near[0])
    return np.sort(ranked[chosen])


def _dot_scale(gray: np.ndarray, min_contrast: float, d: float | None = None,
               n_expected: int | None = None) -> tuple[float, float, float]:
    """The dots' diameter (px; ``d`` if given), darkness and axis ratio (major / minor), NaN
    if no dot is seen.

    Works at a generous background scale. Thresholds double from the noise floor: at too low
    a level dots merge with shadows, texture and slits, at too high a level faint dots vanish.
    The level whose round candidates of one common size weigh most (each by its squared
    darkness times diameter, a matched filter's signal-to-noise ratio: dots are the darkest
    round things of their size in view) wins, and gives that size and darkness. With
    ``n_expected``, a level's group counts only its n_expected heaviest members, scaled down
    when it has fewer.
    """
    # Large frames are searched at half size: dots of 6 px and more still show, at a quarter
    # of the cost.
    f = 2 if min(gray.shape) >= 600 else 1
    if f > 1:
        gray = cv2.resize(gray, (gray.shape[1] // f, gray.shape[0] // f),
                          interpolation=cv2.INTER_AREA)
        d = None if d is None else d / f
    kernel = max(24.0, min(gray.shape) / 6)
    c, noise = _contrast(gray, kernel, 1.0)
    level = max(min_contrast, 5.0 * noise)
    top = float(c.max())
    best, out = 0.0, (np.nan, np.nan, np.nan)
    while level < 0.9 * top:
        # The opening cuts lines up to 2 px wide (slits) away from the dots they touch.
        cand = _candidates(c, level, open_px=3, max_area=kernel**2)
        rnd = np.flatnonzero((cand.axis_ratio <= _VOTE_AXIS_RATIO) & (cand.fill >= 0.9)
                             & (cand.size >= 2.5))
        if rnd.size:
            group = _shape_group(cand, rnd)
            size = float(np.exp(np.median(np.log(cand.size[group])))) if d is None else float(d)
            shape = np.median(np.log(cand.axis_ratio[group]))
            member = rnd[(np.abs(np.log(cand.size[rnd] / size)) < np.log(1.25))
                         & (np.abs(np.log(cand.axis_ratio[rnd]) - shape) < _VOTE_SHAPE)]
            pk = cand.peak[member]
            # each by its squared signal-to-noise ratio (darkness times diameter): specks of
            # texture at a low level outnumber the dots but weigh less
            w = np.sort((pk * cand.size[member]) ** 2)[::-1]
            if n_expected:
                # a group that cannot supply the strip's dots (screw sockets at the clamps)
                # is not the strip, however dark
                w = w[:n_expected] * min(1.0, w.size / n_expected)
            weight = float(w.sum())
            if weight > best:
                # the darkness of the dots, not of the texture blobs of their size
                best, out = weight, (size * f, _population(pk), float(np.exp(shape)))
        level *= 2.0
    return out


def _detect(gray: np.ndarray, diameter_px: float | None, *, min_contrast: float,
            max_axis_ratio: float, min_fill: float, darkness: float | None = None,
            axis_ratio: float | None = None,
            n_expected: int | None = None, size_range: tuple[float, float] | None = None
            ) -> tuple[_Candidates, np.ndarray, float]:
    """Candidates, the indices of the dots among them, and the dots' diameter.

    darkness, axis_ratio: the dots' peak relative darkness and their axis ratio when known (a
    tracker's reference), else they are measured with the scale.
    """
    d = diameter_px
    if d is None or darkness is None:
        d, darkness, axis_ratio = _dot_scale(gray, min_contrast, d, n_expected)
        if not np.isfinite(d):
            return _candidates(np.zeros((3, 3), np.float32), 1.0), np.zeros(0, int), d
    # A kernel just wider than a blurred dot: the background follows soft shadows. The level,
    # 40 % of the dots' darkness, drops texture and cuts dots out of shadows and blots.
    kernel = 2.0 * d + 6.0
    c, noise = _contrast(gray, kernel, max(0.8, d / 10))
    thr = max(min_contrast, 5.0 * noise, 0.4 * darkness)
    # The opening, half the dots' width, cuts slits away; across an oblique strip's ellipses
    # that width is their minor axis.
    ar = axis_ratio if axis_ratio is not None and axis_ratio > 1.3 else 1.0
    cand = _candidates(c, thr, open_px=int(round(0.5 * d / ar)), max_area=kernel**2)
    idx, _ = _select(cand, d, max_axis_ratio, min_fill, n_expected, size_range)
    # A dot split in two by noise or a crossing line: keep its stronger half.
    if idx.size > 1:
        xy = np.column_stack([cand.x[idx], cand.y[idx]])
        near = np.linalg.norm(xy[:, None] - xy[None], axis=2) < 0.5 * d
        stronger = cand.peak[idx][None, :] > cand.peak[idx][:, None]
        idx = idx[~(near & stronger).any(1)]
    if diameter_px is None and idx.size:
        d = float(np.median(cand.size[idx]))
    return cand, idx, float(d)


def locate_dots(image: np.ndarray, *, diameter_px: float | None = None,
                method: str = "centroid", min_contrast: float = 0.04,
                max_axis_ratio: float = 2.2, min_fill: float = 0.8,
                n_expected: int | None = None) -> pd.DataFrame:
    """Find the dark round dots of one frame.

    image: grey or BGR uint8 (h, w[, 3]). diameter_px: optional hint of the dots' diameter
    (otherwise estimated from the frame). method: sub-pixel centre estimator, one of
    "centroid", "fit", "radial". min_contrast: least relative darkness (bg - I) / bg of a dot;
    max_axis_ratio and min_fill: shape limits (slits are long, clamps and blots are irregular).
    n_expected: the number of dots in view when known (a strip's 2 n_cells): of more
    candidates, those least like the dots in darkness, size and roundness are dropped.

    Returns one row per dot: x, y (px, pixel centres at integers), x_err, y_err (px, standard
    errors), mass (integrated darkness, grey levels px^2), size (diameter px at half darkness),
    contrast (peak relative darkness), axis_ratio, fill. The frame attribute
    ``attrs["diameter_px"]`` holds the estimated common diameter.
    """
    _check_method(method)
    gray = to_gray(image)
    cand, idx, d = _detect(gray, diameter_px, min_contrast=min_contrast,
                           max_axis_ratio=max_axis_ratio, min_fill=min_fill,
                           n_expected=n_expected)
    cols = ["x", "y", "x_err", "y_err", "mass", "size", "contrast", "axis_ratio", "fill"]
    if idx.size == 0:
        out = pd.DataFrame({k: np.zeros(0) for k in cols})
        out.attrs["diameter_px"] = d
        return out
    cen = refine_centres(gray, np.column_stack([cand.x[idx], cand.y[idx]]), d, method=method)
    out = pd.DataFrame({
        "x": cen.x, "y": cen.y, "x_err": cen.x_err, "y_err": cen.y_err, "mass": cen.mass,
        "size": cand.size[idx], "contrast": cand.peak[idx],
        "axis_ratio": cand.axis_ratio[idx], "fill": cand.fill[idx],
    })
    # A dot too near the image's edge for its window cannot be measured.
    out = out[np.isfinite(cen.x)].reset_index(drop=True)
    out.attrs["diameter_px"] = d
    return out


# ----------------------------------------------------------------------------------------------
# sub-pixel centres


@dataclass
class Centres:
    """Sub-pixel centres of n dots (arrays of shape (n,); px and grey levels)."""

    x: np.ndarray
    y: np.ndarray
    x_err: np.ndarray  # standard errors from the image noise
    y_err: np.ndarray
    mass: np.ndarray  # integrated darkness inside the window, grey levels px^2
    contrast: np.ndarray  # mean darkness inside the dot's disc over the local background
    radius: np.ndarray  # sqrt(2 <r^2>) of the darkness: the disc radius for a sharp disc
    noise: np.ndarray  # grey-level noise measured on each patch's border ring
    offset: np.ndarray  # distance of the centre from the patch centre, px
    asymmetry: np.ndarray  # darkness unlike its mirror through the centre (see _asymmetry)


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown centre method {method!r}; choose one of {', '.join(METHODS)}")


@functools.lru_cache(maxsize=16)
def _geometry(hw: int, r_in: float):
    """Patch offsets, border-ring mask, the ring's design matrix (plane, then quadratic
    columns), its rows' outer products (the plane's and all), the plane's pseudo-inverse, the
    ring's neighbours and its pairs of neighbours along rows (cached per size)."""
    o = np.arange(-hw, hw + 1, dtype=np.float64)
    ring = np.hypot(o[None, :], o[:, None]) >= r_in
    oy, ox = np.nonzero(ring)
    x, y = (ox - hw).astype(np.float64), (oy - hw).astype(np.float64)
    # plane columns first; the quadratic's over hw, so that its coefficients are grey levels
    # at the ring's scale and its normal matrix stays well conditioned
    A = np.column_stack([np.ones(ox.size), x, y, x * x / hw, x * y / hw, y * y / hw])  # (m, 6)
    AA = (A[:, :, None] * A[:, None, :]).reshape(-1, 36)  # (m, 36) outer products
    AA3 = (A[:, :3, None] * A[:, None, :3]).reshape(-1, 9)  # the plane's
    # each ring pixel's four neighbours as ring indices (itself where a neighbour is not in
    # the ring): growing a mask of ring pixels by one without the whole patch
    index = np.full(ring.shape, -1)
    index[oy, ox] = np.arange(ox.size)
    P = ring.shape[0]
    nb = []
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        ny, nx = np.clip(oy + dy, 0, P - 1), np.clip(ox + dx, 0, P - 1)
        j = index[ny, nx]
        nb.append(np.where(j >= 0, j, np.arange(ox.size)))
    nb = np.stack(nb)
    # ring pixels with their right-hand neighbour in the ring: (2, k) ring indices
    left = np.flatnonzero(nb[3] != np.arange(ox.size))
    return o, ring, A, AA3, AA, np.linalg.pinv(A[:, :3]).T, nb, np.stack([left, nb[3][left]])


class _Patches:
    """Square patches of side 2 hw + 1 around integer centres, with their ring background."""

    def __init__(self, image: np.ndarray, xy: np.ndarray, diameter_px: float,
                 levels: tuple[float, float] | None = None):
        r = 0.5 * float(diameter_px)
        self.r_disc = r
        self.r_in = 1.25 * r + 2.0  # the window holds the blurred dot
        self.hw = hw = int(math.ceil(self.r_in + max(3.0, 0.4 * r)))
        (self.o, self.ring, A, AA3, AA, A_pinv_t, self.ring_nb,
         self.ring_pairs) = _geometry(hw, self.r_in)
        self.o32 = self.o.astype(np.float32)
        self.ox, self.oy = self.o[None, :], self.o[:, None]
        h, w = image.shape[:2]
        self.ix = np.rint(xy[:, 0]).astype(int)
        self.iy = np.rint(xy[:, 1]).astype(int)
        off = np.arange(-hw, hw + 1)
        rows = np.minimum(np.maximum(self.iy[:, None] + off, 0), h - 1)
        cols = np.minimum(np.maximum(self.ix[:, None] + off, 0), w - 1)
        self.img = image[rows[:, :, None], cols[:, None, :]].astype(np.float32)  # (n, P, P)
        if levels is not None:  # a luma plane's patches to grey levels, rounded and saturated
            self.img *= np.float32(levels[0])
            self.img += np.float32(levels[1])
            np.rint(self.img, out=self.img)
            np.clip(self.img, 0, 255, out=self.img)
        self.inside = ((self.iy - hw >= 0) & (self.iy + hw < h)
                       & (self.ix - hw >= 0) & (self.ix + hw < w))
        self._fit_background(A, AA3, AA, A_pinv_t)

    def _kept(self, res: np.ndarray, sd: np.ndarray) -> np.ndarray:
        """The ring pixels (n, m) within 3 ``sd`` of a fit's residuals ``res`` (n, m), less
        the neighbours of those beyond (floor: a flat ring of a clean or low-bit image must
        keep its pixels)."""
        off = np.abs(res) >= 3.0 * np.maximum(sd, 0.5)[:, None]
        return ~(off | off[:, self.ring_nb].any(1))

    def _fit_background(self, A, AA3, AA, A_pinv_t) -> None:
        """Robust surface on the border ring: local background under illumination gradients.

        A neighbouring dot, a slit or the bench beyond the plate's edge in the ring is dark
        and is left out. The plane starts from the ring's brighter half (the plate, where the
        bench fills much of the ring: a plain fit there is a ramp from bench to plate, above
        the plate on the far side, which made the dots' darkness there and threw a centre 3 to
        8 px off, 12 to 13 px from a 14 px dot's centre to the edge), then is refitted
        ``BACKGROUND_REFITS`` times without the pixels beyond 3 standard deviations of the
        previous fit and their neighbours (the blurred rim of an edge, darker than the plate by
        less than the cut). A single fit kept that rim, which tilted the plane by 0.2 to 0.3
        grey levels per px and pulled each dot away from an edge 15 px from its centre by 0.03
        to 0.05 px: strains read 0.5 % low in magnitude on the lab look, about a frame late at
        the snap threshold at 30 fps.

        With ``CURVED_BACKGROUND`` the background is that plane plus a quadratic's difference
        from it, weighted by the quadratic's posterior probability from the Bayesian
        information criterion on the ring's kept pixels (``_curved``; a weight, not a choice:
        a dot switching between the two from frame to frame would jump). The light curves
        across a window under a soft shadow (one or two cell pitches wide), where a plane
        threw noise-free 14 px dots 0.14 to 0.55 px RMS towards the shadow's dark side (the
        quadratic 0.04 to 0.15) and cut the ring's shaded side as "off" it; where the ring is
        flat the plane keeps its weight. The plate's own texture on the dots' scale (the lab
        look's 4 %) is neither: its error is in the dot's edge as much as in the ring, no
        smooth surface over the ring removes it, and it hides a shadow's curvature from the
        criterion (a slow lab-look snap clip at 30 fps: the texture alone took the snaps
        within a frame from 6 of 6 to 1 of 6; a quadratic everywhere left them within 0.3
        frame of where they were, and made the lab look's strain 5 to 19 % worse).
        """
        v = self.img[:, self.ring].astype(np.float64)  # (n, m)
        P3 = A[:, :3]
        coef = v @ A_pinv_t
        res = v - coef @ P3.T
        mad = 1.4826 * _median_rows(np.abs(res))[:, None] + 1e-3
        wgt = (np.abs(res) < 3.0 * mad) & (v >= _median_rows(v)[:, None])
        for refit in range(BACKGROUND_REFITS + 1):
            coef, cov3, res, sd = _plane_fit(v, wgt.astype(np.float64), P3, AA3)
            if refit == 0:
                # the brighter half scatters about its own plane by sqrt(1 - 2 / pi) = 0.6 of
                # the noise: the cut is on the noise's scale
                sd = sd / 0.6
            if refit < BACKGROUND_REFITS:
                wgt = self._kept(res, sd)
        if CURVED_BACKGROUND:
            coef, cov3 = _curved(v, wgt, res, A, AA, AA3, self.ring_pairs, coef, cov3,
                                 self._kept)
        self.cov_unit = cov3
        # The noise for the stated errors: the scatter about the plane within 3 MADs of it,
        # the rims left in (texture on the dots' scale and the rim of an edge move a centre
        # as noise would: the refits' own scatter gave 10 % smaller errors and a 95 %
        # coverage of 0.89 on a shaken lab clip, 0.93 with this), the bench left out. About
        # the plane even where the background curves: what a quadratic takes out of the
        # ring's scatter is mostly texture, which it does not take out of the dot's edge
        # (with a quadratic on every dot, its own scatter covered a slow lab-look snap clip's
        # strain 0.81 of the time against 0.84 for the plane's).
        near = np.abs(res) < 3.0 * 1.4826 * _median_rows(np.abs(res))[:, None] + 1e-3
        noise = np.sqrt((near * res**2).sum(1) / np.maximum(near.sum(1) - 3, 1))
        b0 = np.maximum(coef[:, 0], 1.0)
        self.coef = coef
        c32 = coef.astype(np.float32)
        X, Y = self.o32[None, None, :], self.o32[None, :, None]
        bg = c32[:, 0, None, None] + c32[:, 1, None, None] * X + c32[:, 2, None, None] * Y
        curved = np.flatnonzero(np.any(coef[:, 3:] != 0, axis=1))
        if curved.size:
            q = c32[curved] / np.float32(self.hw)
            bg[curved] += (q[:, 3, None, None] * X * X + q[:, 4, None, None] * X * Y
                           + q[:, 5, None, None] * Y * Y)
        # Darkness relative to the local light, in grey levels at the patch centre: a dot's
        # darkness is then even across it under an illumination gradient.
        scale = b0.astype(np.float32)[:, None, None] / np.maximum(bg, np.float32(1))
        bg -= self.img
        bg *= scale
        self.dark = bg  # (n, P, P) float32, dark dots positive
        # grey levels; at least the 1/sqrt(12) of quantisation (a flat ring of a low-bit image
        # has no scatter, and a zero noise would give zero weights their say in the stderr)
        self.noise = np.maximum(noise, 12**-0.5)


def _curved(v: np.ndarray, wgt: np.ndarray, res: np.ndarray, A: np.ndarray, AA: np.ndarray,
            AA3: np.ndarray, pairs: np.ndarray, coef: np.ndarray, cov3: np.ndarray, kept
            ) -> tuple[np.ndarray, np.ndarray]:
    """The background of the ring values v (n, m) as the plane (coef (n, 3), cov3 (n, 3, 3)
    and residuals res (n, m) of _plane_fit on the pixels ``wgt`` (n, m) bool) plus the
    quadratic's difference from it, on the design A (m, 6) (AA, AA3: its rows' outer
    products, all and the plane's), weighted by the quadratic's posterior probability against
    a plane through the same pixels, ``1 / (1 + exp((dBIC + CURVED_EVIDENCE) / 2))``:
    coefficients (n, 6) and the plane part's covariance over the noise's variance (n, 3, 3).
    The quadratic is fitted to the plane's pixels; where it may win, it is refitted
    ``CURVED_REFITS`` times on those ``kept(res, sd)`` keeps of its own fit (a plane cut the
    shaded side of a ring as off it).

    The criterion counts the ring's pixels as independent only as far as the quadratic's
    residuals are uncorrelated between neighbours (``pairs`` (2, k): ring indices of
    neighbours along the patch's rows): texture on the dots' scale is a smooth surface at the
    scale of a pixel. On the lab look the residuals' correlation is about 0.6 (20 to 26
    independent pixels of 400), under a shadow on a plain plate about 0 (dBIC -100 to -290).
    """
    w = wgt.astype(np.float64)
    c6, cov, r6, sd6 = _quadratic_fit(v, w, A, AA)
    # The criterion is concave in the independent pixels' number: at its ends (7 and all the
    # pixels) it bounds it from below, so where both ends leave the quadratic no weight its
    # correlation is not worth measuring (on a plain plate every dot, on the lab look's
    # textured plate 22 to 38 % of them).
    m = np.maximum(w.sum(1), 7.0)
    gain = np.log(np.maximum((w * r6**2).sum(1), 1e-12) / np.maximum((w * res**2).sum(1),
                                                                      1e-12))
    bic = np.minimum(7.0 * gain + 3.0 * np.log(7.0), m * gain + 3.0 * np.log(m))
    maybe = np.flatnonzero(bic + CURVED_EVIDENCE < 10.0)
    if maybe.size:
        bic[maybe] = _curvature_bic(w[maybe], r6[maybe], (w[maybe] * res[maybe]**2).sum(1),
                                    pairs)
    # only where the quadratic may take weight (p above 0.7 % after this fit) is it refitted
    todo = np.flatnonzero(bic + CURVED_EVIDENCE < 10.0)
    if todo.size:
        vt, wt = v[todo], w[todo]
        ct, cvt, rt, st = c6[todo], cov[todo], r6[todo], sd6[todo]
        for _ in range(CURVED_REFITS):
            wt = kept(rt, st).astype(np.float64)
            ct, cvt, rt, st = _quadratic_fit(vt, wt, A, AA)
        _, _, r3, _ = _plane_fit(vt, wt, A[:, :3], AA3)
        c6[todo], cov[todo] = ct, cvt
        bic[todo] = _curvature_bic(wt, rt, (wt * r3**2).sum(1), pairs)
    p = np.zeros(len(v))  # elsewhere at most 0.7 %, and from a bound: the plane's
    p[todo] = 0.5 * (1.0 - np.tanh(np.clip(0.25 * (bic[todo] + CURVED_EVIDENCE), -30, 30)))
    p = np.where(p > 1e-3, p, 0.0)
    coef = np.pad(coef, ((0, 0), (0, 3)))
    coef += p[:, None] * (c6 - coef)
    return coef, cov3 + p[:, None, None] * (cov[:, :3, :3] - cov3)


def _quadratic_fit(v: np.ndarray, w: np.ndarray, A: np.ndarray, AA: np.ndarray):
    """Weighted least-squares quadratics through v (n, m), weights w (n, m), on the design A
    (m, 6) (AA (m, 36) its rows' outer products): coefficients (n, 6), their covariance over
    the noise's variance (n, 6, 6), residuals (n, m), residual standard deviations (n,)."""
    cov = np.linalg.inv((w @ AA).reshape(-1, 6, 6) + 1e-9 * np.eye(6))
    c6 = np.einsum("nij,nj->ni", cov, (w * v) @ A)
    r6 = v - c6 @ A.T
    return c6, cov, r6, np.sqrt((w * r6**2).sum(1) / np.maximum(w.sum(1) - 6, 1))


def _curvature_bic(w: np.ndarray, r6: np.ndarray, rss3: np.ndarray, pairs: np.ndarray
                   ) -> np.ndarray:
    """BIC of the quadratics (residuals r6 (n, m) on weights w) less the planes' (residual
    sums of squares rss3 (n,) on the same weights), over the pixels' independent number: the
    lag-one correlation of the weighted residuals between neighbours along the patch's rows
    (``pairs`` (2, k) ring indices) shrinks it as a correlated series' does (as the square
    of a series' factor: the correlation runs along columns too)."""
    wr = w * r6
    a, b = wr[:, pairs[0]], wr[:, pairs[1]]
    rho = (a * b).sum(1) / np.maximum((a * a * w[:, pairs[1]]).sum(1), 1e-12)
    rho = np.clip(rho, 0.0, 0.95)
    m = np.maximum(w.sum(1), 7.0)
    m_eff = np.maximum(m * ((1 - rho) / (1 + rho)) ** 2, 7.0)
    rss6 = np.maximum((wr * r6).sum(1), 1e-12)
    return m_eff * np.log(rss6 / np.maximum(rss3, 1e-12)) + 3.0 * np.log(m_eff)


def _plane_fit(v: np.ndarray, wgt: np.ndarray, A: np.ndarray, AA: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares planes through the ring values v (n, m) with weights wgt (n, m)
    on the design A (m, 3) (AA: its rows' outer products (m, 9)): coefficients (n, 3), their
    covariance over the noise's variance (n, 3, 3), residuals (n, m) and the weighted residual
    standard deviation (n,)."""
    a, b, c, _, d, e, _, _, f = (wgt @ AA + 1e-9 * np.eye(3).ravel()).T
    # the symmetric 3 x 3 inverse in closed form (np.linalg.inv costs more on small stacks)
    cof = np.stack([d * f - e * e, c * e - b * f, b * e - c * d, a * f - c * c, b * c - a * e,
                    a * d - b * b], axis=1)
    det = a * cof[:, 0] + b * cof[:, 1] + c * cof[:, 2]
    cov_unit = (cof[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]] / det[:, None]).reshape(-1, 3, 3)
    coef = np.einsum("nij,nj->ni", cov_unit, (wgt * v) @ A)
    res = v - coef @ A.T
    dof = np.maximum(wgt.sum(1) - 3, 1)
    return coef, cov_unit, res, np.sqrt((wgt * res**2).sum(1) / dof)


def _grown(mask: np.ndarray) -> np.ndarray:
    """A stack of masks (n, P, P) grown by one pixel along rows and columns."""
    out = mask.copy()
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    out[:, :, 1:] |= mask[:, :, :-1]
    out[:, :, :-1] |= mask[:, :, 1:]
    return out


def _median_rows(a: np.ndarray) -> np.ndarray:
    """np.median(a, axis=1) of a finite (n, m) array, exactly, at a fifth of its cost: one
    partition (the lower middle value is the largest of the lower half)."""
    k = a.shape[1] // 2
    part = np.partition(a, k, axis=1)
    if a.shape[1] % 2:
        return part[:, k]
    return (part[:, :k].max(1) + part[:, k]) / 2


def _margins(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column and row sums (n, P) of a stack of patches (n, P, P) float32, as float64. Summed
    in float32 (a fraction of the time of float64 sums): over a patch's side the rounding is
    about 1e-7 of the sum, 1e-5 px or less in a centre."""
    return (np.einsum("nij->nj", a).astype(np.float64),
            np.einsum("nij->ni", a).astype(np.float64))


def _centroid(p: _Patches, cx: np.ndarray, cy: np.ndarray, iters: int = 3,
              level: np.ndarray | None = None):
    """Windowed centroid of the background-subtracted darkness.

    level: (n,) darkness subtracted (and clipped at zero) before weighting, which leaves the
    background's noise and texture out of the weights.
    Returns cx, cy (offsets from the patch centre), their variances, the mass and the window
    (for ``level``, the window times the mask of the pixels above it).
    """
    D, o = p.dark, p.o32
    if level is not None:
        D = D - level[:, None, None].astype(np.float32)
        above = D > 0
        D = np.where(above, D, np.float32(0))
    edge = np.float32(p.r_in + 0.5)
    for it in range(iters):
        # float32 and in place: this loop is most of the per-frame work of a tracker
        dx2 = (o[None, :] - cx[:, None].astype(np.float32)) ** 2
        dy2 = (o[None, :] - cy[:, None].astype(np.float32)) ** 2
        m = np.sqrt(dy2[:, :, None] + dx2[:, None, :])
        np.subtract(edge, m, out=m)
        np.maximum(m, 0.0, out=m)
        np.minimum(m, 1.0, out=m)
        if level is not None and it == iters - 1:  # D is 0 there already: the returned window
            m *= above
        W = m * D
        col, row = _margins(W)  # (n, P)
        S = col.sum(1)
        S = np.where(np.abs(S) > 1e-9, S, 1e-9)
        cx, cy = col @ p.o / S, row @ p.o / S
    o = p.o
    dx, dy = o[None, :] - cx[:, None], o[None, :] - cy[:, None]  # (n, P)
    m2x, m2y = _margins(m * m)
    mx, my = _margins(m)
    s2 = p.noise**2
    # Pixel noise straight through the weights, plus the error of the fitted plane's slopes.
    vx = s2 * (m2x * dx**2).sum(1) / S**2
    vy = s2 * (m2y * dy**2).sum(1) / S**2
    gx = (mx * dx * o).sum(1) / S
    gy = (my * dy * o).sum(1) / S
    vx += s2 * gx**2 * p.cov_unit[:, 1, 1]
    vy += s2 * gy**2 * p.cov_unit[:, 2, 2]
    return cx, cy, vx, vy, S, m


def _disc_fit(p: _Patches, cx: np.ndarray, cy: np.ndarray, A0: np.ndarray, iters: int = 6):
    """Gauss-Newton fit of a blurred disc (erfc edge) on a constant to the darkness.

    Returns cx, cy and their variances (from the fit's Jacobian and residuals).
    """
    n = cx.size
    use = np.hypot(p.ox, p.oy) <= p.hw + 0.5
    ox = np.broadcast_to(p.ox, use.shape)[use]
    oy = np.broadcast_to(p.oy, use.shape)[use]
    z = p.dark[:, use].astype(np.float64)  # (n, m)
    theta = np.column_stack([cx, cy, np.full(n, p.r_disc), np.maximum(A0, 1.0),
                             np.full(n, 1.0), np.zeros(n)])  # x, y, R, A, s, c0
    for _ in range(iters):
        J, res = _disc_jacobian(theta, ox, oy, z)
        JTJ = np.einsum("nmi,nmj->nij", J, J)
        g = np.einsum("nmi,nm->ni", J, res)
        diag = np.einsum("nii->ni", JTJ)
        damp = 1e-3 * diag[:, :, None] * np.eye(6) + 1e-9 * np.eye(6)  # Levenberg
        theta = theta + np.linalg.solve(JTJ + damp, g[..., None])[..., 0]
        theta[:, 4] = np.clip(theta[:, 4], 0.2, 0.5 * p.hw)
        theta[:, 2] = np.clip(theta[:, 2], 0.5, p.hw)
    J, res = _disc_jacobian(theta, ox, oy, z)
    JTJ = np.einsum("nmi,nmj->nij", J, J)
    s2 = (res**2).sum(1) / max(z.shape[1] - 6, 1)
    cov = np.linalg.inv(JTJ + 1e-9 * np.eye(6)) * s2[:, None, None]
    return theta[:, 0], theta[:, 1], cov[:, 0, 0], cov[:, 1, 1]


def _disc_jacobian(theta, ox, oy, z):
    cx, cy, R, A, s, c0 = (theta[:, i, None] for i in range(6))
    dx, dy = ox - cx, oy - cy
    r = np.sqrt(dx**2 + dy**2 + 1e-6)
    u = (r - R) / (math.sqrt(2.0) * s)
    phi = 0.5 * erfc(u)
    g = A * np.exp(-(u**2)) / math.sqrt(math.pi)  # -d model / d u
    k = g / (math.sqrt(2.0) * s)
    model = c0 + A * phi
    J = np.stack([k * dx / r, k * dy / r, k, phi, g * u / s, np.ones_like(r)], axis=-1)
    return J, z - model


def _radial(p: _Patches, cx: np.ndarray, cy: np.ndarray):
    """Radial-symmetry centre (Parthasarathy 2012) of the background-subtracted darkness."""
    D = p.dark
    # Gradients at the pixel corners from the two diagonal differences, then a 3x3 mean.
    du = D[:, :-1, 1:] - D[:, 1:, :-1]  # along (1, -1)
    dv = D[:, :-1, :-1] - D[:, 1:, 1:]  # along (-1, -1)
    gx = _box3((du - dv) / 2)
    gy = _box3(-(du + dv) / 2)
    xm, ym = (p.ox[:, :-1] + 0.5)[None], (p.oy[:-1, :] + 0.5)[None]
    g2 = gx**2 + gy**2
    g = np.sqrt(np.where(g2 > 0, g2, 1e-24))
    nx, ny = -gy / g, gx / g  # unit normals of the lines along the gradients
    dist = np.hypot(xm - cx[:, None, None], ym - cy[:, None, None])
    # Only the dot's own edge: nothing from the ring, where neighbours and slits may lie.
    w = g2 / np.maximum(dist, 0.5) * (dist <= p.r_in)
    a11, a12, a22 = ((w * a * b).sum((1, 2)) for a, b in ((nx, nx), (nx, ny), (ny, ny)))
    c = nx * xm + ny * ym
    b1, b2 = (w * nx * c).sum((1, 2)), (w * ny * c).sum((1, 2))
    det = a11 * a22 - a12**2
    det = np.where(np.abs(det) > 1e-12, det, 1e-12)
    return (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det


def _box3(a: np.ndarray) -> np.ndarray:
    """3x3 mean over the last two axes (edges replicated) of a stack of images."""
    pad = np.pad(a, ((0, 0), (1, 1), (1, 1)), mode="edge")
    c = np.pad(pad.cumsum(1).cumsum(2), ((0, 0), (1, 0), (1, 0)))
    return (c[:, 3:, 3:] - c[:, :-3, 3:] - c[:, 3:, :-3] + c[:, :-3, :-3]) / 9.0


def _clear_clutter(dark: np.ndarray, dist: np.ndarray, r_disc: float, contrast: np.ndarray
                   ) -> np.ndarray:
    """Darkness patches ``dark`` (n, P, P) without what is not of the dot: the regions darker
    than a third of the dot's ``contrast`` (n,) that do not reach its core (``dist`` (n, P, P),
    each pixel's distance from the first centre, within 0.8 ``r_disc``), grown by 2 px (their
    blurred rims), outside the dot's own region, set to 0. The bench beyond a plate's edge in
    the window's rim, 11 to 12 px from a 14 px dot's centre, pulled it by 0.14 to 0.9 px
    (0.001 to 0.03 now). Every patch is labelled at once, stacked with a blank row between."""
    n, P, _ = dark.shape
    above = dark > (contrast / 3.0)[:, None, None].astype(np.float32)
    stack = np.zeros((n, P + 1, P), np.uint8)
    stack[:, :P] = above
    count, labels = cv2.connectedComponents(stack.reshape(n * (P + 1), P), connectivity=8)
    labels = labels.reshape(n, P + 1, P)[:, :P]
    keep = np.zeros(count, bool)
    keep[labels[above & (dist <= 0.8 * r_disc)]] = True
    other = above & ~keep[labels]
    if not other.any():
        return dark
    own = keep[labels] & (labels > 0)
    return np.where(_grown(_grown(other)) & ~own, np.float32(0), dark)


# A dot is round: darkness in its window that its mirror image through the centre lacks is
# not the dot's (a speck of dust beside it, the bench in the window's rim). Such pixels take
# their mirror's darkness and the centroid is taken again, this many times, each from the
# unrepaired darkness about the newer centre (a repair about a centre the speck pulled keeps
# part of that pull: 3-px specks of 60 % darkness 9.5 to 11.5 px from 14 px dots moved the
# centres by 0.30 px RMS; repaired once 0.09, 4 times 0.046, 6 times the same). Pixels count
# when darker than their mirror by this fraction of the dot's contrast (and 4 noise levels):
# 0.15 and 0.1 repaired more of the dot's own rim about a pulled centre and did worse.
MIRROR_REPAIRS = 4
MIRROR_FRACTION = 0.25


def _mirror(D: np.ndarray, cx: np.ndarray, cy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each patch of D (n, P, P) mirrored through its point (cx, cy) (n,) px from the patch
    centre (bilinear), and where the mirror falls inside the patch (n, P, P) bool.

    The mirror of index j about s / 2 is s - j: the patch flipped and shifted, so patches that
    share the integer part of their shifts are sliced together (a few groups; no gathers)."""
    n, P, _ = D.shape
    hw = (P - 1) / 2
    i = np.arange(P)
    sx, sy = 2.0 * (np.asarray(cx) + hw), 2.0 * (np.asarray(cy) + hw)
    bx, by = np.floor(sx).astype(int), np.floor(sy).astype(int)
    fx = (sx - bx).astype(np.float32)[:, None, None]
    fy = (sy - by).astype(np.float32)[:, None, None]
    # D[b - j] is the flipped patch F at j + P - 1 - b; F padded by m on every side
    b = np.concatenate([bx, by])
    m = int(max(1, (b - P + 2).max(), (P - 1 - b).max()))
    F = np.pad(D[:, ::-1, ::-1], ((0, 0), (m, m), (m, m)))
    ox, oy = P - 1 - bx + m, P - 1 - by + m
    mirror = np.empty_like(D)
    keys = oy * (P + 2 * m) + ox
    for key in np.unique(keys):
        g = np.flatnonzero(keys == key)
        y0, x0 = int(oy[g[0]]), int(ox[g[0]])
        t00 = F[g, y0:y0 + P, x0:x0 + P]  # taps (b - j, b - i)
        t01 = F[g, y0:y0 + P, x0 - 1:x0 - 1 + P]  # (b + 1 - j, b - i)
        t10 = F[g, y0 - 1:y0 - 1 + P, x0:x0 + P]
        t11 = F[g, y0 - 1:y0 - 1 + P, x0 - 1:x0 - 1 + P]
        gx, gy = fx[g], fy[g]
        mirror[g] = (1 - gy) * ((1 - gx) * t00 + gx * t01) + gy * ((1 - gx) * t10 + gx * t11)
    okx = (bx[:, None] - i[None, :] >= 0) & (bx[:, None] - i[None, :] + 1 <= P - 1)
    oky = (by[:, None] - i[None, :] >= 0) & (by[:, None] - i[None, :] + 1 <= P - 1)
    return mirror, oky[:, :, None] & okx[:, None, :]


def _mirror_repaired(D: np.ndarray, cx: np.ndarray, cy: np.ndarray, contrast: np.ndarray,
                     noise: np.ndarray) -> np.ndarray | None:
    """The darkness patches D (n, P, P) with each pixel darker than its mirror image through
    the centre (cx, cy) (n,) px from the patch centres, by over ``MIRROR_FRACTION`` of the
    dot's ``contrast`` (n,) and 4 ``noise`` levels, set to the mirror's darkness (bilinear);
    None when no pixel is."""
    mirror, inside = _mirror(D, cx, cy)
    thr = np.maximum(MIRROR_FRACTION * contrast, 4.0 * noise).astype(np.float32)
    fix = (D - mirror > thr[:, None, None]) & inside
    if not fix.any():
        return None
    return np.where(fix, mirror, D)


def refine_centres(image: np.ndarray, xy: np.ndarray, diameter_px: float, *,
                   method: str = "centroid", levels: tuple[float, float] | None = None
                   ) -> Centres:
    """Sub-pixel centres of dark dots near ``xy`` (n, 2) px in a grey or BGR uint8 image.

    Every dot is handled at once on patches of about 2.5 diameters. The background is a
    robust plane on each patch's border ring; the centre estimator is ``method`` ("centroid",
    "fit" or "radial", see the module docstring). Standard errors propagate the ring's
    measured noise through the estimator (for "radial" the centroid's error is reported).
    levels: (gain, offset) when ``image`` is a luma plane (``tracking.frames.Frame.levels``):
    the patches are mapped to grey levels as ``Frame.grey()`` maps the whole frame.
    """
    _check_method(method)
    with np.errstate(invalid="ignore", divide="ignore"):  # an empty window gives NaN, flagged
        return _refine(image if levels is not None else to_gray(image),
                       np.asarray(xy, dtype=float).reshape(-1, 2), float(diameter_px), method,
                       levels)


def _refine(image: np.ndarray, xy: np.ndarray, diameter_px: float, method: str,
            levels: tuple[float, float] | None = None) -> Centres:
    p = _Patches(image, xy, diameter_px, levels)
    fx, fy = xy[:, 0] - p.ix, xy[:, 1] - p.iy
    cx, cy, vx, vy, S, m = _centroid(p, fx, fy, 1)
    dist = np.sqrt((p.o32[None, :] - cy[:, None].astype(np.float32))[:, :, None] ** 2
                   + (p.o32[None, :] - cx[:, None].astype(np.float32))[:, None, :] ** 2)
    disc = np.subtract(np.float32(p.r_disc + 0.5), dist)
    np.maximum(disc, 0.0, out=disc)
    np.minimum(disc, 1.0, out=disc)
    area = np.einsum("nij->n", disc).astype(np.float64)
    contrast = np.einsum("nij,nij->n", disc, p.dark).astype(np.float64) / area
    # Darkness of a quarter of the dot's in the centroid's window but beyond 1.5 px outside
    # the dot's disc is not the dot's (its blurred rim falls below that there for blur up to
    # 2.5 px): only such patches are searched for clutter and repaired (the ring beyond the
    # window is the background plane's, which leaves clutter there out on its own).
    quarter = (0.25 * contrast).astype(np.float32)[:, None, None]
    odd = np.flatnonzero(((p.dark > quarter) & (dist > p.r_disc + 1.5)
                          & (dist < p.r_in + 0.5)).any((1, 2)))
    if odd.size:
        p.dark[odd] = _clear_clutter(p.dark[odd], dist[odd], p.r_disc, contrast[odd])
    cx, cy, vx, vy, _, _ = _centroid(p, cx, cy, 2, level=CENTROID_LEVEL * contrast)
    asymmetry = _asymmetry(p, cx, cy)
    if odd.size:
        dark = p.dark[odd]
        for _ in range(MIRROR_REPAIRS):
            repaired = _mirror_repaired(dark, cx[odd], cy[odd], contrast[odd], p.noise[odd])
            if repaired is None:
                break
            p.dark[odd] = repaired
            cx, cy, vx, vy, _, _ = _centroid(p, cx, cy, 2, level=CENTROID_LEVEL * contrast)
    if method == "fit":
        cx, cy, vx, vy = _disc_fit(p, cx, cy, contrast)
    elif method == "radial":
        # No closed-form error propagation through the smoothed gradients: left unknown.
        cx, cy = _radial(p, cx, cy)
        vx = vy = np.full(cx.size, np.nan)
    wx, wy = _margins(m * p.dark)
    r2 = (((wx * (p.o - cx[:, None]) ** 2).sum(1) + (wy * (p.o - cy[:, None]) ** 2).sum(1))
          / np.where(S > 1e-9, S, np.nan))
    bad = ~p.inside | ~np.isfinite(cx) | ~np.isfinite(cy)
    nan = np.where(bad, np.nan, 1.0)
    return Centres(
        x=(p.ix + cx) * nan, y=(p.iy + cy) * nan,
        x_err=np.sqrt(np.maximum(vx, 0)) * nan, y_err=np.sqrt(np.maximum(vy, 0)) * nan,
        mass=S, contrast=contrast / np.maximum(p.coef[:, 0], 1.0),
        radius=np.sqrt(2 * np.maximum(r2, 0)), noise=p.noise, offset=np.hypot(cx, cy),
        asymmetry=asymmetry * nan,
    )


def _asymmetry(p: _Patches, cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    """Point asymmetry (n,) of each patch's darkness about the centre (cx, cy) (n,) px from
    the patch centre: the darkness minus its mirror image through the centre, summed over
    ``ASYMMETRY_SECTORS`` sectors of the disc and of the window's rim around it, each sum in
    units of its standard deviation from the patch's noise alone, squared and averaged (1
    for a symmetric dot in white noise). Sums, not single pixels: what covers part of a dot
    is dark or bright together over many pixels, noise is not (a codec's blocks partly are:
    see _SelfLikeness)."""
    e = max(0, p.hw - int(math.ceil(p.r_in + 1.5)))  # the ring beyond the window: unused
    dark = p.dark[:, e:p.dark.shape[1] - e, e:p.dark.shape[2] - e]
    mirror, inside = _mirror(dark, cx, cy)
    n, P, _ = dark.shape
    o = p.o32[e:len(p.o32) - e]
    dy = o[None, :] - cy[:, None].astype(np.float32)
    dx = o[None, :] - cx[:, None].astype(np.float32)
    dist = np.sqrt(dy[:, :, None] ** 2 + dx[:, None, :] ** 2)
    k = ASYMMETRY_SECTORS
    angle = np.arctan2(dy[:, :, None], dx[:, None, :])
    sector = np.minimum(((angle + np.pi) * (k / (2 * np.pi))).astype(np.intp), k - 1)
    sector += k * (dist >= np.float32(p.r_disc))
    use = inside & (dist <= np.float32(p.r_in + 0.5))
    label = (np.arange(n)[:, None, None] * 2 * k + sector)[use]
    sums = np.bincount(label, (dark - mirror)[use], minlength=2 * k * n).reshape(n, 2 * k)
    count = np.bincount(label, minlength=2 * k * n).reshape(n, 2 * k)
    # the sum of a region's bilinear mirror carries about the region's own pixel noise: the
    # difference's sum has twice the variance of the pixels' sum
    var = 2.0 * count * (p.noise**2)[:, None]
    z2 = np.where(count > 0, sums**2 / np.where(var > 0, var, 1.0), 0.0)
    return z2.sum(1) / np.maximum((count > 0).sum(1), 1)


# ----------------------------------------------------------------------------------------------
# the strip tracker


def _take(c: Centres, keep: np.ndarray, other: Centres, idx: np.ndarray) -> None:
    """c[idx[keep]] = other[keep] for every field (in place)."""
    for f in fields(Centres):
        getattr(c, f.name)[idx[keep]] = getattr(other, f.name)[keep]


def _nan_centres(n: int) -> Centres:
    return Centres(*(np.full(n, np.nan) for _ in fields(Centres)))


def track_strip(frames, *, n_cells: int, reference_frame: int = 0,
                diameter_px: float | None = None, progress: bool = False,
                method: str = "centroid", window_search: bool = True, downscale: float = 1.0,
                memory: int = 5, min_relative_contrast: float = 0.6,
                fps: float | None = None) -> pd.DataFrame:
    """Lateral strain per cell and frame from the strip's dark dots (DESIGN section 4).

    frames: a FrameSource, an iterable of Frame, or anything tracking.frames.open_frames takes
    (video path, image folder, array (n, h, w[, 3])). n_cells: cells on the strip, two dots
    each. reference_frame: frame whose distances are d_ref. diameter_px: optional hint of the
    dots' diameter (estimated from the first frame otherwise). method: centre estimator
    ("centroid", "fit", "radial"). window_search: search small windows around the predicted
    positions (a full-frame search only for lost dots); off, every frame is searched whole.
    downscale: shrink frames by this factor first (speed against accuracy). memory: frames a
    lost dot is extrapolated. min_relative_contrast: a dot whose darkness falls below this
    fraction of its first-frame darkness counts as lost (hidden or partly covered); so does a
    dot whose point asymmetry leaves its own history (``_SelfLikeness``: part of it covered).

    Returns one row per frame and cell: frame, t_s, cell (1-based), strain, strain_stderr,
    strain_ref_stderr (the part of strain_stderr from the reference frame's distance: common
    to all frames of a cell, so an offset of the whole series, not frame-to-frame noise),
    strain_gain_stderr (the relative standard error of every cell's strain scale, the same
    for the clip's cells: ``tracking.link.gain_error``; a strain s is off by about this times
    |s| for the whole clip, so a snap at the threshold thr by this times thr; NaN where the
    clip cannot show it, fewer than three cells), d_px (image px),
    found (both dots located), full_search (a full-frame search was needed),
    contrast (the fainter dot's darkness relative to the first frame), noise (grey levels),
    xa, ya, xb, yb (px), decoded (False for a frame of the source that failed to decode: its
    rows are there, every measurement empty). Where a dot is lost, strain, strain_stderr,
    strain_ref_stderr and d_px are NaN.
    Raises DotError when the first frame does not show 2 n_cells dots in pairs, or a dot is
    missing in the reference frame.
    """
    from tracking.frames import Frame, FrameSource, open_frames
    from tracking.link import (
        DotLinker,
        PairingError,
        assign_cells,
        cell_strain,
        gain_error,
        readout_ref_error,
        rolling_corrected,
        rolling_readout,
    )

    _check_method(method)
    if isinstance(frames, FrameSource) or not (
            isinstance(frames, np.ndarray | str) or hasattr(frames, "__fspath__")):
        src = frames
    else:
        src = open_frames(frames, fps=fps, progress=progress)
    n_dots = 2 * n_cells
    k = float(downscale)
    rows_xy, rows_err, rows_c, rows_noise, rows_full, idx_f, t_f = [], [], [], [], [], [], []
    linker = None
    # Grey frames from the source: a video then decodes its luma plane alone (at 1080p the
    # colour conversion costs as much as the tracker's windows) and hands it out unmapped:
    # the windows map their own pixels to grey levels, a full search the whole frame.
    frames_in = src.iter_range(grey=True, luma=True) if isinstance(src, FrameSource) else src
    for fr in frames_in:
        levels = getattr(fr, "levels", None)
        g = fr.image if levels is not None else to_gray(fr.image)
        if k != 1.0:
            g = cv2.resize(g, None, fx=1 / k, fy=1 / k, interpolation=cv2.INTER_AREA)
        if linker is None:
            g_luma, g = g, Frame(fr.index, fr.t_s, g, levels).grey()
            det = locate_dots(g, diameter_px=None if diameter_px is None else diameter_px / k,
                              method=method, n_expected=n_dots)
            if len(det) != n_dots:
                raise DotError(f"frame {fr.index}: found {len(det)} dots, expected {n_dots} "
                               f"({n_cells} cells x 2)")
            xy0 = det[["x", "y"]].to_numpy()
            try:
                pairs = assign_cells(xy0, n_cells)
            except PairingError as exc:
                # the expected count picked n_dots of more dots: say how many there are
                # (a scene with the wrong cell count) rather than how they fail to pair
                alike = len(locate_dots(g, diameter_px=float(det.attrs["diameter_px"]),
                                        method=method))
                if alike != n_dots:
                    raise DotError(f"frame {fr.index}: found {alike} dots, expected {n_dots} "
                                   f"({n_cells} cells x 2); {exc}") from None
                raise DotError(f"frame {fr.index}: {exc}") from None
            d = float(det.attrs["diameter_px"])
            height = g.shape[0] * k  # the positions' rows are the full frame's
            ref_peak = float(det["contrast"].median())
            rel = det["size"].to_numpy() / d
            sizes = (min(_SIZE_RANGE[0], 0.9 * rel.min()), max(_SIZE_RANGE[1], 1.1 * rel.max()))
            cen = refine_centres(g_luma, xy0[pairs.ravel()], d, method=method, levels=levels)
            ref_c, ref_r = cen.contrast.copy(), cen.radius.copy()
            linker = DotLinker(np.column_stack([cen.x, cen.y]), fr.index, memory=memory)
            follow = _Follower(d, method, ref_c, ref_r, ref_peak, min_relative_contrast,
                               linker.gate, window_search, _SelfLikeness(cen.asymmetry), sizes,
                               float(det["axis_ratio"].median()))
            full = True
        else:
            pred = linker.predict(fr.index)
            cen, found, moved, full = follow.frame(g, levels, pred)
            linker.update(fr.index, np.column_stack([cen.x, cen.y]), found, carried=moved)
        rows_xy.append(np.column_stack([cen.x, cen.y]) * k)
        rows_err.append(np.column_stack([cen.x_err, cen.y_err]) * k)
        rows_c.append(cen.contrast / ref_c)
        rows_noise.append(cen.noise)
        rows_full.append(full)
        idx_f.append(fr.index)
        t_f.append(fr.t_s)
    if linker is None:
        raise DotError("no frame to track: the source is empty")
    # Frames that failed to decode get rows too, with every measurement empty.
    skipped = sorted(set(getattr(src, "skipped", ())) - set(idx_f))
    times = getattr(src, "times_s", None)
    nan2 = np.full((n_dots, 2), np.nan)
    for j in skipped:
        rows_xy.append(nan2)
        rows_err.append(nan2)
        rows_c.append(nan2[:, 0])
        rows_noise.append(nan2[:, 0])
        rows_full.append(False)
        idx_f.append(j)
        t_f.append(float(times[j]) if times is not None and j < len(times) else np.nan)
    order = np.argsort(idx_f, kind="stable")
    rows_xy, rows_err, rows_c, rows_noise, rows_full, t_f = (
        [rows[i] for i in order] for rows in (rows_xy, rows_err, rows_c, rows_noise, rows_full,
                                              t_f))
    idx_f = np.asarray(idx_f)[order]
    decoded = ~np.isin(idx_f, skipped)
    if reference_frame in skipped:
        raise DotError(f"frame {reference_frame}: the reference frame failed to decode")
    where = np.flatnonzero(idx_f == reference_frame)
    if where.size == 0:
        raise DotError(f"frame {reference_frame}: the reference frame is not in the clip "
                       f"(frames {idx_f[0]}..{idx_f[-1]} decoded)")
    ref = int(where[0])
    xy, err = np.stack(rows_xy), np.stack(rows_err)
    if not np.isfinite(xy[ref]).all():
        raise DotError(f"frame {reference_frame}: a dot is missing in the reference frame")
    # A video's keyframes are coded better than the frames between them: their errors are
    # sized on their own (tracking.link.midline_scale).
    keyframe = getattr(src, "keyframes", None)
    if keyframe is not None:
        keyframe = np.asarray(keyframe, bool)
        keyframe = (idx_f < len(keyframe)) & keyframe[np.minimum(idx_f, len(keyframe) - 1)]
    dots = np.arange(n_dots).reshape(n_cells, 2)  # the rows of xy are in cell order
    # A rolling shutter sees each row later than the one above: moving dots (a vibrating
    # camera) at different rows are seen at different times, and a cell's distance is off by
    # the same in every cell of a frame. Fitted to the clip, and applied where it shows.
    readout = rolling_readout(xy, dots, idx_f, height)
    ref_fix = readout_ref_error(xy, dots, idx_f, height, readout.frames, ref)
    xy = rolling_corrected(xy, dots, idx_f, height, readout.frames)
    t_arr = np.asarray(t_f, float)
    steps = np.diff(t_arr) / np.diff(idx_f) if n_dots and len(idx_f) > 1 else np.zeros(0)
    interval = float(np.nanmedian(steps)) if np.isfinite(steps).any() else np.nan
    d_px, strain, stderr, scale, ref_err = cell_strain(xy, err, dots, ref,
                                                       reference_part=True, keyframe=keyframe)
    if ref_fix.any():  # the reference frame's correction: one more offset of every frame
        fix = (d_px / d_px[ref]) * (ref_fix / d_px[ref])
        ref_err = np.hypot(ref_err, fix)
        fix[ref] = 0.0  # the reference frame's strain is 0 by definition
        stderr = np.hypot(stderr, fix)
    gain = gain_error(xy, err, dots, d_px, ref)
    n_t = len(idx_f)
    con = np.stack(rows_c).reshape(n_t, n_cells, 2)
    a, b = xy[:, 0::2], xy[:, 1::2]
    out = pd.DataFrame({
        "frame": np.repeat(idx_f, n_cells),
        "t_s": np.repeat(np.asarray(t_f, float), n_cells),
        "cell": np.tile(np.arange(1, n_cells + 1), n_t),
        "strain": strain.ravel(), "strain_stderr": stderr.ravel(),
        "strain_ref_stderr": ref_err.ravel(), "strain_gain_stderr": gain,
        "readout_s": readout.frames * interval if readout.frames else 0.0,
        "readout_fit_s": readout.estimate * interval,
        "readout_stderr_s": readout.stderr * interval,
        "d_px": d_px.ravel(),
        "found": np.isfinite(d_px).ravel(),
        "full_search": np.repeat(np.asarray(rows_full), n_cells),
        "decoded": np.repeat(decoded, n_cells),
        "contrast": np.fmin(con[..., 0], con[..., 1]).ravel(),
        "noise": np.repeat(_row_median(np.stack(rows_noise)), n_cells),
        "xa": a[..., 0].ravel(), "ya": a[..., 1].ravel(),
        "xb": b[..., 0].ravel(), "yb": b[..., 1].ravel(),
    })
    out.attrs.update(diameter_px=d * k, stderr_scale=scale, gain_stderr=gain, method=method,
                     readout_frames=readout.frames, readout_z=readout.z)
    return out


@dataclass
class _Follower:
    """How the strip tracker finds its dots in a frame after the first: the dots' size (d,
    px), estimator, first-frame darkness and radius per dot (ref_c, ref_r), the darkness of
    the dot population (ref_peak), the least relative darkness of a dot that counts as found,
    the linker's gate (px), whether windows are searched, each dot's history of its own look
    (``_SelfLikeness``: a dot unlike itself is lost in that frame), and the sizes a full-frame
    search takes (relative to d: the strip's own dots') and the dots' axis ratio."""

    d: float
    method: str
    ref_c: np.ndarray
    ref_r: np.ndarray
    ref_peak: float
    min_relative_contrast: float
    gate: float
    window_search: bool
    likeness: _SelfLikeness
    size_range: tuple[float, float]
    axis_ratio: float

    def _ok(self, cen: Centres, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        return _plausible(cen, self.ref_c[idx], self.ref_r[idx], self.d,
                          self.min_relative_contrast) & self.likeness.alike(cen.asymmetry, idx)

    def _locate(self, g: np.ndarray, levels, at: np.ndarray, cen: Centres | None = None,
                found: np.ndarray | None = None
                ) -> tuple[Centres, np.ndarray, np.ndarray | None]:
        """Windows at ``at`` (n, 2) px for every dot, or (given ``cen``, ``found``) for the
        dots not found yet; the centres, which of them are the tracked dots, and the strip's
        common motion (``_carried``, from the predictions ``at``)."""
        todo = np.arange(len(at)) if cen is None else np.flatnonzero(~found)
        c2 = _window_pass(g, at[todo], self.d, self.method, levels)
        if cen is None:
            cen = c2
        else:
            _take(cen, np.ones(todo.size, bool), c2, todo)
        moved, ok = _carried(at, np.column_stack([cen.x, cen.y]), self._ok(cen), self.d,
                             self.gate)
        return cen, ok, moved

    def frame(self, g: np.ndarray, levels, pred: np.ndarray
              ) -> tuple[Centres, np.ndarray, np.ndarray | None, bool]:
        """Centres (lost dots NaN), found (n,), the common motion's positions (n, 2) or None,
        and whether the frame needed a full search, for a frame ``g`` (grey, or the luma
        plane with its ``levels``) and the linker's predictions ``pred`` (n, 2) px."""
        from tracking.frames import Frame
        from tracking.link import match_nearest

        n = len(pred)
        cen, found, moved = _nan_centres(n), np.zeros(n, bool), None
        if self.window_search:
            cen, found, moved = self._locate(g, levels, pred)
            # A dot missed by its window has usually moved with the others (a camera that
            # shakes, a bench that vibrates): look where the dots found say it went.
            if moved is not None and not found.all():
                cen, found, moved = self._locate(g, levels, moved, cen, found)
        # Dots found where the strip's motion puts them but unlike themselves are covered
        # (a finger, a probe), not lost: a full-frame search could not find them either.
        covered = np.zeros(n, bool)
        if self.window_search and moved is not None:
            covered = ~found & _plausible(cen, self.ref_c, self.ref_r, self.d,
                                          self.min_relative_contrast)
            covered &= ~self.likeness.alike(cen.asymmetry)
        if (found | covered).all():
            self.likeness.record(cen.asymmetry, found)
            for f in fields(Centres):
                getattr(cen, f.name)[~found] = np.nan
            return cen, found, moved, False
        cand, sel, _ = _detect(Frame(0, 0.0, g, levels).grey(), self.d, min_contrast=0.04,
                               max_axis_ratio=2.2, min_fill=0.8, darkness=self.ref_peak,
                               axis_ratio=self.axis_ratio, size_range=self.size_range)
        cxy = np.column_stack([cand.x[sel], cand.y[sel]])
        # The whole pattern says where the strip is: windows that each caught the next dot
        # over (after a jump of about a pair's spacing) agree with one another, but lay only
        # part of the pattern onto the dots in the frame.
        expect = pred if moved is None else moved
        relaid = _consensus_motion([pred] if moved is None else [pred, moved], cxy,
                                   0.5 * self.gate)
        # Only a pattern that lays more dots onto candidates than the expected one: with
        # dots hidden (a hand over part of the strip) the pattern shifted by one cell's pitch
        # often matches as many (a clamp's screw sockets beyond the strip's end).
        tol = 0.5 * self.gate
        if (np.median(np.linalg.norm(relaid - expect, axis=1)) > 0.3 * self.d
                and _n_matched(relaid, cxy, tol) > _n_matched(expect, cxy, tol)):
            expect = relaid
            if self.window_search:
                cen, found, moved = self._locate(g, levels, expect)
        lost = np.flatnonzero(~found)
        if found.any() and len(cxy):
            near = np.linalg.norm(cxy[:, None] - np.column_stack(
                [cen.x[found], cen.y[found]])[None], axis=2).min(1)
            cxy = cxy[near > self.gate]
        j = match_nearest((expect if moved is None else moved)[lost], cxy, self.gate)
        hit = j >= 0
        if hit.any():
            c2 = refine_centres(g, cxy[j[hit]], self.d, method=self.method, levels=levels)
            _take(cen, self._ok(c2, lost[hit]), c2, lost[hit])
        moved, found = _carried(expect, np.column_stack([cen.x, cen.y]), self._ok(cen),
                                self.d, self.gate)
        for f in fields(Centres):
            getattr(cen, f.name)[~found] = np.nan
        self.likeness.record(cen.asymmetry, found)
        return cen, found, moved, True


class _SelfLikeness:
    """Whether each tracked dot's picture in a frame is still the dot's own, judged by the
    dot's history in the clip.

    The measure is the dot's point asymmetry (``Centres.asymmetry``: its darkness, after the
    clutter clearing and before the mirror repair, unlike its mirror image through the
    centre, summed over sectors, in units of the noise). A dot stays point-symmetric whatever
    happens to it in a clip: a shadow or a flicker darkens it all round, a panel that turns
    or a tilted plane makes it an ellipse, blur and motion blur along a line spread it
    symmetrically, and the strain moves it whole. What covers part of its disc, its edge or
    its ring (a finger, a probe's tip, a hand) does not, and pulls its centre towards or away
    from the covered side by far more than the centre's stated error (on the lab look, a
    probe's tip at a 14 px dot's edge 3 px, a fingertip over its edge 0.1 to 0.25 px, against
    0.02 to 0.05): their asymmetry is 7 to 150 times the dot's usual. What an intact dot's
    asymmetry is depends on the dot (a clamp, a slit or texture in its window, its pixel
    phase, the codec), so each dot is compared with itself: a frame is unlike the dot when its
    asymmetry exceeds the median of the dot's last ``SELF_HISTORY`` accepted frames both by
    ``SELF_SPREADS`` times their robust spread (at least what the image noise alone gives a
    dot of that median: the history's own spread is unknown at first and noisy while short)
    and ``SELF_RATIO`` times (H.264's blocks, which the noise measured on the ring does not
    show, raise a few frames of intact dots to 6 to 14 times their median: on the team's
    sample clip 11 of its 3600 cell-frames are lost so, with centres that were right).
    Until a dot has ``SELF_WARMUP`` frames its median is at least that of all the dots'
    frames so far, so that a dot whose first frame happens to be unusually symmetric is not
    locked out. Rejected frames stay out of the history, so a long occlusion cannot teach
    the dot its occluded look.
    """

    def __init__(self, first: np.ndarray):
        self.hist = np.full((SELF_HISTORY, len(first)), np.nan)
        self.hist[0] = first
        self.count = np.ones(len(first), int)
        self._refresh()

    def _refresh(self) -> None:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = _row_median(self.hist.T)
            sd = 1.4826 * _row_median(np.abs(self.hist - med).T)
            # a short history is no baseline yet: the clip's dots together are, at least
            young = self.count < SELF_WARMUP
            if young.any():
                med = np.where(young, np.fmax(med, np.nanmedian(self.hist)), med)
                sd = np.where(young, 0.0, sd)
        # What the noise alone makes the measure scatter by about a dot of this median: the
        # mean of k squared standard normals shifted by the dot's own static asymmetry (k
        # independent sums: half of the sectors mirror the other half) has the variance
        # (4 (median - 1) + 2) / k.
        k = ASYMMETRY_SECTORS
        noise_sd = np.sqrt((4.0 * np.fmax(med - 1.0, 0.0) + 2.0) / k)
        self.limit = np.fmax(med + SELF_SPREADS * np.fmax(sd, noise_sd), SELF_RATIO * med)

    def alike(self, asymmetry: np.ndarray, idx: np.ndarray | slice = slice(None)
              ) -> np.ndarray:
        """(k,) bool: the dots ``idx`` with this asymmetry (k,) look like themselves."""
        with np.errstate(invalid="ignore"):
            return ~(asymmetry > self.limit[idx])

    def record(self, asymmetry: np.ndarray, found: np.ndarray) -> None:
        """Add the frame's asymmetry (n,) of the dots ``found`` (n,) bool to their history."""
        j = np.flatnonzero(found & np.isfinite(asymmetry))
        if j.size == 0:
            return
        self.hist[self.count[j] % SELF_HISTORY, j] = asymmetry[j]
        self.count[j] += 1
        self._refresh()


def _row_median(a: np.ndarray) -> np.ndarray:
    """Median of the finite values of each row of ``a`` (m, k) (NaN for a row without any):
    by one sort, NaN last (np.nanmedian's masked path cost the tracker 14 % of a 1080p clip,
    called twice a frame on the dots' histories)."""
    finite = np.isfinite(a)
    s = np.sort(np.where(finite, a, np.nan), axis=1)
    c = np.count_nonzero(finite, axis=1)
    rows = np.arange(a.shape[0])
    lo = s[rows, np.maximum(c - 1, 0) // 2]
    hi = s[rows, np.minimum(c // 2, a.shape[1] - 1)]
    return np.where(c > 0, 0.5 * (lo + hi), np.nan)


def _plausible(c: Centres, ref_contrast: np.ndarray, ref_radius: np.ndarray, d: float,
               min_relative_contrast: float) -> np.ndarray:
    """A located dot is the tracked dot: dark enough, of its size, on its window's centre."""
    with np.errstate(invalid="ignore"):
        return (np.isfinite(c.x) & np.isfinite(c.y)
                & (c.contrast >= min_relative_contrast * ref_contrast)
                & (c.radius > 0.7 * ref_radius) & (c.radius < 1.4 * ref_radius)
                & (c.offset <= 0.3 * d))


def _window_pass(g: np.ndarray, xy: np.ndarray, d: float, method: str,
                 levels: tuple[float, float] | None) -> Centres:
    """Centres from windows at ``xy`` (n, 2) px; a dot found off its window's centre is
    measured again from a window centred on it."""
    cen = refine_centres(g, xy, d, method=method, levels=levels)
    redo = np.flatnonzero(np.isfinite(cen.x) & (cen.offset > 0.15 * d))
    if redo.size:
        c2 = refine_centres(g, np.column_stack([cen.x[redo], cen.y[redo]]), d,
                            method=method, levels=levels)
        _take(cen, np.ones(redo.size, bool), c2, redo)
    return cen


def _carried(pred: np.ndarray, xy: np.ndarray, found: np.ndarray, d: float, gate: float
             ) -> tuple[np.ndarray | None, np.ndarray]:
    """The strip's common motion in this frame, and the dots that follow it.

    pred, xy: (n, 2) px, each dot's prediction and where it was found (``found`` (n,) bool).
    Returns every dot's prediction moved by the rotation, scale and shift that take the found
    dots' predictions onto where they were found (where the lost dots are when they moved with
    the strip; None with fewer than three dots found or no such motion, or one that turns the
    strip by over 10 degrees or scales it by over 10 %), and ``found`` without
    the dots found over ``gate`` px from where that motion puts them (the linker's gate, 0.4
    of the closest dots' distance: a window that caught a neighbour), or on another found dot.
    The motion is a least-median fit, so a minority caught on the wrong dot cannot drag it;
    the gate, not a fraction of a diameter, leaves room for each dot's own prediction error.
    """
    shift = np.median(xy - pred, axis=0)
    if found.all() and np.abs(xy - pred - shift).max() <= 0.15 * d:
        return pred + shift, found  # every dot where one shift puts it: nothing to check
    found = found.copy()
    both = np.linalg.norm(xy[:, None] - xy[None], axis=2) < 0.5 * d
    both[np.diag_indices_from(both)] = False
    found &= ~(both & found[None, :]).any(1)
    if np.count_nonzero(found) < 3:
        return None, found
    m, _ = cv2.estimateAffinePartial2D(
        pred[found].astype(np.float32), xy[found].astype(np.float32), method=cv2.LMEDS)
    # from one frame's prediction to the next frame the strip turns and zooms by little: a
    # fit that turns it by more was laid onto the wrong dots (a few found, none of them right)
    if m is None or abs(math.hypot(m[0, 0], m[1, 0]) - 1) > 0.1 or abs(
            math.atan2(m[1, 0], m[0, 0])) > math.radians(10):
        return None, found
    moved = pred @ m[:, :2].T + m[:, 2]
    with np.errstate(invalid="ignore"):
        found &= np.linalg.norm(moved - xy, axis=1) <= gate
    if np.count_nonzero(found) < 3:
        return None, found
    return moved, found


def _n_matched(points: np.ndarray, cand: np.ndarray, tol: float) -> int:
    """How many of ``points`` (n, 2) have a candidate of ``cand`` (m, 2) within ``tol`` px."""
    if len(cand) == 0:
        return 0
    dist, _ = cKDTree(cand).query(points, distance_upper_bound=tol)
    return int(np.count_nonzero(np.isfinite(dist)))


def _similarity(src: np.ndarray, dst: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (k, 2) moved by the least-squares rotation, scale and shift taking ``src``
    onto ``dst`` (n, 2), n >= 2 (Umeyama's closed form in complex numbers)."""
    a, b = src[:, 0] + 1j * src[:, 1], dst[:, 0] + 1j * dst[:, 1]
    a0, b0 = a - a.mean(), b - b.mean()
    z = np.vdot(a0, b0) / max(np.vdot(a0, a0).real, 1e-12)
    out = z * (points[:, 0] + 1j * points[:, 1] - a.mean()) + b.mean()
    return np.column_stack([out.real, out.imag])


def _consensus_motion(starts: Sequence[np.ndarray], cand: np.ndarray, tol: float
                      ) -> np.ndarray:
    """The dots' pattern laid onto candidate dots ``cand`` (m, 2) px: of the predictions
    ``starts`` (each (n, 2) px, the same dots), the one moved by the rotation, scale and shift
    that lay the most dots onto candidates within ``tol`` px (ties: the closer fit, then the
    smaller shift); the first start itself without candidates.

    Every prediction-to-candidate difference is a shift hypothesis, so a pattern that jumped
    further than its windows (a knocked camera) is found again as a whole; the common ones
    are refined by a similarity fit to the dots they match and scored by the dots then
    matched, so that a rotation across a long strip does not leave its far end unmatched and
    hand the vote to a shift by one cell's pitch (which matches two dots fewer). Several
    starts: the linker's prediction and the frame's own fit, which a frame whose windows
    caught the wrong dots can skew.
    """
    if len(cand) == 0 or len(starts[0]) == 0:
        return starts[0]
    tree = cKDTree(cand)
    best, best_key = starts[0], None
    for pred in starts:
        # The shifts that lay many predictions onto candidates pile up: bin every difference
        # (bins of tol) and try the fullest bins' mean shifts (O(n m), not a vote per shift).
        diffs = (cand[None, :, :] - pred[:, None, :]).reshape(-1, 2)
        _, inverse, counts = np.unique(np.floor(diffs / tol).astype(np.int64), axis=0,
                                       return_inverse=True, return_counts=True)
        # A strip is a lattice: shifts by whole pitches pile up nearly as high as the true
        # one (a turn smears it over several bins): every well-filled bin is tried, and none.
        tried: list[np.ndarray] = [np.zeros(2)]
        inverse = inverse.ravel()
        for b in np.argsort(-counts, kind="stable")[:64]:
            if counts[b] < max(3, 0.3 * counts.max()):
                break
            shift = diffs[inverse == b].mean(0)
            if all(np.hypot(*(shift - t)) > tol for t in tried):
                tried.append(shift)
        for shift in tried:
            moved = pred + shift
            for _ in range(3):
                dist, j = tree.query(moved, distance_upper_bound=tol)
                hit = np.isfinite(dist)
                if np.count_nonzero(hit) < 3:
                    break
                moved = _similarity(pred[hit], cand[j[hit]], pred)
            dist, _ = tree.query(moved, distance_upper_bound=tol)
            hit = np.isfinite(dist)
            key = (np.count_nonzero(hit), -float(np.mean(dist[hit])) if hit.any() else 0.0,
                   -float(np.linalg.norm(np.mean(moved - starts[0], axis=0))))
            if best_key is None or key > best_key:
                best, best_key = moved, key
    return best
