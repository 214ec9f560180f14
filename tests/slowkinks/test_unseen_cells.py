"""Cell clips unlike the ones the package was developed on (helper D's second hunt, session 7):
lab and phone video through `slowkinks analyze`, weighted towards the ArUco pipeline. Each test
holds a case that went wrong, rebuilt as small as it can be (most stop before any tracking)."""

from __future__ import annotations

import subprocess

import cv2
import numpy as np
import pytest

from slowkinks import pipeline
from slowkinks.errors import InputError
from slowkinks.scene import load_scene

CELL_SCENE = """kind = "cell"
{fps}
[cell]
dictionary = "DICT_4X4_50"
marker_mm = 12.0
pairs = [[0, 1]]
[camera]
matrix = [[{f}, 0.0, {cx}], [0.0, {f}, {cy}], [0.0, 0.0, 1.0]]
"""


def _scene(tmp_path, *, cx: float, cy: float, f: float = 900.0, fps: str = "fps = 10.0"):
    (tmp_path / "cell.toml").write_text(CELL_SCENE.format(fps=fps, f=f, cx=cx, cy=cy))
    return load_scene(tmp_path / "cell.toml")


@pytest.fixture
def blank_folder(tmp_path):
    """Two 320x240 frames (nothing in view: the checks here come before any tracking)."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"f{i}.png"), np.full((240, 320, 3), 128, np.uint8))
    return folder


@pytest.mark.parametrize("cx, cy, message", [
    # calibrated at 640x480, filmed at 320x240: psi came out -4 deg for a true 20 deg (97
    # sign errors in 143 frames of a 640x960 clip with a 640x480 matrix), and only the sign
    # warning said anything
    (319.5, 239.5, "is the centre of a 640x480 frame, but the clip's frames are 320x240: "
                   "calibrate at the clip's resolution, or multiply fx, fy, cx + 0.5 and "
                   "cy + 0.5 by 0.5"),
    (959.5, 539.5, "(959.5, 539.5) lies outside the frame (the clip's frames are 320x240)"),
])
def test_a_camera_matrix_for_another_resolution_is_named(tmp_path, blank_folder, cx, cy,
                                                          message):
    scene = _scene(tmp_path, cx=cx, cy=cy)
    with pytest.raises(InputError, match="camera.matrix in") as info:
        pipeline.track(blank_folder, scene, tmp_path)
    assert message in str(info.value)
    assert not (tmp_path / "tracks.csv").exists()


def test_a_matching_or_merely_off_centre_matrix_goes_on_to_tracking(tmp_path, blank_folder,
                                                                    caplog):
    """A matrix for this frame size passes (the blank frames then have no markers), and so,
    with a warning, does one whose principal point is only far from the centre (a region of
    interest read off a calibrated sensor keeps the sensor's principal point), however far
    (session 9: it stopped beyond 20 %; a double-height frame with the matrix of one field,
    (159.5, 59.5), is one such)."""
    pipeline.log.addHandler(caplog.handler)
    try:
        for cx, cy in ((159.5, 119.5), (200.0, 119.5), (159.5, 59.5)):
            with pytest.raises(InputError, match="none of the marker ids"):
                pipeline.track(blank_folder, _scene(tmp_path, cx=cx, cy=cy), tmp_path)
    finally:
        pipeline.log.removeHandler(caplog.handler)
    # (one warning for each far matrix: the record may come twice, by propagation too)
    assert len({r.getMessage() for r in caplog.records if "principal point" in r.getMessage()
                }) == 2
    assert "(200, 119.5) is 13 % of the frame from its centre" in caplog.text
    assert "(159.5, 59.5) is 25 % of the frame from its centre" in caplog.text


@pytest.mark.parametrize("capture, message", [
    (120.0, "filmed at 120 fps but stamped at 30 fps (a slow-motion clip): set `fps = 120`"),
    (0.5, "filmed at 0.5 fps but stamped at 30 fps (a time-lapse clip): set `fps = 0.5`"),
    (24.0, None),  # a plain clip whose rate dropped in dim light: no retiming
])
def test_a_retimed_phone_clip_asks_for_the_scenes_fps(tmp_path, capture, message):
    """An Android slow-motion clip (filmed at 120 fps, stamped at 30): tau and every time came
    out 4 times too long (a 1.5 s tau fitted as 6.0 s, z 476), with no warning. Now the track
    stage stops and says which fps to set; with the scene's fps it goes on."""
    exe = pytest.importorskip("imageio_ffmpeg").get_ffmpeg_exe()
    raw = np.full((4, 240, 320, 3), 128, np.uint8).tobytes()
    clip = tmp_path / "phone.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", "320x240", "-r", "30", "-i", "-", "-c:v", "libx264", "-pix_fmt",
                    "yuv420p", "-movflags", "use_metadata_tags", "-metadata",
                    f"com.android.capture.fps={capture:f}", str(clip)], input=raw, check=True)
    scenes = [_scene(tmp_path, cx=159.5, cy=119.5, fps=f"fps = {capture}")]
    if message is None:
        scenes.append(_scene(tmp_path, cx=159.5, cy=119.5, fps=""))
    else:
        with pytest.raises(InputError, match="filmed at") as info:
            pipeline.track(clip, _scene(tmp_path, cx=159.5, cy=119.5, fps=""), tmp_path)
        assert message in str(info.value)
    for scene in scenes:  # on to tracking (the blank frames have no markers)
        with pytest.raises(InputError, match="none of the marker ids"):
            pipeline.track(clip, scene, tmp_path)


def test_accuracy_compares_psi_at_the_same_moment_when_frame_numbers_differ(tmp_path):
    """A rendered 10 fps clip re-encoded interlaced (every other frame kept, 5 fps): psi's RMS
    error came out 13.6 deg with 22 sign errors, against the truth of the frame with the same
    number (twice as early); the tracked psi was 0.18 deg off. Frames are now matched by time
    when most of them fall on a truth frame, and by number otherwise (slow motion without the
    scene's fps)."""
    import json

    import pandas as pd

    from slowkinks.accuracy import compare

    t_true = np.arange(100) / 10.0
    psi = 20.0 - 40.0 / (1.0 + np.exp(-(t_true - 6.0)))
    (tmp_path / "truth.json").write_text(json.dumps(
        {"kind": "cell", "fps": 10.0, "events": [{"pair": 1, "t_snap_s": 6.0}]}))
    pd.DataFrame({"frame": np.arange(100), "t_s": t_true, "pair": 1, "psi_deg": psi}).to_csv(
        tmp_path / "truth_tracks.csv", index=False)
    (tmp_path / "fit.json").write_text(json.dumps({"kind": "cell", "warnings": []}))
    pd.DataFrame({"pair": [1], "t_snap_s": [6.0], "t_snap_stderr_s": [0.01]}).to_csv(
        tmp_path / "events.csv", index=False)
    error = 0.1 * np.cos(np.arange(50))
    for times, n_expected in ((t_true[::2], 50), (4 * t_true[::2], 50)):
        pd.DataFrame({"frame": np.arange(50), "t_s": times, "pair": 1,
                      "psi_deg": psi[::2] + error, "psi_stderr_deg": 0.1}).to_csv(
            tmp_path / "tracks.csv", index=False)
        row = compare(tmp_path, tmp_path / "truth.json").set_index("quantity").loc[
            "psi_deg (every frame)"]
        if times[1] == 0.2:  # by time: frame k is the truth's frame 2k
            assert row["error"] == pytest.approx(np.sqrt(np.mean(error**2)))
            assert row["sign_errors"] == 0 and row["n"] == n_expected
        else:  # a clock 4 times slow: by number, frame k against the truth's frame k
            assert row["error"] > 5.0 and row["n"] == n_expected


def test_a_folder_reused_for_the_other_kind_keeps_nothing_of_the_first(tmp_path):
    """`analyze` of a strip, then of a cell into the same --out: the strip's kymograph.png,
    strain.png, snap_times.png and its accuracy.csv (against the strip's truth) stayed beside
    the cell's report. Each stage now removes every kind's plots and the truth comparison."""
    import pandas as pd

    for name in ("kymograph.png", "strain.png", "snap_times.png", "accuracy.csv", "fit.json"):
        (tmp_path / name).write_text("from the strip's run")
    t = np.arange(60) / 10.0
    psi = 20.0 - 40.0 / (1.0 + np.exp(-(t - 3.0) / 0.3))
    pd.DataFrame({"frame": np.arange(60), "t_s": t, "pair": 1, "psi_deg": psi,
                  "psi_stderr_deg": 0.2}).to_csv(tmp_path / "tracks.csv", index=False)
    pipeline.events(tmp_path, _scene(tmp_path, cx=159.5, cy=119.5))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cell.toml", "events.csv",
                                                          "tracks.csv"]
    (tmp_path / "accuracy.csv").write_text("against an earlier truth")
    pipeline._remove_derived(tmp_path, "fit")  # a re-fit without --truth
    assert not (tmp_path / "accuracy.csv").exists()


def test_accuracy_of_a_report_that_missed_the_snap(tmp_path, recwarn):
    """A clip whose pair never snapped in the events (a wrong camera matrix: psi 13 deg off):
    the summary said "truss beta: nan vs 0.05 (+nan %, z +nan)" and numpy warned of the mean
    of an empty slice; now it says what was not measured."""
    import json
    from pathlib import Path

    import pandas as pd

    from slowkinks.accuracy import compare, summary

    (tmp_path / "truth.json").write_text(json.dumps(
        {"kind": "cell", "fps": 10.0, "truss": {"beta": 0.05, "tau_s": 1.5, "delta": 0.01},
         "events": [{"pair": 1, "t_snap_s": 6.0}]}))
    (tmp_path / "fit.json").write_text(json.dumps(
        {"kind": "cell", "warnings": ["truss: not fitted (no pair snapped)"]}))
    pd.DataFrame({"pair": [1], "t_snap_s": [np.nan], "t_snap_stderr_s": [np.nan]}).to_csv(
        tmp_path / "events.csv", index=False)
    text = summary(compare(tmp_path, tmp_path / "truth.json"), Path("truth.json"))
    assert "truss beta: not measured (truth 0.05; see fit.json's warnings)" in text
    assert "snap times (all): 1 true snap(s), none found" in text and "nan" not in text
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


@pytest.mark.parametrize("display, turn, centre, tangential", [
    (90, 270, (110, 169), (-0.002, 0.001)),  # shown turned counter-clockwise
    (-90, 90, (129, 150), (0.002, -0.001)),
])
def test_a_phone_held_upright_asks_for_the_upright_frames_camera(tmp_path, display, turn,
                                                                 centre, tangential):
    """A phone clip filmed upright: its frames come turned as its display matrix asks, and a
    calibration of the stored (landscape) frames gave psi 3.5 deg RMS off and no snap found,
    with a warning only. Now the track stage stops and gives the upright frames' camera (the
    same clip turned with that camera: psi 0.037 deg RMS, as unturned)."""
    exe = pytest.importorskip("imageio_ffmpeg").get_ffmpeg_exe()
    stored = tmp_path / "stored.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", "320x240", "-r", "10", "-i", "-", "-c:v", "libx264", "-pix_fmt",
                    "yuv420p", str(stored)], input=np.full((3, 240, 320, 3), 128, np.uint8)
                   .tobytes(), check=True)
    clip = tmp_path / "upright.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-display_rotation:v:0", str(display),
                    "-i", str(stored), "-c", "copy", str(clip)], check=True)
    from tracking.frames import open_frames

    assert open_frames(clip).rotation_deg == turn
    (tmp_path / "cell.toml").write_text(CELL_SCENE.format(fps="", f=900.0, cx=150.0, cy=110.0)
                                        + "distortion = [-0.1, 0.01, 0.001, 0.002, 0.0]\n")
    with pytest.raises(InputError) as info:
        pipeline.track(clip, load_scene(tmp_path / "cell.toml"), tmp_path)
    assert (f"shown turned by {turn} deg (a phone held upright) and its frames come turned "
            "(240x320), but camera.matrix in") in str(info.value)
    assert (f"matrix = [[900, 0.0, {centre[0]:g}], [0.0, 900, {centre[1]:g}], [0.0, 0.0, 1.0]]"
            f", distortion = [-0.1, 0.01, {tangential[0]:g}, {tangential[1]:g}, 0]"
            ) in str(info.value)
    with pytest.raises(InputError, match="none of the marker ids"):  # the stored frames
        pipeline.track(stored, load_scene(tmp_path / "cell.toml"), tmp_path)
