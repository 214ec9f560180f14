"""End to end on the shipped samples (data_samples/): analyze's files against the contract and
the samples' truth, bad input (exit 2, one line, nothing written), SIGINT, the real console
script. One analyze run per sample, shared by the tests (module fixtures)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from slowkinks.cli import main
from slowkinks.pipeline import demo_scene_path

REPO = Path(__file__).resolve().parents[2]
SAMPLES = REPO / "data_samples"
STRIP_SCENE = SAMPLES / "strip12.toml"
CELL_SCENE = SAMPLES / "cell.toml"

pytestmark = pytest.mark.slow


def truth_of(scene: Path) -> dict:
    return json.loads((scene.parent / f"{scene.stem}_truth.json").read_text())


def video_of(scene: Path) -> Path:
    import tomllib

    return scene.parent / tomllib.loads(scene.read_text())["video"]


def _rel(value: float, truth: float) -> float:
    return abs(value - truth) / abs(truth)


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """`slowkinks demo` (analyze on the shipped strip) into a fresh folder."""
    out = tmp_path_factory.mktemp("demo") / "slowkinks-demo"
    assert main(["demo", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """The cell sample through the three stages one at a time, as a user re-fitting would."""
    out = tmp_path_factory.mktemp("cell") / "out"
    scene = ["--scene", str(CELL_SCENE)]
    assert main(["track", str(video_of(CELL_SCENE)), *scene, "--out", str(out), "-q"]) == 0
    assert _files(out) == ["tracks.csv"]
    assert main(["events", str(out), *scene, "-q"]) == 0
    assert _files(out) == ["events.csv", "tracks.csv"]
    assert main(["fit", str(out), *scene, "-q"]) == 0
    return out


def test_demo_uses_the_shipped_strip():
    # an installed package carries its own copy of the sample: the same files, not the same path
    found = demo_scene_path()
    assert found.read_bytes() == STRIP_SCENE.read_bytes()
    assert video_of(found).read_bytes() == video_of(STRIP_SCENE).read_bytes()


def test_demo_reports_against_the_samples_truth(demo):
    table = pd.read_csv(demo / "accuracy.csv").set_index("quantity")
    truth = json.loads(STRIP_SCENE.with_name("strip12_truth.json").read_text())
    fit = json.loads((demo / "fit.json").read_text())
    kink = table.loc["kink speed_mm_s"]
    assert kink["truth"] == pytest.approx(truth["kink"]["speed_mm_s"])
    assert kink["value"] == pytest.approx(fit["kink"]["speed_mm_s"]["value"])
    assert abs(kink["z"]) < 2 and abs(kink["error"] / kink["truth"]) < 0.01
    for name in ("beta", "L", "tau_s", "h"):
        assert abs(table.loc[f"chain {name}", "z"]) < 2, name
    series = table.loc["strain (every frame)"]
    assert series["error"] < 0.001 and series["cover95"] > 0.9


def test_strip_outputs_follow_the_contract(demo):
    assert {"tracks.csv", "events.csv", "fit.json", "kymograph.png", "strain.png",
            "snap_times.png"} <= set(_files(demo))
    assert not [n for n in _files(demo) if n.startswith(".")]  # no temporary files left
    tracks = pd.read_csv(demo / "tracks.csv")
    assert list(tracks.columns[:4]) == ["frame", "t_s", "cell", "strain"]
    assert sorted(tracks["cell"].unique()) == list(range(1, 13))
    events = pd.read_csv(demo / "events.csv")
    assert list(events.columns[:4]) == ["cell", "x_mm", "t_snap_s", "t_snap_stderr_s"]
    assert events["cell"].tolist() == list(range(1, 13))
    fit = json.loads((demo / "fit.json").read_text())
    assert set(fit["kink"]) >= {"speed_mm_s", "direction", "origin_cell", "onset_s"}
    assert set(fit["chain"]) >= {"beta", "L", "tau_s", "h", "touched_cell"}
    for part, names in (("kink", ("speed_mm_s", "onset_s")), ("chain", ("beta", "L", "tau_s",
                                                                        "h"))):
        for name in names:
            assert set(fit[part][name]) == {"value", "stderr"}
    for label in (fit["kink"]["direction"], fit["kink"]["origin_cell"],
                  fit["chain"]["touched_cell"]):
        assert type(label) is int
    assert isinstance(fit["warnings"], list)


def test_strip_values_match_the_truth(demo):
    truth = truth_of(STRIP_SCENE)
    fit = json.loads((demo / "fit.json").read_text())
    assert fit["kink"]["direction"] == truth["kink"]["direction"]
    assert fit["kink"]["origin_cell"] == truth["kink"]["origin_cell"]
    assert _rel(fit["kink"]["speed_mm_s"]["value"], truth["kink"]["speed_mm_s"]) < 0.01
    chain = fit["chain"]
    assert chain["touched_cell"] == truth["chain"]["touched_cell"]
    for name in ("beta", "L", "tau_s"):
        assert _rel(chain[name]["value"], truth["chain"][name]) < 0.05, name
        # and within 2 stderr: through H.264 the stderr count each cell's own codec error
        # (the pipeline passes the keyframes to the fit) and the residuals' correlation in time
        assert abs(chain[name]["value"] - truth["chain"][name]) < 2 * chain[name]["stderr"], name
    assert any("leaving out one cell" in w for w in fit["warnings"])
    assert any("correlated in time" in w for w in fit["warnings"])
    # every cell snapped, in the truth's order (snap-time accuracy is the events' own bar)
    events = pd.read_csv(demo / "events.csv")
    true_t = np.array([e["t_snap_s"] for e in truth["events"]])
    assert np.array_equal(np.argsort(events["t_snap_s"].to_numpy()), np.argsort(true_t))
    # the sample is H.264 (crf 23, keyframes 250 frames apart), whose inter frames leave the
    # slow snaps 2.7 frames late; measured at the keyframes and taken out, the lag is gone
    late = (events["t_snap_s"].to_numpy() - true_t) * truth["fps"]
    assert abs(late.mean()) < 1.0
    assert np.mean(np.abs(late) < 2 * events["t_snap_stderr_s"].to_numpy() * truth["fps"]) >= 0.8
    assert events["message"].str.contains("compression lag").all()
    assert fit["codec"]["removed"] and fit["codec"]["keyframes_every"] == 250
    assert 0.2 < fit["codec"]["lag_s"]["value"] < 0.45  # 2.7 frames in the truth
    # the level the cells' inter frames share above the keyframes (the codec's own: 0.00028)
    drift = fit["codec"]["drift"]
    assert abs(drift["value"]) < 0.001 and 0 < drift["stderr"] < 0.001


def test_strip_strain_stderr_covers_the_truth_on_h264(demo):
    """The tracked strain's 95 % interval, widened at the inter-coded frames by the codec lag
    (lag_stderr), covers the rendered truth (0.82 without the lag's part)."""
    tracks = pd.read_csv(demo / "tracks.csv")
    true = pd.read_csv(SAMPLES / "strip12_truth_tracks.csv")
    both = tracks.merge(true, on=["frame", "cell"], suffixes=("", "_true"))
    both = both[both["frame"] > 0]  # the reference frame is exact by construction
    z = (both["strain"] - both["strain_true"]) / both["strain_stderr"]
    assert 0.93 <= np.mean(np.abs(z) < 1.96) <= 0.99
    assert tracks.loc[tracks["frame"] == 0, "keyframe"].all()
    assert (tracks.loc[tracks["keyframe"], "lag_stderr"] == 0).all()
    assert tracks["lag_stderr"].max() > 0.0005


def test_cell_outputs_and_values(cell):
    assert {"tracks.csv", "events.csv", "fit.json", "psi.png"} <= set(_files(cell))
    tracks = pd.read_csv(cell / "tracks.csv")
    assert list(tracks.columns[:4]) == ["frame", "t_s", "pair", "psi_deg"]
    # the track stage's lens check ran (tracking.aruco.lens_bow) and, the sample's camera being
    # its renderer's, found no distortion left out
    k1, k1_se = tracks[["lens_k1", "lens_k1_stderr"]].iloc[0]
    assert abs(k1) < 3 * k1_se + 0.05, (k1, k1_se)
    events = pd.read_csv(cell / "events.csv")
    assert list(events.columns[:3]) == ["pair", "t_snap_s", "t_snap_stderr_s"]
    fit = json.loads((cell / "fit.json").read_text())
    truss = fit["truss"]
    assert type(truss["pair"]) is int and truss["pair"] == 1
    for name in ("beta", "tau_s", "delta"):
        assert set(truss[name]) == {"value", "stderr"}
    truth = truth_of(CELL_SCENE)
    assert _rel(truss["tau_s"]["value"], truth["truss"]["tau_s"]) < 0.05
    assert "kink" not in fit and "chain" not in fit
    assert not any(w.startswith("camera") for w in fit["warnings"]), fit["warnings"]


# --- bad input: exit 2, one line naming the culprit, nothing written ----------------------------


@pytest.fixture(scope="module")
def short_clips(tmp_path_factory):
    """The first 40 frames of each sample (MJPG), so that a failing run is quick."""
    folder = tmp_path_factory.mktemp("short")
    clips = {}
    for name, scene in (("strip", STRIP_SCENE), ("cell", CELL_SCENE)):
        cap = cv2.VideoCapture(str(video_of(scene)))
        path = folder / f"{name}.avi"
        writer = None
        for _ in range(40):
            ok, image = cap.read()
            assert ok
            if writer is None:
                h, w = image.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
            writer.write(image)
        writer.release()
        cap.release()
        clips[name] = path
    return clips


def _scene_variant(tmp_path: Path, scene: Path, old: str, new: str) -> Path:
    text = scene.read_text()
    assert old in text
    path = tmp_path / f"variant_{scene.name}"
    path.write_text(text.replace(old, new))
    return path


def _bad(argv: list[str], out: Path, capsys, *expected: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for word in expected:
        assert word in err[0], (word, err[0])
    assert _files(out) == []


def test_truncated_video(tmp_path, capsys):
    data = video_of(STRIP_SCENE).read_bytes()
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    _bad(["analyze", str(broken), "--scene", str(STRIP_SCENE), "--out", str(out)], out, capsys,
         "broken.mp4")


def test_scene_of_the_wrong_kind(short_clips, tmp_path, capsys):
    out = tmp_path / "out"
    _bad(["analyze", str(short_clips["strip"]), "--scene", str(CELL_SCENE), "--out", str(out)],
         out, capsys, "strip.avi", "marker")
    _bad(["analyze", str(short_clips["cell"]), "--scene", str(STRIP_SCENE), "--out", str(out)],
         out, capsys, "cell.avi", "dots")


def test_markers_of_other_ids(short_clips, tmp_path, capsys):
    scene = _scene_variant(tmp_path, CELL_SCENE, "pairs = [[0, 1], [2, 3]]",
                           "pairs = [[20, 21], [22, 23]]")
    out = tmp_path / "out"
    _bad(["analyze", str(short_clips["cell"]), "--scene", str(scene), "--out", str(out)], out,
         capsys, "cell.avi", "[20, 21, 22, 23]")


def test_strip_with_the_wrong_number_of_dots(short_clips, tmp_path, capsys):
    scene = _scene_variant(tmp_path, STRIP_SCENE, "cells = 12", "cells = 10")
    out = tmp_path / "out"
    _bad(["analyze", str(short_clips["strip"]), "--scene", str(scene), "--out", str(out)], out,
         capsys, "strip.avi", "frame 0", "24 dots")


# --- the real command: a subprocess ---------------------------------------------------------------


def _slowkinks(*args: str, **kwargs) -> subprocess.Popen:
    exe = shutil.which("slowkinks")
    cmd = [exe] if exe else [sys.executable, "-m", "slowkinks"]
    # a shell that started pytest in the background may have left SIGINT ignored
    return subprocess.Popen([*cmd, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT,
                                                                       signal.SIG_DFL), **kwargs)


def test_console_script_bad_video_one_line(tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(video_of(STRIP_SCENE).read_bytes()[:5000])
    proc = _slowkinks("analyze", str(broken), "--scene", str(STRIP_SCENE), "--out",
                      str(tmp_path / "out"))
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert stderr.strip().splitlines() == [stderr.strip()] and "broken.mp4" in stderr
    assert not (tmp_path / "out").exists()


def _interrupt_when(proc: subprocess.Popen, line_starts: str, delay_s: float) -> str:
    """SIGINT ``delay_s`` after the stage announces itself on stderr (-v); returns stderr."""
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if line.startswith(f"slowkinks: {line_starts}"):
            time.sleep(delay_s)
            break
    assert proc.poll() is None, f"finished before it could be interrupted: {''.join(seen)}"
    proc.send_signal(signal.SIGINT)
    _, rest = proc.communicate(timeout=60)
    return "".join(seen) + rest


def test_sigint_during_analyze_leaves_no_partial_file(tmp_path):
    out = tmp_path / "out"
    proc = _slowkinks("analyze", "--scene", str(STRIP_SCENE), "--out", str(out), "-v")
    stderr = _interrupt_when(proc, "tracking", 1.0)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    assert _files(out) == []


def test_sigint_during_fit_leaves_the_stage_inputs_whole(demo, tmp_path):
    for name in ("tracks.csv", "events.csv"):
        shutil.copy(demo / name, tmp_path / name)
    proc = _slowkinks("fit", str(tmp_path), "--scene", str(STRIP_SCENE), "-v")
    stderr = _interrupt_when(proc, "fitting", 0.5)
    assert proc.returncode == 130, stderr
    assert _files(tmp_path) == ["events.csv", "tracks.csv"]  # no fit.json, plots or temp files
    for name in ("tracks.csv", "events.csv"):
        assert (tmp_path / name).read_bytes() == (demo / name).read_bytes()


def test_readme_commands():
    readme = (REPO / "README.md").read_text()
    assert "pip install . && slowkinks demo" in readme
    assert "./slowkinks-demo/" in readme
    assert os.path.isfile(REPO / ".ci" / "run")
