"""Clips unlike the ones the package was developed on (helper D's third hunt, session 9): each
test holds a case that went wrong through `slowkinks analyze`, rebuilt as small as it can be."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from slowkinks import pipeline
from slowkinks.errors import InputError
from slowkinks.scene import SceneError, load_scene

SENSOR = np.array([[900.0, 0.0, 319.5], [0.0, 900.0, 239.5], [0.0, 0.0, 1.0]])
ROI_SCENE = """kind = "cell"
fps = 10.0
[cell]
dictionary = "DICT_4X4_50"
marker_mm = 12.0
pairs = [[0, 1]]
[camera]
matrix = [[900.0, 0.0, {cx}], [0.0, 900.0, {cy}], [0.0, 0.0, 1.0]]
{roi}
"""


@pytest.fixture(scope="module")
def sensor_frames():
    """Three 640x480 frames of a DICT_4X4_50 pair (ids 0, 1) off the optical axis (the tests'
    own tile renderer), psi 20, 18, 15 deg."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tracking"))
    from test_aruco_scene import draw_tiles, hinge_pair

    rng = np.random.default_rng(9)
    pose = {"offset_mm": 9.6, "view_deg": (20.0, 10.0, 5.0), "distance_mm": 250.0,
            "shift_mm": (-30.0, -20.0)}
    return [draw_tiles((640, 480), SENSOR, hinge_pair(psi, **pose), 12.0, noise=2.0, rng=rng,
                       supersample=2)
            for psi in (20.0, 18.0, 15.0)]


def _track(folder_images, region, tmp_path, name, *, roi: bool):
    """psi of the frames cropped to ``region`` (x0, y0, w, h) with the scene's camera the
    sensor's matrix and ``roi_offset`` (roi) or the region's own (the point moved by the
    offset); returns (psi (3,), scene)."""
    x0, y0, w, h = region
    folder = tmp_path / name
    folder.mkdir()
    for i, image in enumerate(folder_images):
        cv2.imwrite(str(folder / f"f{i}.png"), image[y0:y0 + h, x0:x0 + w])
    cx, cy = (319.5, 239.5) if roi else (319.5 - x0, 239.5 - y0)
    text = ROI_SCENE.format(cx=cx, cy=cy, roi=f"roi_offset = [{x0}, {y0}]" if roi else "")
    (folder / "cell.toml").write_text(text)
    scene = load_scene(folder / "cell.toml")
    pipeline.track(folder, scene, folder)
    return pd.read_csv(folder / "tracks.csv")["psi_deg"].to_numpy(), scene


def test_a_region_of_interest_of_a_calibrated_sensor_is_tracked(tmp_path, sensor_frames):
    """A region of interest read off a calibrated sensor keeps the sensor's principal point,
    which in the region's pixels lies far from its centre or outside it. The track stage
    stopped (exit 2) beyond 20 % of the frame, with no override, although psi is right with
    that point (1280x960 cell clip of the team's renderer cropped to 640x480 at 12 to 27 %:
    psi 0.010 deg RMS; the region's centre in its place 0.8 to 1.5 deg). Now a point inside
    the frame only warns (log and fit.json), and ``camera.roi_offset`` takes the sensor's own
    calibration, for a point outside the region too or one at the centre of a frame of the
    clip's aspect (the top-left 360x270 of a 640x480 sensor)."""
    full, _ = _track(sensor_frames, (0, 0, 640, 480), tmp_path, "full", roi=False)
    # 320x240 at (100, 60): its own point (219.5, 179.5), 25 % from its centre
    own, scene = _track(sensor_frames, (100, 60, 320, 240), tmp_path, "own", roi=False)
    (warning,) = pipeline._camera_warnings(tmp_path / "own", scene)
    assert warning.startswith("camera: its principal point (219.5, 179.5) is 25 % of the frame")
    assert "camera.roi_offset" in warning
    offset, scene = _track(sensor_frames, (100, 60, 320, 240), tmp_path, "offset", roi=True)
    assert pipeline._camera_warnings(tmp_path / "offset", scene) == []
    # 360x270 at (0, 0): its own point (319.5, 239.5) is the centre of a 640x480 frame
    with pytest.raises(InputError, match="is the centre of a 640x480 frame") as info:
        _track(sensor_frames, (0, 0, 360, 270), tmp_path, "corner", roi=False)
    assert "camera.roi_offset = [x0, y0]" in str(info.value)
    corner, _ = _track(sensor_frames, (0, 0, 360, 270), tmp_path, "corner_offset", roi=True)
    # 160x100 at (140, 115): its own point (179.5, 124.5) outside it
    with pytest.raises(InputError, match="lies outside the frame"):
        _track(sensor_frames, (140, 115, 160, 100), tmp_path, "outside", roi=False)
    outside, _ = _track(sensor_frames, (140, 115, 160, 100), tmp_path, "outside_offset", roi=True)
    assert np.abs(full - [20.0, 18.0, 15.0]).max() < 0.5
    for psi in (own, offset, corner, outside):
        assert np.abs(psi - full).max() < 0.05, (psi, full)


@pytest.mark.parametrize("value, message", [
    ("[10]", "must be two integers >= 0 (px), got [10]"),
    ("[-1, 0]", "must be two integers >= 0"),
    ("[1.5, 2]", "must be two integers >= 0"),
])
def test_a_bad_roi_offset_names_the_key(tmp_path, value, message):
    (tmp_path / "cell.toml").write_text(ROI_SCENE.format(cx=319.5, cy=239.5,
                                                         roi=f"roi_offset = {value}"))
    with pytest.raises(SceneError, match=r"camera\.roi_offset") as info:
        load_scene(tmp_path / "cell.toml")
    assert message in str(info.value)


def test_roi_offset_moves_the_principal_point_only(tmp_path):
    (tmp_path / "cell.toml").write_text(ROI_SCENE.format(cx=319.5, cy=239.5,
                                                         roi="roi_offset = [100, 60]"))
    k = load_scene(tmp_path / "cell.toml").camera.matrix_array
    assert np.array_equal(k, [[900.0, 0.0, 219.5], [0.0, 900.0, 179.5], [0.0, 0.0, 1.0]])


def test_a_clip_starting_dark_names_the_first_lit_frame(tmp_path):
    """A camera's start-up: the first frames black, then ramping up. With the default
    reference frame 0 the track stage stopped with "frame 0: found 0 dots, expected 20" and
    no word of what to do (helper D's 10-cell clip, 6 dark frames: with reference_frame = 8
    strain 0.00026 RMS, kink +0.09 %). It now names the first lit frame that shows the strip
    (not the dim ones that already show its dots at a grey level or two)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tracking"))
    from test_dots_synth import LabScene, lab_clip

    look = LabScene(width=320, height=180, n_cells=3, dot_px=12.0, angle_deg=10.0,
                    drift_px=(0.0, 0.0), stretch=0.0, seed=4)
    frames, _, _ = lab_clip(look, np.zeros((10, 3)))
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, image in enumerate(frames):
        light = (0.0, 0.03, 0.3)[i] if i < 3 else 1.0
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), (image * light).astype(np.uint8))
    (tmp_path / "strip.toml").write_text(
        'kind = "strip"\nfps = 10.0\n[strip]\ncells = 3\npitch_mm = 13.0\n')
    with pytest.raises(InputError, match="frame 0: found") as info:
        pipeline.track(folder, load_scene(tmp_path / "strip.toml"), tmp_path)
    assert ("frame 3 is the first after it to show all 6 dots (a dark camera start-up or a "
            "hand in the opening frames?): set strip.reference_frame = 3 or later") in str(
        info.value)
    assert not (tmp_path / "tracks.csv").exists()


def test_a_strip_partly_out_of_the_frame_is_named(tmp_path):
    """The strip's first cell out of the frame: "frame 0: found 18 dots, expected 20" (helper
    D's 10-cell clip) and nothing of why; the message now asks whether the strip is partly
    out of the frame, naming the edge."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tracking"))
    from test_dots_synth import LabScene, lab_clip

    look = LabScene(width=320, height=180, n_cells=4, dot_px=12.0, angle_deg=5.0,
                    drift_px=(0.0, 0.0), stretch=0.0, seed=5)
    frames, _, centres = lab_clip(look, np.zeros((3, 4)))
    cut = int(centres[0, 0, :, 0].max() + 12)  # cell 1's dots and a margin left out
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, image in enumerate(frames):
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), image[:, cut:])
    (tmp_path / "strip.toml").write_text(
        'kind = "strip"\nfps = 10.0\n[strip]\ncells = 4\npitch_mm = 13.0\n')
    with pytest.raises(InputError, match="frame 0: found 6 dots, expected 8") as info:
        pipeline.track(folder, load_scene(tmp_path / "strip.toml"), tmp_path)
    assert ("the 6 dots found reach to within a cell of the image's left edge: is the strip "
            "partly out of the frame (every cell's two dots must be in view), or has it fewer "
            "cells than strip.cells = 4?") in str(info.value)


def test_a_reference_frame_past_the_clips_end_is_named(tmp_path):
    """strip.reference_frame beyond a trimmed clip's last frame: the track stage said "no
    frame to track: the source is empty" (helper R's review); it now names the key."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), np.full((120, 160), 200, np.uint8))
    (tmp_path / "strip.toml").write_text(
        'kind = "strip"\nfps = 10.0\n[strip]\ncells = 4\npitch_mm = 13.0\nreference_frame = 10\n')
    with pytest.raises(InputError, match=r"strip.reference_frame = 10 in .*strip.toml is past "
                                         r"the clip's last frame 4"):
        pipeline.track(folder, load_scene(tmp_path / "strip.toml"), tmp_path)
    assert not (tmp_path / "tracks.csv").exists()


@pytest.mark.parametrize("size", [(640, 480), (480, 480)])
def test_a_placeholder_principal_point_stops(size):
    """A matrix with cx = cy = 0 (a placeholder, not a calibration) only warned on frames
    that are not square once the 20 % stop became a warning; it stops again, saying why."""
    k = np.array([[900.0, 0.0, 0.0], [0.0, 900.0, 0.0], [0.0, 0.0, 1.0]])
    text, fatal = pipeline._principal_point(k, size)
    assert fatal and "a placeholder, not a calibration" in text
