"""Codec lag benchmark: snap times and strains from H.264 encodes of one strip, with and
without the lag measured at keyframes (fitting.compression) taken out.

    python -m benchmarks.compression            # both tables
    python -m benchmarks.compression --only codec_lag_lab
    python -m benchmarks.compression --only snap_stderr
    python -m benchmarks.compression --only codec_drift
    python -m benchmarks.compression --quick    # small strips, a few encodes

Table ``codec_lag``: per encode (libx264 settings, keyframe spacing), the lag the pipeline
measured (frames, with stderr); snap-time error against the render's truth in frames (mean, RMS,
share within one frame, share within 2 stated stderr) for the plain series (``plain_*``: the
tracker's strain, detect_snaps) and after the pipeline's track and events stages
(``comp_*``); strain RMS error and the share of samples whose 95 % interval covers the truth,
plain and corrected; the time of the lag measurement and correction against the tracking
time of the same clip (``cost_ratio``); and the delay against the phase after the last keyframe
(``delay_1`` .. ``delay_21_up``, frames: the tracked strain minus the render's truth regressed
on minus the truth's velocity per phase bin, an offset per cell).

Table ``codec_lag_lab``: the same at lab cameras' rates (25 and 30 fps) on the tests'
independent lab-look generator (``tests/tracking/test_dots_synth.lab_clip``, chain-model strains
from the renderer's truth), crf 18 and 23 (libx264 preset veryfast, B-frames) with keyframes
every 1 s, 2 s and 250 frames, each against the lossless (FFV1) track of the same frames:
``codec_lag_frames`` is the codec's own lag (the H.264 track minus the lossless one, regressed
on the truth's velocity at inter frames, an offset per cell), ``lossless_*`` the snap errors of
the lossless track (the tracker's part), snap errors against the crossing of the image's truth
strain; ``delay_*`` the delay per phase after the keyframe as in ``codec_lag``, against the
lossless track.

Table ``codec_drift``: the codec's drift (``fitting.compression.keyframe_drift``: a level the
inter-coded frames of every cell share above the keyframes) on the team renderer's 6-cell strip
(helper D's, 20 fps, 268 frames: libx264/x265 at their default keyframe spacing put keyframes
at 0 and 250 only, too few to measure the lag) through libx264 and libx265 encodes, through the
pipeline's track, events and fit stages: ``drift`` the level the pipeline measured (mean over
the measured keyframe intervals, after its shrinkage) and ``codec_drift`` the codec's own (the
tracked strain minus the truth at inter frames, less that at keyframes); strain RMS and 95 %
coverage of the tracker's own values and stderr (``plain_*``) and after the pipeline
(``comp_*``); the snaps' mean lateness (frames), rms z and share within 2 stderr; the chain
fit's tau, L and beta errors (%) and tau's z.

Table ``snap_stderr``: how honest the events' ``t_snap_stderr_s`` and the kink speed's stderr
are, per condition, through the pipeline's track and events stages: the lab look
(``lab_clip``, 6 cells, chain strains, tau 2 s) lossless (FFV1) at 10, 25 and 30 fps over three
seeds and H.264 crf 18 and 23 (keyframes every 2 s) at 25 and 30 fps over two; the team
renderer (``slowkinks.render``, 12 cells, 640 x 360, tau 3 s, 10 fps, FFV1) over ten seeds,
touched at either end; the shipped sample. Per condition: the snaps' rms z = error / stderr,
their share within 2 stderr, RMS error and median stderr in frames, and the rms pull of the
kink speed (``fitting.kink`` on the events, as the fit stage does) against the truth's.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

if __package__ in (None, ""):  # run as a script: make the checkout importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._common import main as run_main  # noqa: E402
from benchmarks._common import write_h264  # noqa: E402
from benchmarks.tracking import _lab_generator  # noqa: E402
from fitting.compression import CompressionLag, lag_correction, measure_lag  # noqa: E402
from fitting.events import detect_snaps  # noqa: E402
from fitting.kink import fit_kink  # noqa: E402
from slowkinks import pipeline  # noqa: E402
from slowkinks.render import prepare, render  # noqa: E402
from slowkinks.render.truth import kink_truth  # noqa: E402
from slowkinks.scene import load_scene  # noqa: E402

SAMPLE = Path(__file__).resolve().parent.parent / "data_samples" / "strip12.toml"
ENCODES = {  # crf and further libx264 options
    "crf 18": (18, []),
    "crf 23": (23, []),
    "crf 28": (28, []),
    "crf 23, no B-frames": (23, ["-bf", "0"]),
    "crf 23, keyframe every 10": (23, ["-g", "10"]),
    "crf 23, zerolatency": (23, ["-tune", "zerolatency"]),
    "crf 23, all intra": (23, ["-g", "1"]),
}
QUICK_ENCODES = ("crf 23", "crf 23, keyframe every 10", "crf 23, all intra")
QUICK_SCENE = {"cells": "6", "width": "480", "height": "270", "dot_px": "10.0", "fps": "5.0"}
# lab-look clips: (name, fps, LabScene keywords); 6 cells, tau 2 s (about 26 s of video)
LAB_CLIPS = (
    ("30 fps, 20 deg, colour, motion blur", 30.0,
     {"angle_deg": 20.0, "seed": 6, "motion_frames": 0.5}),
    ("25 fps, 110 deg, grey, plane tilted 15 deg", 25.0,
     {"angle_deg": 110.0, "seed": 2, "colour": False, "tilt_deg": 15.0}),
)
LAB_ENCODES = ((18, "1 s"), (18, "250"), (23, "1 s"), (23, "2 s"), (23, "250"), (28, "1 s"),
               (28, "250"))
QUICK_LAB_ENCODES = ((23, "1 s"),)
# codec_drift: helper D's 6-cell strip of the team renderer and its encodes (crf, ffmpeg options)
DRIFT_STRIP = """kind = "strip"
[strip]
cells = 6
pitch_mm = 13.0
[simulate]
beta = 0.05
L = 1.0
tau_s = 1.0
h = 3.0
width = 640
height = 360
fps = 20.0
codec = "ffv1"
rotation_deg = 30.0
seed = 2
"""
X265 = ["-c:v", "libx265", "-x265-params", "log-level=error"]
DRIFT_ENCODES = {
    "libx264 crf 20": (20, []),
    "libx264 crf 23": (23, []),
    "libx264 crf 28": (28, []),
    "libx264 crf 23, zerolatency": (23, ["-tune", "zerolatency"]),
    "libx264 crf 23, preset veryfast": (23, ["-preset", "veryfast"]),
    "libx264 crf 23, keyframes every 30": (23, ["-g", "30"]),
    "libx264 crf 23, keyframes every 60": (23, ["-g", "60"]),
    "libx265 crf 28": (28, X265),
}
QUICK_DRIFT_ENCODES = ("libx264 crf 23", "libx264 crf 23, keyframes every 30")


def _scene(quick: bool, folder: Path):
    """The sample's scene, or a small variant of it for the quick run, written to ``folder``."""
    text = SAMPLE.read_text()
    if quick:
        lines = []
        for line in text.splitlines():
            key = line.split("=")[0].strip()
            lines.append(f"{key} = {QUICK_SCENE[key]}" if key in QUICK_SCENE else line)
        text = "\n".join(lines) + "\n"
    path = folder / "scene.toml"
    path.write_text(text)
    return load_scene(path)


def _snap_errors(t_snap: np.ndarray, stderr: np.ndarray, truth: np.ndarray, fps: float) -> dict:
    late = (t_snap - truth) * fps
    return {"mean": np.nanmean(late), "rms": np.sqrt(np.nanmean(late**2)),
            "within_1": np.mean(np.abs(late) < 1.0),
            "cover2": np.mean(np.abs(t_snap - truth) < 2 * stderr)}


def _strain_errors(tracks: pd.DataFrame, truth: pd.DataFrame, plain: bool) -> dict:
    both = tracks.merge(truth, on=["frame", "cell"], suffixes=("", "_true"))
    both = both[both["frame"] > 0]
    strain, stderr = both["strain"], both["strain_stderr"]
    if plain and "lag_correction" in both:
        strain = strain - both["lag_correction"]
        stderr = np.sqrt(np.maximum(stderr**2 - both["lag_stderr"] ** 2, 0.0))
    err = strain - both["strain_true"]
    return {"rms": float(np.sqrt(np.nanmean(err**2))),
            "cover95": float(np.mean(np.abs(err) < 1.96 * stderr))}


# phase bins (frames after the last keyframe) of the delay profile: [start, stop)
_PHASES = ((1, 2), (2, 3), (3, 4), (4, 5), (5, 9), (9, 21), (21, None))


def _delay_profile(tracked: np.ndarray, reference: np.ndarray, truth: np.ndarray,
                   keyframe: np.ndarray) -> dict:
    """Delay (frames) of ``tracked`` (n, k) behind ``reference`` (the lossless track, or the
    truth) per phase bin after the last keyframe: their difference regressed on minus the
    truth's velocity per bin, with an offset per cell (the reference frames differ)."""
    n, k = truth.shape
    keys = np.flatnonzero(keyframe)
    phase = np.arange(n) - keys[np.searchsorted(keys, np.arange(n), "right") - 1]
    bins = np.full(n, len(_PHASES))  # keyframes: a column of their own, left out
    for b, (lo, hi) in enumerate(_PHASES):
        bins[(phase >= lo) & (phase < (hi or n + 1))] = b
    rows, cols = np.nonzero(np.isfinite(tracked - reference) & (np.arange(n) > 0)[:, None])
    design = np.zeros((rows.size, k + len(_PHASES) + 1))
    design[np.arange(rows.size), cols] = 1.0
    design[np.arange(rows.size), k + bins[rows]] = -np.gradient(truth, axis=0)[rows, cols]
    coef = np.linalg.lstsq(design, (tracked - reference)[rows, cols], rcond=None)[0]
    moving = np.abs(design[:, k:-1]).sum(axis=0) > 0
    names = [f"delay_{lo}" if hi == lo + 1 else f"delay_{lo}_{hi - 1 if hi else 'up'}"
             for lo, hi in _PHASES]
    return {name: coef[k + b] if moving[b] else np.nan for b, name in enumerate(names)}


def codec_lag(quick: bool = False) -> pd.DataFrame:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        scene = _scene(quick, folder)
        clip = prepare(scene)
        frames = np.stack([clip.frame(k) for k in range(clip.n_frames)]).astype(np.uint8)
        truth_t = np.array([e["t_snap_s"] for e in clip.truth["events"]], dtype=float)
        truth = clip.tracks.pivot(index="frame", columns="cell", values="strain").to_numpy(float)
        names = QUICK_ENCODES if quick else tuple(ENCODES)
        for name in names:
            crf, extra = ENCODES[name]
            video = write_h264(frames, folder / "clip.mp4", crf=crf, fps=clip.fps,
                               preset="medium", extra=extra)
            out = folder / "out"
            start = time.perf_counter()
            pipeline.track(video, scene, out)
            track_s = time.perf_counter() - start
            tracks = pd.read_csv(out / "tracks.csv")
            pipeline.events(out, scene)
            events = pd.read_csv(out / "events.csv")
            series = pipeline.read_tracks(out, scene)
            key = series.keyframe
            # the lag's measurement and correction alone, timed on the plain series
            raw = series.values
            if "lag_correction" in tracks:  # absent when every frame is a keyframe
                raw = raw - tracks.pivot(index="frame", columns="cell",
                                         values="lag_correction").to_numpy(float)
            sigma = pipeline._noise_level(series)
            start = time.perf_counter()
            lag = measure_lag(series.t_s, raw, key, sigma=sigma)
            lag_correction(series.t_s, raw, key, lag)
            cost_s = time.perf_counter() - start
            plain = detect_snaps(series.t_s, raw, threshold=scene.strip.snap_threshold,
                                 sigma=sigma, offset_sigma=pipeline._per_series(series.ref_stderr))
            p = _snap_errors(np.array([e.t_snap for e in plain]),
                             np.array([e.stderr for e in plain]), truth_t, clip.fps)
            c = _snap_errors(events["t_snap_s"].to_numpy(float),
                             events["t_snap_stderr_s"].to_numpy(float), truth_t, clip.fps)
            sp = _strain_errors(tracks, clip.tracks, plain=True)
            sc = _strain_errors(tracks, clip.tracks, plain=False)
            rows.append({
                "encode": name, "keyframes_every": lag.gop_frames,
                "lag_frames": lag.lag_s * clip.fps, "lag_stderr_frames": lag.stderr_s * clip.fps,
                "keyframes_only": lag.keyframes_only, "drift": _drift(lag),
                "codec_drift": _codec_own_drift(raw, truth, key),
                **{f"plain_{k}": v for k, v in p.items()}, **{f"comp_{k}": v for k, v in c.items()},
                "strain_rms_plain": sp["rms"], "strain_rms_comp": sc["rms"],
                "strain_cover95_plain": sp["cover95"], "strain_cover95_comp": sc["cover95"],
                "track_s": track_s, "cost_ratio": cost_s / track_s,
                **_delay_profile(raw, truth, truth, key),
            })
    table = pd.DataFrame(rows)
    table.attrs["problem"] = (
        f"{scene.strip.cells}-cell strip, {clip.size[0]} x {clip.size[1]}, {clip.n_frames} "
        f"frames at {clip.fps:g} fps, dots {scene.simulate.dot_px:g} px, libx264 preset medium; "
        "snap errors in frames, positive = late")
    return table


def _lab_tau(quick: bool) -> float:
    """The chain's time scale (s) on the lab-look clips: 2 s, about 26 s of video (quick: 1 s)."""
    return 1.0 if quick else 2.0


def _lab_strains(fps: float, n_cells: int, folder: Path, quick: bool) -> np.ndarray:
    """Chain-model strains (n, n_cells) of a strip touched at cell 1, from the renderer's truth."""
    path = folder / "lab_sim.toml"
    path.write_text(f"""kind = "strip"
[strip]
cells = {n_cells}
pitch_mm = 13.0
[simulate]
beta = 0.05
L = 1.0
tau_s = {_lab_tau(quick)}
h = 3.0
touched = [1]
g = 0.0137
fps = {fps}
""")
    tracks = prepare(load_scene(path)).tracks
    return tracks.pivot(index="frame", columns="cell", values="strain").to_numpy(float)


def _lab_clip(lab_clip, sc, fps: float, folder: Path, quick: bool, threshold: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A lab-look clip of the chain's strains (``_lab_strains``): (frames, truth strain (n,
    n_cells) in the contract's cell order, the truth's snap times (s) at ``threshold``)."""
    frames, truth, _ = lab_clip(sc, _lab_strains(fps, sc.n_cells, folder, quick))
    t_true = np.array([e.t_snap for e in detect_snaps(
        np.arange(len(truth)) / fps, truth, threshold=threshold, sigma=1e-7)])
    return frames, truth, t_true


def _write_ffv1(frames: np.ndarray, path: Path, fps: float, sc) -> Path:
    """The frames as a lossless FFV1 clip of the lab scene ``sc``'s size and colour."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps,
                             (sc.width, sc.height), sc.colour)
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def _codec_own_lag(h264: np.ndarray, lossless: np.ndarray, truth: np.ndarray,
                   inter: np.ndarray) -> float:
    """Frames by which the H.264 track trails the lossless one: their difference regressed on
    minus the truth's velocity at inter frames, an offset per cell (the reference frames differ)."""
    v = np.gradient(truth, axis=0)
    num = den = 0.0
    for j in range(truth.shape[1]):
        ok = np.isfinite(h264[:, j] - lossless[:, j]) & inter
        design = np.column_stack([np.ones(np.count_nonzero(ok)), -v[ok, j]])
        coef = np.linalg.lstsq(design, (h264 - lossless)[ok, j], rcond=None)[0]
        weight = float(np.sum(v[ok, j] ** 2))
        num, den = num + coef[1] * weight, den + weight
    return num / den


def codec_lag_lab(quick: bool = False) -> pd.DataFrame:
    LabScene, encode_h264, lab_clip = _lab_generator()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        n_cells = 4 if quick else 6
        scene_path = folder / "scene.toml"
        scene_path.write_text(f'kind = "strip"\n[strip]\ncells = {n_cells}\npitch_mm = 13.0\n')
        scene = load_scene(scene_path)
        for clip_name, fps, kw in LAB_CLIPS[:1] if quick else LAB_CLIPS:
            size = {"width": 320, "height": 180, "dot_px": 12.0} if quick else {}
            sc = LabScene(n_cells=n_cells, drift_px=(0.02, 0.01), stretch=0.0, **size, **kw)
            frames, truth, t_true = _lab_clip(lab_clip, sc, fps, folder, quick,
                                              scene.strip.snap_threshold)
            video = _write_ffv1(frames, folder / "lossless.avi", fps, sc)
            pipeline.track(video, scene, folder / "lossless")
            pipeline.events(folder / "lossless", scene)
            lossless = pipeline.read_tracks(folder / "lossless", scene)
            ll = pd.read_csv(folder / "lossless" / "events.csv")
            ll_err = _snap_errors(ll["t_snap_s"].to_numpy(float),
                                  ll["t_snap_stderr_s"].to_numpy(float), t_true, fps)
            for crf, every in QUICK_LAB_ENCODES if quick else LAB_ENCODES:
                keyint_s = float(every[:-2]) if every.endswith(" s") else int(every) / fps
                video = encode_h264(frames, folder / "clip.mp4", fps=fps, crf=crf,
                                    keyint_s=keyint_s)
                out = folder / "out"
                pipeline.track(video, scene, out)
                pipeline.events(out, scene)
                rows.append({"clip": clip_name, "crf": crf, "keyframes": every,
                             **_lab_row(out, scene, lossless, truth, t_true, fps),
                             **{f"lossless_{k}": ll_err[k] for k in ("mean", "rms")}})
    table = pd.DataFrame(rows)
    table.attrs["problem"] = (
        f"{n_cells}-cell lab-look strip (tests/tracking/test_dots_synth.lab_clip, "
        f"{sc.width} x {sc.height}, dots {sc.dot_px:g} px, drift 0.02 px/frame), chain "
        f"strains (beta 0.05, L 1, tau {_lab_tau(quick):g} s) touched at cell 1, libx264 "
        "preset veryfast; lags and snap errors in frames, positive = late")
    return table


def _lab_row(out: Path, scene, lossless, truth: np.ndarray, t_true: np.ndarray, fps: float
             ) -> dict:
    """One codec_lag_lab row's measured columns for the pipeline's output in ``out``."""
    series = pipeline.read_tracks(out, scene)
    raw, stderr = series.values, series.stderr
    if series.lag_correction is not None:
        raw = raw - series.lag_correction
        stderr = np.sqrt(np.maximum(stderr**2 - series.lag_stderr**2, 0.0))
    sigma = pipeline._noise_level(series)
    lag = measure_lag(series.t_s, raw, series.keyframe, sigma=sigma)
    plain = detect_snaps(series.t_s, raw, threshold=scene.strip.snap_threshold, sigma=sigma,
                         offset_sigma=pipeline._per_series(series.ref_stderr))
    p = _snap_errors(np.array([e.t_snap for e in plain]), np.array([e.stderr for e in plain]),
                     t_true, fps)
    events = pd.read_csv(out / "events.csv")
    c = _snap_errors(events["t_snap_s"].to_numpy(float),
                     events["t_snap_stderr_s"].to_numpy(float), t_true, fps)
    later = np.arange(len(truth)) > 0
    strain = {}
    for name, values, err in (("plain", raw, stderr), ("comp", series.values, series.stderr)):
        miss = (values - truth)[later]
        ok = np.isfinite(miss)
        strain[f"strain_rms_{name}"] = float(np.sqrt(np.mean(miss[ok] ** 2)))
        strain[f"strain_cover95_{name}"] = float(np.mean(np.abs(miss[ok])
                                                         < 1.96 * err[later][ok]))
    return {"keyframes_every": lag.gop_frames, "n_frames": len(series.t_s),
            "codec_lag_frames": _codec_own_lag(raw, lossless.values, truth, ~series.keyframe),
            **_delay_profile(raw, lossless.values, truth, series.keyframe),
            "lag_frames": lag.lag_s * fps, "lag_stderr_frames": lag.stderr_s * fps,
            "drift": _drift(lag), "codec_drift": _codec_own_drift(raw, lossless.values,
                                                                   series.keyframe),
            **{f"plain_{k}": v for k, v in p.items()}, **{f"comp_{k}": v for k, v in c.items()},
            **strain}


def _drift(lag: CompressionLag) -> float:
    """The drift level the pipeline took out (mean over the measured keyframe intervals), NaN
    if none."""
    return float(np.mean(lag.drift.offset[lag.drift.measured])) if lag.drift is not None else np.nan


def _codec_own_drift(tracked: np.ndarray, reference: np.ndarray, keyframe: np.ndarray) -> float:
    """The codec's drift: the mean of the tracked series minus a reference of the same frames
    (the truth, or a lossless track) at inter frames, less that at keyframes past the first."""
    inter = ~np.asarray(keyframe, dtype=bool)
    if not inter.any():
        return np.nan
    miss = tracked - reference
    key = ~inter
    key[0] = False  # the reference frame: 0 by construction
    return float(np.nanmean(miss[inter]) - (np.nanmean(miss[key]) if key.any() else 0.0))


def codec_drift(quick: bool = False) -> pd.DataFrame:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "strip6.toml").write_text(DRIFT_STRIP)
        scene = load_scene(folder / "strip6.toml")
        clip = prepare(scene)
        frames = np.stack([clip.frame(k) for k in range(clip.n_frames)]).astype(np.uint8)
        truth_t = np.array([e["t_snap_s"] for e in clip.truth["events"]], dtype=float)
        truth = clip.tracks.pivot(index="frame", columns="cell", values="strain").to_numpy(float)
        chain = clip.truth["chain"]
        for name in QUICK_DRIFT_ENCODES if quick else tuple(DRIFT_ENCODES):
            crf, extra = DRIFT_ENCODES[name]
            video = write_h264(frames, folder / "clip.mp4", crf=crf, fps=clip.fps,
                               preset="medium", extra=extra)
            out = folder / "out"
            pipeline.track(video, scene, out)
            pipeline.events(out, scene)
            report = pipeline.fit(out, scene)
            series = pipeline.read_tracks(out, scene)
            raw, stderr = series.values, series.stderr
            if series.lag_correction is not None:
                raw = raw - series.lag_correction
                stderr = np.sqrt(np.maximum(stderr**2 - series.lag_stderr**2, 0.0))
            lag = measure_lag(series.t_s, raw, series.keyframe,
                              sigma=pipeline._noise_level(series))
            events = pd.read_csv(out / "events.csv")
            late = (events["t_snap_s"].to_numpy(float) - truth_t) * clip.fps
            z = late / (events["t_snap_stderr_s"].to_numpy(float) * clip.fps)
            row = {"encode": name, "keyframes": int(np.count_nonzero(series.keyframe)),
                   "drift": _drift(lag),
                   "codec_drift": _codec_own_drift(raw, truth[series.frames], series.keyframe)}
            later = series.frames > 0
            for part, values, err in (("plain", raw, stderr), ("comp", series.values,
                                                                series.stderr)):
                miss = (values - truth[series.frames])[later]
                ok = np.isfinite(miss)
                row[f"{part}_rms"] = float(np.sqrt(np.mean(miss[ok] ** 2)))
                row[f"{part}_cover95"] = float(np.mean(np.abs(miss[ok]) < 1.96 * err[later][ok]))
            row.update({"snap_late": float(np.nanmean(late)),
                        "snap_rms_z": float(np.sqrt(np.nanmean(z**2))),
                        "snap_within_2se": float(np.mean(np.abs(z[np.isfinite(z)]) < 2))})
            fitted = report.get("chain", {})
            for key in ("tau_s", "L", "beta"):
                row[f"{key}_err_pct"] = (100.0 * (fitted[key]["value"] / chain[key] - 1.0)
                                         if key in fitted else np.nan)
            row["tau_z"] = ((fitted["tau_s"]["value"] - chain["tau_s"])
                            / fitted["tau_s"]["stderr"] if "tau_s" in fitted else np.nan)
            rows.append(row)
    table = pd.DataFrame(rows)
    table.attrs["problem"] = (
        f"team renderer's 6-cell strip, {clip.size[0]} x {clip.size[1]}, {clip.n_frames} frames "
        f"at {clip.fps:g} fps, preset medium unless stated; strain RMS in strain, snaps in "
        "frames (positive = late), chain errors in %")
    return table


# the team renderer's strip for snap_stderr: {seed}, {touched}, {rotation} filled per clip
TEAM_STRIP = """kind = "strip"
[strip]
cells = 12
pitch_mm = 13.0
[simulate]
beta = 0.05
L = 1.0
tau_s = 3.0
h = 3.0
touched = [{touched}]
g = 0.0137
width = 640
height = 360
fps = 10.0
dot_px = 14.0
rotation_deg = {rotation}
drift_px = [3.0, -2.0]
noise = 3.0
blur = 1.0
flicker = 0.01
codec = "ffv1"
seed = {seed}
"""


def _snap_rows(condition: str, out: Path, scene, truth_t: np.ndarray, truth_speed: float | None,
               fps: float) -> list[dict]:
    """Per-snap error (frames), stderr (frames) and the kink's pull of the pipeline's events in
    ``out``, against the truth's snap times (s) and kink speed (mm/s)."""
    pipeline.events(out, scene)
    events = pd.read_csv(out / "events.csv")
    t, se = events["t_snap_s"].to_numpy(float), events["t_snap_stderr_s"].to_numpy(float)
    kink = fit_kink(events["x_mm"].to_numpy(float), t, se, cells=events["cell"].to_numpy(int),
                    n_cells=scene.strip.cells)
    pull = (np.nan if kink.stderr is None or truth_speed is None
            else (kink.speed_mm_s - truth_speed) / kink.stderr)
    return [{"condition": condition, "clip": str(out), "err": (ti - tt) * fps, "se": s * fps,
             "kink_pull": pull} for ti, s, tt in zip(t, se, truth_t, strict=True)]


def _snap_lab_rows(quick: bool, folder: Path) -> list[dict]:
    """snap_stderr's lab-look rows: lossless and H.264 clips of the tests' generator."""
    LabScene, encode_h264, lab_clip = _lab_generator()
    n_cells = 4 if quick else 6
    scene_path = folder / "scene.toml"
    scene_path.write_text(f'kind = "strip"\n[strip]\ncells = {n_cells}\npitch_mm = 13.0\n')
    scene = load_scene(scene_path)
    rows = []
    for fps in (10.0,) if quick else (10.0, 25.0, 30.0):
        for seed in (0,) if quick else (0, 1, 2):
            size = {"width": 320, "height": 180, "dot_px": 12.0} if quick else {}
            sc = LabScene(n_cells=n_cells, drift_px=(0.02, 0.01), stretch=0.0,
                          angle_deg=20.0 + 35.0 * seed, seed=seed, **size)
            frames, _, t_true = _lab_clip(lab_clip, sc, fps, folder, quick,
                                          scene.strip.snap_threshold)
            speed = kink_truth(t_true, scene.strip.pitch_mm, (1,))["speed_mm_s"]
            crfs = (23,) if quick else (18, 23) if fps > 10.0 and seed < 2 else ()
            for crf in (None, *crfs):
                video = (_write_ffv1(frames, folder / "lossless.avi", fps, sc) if crf is None
                         else encode_h264(frames, folder / "clip.mp4", fps=fps, crf=crf,
                                          keyint_s=2.0))
                out = folder / f"lab{fps:g}_{seed}_{crf}"
                pipeline.track(video, scene, out)
                name = f"lab look {fps:g} fps, " + ("FFV1" if crf is None else f"H.264 crf {crf}")
                rows += _snap_rows(name, out, scene, t_true, speed, fps)
    return rows


def _snap_team_rows(quick: bool, folder: Path) -> list[dict]:
    """snap_stderr's team-renderer rows (lossless) and the shipped sample's."""
    rows = []
    for seed in range(2 if quick else 10):
        path = folder / f"team{seed}.toml"
        rotation = 10.0 * seed if seed < 5 else 10.0 * ((seed - 5) % 4) + 5.0
        path.write_text(TEAM_STRIP.format(seed=seed, touched=12 if seed % 2 else 1,
                                          rotation=rotation))
        scene = load_scene(path)
        result = render(scene, folder / f"render{seed}", progress=False)
        truth = json.loads(result.truth_json.read_text())
        out = folder / f"team{seed}"
        pipeline.track(result.video, scene, out)
        rows += _snap_rows("team renderer 10 fps, FFV1", out, scene,
                           np.array([e["t_snap_s"] for e in truth["events"]], dtype=float),
                           truth["kink"]["speed_mm_s"], result.fps)
    if not quick:
        scene = load_scene(pipeline.demo_scene_path())
        truth = json.loads(Path(pipeline.demo_truth_path()).read_text())
        pipeline.track(None, scene, folder / "sample")
        rows += _snap_rows("shipped sample (H.264 crf 23, 10 fps)", folder / "sample", scene,
                           np.array([e["t_snap_s"] for e in truth["events"]], dtype=float),
                           truth["kink"]["speed_mm_s"], 10.0)
    return rows


def snap_stderr(quick: bool = False) -> pd.DataFrame:
    with tempfile.TemporaryDirectory() as tmp:
        rows = _snap_lab_rows(quick, Path(tmp)) + _snap_team_rows(quick, Path(tmp))
    snaps = pd.DataFrame(rows)
    snaps["z"] = snaps["err"] / snaps["se"]

    def summary(g: pd.DataFrame) -> pd.Series:
        pulls = g.groupby("clip")["kink_pull"].first().dropna()
        return pd.Series({
            "clips": g["clip"].nunique(), "snaps": int(g["z"].notna().sum()),
            "rms_z": float(np.sqrt(np.nanmean(g["z"] ** 2))),
            "within_2se": float(np.mean(np.abs(g["z"]) < 2.0)),
            "rms_err_frames": float(np.sqrt(np.nanmean(g["err"] ** 2))),
            "within_1_frame": float(np.mean(np.abs(g["err"]) < 1.0)),
            "median_se_frames": float(np.nanmedian(g["se"])),
            "kink_rms_pull": float(np.sqrt(np.mean(pulls**2))) if pulls.size else np.nan})

    table = snaps.groupby("condition", sort=False).apply(summary, include_groups=False)
    table = table.reset_index()
    table.attrs["problem"] = (
        "snap times through the pipeline's track and events stages: z = error / stated "
        "stderr, errors in frames; kink pull = (speed - truth) / stderr per clip")
    return table


def tables(quick: bool = False, only: str | None = None) -> dict[str, pd.DataFrame]:
    """The codec-lag tables, full (the shipped sample's scene; lab-look clips at 25 and 30 fps)
    or quick (small strips), and the snap stderr's honesty (``snap_stderr``); ``only``: one
    table by name."""
    makers = {"codec_lag": codec_lag, "codec_lag_lab": codec_lag_lab,
              "codec_drift": codec_drift, "snap_stderr": snap_stderr}
    return {name: make(quick) for name, make in makers.items() if only in (None, name)}


def main(argv: list[str] | None = None) -> int:
    """Run the tables and print them as markdown."""
    return run_main(argv, name="compression", doc=__doc__, tables=tables,
                    packages=("opencv", "ffmpeg"),
                    configure=lambda parser: parser.add_argument(
                        "--only", choices=("codec_lag", "codec_lag_lab", "codec_drift",
                                           "snap_stderr"),
                        help="one table"),
                    options=lambda args: {"only": args.only})


if __name__ == "__main__":
    sys.exit(main())
