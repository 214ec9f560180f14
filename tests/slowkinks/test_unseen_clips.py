"""Clips unlike the ones the package was developed on (helper C's hunt, session 6): what a
researcher gets when the video does not match what the scene promises. Measured end to end on
the tests' own lab-look generator through `slowkinks analyze` (scripts in the session notes);
the tests here rebuild each case's tracks.csv from logistic snaps, so they run in seconds."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from slowkinks import pipeline
from slowkinks.scene import load_scene

JUMP, WIDTH_S, FPS = 0.12, 0.6, 10.0


def _strip(tmp_path, *, first_frame: int = 0, reference_frame: int = 0, noise: float = 5e-4,
           ref_noise: float = 4e-4):
    """tracks.csv of six cells snapping by JUMP in turn (cell 1 at 8 s, then every 3 s), seen
    from ``first_frame`` on (the clip starts there, frames renumbered from 0), with strain
    measured from ``reference_frame`` of that clip; strain_stderr holds a reference part
    ``ref_noise`` beside the frame noise; returns the scene."""
    (tmp_path / "strip.toml").write_text(
        f'kind = "strip"\nfps = {FPS}\n[strip]\ncells = 6\npitch_mm = 13.0\n'
        f"reference_frame = {reference_frame}\n")
    scene = load_scene(tmp_path / "strip.toml")
    t = (np.arange(300) + first_frame) / FPS
    t_snap = 8.0 + 3.0 * np.arange(6)
    lateral = -JUMP / (1.0 + np.exp(-(t[:, None] - t_snap) / WIDTH_S))  # from the rest state
    d = 1.0 + lateral
    strain = d / d[reference_frame] - 1.0
    strain += np.random.default_rng(first_frame + reference_frame).normal(0, noise, d.shape)
    frames, cells = np.meshgrid(np.arange(t.size), np.arange(1, 7), indexing="ij")
    pd.DataFrame({"frame": frames.ravel(), "t_s": t[frames.ravel()] - t[0],
                  "cell": cells.ravel(), "strain": strain.ravel(),
                  "strain_stderr": np.hypot(noise, ref_noise),
                  "strain_ref_stderr": ref_noise}).to_csv(tmp_path / "tracks.csv", index=False)
    pipeline.events(tmp_path, scene)
    return scene


def _warnings(tmp_path, scene) -> list[str]:
    return pipeline._reference_warnings(pipeline.read_tracks(tmp_path, scene),
                                        pipeline.read_events(tmp_path, scene), scene)


def test_a_clean_reference_gives_no_warning(tmp_path):
    assert _warnings(tmp_path, _strip(tmp_path)) == []


@pytest.mark.parametrize("first_frame", [70, 80])
def test_a_clip_starting_while_the_first_cell_moves_is_named(tmp_path, first_frame):
    """The lab-look clip cut to start while cell 1 snaps: its snap came out 41 frames late and
    the kink 7 % fast, with no word of why (fit.json: only the chain's misfit); cut 3.3 s in,
    cell 1 a quarter of the way down, 21 frames late. Here cell 1 is 16 % (frame 70) or half
    (frame 80) of the way through its jump at the clip's first frame."""
    scene = _strip(tmp_path, first_frame=first_frame)
    events = pd.read_csv(tmp_path / "events.csv")
    assert events["t_snap_s"][0] - (8.0 - first_frame / FPS) > 0.3  # 3 frames late: the trap
    (warning,) = _warnings(tmp_path, scene)
    assert warning.startswith("reference: cell 1's jump")
    assert "already moving at frame 0" in warning and "strip.reference_frame" in warning


def test_a_cell_snapped_before_the_reference_frame_is_named(tmp_path):
    """reference_frame set after cell 1 snapped: cell 1 then never reaches the threshold and
    the kink seemed to start at cell 2 (19 % fast on the lab clip), with the only warning
    that cell 1 never snapped."""
    scene = _strip(tmp_path, reference_frame=110)
    events = pd.read_csv(tmp_path / "events.csv")
    assert np.isnan(events["t_snap_s"][0])
    warnings = _warnings(tmp_path, scene)
    assert warnings[0].startswith("reference: cell 1 reached |strain|")
    assert "before the reference frame (first at frame 0" in warnings[0]
    assert "reference_frame = 110" in warnings[0]


@pytest.mark.parametrize("ref_noise, warned", [(5e-4, False), (2.5e-3, True)])
def test_a_dark_reference_frame_is_named(tmp_path, ref_noise, warned):
    """The lab-look clip with its first frame at 3 % of the light: the tracker found every dot
    there, but the strain's RMS error was 0.0073 (L -10 %), and fit.json said nothing of the
    reference frame. Its part of strain_stderr is what tells."""
    warnings = _warnings(tmp_path, _strip(tmp_path, ref_noise=ref_noise))
    assert bool(warnings) == warned
    if warned:
        assert "frame 0 measures the dots 5.0 times less precisely" in warnings[0]


def test_fit_json_carries_the_reference_warning(tmp_path, monkeypatch):
    """The warnings reach fit.json (the chain fit stubbed out: it is tested elsewhere, and on
    these logistic snaps it takes half a minute)."""
    from types import SimpleNamespace

    from fitting import chain_fit

    scene = _strip(tmp_path, first_frame=80)
    monkeypatch.setattr(chain_fit, "fit_chain",
                        lambda *a, **k: SimpleNamespace(warnings=[], values=lambda: {}))
    pipeline.fit(tmp_path, scene)
    saved = json.loads((tmp_path / "fit.json").read_text())
    assert any(w.startswith("reference: cell 1's jump") for w in saved["warnings"])


CELL_SCENE = """kind = "cell"
fps = 10.0
[cell]
dictionary = "{dictionary}"
marker_mm = 12.0
pairs = {pairs}
[camera]
matrix = [[900.0, 0.0, 160.0], [0.0, 900.0, 120.0], [0.0, 0.0, 1.0]]
"""


@pytest.fixture(scope="module")
def marker_folder(tmp_path_factory):
    """Three frames of a DICT_4X4_50 pair, ids 0 and 1 (the tests' own tile renderer)."""
    import sys
    from pathlib import Path

    import cv2

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tracking"))
    from test_aruco_scene import draw_tiles, hinge_pair

    folder = tmp_path_factory.mktemp("markers")
    k = np.array([[900.0, 0.0, 160.0], [0.0, 900.0, 120.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    for i, psi in enumerate((20.0, 18.0, 15.0)):
        tiles = hinge_pair(psi, offset_mm=9.6, view_deg=(20.0, 10.0, 5.0), distance_mm=150.0)
        cv2.imwrite(str(folder / f"f{i}.png"),
                    draw_tiles((320, 240), k, tiles, 12.0, noise=2.0, rng=rng))
    return folder


@pytest.mark.parametrize("dictionary, pairs, hint", [
    ("DICT_5X5_50", "[[0, 1]]", "markers of another dictionary (DICT_4X4_50 ids [0, 1]): "
     "check cell.dictionary = 'DICT_5X5_50'"),
    ("DICT_4X4_50", "[[2, 3]]", "the clip shows DICT_4X4_50 markers [0, 1]: check cell.pairs"),
])
def test_markers_not_found_says_what_is_in_view(tmp_path, marker_folder, dictionary, pairs,
                                                hint):
    """A scene with the wrong dictionary or ids stopped with "none of the marker ids [0, 1]
    was found", which reads like a lighting or focus problem; now it says what the clip
    shows."""
    from slowkinks.errors import InputError

    (tmp_path / "cell.toml").write_text(CELL_SCENE.format(dictionary=dictionary, pairs=pairs))
    with pytest.raises(InputError) as info:
        pipeline.track(marker_folder, load_scene(tmp_path / "cell.toml"), tmp_path)
    assert hint in str(info.value) and "none of the marker ids" in str(info.value)
    assert not (tmp_path / "tracks.csv").exists()


def test_a_strip_hidden_in_the_first_frames_is_tracked_from_the_reference(tmp_path, caplog):
    """A hand over the strip while the rig is set up: with the scene's reference_frame after
    it, the track stage stopped anyway with "frame 0: found 7 dots, expected 12" (the lab
    clip: now strain 0.0012 RMS from frame 15 on); it now tracks from the reference frame and
    says which frames it left out. With reference_frame = 0 the error stands."""
    import sys
    from pathlib import Path

    import cv2

    from slowkinks.errors import InputError

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tracking"))
    from test_dots_synth import LabScene, lab_clip

    strain = np.zeros((12, 3))
    strain[:, 0] = np.linspace(0.0, -0.05, 12)
    look = LabScene(width=320, height=180, n_cells=3, dot_px=12.0, angle_deg=10.0,
                    drift_px=(0.0, 0.0), stretch=0.0, seed=3)
    frames, truth, centres = lab_clip(look, strain)
    folder = tmp_path / "frames"
    folder.mkdir()
    x, y = centres[0, 1].mean(axis=0).astype(int)  # cell 2
    for i, image in enumerate(frames):
        if i < 4:  # the hand
            cv2.circle(image, (int(x), int(y)), 28, (60, 80, 110), -1, cv2.LINE_AA)
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), image)
    scene_text = 'kind = "strip"\nfps = 10.0\n[strip]\ncells = 3\npitch_mm = 13.0\n'
    (tmp_path / "ref0.toml").write_text(scene_text)
    with pytest.raises(InputError, match="frame 0: found"):
        pipeline.track(folder, load_scene(tmp_path / "ref0.toml"), tmp_path)
    (tmp_path / "ref5.toml").write_text(scene_text + "reference_frame = 5\n")
    # on the package's logger itself: the CLI's tests stop it propagating to pytest's
    pipeline.log.addHandler(caplog.handler)
    try:
        pipeline.track(folder, load_scene(tmp_path / "ref5.toml"), tmp_path)
    finally:
        pipeline.log.removeHandler(caplog.handler)
    assert "frames 0..4 left out (frame 0: found" in caplog.text
    tracks = pd.read_csv(tmp_path / "tracks.csv")
    wide = tracks.pivot(index="frame", columns="cell", values="strain")
    assert wide.index.tolist() == list(range(5, 12))
    expect = (1 + truth[5:]) / (1 + truth[5]) - 1
    assert np.sqrt(np.mean((wide.to_numpy() - expect) ** 2)) < 0.001


def test_the_kink_speed_estimates_designs_slope_on_a_long_strip():
    """Helper D's 40-cell 4K strip (beta 0.05, L = 2, tau 0.25 s, 10 fps): the speed came out
    0.4 % low at z = -5.5, its snaps right to their stderr. The exact snap times are off a line
    over the interior (the launch reaches cell 10, the free end cell 36), and the fit's Huber
    weights (bend at 1.345 stderr) downweighted those cells: its estimand moved off DESIGN's
    slope (the truth's least squares), by more the smaller the noise. Over noise seeds at that
    clip's snap-time stderr (9 ms) and a third of it, the pull is centred and not too small."""
    from fitting.kink import fit_kink
    from models.chain import simulate_chain
    from models.truss import roots
    from slowkinks.render.truth import kink_truth

    n, tau, pitch = 40, 0.25, 13.0
    u_down, _, u_up = roots(0.05)
    sol = simulate_chain(0.05, 2.0, n, [0.0, 200.0], h=6.0, touched=(1,),
                         level=0.5 * (u_up + u_down))
    t_exact = sol.crossing_times * tau
    truth = kink_truth(t_exact, pitch, (1,))["speed_mm_s"]
    x = np.arange(n) * pitch
    rng = np.random.default_rng(40)
    for se in (0.009, 0.003):
        z = []
        for _ in range(20):
            fit = fit_kink(x, t_exact + rng.normal(0.0, se, n), np.full(n, se), n_cells=n)
            z.append((fit.speed_mm_s - truth) / fit.stderr)
        z = np.asarray(z)
        # rms below 1: the stderr count the exact times' own scatter about the line (Birge)
        assert abs(z.mean()) < 0.5 and 0.1 < np.sqrt(np.mean(z**2)) < 1.5, (se, z)
