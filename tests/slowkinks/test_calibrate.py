"""ChArUco calibration recovers the intrinsics of synthetic views rendered with a known camera."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slowkinks.calibrate import BoardSpec, calibrate_charuco
from slowkinks.cli import main
from slowkinks.errors import InputError
from slowkinks.scene import load_scene

SPEC = BoardSpec((9, 6), square_mm=20.0, marker_mm=15.0, dictionary="DICT_5X5_100")
SIZE = (800, 600)  # w, h
K = np.array([[760.0, 0.0, 412.0], [0.0, 765.0, 291.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.05, 0.0, 0.0, 0.0])
PX_PER_MM, MARGIN = 8, 40


def undistorted_rays() -> np.ndarray:
    """Normalised camera coordinates (h*w, 2) of every pixel of the distorted image."""
    w, h = SIZE
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    return cv2.undistortPoints(pix, K, DIST, criteria=criteria).reshape(-1, 2)


def render_view(
    board_img: np.ndarray, norm: np.ndarray, rvec, tvec, rng: np.random.Generator
) -> np.ndarray:
    """The board seen by camera (K, DIST) at pose (rvec, tvec), board origin at its top-left."""
    w, h = SIZE
    rot, _ = cv2.Rodrigues(np.asarray(rvec, float))
    plane_to_norm = np.column_stack([rot[:, 0], rot[:, 1], np.asarray(tvec, float)])
    xy1 = np.linalg.solve(plane_to_norm, np.column_stack([norm, np.ones(len(norm))]).T)
    board_mm = (xy1[:2] / xy1[2]).T
    board_px = board_mm * PX_PER_MM + MARGIN - 0.5
    map_x = board_px[:, 0].reshape(h, w).astype(np.float32)
    map_y = board_px[:, 1].reshape(h, w).astype(np.float32)
    view = cv2.remap(board_img, map_x, map_y, cv2.INTER_LINEAR, borderValue=128)
    view = cv2.GaussianBlur(view, (0, 0), 0.7)
    noisy = view.astype(np.float64) + rng.normal(0.0, 2.0, view.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def synthetic_views(n: int, seed: int = 0) -> list[np.ndarray]:
    board = SPEC.board()
    cols, rows = SPEC.squares
    board_img = board.generateImage(
        (cols * 20 * PX_PER_MM + 2 * MARGIN, rows * 20 * PX_PER_MM + 2 * MARGIN),
        marginSize=MARGIN,
        borderBits=1,
    )
    norm = undistorted_rays()
    rng = np.random.default_rng(seed)
    centre = np.array([cols * 10.0, rows * 10.0, 0.0])
    views = []
    for _ in range(n):
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        rot, _ = cv2.Rodrigues(rvec)
        # the board fills much of the frame (corners near the edges constrain distortion)
        target = np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(190, 260)])
        tvec = target - rot @ centre
        views.append(render_view(board_img, norm, rvec, tvec, rng))
    return views


@pytest.fixture(scope="module")
def views() -> list[np.ndarray]:
    return synthetic_views(12)


def test_recovers_focal_length_and_principal_point(views):
    cal = calibrate_charuco(views, SPEC)
    assert cal.n_views >= 10
    assert cal.rms_px < 0.3
    # focal lengths within 0.5 %, principal point within 3 px, k1 within 0.02
    np.testing.assert_allclose(np.diag(cal.matrix)[:2], np.diag(K)[:2], rtol=5e-3)
    np.testing.assert_allclose(cal.matrix[:2, 2], K[:2, 2], atol=3.0)
    assert cal.distortion[0] == pytest.approx(DIST[0], abs=0.02)
    # the solver's stderr is honest: truth within 4 sigma
    assert abs(cal.matrix[0, 0] - K[0, 0]) < 4 * cal.stderr[0] + 0.5


def test_cli_prints_a_camera_section_that_a_scene_accepts(views, tmp_path, capsys):
    import tomllib

    folder = tmp_path / "views"
    folder.mkdir()
    for i, view in enumerate(views[:8]):
        cv2.imwrite(str(folder / f"view{i:02d}.png"), view)
    out = tmp_path / "camera.toml"
    argv = ["calibrate", str(folder), "--board", "9x6", "--square-mm", "20", "--marker-mm", "15"]
    assert main([*argv, "--dictionary", "DICT_5X5_100", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    camera = tomllib.loads(printed)["camera"]
    assert tomllib.loads(out.read_text()) == {"camera": camera}
    np.testing.assert_allclose(np.array(camera["matrix"])[[0, 1], [0, 1]], [760, 765], rtol=1e-2)
    assert len(camera["distortion"]) == 5
    scene = tmp_path / "cell.toml"
    scene.write_text('kind = "cell"\n[cell]\ndictionary = "DICT_4X4_50"\nmarker_mm = 12.0\n'
                     + printed)
    np.testing.assert_array_equal(load_scene(scene).camera.matrix_array, camera["matrix"])


def test_wrong_dictionary_is_bad_input(views):
    wrong = BoardSpec((9, 6), 20.0, 15.0, dictionary="DICT_4X4_50")
    with pytest.raises(InputError, match="DICT_4X4_50"):
        calibrate_charuco(views[:4], wrong, source="views")


def test_cli_bad_board_exits_2(tmp_path, capsys):
    argv = ["calibrate", str(tmp_path), "--board", "9by6", "--square-mm", "20", "--marker-mm", "15"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "9by6" in err[0]


def test_cli_reads_a_video_one_frame_per_view(views, tmp_path, capsys):
    """A video of the board: frames are spread evenly up to --max-views (no repeated views)."""
    path = tmp_path / "board.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, SIZE)
    for view in views[:8]:
        for _ in range(3):  # the camera lingers: three identical frames per view
            writer.write(cv2.cvtColor(view, cv2.COLOR_GRAY2BGR))
    writer.release()
    argv = ["calibrate", str(path), "--board", "9x6", "--square-mm", "20", "--marker-mm", "15",
            "--dictionary", "DICT_5X5_100", "--max-views", "8"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "8 views of 800x600 px (0 rejected)" in printed
