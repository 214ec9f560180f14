"""A unit cell seen through a pinhole camera: rigid tiles carrying ArUco markers, hinged in pairs.

Geometry. The assembly frame A has x to the right, y up and z out of the flat assembly towards
the camera (OpenCV's marker frame). Pair k's two tiles sit side by side on row k (pair 1 on top),
tile a on the left, tile b on the right, hinged along a line parallel to y. A fold psi turns
tile a by -psi/2 and tile b by +psi/2 about their hinge edges, so for psi > 0 the outer edges
move away from the camera: a ridge towards the camera, and DESIGN section 4's
``psi = sign((n_b - n_a) . (c_b - c_a)) arccos(n_a . n_b)`` gives back +psi.

Rendering. Each tile is a texture (white plate, marker from ``cv2.aruco.generateImageMarker``,
one texel block per marker bit) warped by ``cv2.warpPerspective`` with nearest-neighbour
sampling onto a supersampled patch of the frame (exact point samples of the piecewise-constant
tile), then box-filtered down (``INTER_AREA``): supersampling anti-aliasing of every edge.

The plain-argument entry points for tests are :func:`camera_pose`, :func:`pair_tile_poses`,
:func:`marker_tile` and :func:`draw_cell_frame`::

    K = np.array([[6000.0, 0, 960], [0, 6000.0, 540], [0, 0, 1]])     # a long lens
    R, t = camera_pose(distance_mm=720.0, tilt_deg=40.0)
    tiles = [marker_tile(cv2.aruco.DICT_4X4_50, i, 12.0) for i in range(4)]
    poses = pair_tile_poses([20.0, -12.0], tiles[0].side_mm, R, t)     # psi per pair, deg
    image = draw_cell_frame(K, zip(tiles, poses), size=(1920, 1080))  # leave out a tile to hide it
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slowkinks.render.sensor import expose

TILE_LEVEL = 232.0
INK_LEVEL = 22.0
_TEXELS_PER_BIT = 4
_BORDER = 0.5  # white margin around the marker, in marker sides (a tile is twice the marker)
HINGE_GAP = 0.04  # gap between the two tiles of a pair, in tile sides
ROW_GAP = 0.35  # gap between pairs, in tile sides
SUPERSAMPLE = 4
PASSES = 8


@dataclass(frozen=True)
class MarkerTile:
    """A square tile with an ArUco marker centred on it.

    ``texture`` (T, T) float32 grey levels (whole numbers 0..255), row 0 at the marker's top;
    ``side_mm`` the tile's side; ``marker_mm`` the side of the marker's black square.
    """

    marker_id: int
    texture: NDArray[np.float32]
    side_mm: float
    marker_mm: float


@dataclass(frozen=True)
class TilePose:
    """A tile's pose: ``R`` (3, 3) maps tile (marker) coordinates to camera coordinates, ``t`` (3,)
    is the tile centre in camera coordinates, mm. The marker's normal is ``R[:, 2]``."""

    R: NDArray[np.float64]
    t: NDArray[np.float64]

    @property
    def normal(self) -> NDArray[np.float64]:
        return self.R[:, 2]


def marker_tile(dictionary_id: int, marker_id: int, marker_mm: float) -> MarkerTile:
    """The tile of marker ``marker_id`` of the predefined dictionary ``dictionary_id``."""
    dictionary = cv2.aruco.getPredefinedDictionary(dictionary_id)
    bits = dictionary.markerSize + 2
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, bits)  # one pixel per bit
    marker = np.kron(marker, np.ones((_TEXELS_PER_BIT, _TEXELS_PER_BIT), np.uint8))
    m = marker.shape[0]
    border = round(_BORDER * m)
    texture = np.full((m + 2 * border, m + 2 * border), TILE_LEVEL, np.float32)
    texture[border:border + m, border:border + m] = np.where(marker > 127, TILE_LEVEL, INK_LEVEL)
    return MarkerTile(marker_id, texture, marker_mm * texture.shape[0] / m, marker_mm)


def _rotation(axis: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    rvec = np.asarray(axis, dtype=float) / np.linalg.norm(axis) * angle_rad
    return cv2.Rodrigues(rvec)[0]


def camera_pose(distance_mm: float, tilt_deg: float = 0.0, azimuth_deg: float = 0.0,
                roll_deg: float = 0.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pose (R_CA, t_CA) of the assembly frame A in camera coordinates.

    The flat assembly's centre sits on the optical axis at ``distance_mm``; its normal makes the
    angle ``tilt_deg`` with the optical axis, tilted about the in-plane axis at ``azimuth_deg``
    from A's y axis (0: about the hinge direction, so one tile of a pair comes nearer); ``roll_deg``
    turns the assembly about its own normal.
    """
    az = math.radians(azimuth_deg)
    flip = np.diag([1.0, -1.0, -1.0])  # A: y up, z to the camera; camera: y down, z forward
    tilt = _rotation([-math.sin(az), math.cos(az), 0.0], math.radians(tilt_deg))
    roll = _rotation([0.0, 0.0, 1.0], math.radians(roll_deg))
    return flip @ tilt @ roll, np.array([0.0, 0.0, float(distance_mm)])


def pair_tile_poses(psi_deg: Sequence[float], tile_mm: float, R_ca: NDArray, t_ca: NDArray
                    ) -> list[TilePose]:
    """Poses of the 2 * len(psi_deg) tiles [pair 1 a, pair 1 b, pair 2 a, ...] in camera coords.

    ``psi_deg`` is each pair's fold per DESIGN section 4 (positive: ridge towards the camera);
    (R_ca, t_ca) is the assembly pose from :func:`camera_pose`.
    """
    n = len(psi_deg)
    pitch_y = tile_mm * (1.0 + ROW_GAP)
    half_gap = 0.5 * HINGE_GAP * tile_mm
    poses = []
    for k, psi in enumerate(psi_deg):
        y = ((n - 1) / 2 - k) * pitch_y
        for side in (-1.0, 1.0):  # tile a on the left, tile b on the right
            turn = _rotation([0.0, 1.0, 0.0], side * math.radians(psi) / 2)
            hinge = np.array([side * half_gap, y, 0.0])
            centre = hinge + turn @ np.array([side * tile_mm / 2, 0.0, 0.0])
            poses.append(TilePose(R_ca @ turn, R_ca @ centre + t_ca))
    return poses


def pair_psi_deg(pose_a: TilePose, pose_b: TilePose) -> float:
    """DESIGN section 4's psi of two tile poses, degrees."""
    n_a, n_b = pose_a.normal, pose_b.normal
    angle = math.degrees(math.acos(float(np.clip(n_a @ n_b, -1.0, 1.0))))
    return math.copysign(angle, float((n_b - n_a) @ (pose_b.t - pose_a.t)))


def marker_corners_3d(pose: TilePose, marker_mm: float) -> NDArray[np.float64]:
    """The marker's corners (4, 3) in camera coordinates, ArUco order (top-left, top-right,
    bottom-right, bottom-left), i.e. the object points of SOLVEPNP_IPPE_SQUARE."""
    s = marker_mm / 2
    local = np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])
    return local @ pose.R.T + pose.t


def project(camera_matrix: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Pinhole projection (no distortion) of camera-frame points (..., 3) to px (..., 2)."""
    p = np.asarray(points, dtype=float) @ np.asarray(camera_matrix, dtype=float).T
    return p[..., :2] / p[..., 2:3]


def cell_background(size: tuple[int, int], *, seed: int = 0) -> NDArray[np.float32]:
    """A dark textured mat under the tiles, with an illumination gradient (grey levels)."""
    from slowkinks.render.sensor import illumination, textured_background

    rng = np.random.default_rng(seed)
    return textured_background(size, rng, level=60.0, contrast=9.0) * illumination(size, rng)


def _draw_tile(frame: NDArray[np.float32], camera_matrix: NDArray, tile: MarkerTile,
               pose: TilePose, supersample: int, passes: int) -> None:
    side = tile.side_mm / 2
    corners = np.array([[-side, side, 0.0], [side, side, 0.0], [side, -side, 0.0],
                        [-side, -side, 0.0]]) @ pose.R.T + pose.t
    if np.any(corners[:, 2] <= 0) or pose.normal @ pose.t >= 0:  # behind the camera / back face
        return
    img = project(camera_matrix, corners)
    height, width = frame.shape
    x0 = max(int(math.floor(img[:, 0].min())) - 1, 0)
    y0 = max(int(math.floor(img[:, 1].min())) - 1, 0)
    x1 = min(int(math.ceil(img[:, 0].max())) + 2, width)
    y1 = min(int(math.ceil(img[:, 1].max())) + 2, height)
    if x1 <= x0 or y1 <= y0:
        return
    n = tile.texture.shape[0]
    # texel (u, v) covers [u - 0.5, u + 0.5]; tile edges are at -0.5 and n - 0.5
    tex = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
    s = supersample
    if s * s * passes > 255:
        raise ValueError(f"supersample**2 * passes must stay below 256, got {s * s * passes}")
    to_image = cv2.getPerspectiveTransform(tex.astype(np.float32), img.astype(np.float32))
    shape = ((y1 - y0) * s, (x1 - x0) * s)
    # one warp per pass carries both the grey level and the coverage: code = 1 + 256 level is
    # 0 off the tile, and a pixel's sum of codes over its n <= 255 samples is n_on + 256 sum(level)
    codes = (1 + 256 * tile.texture.astype(np.uint16)).astype(np.uint16)
    total = np.zeros(shape, np.float64)
    for p in range(passes):
        # pass p samples at x0 - 0.5 + (j + 0.5) / s + d: the passes' offsets d along the diagonal
        # give distinct x and y sample positions (n-rooks), so an axis-aligned edge is resolved
        # to 1 / (s passes) px rather than 1 / s
        d = ((p + 0.5) / passes - 0.5) / s
        to_ss = np.array([[s, 0.0, s * (0.5 - x0 - d) - 0.5], [0.0, s, s * (0.5 - y0 - d) - 0.5],
                          [0.0, 0.0, 1.0]])
        sample = cv2.warpPerspective(codes, to_ss @ to_image, (shape[1], shape[0]),
                                     flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                     borderValue=0)
        cv2.accumulate(sample, total)
    n = s * s * passes
    sums = np.rint(cv2.resize(total, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA) * (s * s))
    covered = np.mod(sums, 256.0)
    alpha = (covered / n).astype(np.float32)
    colour = ((sums - covered) / (256.0 * n)).astype(np.float32)
    region = frame[y0:y1, x0:x1]
    region *= 1.0 - alpha
    region += colour


@functools.lru_cache(maxsize=4)
def _distortion_maps(camera_matrix: tuple, distortion: tuple, size: tuple[int, int]
                     ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """For each pixel of the distorted image, where it lies in the ideal pinhole image."""
    k = np.array(camera_matrix, dtype=float).reshape(3, 3)
    width, height = size
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    pts = np.stack([x.ravel(), y.ravel()], axis=1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(pts, k, np.array(distortion), P=k,
                                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40,
                                          1e-9)).reshape(height, width, 2)
    return ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32)


def draw_cell_frame(camera_matrix: ArrayLike, tiles: Iterable[tuple[MarkerTile, TilePose]], *,
                    size: tuple[int, int], background: NDArray[np.float32] | None = None,
                    distortion: ArrayLike | None = None, blur: float = 0.0, noise: float = 0.0,
                    gain: float = 1.0, seed: int = 0, supersample: int = SUPERSAMPLE,
                    passes: int = PASSES) -> NDArray[np.uint8]:
    """One grey frame (height, width) uint8 of tiles seen by a pinhole camera.

    camera_matrix (3, 3) px; tiles: (MarkerTile, TilePose) pairs (any number; leave one out to
    hide a marker); size (width, height); background from :func:`cell_background` (made from
    ``seed`` when None); distortion: OpenCV coefficients applied to the ideal image (None: none);
    blur, noise, gain as in :func:`slowkinks.render.sensor.expose`.
    """
    ideal = render_cell_ideal(camera_matrix, tiles, size=size, background=background,
                              distortion=distortion, seed=seed, supersample=supersample,
                              passes=passes)
    return expose(ideal * np.float32(gain), blur=blur, noise=noise,
                  rng=np.random.default_rng(seed + 1))


def render_cell_ideal(camera_matrix: ArrayLike, tiles: Iterable[tuple[MarkerTile, TilePose]], *,
                      size: tuple[int, int], background: NDArray[np.float32] | None = None,
                      distortion: ArrayLike | None = None, seed: int = 0,
                      supersample: int = SUPERSAMPLE, passes: int = PASSES
                      ) -> NDArray[np.float32]:
    """The noise-free float image of :func:`draw_cell_frame` (grey levels, before the sensor)."""
    k = np.asarray(camera_matrix, dtype=float)
    frame = (cell_background(size, seed=seed) if background is None else background).copy()
    # painter's order: the farthest tile first
    for tile, pose in sorted(tiles, key=lambda tp: -float(np.linalg.norm(tp[1].t))):
        _draw_tile(frame, k, tile, pose, supersample, passes)
    if distortion is not None and np.any(np.asarray(distortion, dtype=float) != 0):
        map_x, map_y = _distortion_maps(tuple(k.ravel()), tuple(np.asarray(distortion, float)),
                                        tuple(size))
        frame = cv2.remap(frame, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return frame
