"""Codec lag benchmark: snap times and strains from H.264 encodes of one strip, with and
without the lag measured at keyframes (fitting.compression) taken out.

    python -m benchmarks.compression            # the shipped sample's scene, seven encodes
    python -m benchmarks.compression --quick    # a small 6-cell strip, three encodes

Table ``codec_lag``: per encode (libx264 settings, keyframe spacing), the lag the pipeline
measured (frames, with stderr); snap-time error against the render's truth in frames (mean, RMS,
share within one frame, share within 2 stated stderr) for the plain series (``plain_*``: the
tracker's strain, detect_snaps) and after the pipeline's track and events stages
(``comp_*``); strain RMS error and the share of samples whose 95 % interval covers the truth,
plain and corrected; and the time of the lag measurement and correction against the tracking
time of the same clip (``cost_ratio``).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

if __package__ in (None, ""):  # run as a script: make the checkout importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._common import main as run_main  # noqa: E402
from benchmarks._common import write_h264  # noqa: E402
from fitting.compression import lag_correction, measure_lag  # noqa: E402
from fitting.events import detect_snaps  # noqa: E402
from slowkinks import pipeline  # noqa: E402
from slowkinks.render import prepare  # noqa: E402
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


def codec_lag(quick: bool = False) -> pd.DataFrame:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        scene = _scene(quick, folder)
        clip = prepare(scene)
        frames = np.stack([clip.frame(k) for k in range(clip.n_frames)]).astype(np.uint8)
        truth_t = np.array([e["t_snap_s"] for e in clip.truth["events"]], dtype=float)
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
                                 sigma=sigma, offset_sigma=pipeline._reference_offset(series))
            p = _snap_errors(np.array([e.t_snap for e in plain]),
                             np.array([e.stderr for e in plain]), truth_t, clip.fps)
            c = _snap_errors(events["t_snap_s"].to_numpy(float),
                             events["t_snap_stderr_s"].to_numpy(float), truth_t, clip.fps)
            sp = _strain_errors(tracks, clip.tracks, plain=True)
            sc = _strain_errors(tracks, clip.tracks, plain=False)
            rows.append({
                "encode": name, "keyframes_every": lag.gop_frames,
                "lag_frames": lag.lag_s * clip.fps, "lag_stderr_frames": lag.stderr_s * clip.fps,
                "keyframes_only": lag.keyframes_only,
                **{f"plain_{k}": v for k, v in p.items()}, **{f"comp_{k}": v for k, v in c.items()},
                "strain_rms_plain": sp["rms"], "strain_rms_comp": sc["rms"],
                "strain_cover95_plain": sp["cover95"], "strain_cover95_comp": sc["cover95"],
                "track_s": track_s, "cost_ratio": cost_s / track_s,
            })
    table = pd.DataFrame(rows)
    table.attrs["problem"] = (
        f"{scene.strip.cells}-cell strip, {clip.size[0]} x {clip.size[1]}, {clip.n_frames} "
        f"frames at {clip.fps:g} fps, dots {scene.simulate.dot_px:g} px, libx264 preset medium; "
        "snap errors in frames, positive = late")
    return table


def tables(quick: bool = False) -> dict[str, pd.DataFrame]:
    """The codec-lag table, full (the shipped sample's scene) or quick (a small strip)."""
    return {"codec_lag": codec_lag(quick)}


def main(argv: list[str] | None = None) -> int:
    """Run the table and print it as markdown."""
    return run_main(argv, name="compression", doc=__doc__, tables=tables,
                    packages=("opencv", "ffmpeg"))


if __name__ == "__main__":
    sys.exit(main())
