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
    "psi_gradient", "viterbi",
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
