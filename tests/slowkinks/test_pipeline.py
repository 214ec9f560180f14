"""The events and fit stages on tracks of known truth (no video): contract files and values."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from fitting.compression import PRIOR_LAG_FRAMES
from models.truss import snap_trajectory
from slowkinks import pipeline
from slowkinks.errors import InputError
from slowkinks.scene import load_scene

CELL_SCENE = """\
kind = "cell"
fps = 10.0
[cell]
dictionary = "DICT_4X4_50"
marker_mm = 12.0
pairs = [[0, 1], [2, 3]]
[camera]
matrix = [[1400.0, 0.0, 960.0], [0.0, 1400.0, 540.0], [0.0, 0.0, 1.0]]
"""
TRUTH = {"beta": 0.05, "tau_s": 10.0, "delta": 1e-3, "A": 13.0, "B": 6.7}


@pytest.fixture(scope="module")
def cell_run(tmp_path_factory):
    """tracks.csv of a snapping pair 1 (the truss, psi noise 0.2 deg) and a still pair 2."""
    root = tmp_path_factory.mktemp("cell")
    (root / "cell.toml").write_text(CELL_SCENE)
    scene = load_scene(root / "cell.toml")
    t = np.arange(1500) / 10.0
    psi = TRUTH["A"] + TRUTH["B"] * snap_trajectory(t / TRUTH["tau_s"], TRUTH["beta"],
                                                    TRUTH["delta"])
    rng = np.random.default_rng(1)
    tables = [
        pd.DataFrame({"frame": np.arange(t.size), "t_s": t, "pair": pair,
                      "psi_deg": y + rng.normal(0.0, 0.2, t.size), "psi_stderr_deg": 0.2})
        for pair, y in ((1, psi), (2, np.full(t.size, -12.0)))
    ]
    out = root / "out"
    out.mkdir()
    pd.concat(tables).to_csv(out / "tracks.csv", index=False)
    pipeline.events(out, scene)
    report = pipeline.fit(out, scene)
    return scene, out, report, t, psi


def test_cell_events_contract(cell_run):
    _, out, _, t, psi = cell_run
    events = pd.read_csv(out / "events.csv", keep_default_na=False)
    assert list(events.columns[:3]) == ["pair", "t_snap_s", "t_snap_stderr_s"]
    assert events["pair"].tolist() == [1, 2]
    # pair 1 crosses zero at the truth's crossing, within one frame; pair 2 never: empty field
    crossing = float(np.interp(0.0, -psi, t))
    assert float(events.loc[0, "t_snap_s"]) == pytest.approx(crossing, abs=0.1)
    assert events.loc[1, "t_snap_s"] == "" and events.loc[1, "t_snap_stderr_s"] == ""


def test_cell_fit_json_contract_and_values(cell_run):
    _, out, report, _, _ = cell_run
    saved = json.loads((out / "fit.json").read_text())
    assert saved == json.loads(json.dumps(report))
    assert isinstance(saved["warnings"], list)
    truss = saved["truss"]
    assert truss["pair"] == 1 and type(truss["pair"]) is int
    for name in ("beta", "tau_s", "delta"):
        assert set(truss[name]) == {"value", "stderr"}
    assert truss["tau_s"]["value"] == pytest.approx(TRUTH["tau_s"], rel=0.05)
    for name in ("beta", "tau_s"):
        q = truss[name]
        assert q["stderr"] > 0 and abs(q["value"] - TRUTH[name]) < 3 * q["stderr"]
    assert "kink" not in saved and "chain" not in saved
    assert (out / "psi.png").stat().st_size > 10_000


def test_new_events_remove_the_stale_fit(cell_run, tmp_path):
    scene, out, _, _, _ = cell_run
    work = tmp_path / "again"
    work.mkdir()
    for name in ("tracks.csv", "events.csv", "fit.json", "psi.png"):
        (work / name).write_bytes((out / name).read_bytes())
    pipeline.events(work, scene)
    assert sorted(p.name for p in work.iterdir()) == ["events.csv", "tracks.csv"]


def test_interrupted_fit_leaves_no_partial_file(cell_run, tmp_path, monkeypatch):
    scene, out, _, _, _ = cell_run
    work = tmp_path / "interrupted"
    work.mkdir()
    for name in ("tracks.csv", "events.csv"):
        (work / name).write_bytes((out / name).read_bytes())

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(json, "dump", interrupt)  # in the middle of writing fit.json
    with pytest.raises(KeyboardInterrupt):
        pipeline.fit(work, scene)
    names = sorted(p.name for p in work.iterdir())
    assert "fit.json" not in names and not [n for n in names if n.startswith(".")]


def test_tracks_not_matching_the_scene(cell_run, tmp_path):
    scene, out, _, _, _ = cell_run
    tracks = pd.read_csv(out / "tracks.csv")
    tracks = tracks[tracks["pair"] == 1]
    (tmp_path / "tracks.csv").write_text(tracks.to_csv(index=False))
    with pytest.raises(InputError, match=r"tracks\.csv: pairs \[1\] do not match"):
        pipeline.events(tmp_path, scene)


STRIP_SCENE = """\
kind = "strip"
fps = 10.0
[strip]
cells = 6
pitch_mm = 13.0
"""


def test_strip_that_never_snapped(tmp_path):
    """Nothing to fit: kink and chain absent, each explained in warnings; plots still drawn."""
    (tmp_path / "strip.toml").write_text(STRIP_SCENE)
    scene = load_scene(tmp_path / "strip.toml")
    t = np.arange(200) / 10.0
    rng = np.random.default_rng(2)
    frames, cells = np.meshgrid(np.arange(t.size), np.arange(1, 7), indexing="ij")
    pd.DataFrame({"frame": frames.ravel(), "t_s": t[frames.ravel()], "cell": cells.ravel(),
                  "strain": rng.normal(0.0, 0.001, frames.size)}).to_csv(
        tmp_path / "tracks.csv", index=False)
    pipeline.events(tmp_path, scene)
    events = pd.read_csv(tmp_path / "events.csv")
    assert events["t_snap_s"].isna().all() and events["x_mm"].tolist() == [0, 13, 26, 39, 52, 65]
    report = pipeline.fit(tmp_path, scene)
    saved = json.loads((tmp_path / "fit.json").read_text())
    assert "kink" not in saved and "chain" not in saved
    assert any(w.startswith("kink: not fitted") for w in saved["warnings"])
    assert any(w.startswith("chain: not fitted") for w in saved["warnings"])
    for name in pipeline.PLOTS["strip"]:
        assert (tmp_path / name).stat().st_size > 5_000
    text = pipeline.summary(report, tmp_path)
    assert "kink speed" not in text and "warning: kink: not fitted" in text


def test_reference_error_widens_the_snap_stderr(tmp_path):
    """tracks.csv's strain_ref_stderr (an offset common to a cell's frames) reaches
    detect_snaps as offset_sigma: t_snap_stderr_s covers a zero that is off by that much."""
    (tmp_path / "strip.toml").write_text(STRIP_SCENE)
    scene = load_scene(tmp_path / "strip.toml")
    t = np.arange(600) / 10.0
    rng = np.random.default_rng(4)
    frames, cells = np.meshgrid(np.arange(t.size), np.arange(1, 7), indexing="ij")
    t_snap = 10.0 + 7.0 * (cells - 1)
    strain = 0.12 / (1 + np.exp(-(t[frames] - t_snap) / 3.0)) - 0.12 / (1 + np.exp(t_snap / 3))
    table = pd.DataFrame({"frame": frames.ravel(), "t_s": t[frames.ravel()],
                          "cell": cells.ravel(),
                          "strain": (strain + rng.normal(0.0, 0.0005, strain.shape)).ravel(),
                          "strain_stderr": 0.0005})
    table.to_csv(tmp_path / "tracks.csv", index=False)
    pipeline.events(tmp_path, scene)
    plain = pd.read_csv(tmp_path / "events.csv")
    # as the tracker writes it: strain_stderr holds the reference part too
    table["strain_ref_stderr"] = 0.002
    table["strain_stderr"] = np.hypot(0.0005, 0.002)
    table.to_csv(tmp_path / "tracks.csv", index=False)
    pipeline.events(tmp_path, scene)
    wide = pd.read_csv(tmp_path / "events.csv")
    # the times do not move: the frame-to-frame noise seen by the events is still 0.0005
    assert np.allclose(wide["t_snap_s"], plain["t_snap_s"])
    slope = 0.12 / 12.0  # at the 0.06 threshold (mid-step) the logistic rises by jump / 4w
    expect = np.hypot(plain["t_snap_stderr_s"], 0.002 / slope)
    assert np.allclose(wide["t_snap_stderr_s"], expect, rtol=0.05)


def test_noise_level_leaves_the_reference_part_to_the_offset():
    """strain_stderr holds the reference frame's error too; counted as frame-to-frame noise it
    would be counted twice (once as noise, once as offset_sigma)."""
    n_t = 50
    stderr = np.full((n_t, 2), np.hypot(0.0005, 0.002))
    ref = np.column_stack([np.full(n_t, 0.002), np.full(n_t, np.nan)])  # cell 2: not reported
    stderr[:, 1] = 0.0007
    series = pipeline.Series(np.arange(n_t) / 10.0, np.arange(n_t), np.array([1, 2]),
                             np.zeros((n_t, 2)), stderr, ref)
    assert np.allclose(pipeline._noise_level(series), [0.0005, 0.0007])
    assert np.allclose(pipeline._per_series(series.ref_stderr), [0.002, 0.0])


def _lagged_strip(tmp_path, gop: int):
    """tracks.csv of six logistic snaps seen through a codec that holds its inter frames 0.3 s
    behind the scene, with a keyframe every ``gop`` frames; the scene and the true times."""
    (tmp_path / "strip.toml").write_text(STRIP_SCENE)
    scene = load_scene(tmp_path / "strip.toml")
    t = np.arange(1500) / 10.0
    frames, cells = np.meshgrid(np.arange(t.size), np.arange(1, 7), indexing="ij")
    t_snap = 20.0 + 20.0 * (cells[0] - 1)
    key = np.arange(t.size) % gop == 0
    seen = np.where(key, t, t - 0.3)[:, None]
    strain = -0.12 / (1 + np.exp(-(seen - t_snap) / 7.5))
    strain = strain + np.random.default_rng(5).normal(0.0, 3e-4, strain.shape)
    pd.DataFrame({"frame": frames.ravel(), "t_s": t[frames.ravel()], "cell": cells.ravel(),
                  "strain": strain.ravel(), "strain_stderr": 3e-4,
                  "keyframe": key[frames.ravel()]}).to_csv(tmp_path / "tracks.csv", index=False)
    return scene, t_snap


def test_events_take_out_the_codec_lag(tmp_path):
    scene, t_snap = _lagged_strip(tmp_path, 250)
    pipeline.events(tmp_path, scene)
    events = pd.read_csv(tmp_path / "events.csv")
    late = events["t_snap_s"].to_numpy() - t_snap
    assert np.abs(late).max() < 0.1  # 3 frames late without the correction
    assert events["message"].str.contains("compression lag").all()
    report: dict = {"warnings": []}
    pipeline._codec_report(pipeline.read_tracks(tmp_path, scene), report, "strip")
    assert report["warnings"] == []
    assert report["codec"]["lag_s"]["value"] == pytest.approx(0.3, abs=0.1)
    assert report["codec"]["keyframes_every"] == 250 and not report["codec"]["removed"]


def test_fit_warns_when_the_codec_lag_cannot_be_measured(tmp_path):
    """(fit writes these warnings into fit.json; the chain fit itself is tested elsewhere)"""
    scene, _ = _lagged_strip(tmp_path, 10_000)  # one keyframe: nothing to measure at
    report: dict = {"warnings": []}
    pipeline._codec_report(pipeline.read_tracks(tmp_path, scene), report, "strip")
    warnings = report["warnings"]
    assert len(warnings) == 1 and warnings[0].startswith("codec:") and "codec" not in report
    assert "cannot be measured" in warnings[0]
    assert f"assumed 0 +- {PRIOR_LAG_FRAMES:g} frames" in warnings[0]


def test_an_unmeasured_codec_lag_widens_the_snaps_and_the_strain(tmp_path):
    """One keyframe (a clip shorter than libx264's default spacing): the snaps, 3 frames late,
    come within 2 of their stderr (1.2 to 1.3; before: 28 to 34 stderr late), and the track
    stage puts the prior lag x velocity into the moving samples' stderr; an all-intra clip
    keeps both."""
    scene, t_snap = _lagged_strip(tmp_path, 10_000)
    pipeline.events(tmp_path, scene)
    events = pd.read_csv(tmp_path / "events.csv")
    z = (events["t_snap_s"].to_numpy() - t_snap) / events["t_snap_stderr_s"].to_numpy()
    assert np.all((z > 0) & (z < 2)) and events["message"].str.contains("unmeasured").all()
    tracks = pd.read_csv(tmp_path / "tracks.csv")
    done = pipeline._undo_codec_lag(tracks.drop(columns="keyframe"),
                                    tracks.groupby("frame")["keyframe"].first().to_numpy(bool),
                                    "strip")
    assert not done["lag_correction"].any() and (done["lag_stderr"][done["frame"] == 0] == 0).all()
    moving = done["t_s"].sub(t_snap[done["cell"] - 1]).abs() < 2.0
    # 2.5 frames (0.25 s) x 0.004 per s = 0.001 at the snaps
    assert done.loc[moving, "lag_stderr"].between(8e-4, 1.1e-3).all()
    assert (done.loc[moving, "strain_stderr"] > 8e-4).all()
    intra = pipeline._undo_codec_lag(tracks.drop(columns="keyframe"),
                                     np.ones(tracks["frame"].max() + 1, bool), "strip")
    assert "lag_stderr" not in intra and np.all(intra["strain_stderr"] == 3e-4)
    scene, _ = _lagged_strip(tmp_path, 1)
    pipeline.events(tmp_path, scene)
    assert not pd.read_csv(tmp_path / "events.csv")["message"].str.contains(
        "unmeasured").any()


def test_an_unmeasured_codec_lag_moves_the_kinks_onset_not_its_speed(tmp_path, monkeypatch):
    """The prior on the lag is one shift of every snap: the kink's speed comes out as from the
    snaps' own stderr, its onset's stderr carries the prior (the chain fit is tested
    elsewhere: here it is left out)."""
    import types

    import fitting.chain_fit
    from fitting.kink import fit_kink

    monkeypatch.setattr(fitting.chain_fit, "fit_chain",
                        lambda *a, **k: types.SimpleNamespace(warnings=[], values=dict))
    scene, _ = _lagged_strip(tmp_path, 10_000)
    pipeline.events(tmp_path, scene)
    table = pipeline.read_events(tmp_path, scene)
    report: dict = {"warnings": []}
    pipeline._fit_strip(pipeline.read_tracks(tmp_path, scene), table, scene, report, False)
    prior = PRIOR_LAG_FRAMES / 10.0
    own = np.sqrt(table["t_snap_stderr_s"].to_numpy() ** 2 - prior**2)
    plain = fit_kink(table["x_mm"].to_numpy(), table["t_snap_s"].to_numpy(), own,
                     cells=table["cell"].to_numpy(), n_cells=6)
    assert report["kink"]["speed_mm_s"]["stderr"] == pytest.approx(plain.stderr, rel=1e-9)
    assert report["kink"]["onset_s"]["stderr"] == pytest.approx(
        np.hypot(plain.onset_stderr_s, prior), rel=1e-9)


def test_cell_events_and_fit_use_psi_per_frame(cell_run, tmp_path):
    """With the tracker's per-frame psi in tracks.csv, the snap and the truss fit come from it
    (independent errors, each frame's own stderr), not from the smoothed psi_deg."""
    scene, out, report, _, _ = cell_run
    tracks = pd.read_csv(out / "tracks.csv")
    expected = pd.read_csv(out / "events.csv")
    tracks["psi_frame_deg"] = tracks["psi_deg"]
    tracks["psi_frame_stderr_deg"] = tracks["psi_stderr_deg"]
    tracks["psi_deg"] = tracks["psi_deg"] + 3.0  # a smoothed series that is off
    tracks.to_csv(tmp_path / "tracks.csv", index=False)
    pipeline.events(tmp_path, scene)
    events = pd.read_csv(tmp_path / "events.csv")
    assert events["t_snap_s"][0] == pytest.approx(expected["t_snap_s"][0], abs=1e-6)
    truss = pipeline.fit(tmp_path, scene)["truss"]
    for name in ("beta", "tau_s", "delta"):
        assert truss[name]["value"] == pytest.approx(report["truss"][name]["value"], rel=1e-6)


def test_fit_says_where_the_video_does_not_decide_psis_sign(cell_run, tmp_path):
    """tracks.csv's mirror_nats reaches fit.json: pair 1 with next to no evidence for its sign
    (a face-on long lens through strong compression) is named, pair 2 with ample is not, and
    a tracks.csv without the column gives no such warning."""
    scene, out, report, _, _ = cell_run
    assert not any(w.startswith("psi sign") for w in report["warnings"])
    tracks = pd.read_csv(out / "tracks.csv")
    tracks["mirror_nats"] = np.where(tracks["pair"] == 1, 0.01, 50.0)
    tracks.to_csv(tmp_path / "tracks.csv", index=False)
    pipeline.events(tmp_path, scene)
    signs = [w for w in pipeline.fit(tmp_path, scene)["warnings"] if w.startswith("psi sign")]
    assert len(signs) == 1 and "pair 1" in signs[0], signs


def test_fit_names_a_lens_distortion_the_scene_leaves_out(cell_run, tmp_path):
    """tracks.csv's lens_k1 (tracking.aruco.lens_bow, from the track stage) reaches fit.json as
    `camera: ...` where the markers' edges bow beyond chance (k1 -0.33 +- 0.07, helper A3's
    reading of a k1 -0.35 lens left out of the scene), not where the bow is within it or the
    column is absent (an older tracks.csv)."""
    scene, out, report, _, _ = cell_run
    assert not any(w.startswith("camera") for w in report["warnings"])
    tracks = pd.read_csv(out / "tracks.csv")
    for k1, stderr, named in ((-0.33, 0.07, True), (0.04, 0.07, False), (np.nan, np.nan, False)):
        tracks["lens_k1"], tracks["lens_k1_stderr"] = k1, stderr
        tracks.to_csv(tmp_path / "tracks.csv", index=False)
        pipeline.events(tmp_path, scene)
        lens = [w for w in pipeline.fit(tmp_path, scene)["warnings"] if w.startswith("camera")]
        assert len(lens) == int(named), (k1, lens)
        if named:
            assert "-0.33" in lens[0] and "distortion" in lens[0]


def test_strip_touched_after_the_clip_started(tmp_path):
    """A clip started 8 s before the touch (most are): the chain fit finds the touch time on
    the clip's clock and the parameters as without the lead-in (``slowkinks render``'s
    ``touch_s``; the truth's strain plus noise of 0.001, through the events and fit stages)."""
    from slowkinks.render.clips import prepare

    (tmp_path / "strip.toml").write_text(STRIP_SCENE + "[simulate]\ntouch_s = 8.0\n")
    scene = load_scene(tmp_path / "strip.toml")
    clip = prepare(scene)
    tracks = clip.tracks[["frame", "t_s", "cell", "strain"]].copy()
    tracks["strain"] += np.random.default_rng(4).normal(0.0, 0.001, len(tracks))
    tracks.to_csv(tmp_path / "tracks.csv", index=False)
    pipeline.events(tmp_path, scene)
    chain = pipeline.fit(tmp_path, scene)["chain"]
    truth = clip.truth["chain"]
    for name in ("beta", "L", "tau_s", "h", "t_touch_s"):
        q = chain[name]
        assert abs(q["value"] - truth[name]) < 2.5 * q["stderr"], (name, q, truth[name])
    assert abs(chain["t_touch_s"]["value"] - 8.0) < 0.5


def test_a_touched_cell_hidden_from_the_touch_on_is_named(tmp_path):
    """A finger left on the touched cell (cell 1) from the touch to the end: its strain is empty
    there, the kink starts from cell 2, and fit.json says that cell 1 may be the touched one;
    with cell 1 seen, no such warning."""
    from slowkinks.render.clips import prepare

    (tmp_path / "strip.toml").write_text(STRIP_SCENE + "[simulate]\ntouch_s = 8.0\n")
    scene = load_scene(tmp_path / "strip.toml")
    clip = prepare(scene)
    tracks = clip.tracks[["frame", "t_s", "cell", "strain"]].copy()
    tracks["strain"] += np.random.default_rng(5).normal(0.0, 0.001, len(tracks))
    for hidden, folder in ((True, tmp_path / "hidden"), (False, tmp_path / "seen")):
        folder.mkdir()
        part = tracks.copy()
        if hidden:
            part.loc[(part["cell"] == 1) & (part["t_s"] >= 8.0), "strain"] = np.nan
        part.to_csv(folder / "tracks.csv", index=False)
        pipeline.events(folder, scene)
        report = pipeline.fit(folder, scene)
        named = [w for w in report["warnings"] if "may be the touched cell" in w]
        if hidden:
            assert report["kink"]["origin_cell"] == 2
            assert len(named) == 1 and "cell 1 beside the origin" in named[0], report["warnings"]
        else:
            assert report["kink"]["origin_cell"] == 1 and not named, report["warnings"]
