"""Strip renderer: dot centres, numbering, geometric truth, determinism, chain truth, clips."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from models.fronts import discrete_front_speed
from slowkinks.errors import InputError
from slowkinks.render import prepare, render
from slowkinks.render import strip as S
from slowkinks.scene import SceneError, load_scene

SIZE = (640, 360)


def _centroids(image, dotless, illumination, dots, diameter, normalise):
    """Intensity-weighted centroids of the dark dots, weights = darkening against the dotless
    frame (optionally divided by the full ink contrast, i.e. the pixel coverage)."""
    out = []
    r = int(np.ceil(diameter / 2)) + 3
    for x, y in dots.reshape(-1, 2):
        x0, y0 = int(round(x)), int(round(y))
        win = (slice(y0 - r, y0 + r + 1), slice(x0 - r, x0 + r + 1))
        bg = dotless[win].astype(float)
        w = bg - image[win]
        if normalise:
            w = w / (bg - S.DOT_LEVEL * illumination[win])
        yy, xx = np.mgrid[win]
        out.append(((w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()))
    return np.array(out)


@pytest.mark.parametrize("rotation", [0.0, 30.0, 45.0, 72.0, 90.0])
@pytest.mark.parametrize("dot_px", [6.0, 12.0, 18.0])
def test_dot_centroids_match_truth_on_noise_free_frame(rotation, dot_px):
    layout = S.StripLayout.fit(SIZE, 6, 13.0, rotation_deg=rotation)
    background = S.strip_background(layout, SIZE, seed=3)
    strain = np.linspace(0.0, -0.1, 6)
    kw = dict(size=SIZE, dot_px=dot_px, background=background, offset_px=(0.37, -0.21))
    image, dots = S.draw_strip_frame(layout, strain, **kw)
    everything = [(c, d) for c in range(1, 7) for d in (0, 1)]
    dotless, _ = S.draw_strip_frame(layout, strain, hidden=everything, **kw)
    for normalise, bar in ((True, 0.01), (False, 0.05)):
        found = _centroids(image, dotless, background.illumination, dots, dot_px, normalise)
        err = np.abs(found - dots.reshape(-1, 2)).max()
        assert err < bar, (normalise, err)


def test_blur_keeps_dot_centres():
    layout = S.StripLayout.fit(SIZE, 6, 13.0, rotation_deg=17.0)
    background = S.strip_background(layout, SIZE, seed=5)
    kw = dict(size=SIZE, dot_px=14.0, background=background, blur=1.2)
    image, dots = S.draw_strip_frame(layout, -0.05, **kw)
    dotless, _ = S.draw_strip_frame(layout, -0.05, hidden=[(c, d) for c in range(1, 7)
                                                             for d in (0, 1)], **kw)
    found = _centroids(image, dotless, background.illumination, dots, 14.0 + 6, False)
    assert np.abs(found - dots.reshape(-1, 2)).max() < 0.05


@pytest.mark.parametrize(("rotation", "vertical"),
                         [(0.0, False), (30.0, False), (170.0, False), (-150.0, False),
                          (60.0, True), (90.0, True), (120.0, True), (-80.0, True)])
def test_cell_one_is_nearest_left_or_top_edge(rotation, vertical):
    layout = S.StripLayout.fit(SIZE, 8, 13.0, rotation_deg=rotation)
    centres = layout.dot_centres(0.0).mean(axis=1)  # (n_cells, 2)
    coord = centres[:, 1] if vertical else centres[:, 0]
    assert np.all(np.diff(coord) > 0)
    # the dots' joining line is perpendicular to the strip axis
    u, _ = layout.axes()
    dots = layout.dot_centres(0.0)
    assert np.allclose((dots[:, 1] - dots[:, 0]) @ u, 0.0, atol=1e-9)


def test_hidden_dot_is_not_drawn():
    layout = S.StripLayout.fit(SIZE, 6, 13.0)
    background = S.strip_background(layout, SIZE, seed=1)
    image, dots = S.draw_strip_frame(layout, 0.0, size=SIZE, background=background,
                                     hidden=[(3, 1)])
    x, y = np.rint(dots[2, 1]).astype(int)
    assert image[y, x] > 150  # plate, not ink
    x, y = np.rint(dots[2, 0]).astype(int)
    assert image[y, x] < 40


def _strip_scene(tmp_path: Path, extra: str = "", cells: int = 12, reference: int = 0) -> Path:
    path = tmp_path / "strip.toml"
    path.write_text(textwrap.dedent(f"""
        kind = "strip"
        video = "strip.mkv"
        [strip]
        cells = {cells}
        pitch_mm = 13.0
        reference_frame = {reference}
        [simulate]
        """) + textwrap.dedent(extra))
    return path


def test_truth_strain_is_geometric_and_equals_the_chain(tmp_path):
    scene = load_scene(_strip_scene(tmp_path, """
        rotation_deg = 23.0
        drift_px = [7.5, -3.25]
        """))
    clip = prepare(scene)
    tr = clip.tracks
    d = np.hypot(tr.x2_px - tr.x1_px, tr.y2_px - tr.y1_px).to_numpy().reshape(clip.n_frames, -1)
    strain = tr.strain.to_numpy().reshape(clip.n_frames, -1)
    assert np.allclose(strain, d / d[0] - 1.0, atol=1e-13, rtol=0)
    assert np.all(strain[0] == 0.0)
    # the similarity transform keeps the model's strain exactly; the jump is g (U- - U+)
    truth = clip.truth
    g, u_up, u_down = truth["chain"]["g"], truth["chain"]["u_up"], truth["chain"]["u_down"]
    assert g * (u_down - u_up) == pytest.approx(-0.12, rel=0.01)
    assert strain[-1, 2:-2] == pytest.approx(g * (u_down - u_up), abs=1e-3)
    assert list(tr.columns[:4]) == ["frame", "t_s", "cell", "strain"]
    assert np.allclose(tr.t_s, tr.frame / scene.simulate.fps)


def test_default_strip_truth_snap_times_and_kink_speed(tmp_path):
    scene = load_scene(_strip_scene(tmp_path))
    clip = prepare(scene)
    truth = clip.truth
    t_snap = np.array([e["t_snap_s"] for e in truth["events"]])
    assert np.all(np.isfinite(t_snap)) and np.all(np.diff(t_snap) > 0)
    assert t_snap[-1] < clip.t_s[-1]  # the clip runs until every cell has snapped
    kink = truth["kink"]
    assert (kink["direction"], kink["origin_cell"]) == (1, 1)
    assert kink["onset_s"] == t_snap[0]
    assert kink["cells_used"] == list(range(3, 11))
    # about 1 mm/s, like the paper's strip, and the models' steady speed (long chain) within 2 %
    sim = scene.simulate
    steady = discrete_front_speed(sim.beta, sim.L).speed * 13.0 / sim.tau_s
    assert kink["speed_mm_s"] == pytest.approx(steady, rel=0.02)
    assert 0.8 < kink["speed_mm_s"] < 1.3
    # each truth snap time sits between the two frames whose |strain| brackets the threshold
    strain = clip.tracks.strain.to_numpy().reshape(clip.n_frames, -1)
    for i, t in enumerate(t_snap):
        k = int(np.argmax(np.abs(strain[:, i]) >= 0.06))
        assert clip.t_s[k - 1] < t <= clip.t_s[k]


@pytest.mark.parametrize(("touched", "direction"), [(12, -1), (6, 0)])
def test_kink_direction_and_origin(tmp_path, touched, direction):
    # an interior cell has two neighbours holding it up: h_c = 3.02 there (1.70 at an end)
    scene = load_scene(_strip_scene(tmp_path, f"touched = [{touched}]\nh = 4.0\nfps = 2.0\n"))
    truth = prepare(scene).truth
    t_snap = np.array([e["t_snap_s"] for e in truth["events"]])
    assert truth["kink"]["direction"] == direction
    assert truth["kink"]["origin_cell"] == touched
    # either side of the origin the snaps run away from it
    assert np.all(np.diff(t_snap[touched - 1::-1]) > 0)
    assert np.all(np.diff(t_snap[touched - 1:]) > 0)


def test_reference_frame_after_the_start(tmp_path):
    scene = load_scene(_strip_scene(tmp_path, "duration_s = 60.0\nfps = 4.0\n", cells=6,
                                    reference=30))
    clip = prepare(scene)
    strain = clip.tracks.strain.to_numpy().reshape(clip.n_frames, -1)
    assert np.all(strain[30] == 0.0)
    t_snap = [e["t_snap_s"] for e in clip.truth["events"]]
    assert np.sum(np.isfinite(t_snap)) >= 3
    for i, t in enumerate(t_snap):
        if not np.isfinite(t):
            continue
        k = 30 + int(np.argmax(np.abs(strain[30:, i]) >= 0.06))
        assert clip.t_s[k - 1] < t <= clip.t_s[k]


def test_rendering_is_deterministic_per_seed(tmp_path):
    scene = load_scene(_strip_scene(tmp_path, "duration_s = 4.0\nfps = 2.0\nwidth = 320\n"
                                              "height = 180\ndot_px = 8.0\n", cells=4))
    a, b, c = prepare(scene, seed=4), prepare(scene, seed=4), prepare(scene, seed=5)
    for k in (0, a.n_frames - 1):
        assert np.array_equal(a.frame(k), b.frame(k))
        assert not np.array_equal(a.frame(k), c.frame(k))
    assert a.frame(1).std() > 20  # not blank


TINY = """
    duration_s = 3.0
    fps = 5.0
    width = 320
    height = 180
    dot_px = 8.0
    noise = 1.0
    """


@pytest.mark.parametrize("codec", ["ffv1", "mjpg", "mp4v", "h264"])
def test_render_writes_a_clip_that_opencv_decodes(tmp_path, codec):
    if codec == "h264":
        pytest.importorskip("imageio_ffmpeg")
    scene = load_scene(_strip_scene(tmp_path, TINY, cells=4))
    out = tmp_path / "out"
    result = render(scene, out, codec=codec, progress=False)
    assert result.video.parent == out and result.video.exists()
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [result.video.name, "truth.json", "truth_tracks.csv"])  # no temporary files left
    cap = cv2.VideoCapture(str(result.video))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    cap.release()
    assert len(frames) == result.n_frames == 16
    assert frames[0].shape == (180, 320)
    clip = prepare(scene)
    err = np.abs(frames[5].astype(float) - clip.frame(5)).mean()
    assert err < (0.01 if codec == "ffv1" else 3.0), err
    truth = json.loads((out / "truth.json").read_text())
    assert truth["video"] == result.video.name and truth["codec"] == codec
    assert truth["n_frames"] == 16 and truth["fps"] == 5.0
    assert set(truth) >= {"chain", "kink", "events", "strip", "simulate", "scene", "warnings"}
    tracks = pd.read_csv(out / "truth_tracks.csv")
    assert list(tracks.columns[:4]) == ["frame", "t_s", "cell", "strain"]
    assert len(tracks) == 16 * 4
    assert np.allclose(tracks.strain, clip.tracks.strain, atol=1e-9)


def test_strip_that_leaves_the_image_is_a_scene_error(tmp_path):
    scene = load_scene(_strip_scene(tmp_path, TINY + "px_per_mm = 9.0\n", cells=4))
    with pytest.raises(SceneError, match=r"strip\.toml: simulate: the strip leaves"):
        prepare(scene)


def _ring_centroid(image: np.ndarray, x: float, y: float, r: int) -> np.ndarray:
    """Intensity-weighted centroid against the median of the window's border: no knowledge of
    the background, as a tracker would do it."""
    x0, y0 = int(round(x)), int(round(y))
    win = image[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1].astype(float)
    ring = np.concatenate([win[0], win[-1], win[:, 0], win[:, -1]])
    w = np.clip(np.median(ring) - win, 0.0, None)
    yy, xx = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
    return np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])


def test_clip_frames_show_the_truth_strain(tmp_path):
    # rotation, drift and flicker on, noise off: the strain measured on the clip's own frames
    # (drift moves plate and dots together) follows truth_tracks
    scene = load_scene(_strip_scene(tmp_path, """
        rotation_deg = 12.0
        drift_px = [9.0, -5.5]
        noise = 0.0
        fps = 1.0
        width = 640
        height = 360
        """, cells=6))
    clip = prepare(scene)
    tr = clip.tracks
    frames = np.linspace(0, clip.n_frames - 1, 12).astype(int)
    measured, truth = [], []
    for k in frames:
        image = clip.frame(k)
        rows = tr[tr.frame == k]
        d = [np.linalg.norm(_ring_centroid(image, r.x2_px, r.y2_px, 10)
                            - _ring_centroid(image, r.x1_px, r.y1_px, 10))
             for r in rows.itertuples()]
        measured.append(d)
        truth.append(rows.strain.to_numpy())
    measured = np.array(measured) / np.array(measured)[0] - 1.0
    truth = np.array(truth)
    assert np.ptp(truth) > 0.1  # the cells did snap
    assert np.abs(measured - truth).max() < 1e-3


def test_no_snap_below_the_nucleation_threshold(tmp_path):
    # h_c = 1.70 at an end cell (L = 1, beta = 0.05): below it nothing runs
    scene = load_scene(_strip_scene(tmp_path, "h = 1.5\nduration_s = 100.0\nfps = 1.0\n",
                                    cells=6))
    truth = prepare(scene).truth
    assert all(e["t_snap_s"] is None or not np.isfinite(e["t_snap_s"])
               for e in truth["events"])
    assert truth["kink"]["speed_mm_s"] is None and truth["kink"]["origin_cell"] is None
    assert any("no cell snapped" in w for w in truth["warnings"])


def test_dots_that_would_touch_are_a_scene_error(tmp_path):
    scene = load_scene(_strip_scene(tmp_path, TINY.replace("dot_px = 8.0", "dot_px = 34.0"),
                                    cells=4))
    with pytest.raises(SceneError, match=r"strip\.toml: simulate\.dot_px: dots of 34 px"):
        prepare(scene)


def test_negative_seed_is_an_input_error(tmp_path):
    scene = load_scene(_strip_scene(tmp_path, TINY, cells=4))
    with pytest.raises(InputError, match="seed must be an integer >= 0, got -1"):
        render(scene, tmp_path / "out", seed=-1, progress=False)
    assert not (tmp_path / "out").exists()


def test_a_touch_after_the_first_frame(tmp_path):
    """``touch_s``: the strip rests until the touch, then runs as a clip touched at its first
    frame does, its snaps later by exactly the touch time; the truth holds the touch."""
    base = prepare(load_scene(_strip_scene(tmp_path))).truth
    clip = prepare(load_scene(_strip_scene(tmp_path, "touch_s = 4.0\n")))
    strain = clip.tracks.strain.to_numpy().reshape(clip.n_frames, -1)
    assert np.all(strain[clip.t_s <= 4.0] == 0.0) and np.any(strain[clip.t_s > 4.0] != 0.0)
    late = [e["t_snap_s"] for e in clip.truth["events"]]
    early = [e["t_snap_s"] for e in base["events"]]
    assert np.allclose(late, np.add(early, 4.0), atol=1e-6)
    assert clip.truth["chain"]["t_touch_s"] == 4.0 and base["chain"]["t_touch_s"] == 0.0
    assert clip.truth["kink"]["onset_s"] == pytest.approx(base["kink"]["onset_s"] + 4.0, abs=1e-6)
