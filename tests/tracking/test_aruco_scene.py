"""A small, independent renderer of ArUco tiles for the tracking tests (not the package's).

Hinged pairs of square tiles, each carrying one marker, projected through a pinhole camera
(optionally with lens distortion) by supersampled warps; the camera's blur and noise come from
slowkinks.render.sensor. Everything the tests vary lives in the arguments: focal length, view
angle, marker size, psi, lighting, blur, noise, seed.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from slowkinks.render.sensor import expose, illumination
from tracking.pose import square_points

DICTIONARY = "DICT_4X4_50"


def hinge_pair(psi_deg: float, *, offset_mm: float, view_deg: tuple[float, float, float],
               distance_mm: float, shift_mm=(0.0, 0.0)) -> list[tuple[NDArray, NDArray]]:
    """Camera poses (R, centre) of two tiles a, b hinged along the cell's y axis.

    The marker centres sit ``offset_mm`` from the hinge on either side; psi > 0 is a ridge
    towards the camera. ``view_deg`` rotates the cell (about camera x, y, z) before it is put
    ``distance_mm`` in front of the camera, shifted by ``shift_mm`` across the view.
    """
    h = np.radians(psi_deg) / 2
    ey = np.array([0.0, 1.0, 0.0])
    u_a, n_a = np.array([np.cos(h), 0, np.sin(h)]), np.array([-np.sin(h), 0, np.cos(h)])
    u_b, n_b = np.array([np.cos(h), 0, -np.sin(h)]), np.array([np.sin(h), 0, np.cos(h)])
    view = cv2.Rodrigues(np.radians(np.asarray(view_deg[:2] + (0.0,), float)))[0]
    spin = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(view_deg[2])]))[0]
    to_camera = spin @ view @ np.diag([1.0, -1.0, -1.0])  # cell z towards the camera
    origin = np.array([shift_mm[0], shift_mm[1], distance_mm])
    poses = []
    for u, n, c in ((u_a, n_a, -offset_mm * u_a), (u_b, n_b, offset_mm * u_b)):
        poses.append((to_camera @ np.column_stack([u, ey, n]), to_camera @ c + origin))
    return poses


def marker_corners(pose, camera_matrix, marker_mm, distortion=None) -> NDArray:
    rvec = cv2.Rodrigues(pose[0])[0]
    pts, _ = cv2.projectPoints(square_points(marker_mm), rvec, pose[1], camera_matrix,
                               None if distortion is None else np.asarray(distortion, float))
    return pts.reshape(4, 2)


def _tile_template(marker_id: int, side_px: int, tile_scale: float) -> NDArray[np.float32]:
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY))
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, side_px, borderBits=1)
    tile_px = int(round(side_px * tile_scale))
    tile = np.full((tile_px, tile_px), 255, np.uint8)
    o = (tile_px - side_px) // 2
    tile[o:o + side_px, o:o + side_px] = marker
    return tile.astype(np.float32) / 255.0


def draw_tiles(size: tuple[int, int], camera_matrix: NDArray, tiles: list, marker_mm: float, *,
               ids=(0, 1), distortion=None, tile_scale: float = 1.6, supersample: int = 4,
               white: float = 215.0, black: float = 30.0, background: float = 80.0,
               light: float = 0.0, blur: float = 0.0, noise: float = 0.0,
               rng: np.random.Generator | None = None) -> NDArray[np.uint8]:
    """Grey frame (h, w) of the tiles (list of (R, centre)) seen by the camera.

    Supersampled by ``supersample`` per axis inside the tiles' bounding box, then area-averaged;
    ``light`` is the strength of an illumination gradient; ``blur`` (px) and ``noise`` (grey
    levels) are applied by slowkinks.render.sensor.expose.
    """
    width, height = size
    k = np.asarray(camera_matrix, float)
    s = supersample
    tile_mm = marker_mm * tile_scale
    outlines = [marker_corners(p, k, tile_mm) for p in tiles]
    lo = np.floor(np.min(np.vstack(outlines), axis=0)).astype(int) - 3
    hi = np.ceil(np.max(np.vstack(outlines), axis=0)).astype(int) + 3
    lo, hi = np.maximum(lo, 0), np.minimum(hi, [width, height])
    cw, ch = hi - lo
    # pixel centres: final u <-> supersampled s*u + (s - 1)/2, crop shifted by lo
    to_ss = np.array([[s, 0, (s - 1) / 2 - s * lo[0]], [0, s, (s - 1) / 2 - s * lo[1]], [0, 0, 1]])
    canvas = np.full((ch * s, cw * s), background, np.float32)
    order = np.argsort([-p[1][2] for p in tiles])  # far tiles first
    for i in order:
        rot, centre = tiles[i]
        side = int(np.clip(np.max(np.ptp(marker_corners(tiles[i], k, marker_mm), axis=0)) * s,
                           60, 1200)) // 6 * 6
        template = _tile_template(ids[i], side, tile_scale)
        t_px = template.shape[0]
        to_plane = np.array([[tile_mm / t_px, 0, tile_mm / t_px / 2 - tile_mm / 2],
                             [0, -tile_mm / t_px, tile_mm / 2 - tile_mm / t_px / 2],
                             [0, 0, 1]])
        h = to_ss @ k @ np.column_stack([rot[:, 0], rot[:, 1], centre]) @ to_plane
        ink = black + (white - black) * template
        mask = cv2.warpPerspective(np.ones_like(template), h, (cw * s, ch * s),
                                   flags=cv2.INTER_LINEAR)
        warped = cv2.warpPerspective(ink, h, (cw * s, ch * s), flags=cv2.INTER_LINEAR)
        canvas = canvas * (1 - mask) + warped * mask
    crop = cv2.resize(canvas, (cw, ch), interpolation=cv2.INTER_AREA)
    image = np.full((height, width), background, np.float32)
    image[lo[1]:hi[1], lo[0]:hi[0]] = crop
    if distortion is not None and np.any(distortion):
        # each output (distorted) pixel samples the ideal image where the lens sends it
        grid = np.stack(np.meshgrid(np.arange(width), np.arange(height)), -1).astype(np.float32)
        ideal = cv2.undistortImagePoints(grid.reshape(-1, 1, 2), k, np.asarray(distortion, float))
        maps = ideal.reshape(height, width, 2)
        image = cv2.remap(image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
    if light > 0 and rng is not None:
        image = image * illumination(size, rng, strength=light)
    return expose(image, blur=blur, noise=noise, rng=rng)


def test_rendered_corners_are_where_the_camera_puts_them():
    """The renderer's own check: ArUco's refined corners on a clean, sharp frame agree with the
    projected truth to a few hundredths of a pixel."""
    k = np.array([[1400.0, 0, 320], [0, 1400.0, 240], [0, 0, 1]])
    tiles = hinge_pair(20.0, offset_mm=10.0, view_deg=(15.0, 25.0, 10.0), distance_mm=200.0)
    image = draw_tiles((640, 480), k, tiles, 12.0)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementMinAccuracy = 0.001
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY)), params)
    corners, found, _ = detector.detectMarkers(image)
    assert sorted(found.ravel().tolist()) == [0, 1]
    for c, i in zip(corners, found.ravel(), strict=True):
        err = c.reshape(4, 2) - marker_corners(tiles[i], k, 12.0)
        assert np.sqrt(np.mean(err**2)) < 0.05
