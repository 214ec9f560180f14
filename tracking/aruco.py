"""ArUco tiles: marker poses per frame and the fold psi of each hinged pair (DESIGN section 4).

Pipeline per frame: follow the markers seen in the previous frame by refining their predicted
corners (their cells are read every few frames to confirm their ids), else detect them in a
predicted region around their last positions, else in the full frame; refine the corners,
remove lens distortion, and solve both IPPE_SQUARE poses of every marker; with edge refinement
each pose is then fitted to every black/white edge of the marker's face (its outer sides and
the boundaries between its cells, known from the decoded id), which gives the pose several
times the evidence of the four corners. After the last frame the planar ambiguity is resolved
over the whole series at once (a Viterbi path over the candidate solutions), from

- the reprojection errors of the candidates, as a likelihood under the corner noise (measured
  from the edge fits, or estimated from the pose residuals of the whole clip);
- temporal continuity: the normals change little from one frame to the next;
- for a pair, the rigid geometry of two hinged tiles: the height of b's centre above a's plane
  and of a's above b's keep the fixed ratio of their distances to the hinge (at any fold), so a
  combination with one flipped solution is inconsistent.

Then each pair's combinations are chosen again for the whole clip at once
(tracking.pose.trend_path): where both tiles face a long lens, one frame cannot pin psi down
(even the right IPPE solution is degrees off, and a wrong combination is often the likelier),
but psi and the pair's mean normal move smoothly along the clip, so a path that reflects psi
at the snap pays for bending its trend, and a path that flips one tile alone pays for the jump
of the mean normal. psi is then smoothed on that path (a locally quadratic trend whose
stiffness the data choose, tracking.pose.smooth_series, restarted at each fast change, a snap,
that tracking.pose.trend_breaks finds); the per-frame values stay in the table as
``psi_frame_deg``.

Corner refinement ``"edges"`` (the default, chosen by measurement: benchmarks/RESULTS.md) fits
straight lines to sub-pixel edge points along the four sides of each marker's black square
(found from the area under intensity profiles across the edge, so symmetric blur does not move
them) and intersects them; OpenCV's corner refinements are also offered.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields

import cv2
import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from tracking.frames import open_frames
from tracking.pose import (
    line_pose_candidates,
    persistent_variance,
    pose_candidates,
    psi_deg,
    psi_gradient,
    smooth_series,
    trend_breaks,
    trend_path,
    viterbi,
)

__all__ = ["MarkerError", "REFINEMENTS", "Detection", "Found", "FaceEdges", "MarkerDetector",
           "edge_corners", "marker_bits", "get_dictionary", "track_markers",
           "poses_from_corners", "pair_psi", "LensBow", "lens_bow", "lens_warning",
           "LENS_K1_MIN", "LENS_Z", "SHAPE_SD_PX", "BOW_FLOOR_PX", "LENS_EDGE_RATIO"]

REFINEMENTS = ("edges", "subpix", "contour", "apriltag", "none")
_OPENCV_REFINE = {"edges": cv2.aruco.CORNER_REFINE_NONE, "none": cv2.aruco.CORNER_REFINE_NONE,
                  "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                  "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
                  "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG}
_CHI2_2_MEDIAN = 2.0 * math.log(2.0)  # median of a chi-square with 2 degrees of freedom
# a marker whose pose misses its own corners by this chi-square (at the clip's noise) under
# both solutions is not measured in that frame: a finger over a corner passes the edge checks
# with a corner moved by 6 to 7 px (chi2 2e4 to 5e4, psi 20 deg off) where clean and glared
# markers through H.264 reach 30 to 90 (p of 1000 with 2 degrees of freedom: e^-500)
_GROSS_CHI2 = 1000.0
_Q_STEP_OCTAVES = 2.0  # the finest step of the trend search's grid of process noises
# nats: a trend charges a frame at most about 50 (three channels, each sample capped at 5 sd,
# and the variance factor of the loosest process noise of the grid), so a combination that
# leads the others by this much in every frame settles the path frame by frame
_CLEAR_NATS = 300.0
# how far the frames' stated psi variance may overstate independent errors: their scatter
# about the trend below (1 - this) of it is taken as errors that persist along the clip
_STATED_SLACK = 0.2
# clear samples a stretch between restarts needs for its own scatter to scale its variance
_STRETCH_SAMPLES = 8
# nats a jump of psi's level costs in the trend search that looks for snaps the first path
# has smoothed over (through a long lens face-on a symmetric snap is nearly the mirrored
# path's continuation; the true branch after a 1-frame snap at crf 23 is some 48 nats
# likelier from the frames' own costs, and below about 40 a 6-frame snap's ramp takes a
# jump to the mirrored ramp instead: benchmarks/tracking_cell.py cell_snaps)
_JUMP_NATS = 45.0


class MarkerError(ValueError):
    """None of the requested marker ids was seen in any frame."""


def get_dictionary(dictionary: str | int | cv2.aruco.Dictionary) -> cv2.aruco.Dictionary:
    """An OpenCV predefined ArUco dictionary from its name ("DICT_4X4_50") or id."""
    if isinstance(dictionary, cv2.aruco.Dictionary):
        return dictionary
    if isinstance(dictionary, str):
        if not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
            raise ValueError(f"unknown ArUco dictionary {dictionary!r} (e.g. 'DICT_4X4_50')")
        dictionary = getattr(cv2.aruco, dictionary)
    return cv2.aruco.getPredefinedDictionary(int(dictionary))


def _grey(image: NDArray) -> NDArray[np.uint8]:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


# ----------------------------------------------------------------------------------------------
# corners from edges


def _distort(points: NDArray, camera_matrix: NDArray, distortion: NDArray | None) -> NDArray:
    """Undistorted pixel coordinates (n, 2) -> raw image coordinates."""
    if distortion is None:
        return points
    k_inv = np.linalg.inv(camera_matrix)
    rays = np.column_stack([points, np.ones(len(points))]) @ k_inv.T
    raw, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), camera_matrix, distortion)
    return raw.reshape(-1, 2)


def _undistort(points: NDArray, camera_matrix: NDArray, distortion: NDArray | None) -> NDArray:
    if distortion is None:
        return points
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 2)
    return cv2.undistortImagePoints(pts, camera_matrix, distortion).reshape(-1, 2)


def _fit_lines(points: NDArray, weight: NDArray) -> tuple[NDArray, NDArray]:
    """Weighted total least squares lines through (..., M, 2) points with weights (..., M):
    centres (..., 2) and unit directions (..., 2)."""
    wsum = np.maximum(weight.sum(axis=-1, keepdims=True), 1e-12)
    centre = np.sum(weight[..., None] * points, axis=-2) / wsum
    d = points - centre[..., None, :]
    sxx = np.sum(weight * d[..., 0] ** 2, axis=-1)
    syy = np.sum(weight * d[..., 1] ** 2, axis=-1)
    sxy = np.sum(weight * d[..., 0] * d[..., 1], axis=-1)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # principal axis of the scatter
    return centre, np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def _cross2(a: NDArray, b: NDArray) -> NDArray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _corner_covariance(edge: NDArray, weight: NDArray, centre: NDArray, direction: NDArray,
                       corners: NDArray) -> NDArray:
    """Covariance (n, 8, 8) of the corners (x0, y0, ..., x3, y3) from the scatter of the edge
    points about their fitted lines.

    Each line is known through its offset at the centroid (variance s^2 / m) and its angle
    (s^2 / sum t^2), s the residual scatter, m the points, t their positions along the line;
    a corner moves with the displacements of its two lines at the corner.
    """
    n = len(edge)
    rel = edge - centre[..., None, :]
    along = np.sum(rel * direction[..., None, :], axis=-1)
    resid = _cross2(rel, direction[..., None, :])
    m = weight.sum(axis=-1)
    # a floor for edges that compression has smoothed dead straight: their scatter says
    # nothing about where they are, and a zero would make the covariance singular
    s2 = np.maximum(np.sum(weight * resid**2, axis=-1) / np.maximum(m - 2.0, 1.0),
                    _MIN_EDGE_SCATTER_PX**2)
    var_offset = s2 / np.maximum(m, 1.0)
    var_angle = s2 / np.maximum(np.sum(weight * along**2, axis=-1), 1e-9)
    nu = np.stack([-direction[..., 1], direction[..., 0]], axis=-1)  # line normals (n, 4, 2)
    a = np.zeros((n, 8, 8))  # corner coordinate <- (offset, angle) of each line
    for i in range(4):
        j_prev, j = (i - 1) % 4, i
        # rows: the two lines' normals; its inverse maps their displacements to the corner's
        (a11, a12), (a21, a22) = nu[:, j_prev].T, nu[:, j].T
        det = a11 * a22 - a12 * a21
        det = np.where(np.abs(det) > 1e-9, det, np.nan)
        inv = np.stack([np.stack([a22, -a12], -1), np.stack([-a21, a11], -1)], 1) / det[:, None,
                                                                                       None]
        for col, line in enumerate((j_prev, j)):
            t = np.sum((corners[:, i] - centre[:, line]) * direction[:, line], axis=-1)
            a[:, 2 * i:2 * i + 2, 2 * line] += inv[:, :, col]
            a[:, 2 * i:2 * i + 2, 2 * line + 1] += inv[:, :, col] * t[:, None]
    var = np.zeros((n, 8))
    var[:, 0::2], var[:, 1::2] = var_offset, var_angle
    return np.einsum("nij,nj,nkj->nik", a, var, a)


_N_ALONG = 32  # edge profiles per side
_MIN_EDGE_SCATTER_PX = 0.02
_N_ACROSS = 13  # samples per profile


def _edge_offsets(image: NDArray[np.float32], shift: NDArray, base: NDArray, normal: NDArray,
                  half: NDArray) -> tuple[NDArray, NDArray]:
    """Where a straight edge crosses intensity profiles: base (..., 2) frame points near the
    edge, normal (..., 2) unit vectors from its dark to its bright side, half (...) the
    profiles' half-widths px; image a float patch whose top-left pixel is ``shift`` in the
    frame. The edge lies where the area under the profile splits between the dark and bright
    levels at its two ends (a symmetric blur leaves that in place). Returns the offsets (...)
    along ``normal`` and the contrasts (...) bright minus dark."""
    offsets = half[..., None] * np.linspace(-1.0, 1.0, _N_ACROSS)
    pts = base[..., None, :] + offsets[..., None] * normal[..., None, :] - shift
    maps = pts.reshape(-1, _N_ACROSS, 2).astype(np.float32)
    prof = cv2.remap(image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    prof = prof.reshape(offsets.shape)
    dark, bright = prof[..., :2].mean(axis=-1), prof[..., -2:].mean(axis=-1)
    step = 2.0 * half / (_N_ACROSS - 1)
    area = step * (prof.sum(axis=-1) - 0.5 * (prof[..., 0] + prof[..., -1]))
    with np.errstate(divide="ignore", invalid="ignore"):
        e = (area - half * (dark + bright)) / (dark - bright)
    return e, bright - dark


_ALONG = np.linspace(0.12, 0.88, _N_ALONG)  # where the profiles cross a side, of its length


def _profile_region(grey: NDArray, raw: NDArray, bits: int, origin: tuple[int, int]
                    ) -> tuple[NDArray, NDArray[np.float32], NDArray]:
    """For profiles across the edges of markers with corners ``raw`` (n, 4, 2) in ``grey``
    (whose top-left pixel is ``origin``): their half-widths (n,) px, reaching just under half a
    cell each way (inside the black border, out on the tile), a float copy of just the
    markers' surroundings, and the frame position of its top-left pixel (2,)."""
    lengths = np.linalg.norm(np.roll(raw, -1, axis=1) - raw, axis=2).mean(axis=1)
    half = np.clip(0.45 * lengths / bits, 1.5, 6.0)
    pad = int(np.ceil(half.max())) + 3
    lo = np.maximum(np.floor(raw.reshape(-1, 2).min(axis=0)).astype(int) - pad - origin, 0)
    hi = np.ceil(raw.reshape(-1, 2).max(axis=0)).astype(int) + pad + 1 - origin
    image = grey[lo[1]:max(hi[1], lo[1] + 1), lo[0]:max(hi[0], lo[0] + 1)].astype(np.float32)
    return half, image, np.asarray(origin, dtype=np.float64) + lo


def edge_corners(grey: NDArray[np.uint8], corners: NDArray, *, bits: int,
                 camera_matrix: NDArray, distortion: NDArray | None = None,
                 origin: tuple[int, int] = (0, 0), iterations: int = 2,
                 min_good: float = 0.3) -> tuple[NDArray, NDArray, NDArray]:
    """Undistorted sub-pixel corners of markers from straight-line fits to their edges.

    grey: the image (or a patch of it whose top-left pixel is ``origin`` in the frame);
    corners (n, 4, 2): rough raw frame coordinates in ArUco order; bits: cells across a marker
    including its black border (markerSize + 2). Along each side, intensity profiles across the
    edge are sampled (bilinear); the edge lies where the area under the profile splits between
    the dark and bright levels at its two ends, which a symmetric blur leaves in place. Lines
    are fitted in undistorted coordinates (where edges are straight) and intersected, twice at
    most (again only if the corners moved by more than 0.2 px, re-centring the profiles). Returns
    corners (n, 4, 2), a validity mask (n,): False where on some side fewer than ``min_good``
    of the profiles show a clean edge, or the lines do not meet; and the corners' covariance
    (n, 8, 8) in px^2 from the scatter of the edge points about the lines.
    """
    fit = _edge_fit(grey, corners, bits=bits, camera_matrix=camera_matrix,
                    distortion=distortion, origin=origin, iterations=iterations,
                    min_good=min_good)
    return fit.corners, fit.valid, fit.cov


@dataclass
class _EdgeFit:
    """What :func:`_edge_fit` measured: corners (n, 4, 2), valid (n,), cov (n, 8, 8) as
    edge_corners returns them, and the outer edge points (n, 4, N_ALONG, 2) undistorted px
    with their weights (n, 4, N_ALONG) (0 where rejected) and contrast (n,) grey levels."""

    corners: NDArray
    valid: NDArray
    cov: NDArray
    points: NDArray
    weight: NDArray
    contrast: NDArray


def _edge_fit(grey: NDArray[np.uint8], corners: NDArray, *, bits: int,
              camera_matrix: NDArray, distortion: NDArray | None = None,
              origin: tuple[int, int] = (0, 0), iterations: int = 2,
              min_good: float = 0.3) -> _EdgeFit:
    raw = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    n = len(raw)
    half, image, shift = _profile_region(grey, raw, bits, origin)
    valid = np.ones(n, dtype=bool)
    result = raw.copy()
    for _ in range(iterations):
        p0, p1 = raw, np.roll(raw, -1, axis=1)
        base = p0[:, :, None, :] + _ALONG[None, None, :, None] * (p1 - p0)[:, :, None, :]
        d = (p1 - p0) / np.maximum(np.linalg.norm(p1 - p0, axis=2, keepdims=True), 1e-9)
        normal = np.stack([d[..., 1], -d[..., 0]], axis=-1)  # (n, 4, 2)
        outward = np.sign(np.sum((base.mean(axis=2) - raw.mean(axis=1, keepdims=True))
                                 * normal, axis=2))
        normal *= np.where(outward == 0, 1.0, outward)[..., None]
        hw = np.broadcast_to(half[:, None, None], base.shape[:-1])
        e, contrast = _edge_offsets(image, shift, base,
                                    np.broadcast_to(normal[:, :, None, :], base.shape), hw)
        good = (contrast > 0.5 * np.median(contrast, axis=2, keepdims=True)) & \
            (contrast > 5.0) & (np.abs(e) < 0.7 * hw)
        edge = base + np.where(good, e, 0.0)[..., None] * normal[:, :, None, :]
        edge = _undistort(edge.reshape(-1, 2), camera_matrix, distortion).reshape(edge.shape)
        weight = good.astype(float)
        centre, direction = _fit_lines(edge, weight)
        # one round of outlier rejection: 3 robust sigmas (and a floor for clean images)
        resid = np.abs(_cross2(edge - centre[..., None, :], direction[..., None, :]))
        ranked = np.sort(np.where(good, resid, np.inf), axis=-1)
        mid = np.maximum((np.count_nonzero(good, axis=-1) - 1) // 2, 0)
        scale = 1.4826 * np.take_along_axis(ranked, mid[..., None], axis=-1)
        weight *= resid <= 3.0 * scale + 0.05
        centre, direction = _fit_lines(edge, weight)
        # corner i joins side i - 1 (into it) and side i (out of it)
        p_prev, d_prev = np.roll(centre, 1, axis=1), np.roll(direction, 1, axis=1)
        denom = _cross2(d_prev, direction)
        valid &= np.all(weight.sum(axis=-1) >= max(3.0, min_good * _N_ALONG), axis=1)
        valid &= np.all(np.abs(denom) > 1e-6, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = _cross2(centre - p_prev, direction) / denom
            result = p_prev + t[..., None] * d_prev
        valid &= np.all(np.isfinite(result), axis=(1, 2))
        result[~valid] = 0.0
        moved = np.where(valid[:, None, None],
                         _distort(result.reshape(-1, 2), camera_matrix, distortion)
                         .reshape(n, 4, 2), raw)
        # profiles centred within a fifth of a pixel of the edge need no second pass
        settled = np.abs(moved - raw).max() < 0.2
        raw = moved
        if settled:
            break
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = _corner_covariance(edge, weight, centre, direction, result)
    return _EdgeFit(result, valid, cov, edge, weight, np.median(contrast, axis=(1, 2)))


_FACE_ALONG = np.array([0.3, 0.5, 0.7])  # profiles per cell boundary, clear of its ends


def _cell_boundaries(code: NDArray[np.bool_]) -> NDArray[np.float64]:
    """The boundaries between black and white cells inside a marker whose cells (with the
    border, True white) are ``code`` (bits, bits): rows (K, 5) of axis (0: a line u = value,
    1: v = value, in cells from the top-left corner), value, the other coordinate's start,
    and the unit normal (du, dv) from the black cell to the white one."""
    rows = []
    bits = len(code)
    for j in range(1, bits):
        for r in range(bits):
            if code[r, j - 1] != code[r, j]:  # between columns j - 1 and j
                rows.append((0, j, r, 1.0 if code[r, j] else -1.0, 0.0))
            if code[j - 1, r] != code[j, r]:  # between rows j - 1 and j
                rows.append((1, j, r, 0.0, 1.0 if code[j, r] else -1.0))
    return np.array(rows, dtype=np.float64).reshape(-1, 5)


@dataclass
class FaceEdges:
    """Sub-pixel edge points of one marker on known lines of its face: ``points`` (M, 2)
    undistorted px, each on the line ``axis`` (M,) (0: u = ``value``, 1: v = ``value``, in
    cells from the marker's top-left corner, u to the right, v down), ``weight`` (M,) 0 or 1,
    ``cluster`` (M,) the cell-long segment it was sampled on; ``edge_ratio`` the outer sides'
    contrast over the cell boundaries' (about 1 with a white border; a marker printed
    without one on a dark sheet has barely an outer edge: 0.13 on helper D's clip)."""

    points: NDArray
    axis: NDArray
    value: NDArray
    weight: NDArray
    cluster: NDArray
    edge_ratio: float = 1.0

    def lines_mm(self, marker_mm: float) -> NDArray[np.float64]:
        """The lines (M, 3) ``a x + b y + c = 0`` in the marker's frame (mm, y up)."""
        bits = float(np.max(self.value))  # the outer sides are at 0 and bits
        cell, h = marker_mm / bits, marker_mm / 2.0
        out = np.zeros((len(self.axis), 3))
        u = self.axis == 0
        out[u, 0], out[u, 2] = 1.0, h - self.value[u] * cell  # x = -h + u cell
        out[~u, 1], out[~u, 2] = 1.0, self.value[~u] * cell - h  # y = h - v cell
        return out


def _homography_apply(hom: NDArray, points: NDArray) -> NDArray[np.float64]:
    """Points (..., P, 2) through homographies (..., 3, 3) (broadcast)."""
    p = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], -1) @ np.swapaxes(hom, -1,
                                                                                      -2)
    return p[..., :2] / p[..., 2:]


def _face_edges(grey: NDArray, origin: tuple[int, int], raw: NDArray, fit: _EdgeFit,
                boundaries: list[NDArray], bits: int, camera_matrix: NDArray,
                distortion: NDArray | None) -> list[FaceEdges]:
    """Edge points of markers (raw corners (n, 4, 2) in the image ``grey`` whose top-left
    pixel is ``origin``) on their outer sides (from ``fit``) and on the boundaries between
    their cells (``boundaries`` per marker, from :func:`_cell_boundaries`)."""
    n = len(raw)
    # outer sides: 0 top (v = 0), 1 right (u = bits), 2 bottom (v = bits), 3 left (u = 0)
    side_axis = np.repeat([1, 0, 1, 0], _N_ALONG)
    side_value = np.repeat([0.0, bits, bits, 0.0], _N_ALONG)
    side_cell = np.repeat(np.arange(4), _N_ALONG) * bits + np.tile(np.floor(_ALONG * bits), 4)
    square = np.array([[0, 0], [bits, 0], [bits, bits], [0, bits]], np.float64)
    half, image, shift = _profile_region(grey, raw, bits, origin)
    # every boundary of every marker at once: (K, 6) rows with the marker's index last
    cells = np.vstack([np.column_stack([c, np.full(len(c), i)])
                       for i, c in enumerate(boundaries)])
    owner = cells[:, 5].astype(int)
    a, v = cells[:, 0], cells[:, 1]
    t = cells[:, 2, None] + _FACE_ALONG[None, :]  # (K, P) along the boundary, in cells
    fixed = np.broadcast_to(v[:, None], t.shape)
    vertical = (a == 0)[:, None, None]
    uv = np.where(vertical, np.stack([fixed, t], -1), np.stack([t, fixed], -1))
    hom = np.array([cv2.getPerspectiveTransform(square.astype(np.float32), c.astype(np.float32))
                    for c in raw])[owner]  # (K, 3, 3)
    base = _homography_apply(hom, uv)
    # image normal: across the image of the boundary, from the black cell to the white one
    tangent = _homography_apply(hom, uv + np.where(vertical, [0.0, 0.01], [0.01, 0.0])) - base
    normal = np.stack([tangent[..., 1], -tangent[..., 0]], -1)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    towards = _homography_apply(hom, uv + 0.01 * cells[:, None, 3:5]) - base
    normal *= np.sign(np.sum(normal * towards, axis=-1, keepdims=True))
    hw = np.broadcast_to(half[owner][:, None], t.shape)
    e, contrast = _edge_offsets(image, shift, base, normal, hw)
    good = (contrast > 0.5 * fit.contrast[owner][:, None]) & (np.abs(e) < 0.7 * hw)
    pts = base + np.where(good, e, 0.0)[..., None] * normal
    pts = _undistort(pts.reshape(-1, 2), camera_matrix, distortion).reshape(t.shape + (2,))
    out = []
    n_p = len(_FACE_ALONG)
    for i in range(n):
        mine = owner == i
        out.append(FaceEdges(
            np.concatenate([fit.points[i].reshape(-1, 2), pts[mine].reshape(-1, 2)]),
            np.concatenate([side_axis, np.repeat(a[mine], n_p)]),
            np.concatenate([side_value, np.repeat(v[mine], n_p)]),
            np.concatenate([fit.weight[i].ravel(), good[mine].ravel().astype(float)]),
            np.concatenate([side_cell, 4 * bits + np.repeat(np.arange(mine.sum()), n_p)]),
            _ratio(fit.contrast[i], contrast[mine])))
    return out


def _ratio(outer: float, inner: NDArray) -> float:
    """A marker's outer-edge contrast ``outer`` over the median of its cell boundaries'
    ``inner`` (grey levels); 1.0 where it has no measured boundary."""
    inner = inner[np.isfinite(inner)]
    level = float(np.median(inner)) if inner.size else math.nan
    return float(outer) / level if level > 0 else 1.0


_BOW_COLUMNS = ("bow_gg", "bow_gh", "bow_hh", "bow_gr", "bow_hr", "bow_s2", "bow_m")


def _edge_bow(points: NDArray, weight: NDArray, camera_matrix: NDArray) -> NDArray[np.float64]:
    """The evidence of the outer sides of markers for uncorrected radial distortion: points
    (n, 4, P, 2) undistorted px along each side with weights (n, 4, P). Returns (7, n): per
    marker the normal equations of the sides' line residuals r (px) on the bow g that a unit
    k1 gives and on a shape bow h (``gg, gh, hh, gr, hr``), the residuals' variance s2 (px^2)
    after the marker's own fit of both, and the points m (the rows of ``_BOW_COLUMNS``; NaN
    where a marker cannot be measured).

    In normalised coordinates a residual k1 moves a point q to q (1 + k1 |q|^2), which bows a
    straight side of signed distance d from the principal point off its line by k1 d |q|^2 to
    first order; the line's own offset and angle absorb the parts of that constant or linear
    along the side, which are taken out of g and r alike. Perspective keeps straight sides
    straight. h is a bow of every side alike towards or away from the marker's centre (blur
    and compression round a square's corners): opposite sides of a marker off the principal
    point bow the same way under a lens and opposite ways under h.
    """
    k = np.asarray(camera_matrix, dtype=np.float64)
    focal = 0.5 * (k[0, 0] + k[1, 1])
    q = (points - k[[0, 1], 2]) / np.array([k[0, 0], k[1, 1]])
    centre, direction = _fit_lines(q, weight)
    rel = q - centre[..., None, :]
    normal = np.stack([-direction[..., 1], direction[..., 0]], axis=-1)
    along = np.sum(rel * direction[..., None, :], axis=-1)
    resid = focal * np.sum(rel * normal[..., None, :], axis=-1)
    lens = focal * np.sum(centre * normal, axis=-1)[..., None] * np.sum(q**2, axis=-1)
    outward = np.sign(np.sum((centre - centre.mean(axis=1, keepdims=True)) * normal, axis=-1))
    span = np.maximum(np.ptp(along, axis=-1, keepdims=True), 1e-12)
    shape = outward[..., None] * (along / span) ** 2
    wsum = np.maximum(weight.sum(axis=-1, keepdims=True), 1e-12)
    s = along - np.sum(weight * along, axis=-1, keepdims=True) / wsum
    s2sum = np.maximum(np.sum(weight * s**2, axis=-1, keepdims=True), 1e-30)

    def detrended(y):  # y less its weighted straight line along each side
        y = y - np.sum(weight * y, axis=-1, keepdims=True) / wsum
        return y - np.sum(weight * y * s, axis=-1, keepdims=True) / s2sum * s

    x = np.stack([detrended(lens), detrended(shape)], axis=-1)  # (n, 4, P, 2)
    r = detrended(resid)
    xtx = np.einsum("nspi,nsp,nspj->nij", x, weight, x)
    xtr = np.einsum("nspi,nsp,nsp->ni", x, weight, r)
    m = weight.sum(axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        det = xtx[:, 0, 0] * xtx[:, 1, 1] - xtx[:, 0, 1] ** 2
        k1 = (xtx[:, 1, 1] * xtr[:, 0] - xtx[:, 0, 1] * xtr[:, 1]) / det
        b = (xtx[:, 0, 0] * xtr[:, 1] - xtx[:, 0, 1] * xtr[:, 0]) / det
        fitted = k1[:, None, None] * x[..., 0] + b[:, None, None] * x[..., 1]
        dof = m - 3.0 * weight.shape[1] - 2.0
        s2 = np.sum(weight * (r - fitted) ** 2, axis=(1, 2)) / dof
    out = np.stack([xtx[:, 0, 0], xtx[:, 0, 1], xtx[:, 1, 1], xtr[:, 0], xtr[:, 1], s2, m])
    bad = ~(np.all(np.isfinite(out), axis=0) & (s2 > 0) & (dof > 0))
    return np.where(bad, np.nan, out)


class _SideBows:
    """:func:`_edge_bow` over many markers' outer sides at once (per frame its dozens of
    small array operations would cost more than the rest of a frame's pose work): ``add``
    keeps one marker's FaceEdges sides and returns their index, ``result()`` the (7, n)
    evidence of all, computed a block at a time."""

    _BLOCK = 1024

    def __init__(self, camera_matrix: NDArray):
        self.k = camera_matrix
        self._points: list[NDArray] = []
        self._weights: list[NDArray] = []
        self._done: list[NDArray] = []
        self.n = 0

    def add(self, edges: FaceEdges) -> int:
        n_side = 4 * _N_ALONG  # the outer sides lead each marker's face edges
        self._points.append(edges.points[:n_side])
        # a faint outer edge (no white border, a dark sheet) is pulled along the side by the
        # marker's own cells next to it, a bow the same in every frame: no lens evidence
        # (helper D's clip, edge ratio 0.13: k1 +1.64 +- 0.13 read with no distortion)
        faint = not edges.edge_ratio >= LENS_EDGE_RATIO
        self._weights.append(edges.weight[:n_side] * (0.0 if faint else 1.0))
        if len(self._points) >= self._BLOCK:
            self._flush()
        self.n += 1
        return self.n - 1

    def _flush(self) -> None:
        if self._points:
            self._done.append(_edge_bow(
                np.array(self._points).reshape(-1, 4, _N_ALONG, 2),
                np.array(self._weights).reshape(-1, 4, _N_ALONG), self.k))
            self._points, self._weights = [], []

    def result(self) -> NDArray[np.float64]:
        self._flush()
        return (np.concatenate(self._done, axis=1) if self._done
                else np.zeros((len(_BOW_COLUMNS), 0)))


# ----------------------------------------------------------------------------------------------
# detection with a predicted region of interest


def marker_bits(grey: NDArray, corners: NDArray, bits: int,
                origin: tuple[int, int] = (0, 0)) -> tuple[NDArray, NDArray]:
    """Read the cells of markers from the image: (n, bits, bits) booleans (True = white) and
    the contrast (n,) between the cells' white and black levels.

    corners (n, 4, 2) raw frame coordinates in ArUco order; each cell is sampled at its centre
    (bilinear, through the homography of the marker's square) and split at the midpoint of the
    darkest and brightest cells.
    """
    n = len(corners)
    centres = (np.arange(bits) + 0.5)
    gx, gy = np.meshgrid(centres, centres)
    unit = np.column_stack([gx.ravel(), gy.ravel(), np.ones(bits * bits)])
    square = np.array([[0, 0], [bits, 0], [bits, bits], [0, bits]], np.float32)
    maps = np.empty((n, bits * bits, 2), np.float32)
    for i, c in enumerate(corners):
        # corners are pixel centres; the marker's outline runs through them
        h = cv2.getPerspectiveTransform(square, (c - np.asarray(origin)).astype(np.float32))
        p = unit @ h.T
        maps[i] = p[:, :2] / p[:, 2:]
    values = cv2.remap(grey.astype(np.float32), maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).reshape(n, bits, bits)
    lo, hi = values.min(axis=(1, 2)), values.max(axis=(1, 2))
    return values > ((lo + hi) / 2)[:, None, None], hi - lo


@dataclass
class _Seen:
    corners: NDArray  # raw corners (4, 2) at the last sighting
    frame: int
    velocity: NDArray = field(default_factory=lambda: np.zeros(2))  # px per frame


@dataclass
class Detection:
    """The requested markers found in one frame: ``ids`` (n,), raw frame ``corners`` (n, 4, 2),
    and the grey image they were found in (``patch``, its top-left pixel at ``origin``)."""

    ids: list[int]
    corners: NDArray
    patch: NDArray | None
    origin: tuple[int, int]


@dataclass
class Found:
    """Refined markers of one frame: ``ids`` (n,), ``corners`` (n, 4, 2) undistorted px (for
    the pose), ``raw`` (n, 4, 2) the same in the image, ``cov`` their covariance (edge
    refinement only); ``tracked`` when they were followed from the previous frame without a
    detection; ``edges`` their face's edge points (:class:`FaceEdges`, edge refinement
    only)."""

    ids: list[int]
    corners: NDArray
    raw: NDArray
    cov: NDArray | None = None  # (n, 8, 8) px^2 when the refinement measures it
    tracked: bool = False
    edges: list[FaceEdges] | None = None  # per marker, edge refinement only


class MarkerDetector:
    """Finds the requested markers in successive frames, searching first a region around
    where they were (predicted by their velocity) and the full frame when one is missing.

    refinement: one of REFINEMENTS; roi: use the predicted region (False: always the full
    frame); downscale: detect on an image shrunk by this factor (>= 1) before refining the
    corners at full resolution. A marker not found for a while is searched for in the full
    frame at growing intervals (1, 2, 4, ... up to 16 frames) so that an absent marker does
    not cost a full-frame search every frame.

    With edge refinement and ``roi``, markers all seen in the previous frame are first followed
    without detection: their predicted corners are refined directly, and kept when every side
    shows a clean edge where predicted; every ``verify_every`` frames their cells are read and
    must match their ids' codes (at most one cell wrong), else the frame is detected afresh.
    """

    def __init__(self, dictionary, ids: Iterable[int], *, refinement: str = "edges",
                 roi: bool = True, downscale: float = 1.0, camera_matrix: ArrayLike,
                 distortion: ArrayLike | None = None, verify_every: int = 10):
        if refinement not in REFINEMENTS:
            raise ValueError(f"refinement must be one of {REFINEMENTS}, got {refinement!r}")
        if not downscale >= 1.0:
            raise ValueError(f"downscale must be >= 1, got {downscale!r}")
        self.dictionary = get_dictionary(dictionary)
        self.ids = [int(i) for i in ids]
        self.refinement, self.roi, self.downscale = refinement, roi, float(downscale)
        self.camera_matrix = np.asarray(camera_matrix, dtype=np.float64)
        dist = None if distortion is None else np.asarray(distortion, dtype=np.float64).ravel()
        self.distortion = None if dist is None or not np.any(dist) else dist
        params = cv2.aruco.DetectorParameters()
        # corners of a downscaled image are refined at full resolution below, not here
        params.cornerRefinementMethod = (cv2.aruco.CORNER_REFINE_NONE if downscale > 1
                                         else _OPENCV_REFINE[refinement])
        params.cornerRefinementMinAccuracy = 0.01
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        self._bits = self.dictionary.markerSize + 2
        size = self.dictionary.markerSize
        # each id's cells with its black border, in the ArUco corner order's rotation
        self._codes = {}
        for i in self.ids:
            code = np.zeros((self._bits, self._bits), bool)
            code[1:-1, 1:-1] = cv2.aruco.Dictionary.getBitsFromByteList(
                self.dictionary.bytesList[i:i + 1], size).astype(bool)
            self._codes[i] = code
        self._boundaries = {i: _cell_boundaries(c) for i, c in self._codes.items()}
        self._seen: dict[int, _Seen] = {}
        self._next_full = 0
        self._full_interval = 1
        self._verified = -(10**9)
        self.verify_every = int(verify_every)

    def _detect(self, grey: NDArray, offset: tuple[int, int]) -> dict[int, NDArray]:
        s = self.downscale
        small = grey if s == 1 else cv2.resize(grey, None, fx=1 / s, fy=1 / s,
                                               interpolation=cv2.INTER_AREA)
        corners, found, _ = self._detector.detectMarkers(small)
        out = {}
        if found is None:
            return out
        for c, i in zip(corners, found.ravel(), strict=True):
            i = int(i)
            if i in self.ids and i not in out:
                c = c.reshape(4, 2).astype(np.float64)
                if s != 1:  # pixel centres: full = (small + 0.5) s - 0.5
                    c = (c + 0.5) * s - 0.5
                out[i] = c + offset
        return out

    def _region(self, frame_index: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        boxes = []
        for seen in self._seen.values():
            lag = frame_index - seen.frame
            pred = seen.corners + seen.velocity * lag
            size = np.ptp(pred, axis=0).max()
            margin = 0.6 * size + 2.0 * np.abs(seen.velocity).max() * lag + 8.0
            boxes.append(np.concatenate([pred.min(axis=0) - margin, pred.max(axis=0) + margin]))
        box = np.array(boxes)
        h, w = shape
        x0, y0 = np.clip(np.floor(box[:, :2].min(axis=0)), 0, [w, h]).astype(int)
        x1, y1 = np.clip(np.ceil(box[:, 2:].max(axis=0)), 0, [w, h]).astype(int)
        return x0, y0, x1, y1

    def detect(self, image: NDArray, frame_index: int) -> Detection:
        """The requested markers in ``image`` (BGR or grey), frame number ``frame_index``."""
        found: dict[int, NDArray] = {}
        patch, origin = None, (0, 0)
        full = not (self.roi and self._seen)
        if not full:
            x0, y0, x1, y1 = self._region(frame_index, image.shape[:2])
            if x1 - x0 >= 16 and y1 - y0 >= 16:
                patch, origin = _grey(image[y0:y1, x0:x1]), (int(x0), int(y0))
                found = self._detect(patch, origin)
            full = len(found) < len(self.ids) and frame_index >= self._next_full
        if full:
            patch, origin = _grey(image), (0, 0)
            found = self._detect(patch, origin)
            if len(found) < len(self.ids):
                self._next_full = frame_index + self._full_interval
                self._full_interval = min(2 * self._full_interval, 16)
        if len(found) == len(self.ids):
            self._full_interval = 1
        ids = sorted(found)
        corners = np.array([found[i] for i in ids]).reshape(-1, 4, 2)
        return Detection(ids, corners, patch, origin)

    def _remember(self, ids: list[int], raw: NDArray, frame_index: int) -> None:
        for i, c in zip(ids, raw, strict=True):
            prev = self._seen.get(i)
            vel = np.zeros(2)
            if prev is not None and frame_index > prev.frame:
                vel = (c.mean(axis=0) - prev.corners.mean(axis=0)) / (frame_index - prev.frame)
            self._seen[i] = _Seen(c, frame_index, vel)

    def _follow(self, image: NDArray, frame_index: int) -> Found | None:
        """Refine the predicted corners of markers all seen in the previous frame."""
        seen = [self._seen.get(i) for i in self.ids]
        if any(s is None or s.frame != frame_index - 1 for s in seen):
            return None
        pred = np.array([s.corners + s.velocity for s in seen])
        pad = 12
        h, w = image.shape[:2]
        x0, y0 = np.maximum(np.floor(pred.reshape(-1, 2).min(axis=0)).astype(int) - pad, 0)
        x1, y1 = np.minimum(np.ceil(pred.reshape(-1, 2).max(axis=0)).astype(int) + pad, [w, h])
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        patch = _grey(image[y0:y1, x0:x1])
        fit = _edge_fit(patch, pred, bits=self._bits, camera_matrix=self.camera_matrix,
                        distortion=self.distortion, origin=(int(x0), int(y0)), min_good=0.8)
        if not fit.valid.all():
            return None
        corners, cov = fit.corners, fit.cov
        raw = _distort(corners.reshape(-1, 2), self.camera_matrix,
                       self.distortion).reshape(-1, 4, 2)
        # a clean edge where predicted, not a neighbouring one: a small correction only
        if np.abs(raw - pred).max() > 1.5:
            return None
        if frame_index - self._verified >= self.verify_every:
            cells, contrast = marker_bits(patch, raw, self._bits, origin=(int(x0), int(y0)))
            wrong = [np.count_nonzero(c != self._codes[i]) for c, i in zip(cells, self.ids,
                                                                         strict=True)]
            if max(wrong) > 1 or np.min(contrast) < 10.0:
                return None
            self._verified = frame_index
        edges = _face_edges(patch, (int(x0), int(y0)), raw, fit,
                            [self._boundaries[i] for i in self.ids], self._bits,
                            self.camera_matrix, self.distortion)
        return Found(list(self.ids), corners, raw, cov, tracked=True, edges=edges)

    def find(self, image: NDArray, frame_index: int) -> Found:
        """The requested markers in ``image`` (BGR or grey) with refined corners."""
        found = None
        if self.refinement == "edges" and self.roi:
            found = self._follow(image, frame_index)
        if found is None:
            detection = self.detect(image, frame_index)
            corners, valid, cov, fit = self._refine(detection)
            ids = [i for i, ok in zip(detection.ids, valid, strict=True) if ok]
            corners = corners[valid]
            raw = _distort(corners.reshape(-1, 2), self.camera_matrix,
                           self.distortion).reshape(-1, 4, 2)
            edges = None
            if fit is not None:
                kept = _EdgeFit(*(getattr(fit, f.name)[valid] for f in fields(_EdgeFit)))
                edges = _face_edges(detection.patch, detection.origin, raw, kept,
                                    [self._boundaries[i] for i in ids], self._bits,
                                    self.camera_matrix, self.distortion)
            found = Found(ids, corners, raw, None if cov is None else cov[valid], edges=edges)
            self._verified = frame_index
        self._remember(found.ids, found.raw, frame_index)
        return found

    def refine(self, detection: Detection) -> tuple[NDArray, NDArray, NDArray | None]:
        """Undistorted refined corners (n, 4, 2) of a detection, a validity mask (n,) and the
        corners' covariance (n, 8, 8) px^2 where the refinement measures it (else None)."""
        return self._refine(detection)[:3]

    def _refine(self, detection: Detection):
        corners = detection.corners
        if not len(corners):
            return corners, np.zeros(0, dtype=bool), None, None
        if self.refinement == "edges":
            fit = _edge_fit(detection.patch, corners, bits=self._bits,
                            camera_matrix=self.camera_matrix, distortion=self.distortion,
                            origin=detection.origin)
            return fit.corners, fit.valid, fit.cov, fit
        if self.downscale > 1 and self.refinement != "none":
            # detection ran on a small image: polish the corners on the full one
            size = np.ptp(corners, axis=1).max()
            win = int(np.clip(size / self._bits * 0.3, 2, 10))
            pts = (corners - np.asarray(detection.origin)).astype(np.float32).reshape(-1, 1, 2)
            cv2.cornerSubPix(detection.patch, pts, (win, win), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
            corners = pts.reshape(-1, 4, 2).astype(np.float64) + np.asarray(detection.origin)
        out = _undistort(corners.reshape(-1, 2), self.camera_matrix, self.distortion)
        return out.reshape(-1, 4, 2), np.ones(len(corners), dtype=bool), None, None


# ----------------------------------------------------------------------------------------------
# tracking


_COV_COLUMNS = ("ncov_xx", "ncov_xy", "ncov_xz", "ncov_yy", "ncov_yz", "ncov_zz")
_CCOV_COLUMNS = ("ccov_xx", "ccov_xy", "ccov_xz", "ccov_yy", "ccov_yz", "ccov_zz")
_COV_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def track_markers(frames, *, dictionary, marker_mm: float, camera_matrix: ArrayLike,
                  distortion: ArrayLike | None = None, ids: Sequence[int],
                  refinement: str = "edges", roi: bool = True, downscale: float = 1.0,
                  lines: bool = True, progress: bool = False) -> pd.DataFrame:
    """Pose of every requested marker in every frame.

    frames: a FrameSource, anything open_frames takes (then ``progress`` shows a bar), or an
    iterable of Frame; dictionary: ArUco dictionary name or id; marker_mm: side of the black
    square; camera_matrix (3, 3) px and distortion (OpenCV order k1 k2 p1 p2 k3) of the camera;
    ids: marker ids to track; refinement, roi, downscale: see MarkerDetector; lines: with edge
    refinement, fit each pose to every black/white edge of the marker's face (False: to its
    four corners only).
    Returns one row per frame and marker: ``frame, t_s, marker, found, cx, cy, cz`` (centre, mm,
    camera coordinates), ``nx, ny, nz`` (unit normal, the marker's +z axis), ``reproj_px`` (RMS
    corner residual), ``chi2`` (residual against the corner noise), ``size_px`` (longest side in
    the image), ``u0, v0 .. u3, v3`` (refined image corners), ``sigma_px`` (corner noise
    estimated from the pose residuals), the covariances of the normal ``ncov_*`` and of the
    centre ``ccov_*`` (mm^2), and the same for the other IPPE solution as ``alt_*``;
    ``edge_fit`` True where the pose was fitted to the face's edges (its ``chi2`` is then the
    corners', not the fit's own); ``bow_*`` (edge refinement only, else NaN) how the outer
    sides bow, the evidence :func:`lens_bow` pools for a lens distortion missing from
    ``distortion``. The solution given first is the one chosen by the marker's own
    Viterbi path (error and continuity); pair_psi chooses again per pair. Frames that failed to
    decode get rows with found False, and so does a marker whose pose misses its own corners by
    a chi-square over ``_GROSS_CHI2`` under both solutions (an occluder moving a corner). Raises
    MarkerError when none of ``ids`` is seen in any frame.
    """
    if isinstance(frames, (str, np.ndarray)) or hasattr(frames, "__fspath__"):
        frames = open_frames(frames, progress=progress)
    ids = [int(i) for i in ids]
    detector = MarkerDetector(dictionary, ids, refinement=refinement, roi=roi,
                              downscale=downscale, camera_matrix=camera_matrix,
                              distortion=distortion)
    k = detector.camera_matrix
    records: list[tuple] = []  # (frame, marker, raw corners, pose candidates, edge fit,
    # the _BOW_COLUMNS)
    sides = _SideBows(k)
    frame_times: dict[int, float] = {}
    for frame in frames:
        frame_times[frame.index] = frame.t_s
        found = detector.find(frame.image, frame.index)
        edge_fit = found.edges is not None and lines and bool(found.ids)
        if edge_fit:
            candidates = line_pose_candidates(
                found.corners, [(e.points, e.lines_mm(marker_mm), e.weight, e.cluster)
                                for e in found.edges], k, marker_mm, corner_cov=found.cov)
        else:
            covs = [None] * len(found.ids) if found.cov is None else found.cov
            candidates = [pose_candidates(c, k, marker_mm, corner_cov=cov)
                          for c, cov in zip(found.corners, covs, strict=True)]
        for j, (marker, raw, cands) in enumerate(zip(found.ids, found.raw, candidates,
                                                     strict=True)):
            if cands[0].tvec[2] <= 0:
                continue
            side = -1
            if found.edges is not None:
                side = sides.add(found.edges[j])
            records.append((frame.index, marker, raw, cands, edge_fit, side))
    skipped = list(getattr(frames, "skipped", []))
    times = getattr(frames, "times_s", None)
    for i in skipped:
        frame_times[i] = float(times[i]) if times is not None and i < len(times) else math.nan
    if not records:
        raise MarkerError(f"none of the marker ids {ids} was found in any of "
                          f"{len(frame_times)} frames of {getattr(frames, 'name', 'the frames')}")
    bows = sides.result()
    records = [(*rec[:5], bows[:, rec[5]] if rec[5] >= 0 else (math.nan,) * len(_BOW_COLUMNS))
               for rec in records]
    return _poses_table(records, frame_times, ids)


def poses_from_corners(frame: ArrayLike, marker: ArrayLike, corners: ArrayLike, *,
                       marker_mm: float, camera_matrix: ArrayLike, t_s: ArrayLike | None = None,
                       corner_cov: ArrayLike | None = None) -> pd.DataFrame:
    """The poses table of :func:`track_markers` from corners measured elsewhere.

    frame, marker (n,): frame number and marker id of each measurement; corners (n, 4, 2)
    undistorted px in ArUco order; t_s (n,) times (NaN when None); corner_cov (n, 8, 8) px^2
    (None: iid corner noise estimated from the residuals).
    """
    frame = np.asarray(frame, dtype=int)
    marker = np.asarray(marker, dtype=int)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    k = np.asarray(camera_matrix, dtype=np.float64)
    times = np.full(len(frame), np.nan) if t_s is None else np.asarray(t_s, dtype=float)
    covs = [None] * len(frame) if corner_cov is None else np.asarray(corner_cov, dtype=float)
    records = []
    for f, m, c, cov in zip(frame, marker, corners, covs, strict=True):
        cands = pose_candidates(c, k, marker_mm, corner_cov=cov)
        if cands[0].tvec[2] > 0:
            records.append((int(f), int(m), c, cands, False, (math.nan,) * len(_BOW_COLUMNS)))
    if not records:
        raise MarkerError("no marker pose could be solved from the corners given")
    frame_times = {int(f): float(t) for f, t in zip(frame, times, strict=True)}
    return _poses_table(records, frame_times, sorted({int(m) for m in marker}))


def _poses_table(records, frame_times: dict[int, float], ids: list[int]) -> pd.DataFrame:
    frames_all = np.array(sorted(frame_times))
    n_rec = len(records)
    frame = np.array([r[0] for r in records])
    marker = np.array([r[1] for r in records])
    corners = np.array([r[2] for r in records]).reshape(n_rec, 8)
    sol = np.full((n_rec, 2, 8), np.nan)  # centre (3), normal (3), sse, chi2
    cov = np.full((n_rec, 2, 3, 3), np.nan)
    ccov = np.full((n_rec, 2, 3, 3), np.nan)
    for j, (_, _, _, cands, _, _) in enumerate(records):
        for s, c in enumerate(cands[:2]):
            sol[j, s] = [*c.tvec, *c.normal, c.sse_px2, c.chi2]
            cov[j, s], ccov[j, s] = c.normal_cov, c.centre_cov
        if len(cands) == 1:
            sol[j, 1], cov[j, 1], ccov[j, 1] = sol[j, 0], cov[j, 0], ccov[j, 0]
    # records without a measured corner covariance: iid corner noise from the residuals
    iid = ~np.isfinite(sol[:, 0, 7])
    choice = np.zeros(n_rec, dtype=int)
    r = np.arange(n_rec)
    # noise from the lower-error solutions, choose, then again from the chosen ones
    for _ in range(2):
        sigma2 = _noise_variance(frame, sol[r, choice, 6])
        # a measured corner covariance misses errors correlated along an edge (compression):
        # the residuals' variance factor, where it exceeds 1, scales it up
        factor = np.ones(n_rec)
        if np.any(~iid):
            factor[~iid] = np.maximum(
                _noise_variance(frame[~iid], sol[~iid, choice[~iid], 7]), 1.0)
        chi2 = np.where(iid[:, None], sol[:, :, 6] / sigma2[:, None],
                        sol[:, :, 7] / factor[:, None])
        scale = np.where(iid, sigma2, factor)[:, None, None, None]
        ncov = cov * scale
        for m in np.unique(marker):
            rows = np.flatnonzero(marker == m)
            rows = rows[np.argsort(frame[rows])]
            cands = [(sol[rows, s, 3:6], ncov[rows, s]) for s in range(2)]
            choice[rows] = _resolve(frame[rows], [cands], chi2[rows] / 2.0)[:, 0]
    gross = np.fmin(chi2[:, 0], chi2[:, 1]) > _GROSS_CHI2
    if gross.any() and not gross.all():
        # without them: they would steer the neighbours' choice and the noise estimates
        return _poses_table([rec for rec, g in zip(records, gross, strict=True) if not g],
                            frame_times, ids)
    best, alt = sol[r, choice], sol[r, 1 - choice]
    ccov = ccov * scale
    ccov_best, ccov_alt = ccov[r, choice], ccov[r, 1 - choice]
    chi2_best, chi2_alt = chi2[r, choice], chi2[r, 1 - choice]
    cov_best, cov_alt = ncov[r, choice], ncov[r, 1 - choice]
    sides = np.linalg.norm(np.roll(corners.reshape(n_rec, 4, 2), -1, axis=1)
                           - corners.reshape(n_rec, 4, 2), axis=2)
    data = {"frame": frame, "marker": marker, "found": np.ones(n_rec, bool),
            "edge_fit": np.array([rec[4] for rec in records], dtype=bool)}
    for name, col in zip(("cx", "cy", "cz", "nx", "ny", "nz"), range(6), strict=True):
        data[name] = best[:, col]
    data["reproj_px"] = np.sqrt(best[:, 6] / 4.0)
    data["chi2"] = chi2_best
    data["size_px"] = sides.max(axis=1)
    for c in range(4):
        data[f"u{c}"], data[f"v{c}"] = corners[:, 2 * c], corners[:, 2 * c + 1]
    data["sigma_px"] = np.sqrt(sigma2)
    bow = np.array([rec[5] for rec in records], float).reshape(n_rec, len(_BOW_COLUMNS))
    data.update(zip(_BOW_COLUMNS, bow.T, strict=True))
    for name, cname, (a, b) in zip(_COV_COLUMNS, _CCOV_COLUMNS, _COV_INDEX, strict=True):
        data[name], data[cname] = cov_best[:, a, b], ccov_best[:, a, b]
    for name, col in zip(("cx", "cy", "cz", "nx", "ny", "nz"), range(6), strict=True):
        data[f"alt_{name}"] = alt[:, col]
    data["alt_reproj_px"] = np.sqrt(alt[:, 6] / 4.0)
    data["alt_chi2"] = chi2_alt
    for name, cname, (a, b) in zip(_COV_COLUMNS, _CCOV_COLUMNS, _COV_INDEX, strict=True):
        data[f"alt_{name}"], data[f"alt_{cname}"] = cov_alt[:, a, b], ccov_alt[:, a, b]
    found = pd.DataFrame(data)
    grid = pd.MultiIndex.from_product([frames_all, ids], names=["frame", "marker"])
    table = found.set_index(["frame", "marker"]).reindex(grid).reset_index()
    table["found"] = table["found"].eq(True)
    table.insert(1, "t_s", table["frame"].map(frame_times).astype(float))
    return table


def _ambiguity_spread(normal: NDArray, other: NDArray, chi2: NDArray, chi2_other: NDArray
                      ) -> NDArray[np.float64]:
    """What a marker's normal covariance (n, 3, 3) misses where its two pose solutions are not
    told apart: ``w (D / 2)^2 u u^T``, u the unit direction from the other solution's normal to
    this one's, D their distance and w the other's probability from the corners' chi-square.

    Near face-on to a long lens the two solutions are mirror tilts about the line of sight and
    the likelihood between them is flat: the linearised covariance at one minimum misses that
    the truth may lie towards the other (the zero-tilt saddle midway, half the distance away),
    so each solution's error along u is biased away from the line of sight by 1.3 to 3.6 of
    its stated sd (Gaussian corner noise through f 2000 to 10000 px, 60 to 150 px markers,
    tilts under 4 to 10 deg: z^2 along u 1.7 to 4.8 times its stated variance, 0.44 to 0.86
    with this term; 1.0 at 40 deg through f 1400 px, where w is 0). Zero where the
    solutions coincide (one solution) or one is clearly better."""
    diff = normal - other
    dist2 = np.sum(diff**2, axis=1)
    u = diff / np.sqrt(np.where(dist2 > 0, dist2, 1.0))[:, None]
    with np.errstate(over="ignore"):
        w = 1.0 / (1.0 + np.exp(np.clip((chi2_other - chi2) / 2.0, -50.0, 50.0)))
    add = np.where(np.isfinite(w) & np.isfinite(dist2), w * dist2 / 4.0, 0.0)
    return add[:, None, None] * u[:, :, None] * u[:, None, :]


def _noise_variance(frame: NDArray, sse: NDArray, window: int = 51) -> NDArray:
    """Corner noise variance (px^2 per coordinate) for each record: a running median over
    ``window`` frames of the pooled residuals of all markers (each pose leaves 8 - 6 = 2
    degrees of freedom, so sse / sigma^2 is chi-square with 2)."""
    order = np.argsort(frame, kind="stable")
    per_frame = pd.Series(sse[order], index=frame[order]).groupby(level=0).median()
    frames = per_frame.index.to_numpy()
    full = pd.Series(per_frame.to_numpy(), index=frames)
    rolled = full.rolling(window, center=True, min_periods=1).median()
    # at least a couple of frames' worth of records: a single 2-dof value is too noisy
    pooled = float(np.median(sse))
    values = rolled.reindex(frame).to_numpy()
    if len(frames) < 5:
        values = np.full(len(frame), pooled)
    return np.maximum(values / _CHI2_2_MEDIAN, 1e-6)


def _angle2(n1: NDArray, n2: NDArray) -> NDArray:
    """Squared chord between unit vectors (..., 3): the squared angle for small angles."""
    return np.sum((n1 - n2) ** 2, axis=-1)


def _joint_states(n_markers: int) -> NDArray[np.int64]:
    """All combinations (S, n_markers) of one of two solutions per marker."""
    return np.array(np.meshgrid(*[[0, 1]] * n_markers, indexing="ij")).reshape(n_markers, -1).T


def _resolve(frame: NDArray, markers: list[list[tuple]], data_cost: NDArray) -> NDArray[np.int64]:
    """Viterbi choice of one solution per marker per step.

    frame (T,) ascending frame numbers; markers: per marker its 2 candidates as (normals (T, 3),
    normal covariance (T, 3, 3) at the estimated noise); data_cost (T, S) the cost of each joint
    state of ``_joint_states``. The transition cost is the Gaussian negative log-likelihood of
    each normal's change between steps, with the variance of the two estimates plus a process
    noise per frame (the median move of the best-matching candidates). Returns (T, n_markers)
    the solution index of each marker.
    """
    states = _joint_states(len(markers))
    n_t, n_s = data_cost.shape
    if n_t == 1:
        return states[[int(np.argmin(data_cost[0]))]]
    gaps = np.diff(frame).astype(float)
    # process noise per frame and dimension: the best-matching candidates' moves, less what
    # their own measurement noise explains
    moves = []
    for m in markers:
        trace = [np.trace(c[1], axis1=1, axis2=2) for c in m]
        moves.append(np.min([0.5 * _angle2(m[i][0][1:], m[j][0][:-1])
                             - 0.5 * (trace[i][1:] + trace[j][:-1])
                             for i in (0, 1) for j in (0, 1)], axis=0) / gaps)
    q2 = max(float(np.median(np.concatenate(moves))), math.radians(0.05) ** 2)
    trans = np.zeros((n_t - 1, n_s, n_s))
    for m, cands in enumerate(markers):
        trace = [np.trace(c[1], axis1=1, axis2=2) for c in cands]
        for i in (0, 1):
            for j in (0, 1):
                var = 0.5 * (trace[i][:-1] + trace[j][1:]) + gaps * q2
                cost = _angle2(cands[i][0][:-1], cands[j][0][1:]) / (2 * var) + np.log(var)
                cost = np.nan_to_num(cost, nan=0.0, posinf=1e6)
                mask = (states[:, m] == i)[:, None] & (states[:, m] == j)[None, :]
                trans += cost[:, None, None] * mask[None]
    return states[viterbi(data_cost, trans)]




def _symmetric(rows: pd.DataFrame, columns: Sequence[str]) -> NDArray:
    c = rows[list(columns)].to_numpy()
    return c[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)


def _candidates(rows: pd.DataFrame) -> list[tuple]:
    """The two solutions of one marker's rows: (normals, chi2, normal covariance, centres,
    centre covariance)."""
    out = []
    for prefix in ("", "alt_"):
        normal = rows[[f"{prefix}nx", f"{prefix}ny", f"{prefix}nz"]].to_numpy()
        centre = rows[[f"{prefix}cx", f"{prefix}cy", f"{prefix}cz"]].to_numpy()
        out.append((normal, rows[f"{prefix}chi2"].to_numpy(),
                    _symmetric(rows, [prefix + n for n in _COV_COLUMNS]), centre,
                    _symmetric(rows, [prefix + n for n in _CCOV_COLUMNS])))
    return out


def _hinge_cost(cand_a: list[tuple], cand_b: list[tuple], states: NDArray) -> NDArray:
    """Cost (T, S) of each joint state against the rigid geometry of a hinged pair.

    For two planar tiles sharing a hinge, h_ab = (c_b - c_a) . n_a and h_ba = (c_a - c_b) . n_b
    are r_b sin(psi) and r_a sin(psi) (r the centres' distances to the hinge), so their ratio
    rho = r_b / r_a is fixed. rho is estimated from the frames where both heights stand out of
    the noise; a combination with one flipped solution breaks the ratio (usually its sign).
    """
    n_t, n_s = len(cand_a[0][0]), len(states)
    h = np.zeros((n_t, n_s, 2))
    var = np.zeros((n_t, n_s, 3))  # from n_a, from n_b, and the centres' error
    for s, (i, j) in enumerate(states):
        (n_a, _, cov_a, c_a, _), (n_b, _, cov_b, c_b, _) = cand_a[i], cand_b[j]
        d = c_b - c_a
        h[:, s, 0] = np.sum(d * n_a, axis=1)
        h[:, s, 1] = -np.sum(d * n_b, axis=1)
        var[:, s, 0] = np.einsum("ti,tij,tj->t", d, cov_a, d)
        var[:, s, 1] = np.einsum("ti,tij,tj->t", d, cov_b, d)
    cov_d = [cand_a[i][4] + cand_b[j][4] for i, j in states]  # weak in depth for long lenses
    normals = [(cand_a[i][0], cand_b[j][0]) for i, j in states]
    single = np.stack([[np.einsum("ti,tij,tj->t", n, cov_d[s], n) for n in normals[s]]
                       for s in range(n_s)], axis=1).transpose(2, 1, 0)  # (T, S, 2)
    strong = np.all(np.abs(h) > 3.0 * np.sqrt(var[..., :2] + single), axis=2)
    ratio = h[..., 0] / np.where(h[..., 1] == 0, np.nan, h[..., 1])
    usable = strong & (ratio > 0)
    if np.count_nonzero(usable) < 3:
        return np.zeros((n_t, n_s))
    rho = float(np.nanmedian(ratio[usable]))
    resid = h[..., 0] - rho * h[..., 1]
    # h_ab - rho h_ba = d . (n_a + rho n_b): the centres' error enters once, through both
    shared = np.stack([np.einsum("ti,tij,tj->t", n_a + rho * n_b, cov_d[s], n_a + rho * n_b)
                       for s, (n_a, n_b) in enumerate(normals)], axis=1)
    return resid**2 / (2.0 * (var[..., 0] + rho**2 * var[..., 1] + shared) + 1e-12)


def _pair_series(ra: pd.DataFrame, rb: pd.DataFrame, frames: NDArray,
                 smooth: bool = True, order: int = 3) -> dict[str, NDArray]:
    """psi, its stderr and quality of one pair over the frames where both markers were found
    (rows of the poses table indexed by frame)."""
    cand_a, cand_b = _candidates(ra), _candidates(rb)
    # the corners' chi2 weighs a pose's two solutions only where the pose was fitted to them
    corner_fit = [~r["edge_fit"].to_numpy(dtype=bool) if "edge_fit" in r else
                  np.ones(len(r), dtype=bool) for r in (ra, rb)]
    states = _joint_states(2)
    data = np.stack([(cand_a[i][1] + cand_b[j][1]) / 2.0 for i, j in states], axis=1)
    data += _hinge_cost(cand_a, cand_b, states)
    choice = _resolve(frames, [[(c[0], c[2]) for c in cand_a], [(c[0], c[2]) for c in cand_b]],
                      data)
    psi_all = np.stack([psi_deg(cand_a[i][0], cand_b[j][0], cand_a[i][3], cand_b[j][3])
                        for i, j in states], axis=1)
    var_all, coherent_all = np.empty_like(psi_all), np.empty_like(psi_all)
    for s, (i, j) in enumerate(states):
        (n_a, _, cov_a, c_a, _), (n_b, _, cov_b, c_b, _) = cand_a[i], cand_b[j]
        g_a, g_b = psi_gradient(n_a, n_b, c_a, c_b)
        part_a = np.einsum("ti,tij,tj->t", g_a, cov_a, g_a)
        part_b = np.einsum("ti,tij,tj->t", g_b, cov_b, g_b)
        # psi only: the pair's mean normal (the trend search's other channels) keeps the
        # linearised error, which tells a tile flipped alone from the right one; nothing to
        # add (or compute) for a tile fitted to its edges in every frame, as on video
        ambiguous = sum(np.where(use, np.einsum("ti,tij,tj->t", g, _ambiguity_spread(
            cand[k][0], cand[1 - k][0], cand[k][1], cand[1 - k][1]), g), 0.0)
            for g, cand, k, use in ((g_a, cand_a, i, corner_fit[0]),
                                    (g_b, cand_b, j, corner_fit[1])) if use.any())
        var_all[:, s] = part_a + part_b + ambiguous
        # the same variance if the two tiles' errors add up in psi rather than in quadrature
        coherent_all[:, s] = (np.sqrt(part_a) + np.sqrt(part_b)) ** 2
    rows = np.arange(len(frames))
    state = choice[:, 0] * 2 + choice[:, 1]  # index into _joint_states(2)
    # where the frame alone cannot tell the combinations apart (near face-on), their spread
    # adds to the variance in proportion to how likely each is from this frame's data
    like = np.exp(-(data - data.min(axis=1, keepdims=True)))
    weight = like / like.sum(axis=1, keepdims=True)

    def spread(st):
        return var_all[rows, st] + np.sum(weight * (psi_all - psi_all[rows, st][:, None]) ** 2,
                                          axis=1)

    psi, var = psi_all[rows, state], spread(state)
    frame_psi, frame_sd = psi, np.sqrt(var)
    if smooth and len(frames) >= 4:
        # the combinations of the whole clip at once, against smooth trends of psi and of the
        # pair's mean normal (both tiles' solutions flipped together is the mirrored clip, a
        # smooth path of its own; one flipped alone moves the mean normal by the tile's tilt,
        # which a long lens measures better than psi); then psi smoothed on that path
        state, octave = _trend_states(frames, cand_a, cand_b, states, psi_all, var_all, data)
        own = var_all[rows, state]
        # a locally quadratic trend's curvature cannot be told from a fast change (a snap)
        # in fewer than 2 * order + 2 samples (tracking.pose.trend_breaks): a short clip
        # keeps the local linear one
        if order > 2 and len(frames) < 2 * order + 2:
            order = 2
        # a snap restarts the quadratic trend, so that neither side's bends into it (the
        # linear one bends little: it stays as it was)
        breaks = (trend_breaks(frames, psi_all[rows, state], np.sqrt(own), order=order)
                  if order > 2 else None)
        # no snap on that path: the path that may jump psi's level (at a cost) shows where
        # a snap was smoothed over by taking the mirrored branch after it (a long lens
        # face-on); where trend_breaks finds one on it, the search again, psi's trend
        # restarted there, chooses each stretch's branch by its own evidence
        if breaks is not None and not breaks.any() and octave is not None:
            jumped, _ = _trend_states(frames, cand_a, cand_b, states, psi_all, var_all, data,
                                      jump_cost=_JUMP_NATS, octave=octave)
            found = trend_breaks(frames, psi_all[rows, jumped], np.sqrt(var_all[rows, jumped]),
                                 order=order)
            if found.any():
                state, _ = _trend_states(frames, cand_a, cand_b, states, psi_all, var_all,
                                         data, restarts=found)
                own = var_all[rows, state]
                breaks = trend_breaks(frames, psi_all[rows, state], np.sqrt(own), order=order)
        frame_psi, frame_sd = psi_all[rows, state], np.sqrt(spread(state))
        psi, var = _smoothed(frames, state, psi_all, var_all, coherent_all, data, weight,
                             frame_sd, order, breaks)
        # a stretch between restarts with no more samples than the trend's order (a snap's
        # frames) is the samples themselves: the linear trend through the whole clip joins
        # them to their neighbours instead
        if breaks is not None:
            stretch = np.cumsum(breaks)
            short = np.bincount(stretch)[stretch] <= order
            if short.any():
                linear, linear_var = _smoothed(frames, state, psi_all, var_all, coherent_all,
                                               data, weight, frame_sd, 2, None)
                psi, var = np.where(short, linear, psi), np.where(short, linear_var, var)
    sse = [np.where(states[state, m] == 0, r["reproj_px"], r["alt_reproj_px"]) ** 2
           for m, r in enumerate((ra, rb))]
    # both tiles flipped is the mirrored combination (index 3 - s in _joint_states(2)): near
    # weak perspective an exact second solution of the pair, told apart only by these costs
    mirror = data[rows, 3 - state] - data[rows, state]
    return {"psi_deg": psi, "psi_stderr_deg": np.sqrt(var),
            "psi_frame_deg": frame_psi, "psi_frame_stderr_deg": frame_sd,
            "reproj_px": np.sqrt(np.maximum(*sse)),
            "size_px": np.minimum(ra["size_px"].to_numpy(), rb["size_px"].to_numpy()),
            "ambiguity": 1.0 - weight[rows, state],
            "mirror_nats": np.where(np.isfinite(mirror), mirror, np.nan)}


def _smoothed(frames: NDArray, state: NDArray, psi_all: NDArray, var_all: NDArray,
              coherent_all: NDArray, data: NDArray, weight: NDArray, frame_sd: NDArray,
              order: int, breaks: NDArray | None) -> tuple[NDArray, NDArray]:
    """psi (T,) smoothed on the chosen combinations ``state`` (T,) and its variance (T,), by
    the trend of ``order`` restarted at ``breaks`` (:func:`_pair_series`'s arrays)."""
    rows = np.arange(len(frames))
    own = var_all[rows, state]
    frame_psi = psi_all[rows, state]
    trend, trend_sd, q = smooth_series(frames, frame_psi, np.sqrt(own), order=order,
                                       breaks=breaks)
    # the smoothing's inputs: each frame's own variance plus the spread of the
    # combinations still likely given the trend as well as the frame (the per-frame
    # spread counts the mirrored pair, which the clip has ruled out, so it would swamp
    # every frame of a long lens; the path's own variance joins the trend's, which the
    # path's choice of values near it makes overconfident)
    near = var_all + trend_sd[:, None] ** 2 + own[:, None]
    cost = data + (psi_all - trend[:, None]) ** 2 / (2.0 * near) + 0.5 * np.log(near)
    like = np.exp(-(cost - cost.min(axis=1, keepdims=True)))
    given = like / like.sum(axis=1, keepdims=True)
    sd_in = np.sqrt(own + np.sum(given * (psi_all - frame_psi[:, None]) ** 2, axis=1))
    psi, sd, _ = smooth_series(frames, frame_psi, sd_in, q=q, order=order, breaks=breaks)
    # where the combination is uncertain, the smoothing that trusts those frames least
    # (the per-frame spread) gives another psi: their difference is part of the error
    cautious, _, _ = smooth_series(frames, frame_psi, frame_sd, q=q, order=order,
                                   breaks=breaks)
    sd = np.sqrt(sd**2 + (psi - cautious) ** 2)
    # the trend averages the frames' errors only as far as they are independent from
    # frame to frame; compression leaves errors that move with the picture for many
    # frames. The scatter of the frames about the trend shows the independent share of
    # their stated variance (where the combination is clear); the rest stays in full,
    # and as the two tiles' coherent sum: the same picture errors hit both tiles alike
    # (through H.264 both tiles' foreshortening comes out short together, so their
    # errors in psi share a sign)
    clear = (1.0 - weight[rows, state] < 0.05) & (own > sd**2)
    scatter = np.where(clear, (frame_psi - psi) ** 2 / np.where(clear, own - sd**2, 1.0), 0.0)
    white = 1.0
    if np.count_nonzero(clear) >= 5:
        ratio = float(np.sum(scatter) / np.count_nonzero(clear))
        # a chi-square mean: independent errors unless clearly below 1 (2 sigma), and
        # then the independent share is what the scatter shows, less what the stated
        # variance's own calibration allows (independent errors of known size scatter
        # 0.85 to 0.95 of it: tests/tracking/test_aruco.py)
        if ratio + 2.0 * math.sqrt(2.0 / np.count_nonzero(clear)) < 1.0:
            white = min(ratio / (1.0 - _STATED_SLACK), 1.0)
    # and, from the residuals' autocorrelation about the trend, what errors correlated
    # over frames add to the smoothed psi (this needs no stated variance of the right
    # size: through H.264 it is a quarter or less of the real one, and a stiff trend's
    # residuals then look white at that size); each is a floor, so the larger stands
    persist = persistent_variance(
        frames, np.where(1.0 - weight[rows, state] < 0.05, frame_psi - psi, np.nan), own,
        sd_in, q, order=order, breaks=breaks)
    var = sd**2 + np.maximum((1.0 - white) * coherent_all[rows, state], persist)
    if breaks is not None and breaks.any():
        # a restart leaves each stretch's trend to its own samples alone, where frames that
        # scatter more than their stated variance (face-on through a long lens, by 2 to 2.7
        # after a snap) make the trend's posterior short in proportion: a stretch's own
        # scatter scales its variance up (never down: the clip's check above does that)
        stretch = np.cumsum(breaks)
        count = np.bincount(stretch, weights=clear)
        sums = np.bincount(stretch, weights=scatter)
        scale = np.where(count >= _STRETCH_SAMPLES, sums / np.maximum(count, 1.0), 1.0)
        var = var * np.maximum(scale, 1.0)[stretch]
    return psi, var


def _trend_states(frames: NDArray, cand_a: list[tuple], cand_b: list[tuple], states: NDArray,
                  psi_all: NDArray, var_all: NDArray, data: NDArray, *,
                  jump_cost: float = math.inf, restarts: NDArray | None = None,
                  octave: float | None = None) -> tuple[NDArray[np.int64], float | None]:
    """The pair's solution combination per frame (T,) that makes the whole clip cheapest:
    the combinations' own costs ``data`` (T, S) plus the marginal likelihood of psi and of the
    pair's mean normal under local linear trends (tracking.pose.trend_path), one process noise
    for both (deg^2 per frame^3), chosen by the same likelihood over a grid (or given as
    ``octave``, log2 of q over the median psi variance); psi's level may jump at
    ``jump_cost`` nats, and its trend restarts at ``restarts`` (T,) bool. Returns the path
    and the octave (None where the frames' own costs settle every frame)."""
    lead = np.sort(data, axis=1)
    if len(states) > 1 and np.all(lead[:, 1] - lead[:, 0] > _CLEAR_NATS):
        return np.argmin(data, axis=1), None
    y = np.empty(psi_all.shape + (3,))
    r = np.empty_like(y)
    y[..., 0], r[..., 0] = psi_all, var_all
    for s, (i, j) in enumerate(states):
        mean = np.degrees(cand_a[i][0] + cand_b[j][0]) / 2.0
        cov = (cand_a[i][2] + cand_b[j][2]) * np.degrees(1.0) ** 2 / 4.0
        y[:, s, 1], y[:, s, 2] = mean[:, 0], mean[:, 1]
        r[:, s, 1], r[:, s, 2] = cov[:, 0, 0], cov[:, 1, 1]
    r = np.where(np.isfinite(r) & (r > 0), r, np.nan)
    scale = float(np.nanmedian(r[..., 0]))
    jump_var = float(np.nanmax(psi_all) - np.nanmin(psi_all)) ** 2

    def search(octaves, paths=False):
        q = np.repeat(scale * 2.0 ** np.asarray(octaves, dtype=float)[:, None], 3, axis=1)
        return trend_path(frames, y, r, data, q, key_channels=(1, 2), paths=paths,
                          jump_var=jump_var, jump_cost=jump_cost, restarts=restarts)

    if octave is not None:
        return search([octave], paths=True)[0][0], octave
    # the costs every 4 octaves, then 2 either side of the best; the path at the best of all
    # (each search is independent of the others in a call)
    octaves = np.arange(-40.0, 16.5, 2 * _Q_STEP_OCTAVES)
    cost = search(octaves)[1]
    best, best_cost = octaves[int(np.argmin(cost))], float(cost.min())
    near = best + np.array([-_Q_STEP_OCTAVES, _Q_STEP_OCTAVES])
    cost = search(near)[1]
    if cost.min() < best_cost:
        best = near[int(np.argmin(cost))]
    return search([best], paths=True)[0][0], float(best)


# A lens warning needs a residual k1 this far from zero and this many standard errors. The
# error allows for edge-location biases that persist through a clip: a bow of every side
# alike towards or away from its marker's centre (blur and compression round a square's
# corners: SHAPE_SD_PX its standard deviation, px of the shape regressor, fitted on clips of
# both renderers with the right distortion given) and any other bow up to BOW_FLOOR_PX.
LENS_K1_MIN = 0.1
# the outer edge's contrast over the cell boundaries' below which a marker is left out of the
# lens check (white border 1.0, no border on a grey sheet 0.49 and right, on a dark one 0.13)
LENS_EDGE_RATIO = 0.3
LENS_Z = 4.0
SHAPE_SD_PX = 0.04
BOW_FLOOR_PX = 0.003
_LENS_BLOCK_FRAMES = 10  # frames per cluster of the pooled k1's error (codec errors persist)


@dataclass
class LensBow:
    """The clip's uncorrected radial distortion from the poses table's ``bow_*`` columns:
    ``k1`` (NaN where no edge fit measured it), ``stderr`` (the scatter between blocks of
    frames of each marker, and the persistent biases of LENS_Z's comment), ``lever_px`` the
    RMS bow px per unit k1 of the markers' edge points (large for big markers far off the
    principal point), ``shape_px`` the shape bow fitted alongside k1 (a check, not used),
    ``n`` the marker frames pooled; ``warning`` a sentence naming the likely cause when |k1|
    exceeds both LENS_K1_MIN and LENS_Z stderr, else None."""

    k1: float
    stderr: float
    lever_px: float
    shape_px: float
    n: int
    warning: str | None


def lens_bow(poses: pd.DataFrame, *, k1_min: float = LENS_K1_MIN, z: float = LENS_Z,
             shape_sd_px: float = SHAPE_SD_PX, floor_px: float = BOW_FLOOR_PX) -> LensBow:
    """Whether the markers' straight edges bow as an uncorrected lens would (the camera's
    distortion missing or wrong in the scene), from the ``bow_*`` columns of
    :func:`track_markers`: the k1 of the residual distortion (normalised coordinates, first
    order: about the lens's own k1 when the distortion is left out) that explains the sides'
    bows, each marker frame weighted by its residuals' variance, with a cluster-robust
    standard error over blocks of frames of each marker widened by what a shape bow of
    ``shape_sd_px`` and a bow of ``floor_px`` would move it."""
    nothing = LensBow(math.nan, math.nan, math.nan, math.nan, 0, None)
    if any(name not in poses for name in _BOW_COLUMNS):
        return nothing
    ok = poses["found"].to_numpy(bool) & np.all(
        np.isfinite(poses[list(_BOW_COLUMNS)].to_numpy(float)), axis=1)
    rows = poses[ok]
    gg, gh, hh, gr, hr, s2, m = rows[list(_BOW_COLUMNS)].to_numpy(float).T
    info = float(np.sum(gg / s2))
    if len(rows) < 2 or not info > 0:
        return nothing
    k1 = float(np.sum(gr / s2)) / info
    cluster = rows["marker"].to_numpy(np.int64) * (1 << 32) + \
        rows["frame"].to_numpy(np.int64) // _LENS_BLOCK_FRAMES
    _, inverse = np.unique(cluster, return_inverse=True)
    score = np.bincount(inverse, weights=(gr - k1 * gg) / s2)
    n_c = len(score)
    robust = float(np.sum(score**2)) / info**2 * n_c / max(n_c - 1, 1)
    lever = math.sqrt(gg.sum() / m.sum())
    # never below what the points' own scatter says; a shape bow b moves k1 by b gh / gg
    stderr = math.sqrt(max(robust, 1.0 / info) + (shape_sd_px * gh.sum() / gg.sum()) ** 2
                       + (floor_px / lever) ** 2)
    joint = np.array([[np.sum(gg / s2), np.sum(gh / s2)], [np.sum(gh / s2), np.sum(hh / s2)]])
    shape = math.nan
    if np.linalg.cond(joint) < 1e12:
        shape = float(np.linalg.solve(joint, [np.sum(gr / s2), np.sum(hr / s2)])[1])
    return LensBow(k1, stderr, lever, shape, len(rows),
                   lens_warning(k1, stderr, k1_min=k1_min, z=z))


def lens_warning(k1: float, stderr: float, *, k1_min: float = LENS_K1_MIN,
                 z: float = LENS_Z) -> str | None:
    """The sentence of :func:`lens_bow` for a clip's residual ``k1`` and its ``stderr``
    (as a later stage reads them back), None when |k1| is within k1_min or z stderr."""
    if not (abs(k1) > k1_min and abs(k1) > z * stderr):
        return None
    return (f"the markers' straight edges bow as an uncorrected lens with k1 about "
            f"{k1:+.2f} +- {stderr:.2f} would (psi and snap times are biased by it): give the "
            f"camera's distortion under [camera] distortion (slowkinks calibrate)")


def pair_psi(poses: pd.DataFrame, pairs: Sequence[Sequence[int]], *, smooth: bool = True,
             order: int = 3) -> pd.DataFrame:
    """psi per pair per frame (DESIGN section 4) from the table of :func:`track_markers`.

    pairs: [(a, b), ...] marker ids; pair numbers are 1-based in this order. Each pair's
    solutions are chosen jointly (reprojection likelihood, continuity of both normals, hinge
    geometry), then, with ``smooth``, again for the whole clip at once against smooth trends
    of psi and of the pair's mean normal (tracking.pose.trend_path); ``order`` is the smoothing
    trend's (tracking.pose.smooth_series: 3, the default, locally quadratic and restarted at
    each fast change that tracking.pose.trend_breaks finds, so that a snap is neither bent
    nor smoothed away; 2 locally linear, without restarts; a pair seen in fewer than 8
    frames gets 2).
    Returns ``frame, t_s, pair, psi_deg, psi_stderr_deg, found, reproj_px, size_px,
    ambiguity, marker_a, marker_b, psi_frame_deg, psi_frame_stderr_deg, mirror_nats``: found
    is True when both markers were found (psi and the rest are NaN otherwise). psi_frame_deg is each
    frame's own psi and psi_frame_stderr_deg its standard error, propagated from the corner
    noise through the poses, plus the spread of the other solution combinations where a
    frame alone cannot rule them out; psi_deg and psi_stderr_deg are the same after
    smoothing (tracking.pose.smooth_series: the posterior of the trend through the
    per-frame values, plus what errors persisting from frame to frame, as compression leaves
    them, add: the larger of the share of each frame's own variance that its scatter about
    the trend shows not to be independent, summed over the two tiles coherently (the same
    picture errors hit both), and what the residuals' autocorrelation about the trend shows
    (tracking.pose.persistent_variance, which needs no stated variance of the right size);
    their errors are
    correlated from frame to frame, most where a frame alone says little), or
    equal to the per-frame ones without ``smooth``. ambiguity is
    the probability of the other combinations from the frame's own data, reproj_px the
    larger marker's RMS corner residual, size_px the smaller marker's size. mirror_nats is
    the frame's own evidence for psi's sign: the cost (negative log-likelihood, nats) of the
    mirrored combination (both tiles' solutions flipped, psi of the other sign) less the
    chosen one's, positive where the frame favours the chosen sign; through a long lens
    nearly face-on it is small and, through lossy video, correlated over tens of frames
    (fitting.sign.sign_verdict turns it into the clip's verdict).
    """
    tables = []
    frames = np.sort(poses["frame"].unique())
    times = poses.groupby("frame")["t_s"].first().reindex(frames).to_numpy()
    columns = ("psi_deg", "psi_stderr_deg", "reproj_px", "size_px", "ambiguity",
               "psi_frame_deg", "psi_frame_stderr_deg", "mirror_nats")
    for number, (a, b) in enumerate(pairs, start=1):
        out = pd.DataFrame({"frame": frames, "t_s": times, "pair": number})
        for name in columns:
            out[name] = np.nan
        out["found"] = False
        out["marker_a"], out["marker_b"] = int(a), int(b)
        ra = poses[(poses["marker"] == a) & poses["found"]].set_index("frame")
        rb = poses[(poses["marker"] == b) & poses["found"]].set_index("frame")
        both = np.intersect1d(ra.index.to_numpy(), rb.index.to_numpy())
        if len(both):
            series = _pair_series(ra.loc[both], rb.loc[both], both, smooth, order)
            idx = np.searchsorted(frames, both)
            for name in columns:
                out.loc[idx, name] = series[name]
            out.loc[idx, "found"] = True
        tables.append(out[["frame", "t_s", "pair", "psi_deg", "psi_stderr_deg", "found",
                           "reproj_px", "size_px", "ambiguity", "marker_a", "marker_b",
                           "psi_frame_deg", "psi_frame_stderr_deg", "mirror_nats"]])
    return pd.concat(tables, ignore_index=True)
