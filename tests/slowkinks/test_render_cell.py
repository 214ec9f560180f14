"""Cell renderer: psi's sign and size by an independent route, truth, clips, distortion."""

from __future__ import annotations

import json
import math
import textwrap

import cv2
import numpy as np
import pytest

from models.truss import roots
from slowkinks.render import cell as C
from slowkinks.render import prepare, render
from slowkinks.scene import SceneError, load_scene

DICT = cv2.aruco.DICT_4X4_50
MARKER_MM = 12.0
SIZE = (1280, 720)


def _k(f: float, size=SIZE) -> np.ndarray:
    return np.array([[f, 0.0, (size[0] - 1) / 2], [0.0, f, (size[1] - 1) / 2], [0.0, 0.0, 1.0]])


def _refine(image: np.ndarray, corners: np.ndarray, half: float = 3.0, step: float = 0.02):
    """Corners from straight lines fitted to the marker's four outer edges.

    Along each edge (away from its corners) the edge position is the area under the normalised
    intensity profile across it, which is exact for a box-filtered step of any slope; the lines
    are intersected pairwise. Independent of the renderer's geometry: it only reads pixels.
    """
    img = image.astype(np.float32)
    c = np.asarray(corners, float).reshape(4, 2)
    centre = c.mean(axis=0)
    offs = np.arange(-half, half + step / 2, step)
    lines = []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        e = (b - a) / np.linalg.norm(b - a)
        n = np.array([-e[1], e[0]])
        if n @ ((a + b) / 2 - centre) < 0:
            n = -n
        base = a + np.linspace(0.15, 0.85, 40)[:, None] * (b - a)
        pts = (base[:, None, :] + offs[None, :, None] * n).astype(np.float32)
        prof = cv2.remap(img, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR)
        k = int(0.8 / step)
        black = np.median(prof[:, :k], axis=1, keepdims=True)
        white = np.median(prof[:, -k:], axis=1, keepdims=True)
        dist = half - np.trapezoid((prof - black) / (white - black), offs, axis=1)
        edge = base + dist[:, None] * n
        m = edge.mean(axis=0)
        lines.append((m, np.linalg.svd(edge - m)[2][0]))
    out = []
    for i in range(4):
        (p1, d1), (p2, d2) = lines[i - 1], lines[i]
        s = np.linalg.solve(np.array([d1, -d2]).T, p2 - p1)
        out.append(p1 + s[0] * d1)
    return np.array(out)


def _psi_design(n_a, c_a, n_b, c_b) -> float:
    """DESIGN section 4, written out again here."""
    angle = math.degrees(math.acos(float(np.clip(np.dot(n_a, n_b), -1.0, 1.0))))
    return float(np.sign(np.dot(n_b - n_a, c_b - c_a))) * angle


def _pnp(corners: np.ndarray, k: np.ndarray):
    s = MARKER_MM / 2
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], float)
    ok, rvec, tvec = cv2.solvePnP(obj, corners.astype(float), k, None,
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert ok
    return cv2.Rodrigues(rvec)[0][:, 2], tvec.ravel()


def _measure_psi(image: np.ndarray, k: np.ndarray, refine: bool = True) -> dict[int, tuple]:
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICT),
                                       cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(image)
    found = {}
    for c, i in zip(corners, ([] if ids is None else ids.ravel()), strict=True):
        c = c.reshape(4, 2)
        found[int(i)] = _pnp(_refine(image, c) if refine else c, k)
    return found


TILES = [C.marker_tile(DICT, i, MARKER_MM) for i in range(4)]

CASES = [  # focal px, marker px, tilt, azimuth, roll
    (1400.0, 100.0, 0.0, 0.0, 0.0),
    (1400.0, 100.0, 40.0, 0.0, 0.0),
    (1400.0, 90.0, 40.0, 90.0, 10.0),
    (6000.0, 100.0, 0.0, 0.0, 0.0),  # long lens, face on: nearly affine, the hardest for IPPE
]


@pytest.mark.parametrize(("focal", "marker_px", "tilt", "azimuth", "roll"), CASES)
@pytest.mark.parametrize(("psi1", "psi2"), [(20.0, -12.0), (-20.0, 8.0)])
def test_psi_sign_and_size_by_aruco_and_ippe(focal, marker_px, tilt, azimuth, roll, psi1, psi2):
    k = _k(focal)
    r, t = C.camera_pose(focal * MARKER_MM / marker_px, tilt, azimuth, roll)
    poses = C.pair_tile_poses([psi1, psi2], TILES[0].side_mm, r, t)
    image = C.draw_cell_frame(k, list(zip(TILES, poses, strict=True)), size=SIZE, seed=2)
    found = _measure_psi(image, k)
    assert sorted(found) == [0, 1, 2, 3]
    for (a, b), truth in (((0, 1), psi1), ((2, 3), psi2)):
        psi = _psi_design(*found[a], *found[b])
        assert np.sign(psi) == np.sign(truth)
        assert abs(abs(psi) - abs(truth)) < 0.2, (psi, truth)


def test_exact_corners_give_back_psi_and_the_ridge_faces_the_camera():
    k = _k(1400.0)
    r, t = C.camera_pose(170.0, 30.0, 20.0, 5.0)
    for psi in (25.0, -25.0, 0.5):
        poses = C.pair_tile_poses([psi, -psi], TILES[0].side_mm, r, t)
        for a, b, truth in ((0, 1, psi), (2, 3, -psi)):
            n_a, c_a = _pnp(C.project(k, C.marker_corners_3d(poses[a], MARKER_MM)), k)
            n_b, c_b = _pnp(C.project(k, C.marker_corners_3d(poses[b], MARKER_MM)), k)
            assert _psi_design(n_a, c_a, n_b, c_b) == pytest.approx(truth, abs=1e-6)
            assert C.pair_psi_deg(poses[a], poses[b]) == pytest.approx(truth, abs=1e-9)
            # ridge: the hinge (the middle of the tiles' inner edges) stands out of the tiles'
            # mid-point towards the camera (at the origin); valley: away from it
            side = TILES[0].side_mm
            inner = np.vstack([C.marker_corners_3d(poses[a], side)[[1, 2]],
                               C.marker_corners_3d(poses[b], side)[[0, 3]]])
            centres = 0.5 * (poses[a].t + poses[b].t)
            towards = (inner.mean(axis=0) - centres) @ -centres
            assert np.sign(towards) == np.sign(truth)


def test_missing_marker_is_not_drawn():
    k = _k(1400.0)
    r, t = C.camera_pose(168.0, 20.0)
    poses = C.pair_tile_poses([10.0, -10.0], TILES[0].side_mm, r, t)
    tiles = [(tile, pose) for tile, pose in zip(TILES, poses, strict=True) if tile.marker_id != 2]
    image = C.draw_cell_frame(k, tiles, size=SIZE, noise=2.0, blur=0.7)
    assert sorted(_measure_psi(image, k, refine=False)) == [0, 1, 3]


def test_lens_distortion_moves_the_corners_as_opencv_projects_them():
    size = (640, 480)
    k = _k(600.0, size)
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
    r, t = C.camera_pose(80.0, 25.0)
    poses = C.pair_tile_poses([15.0, -5.0], TILES[0].side_mm, r, t)
    image = C.draw_cell_frame(k, list(zip(TILES, poses, strict=True)), size=size,
                              distortion=dist)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICT), params)
    corners, ids, _ = detector.detectMarkers(image)
    assert sorted(ids.ravel()) == [0, 1, 2, 3]
    worst = 0.0
    for c, i in zip(corners, ids.ravel(), strict=True):
        expected, _ = cv2.projectPoints(C.marker_corners_3d(poses[i], MARKER_MM), np.zeros(3),
                                        np.zeros(3), k, dist)
        ideal = C.project(k, C.marker_corners_3d(poses[i], MARKER_MM))
        assert np.abs(expected.reshape(4, 2) - ideal).max() > 2.0  # distortion is visible
        worst = max(worst, np.abs(c.reshape(4, 2) - expected.reshape(4, 2)).max())
    assert worst < 0.3


def _cell_scene(tmp_path, extra: str = ""):
    path = tmp_path / "cell.toml"
    path.write_text(textwrap.dedent("""
        kind = "cell"
        [cell]
        dictionary = "DICT_4X4_50"
        marker_mm = 12.0
        pairs = [[0, 1], [2, 3]]
        [camera]
        matrix = [[500.0, 0.0, 239.5], [0.0, 500.0, 179.5], [0.0, 0.0, 1.0]]
        [simulate]
        marker_px = 60.0
        tau_s = 0.5
        fps = 8.0
        """) + textwrap.dedent(extra or "noise = 0.0\n"))
    return path


def test_cell_truth_follows_the_truss(tmp_path):
    scene = load_scene(_cell_scene(tmp_path))
    clip = prepare(scene)
    truth = clip.truth
    sim = scene.simulate
    psi = clip.tracks.psi_deg.to_numpy().reshape(clip.n_frames, 2)
    _, u_mid, _ = roots(sim.beta)
    assert psi[0, 0] == pytest.approx(sim.A_deg + sim.B_deg * (u_mid - sim.delta), abs=1e-9)
    assert np.all(psi[:, 1] == pytest.approx(sim.fold2_deg, abs=1e-9))
    assert psi[0, 0] > 0 > psi[-1, 0]  # ridge to valley: the snap flips the sign
    t_snap = truth["events"][0]["t_snap_s"]
    k = int(np.argmax(psi[:, 0] <= 0))
    assert clip.t_s[k - 1] < t_snap <= clip.t_s[k]
    assert truth["events"][1]["t_snap_s"] is None
    assert truth["truss"] == {**truth["truss"], "pair": 1, "beta": 0.05, "tau_s": 0.5,
                              "delta": 1e-3}
    assert list(clip.tracks.columns[:4]) == ["frame", "t_s", "pair", "psi_deg"]
    # markers about 60 px, as asked
    assert 50 < truth["camera"]["marker_px_min"] < truth["camera"]["marker_px_max"] < 70


def test_cell_clip_renders_decodes_and_is_deterministic(tmp_path):
    scene = load_scene(_cell_scene(tmp_path, "duration_s = 1.0\nnoise = 1.5\n"))
    a, b = prepare(scene, seed=1), prepare(scene, seed=1)
    assert np.array_equal(a.frame(3), b.frame(3))
    assert not np.array_equal(a.frame(3), prepare(scene, seed=2).frame(3))
    result = render(scene, tmp_path / "out", codec="mp4v", progress=False)
    assert result.video.name == "cell.mp4" and result.n_frames == 9
    cap = cv2.VideoCapture(str(result.video))
    ok, frame = cap.read()
    assert ok and frame.shape[:2] == (360, 480)
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICT),
                                       cv2.aruco.DetectorParameters())
    for k in range(result.n_frames):
        ok, frame = cap.read() if k else (ok, frame)
        _, ids, _ = detector.detectMarkers(frame)
        assert sorted(ids.ravel()) == [0, 1, 2, 3], k
    cap.release()
    truth = json.loads((tmp_path / "out" / "truth.json").read_text())
    assert truth["kind"] == "cell" and truth["n_frames"] == 9


def test_tiles_outside_the_image_are_a_scene_error(tmp_path):
    path = _cell_scene(tmp_path)
    path.write_text(path.read_text().replace("marker_px = 60.0", "marker_px = 200.0"))
    with pytest.raises(SceneError, match=r"cell\.toml: simulate: the tiles leave"):
        prepare(load_scene(path))
