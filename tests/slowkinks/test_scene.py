"""Scene files: parsing, defaults, and one clear line per bad key."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from slowkinks.errors import InputError
from slowkinks.scene import CellSimulate, SceneError, StripSimulate, load_scene

STRIP = """
kind = "strip"
video = "clips/strip12.mp4"
fps = 30.0

[strip]
cells = 12
pitch_mm = 13.0
snap_threshold = 0.06
reference_frame = 0
"""

CELL = """
kind = "cell"

[cell]
dictionary = "DICT_4X4_50"
marker_mm = 12.0
pairs = [[0, 1], [2, 3]]

[camera]
matrix = [[1400.0, 0.0, 960.0], [0.0, 1400.0, 540.0], [0.0, 0.0, 1.0]]
distortion = [0.0, 0.0, 0.0, 0.0, 0.0]
"""


def write(tmp_path: Path, text: str, name: str = "scene.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_strip_scene_parses_with_physical_defaults(tmp_path):
    scene = load_scene(write(tmp_path, STRIP + "\n[simulate]\n"))
    assert scene.kind == "strip"
    assert scene.strip.cells == 12 and scene.strip.pitch_mm == 13.0
    assert scene.video == (tmp_path / "clips" / "strip12.mp4").resolve()
    sim = scene.simulate
    assert isinstance(sim, StripSimulate)
    # the paper's experiment: beta 0.05, L^2 about 1, tau 6 s, strain jump about -0.12
    assert (sim.beta, sim.L, sim.tau_s, sim.h, sim.touched) == (0.05, 1.0, 6.0, 3.0, (1,))
    assert sim.g * (-4.9067 - 3.8473) == pytest.approx(-0.12, rel=0.01)
    assert (sim.width, sim.height) == (960, 540)
    assert sim.fps == 30.0  # the scene's fps when [simulate] gives none
    assert sim.codec == "mp4v"  # from the video's extension
    assert sim.dot_gap_mm == pytest.approx(0.6 * 13.0)


def test_cell_scene_parses_and_sizes_the_image_from_the_camera(tmp_path):
    scene = load_scene(write(tmp_path, CELL + '\n[simulate]\ntilt_deg = 40\ncodec = "h264"\n'))
    assert scene.cell.pairs == ((0, 1), (2, 3))
    assert scene.camera.matrix_array.shape == (3, 3)
    sim = scene.simulate
    assert isinstance(sim, CellSimulate)
    assert (sim.width, sim.height) == (1920, 1080)
    assert sim.tilt_deg == 40.0 and sim.codec == "h264" and sim.marker_px == 100.0
    assert scene.video is None and scene.fps is None


def test_absolute_video_path_is_kept(tmp_path):
    clip = tmp_path / "elsewhere" / "a.avi"
    scene = load_scene(write(tmp_path, STRIP.replace('"clips/strip12.mp4"', f'"{clip}"')))
    assert scene.video == clip
    assert scene.simulate.codec == "mjpg"


def assert_one_line_error(path: Path, key: str, words: str) -> None:
    """load_scene(path) fails with one line: the file, the dotted key, then ``words``."""
    with pytest.raises(SceneError) as info:
        load_scene(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: {key}: "), message
    assert words in message, message


def _swap(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new)


BAD = [
    # (base, old, new, dotted key, words in the message)
    (STRIP, "cells = 12", "cells = 1", "strip.cells", "integer >= 2, got 1"),
    (STRIP, "cells = 12", 'cells = "12"', "strip.cells", "must be an integer"),
    (STRIP, "cells = 12", "cells = 12.0", "strip.cells", "must be an integer"),
    (STRIP, "pitch_mm = 13.0", "pitch_mm = 0.0", "strip.pitch_mm", "> 0"),
    (STRIP, "pitch_mm = 13.0", "pitch_mm = -2", "strip.pitch_mm", "> 0"),
    (STRIP, "pitch_mm = 13.0", "pitch_mm = true", "strip.pitch_mm", "must be a number"),
    (STRIP, "snap_threshold = 0.06", "snap_threshold = 1.0", "strip.snap_threshold", "(0, 1)"),
    (STRIP, "snap_threshold = 0.06", "snap_threshold = 0", "strip.snap_threshold", "(0, 1)"),
    (STRIP, "reference_frame = 0", "reference_frame = -1", "strip.reference_frame", ">= 0"),
    (STRIP, "reference_frame = 0", "referenceframe = 0", "strip.referenceframe", "unknown key"),
    (STRIP, 'kind = "strip"', 'kind = "strips"', "kind", "must be one of"),
    (STRIP, 'kind = "strip"', 'kind = "strip"\ncolour = 3', "colour", "unknown key"),
    (STRIP, "fps = 30.0", "fps = 0", "fps", "> 0"),
    (STRIP, 'video = "clips/strip12.mp4"', "video = 3", "video", "must be a string"),
    (STRIP, "[strip]\ncells = 12\npitch_mm = 13.0\nsnap_threshold = 0.06\nreference_frame = 0",
     "", "strip", "is required"),
    (STRIP, "pitch_mm = 13.0", "", "strip.pitch_mm", "is required"),
    (CELL, '"DICT_4X4_50"', '"DICT_4X4_51"', "cell.dictionary", "unknown ArUco dictionary"),
    (CELL, "[[0, 1], [2, 3]]", "[[0, 1], [2, 2]]", "cell.pairs", "names marker id 2 twice"),
    (CELL, "[[0, 1], [2, 3]]", "[[0, 1], [1, 3]]", "cell.pairs", "appears in pairs 1 and 2"),
    (CELL, "[[0, 1], [2, 3]]", "[[0, 1], [2, 50]]", "cell.pairs", "not in DICT_4X4_50"),
    (CELL, "[[0, 1], [2, 3]]", "[[0, 1], [2]]", "cell.pairs", "two integer marker ids"),
    (CELL, "marker_mm = 12.0", "marker_mm = -1.0", "cell.marker_mm", "> 0"),
    (CELL, "[0.0, 0.0, 1.0]]", "]", "camera.matrix", "3x3"),
    (CELL, "[0.0, 0.0, 1.0]]", "[0.0, 0.0, 1.0, 0.0]]", "camera.matrix", "3x3"),
    (CELL, "[[1400.0, 0.0, 960.0]", "[[-5.0, 0.0, 960.0]", "camera.matrix", "fx, fy must be > 0"),
    (CELL, "distortion = [0.0, 0.0, 0.0, 0.0, 0.0]", "distortion = [0.0, 0.0, 0.0]",
     "camera.distortion", "4 or 5 or 8 or 12 or 14 numbers"),
    (CELL, "[camera]", "[camera]\nlens = 3", "camera.lens", "unknown key"),
    (CELL, 'kind = "cell"', 'kind = "cell"\n[strip]\ncells = 3\npitch_mm = 1.0\n', "strip",
     'not allowed for kind = "cell"'),
]


@pytest.mark.parametrize(("base", "old", "new", "key", "words"), BAD,
                         ids=[f"{b[3]}:{b[4]}" for b in BAD])
def test_bad_scene_gives_one_line_naming_file_and_key(tmp_path, base, old, new, key, words):
    assert_one_line_error(write(tmp_path, _swap(base, old, new), name="bad_scene.toml"), key,
                          words)


SIM_BAD = [
    (STRIP, "beta = 0.2", "simulate.beta", "(0, 0.148148)"),
    (STRIP, "L = 0", "simulate.L", "> 0"),
    (STRIP, "tau_s = -1", "simulate.tau_s", "> 0"),
    (STRIP, "touched = [13]", "simulate.touched", "cells in 1..12"),
    (STRIP, "touched = [2, 2]", "simulate.touched", "names a cell twice"),
    (STRIP, "g = 0.0", "simulate.g", "non-zero"),
    (STRIP, "g = 0.005", "simulate.g", "does not reach strip.snap_threshold"),
    (STRIP, "g = 0.2", "simulate.g", "below 0.9"),
    (STRIP, "drift_px = [1.0]", "simulate.drift_px", "2 numbers"),
    (STRIP, "fps = 25.0", "simulate.fps", "disagrees with the scene's fps = 30"),
    (STRIP, 'codec = "xvid"', "simulate.codec", "must be one of"),
    (STRIP, 'codec = "h264"\nwidth = 641', "simulate.width", "must be even, got 641"),
    (STRIP, "width = 16", "simulate.width", "integer in 32..8192"),
    (STRIP, "noise = -1", "simulate.noise", "in [0, 100]"),
    (STRIP, "delta = 0.01", "simulate.delta", "unknown key"),
    (STRIP, "crf = 60", "simulate.crf", "0..51"),
    (CELL, "tilt_deg = 80", "simulate.tilt_deg", "in [0, 75]"),
    (CELL, "delta = 0", "simulate.delta", "in (0, 5.96"),
    (CELL, "B_deg = 20", "simulate.B_deg", "within +-80 deg"),
    (CELL, "marker_px = 80\ndistance_mm = 200", "simulate.distance_mm", "not both"),
    (CELL, "h = 3", "simulate.h", "unknown key"),
    (CELL, "fold2_deg = 90", "simulate.fold2_deg", "(-80, 80)"),
]


@pytest.mark.parametrize(("base", "extra", "key", "words"), SIM_BAD,
                         ids=[f"{b[2]}:{b[3]}" for b in SIM_BAD])
def test_bad_simulate_key(tmp_path, base, extra, key, words):
    assert_one_line_error(write(tmp_path, base + "\n[simulate]\n" + extra + "\n"), key, words)


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(SceneError, match=r"missing\.toml: cannot read scene file"):
        load_scene(tmp_path / "missing.toml")
    path = write(tmp_path, 'kind = "strip"\n[strip\ncells = 3\n')
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert str(info.value).startswith(f"{path}: invalid TOML: ")
    assert "\n" not in str(info.value)


def test_scene_error_is_an_input_error():
    # the CLI maps InputError to exit status 2
    assert issubclass(SceneError, InputError) and issubclass(SceneError, ValueError)
