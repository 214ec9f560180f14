"""Pose geometry of square markers: both IPPE solutions, their uncertainty, psi, and the
choice between ambiguous solutions over a whole series (Viterbi with per-step costs, and
trend_path against smooth trends of the chosen values); the smoothing of a series by such a
trend (smooth_series), and where it should restart at a fast change (trend_breaks).

Conventions (OpenCV's): a marker's frame has x to the right, y up and z out of the printed face
(towards a camera that sees it); its corners are ordered top-left, top-right, bottom-right,
bottom-left. Camera coordinates: x right, y down, z along the optical axis. Lengths in mm,
angles in radians unless a name ends in ``_deg``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import nnls
from scipy.signal import lfilter

__all__ = [
    "MarkerPose", "square_points", "pose_candidates", "psi_deg",
    "psi_gradient", "viterbi", "line_pose_candidates", "smooth_series", "trend_path",
    "smoothing_matrix", "persistent_variance", "trend_breaks",
]


def square_points(marker_mm: float) -> NDArray[np.float64]:
    """The four corners (4, 3) of a square marker of side ``marker_mm`` in its own frame, in
    the order that SOLVEPNP_IPPE_SQUARE and ArUco share."""
    h = marker_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class MarkerPose:
    """One pose solution of one marker: ``rvec``, ``tvec`` (mm) the marker-to-camera transform
    (``tvec`` is the marker's centre in camera coordinates), ``normal`` (3,) the marker's +z
    axis, ``sse_px2`` the sum of squared corner residuals, ``chi2`` the residuals' Mahalanobis
    norm under the corner covariance (NaN without one), and ``normal_cov``, ``centre_cov``
    (3, 3) the covariances of the normal and the centre from the linearised projection: in
    absolute terms when the corner covariance was given, else per unit corner noise variance
    (px^2)."""

    rvec: NDArray[np.float64]
    tvec: NDArray[np.float64]
    normal: NDArray[np.float64]
    sse_px2: float
    chi2: float
    normal_cov: NDArray[np.float64]
    centre_cov: NDArray[np.float64]


def _normal_and_jacobian(rvec: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """The normal (R's third column) and d(normal)/d(rvec) (3, 3) from cv2.Rodrigues."""
    rot, jac = cv2.Rodrigues(rvec)
    # jac is (3, 9): d(R.ravel())/d(rvec); the normal is R[:, 2], elements 2, 5, 8
    return rot[:, 2].copy(), jac[:, [2, 5, 8]].T


def pose_candidates(corners_px: NDArray, camera_matrix: NDArray, marker_mm: float,
                    *, corner_cov: NDArray | None = None, refine: bool = True
                    ) -> list[MarkerPose]:
    """Both IPPE_SQUARE poses of a marker from its four undistorted corners (4, 2) px.

    corner_cov: optional covariance (8, 8) px^2 of the corners (x0, y0, ..., x3, y3). Each
    solution is polished by Levenberg-Marquardt (IPPE is a closed form, not the least-squares
    pose) unless ``refine`` is False; the list is sorted by reprojection error.
    """
    obj = square_points(marker_mm)
    img = np.ascontiguousarray(corners_px, dtype=np.float64).reshape(4, 1, 2)
    k = np.asarray(camera_matrix, dtype=np.float64)
    n_sol, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, k, None,
                                                 flags=cv2.SOLVEPNP_IPPE_SQUARE)
    info = None
    if corner_cov is not None:
        try:
            info = np.linalg.inv(corner_cov)
        except np.linalg.LinAlgError:
            corner_cov = None
    out = []
    for rvec, tvec in zip(rvecs[:n_sol], tvecs[:n_sol], strict=True):
        rvec, tvec = rvec.astype(np.float64).copy(), tvec.astype(np.float64).copy()
        if refine:
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, k, None, rvec, tvec)
        proj, jac = cv2.projectPoints(obj, rvec, tvec, k, None)
        resid = (proj - img).reshape(8)
        j = jac[:, :6]
        try:
            bread = np.linalg.inv(j.T @ j)
        except np.linalg.LinAlgError:
            bread = np.full((6, 6), np.inf)
        # least squares estimate under correlated corner errors: the sandwich covariance
        cov_pose = bread if corner_cov is None else bread @ j.T @ corner_cov @ j @ bread
        chi2 = math.nan if info is None else float(resid @ info @ resid)
        normal, jn = _normal_and_jacobian(rvec)
        out.append(MarkerPose(rvec.ravel(), tvec.ravel(), normal, float(resid @ resid), chi2,
                              jn @ cov_pose[:3, :3] @ jn.T, cov_pose[3:, 3:]))
    out.sort(key=lambda p: p.sse_px2)
    return out


def psi_deg(n_a: NDArray, n_b: NDArray, c_a: NDArray, c_b: NDArray) -> NDArray[np.float64]:
    """psi per DESIGN section 4 for normals and centres (..., 3):
    ``sign((n_b - n_a) . (c_b - c_a)) * arccos(n_a . n_b)`` in degrees (ridge positive)."""
    cos = np.clip(np.sum(n_a * n_b, axis=-1), -1.0, 1.0)
    sign = np.sign(np.sum((n_b - n_a) * (c_b - c_a), axis=-1))
    return np.degrees(np.where(sign == 0, 1.0, sign) * np.arccos(cos))


def psi_gradient(n_a: NDArray, n_b: NDArray, c_a: NDArray, c_b: NDArray
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """d psi_deg / d n_a and d psi_deg / d n_b (..., 3).

    psi written smoothly through zero as ``2 atan2((n_b - n_a) . u, |n_a + n_b|)``, u the unit
    direction from a to b in the mean tile plane; it equals psi_deg for a pure hinge and keeps
    the derivative finite at psi = 0, where arccos is not differentiable.
    """
    s = n_a + n_b
    x = np.linalg.norm(s, axis=-1, keepdims=True)
    m = s / np.maximum(x, 1e-12)
    d = c_b - c_a
    u = d - np.sum(d * m, axis=-1, keepdims=True) * m
    u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
    y = np.sum((n_b - n_a) * u, axis=-1, keepdims=True)
    scale = np.degrees(2.0) / (x**2 + y**2)
    return scale * (-x * u - y * m), scale * (x * u - y * m)


def viterbi(data_cost: NDArray, trans_cost: NDArray) -> NDArray[np.int64]:
    """Cheapest state path through a chain: ``data_cost`` (T, S) per step and state,
    ``trans_cost`` (T - 1, S, S) from state i at step t to state j at step t + 1.
    Returns the state index per step (T,)."""
    n_steps, n_states = data_cost.shape
    back = np.zeros((n_steps, n_states), dtype=np.int64)
    total = data_cost[0].astype(float).copy()
    for t in range(1, n_steps):
        candidate = total[:, None] + trans_cost[t - 1]
        back[t] = np.argmin(candidate, axis=0)
        total = candidate[back[t], np.arange(n_states)] + data_cost[t]
    path = np.empty(n_steps, dtype=np.int64)
    path[-1] = int(np.argmin(total))
    for t in range(n_steps - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return path


# generators of rotations about x, y, z: R (I + d [e_k]x) turns R by d about its own axis k
_GENERATORS = np.array([[[0, 0, 0], [0, 0, -1], [0, 1, 0]], [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                        [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], dtype=np.float64)
_STEP_ROT, _STEP_MM = 1e-6, 1e-4  # finite-difference steps: rad, mm
# nats: a hypothesis further behind is dropped (the true path of the long-lens stress case
# falls up to about 60 behind through the snap before the others pay for their bends)
_BEAM_MARGIN = 150.0
_OUTLIER_Z = 5.0  # standard deviations of a sample from the trend's prediction


def _line_residuals(rot: NDArray, tvec: NDArray, points: NDArray, lines: NDArray, k: NDArray
                    ) -> tuple[NDArray, NDArray]:
    """Signed distances (B, M) px of image points (B, M, 2) from the images of marker-plane
    lines (B, M, 3) (``a x + b y + c = 0``, mm) under poses ``rot`` (B, 3, 3), ``tvec`` (B, 3),
    and their derivatives (B, 6, M) by the rotation about the marker's own axes and by tvec."""
    n_b = len(rot)
    # homographies of the pose and of its 6 small perturbations: (B, 7, 3, 3)
    r_probe = np.concatenate([rot[:, None], rot[:, None] + _STEP_ROT * rot[:, None] @ _GENERATORS,
                              np.broadcast_to(rot[:, None], (n_b, 3, 3, 3))], axis=1)
    t_probe = np.concatenate([tvec[:, None], np.broadcast_to(tvec[:, None], (n_b, 3, 3)),
                              tvec[:, None] + _STEP_MM * np.eye(3)], axis=1)
    h = k @ np.stack([r_probe[..., :, 0], r_probe[..., :, 1], t_probe], axis=-1)
    image_lines = lines[:, None] @ np.linalg.inv(h)  # l_i = sum_j L_j Hinv_ji: (B, 7, M, 3)
    a, b, c = image_lines[..., 0], image_lines[..., 1], image_lines[..., 2]
    res = (a * points[:, None, :, 0] + b * points[:, None, :, 1] + c) / np.sqrt(a * a + b * b)
    step = np.array([_STEP_ROT] * 3 + [_STEP_MM] * 3)
    return res[:, 0], (res[:, 1:] - res[:, :1]) / step[None, :, None]


def line_pose_candidates(corners_px: NDArray, edges: Sequence[tuple], camera_matrix: NDArray,
                         marker_mm: float, *, corner_cov: NDArray | None = None,
                         iterations: int = 2) -> list[list[MarkerPose]]:
    """Both poses of markers fitted to sub-pixel edge points on known lines of their faces.

    corners_px (N, 4, 2) undistorted corners (for the IPPE starting poses, their ``chi2`` and
    ``sse_px2``); edges: per marker (points (M, 2) undistorted px, each on the image of the
    marker-plane line of ``lines`` (M, 3) (``a x + b y + c = 0`` in the marker's frame, mm:
    its outer sides and the boundaries between its black and white cells), weight (M,) 0 or
    1, cluster (M,) the segment each point was sampled on); corner_cov (N, 8, 8) px^2 or None.
    Each IPPE solution is polished by Gauss-Newton on the point-to-line distances, so the two
    planar-ambiguity solutions become the two minima of the cost of all the edges. The noise
    per point is the better solution's residual variance, scaled up where the residuals are
    correlated within segments (an edge that compression has moved moves all its points
    together), and the covariances are in absolute terms; ``chi2`` is the corners' (as
    :func:`pose_candidates` gives it), ``sse_px2`` the squared residual of the pose's
    projected corners. Per marker, its solutions sorted by ``sse_px2``.
    """
    k = np.asarray(camera_matrix, dtype=np.float64)
    corners_px = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    covs = [None] * len(corners_px) if corner_cov is None else corner_cov
    starts = [pose_candidates(c, k, marker_mm, corner_cov=cv, refine=False)
              for c, cv in zip(corners_px, covs, strict=True)]
    owner = np.concatenate([[m] * len(s) for m, s in enumerate(starts)])
    flat = [p for s in starts for p in s]
    uses = [np.asarray(e[2]) > 0 for e in edges]
    m_max = max(int(u.sum()) for u in uses)
    n_b = len(flat)
    pts = np.zeros((n_b, m_max, 2))
    lns = np.tile([1.0, 0.0, 0.0], (n_b, m_max, 1))  # padding: any line, weight 0
    wts = np.zeros((n_b, m_max))
    for b, m in enumerate(owner):
        use = uses[m]
        count = int(use.sum())
        pts[b, :count], lns[b, :count] = np.asarray(edges[m][0])[use], np.asarray(edges[m][1])[use]
        wts[b, :count] = 1.0
    rot = np.array([cv2.Rodrigues(p.rvec)[0] for p in flat])
    tvec = np.array([p.tvec for p in flat])
    for _ in range(iterations):
        r0, jac = _line_residuals(rot, tvec, pts, lns, k)
        r0, jac = r0 * wts, jac * wts[:, None]
        jtj = jac @ np.swapaxes(jac, 1, 2)
        delta = np.linalg.solve(jtj + 1e-9 * np.eye(6), -(jac @ r0[..., None]))[..., 0]
        rot = rot @ _rotation_matrices(delta[:, :3])
        tvec = tvec + delta[:, 3:]
        # the residuals after the step, to first order (Gauss-Newton from IPPE's closed
        # form settles in two steps; the last one is a small correction)
        r0 = r0 + np.einsum("bkm,bk->bm", jac, delta)
        if np.abs(delta[:, :3]).max() < 1e-6:  # rad: a ten-thousandth of a degree
            break
    sse = np.sum(r0**2, axis=1)
    bread = np.linalg.pinv(jac @ np.swapaxes(jac, 1, 2))  # (B, 6, 6)
    obj = square_points(marker_mm)
    out = []
    for m in range(len(starts)):
        rows = np.flatnonzero(owner == m)
        best = rows[int(np.argmin(sse[rows]))]
        n_pts = int(uses[m].sum())
        s2 = max(float(sse[best]) / max(n_pts - 6, 1), 1e-8)
        # clustered (sandwich) covariance of the better solution against the iid one: how
        # much the segments' shared errors inflate the noise
        _, groups = np.unique(np.asarray(edges[m][3])[uses[m]], return_inverse=True)
        score = np.zeros((groups.max() + 1, 6))
        np.add.at(score, groups, (jac[best, :, :n_pts] * r0[best, :n_pts]).T)
        n_g = len(score)
        clustered = bread[best] @ (score.T @ score) @ bread[best] * n_g / max(n_g - 6, 1)
        noise = s2 * max(np.trace(clustered) / max(s2 * np.trace(bread[best]), 1e-300), 1.0)
        poses = []
        for b in rows:
            rvec = cv2.Rodrigues(rot[b])[0].ravel()
            proj, _ = cv2.projectPoints(obj, rvec, tvec[b], k, None)
            corner_sse = float(np.sum((proj.reshape(4, 2) - corners_px[m]) ** 2))
            # the normal R e_z turned about the marker's axes x, y, z: -R e_y, R e_x, 0
            jn = np.column_stack([-rot[b][:, 1], rot[b][:, 0], np.zeros(3)])
            cov = noise * bread[b]
            poses.append(MarkerPose(rvec, tvec[b].copy(), rot[b][:, 2].copy(), corner_sse,
                                    flat[b].chi2, jn @ cov[:3, :3] @ jn.T, cov[3:, 3:]))
        poses.sort(key=lambda p: p.sse_px2)
        out.append(poses)
    return out


def _rotation_matrices(rvec: NDArray) -> NDArray[np.float64]:
    """Rotation matrices (B, 3, 3) of rotation vectors (B, 3) (Rodrigues' formula)."""
    theta = np.linalg.norm(rvec, axis=1)[:, None, None]
    axis = rvec / np.maximum(theta[:, 0], 1e-300)
    cross = np.einsum("kij,bk->bij", _GENERATORS, axis)
    return (np.eye(3) + np.sin(theta) * cross
            + (1.0 - np.cos(theta)) * (cross @ cross))


def smooth_series(frame: NDArray, y: NDArray, sd: NDArray, *, q: float | None = None,
                  rounds: int = 3, order: int = 2, breaks: NDArray | None = None
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Posterior mean and standard deviation (T,) of a smooth series from noisy samples.

    frame (T,) ascending frame numbers; y (T,) samples with standard errors sd (T,) (NaN or inf
    where a sample says nothing). The prior is a local linear trend whose rate wanders as
    white noise (a cubic smoothing spline, in effect) of strength ``q`` (units of y^2 per
    frame^3), given or chosen by the marginal likelihood of the samples over a grid of 2 per
    octave; a
    Rauch-Tung-Striebel pass then gives every frame the evidence of its neighbours, so that
    frames the data alone cannot pin down (tiles face-on to a long lens) follow the trend
    through them. Samples more than 3 standard deviations of their residual off the posterior are
    down-weighted (their variance scaled up to match) and the fit repeated. ``order`` 3 makes
    the trend locally quadratic, its acceleration wandering instead (q in y^2 per frame^5, a
    quintic smoothing spline): a steady curvature then costs nothing, so the stiffness is set
    by how the curvature changes (measured in benchmarks/tracking_cell.py ``cell_order``).
    ``breaks`` (T,) bool (:func:`trend_breaks`): the trend restarts before those samples (a
    lone sample between two restarts keeps its own value and sd).
    Returns the mean, the standard deviation and q.
    """
    frame = np.asarray(frame, dtype=float)
    y = np.asarray(y, dtype=float)
    r = np.asarray(sd, dtype=float) ** 2
    ok = np.isfinite(y) & np.isfinite(r)
    if np.count_nonzero(ok) < 4:
        return np.where(ok, y, np.nan), np.where(ok, np.sqrt(r), np.nan), math.nan
    r = np.where(ok, np.maximum(r, 1e-12), np.inf)
    y = np.where(ok, y, 0.0)
    scale = float(np.median(r[ok]))
    # a higher order's q is per frame^2 more each order: its grid reaches further down
    grid = scale * 2.0 ** np.arange(-40.0 - 20.0 * (order - 2), 16.5, 0.5)
    fixed = q
    for _ in range(rounds):
        if fixed is None:
            q = float(grid[int(np.argmax(_rts(frame, y, r, grid, smooth=False,
                                                order=order, breaks=breaks)))])
        mean, var = _rts(frame, y, r, np.array([q]), order=order, breaks=breaks)
        # the residual's own variance (r less the posterior's): a lone sample that the
        # posterior follows only because it says so still stands out
        z2 = np.where(ok, (y - mean[0]) ** 2 / np.maximum(r - var[0], 1e-3 * r), 0.0)
        heavy = z2 > 9.0
        if not heavy.any():
            break
        r = np.where(heavy, r * z2 / 9.0, r)
    mean, var = _rts(frame, y, r, np.array([q]), order=order, breaks=breaks)
    return mean[0], np.sqrt(var[0]), q


# a fast change (a snap) takes at most _SNAP_FRAMES frames between the trends either side of
# it, and restarts the trend where that raises the likelihood of the samples the restart
# leaves to predict by _SNAP_NATS (measured on the clips of benchmarks/tracking_cell.py
# ``cell_order`` and ``cell_snaps``: 123 smooth sweeps gain at most 1.8 nats, snaps of 1 to 6
# frames 14 to 48 where the pair's solution path is right)
_SNAP_FRAMES = 6
_SNAP_NATS = 10.0
_SNAP_CANDIDATES = 2  # frames (the largest state-shift statistics) a snap is looked for at


def _shift_statistic(frame: NDArray, y: NDArray, r: NDArray, q: float, order: int,
                     breaks: NDArray) -> NDArray[np.float64]:
    """The score test (T,) of a free shift of the trend's state just before each sample
    (chi-square with ``order`` degrees of freedom where there is none): r' N^-1 r from the
    disturbance smoother's backward recursion (de Jong's), the trend as in :func:`_rts`."""
    n, m = len(y), order
    gaps = np.diff(frame, prepend=frame[0])
    models = {g: _trend_model(g, m) for g in np.unique(gaps)}
    ok = np.isfinite(r)
    first = int(np.argmax(ok))
    diffuse = np.eye(m) * 1e8 * max(r[first], 1e-12)
    a, p = np.zeros(m), diffuse.copy()
    a[0] = y[first]
    innov, f_inv, gain, ell = np.zeros(n), np.zeros(n), np.zeros((n, m)), np.zeros((n, m, m))
    for t in range(n):
        if t > 0:
            step, noise = models[gaps[t]]
            a, p = step @ a, step @ p @ step.T + q * noise
            if breaks[t]:
                p = p + diffuse
        ahead = models[gaps[t + 1]][0] if t + 1 < n else np.eye(m)
        ell[t] = ahead
        if ok[t]:
            innov[t], f_inv[t] = y[t] - a[0], 1.0 / (p[0, 0] + r[t])
            k = p[:, 0] * f_inv[t]
            gain[t] = ahead @ k
            ell[t][:, 0] -= gain[t]
            a, p = a + k * innov[t], p - np.outer(k, p[0])
    scores, infos = np.zeros((n, m)), np.zeros((n, m, m))
    score, info = np.zeros(m), np.zeros((m, m))
    for t in range(n - 1, -1, -1):
        score, info = ell[t].T @ score, ell[t].T @ info @ ell[t]
        score[0] += innov[t] * f_inv[t]
        info[0, 0] += f_inv[t]
        scores[t], infos[t] = score, info
    ridge = 1e-12 * np.maximum(np.trace(infos, axis1=1, axis2=2), 1e-300)
    solved = np.linalg.solve(infos + ridge[:, None, None] * np.eye(m), scores[..., None])
    return np.einsum("ti,ti->t", scores, solved[..., 0])


def trend_breaks(frame: NDArray, y: NDArray, sd: NDArray, *, order: int = 3,
                 max_frames: int = _SNAP_FRAMES, nats: float = _SNAP_NATS
                 ) -> NDArray[np.bool_]:
    """Where a smooth trend through noisy samples should restart (T,) bool: before the
    frames of each fast change (a snap) and after it, so that the smoothing neither bends
    the trends either side into it nor smooths the change itself away.

    frame (T,) ascending frame numbers, y (T,) samples, sd (T,) their standard errors (NaN or
    inf: no sample), order the trend's (:func:`smooth_series`). A snap over frames
    ``t1 .. t2 - 1`` (at most ``max_frames``, none for a jump between two samples) is tried
    at the frames where a free shift of the trend's state stands out most
    (:func:`_shift_statistic`): the trend restarts before each of them and before t2, which
    must raise the likelihood of the samples both models predict (all but the snap's and the
    first ``order`` after it), each at its own best process noise, by ``nats``. Repeated
    while one is found.
    """
    frame = np.asarray(frame, dtype=float)
    y = np.asarray(y, dtype=float)
    r = np.asarray(sd, dtype=float) ** 2
    ok = np.isfinite(y) & np.isfinite(r)
    n = len(y)
    breaks = np.zeros(n, dtype=bool)
    if np.count_nonzero(ok) < 2 * order + 2:
        return breaks
    r = np.where(ok, np.maximum(r, 1e-12), np.inf)
    y = np.where(ok, y, 0.0)
    # smooth_series's grid at 2 octaves, and at 4 for the restarted trends (their
    # likelihoods are broad in q, and coarser steps only understate their gains)
    grid = float(np.median(r[ok])) * 2.0 ** np.arange(-40.0 - 20.0 * (order - 2), 16.5, 2.0)
    coarse = grid[::2]
    index = np.arange(n)
    while True:
        terms = _rts(frame, y, r, grid, smooth=False, order=order, breaks=breaks, terms=True)
        total = terms.sum(axis=1)
        before = np.cumsum(terms, axis=1) - terms  # each q's terms of the samples before t
        shift = _shift_statistic(frame, y, r, float(grid[int(np.argmax(total))]), order,
                                 breaks)
        shift[breaks | ~ok] = 0.0
        # the restarts tried: before t2, t2 up to max_frames past each candidate frame
        tries = []
        for t in np.argsort(shift)[::-1][:_SNAP_CANDIDATES]:
            for t2 in range(int(t), min(int(t) + max_frames, n - 1) + 1):
                if breaks[t2]:
                    break
                tries.append((int(t), t2))
        ends = sorted({t2 for _, t2 in tries})
        # each restart's trend from t2 on at every q, in one pass (the frames before it are
        # as they were)
        rows = np.repeat(np.tile(breaks, (len(ends), 1)), len(coarse), axis=0)
        rows[np.arange(len(rows)), np.repeat(ends, len(coarse))] = True
        tried = _rts(frame, y, r, np.tile(coarse, len(ends)), smooth=False, order=order,
                     breaks=rows, terms=True).reshape(len(ends), len(coarse), n)
        best, pick = -np.inf, None
        for t, t2 in tries:
            after = tried[ends.index(t2), :, t2:].sum(axis=1)
            for t1 in range(max(t2 - max_frames, 1), t + 1):
                if np.any(breaks[t1:t2]):
                    continue
                left = (index >= t1) & (index < t2 + order)
                gain = (np.max(before[::2, t1] + after)
                        - np.max(total - terms[:, left].sum(axis=1)))
                # each frame left to the snap is a sample the trends lose: a nat each (so
                # that a codec's bump beside a snap is not taken into it)
                if gain > nats and gain - (t2 - t1) > best:
                    best, pick = gain - (t2 - t1), (t1, t2)
        if pick is None:
            return breaks
        breaks[list(pick)] = True


# lag-one correlations (per frame) of the AR(1) errors that :func:`persistent_variance`
# looks for in the residuals about a trend (slower ones the trend absorbs almost whole), the
# z-score (against white residuals) at which one counts, and the longest stretch of frames
# whose smoothing map is formed at once (its memory and time grow as the square and cube)
_PERSIST_RHOS = (0.3, 0.5, 0.7, 0.85, 0.93)
_PERSIST_Z = 2.0
_PERSIST_WINDOW = 256


def smoothing_matrix(frame: NDArray, sd: NDArray, q: float, *, order: int = 2,
                     breaks: NDArray | None = None) -> NDArray[np.float64]:
    """The linear map (T, T) of :func:`smooth_series` at process noise ``q`` (its third
    return): row t holds the weights of the samples (T,) in the smoothed value at frame t.
    frame (T,) ascending; sd (T,) the samples' standard errors (NaN or inf: no sample);
    breaks as given to :func:`smooth_series`."""
    frame = np.asarray(frame, dtype=float)
    r = np.asarray(sd, dtype=float) ** 2
    r = np.where(np.isfinite(r), np.maximum(r, 1e-12), np.inf)
    return _rts(frame, np.eye(len(frame)), r, np.array([q]), order=order, breaks=breaks)[0].T


def persistent_variance(frame: NDArray, resid: NDArray, var: NDArray, sd: NDArray, q: float,
                        *, order: int = 2, max_lag: int = 12, breaks: NDArray | None = None
                        ) -> NDArray[np.float64]:
    """Variance (T,) that errors correlated from frame to frame add to a smoothed series
    beyond what its posterior counts, measured from the residuals' own autocorrelation (so
    not relying on the stated variances' size); ``breaks`` as given to :func:`smooth_series`.

    frame (T,) ascending frame numbers; resid (T,) the samples less the smoothed series
    (NaN: leave the frame out of the estimate); var (T,) the samples' stated variances (the
    errors' shape over the clip, not their size); sd (T,) and q the smoothing's inputs, as
    given to :func:`smooth_series` with ``order``. The errors are modelled as white plus one
    AR(1) (lag-one correlation from ``_PERSIST_RHOS``, the best-fitting), both scaled by the
    stated sd, whose expected residual autocovariance after the smoothing, (I - H) C
    (I - H)^T with H :func:`smoothing_matrix`, matches the residuals' at lags 0 to
    ``max_lag`` frames (least squares, weights non-negative): the smoothing absorbs slow
    errors, so the residuals alone understate them. The AR(1) counts only where its weight
    stands ``_PERSIST_Z`` standard errors above zero. Returns diag(H C_ar H^T) (zero where
    the residuals look white). Long series are mapped in stretches of ``_PERSIST_WINDOW``
    frames (each smoothed on its own, a fair copy of the whole's map away from the
    stretch's ends), their lag products pooled; samples that :func:`smooth_series`
    down-weighted as outliers count here at their given sd.
    """
    frame = np.asarray(frame, dtype=float)
    resid, var = np.asarray(resid, dtype=float), np.asarray(var, dtype=float)
    sd = np.asarray(sd, dtype=float)
    out = np.zeros(len(frame))
    ok = np.isfinite(resid) & np.isfinite(var) & (var > 0)
    if np.count_nonzero(ok) < 2 * max_lag or not np.isfinite(q):
        return out
    # stretches of at most _PERSIST_WINDOW frames, each laid on its full grid of frame
    # numbers (zero where there is no sample), so that a lag is a shift and each AR(1)
    # kernel a pair of recursive filters: no dense products, whose cost (and threads)
    # would dwarf the smoothing's
    pos = np.rint(frame - frame[0]).astype(np.int64)
    n_win = -(-(int(pos[-1]) + 1) // _PERSIST_WINDOW)
    edges = np.searchsorted(pos, np.linspace(0, pos[-1] + 1, n_win + 1))
    rhos, pieces = (0.0, *_PERSIST_RHOS), []
    target, counts = np.zeros(max_lag + 1), np.zeros(max_lag + 1)
    design = np.zeros((max_lag + 1, len(rhos)))

    def lag_sums(x, y):  # sum_i x[i] . y[i + lag] for lag 0..max_lag, rows of (n, ...)
        return np.array([np.sum(x[: len(x) - ell] * y[ell:]) for ell in range(max_lag + 1)])

    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        use = ok[lo:hi]
        if np.count_nonzero(use) < 2:
            continue
        grid = pos[lo:hi] - pos[lo]
        n = int(grid[-1]) + 1
        mask = np.zeros(n)
        mask[grid[use]] = 1.0
        s = np.ones(n)
        s[grid[use]] = np.sqrt(var[lo:hi][use])
        u = np.zeros(n)
        u[grid[use]] = resid[lo:hi][use] / s[grid[use]]
        h = np.zeros((hi - lo, n))
        h[:, grid] = smoothing_matrix(frame[lo:hi], sd[lo:hi], q, order=order,
                                      breaks=None if breaks is None else breaks[lo:hi])
        h *= mask[None, :]
        # the standardised residuals are A e / s: A = S^-1 (I - H) S on the samples
        a = np.zeros((n, n))
        a[grid] = -h * s[None, :]
        a[grid, grid] += mask[grid] * s[grid]
        a *= (mask / s)[:, None]
        counts += lag_sums(mask, mask)
        target += lag_sums(u, u)
        for k, rho in enumerate(rhos):
            # row i of (K A^T)^T pairs with row i + lag of A: sum_i (A K A^T)[i, i + lag]
            design[:, k] += lag_sums(a, _ar1_kernel(a.T, rho).T)
        pieces.append((lo, hi, h * s[None, :]))
    keep = counts > 0
    target, design = target[keep] / counts[keep], design[keep] / counts[keep, None]
    if target[0] <= 0:
        return out
    # each lag's mean of products has a variance about c0^2 / its number of pairs (twice
    # that at lag 0)
    w = np.sqrt(counts[keep]) / target[0]
    w[0] /= math.sqrt(2.0)
    best, weight, pick = math.inf, 0.0, 0
    for k in range(1, len(rhos)):
        x = design[:, [0, k]] * w[:, None]
        coef, res = nnls(x, target * w)
        gram = x.T @ x
        if coef[1] <= 0 or np.linalg.cond(gram) > 1e12:
            continue
        se = math.sqrt(np.linalg.inv(gram)[1, 1])
        if res < best and coef[1] > _PERSIST_Z * se:
            best, weight, pick = res, float(coef[1]), k
    if pick:
        for lo, hi, hs in pieces:
            out[lo:hi] = weight * np.sum(_ar1_kernel(hs.T, rhos[pick]).T * hs, axis=1)
    return out


def _ar1_kernel(x: NDArray, rho: float) -> NDArray[np.float64]:
    """K x for K[i, j] = rho^|i - j| (i, j frames of a full grid), along axis 0 of x (n, ...):
    a forward and a backward first-order recursion, less the doubly counted diagonal."""
    if rho == 0.0:
        return x
    forward = lfilter([1.0], [1.0, -rho], x, axis=0)
    backward = lfilter([1.0], [1.0, -rho], x[::-1], axis=0)[::-1]
    return forward + backward - x


def trend_path(frame: NDArray, y: NDArray, r: NDArray, data: NDArray, q: NDArray, *,
               width: int = 128, merge: float = 2.0, key_channels: Sequence[int] | None = None,
               paths: bool = True, jump_var: float = 0.0, jump_cost: float = math.inf,
               restarts: NDArray | None = None
               ) -> tuple[NDArray[np.int64] | None, NDArray[np.float64]]:
    """The cheapest sequence of discrete states under smooth trends, for each process noise.

    frame (T,) ascending frame numbers; y, r (T, S, C): the value and variance of each of C
    channels per step and state (NaN: no sample); data (T, S) each state's own cost (negative
    log-likelihood); q (Q, C) the process noise of each channel's local linear trend (as in
    :func:`smooth_series`), one search per row. The cost of a path is its data cost plus the
    negative log marginal likelihood of its samples under the trends (each sample's Laplace
    factor taken out, so a state pays only for what the trend makes of it): a path that bends
    or jumps pays for it with the innovations of the whole stretch it takes to recover, which
    a per-step (first-order) transition cost cannot see. Searched by a beam of ``width``
    hypotheses, each a Kalman filter per channel; hypotheses ending in the same state whose
    levels (channels ``key_channels``, default all) and first key channel's rate agree within
    ``merge`` posterior standard deviations are merged (the cheaper kept). With a finite
    ``jump_cost`` (nats) each hypothesis may also, at any step, let the first channel's level
    jump (its variance grown by ``jump_var``; the first channel's level then joins the merge
    keys); ``restarts`` (T,) bool: the first channel's trend restarts, diffuse, before those
    steps, its next two samples only setting the level and the rate. Returns the path
    (Q, T) (None without ``paths``: the costs alone need no memory per step) and its cost
    (Q,).
    """
    frame = np.asarray(frame, dtype=float)
    n_t, n_s, n_c = y.shape
    q = np.asarray(q, dtype=float).reshape(-1, n_c)
    n_q = len(q)
    keys = list(range(n_c)) if key_channels is None else list(key_channels)
    # per hypothesis (Q, K, C): level x0, rate x1 and the covariance p00, p01, p11
    data = np.where(np.isfinite(data), data, _BEAM_MARGIN)
    diffuse = 1e8 * np.nanmax(np.where(np.isfinite(r), r, np.nan), axis=(0, 1))  # (C,)
    diffuse = np.where(np.isfinite(diffuse), diffuse, 1.0)
    first = np.isfinite(y[0]) & np.isfinite(r[0])  # a missing first sample: a diffuse level
    x0 = np.broadcast_to(np.where(first, y[0], 0.0)[None], (n_q, n_s, n_c)).copy()
    x1 = np.zeros_like(x0)
    p00 = np.broadcast_to(np.where(first, r[0], diffuse)[None], (n_q, n_s, n_c)).copy()
    p01 = np.zeros_like(x0)
    p11 = np.broadcast_to(diffuse, x0.shape).copy()  # diffuse rate
    cost = np.broadcast_to(data[0][None], (n_q, n_s)).astype(float).copy()
    back, states = [], [np.broadcast_to(np.arange(n_s), (n_q, n_s)).copy()]
    qa = np.arange(n_q)[:, None]
    qc = q[:, None, :]
    jumps = math.isfinite(jump_cost)
    rate_key = keys[0]
    if jumps and 0 not in keys:
        # a jumped and a smooth hypothesis in one state differ in the first channel's level
        keys = [0, *keys]
    last = np.zeros(n_t, dtype=np.int64)  # the step each step's stretch starts at
    if restarts is not None:
        last = np.maximum.accumulate(np.where(np.asarray(restarts, dtype=bool), np.arange(n_t), 0))
    first_channel = np.arange(n_c) == 0
    for t in range(1, n_t):
        g = frame[t] - frame[t - 1]
        n_par = x0.shape[1]
        if last[t] == t:
            p00 = p00 + np.where(first_channel, diffuse, 0.0)
            p11 = p11 + np.where(first_channel, diffuse, 0.0)
        # the first two samples of a stretch only set its level and rate
        charged = np.where(first_channel, t >= last[t] + 2, True)
        if jumps and t >= 2:
            # each hypothesis also as its copy whose first channel's level jumps
            x0, x1, p01, p11 = (np.concatenate([v, v], axis=1) for v in (x0, x1, p01, p11))
            p00 = np.concatenate([p00, p00 + np.where(first_channel, jump_var, 0.0)],
                                 axis=1)
            cost = np.concatenate([cost, cost + jump_cost], axis=1)
        a00 = p00 + 2 * g * p01 + g * g * p11 + qc * g**3 / 3.0
        a01 = p01 + g * p11 + qc * g**2 / 2.0
        a11 = p11 + qc * g
        rt = r[t][None, None]  # children (Q, K, S, C)
        innov = y[t][None, None] - (x0 + g * x1)[:, :, None]
        ok = np.isfinite(innov) & np.isfinite(rt)
        s = np.where(ok, a00[:, :, None] + rt, 1.0)
        innov = np.where(ok, innov, 0.0)
        z2 = innov**2 / s
        step = np.broadcast_to(data[t][None, None], s.shape[:3])
        if t >= 2:  # the first two samples only set the level and the rate
            # a sample beyond _OUTLIER_Z of its prediction costs no more than there and
            # leaves the trend alone: a step or a glitch is not followed by a wrong state
            step = step + np.sum(np.where(ok & charged, 0.5 * (
                np.log(s / np.where(ok, rt, 1.0)) + np.minimum(z2, _OUTLIER_Z**2)), 0.0),
                axis=-1)
            ok &= (z2 <= _OUTLIER_Z**2) | ~charged
        total = (cost[..., None] + step).reshape(n_q, -1)
        g0 = np.where(ok, a00[:, :, None] / s, 0.0)
        g1 = np.where(ok, a01[:, :, None] / s, 0.0)
        shape = (n_q, -1, n_c)
        lev = ((x0 + g * x1)[:, :, None] + g0 * innov).reshape(shape)
        rate = (x1[:, :, None] + g1 * innov).reshape(shape)
        n00 = (a00[:, :, None] * (1.0 - g0)).reshape(shape)
        n01 = (a01[:, :, None] * (1.0 - g0)).reshape(shape)
        n11 = (a11[:, :, None] - g1 * a01[:, :, None]).reshape(shape)
        # merge children in the same state with nearly the same levels: their futures agree
        n_child = total.shape[1]
        key = np.broadcast_to(np.arange(n_child) % n_s, (n_q, n_child)).astype(np.int64)
        for c in keys:
            key = key * 1_000_003 + _bins(lev[..., c], n00[..., c], merge)
        key = key * 1_000_003 + _bins(rate[..., rate_key], n11[..., rate_key], merge)
        order = np.lexsort((total.ravel(), key.ravel(), np.repeat(np.arange(n_q), n_child)))
        qs, ks = order // n_child, key.ravel()[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = (qs[1:] != qs[:-1]) | (ks[1:] != ks[:-1])
        kept = order[first]
        # and none so far behind its search's best that no later evidence brings it back
        kept = kept[total.ravel()[kept] <= total.min(axis=1)[kept // n_child] + _BEAM_MARGIN]
        # the cheapest ``width`` of the merged children of each search
        kq, kc = kept // n_child, kept % n_child
        rank = np.lexsort((total[kq, kc], kq))
        kq, kc = kq[rank], kc[rank]
        start = np.searchsorted(kq, np.arange(n_q))
        count = np.diff(np.append(start, len(kq)))
        # as many hypotheses as the widest search has distinct ones (a clear clip keeps few);
        # a search with fewer repeats its last
        n_keep = int(min(width, count.max()))
        pick = start[:, None] + np.minimum(np.arange(n_keep)[None], count[:, None] - 1)
        keep = kc[pick]
        x0, x1 = lev[qa, keep], rate[qa, keep]
        p00, p01, p11 = n00[qa, keep], n01[qa, keep], n11[qa, keep]
        cost = total[qa, keep]
        if paths:
            back.append((keep // n_s % n_par).astype(np.int32))
            states.append((keep % n_s).astype(np.int32))
    best = np.argmin(cost, axis=1)
    h, qv = best, np.arange(n_q)
    if not paths:
        return None, cost[qv, best]
    path = np.empty((n_q, n_t), dtype=np.int64)
    for t in range(n_t - 1, -1, -1):
        path[:, t] = states[t][qv, h]
        if t > 0:
            h = back[t - 1][qv, h]
    return path, cost[qv, best]


def _bins(value: NDArray, var: NDArray, merge: float) -> NDArray[np.int64]:
    """Bin numbers (Q, N) of values (Q, N) in cells of ``merge`` times each search's typical
    posterior standard deviation (hashed by the caller; bounded so that they stay integers)."""
    # the geometric mean: as robust as a median here and far cheaper; NaN (a channel without
    # samples) gives any bins
    with np.errstate(divide="ignore", invalid="ignore"):
        cell = merge * np.exp(0.5 * np.mean(np.log(var), axis=1, keepdims=True))
        cell = np.where(np.isfinite(cell) & (cell > 0), cell, 1.0)
        bins = np.floor(value / cell)
    return np.clip(np.where(np.isfinite(bins), bins, 0.0), -1e9, 1e9).astype(np.int64)


def _trend_model(gap: float, order: int) -> tuple[NDArray, NDArray]:
    """Transition (order, order) and process noise per unit q (order, order) over ``gap``
    frames of a local polynomial trend whose highest derivative wanders as white noise (order
    2: level and rate, the local linear trend)."""
    m = order
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    fact = np.array([math.factorial(n) for n in range(2 * m)], dtype=float)
    step = np.where(j >= i, float(gap) ** np.maximum(j - i, 0) / fact[np.abs(j - i)], 0.0)
    power = 2 * m - 1 - i - j
    noise = float(gap) ** power / (fact[m - 1 - i] * fact[m - 1 - j] * power)
    return step, noise


def _rts(frame: NDArray, y: NDArray, r: NDArray, q: NDArray, *, smooth: bool = True,
         order: int = 2, breaks: NDArray | None = None, terms: bool = False):
    """Kalman filter of a local polynomial trend (:func:`_trend_model`; order 2: level and
    rate) for each process noise in ``q`` (Q,) at once: with ``smooth``, the
    Rauch-Tung-Striebel smoothed level's mean and variance (Q, T); else the log-likelihood
    (Q,) of the samples from frame index ``start + order`` on, ``start`` the first sample's or
    the last break's (the first ``order`` only set the state; r = inf: no sample), or with
    ``terms`` each sample's share of it (Q, T). ``breaks`` (T,) or, for the likelihood, (Q, T)
    bool: the trend restarts, diffuse, before those samples (:func:`trend_breaks`); (Q, T)
    rows are hypotheses of their own (q repeated). With ``smooth``, y may be (T, B) for
    B series under one process noise (Q = 1): the means are then (B, T)."""
    n, nq, m = len(y), len(q), order
    nb = y.shape[1] if y.ndim == 2 else nq
    if smooth:  # the filter's states, kept for the backward pass only (T x Q x m x m)
        xs, ps = np.zeros((n, nb, m)), np.zeros((n, nq, m, m))
        xp_all, pp_all = np.zeros((n, nb, m)), np.zeros((n, nq, m, m))
    first = int(np.argmax(np.isfinite(r)))
    x = np.zeros((nb, m))
    x[:, 0] = y[first]
    diffuse = np.eye(m) * 1e8 * max(r[first], 1e-12)
    p = np.tile(diffuse, (nq, 1, 1))
    restart = np.broadcast_to(np.zeros(n, dtype=bool) if breaks is None else
                              np.asarray(breaks, dtype=bool), (nq, n))
    # frame index of each sample's stretch's start (per row): the samples up to ``m`` past
    # it only set the state
    start = np.maximum.accumulate(np.where(restart | (np.arange(n) == first), np.arange(n), 0),
                                  axis=1)
    anew = restart.any(axis=0)
    loglike = np.zeros((nq, n))
    qm1 = q[:, None, None]
    gaps = np.diff(frame, prepend=frame[0])
    models = {g: _trend_model(g, m) for g in np.unique(gaps)}
    for t in range(n):
        if t > 0:
            step, noise = models[gaps[t]]
            x = x @ step.T
            p = step @ p @ step.T + qm1 * noise
            if anew[t]:
                p = p + restart[:, t, None, None] * diffuse
        if smooth:
            xp_all[t], pp_all[t] = x, p
        if np.isfinite(r[t]):
            s = p[:, 0, 0] + r[t]
            innov = y[t] - x[:, 0]
            if not smooth and t >= first:
                loglike[:, t] = np.where(t >= start[:, t] + m,
                                         -0.5 * (np.log(s) + innov**2 / s), 0.0)
            gain = p[:, :, 0] / s[:, None]
            x = x + gain * innov[:, None]
            p = p - gain[:, :, None] * p[:, None, 0, :]
        if smooth:
            xs[t], ps[t] = x, p
    if not smooth:
        return loglike if terms else loglike.sum(axis=1)
    for t in range(n - 2, -1, -1):
        step = models[gaps[t + 1]][0]
        c = ps[t] @ step.T @ np.linalg.inv(pp_all[t + 1])
        xs[t] = xs[t] + (c @ (xs[t + 1] - xp_all[t + 1])[..., None])[..., 0]
        ps[t] = ps[t] + c @ (ps[t + 1] - pp_all[t + 1]) @ np.swapaxes(c, 1, 2)
    return xs[:, :, 0].T, ps[:, :, 0, 0].T
