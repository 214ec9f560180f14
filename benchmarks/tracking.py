"""Tracking benchmarks, strip part: dark dots to lateral strain, against truth and the decoder.

    python -m benchmarks.tracking            # every table, markdown on stdout
    python benchmarks/tracking.py --quick    # smaller clips (a smoke run)

The clips are drawn by the team's renderer (``slowkinks.render.strip``: a plate with cut-line
slits on a textured bench, an illumination gradient, flicker, blur and sensor noise) and, where
a table says so, compressed with libx264 (imageio-ffmpeg). The tracker was developed on a
different synthetic generator (``tests/tracking/test_dots_synth.py``), so these tables are its
test on a look it was not tuned to. Tables (``tables(quick)`` returns them all, with the cell
tables of ``benchmarks/tracking_cell.py`` when that file is present):

- ``strip_throughput``: plain decode of a 720p H.264 strip clip (and a 1080p one, crf 23, and
  the lab generator's 1080p colour clip, crf 23 preset veryfast, as rendered (120 frames) and
  played forward and back to 596 frames) against ``track_strip`` on the same file (decode
  included), back to back in each repeat; the median of the per-repeat ratios is the bar
  (>= 0.67), each repeat's ratio is listed, with the median ratio of CPU time (every thread;
  other processes' load moves it less) and the load average. (``--quick``: a 360p clip of 30
  frames, one repeat.) ``--only strip_throughput --repeats 9`` runs that table alone.
- ``strip_lab``: strain error and coverage on the tests' independent lab-camera generator
  (``tests/tracking/test_dots_synth.lab_clip``), raw and through libx264.
- ``strip_knobs``: speed against error over the knobs of ``track_strip`` (centre method, window
  search on or off, downscaling) on that clip.
- ``strip_conditions``: strain error and the coverage of the 95 % interval over strip angles,
  dot sizes, noise, blur, compression, flicker, a hidden dot; trackpy's ``locate`` (dark
  features, ``invert=True``) beside it on the first 20 frames of the same clips.
- ``strip_trackpy``: trackpy beside ``track_strip`` on the 720p clip: strain error and frames
  per second (both including decode).
- ``strip_occluders``: something in front of the dots (a probe's tip, a fingertip, a hand, a
  shadow) on the lab generator, raw and through H.264, beside the same clip without it: the
  covered cell-frames that are empty, or over 3 stderr off.
- ``strip_shadow``: the background under each dot curved where the ring says so, or a
  plane (``tracking.dots.CURVED_BACKGROUND``), under a soft shadow on the lab generator's
  textured and plain plates: strain error, coverage, covered cell-frames over 3 stderr off.
- ``strip_h264_cover``: the strain's 95 % interval through H.264 with the cells' mid-points'
  scale (``tracking.link.MIDLINE_SCALE``) and without it, lab generator and renderer, lossless
  and crf 18 / 23 / 28, several seeds.
- ``strip_gain``: the strain scale's stated error (``strain_gain_stderr``) against the cells'
  true gains on the lab generator's slow snaps with its 4 % plate texture and without, raw
  and through H.264, and the snaps' stderr without and with it (``detect_snap(gain_sigma=)``).
- ``centroid_level``: the centroid's darkness level (``tracking.dots.CENTROID_LEVEL``) against
  the centre error over dot sizes and blur.

trackpy is given every advantage: its features are assigned to the true dots (nearest within
half a diameter, per frame), so it is judged on centring alone, not on detection or linking.
Times are wall-clock on a shared machine: compare ratios within one run.
"""

from __future__ import annotations

import importlib
import itertools
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

if __package__ in (None, ""):  # run as a script: make the checkout importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import tracking.dots as dots  # noqa: E402
from benchmarks._common import main as run_main  # noqa: E402
from benchmarks._common import timed, write_h264  # noqa: E402
from slowkinks.render.sensor import flicker_gains  # noqa: E402
from slowkinks.render.strip import StripLayout, draw_strip_frame, strip_background  # noqa: E402
from tracking.dots import refine_centres, track_strip  # noqa: E402
from tracking.frames import open_frames  # noqa: E402

N_CELLS = 12
PITCH_MM = 13.0


# ----------------------------------------------------------------------------------------------
# clips


def kink_strain(n_frames: int, n_cells: int = N_CELLS, *, amplitude: float = -0.08
                ) -> np.ndarray:
    """(n_frames, n_cells) strains of a kink running from cell 1: each cell snaps smoothly,
    at most 0.0017 per frame (a real kink: 0.0002 to 0.0005)."""
    t = np.arange(n_frames)[:, None]
    onset = 0.1 * n_frames + 0.7 * n_frames * np.arange(n_cells)[None, :] / n_cells
    s = 0.5 * amplitude * (1 + np.tanh((t - onset) / 24.0))
    return s - s[0]


def strip_clip(seed: int, *, size=(1280, 720), dot_px: float = 14.0, rotation: float = 20.0,
               noise: float = 3.0, blur: float = 1.0, n_frames: int = 120,
               gradient: float = 0.25, flicker: float = 0.0, drift=(0.15, 0.05),
               hidden=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A strip with a running kink: grey frames (n, h, w), the true strain (n, N_CELLS) and the
    true dot centres (n, N_CELLS, 2, 2) px.

    hidden: (cell, dot, first, last): a dot left out of frames first..last.
    """
    layout = StripLayout.fit(size, N_CELLS, PITCH_MM, rotation_deg=rotation,
                             margin_px=(2 * dot_px + abs(drift[0]) * n_frames,
                                        2 * dot_px + abs(drift[1]) * n_frames))
    bg = strip_background(layout, size, seed=seed, gradient=gradient)
    strain = kink_strain(n_frames)
    gains = flicker_gains(n_frames, flicker, np.random.default_rng(seed + 7))
    frames, truth = [], []
    for i in range(n_frames):
        hide = [] if hidden is None or not hidden[2] <= i <= hidden[3] else [hidden[:2]]
        img, d = draw_strip_frame(layout, strain[i], size=size, dot_px=dot_px, background=bg,
                                  blur=blur, noise=noise, gain=float(gains[i]), hidden=hide,
                                  offset_px=(drift[0] * i, drift[1] * i),
                                  seed=seed * 100_003 + i)
        frames.append(img)
        truth.append(d)
    truth = np.stack(truth)
    dist = np.linalg.norm(truth[:, :, 1] - truth[:, :, 0], axis=2)
    return np.stack(frames), dist / dist[0] - 1, truth


def decompressed(frames: np.ndarray, crf: int, tmp: Path) -> np.ndarray:
    """The frames after an H.264 round trip (grey)."""
    path = write_h264(frames, tmp / f"round_{crf}.mp4", crf=crf)
    return np.stack([cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for f in open_frames(path)])


# ----------------------------------------------------------------------------------------------
# scoring


def score(df: pd.DataFrame, truth: np.ndarray) -> dict:
    """Strain error statistics of a track_strip table against the true strain."""
    s = df.pivot(index="frame", columns="cell", values="strain").to_numpy()
    se = df.pivot(index="frame", columns="cell", values="strain_stderr").to_numpy()
    err = (s - truth[: len(s)])[1:]
    ok = np.isfinite(err)
    return {
        "rms_strain": float(np.sqrt(np.mean(err[ok] ** 2))),
        "max_abs_strain": float(np.abs(err[ok]).max()),
        "cover95": float(np.mean(np.abs(err[ok]) <= 1.96 * se[1:][ok])),
        "found": float(df["found"].mean()),
    }


def trackpy_strain(frames: np.ndarray, dot_px: float, pairs_xy: np.ndarray
                   ) -> tuple[np.ndarray, float]:
    """Strain (n, N_CELLS) from trackpy.locate on each frame, features assigned to the true
    dots (pairs_xy: (n, N_CELLS, 2, 2) true positions), and locate's frames per second."""
    import trackpy

    trackpy.quiet()
    diameter = int(2 * np.ceil((dot_px + 2) / 2) + 1)  # odd, a little over the dot
    n = len(frames)
    xy = np.full((n, N_CELLS, 2, 2), np.nan)
    t0 = time.perf_counter()
    located = []
    for f in frames:
        located.append(trackpy.locate(f, diameter, invert=True)[["x", "y"]].to_numpy())
    dt = time.perf_counter() - t0
    for i, loc in enumerate(located):
        if len(loc) == 0:
            continue
        truth = pairs_xy[i].reshape(-1, 2)
        dist = np.linalg.norm(truth[:, None] - loc[None], axis=2)
        j = dist.argmin(1)
        ok = dist[np.arange(len(truth)), j] < 0.5 * dot_px
        got = np.where(ok[:, None], loc[j], np.nan)
        xy[i] = got.reshape(N_CELLS, 2, 2)
    d = np.linalg.norm(xy[:, :, 1] - xy[:, :, 0], axis=2)
    return d / d[0] - 1, n / dt


# ----------------------------------------------------------------------------------------------
# tables


def _decode(path: Path) -> int:
    n = 0
    for _ in open_frames(path):
        n += 1
    return n


def _cpu_s() -> float:
    """CPU seconds of this process so far, every thread (the decoder's included)."""
    t = os.times()
    return t.user + t.system


def _against_decode(clip_path: Path, track, repeats: int, record: dict | None = None
                    ) -> tuple[float, float, object]:
    """(median of the per-repeat ratios decode time / track time, best track time, the last
    track result): each repeat times a plain decode and then the tracker back to back, so
    both see the same load of the shared machine. ``record``: a dict that gets the per-repeat
    ratios of wall-clock ("wall") and of CPU time ("cpu", every thread of the process), which
    the load of other processes moves less."""
    ratios, cpu, best, out = [], [], np.inf, None
    for _ in range(repeats):
        c0, t0 = _cpu_s(), time.perf_counter()
        _decode(clip_path)
        c1, t1 = _cpu_s(), time.perf_counter()
        out = track()
        c2, t2 = _cpu_s(), time.perf_counter()
        ratios.append((t1 - t0) / (t2 - t1))
        cpu.append((c1 - c0) / max(c2 - c1, 1e-9))
        best = min(best, t2 - t1)
    if record is not None:
        record.update(wall=ratios, cpu=cpu)
    return float(np.median(ratios)), best, out


def strip_throughput(clip_path: Path, truth: np.ndarray, *, repeats: int = 5,
                     look: str = "renderer", n_cells: int = N_CELLS) -> pd.DataFrame:
    """Plain decode against track_strip (decode included) on one H.264 clip, after an
    untimed cold decode (decode_fps) and an untimed track: the median ratio, each repeat's,
    the median CPU-time ratio, and the one-minute load average after the repeats."""
    t0 = time.perf_counter()
    n = _decode(clip_path)
    t_dec = time.perf_counter() - t0
    track_strip(clip_path, n_cells=n_cells)  # untimed: the first call pays for imports
    rec: dict = {}
    ratio, t_trk, df = _against_decode(
        clip_path, lambda: track_strip(clip_path, n_cells=n_cells), repeats, rec)
    h, w = next(iter(open_frames(clip_path))).image.shape[:2]
    row = {"clip": f"{look} {w}x{h} H.264, {n} frames, {n_cells} cells",
           "decode_fps": n / t_dec, "track_fps": n / t_trk, "ratio_median": ratio,
           "ratios": " ".join(f"{r:.2f}" for r in rec["wall"]),
           "cpu_ratio_median": float(np.median(rec["cpu"])), "repeats": repeats,
           "load": os.getloadavg()[0], **score(df, truth)}
    return pd.DataFrame([row])


def strip_knobs(clip_path: Path, truth: np.ndarray, *, repeats: int = 3) -> pd.DataFrame:
    """Speed against error over method, window search and downscaling (decode included)."""
    n = len(truth)
    rows = []
    for method in ("centroid", "radial", "fit"):
        for window in (True, False):
            for k in (1.0, 2.0):
                if method != "centroid" and (not window or k != 1.0):
                    continue  # the other knobs are measured with the default method
                ratio, t, df = _against_decode(clip_path, lambda m=method, w=window, k=k:
                                               track_strip(clip_path, n_cells=N_CELLS,
                                                           method=m, window_search=w,
                                                           downscale=k), repeats)
                rows.append({"method": method, "window_search": window, "downscale": k,
                             "fps": n / t, "ratio_to_decode": ratio, **score(df, truth)})
    return pd.DataFrame(rows)


CONDITIONS = [  # name, strip_clip keyword arguments, H.264 crf (None: uncompressed)
    ("reference: 14 px, noise 3, blur 1, 20 deg", {}, None),
    ("12 px dots", {"dot_px": 12.0}, None),
    ("8 px dots", {"dot_px": 8.0}, None),
    ("24 px dots", {"dot_px": 24.0}, None),
    ("0 deg", {"rotation": 0.0}, None),
    ("45 deg", {"rotation": 45.0}, None),
    ("60 deg, 12 px", {"rotation": 60.0, "dot_px": 12.0}, None),
    ("90 deg", {"rotation": 90.0}, None),
    ("noise 6", {"noise": 6.0}, None),
    ("blur 0.4", {"blur": 0.4}, None),
    ("blur 2.5", {"blur": 2.5}, None),
    ("gradient 0.8, flicker 5 %", {"gradient": 0.8, "flicker": 0.05}, None),
    ("dot 5 hidden in frames 20-29", {"hidden": (5, 1, 20, 29)}, None),
    ("fast drift 2 px/frame", {"drift": (2.0, 0.7)}, None),
    ("H.264 crf 18", {}, 18),
    ("H.264 crf 23, 12 px", {"dot_px": 12.0}, 23),
]


QUICK_CONDITIONS = [CONDITIONS[0], CONDITIONS[2], CONDITIONS[-2]]


def strip_conditions(*, n_frames: int = 60, size=(960, 540), quick: bool = False,
                     tmp: Path | None = None, trackpy_frames: int = 20) -> pd.DataFrame:
    """Strain error of track_strip (centroid and fit) and of trackpy (on the first
    ``trackpy_frames`` frames) over conditions; quick: three of them."""
    rows = []
    conds = QUICK_CONDITIONS if quick else CONDITIONS
    for k, (name, kw, crf) in enumerate(conds):
        kw = {"size": size, "n_frames": n_frames, **kw}
        frames, truth, pairs = strip_clip(100 + k, **kw)
        if crf is not None:
            frames = decompressed(frames, crf, tmp)
        d_ref = float(np.linalg.norm(pairs[0, :, 1] - pairs[0, :, 0], axis=1).mean())
        row = {"condition": name, "d_ref_px": d_ref}
        for method in ("centroid", "fit"):
            try:
                s = score(track_strip(frames, n_cells=N_CELLS, method=method), truth)
            except dots.DotError as exc:
                row[f"{method}_rms"] = np.nan
                row["note"] = str(exc)
                continue
            row[f"{method}_rms"] = s["rms_strain"]
            if method == "centroid":
                row["centroid_max"] = s["max_abs_strain"]
                row["cover95"] = s["cover95"]
                row["found"] = s["found"]
        # trackpy takes about a second a frame here: its first frames only
        m = trackpy_frames
        tp, _ = trackpy_strain(frames[:m], kw.get("dot_px", 14.0), pairs[:m])
        err = (tp - truth[:m])[1:]
        row["trackpy_rms"] = float(np.sqrt(np.nanmean(err**2)))
        rows.append(row)
    return pd.DataFrame(rows)


def strip_trackpy(frames: np.ndarray, clip_path: Path, truth: np.ndarray, pairs: np.ndarray,
                  dot_px: float, n_frames: int, *, repeats: int = 2) -> pd.DataFrame:
    """trackpy.locate beside track_strip on the first ``n_frames`` of the 720p clip."""
    sub = frames[:n_frames]
    t_dec, _ = timed(lambda: sum(1 for _ in open_frames(clip_path).iter_range(0, n_frames)),
                     repeats)
    t_ours, df = timed(lambda: track_strip(open_frames(clip_path).iter_range(0, n_frames),
                                           n_cells=N_CELLS), repeats)
    tp, tp_fps = trackpy_strain(sub, dot_px, pairs[:n_frames])
    err = (tp - truth[:n_frames])[1:]
    ours = score(df, truth[:n_frames])
    return pd.DataFrame([
        {"tracker": "tracking.dots.track_strip (centroid, windows)",
         "fps_with_decode": n_frames / t_ours, "rms_strain": ours["rms_strain"],
         "max_abs_strain": ours["max_abs_strain"], "found": ours["found"]},
        {"tracker": "trackpy.locate(invert=True), assigned to the true dots",
         "fps_with_decode": 1 / (t_dec / n_frames + 1 / tp_fps),
         "rms_strain": float(np.sqrt(np.nanmean(err**2))),
         "max_abs_strain": float(np.nanmax(np.abs(err))),
         "found": float(np.isfinite(tp).mean())},
    ])


LAB_CONDITIONS = [  # name, LabScene keywords, H.264 (crf, keyframe interval s, fps) or None
    ("lab: 14 px, 20 deg, clamps with screws, colour", {}, None),
    ("lab: barrel k1 -0.2", {"k1": -0.2}, None),
    ("lab: plane tilted 25 deg", {"tilt_deg": 25.0}, None),
    ("lab: 0 deg, 4 cells", {"angle_deg": 0.0, "n_cells": 4}, None),
    ("lab: 60 deg", {"angle_deg": 60.0}, None),
    ("lab: 90 deg", {"angle_deg": 90.0}, None),
    ("lab: 8 px dots", {"dot_px": 8.0}, None),
    ("lab: 30 px dots", {"dot_px": 30.0}, None),
    ("lab: faint ink (0.55)", {"ink_bgr": (0.55, 0.55, 0.55)}, None),
    ("lab: vignetting 0.6, gradient 0.5, flicker 0.1",
     {"vignette": 0.6, "gradient": 0.5, "flicker": 0.1}, None),
    ("lab: motion blur, 3 px/frame", {"motion_frames": 1.0, "drift_px": (3.0, 1.0)}, None),
    ("lab: pitch 2.2, gap 2.4 dots", {"pitch_dots": 2.2, "gap_dots": 2.4}, None),
    ("lab: 30 cells of 8 px, 1280x720",
     {"n_cells": 30, "dot_px": 8.0, "width": 1280, "height": 720}, None),
    ("lab H.264 crf 18, GOP 2 s", {}, (18, 2.0, 30.0)),
    ("lab H.264 crf 23, GOP 2 s", {}, (23, 2.0, 30.0)),
    ("lab H.264 crf 28, GOP 2 s", {}, (28, 2.0, 30.0)),
    ("lab H.264 crf 23, 12 px, GOP 10 s", {"dot_px": 12.0}, (23, 10.0, 30.0)),
    ("lab H.264 crf 23, 12 px, 60 fps, GOP 1 s", {"dot_px": 12.0}, (23, 1.0, 60.0)),
    ("lab H.264 crf 23, faint ink (0.45)", {"ink_bgr": (0.45, 0.45, 0.45)}, (23, 2.0, 30.0)),
    ("lab: camera shake, 6 px AR(1)", {"shake_px": 6.0}, None),
    ("lab H.264 crf 23, camera shake, 4 px AR(1)", {"shake_px": 4.0}, (23, 2.0, 30.0)),
    ("lab: narrow plate, dot edges 0.35 dots from its edges", {"plate_margin_dots": 0.85},
     None),
    ("lab: a speck of dust (60 %) beside each dot", {"dust": 0.6}, None),
]


def strip_lab(*, n_frames: int = 60, quick: bool = False, tmp: Path) -> pd.DataFrame:
    """track_strip on the tests' independent lab-camera generator
    (``tests/tracking/test_dots_synth.lab_clip``: a tilted plane through a barrel lens, colour,
    gamma, vignetting, clamps with screw heads, bench texture), 640x360 unless stated, raw or
    through libx264 (yuv420p, preset veryfast, B-frames)."""
    LabScene, encode_h264, lab_clip = _lab_generator()
    rows = []
    conds = [LAB_CONDITIONS[0], LAB_CONDITIONS[14]] if quick else LAB_CONDITIONS
    for k, (name, kw, h264) in enumerate(conds):
        sc = LabScene(seed=2, **kw)
        frames, truth, _ = lab_clip(sc, kink_strain(n_frames, sc.n_cells))
        src = frames
        if h264 is not None:
            crf, gop, fps = h264
            src = encode_h264(frames, tmp / f"lab{k}.mp4", fps=fps, crf=crf, keyint_s=gop)
        row = {"condition": name}
        try:
            row.update(score(track_strip(src, n_cells=sc.n_cells), truth))
        except dots.DotError as exc:
            row["note"] = str(exc)
        rows.append(row)
    return pd.DataFrame(rows)


def _lab_generator():
    """(LabScene, encode_h264, lab_clip) of tests/tracking/test_dots_synth.py."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tracking"))
    from test_dots_synth import LabScene, encode_h264, lab_clip

    return LabScene, encode_h264, lab_clip


OCCLUDER_CONDITIONS = [  # name, test_dots_synth.Occluder keywords (frames of a 60-frame clip)
    ("probe tip touching a dot's edge", {"kind": "rod", "cell": 1, "first": 5, "last": 40}),
    ("probe tip 2 px from a dot's edge, grey 30",
     {"kind": "rod", "cell": 3, "dot": 1, "first": 5, "last": 40, "reach": 0.65, "grey": 30.0}),
    ("fingertip over a dot's edge", {"kind": "finger", "cell": 1, "first": 5, "last": 40}),
    ("fingertip 0.3 dots over a dot", {"kind": "finger", "cell": 3, "dot": 1, "first": 5,
                                       "last": 40, "reach": 0.2}),
    ("hand sweeping across the strip", {"kind": "hand", "first": 20, "last": 45}),
    ("shadow 30 % deep moving along", {"kind": "shadow", "first": 10, "last": 50}),
]


def strip_occluders(*, n_frames: int = 60, quick: bool = False, tmp: Path) -> pd.DataFrame:
    """Something in front of the dots (the lab generator's occluders: a probe's dark tip
    pressing beside a dot, a fingertip, a hand, a shadow), raw and through libx264 crf 23,
    each beside the same clip without it (same seed, same noise): the cell-frames it covers
    (within 2 dot diameters of a dot), how many of them have an empty strain, how many a
    strain over 3 stderr off (``beyond_3se``; ``beyond_3se_clean``: the same cell-frames of
    the clip without the occluder), the cell-frames not covered that were lost, and the
    strain RMS over those."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tracking"))
    from test_dots_synth import LabScene, Occluder, encode_h264, lab_clip

    scale = n_frames / 60.0
    rows = []
    for seed in (0,) if quick else (0, 1):
        strain = kink_strain(n_frames, 6)
        clean = {}
        for name, kw in [("none", None)] + OCCLUDER_CONDITIONS[: 2 if quick else None]:
            occ = None
            if kw is not None:
                kw = dict(kw, first=int(kw["first"] * scale), last=int(kw["last"] * scale))
                occ = Occluder(**kw, seed=seed)
            sc = LabScene(seed=seed + 20, occluder=occ)
            frames, truth, _, cover = lab_clip(sc, strain, with_cover=True)
            for video in ("raw", "H.264 crf 23"):
                src = frames if video == "raw" else encode_h264(
                    frames, tmp / f"occ{seed}_{len(rows)}.mp4", crf=23)
                df = track_strip(src, n_cells=sc.n_cells)
                s = df.pivot(index="frame", columns="cell", values="strain").to_numpy()
                se = df.pivot(index="frame", columns="cell", values="strain_stderr").to_numpy()
                with np.errstate(invalid="ignore"):
                    beyond = np.abs(s - truth) > 3 * se
                if kw is None:
                    clean[video] = beyond
                    continue
                covered = cover.copy()
                covered[0] = False
                free = ~cover
                free[0] = False
                err = (s - truth)[free]
                rows.append({
                    "occluder": name, "seed": seed, "video": video,
                    "covered": int(covered.sum()),
                    "empty": int((covered & np.isnan(s)).sum()),
                    "beyond_3se": int((covered & beyond).sum()),
                    "beyond_3se_clean": int((covered & clean[video]).sum()),
                    "lost_elsewhere": int((free & np.isnan(s)).sum()),
                    "rms_elsewhere": float(np.sqrt(np.nanmean(err**2))),
                })
    return pd.DataFrame(rows)


def strip_shadow(*, n_frames: int = 18, quick: bool = False) -> pd.DataFrame:
    """The background under each dot, curved or a plane (``tracking.dots.CURVED_BACKGROUND``),
    on the lab generator's soft shadow moving along a 4-cell strip (480x270, 14 px dots), on
    its textured plate (4 %) and on a plain one, two depths, three seeds: strain RMS, the
    95 % interval's coverage, and the cell-frames the shadow covers that are over 3 stderr
    off (``beyond_3se``) and the worst of them in stderr (``max_z``)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tracking"))
    from test_dots_synth import LabScene, Occluder, lab_clip

    rows = []
    for texture, depth, seed in itertools.product((0.04, 0.0), (0.35, 0.5),
                                                  (5,) if quick else (5, 6, 7)):
        sc = LabScene(width=480, height=270, n_cells=4, dot_px=14.0, seed=seed,
                      texture=texture, occluder=Occluder(kind="shadow", first=2,
                                                         last=n_frames - 2, depth=depth,
                                                         seed=1))
        t = np.arange(n_frames)[:, None]
        strain = -0.04 * (1 + np.tanh((t - 0.2 * n_frames - 0.15 * n_frames * np.arange(4))
                                      / 12.0))
        frames, truth, _, cover = lab_clip(sc, strain - strain[0], with_cover=True)
        cover[0] = False
        row = {"plate": "plain" if texture == 0 else f"texture {texture:g}", "depth": depth,
               "seed": seed, "covered": int(cover.sum())}
        for curved in (False, True):
            saved = dots.CURVED_BACKGROUND
            dots.CURVED_BACKGROUND = curved
            try:
                df = track_strip(frames, n_cells=sc.n_cells)
            finally:
                dots.CURVED_BACKGROUND = saved
            s = score(df, truth)
            piv = df.pivot(index="frame", columns="cell", values="strain").to_numpy()
            se = df.pivot(index="frame", columns="cell", values="strain_stderr").to_numpy()
            with np.errstate(invalid="ignore"):  # a lost dot: NaN over NaN
                z = (np.abs(piv - truth) / se)[cover]
            key = "curved" if curved else "plane"
            row.update({f"{key}_rms": s["rms_strain"], f"{key}_cover95": s["cover95"],
                        f"{key}_beyond_3se": int((z > 3).sum()),
                        f"{key}_max_z": float(np.nanmax(z))})
        rows.append(row)
    return pd.DataFrame(rows)


def strip_h264_cover(*, quick: bool = False, tmp: Path) -> pd.DataFrame:
    """The strain's 95 % interval through libx264 (lab: preset veryfast, keyframes every 2 s;
    renderer: ``write_h264``, preset fast, libx264's keyframe spacing; B-frames) against
    the truth, with the cells' mid-points' scale
    (``tracking.link.MIDLINE_SCALE``) and without it (d's scatter about local trends alone):
    the lab generator (640x360, 6 cells, 14 px dots, 60 frames, seeds 2 to 4) and the team's
    renderer (960x540, 12 cells, 14 px dots, 90 frames, seeds 1 and 2), lossless and at crf
    18, 23 and 28; the scale applied to the inter frames' errors (``stderr_scale``)."""
    import tracking.link as link

    LabScene, encode_h264, lab_clip = _lab_generator()
    crfs = (None, 23) if quick else (None, 18, 23, 28)
    clips = []
    for seed in (2,) if quick else (2, 3, 4):
        sc = LabScene(seed=seed)
        frames, truth, _ = lab_clip(sc, kink_strain(30 if quick else 60, sc.n_cells))
        clips += [("lab", seed, crf, frames, truth, sc.n_cells, encode_h264) for crf in crfs]
    for seed in (1,) if quick else (1, 2):
        frames, truth, _ = strip_clip(seed, size=(960, 540), n_frames=30 if quick else 90)
        clips += [("renderer", seed, crf, frames, truth, N_CELLS, write_h264) for crf in crfs]
    rows = []
    for k, (look, seed, crf, frames, truth, n, encode) in enumerate(clips):
        src = frames if crf is None else encode(frames, tmp / f"cover{k}.mp4", crf=crf)
        row = {"look": look, "seed": seed, "video": "lossless" if crf is None else f"crf {crf}"}
        saved = link.MIDLINE_SCALE
        for on in (False, True):
            link.MIDLINE_SCALE = on
            try:
                df = track_strip(src, n_cells=n)
            finally:
                link.MIDLINE_SCALE = saved
            s = score(df, truth)
            key = "midline" if on else "before"
            if not on:
                row["rms_strain"] = s["rms_strain"]
            row.update({f"{key}_scale": df.attrs["stderr_scale"], f"{key}_cover95": s["cover95"]})
        rows.append(row)
    return pd.DataFrame(rows)


def _slow_snaps(n_t: int, n_cells: int, fps: float, amplitude: float = -0.08,
                rate: float = 0.00035) -> tuple[np.ndarray, float, float]:
    """(n_t, n_cells) tanh snaps one cell after another, their strain moving ``rate`` a frame
    at 30 fps through the middle (the same seconds at any fps), and the first cell's onset
    and the snaps' width (frames)."""
    width = 0.5 * abs(amplitude) * 0.75 / (rate * 30.0 / fps)
    onset = 1.5 * width + np.arange(n_cells)[None] * (0.35 * width)
    s = 0.5 * amplitude * (1 + np.tanh((np.arange(n_t)[:, None] - onset) / width))
    return s - s[0], float(onset[0, -1]), width


def _gain_clip(seed: int, fps: float, texture: float, cache: Path | None):
    """The lab look's slow snaps (640x360, 6 cells, 14 px dots, drifting 0.1 px a frame at 30
    fps, stretching 0.05 % per 100 frames) at ``fps``: frames, truth strain, both cached as
    npz in ``cache`` when given."""
    key = f"s{seed}_f{fps}_d14_t{texture:g}"
    path = None if cache is None else cache / f"{key}.npz"
    if path is not None and path.exists():
        z = np.load(path)
        return z["frames"], z["truth"]
    LabScene, _, lab_clip = _lab_generator()
    _, last, width = _slow_snaps(1, 6, fps)
    strain, _, _ = _slow_snaps(int(last + 1.6 * width), 6, fps)
    sc = LabScene(dot_px=14.0, texture=texture, n_cells=6, seed=seed, stretch=0.0005,
                  drift_px=(0.1 * 30 / fps, 0.1 / 3 * 30 / fps))
    frames, truth, _ = lab_clip(sc, strain)
    if path is not None:
        np.savez_compressed(path, frames=frames, truth=truth, fps=fps, strain=strain)
    return frames, truth


def _crossings(truth: np.ndarray, threshold: float) -> np.ndarray:
    """Frame (fractional) where each column of ``truth`` first reaches |threshold|."""
    out = []
    for col in np.abs(truth).T:
        i = int(np.flatnonzero(col >= threshold)[0])
        out.append(i - 1 + (threshold - col[i - 1]) / (col[i] - col[i - 1]))
    return np.array(out)


def strip_gain(*, quick: bool = False, tmp: Path, cache: Path | None = None,
               threshold: float = 0.06) -> pd.DataFrame:
    """The strain scale's stated error (``strain_gain_stderr``, ``tracking.link.gain_error``)
    against the cells' true gains (each cell's strain error regressed on its true strain,
    RMS over cells), and the snaps timed as the pipeline's events stage times them
    (``fitting.compression.compensated_snaps``: the reference frame's offset, the codec's lag
    on H.264) without the gain (``*_before``) and with it as ``gain_sigma`` (``*_after``):
    rms of the snaps' errors over their stderr and the share within 2 stderr; snaps within a
    frame of the truth. The lab look's slow snaps (``_gain_clip``) with its 4 % plate
    texture (seeds 0, 1, 3 at 10, 25 and 30 fps; libx264 crf 18 and 23, keyframes every 2 s,
    on seeds 0 and 1 at 25 fps) and on a plain plate (seed 0, 10 and 30 fps). ``cache``: a
    folder for the rendered clips (1 to 3 minutes each)."""
    from fitting.compression import compensated_snaps

    _, encode_h264, _ = _lab_generator()
    if quick:
        plan = [(0.04, 10.0, 0, (None, 23)), (0.0, 10.0, 0, (None,))]
    else:
        plan = [(0.04, fps, seed, (None, 18, 23) if fps == 25.0 and seed < 2 else (None,))
                for seed in (0, 1, 3) for fps in (10.0, 25.0, 30.0)]
        plan += [(0.0, fps, 0, (None,)) for fps in (10.0, 30.0)]
    rows = []
    for texture, fps, seed, videos in plan:
        frames, truth = _gain_clip(seed, fps, texture, cache)
        for crf in videos:
            src, keyframe = frames, None
            if crf is not None:
                src = encode_h264(frames, tmp / f"gain{seed}_{fps:g}_{crf}.mp4", fps=fps,
                                  crf=crf)
                keyframe = open_frames(src).keyframes
            df = track_strip(src, n_cells=truth.shape[1], fps=fps)
            piv = {c: df.pivot(index="frame", columns="cell", values=c).to_numpy(float)
                   for c in ("strain", "strain_stderr", "strain_ref_stderr", "t_s")}
            s = piv["strain"]
            kappa = [np.polyfit(truth[1:, j], s[1:, j] - truth[1:, j], 1)[0]
                     for j in range(s.shape[1])]
            row = {"plate": f"texture {texture:g}" if texture else "plain", "fps": fps,
                   "seed": seed, "video": "lossless" if crf is None else f"crf {crf}",
                   "gain_stated": df.attrs["gain_stderr"],
                   "gain_true": float(np.sqrt(np.mean(np.square(kappa))))}
            row.update(score(df, truth))
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                sigma = np.sqrt(np.nanmedian(piv["strain_stderr"] ** 2
                                             - piv["strain_ref_stderr"] ** 2, axis=0))
                offset = np.nanmedian(piv["strain_ref_stderr"], axis=0)
            truth_t = _crossings(truth, threshold) / fps
            for key, gain in (("before", 0.0), ("after", np.nan_to_num(row["gain_stated"]))):
                found, _ = compensated_snaps(piv["t_s"][:, 0], s, keyframe, threshold=threshold,
                                             reference_index=0, sigma=sigma,
                                             offset_sigma=offset, gain_sigma=gain)
                t = np.array([e.t_snap for e in found])
                z = (t - truth_t) / np.array([e.stderr for e in found])
                row.update({f"rmsz_{key}": float(np.sqrt(np.mean(z**2))),
                            f"within2_{key}": float(np.mean(np.abs(z) <= 2))})
            row["within_frame"] = int(np.sum(np.abs(t - truth_t) * fps <= 1))
            rows.append(row)
    return pd.DataFrame(rows)


def lab_throughput(tmp: Path, *, repeats: int, n_frames: int = 120, passes: int = 5
                   ) -> list[pd.DataFrame]:
    """strip_throughput on the lab generator's 1080p colour clip (crf 23, preset veryfast:
    it decodes faster than the renderer's), as rendered and played forward and back
    ``passes`` times (596 frames of 120: a clip's fixed costs, the first frame's full search
    above all, then weigh as on a 20 s clip)."""
    LabScene, encode_h264, lab_clip = _lab_generator()
    sc = LabScene(seed=2, width=1920, height=1080, n_cells=N_CELLS, dot_px=16.0)
    frames, truth, _ = lab_clip(sc, kink_strain(n_frames, sc.n_cells))
    seq = np.arange(n_frames)
    order = np.concatenate([seq] + [seq[-2::-1] if k % 2 else seq[1:] for k in range(1, passes)])
    rows = []
    for name, idx in (("lab1080.mp4", seq), ("lab1080_long.mp4", order)):
        clip = encode_h264([frames[i] for i in idx], tmp / name, crf=23, preset="veryfast")
        rows.append(strip_throughput(clip, truth[idx], repeats=repeats, look="lab colour"))
    return rows


def centroid_level(*, n_frames: int = 6, levels=(0.0, 0.1, 0.2, 0.3)) -> pd.DataFrame:
    """Centre RMS error (px) of the centroid against its darkness level, on renderer frames."""
    size = (800, 800)
    cases = [(7.0, 0.3), (7.0, 1.0), (12.0, 0.3), (12.0, 1.0), (12.0, 2.0), (20.0, 2.0)]
    rows = []
    saved = dots.CENTROID_LEVEL
    try:
        for dot_px, blur in cases:
            row = {"dot_px": dot_px, "blur_px": blur}
            rng = np.random.default_rng(int(dot_px * 10 + blur * 100))
            sets = []
            for i in range(n_frames):
                # dots 4 diameters apart, as on a real strip
                layout = StripLayout.fit(size, 3, PITCH_MM, rotation_deg=rng.uniform(0, 90),
                                         px_per_mm=4 * dot_px / (0.6 * PITCH_MM))
                off = rng.uniform(-1, 1, 2)
                img, xy = draw_strip_frame(layout, 0.0, size=size, dot_px=dot_px, blur=blur,
                                           noise=3.0, offset_px=off, seed=i + 1)
                sets.append((img, xy.reshape(-1, 2)))
            for level in levels:
                dots.CENTROID_LEVEL = level
                err = np.concatenate([np.column_stack([(c := refine_centres(
                    img, xy + rng.uniform(-1, 1, xy.shape), dot_px)).x, c.y]) - xy
                    for img, xy in sets])
                row[f"level_{level:g}"] = float(np.sqrt(np.mean(err**2)))
            rows.append(row)
    finally:
        dots.CENTROID_LEVEL = saved
    return pd.DataFrame(rows)


def _cell_tables(quick: bool) -> dict[str, pd.DataFrame]:
    """The cell (ArUco) tables of benchmarks/tracking_cell.py, when it is there."""
    if not (Path(__file__).with_name("tracking_cell.py")).is_file():
        return {}
    return dict(importlib.import_module("benchmarks.tracking_cell").tables(quick=quick))


STRIP_TABLES = ("strip_throughput", "strip_knobs", "strip_trackpy", "strip_conditions",
                "centroid_level", "strip_lab", "strip_occluders", "strip_shadow",
                "strip_h264_cover", "strip_gain")


def tables(quick: bool = False, parts: tuple[str, ...] = ("strip", "cell"),
           only: tuple[str, ...] = (), repeats: int | None = None) -> dict[str, pd.DataFrame]:
    """Every tracking table by name: the strip tables, then the cell tables. only: the strip
    tables of these names alone; repeats: of strip_throughput (default 5, quick 1)."""
    out = strip_tables(quick, only=only, repeats=repeats) if "strip" in parts else {}
    if "cell" in parts:
        out.update(_cell_tables(quick))
    return out


def strip_tables(quick: bool = False, *, only: tuple[str, ...] = (),
                 repeats: int | None = None) -> dict[str, pd.DataFrame]:
    """The strip (dark dots, strain) tables by name (``only``: those of these names). Quick: a
    640x360 clip of 30 frames with 10 px dots in place of 1280x720, 150 frames, 14 px; one
    repeat; three conditions of 15 frames (trackpy on 4 of them); one frame per centroid
    case."""
    if quick:
        size, dot_px, n_frames, reps = (640, 360), 10.0, 30, 1
    else:
        size, dot_px, n_frames, reps = (1280, 720), 14.0, 150, 5
    reps = reps if repeats is None else repeats
    want = [t for t in STRIP_TABLES if not only or t in only]
    out = {}
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        tmp = Path(tmp)
        if {"strip_throughput", "strip_knobs", "strip_trackpy"} & set(want):
            frames, truth, pairs = strip_clip(1, size=size, dot_px=dot_px, n_frames=n_frames)
            clip = write_h264(frames, tmp / "strip.mp4", crf=18)
        if "strip_throughput" in want:
            throughput = [strip_throughput(clip, truth, repeats=reps)]
            if not quick:  # and 1080p clips: the renderer's, the lab generator's in colour
                f2, t2, _ = strip_clip(2, size=(1920, 1080), dot_px=16.0, n_frames=120)
                throughput.append(strip_throughput(
                    write_h264(f2, tmp / "strip1080.mp4", crf=23), t2, repeats=reps))
                del f2
                throughput += lab_throughput(tmp, repeats=reps)
            out["strip_throughput"] = pd.concat(throughput, ignore_index=True)
        if "strip_knobs" in want:
            out["strip_knobs"] = strip_knobs(clip, truth, repeats=1 if quick else 3)
        if "strip_trackpy" in want:
            out["strip_trackpy"] = strip_trackpy(frames, clip, truth, pairs, dot_px,
                                                 5 if quick else 40, repeats=1 if quick else 2)
        if "strip_conditions" in want:
            out["strip_conditions"] = strip_conditions(
                n_frames=15 if quick else 60, quick=quick, tmp=tmp,
                trackpy_frames=4 if quick else 20)
        if "centroid_level" in want:
            out["centroid_level"] = centroid_level(n_frames=1 if quick else 6)
        if "strip_lab" in want:
            out["strip_lab"] = strip_lab(n_frames=15 if quick else 60, quick=quick, tmp=tmp)
        if "strip_occluders" in want:
            out["strip_occluders"] = strip_occluders(n_frames=20 if quick else 60, quick=quick,
                                                     tmp=tmp)
        if "strip_shadow" in want:
            out["strip_shadow"] = strip_shadow(n_frames=12 if quick else 18, quick=quick)
        if "strip_h264_cover" in want:
            out["strip_h264_cover"] = strip_h264_cover(quick=quick, tmp=tmp)
        if "strip_gain" in want:
            out["strip_gain"] = strip_gain(quick=quick, tmp=tmp)
    return out


PACKAGES = ("opencv", "trackpy", "ffmpeg")  # the versions the tracking timings depend on


def main(argv: list[str] | None = None) -> int:
    def configure(parser):
        parser.add_argument("--part", choices=("strip", "cell"), action="append",
                            help="only the strip or the cell tables (repeatable; default both)")
        parser.add_argument("--only", choices=STRIP_TABLES, action="append",
                            help="of the strip tables only this one (repeatable)")
        parser.add_argument("--repeats", type=int,
                            help="repeats of strip_throughput (default 5, --quick 1)")

    return run_main(argv, name="tracking", doc=__doc__, tables=tables, packages=PACKAGES,
                    configure=configure,
                    options=lambda args: {"parts": tuple(args.part or ("strip", "cell")),
                                          "only": tuple(args.only or ()),
                                          "repeats": args.repeats})


if __name__ == "__main__":
    sys.exit(main())
