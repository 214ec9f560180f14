"""Pose geometry of square markers: both IPPE solutions, their uncertainty, psi, and the
choice between ambiguous solutions over a whole series (Viterbi).

Conventions (OpenCV's): a marker's frame has x to the right, y up and z out of the printed face
(towards a camera that sees it); its corners are ordered top-left, top-right, bottom-right,
bottom-left. Camera coordinates: x right, y down, z along the optical axis. Lengths in mm,
angles in radians unless a name ends in ``_deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "MarkerPose", "square_points", "pose_candidates", "psi_deg",
    "psi_gradient", "viterbi", "line_pose_candidates",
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


def _rodrigues(rvec: NDArray) -> NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3)."""
    theta = np.linalg.norm(rvec, axis=-1)[..., None, None]
    safe = np.where(theta < 1e-12, 1.0, theta)
    kx, ky, kz = np.moveaxis(rvec / safe[..., 0], -1, 0)
    zero = np.zeros_like(kx)
    k = np.stack([np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1),
                  np.stack([-ky, kx, zero], -1)], -2)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def _line_residuals(params: NDArray, points: NDArray, lines: NDArray, k: NDArray) -> NDArray:
    """Signed distances (..., M) px of image points (..., M, 2) from the images of marker-plane
    lines (..., M, 3) (``a x + b y + c = 0``, mm) under poses ``params`` (..., 6) (rvec, tvec)."""
    rot = _rodrigues(params[..., :3])
    h = k @ np.stack([rot[..., :, 0], rot[..., :, 1], params[..., 3:]], axis=-1)
    image_lines = np.einsum("...ji,...mj->...mi", np.linalg.inv(h), lines)
    norm = np.linalg.norm(image_lines[..., :2], axis=-1)
    return (np.sum(image_lines[..., :2] * points, axis=-1) + image_lines[..., 2]) / norm


def line_pose_candidates(corners_px: NDArray, points: NDArray, lines: NDArray,
                         weight: NDArray, cluster: NDArray, camera_matrix: NDArray,
                         marker_mm: float, *, corner_cov: NDArray | None = None,
                         iterations: int = 4) -> list[MarkerPose]:
    """Both poses of one marker fitted to sub-pixel edge points on known lines of its face.

    corners_px (4, 2) undistorted corners (for the IPPE starting poses and ``sse_px2``);
    points (M, 2) undistorted px, each on the image of the marker-plane line ``lines`` (M, 3)
    (``a x + b y + c = 0`` in the marker's frame, mm: its outer sides and the boundaries
    between its black and white cells); weight (M,) 0 or 1; cluster (M,) the segment each
    point was sampled on. Each IPPE solution is polished by Gauss-Newton on the point-to-line
    distances, so the two planar-ambiguity solutions become the two minima of the cost of all
    the edges. The noise per point is the better solution's residual variance, scaled up
    where the residuals are correlated within segments (an edge that compression has moved
    moves all its points together): the covariances are in absolute terms, ``chi2`` is each
    solution's excess cost over the better one in units of that noise (0 for the better), and
    ``sse_px2`` the squared residual of the pose's projected corners against ``corners_px``.
    Sorted by ``chi2``.
    """
    k = np.asarray(camera_matrix, dtype=np.float64)
    starts = pose_candidates(corners_px, k, marker_mm, corner_cov=corner_cov)
    use = np.asarray(weight) > 0
    pts, lns = np.asarray(points)[use], np.asarray(lines)[use]
    _, groups = np.unique(np.asarray(cluster)[use], return_inverse=True)
    params = np.array([np.concatenate([s.rvec, s.tvec]) for s in starts])
    step = np.array([1e-6] * 3 + [1e-4] * 3)
    probes = np.vstack([np.zeros(6), np.diag(step)])[None]

    def linearise(p):
        res = _line_residuals(p[:, None, :] + probes, pts, lns, k)  # (S, 7, M)
        return res[:, 0], (res[:, 1:] - res[:, :1]) / step[None, :, None]  # (S, M), (S, 6, M)

    for _ in range(iterations):
        r0, jac = linearise(params)
        jtj = jac @ np.swapaxes(jac, 1, 2)
        delta = np.linalg.solve(jtj + 1e-9 * np.eye(6), -(jac @ r0[..., None]))[..., 0]
        params = params + delta
        if np.abs(delta[:, :3]).max() < 1e-8:
            break
    r0, jac = linearise(params)
    sse = np.sum(r0**2, axis=1)
    best = int(np.argmin(sse))
    s2 = max(float(sse[best]) / max(len(pts) - 6, 1), 1e-8)
    bread = np.linalg.pinv(jac @ np.swapaxes(jac, 1, 2))  # (S, 6, 6)
    # clustered (sandwich) covariance of the better solution against the iid one: how much
    # the segments' shared errors inflate the noise
    score = np.zeros((groups.max() + 1, 6))
    np.add.at(score, groups, (jac[best] * r0[best]).T)
    n_g = len(score)
    clustered = bread[best] @ (score.T @ score) @ bread[best] * n_g / max(n_g - 6, 1)
    inflate = max(np.trace(clustered) / max(s2 * np.trace(bread[best]), 1e-300), 1.0)
    noise = s2 * inflate
    obj = square_points(marker_mm)
    out = []
    for s in range(len(params)):
        rvec, tvec = params[s, :3].copy(), params[s, 3:].copy()
        proj, _ = cv2.projectPoints(obj, rvec, tvec, k, None)
        corner_sse = float(np.sum((proj.reshape(4, 2) - corners_px) ** 2))
        normal, jn = _normal_and_jacobian(rvec.reshape(3, 1))
        cov = noise * bread[s]
        out.append(MarkerPose(rvec, tvec, normal, corner_sse, starts[s].chi2,
                              jn @ cov[:3, :3] @ jn.T, cov[3:, 3:]))
    out.sort(key=lambda p: p.sse_px2)
    return out


def smooth_series(frame: NDArray, y: NDArray, sd: NDArray, *, q: float | None = None,
                  rounds: int = 3) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Posterior mean and standard deviation (T,) of a smooth series from noisy samples.

    frame (T,) ascending frame numbers; y (T,) samples with standard errors sd (T,) (NaN or inf
    where a sample says nothing). The prior is a local linear trend whose rate wanders as
    white noise (a cubic smoothing spline, in effect) of strength ``q`` (units of y^2 per
    frame^3), given or chosen by the marginal likelihood of the samples over a grid of 2 per
    octave; a
    Rauch-Tung-Striebel pass then gives every frame the evidence of its neighbours, so that
    frames the data alone cannot pin down (tiles face-on to a long lens) follow the trend
    through them. Samples more than 3 standard deviations of their residual off the posterior are
    down-weighted (their variance scaled up to match) and the fit repeated. Returns the mean,
    the standard deviation and q.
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
    grid = scale * 2.0 ** np.arange(-40.0, 16.5, 0.5)
    fixed = q
    for _ in range(rounds):
        if fixed is None:
            q = float(grid[int(np.argmax(_rts(frame, y, r, grid, smooth=False)))])
        mean, var = _rts(frame, y, r, np.array([q]))
        # the residual's own variance (r less the posterior's): a lone sample that the
        # posterior follows only because it says so still stands out
        z2 = (y - mean[0]) ** 2 / np.maximum(r - var[0], 1e-3 * r)
        heavy = ok & (z2 > 9.0)
        if not heavy.any():
            break
        r = np.where(heavy, r * z2 / 9.0, r)
    mean, var = _rts(frame, y, r, np.array([q]))
    return mean[0], np.sqrt(var[0]), q


def _rts(frame: NDArray, y: NDArray, r: NDArray, q: NDArray, *, smooth: bool = True):
    """Kalman filter of a local linear trend (level, rate) for each process noise in ``q``
    (Q,) at once: with ``smooth``, the Rauch-Tung-Striebel smoothed level's mean and variance
    (Q, T); else the log-likelihood (Q,) of the samples (r = inf: no sample)."""
    n, nq = len(y), len(q)
    xs, ps = np.zeros((n, nq, 2)), np.zeros((n, nq, 2, 2))
    xp_all, pp_all = np.zeros((n, nq, 2)), np.zeros((n, nq, 2, 2))
    first = int(np.argmax(np.isfinite(r)))
    x = np.tile([y[first], 0.0], (nq, 1))
    p = np.tile(np.diag([1e8 * max(r[first], 1e-12), 1e8 * max(r[first], 1e-12)]), (nq, 1, 1))
    loglike = np.zeros(nq)
    qm1 = q[:, None, None]
    gaps = np.diff(frame, prepend=frame[0])
    for t in range(n):
        g = gaps[t]
        if t > 0:
            x = np.stack([x[:, 0] + g * x[:, 1], x[:, 1]], axis=1)
            p00 = p[:, 0, 0] + 2 * g * p[:, 0, 1] + g * g * p[:, 1, 1]
            p01 = p[:, 0, 1] + g * p[:, 1, 1]
            p = np.stack([np.stack([p00, p01], -1), np.stack([p01, p[:, 1, 1]], -1)], 1)
            p = p + qm1 * np.array([[g**3 / 3.0, g**2 / 2.0], [g**2 / 2.0, g]])
        xp_all[t], pp_all[t] = x, p
        if np.isfinite(r[t]):
            s = p[:, 0, 0] + r[t]
            innov = y[t] - x[:, 0]
            if t > first + 1:  # the first two samples only set the level and the rate
                loglike -= 0.5 * (np.log(s) + innov**2 / s)
            gain = p[:, :, 0] / s[:, None]
            x = x + gain * innov[:, None]
            p = p - gain[:, :, None] * p[:, None, 0, :]
        xs[t], ps[t] = x, p
    if not smooth:
        return loglike
    for t in range(n - 2, -1, -1):
        g = gaps[t + 1]
        fm = np.array([[1.0, g], [0.0, 1.0]])
        c = ps[t] @ fm.T @ np.linalg.inv(pp_all[t + 1])
        xs[t] = xs[t] + np.einsum("qij,qj->qi", c, xs[t + 1] - xp_all[t + 1])
        ps[t] = ps[t] + c @ (ps[t + 1] - pp_all[t + 1]) @ np.swapaxes(c, 1, 2)
    return xs[:, :, 0].T, ps[:, :, 0, 0].T
