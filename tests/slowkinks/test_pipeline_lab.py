"""The whole pipeline on clips it was not developed on: the tests' own lab-camera generator
(tests/tracking/test_dots_synth.lab_clip: colour, gamma, vignetting, flicker, clamps with screw
sockets, a textured bench) drawing chain-model strains, encoded as H.264 the way a lab camera
records. Truth: the chain's parameters, its snap times and its kink speed."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from slowkinks import pipeline
from slowkinks.render.clips import prepare
from slowkinks.scene import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tracking"))
from test_dots_synth import LabScene, encode_h264, lab_clip  # noqa: E402

CELLS = 6
TRUTH = {"beta": 0.05, "L": 1.0, "tau_s": 2.0, "h": 3.0}
SIM = f"""kind = "strip"
video = "clip.mp4"
[strip]
cells = {CELLS}
pitch_mm = 13.0
snap_threshold = 0.06
[simulate]
beta = {TRUTH["beta"]}
L = {TRUTH["L"]}
tau_s = {TRUTH["tau_s"]}
h = {TRUTH["h"]}
touched = [1]
g = 0.0137
width = 960
height = 540
fps = 10.0
dot_px = 14.0
"""


@pytest.fixture(scope="module", params=[(25.0, 0), (150.0, 1)], ids=["25deg", "150deg"])
def lab_run(request, tmp_path_factory):
    """One analysed clip per strip angle (150 deg: cell 1 at the other end of the screen)."""
    angle, seed = request.param
    root = tmp_path_factory.mktemp("lab")
    (root / "sim.toml").write_text(SIM)
    clip = prepare(load_scene(root / "sim.toml"))
    strain = clip.tracks.pivot(index="frame", columns="cell", values="strain").to_numpy()
    look = LabScene(width=480, height=270, n_cells=CELLS, dot_px=12.0, angle_deg=angle,
                    seed=seed, drift_px=(0.02, 0.01), stretch=0.0)
    frames, truth_strain, _ = lab_clip(look, strain)
    encode_h264(frames, root / "clip.mp4", fps=clip.fps, crf=23, keyint_s=2.0)
    (root / "scene.toml").write_text(SIM.split("[simulate]")[0])
    scene = load_scene(root / "scene.toml")
    out = root / "out"
    report = pipeline.analyze(root / "clip.mp4", scene, out)
    # the generator numbers cells by the contract; map its columns back to the chain's cells
    order = [int(np.argmin(np.abs(truth_strain[:, [c]] - strain).mean(axis=0)))
             for c in range(CELLS)]
    return clip, order, truth_strain, out, report


def test_lab_clip_strain_and_snaps(lab_run):
    clip, order, truth_strain, out, _ = lab_run
    tracks = pd.read_csv(out / "tracks.csv")
    strain = tracks.pivot(index="frame", columns="cell", values="strain").to_numpy()
    stderr = tracks.pivot(index="frame", columns="cell", values="strain_stderr").to_numpy()
    err = strain - truth_strain
    assert np.isfinite(err).all()
    # 0.0016 here: the bar of 0.001 holds on raw frames (tests/tracking), not through H.264's
    # jitter between keyframes (README), so this guards the figure reached
    assert np.sqrt(np.mean(err**2)) < 0.002
    assert np.mean(np.abs(err) < 1.96 * stderr) > 0.9
    truth_t = np.array([e["t_snap_s"] for e in clip.truth["events"]])[order]
    events = pd.read_csv(out / "events.csv")
    late = (events["t_snap_s"].to_numpy() - truth_t) * clip.fps
    assert abs(np.mean(late)) < 1.0 and np.sqrt(np.mean(late**2)) < 2.0
    assert np.mean(np.abs(late) / clip.fps < 2 * events["t_snap_stderr_s"].to_numpy()) >= 5 / 6


def test_lab_clip_kink_and_chain(lab_run):
    clip, order, _, out, report = lab_run
    fit = json.loads((out / "fit.json").read_text())
    assert fit == json.loads(json.dumps(pipeline._json_ready(report)))
    kink = fit["kink"]["speed_mm_s"]
    truth = clip.truth["kink"]["speed_mm_s"]
    assert abs(kink["value"] - truth) < max(2 * kink["stderr"], 0.01 * truth)
    assert fit["chain"]["touched_cell"] == order.index(0) + 1
    # six cells over 27 s leave beta, tau and h partly traded against each other (beta 11 to
    # 21 % off at 60 and 100 deg, within 2.4 stderr), so the test holds the stated stderr to
    # its word rather than a fixed accuracy; L comes out about 1 % high through H.264 (the
    # codec's lag depends on the speed and bends the snaps), up to 2.8 stderr on these clips
    for name, value in TRUTH.items():
        got = fit["chain"][name]
        assert abs(got["value"] - value) < 3.5 * got["stderr"], name
    assert abs(fit["chain"]["L"]["value"] - 1.0) < 0.05
