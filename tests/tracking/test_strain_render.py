"""track_strip on clips of the team's renderer (slowkinks.render), a look it was not built on."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tracking.dots import track_strip
from tracking.frames import open_frames

render_strip = pytest.importorskip("slowkinks.render.strip")

SAMPLE = Path(__file__).resolve().parents[2] / "data_samples"


def _clip(rotation, *, n_frames=30, dot_px=12.0, seed=0, hidden=None, plate_width_mm=None):
    a = np.radians(rotation)  # a portrait frame for a steep strip: dots 3 diameters apart
    size = (320, 480) if abs(np.sin(a)) > abs(np.cos(a)) + 1e-9 else (480, 320)
    layout = render_strip.StripLayout.fit(size, 6, 13.0, rotation_deg=rotation,
                                          margin_px=(30, 30), plate_width_mm=plate_width_mm)
    bg = render_strip.strip_background(layout, size, seed=seed)
    t = np.arange(n_frames)[:, None]
    strain = -0.03 * (1 + np.tanh((t - 8 - 3 * np.arange(6)[None]) / 10.0))
    strain -= strain[0]
    frames, dots = [], []
    for i in range(n_frames):
        hide = [hidden[:2]] if hidden and hidden[2] <= i <= hidden[3] else []
        img, d = render_strip.draw_strip_frame(layout, strain[i], size=size, dot_px=dot_px,
                                               background=bg, blur=1.0, noise=3.0,
                                               hidden=hide, offset_px=(0.2 * i, -0.1 * i),
                                               seed=seed * 1000 + i)
        frames.append(img)
        dots.append(d)
    dots = np.stack(dots)  # (n, cell, dot, xy), cells numbered by the renderer per DESIGN 4
    dist = np.linalg.norm(dots[:, :, 1] - dots[:, :, 0], axis=2)
    return np.stack(frames), dist / dist[0] - 1


@pytest.mark.parametrize("rotation", [0.0, 30.0, 60.0, 90.0, 135.0])
def test_rotated_strip_numbering_and_bar(rotation):
    frames, truth = _clip(rotation, seed=int(rotation))
    df = track_strip(frames, n_cells=6)
    s = df.pivot(index="frame", columns="cell", values="strain").to_numpy()
    # a wrong cell number would put another cell's snap here, errors of order 0.01
    assert float(np.sqrt(np.mean((s - truth)[1:] ** 2))) <= 0.001


def test_narrow_plate_dots_near_its_edges():
    """A plate 12.5 mm wide for dots 7.8 mm apart: each dot's edge 5 px from the plate's, the
    dark bench in much of each patch's background ring and in the rim of its window. The
    ring's plane was a ramp from bench to plate: strain RMS 0.0022 here (0.0046 on a 640 x 360
    clip with a plate of 11.5 mm through `slowkinks analyze`, snaps 4.3 frames late); now
    0.00053, as on a plate of 13 mm (0.0033 before)."""
    frames, truth = _clip(15.0, seed=3, plate_width_mm=12.5)
    df = track_strip(frames, n_cells=6)
    s = df.pivot(index="frame", columns="cell", values="strain").to_numpy()
    assert float(np.sqrt(np.mean((s - truth)[1:] ** 2))) <= 0.0008


def test_hidden_dot_on_rendered_clip():
    frames, truth = _clip(20.0, hidden=(4, 0, 10, 16), seed=5)
    df = track_strip(frames, n_cells=6)
    s = df.pivot(index="frame", columns="cell", values="strain").to_numpy()
    assert np.isnan(s[10:17, 3]).all() and np.isfinite(np.delete(s, 3, axis=1)).all()
    assert np.isfinite(s[17:, 3]).all()
    assert float(np.sqrt(np.nanmean((s - truth)[1:] ** 2))) <= 0.001


def test_sample_clip_h264():
    """The shipped 12-cell sample (H.264 crf 23, 960 x 540): its first 300 frames, two snaps."""
    truth = pd.read_csv(SAMPLE / "strip12_truth_tracks.csv")
    df = track_strip(open_frames(SAMPLE / "strip12.mp4").iter_range(0, 300), n_cells=12)
    m = df.merge(truth, on=["frame", "cell"], suffixes=("", "_true"))
    # a few intact dots look covered through the codec's blocks (tracking.dots._SelfLikeness)
    assert len(m) == 300 * 12 and df["found"].mean() >= 0.995
    assert np.allclose(m["t_s"], m["t_s_true"], atol=1e-6)
    err = m["strain"] - m["strain_true"]
    assert float(np.sqrt(np.nanmean(err**2))) <= 0.001
    # the stated error covers the truth at about its level through the codec: 0.86 when only
    # d's scatter about local trends scaled it, 0.92 with the mid-points' (the rest is the
    # codec's lag, which the pipeline's track stage takes out)
    late = (m["frame"] > 0) & np.isfinite(err)
    inside = np.abs(err[late]) <= 1.96 * m.loc[late, "strain_stderr"]
    assert 0.9 <= inside.mean() <= 0.98, inside.mean()
    assert m.loc[m.cell == 1, "strain_true"].abs().max() > 0.06  # cell 1 did snap in there
