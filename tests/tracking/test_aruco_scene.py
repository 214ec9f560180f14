"""A small, independent renderer of ArUco tiles for the tracking tests (not the package's).

Hinged pairs of square tiles, each carrying one marker, projected through a pinhole camera
(optionally with lens distortion) by supersampled warps; the camera's blur and noise come from
slowkinks.render.sensor. Everything the tests vary lives in the arguments: focal length, view
angle, marker size, psi, lighting, blur, noise, seed.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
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
    o = int(round(side_px * (tile_scale - 1) / 2))  # the marker exactly centred
    tile = np.full((side_px + 2 * o, side_px + 2 * o), 255, np.uint8)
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
        tile_mm = marker_mm * t_px / side  # the template's own scale, not the nominal one
        to_plane = np.array([[tile_mm / t_px, 0, tile_mm / t_px / 2 - tile_mm / 2],
                             [0, -tile_mm / t_px, tile_mm / 2 - tile_mm / t_px / 2],
                             [0, 0, 1]])
        h = to_ss @ k @ np.column_stack([rot[:, 0], rot[:, 1], centre]) @ to_plane
        ink = black + (white - black) * template
        mask = cv2.warpPerspective(np.ones_like(template), h, (cw * s, ch * s),
                                   flags=cv2.INTER_LINEAR)
        warped = cv2.warpPerspective(ink, h, (cw * s, ch * s), flags=cv2.INTER_LINEAR)
        canvas = canvas * (1 - mask) + warped  # warped ink is already weighted by coverage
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


def test_rendered_ink_has_the_marker_area_and_centroid():
    """The renderer's own check, independent of any detector: on a frontal view the ink of a
    marker (darkness below the tile's white) integrates to its projected area and has its
    projected centroid, to about a hundredth of a pixel."""
    k = np.array([[1400.0, 0, 320], [0, 1400.0, 240], [0, 0, 1]])
    marker_mm, white, black = 12.0, 215.0, 30.0
    rot = np.diag([1.0, -1.0, -1.0])  # frontal: marker z towards the camera
    centre = np.array([0.37, -0.21, 180.0])
    image = draw_tiles((640, 480), k, [(rot, centre)], marker_mm, ids=(3,), white=white,
                       black=black, background=white).astype(float)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY))
    bits = cv2.aruco.generateImageMarker(dictionary, 3, 6, borderBits=1) < 128  # ink cells
    side_px = 1400.0 * marker_mm / centre[2]
    cell = side_px / 6
    ink = (white - image) / (white - black)
    assert ink.sum() == pytest.approx(bits.sum() * cell**2, rel=2e-4)
    yy, xx = np.mgrid[0:480, 0:640]
    corner = marker_corners((rot, centre), k, marker_mm)[0]  # top-left
    rows, cols = np.nonzero(bits)
    truth = corner + cell * (np.column_stack([cols, rows]).mean(axis=0) + 0.5)
    got = np.array([(ink * xx).sum(), (ink * yy).sum()]) / ink.sum()
    np.testing.assert_allclose(got, truth, atol=0.01)
