"""Tracking benchmarks, cell part: ArUco tiles to psi, against truth, the decoder and a peer.

    python -m benchmarks.tracking_cell            # every cell table, markdown on stdout
    python -m benchmarks.tracking_cell --quick    # smaller clips (a smoke run)

The clips are drawn by the team's renderer (``slowkinks.render.cell``: textured tiles on a
textured mat with an illumination gradient, supersampled, then blur and sensor noise) and
compressed with libx264 (imageio-ffmpeg) where a table says so. The tracker was developed on
the tests' own renderer (tests/tracking/test_aruco_scene.py), so these tables test it on a look
it was not tuned to. ``tables(quick)`` returns:

- ``cell_throughput``: a 1080p H.264 clip of two pairs (four markers): the plain decode rate
  (cv2.VideoCapture.read), then ``track_markers`` + ``pair_psi`` on the same file (decode
  included) and the naive peer, alternated in one run; the ratio to plain decode is the bar
  (>= 0.67).
- ``cell_peers``: our psi beside the naive peer (ArUco's SUBPIX corners, full-frame detection,
  and the first, lower-error IPPE_SQUARE solution of cv2.solvePnP) over views, lenses and
  marker sizes, plus the corner-noise stress case of a long lens face-on (with the oracle that
  always picks the right IPPE solution as the floor): RMS and max error, sign errors where
  |psi| > 2 degrees, coverage of the 95 % interval, frames per second (tracking only).
- ``cell_coverage``: psi's 95 % interval over six seeds per condition (long lens face-on
  lossless and through H.264 at crf 18 and 23, a frontal view lossless and at crf 23): its
  coverage of the truth pooled and per clip, the RMS error and the sign errors.
- ``cell_h264``: psi through H.264 over view angles (0, 20, 40 deg), marker sizes (50, 65,
  85, 120 px frontal) and crf 18 / 23 / 26, one row per clip, beside the floor of the solution
  choice (each marker's IPPE solution nearest the truth, per frame and smoothed as ours is)
  and all-intra and no-B-frame encodes of the frontal clips: what the codec leaves of the
  perspective a frontal tile's fold rests on.
- ``cell_keyframes``: psi's stated error through H.264 with keyframes every 1 and 3 s over
  views, crf and seeds (300-frame clips): coverage per group and per clip, RMS z, and how
  the per-frame error and the keyframe steps compare with their stated errors.
- ``cell_knobs``: speed against error over the knobs of ``track_markers`` (corner refinement,
  region search on or off, downscaling) on the 1080p clip, decode included, each run's ratio
  against a plain decode measured just before it.
- ``cell_corners``: corner error of each refinement method against the projected truth over
  marker sizes and blur: the measurement behind the default (``edges``).
- ``cell_stress``: the corner-noise stress case of ``cell_peers`` (a long lens face-on) over
  thirty seeds: our psi's RMS error, sign errors and coverage beside the oracle's.
- ``cell_ambiguity``: single markers nearly face-on under Gaussian corner noise over lenses,
  marker sizes, noise and tilt ranges: each pose's normal error along the direction to its
  other IPPE solution, in units of its stated variance, linearised alone and with the spread
  towards the other solution (``tracking.aruco._ambiguity_spread``), by how far apart the two
  solutions are in units of that stated error.
- ``cell_order``: psi smoothed by a locally linear (order 2) against a locally quadratic
  (order 3, the default, restarted at fast changes) trend on the same poses: the corner
  stress case over seeds and rendered clips lossless and through H.264 over views and seeds
  (RMS, sign errors, coverage, rms z).
- ``cell_snaps``: the same two trends at fast snaps (psi drifting, then through zero in 1 to
  6 frames) over views and crf: RMS over the clip and the largest error about the snap.

Times are wall-clock on a shared machine: compare ratios within one run.
"""

from __future__ import annotations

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
from benchmarks._common import timed, write_h264  # noqa: E402
from fitting.sign import NEAR_ZERO_SD, sign_verdict  # noqa: E402
from slowkinks.render.cell import (  # noqa: E402
    camera_pose,
    cell_background,
    draw_cell_frame,
    marker_corners_3d,
    marker_tile,
    pair_psi_deg,
    pair_tile_poses,
    project,
)
from tracking.aruco import (  # noqa: E402
    MarkerDetector,
    _ambiguity_spread,
    _candidates,
    get_dictionary,
    pair_psi,
    poses_from_corners,
    track_markers,
)
from tracking.frames import open_frames  # noqa: E402
from tracking.pose import (  # noqa: E402
    pose_candidates,
    psi_deg,
    psi_gradient,
    smooth_series,
    square_points,
)

DICT = "DICT_4X4_50"
MM = 12.0


def camera(f: float, size: tuple[int, int]) -> np.ndarray:
    return np.array([[f, 0.0, size[0] / 2], [0.0, f, size[1] / 2], [0.0, 0.0, 1.0]])


def cell_clip(psi: np.ndarray, *, size=(1920, 1080), f: float = 2200.0, px: float = 90.0,
              tilt: float = 30.0, azimuth: float = 20.0, blur: float = 0.8,
              noise: float = 3.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grey frames (n, h, w) of pairs folding through ``psi`` (n, n_pairs), the true psi and
    the camera matrix."""
    psi = np.asarray(psi, dtype=float).reshape(len(psi), -1)
    k = camera(f, size)
    tiles = [marker_tile(cv2.aruco.DICT_4X4_50, i, MM) for i in range(2 * psi.shape[1])]
    background = cell_background(size, seed=seed)
    frames, truth = [], []
    for i, poses in enumerate(clip_poses(psi, f=f, px=px, tilt=tilt, azimuth=azimuth)):
        frames.append(draw_cell_frame(k, zip(tiles, poses, strict=True), size=size,
                                      background=background, blur=blur, noise=noise,
                                      seed=seed * 10_000 + i))
        truth.append([pair_psi_deg(poses[2 * q], poses[2 * q + 1])
                      for q in range(psi.shape[1])])
    return np.array(frames), np.array(truth), k


def clip_poses(psi: np.ndarray, *, f: float, px: float, tilt: float, azimuth: float) -> list:
    """The true tile poses (slowkinks.render.cell.TilePose) of each frame of
    :func:`cell_clip`: [pair 1 a, pair 1 b, pair 2 a, ...] per frame."""
    psi = np.asarray(psi, dtype=float).reshape(len(psi), -1)
    side = marker_tile(cv2.aruco.DICT_4X4_50, 0, MM).side_mm
    rot, t = camera_pose(distance_mm=f * MM / px, tilt_deg=tilt, azimuth_deg=azimuth)
    return [pair_tile_poses(list(p), side, rot, t) for p in psi]


def naive_psi(frames, k: np.ndarray, pairs) -> pd.DataFrame:
    """The peer: ArUco SUBPIX corners in the full frame and cv2.solvePnP's IPPE_SQUARE pose
    (its first, lower-error solution) per marker; psi per DESIGN section 4."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(get_dictionary(DICT), params)
    obj = square_points(MM)
    rows = []
    for frame in frames:
        image = frame.image
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        corners, ids, _ = detector.detectMarkers(grey)
        pose = {}
        for c, i in zip(corners, [] if ids is None else ids.ravel(), strict=False):
            ok, rvec, tvec = cv2.solvePnP(obj, c.reshape(4, 1, 2).astype(np.float64), k, None,
                                          flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if ok:
                pose[int(i)] = (cv2.Rodrigues(rvec)[0][:, 2], tvec.ravel())
        for number, (a, b) in enumerate(pairs, start=1):
            psi = np.nan
            if a in pose and b in pose:
                psi = float(psi_deg(pose[a][0], pose[b][0], pose[a][1], pose[b][1]))
            rows.append((frame.index, number, psi))
    table = pd.DataFrame(rows, columns=["frame", "pair", "psi_deg"])
    return table.sort_values(["pair", "frame"], ignore_index=True)


def score(table: pd.DataFrame, truth: np.ndarray) -> dict:
    """psi RMS and max error, sign errors where |psi| > 2 deg, coverage of the 95 % interval."""
    t = np.asarray(truth).T.ravel()
    est = table["psi_deg"].to_numpy()
    err = est - t
    out = {"psi_rms_deg": float(np.sqrt(np.nanmean(err**2))),
           "psi_max_deg": float(np.nanmax(np.abs(err))),
           "sign_errors": int(np.sum((np.abs(t) > 2) & (np.sign(est) != np.sign(t)))),
           "missing": int(np.sum(~np.isfinite(est)))}
    if "psi_stderr_deg" in table:
        z = err / table["psi_stderr_deg"].to_numpy()
        out["coverage95"] = float(np.nanmean(np.abs(z) < 1.96))
    return out


def ours(source, k: np.ndarray, pairs, *, smooth: bool = True, **options) -> pd.DataFrame:
    ids = sorted({m for p in pairs for m in p})
    poses = track_markers(source, dictionary=DICT, marker_mm=MM, camera_matrix=k, ids=ids,
                          **options)
    return pair_psi(poses, pairs, smooth=smooth)


def _plain_decode(path: Path) -> int:
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def _best_rate(fn, n_frames: int, repeats: int) -> tuple[float, object]:
    """(frames per second of the best of ``repeats`` runs, the last run's result)."""
    seconds, out = timed(fn, repeats)
    return n_frames / seconds, out


PAIRS = [(0, 1), (2, 3)]


def snap_psi(n: int) -> np.ndarray:
    """Pair 1 snaps through zero, pair 2 creeps."""
    return np.column_stack([24.0 * np.cos(np.linspace(0, np.pi, n)), np.linspace(16, 11, n)])


def cell_throughput(path: Path, truth: np.ndarray, k: np.ndarray, *, repeats: int = 2
                    ) -> pd.DataFrame:
    n = len(truth)
    runs = {"plain decode (cv2.VideoCapture.read)": lambda: _plain_decode(path),
            "open_frames (decode only)": lambda: sum(1 for _ in open_frames(path)),
            "track_markers + pair_psi (defaults)": lambda: ours(open_frames(path), k, PAIRS),
            "naive peer (SUBPIX, full frame, first IPPE)":
                lambda: naive_psi(open_frames(path), k, PAIRS)}
    rates = {name: [] for name in runs}
    outputs = {}
    for _ in range(repeats):  # alternate, so that the load of the machine hits all alike
        for name, fn in runs.items():
            rate, out = _best_rate(fn, n, 1)
            rates[name].append(rate)
            outputs[name] = out
    plain = max(rates["plain decode (cv2.VideoCapture.read)"])
    rows = []
    for name in runs:
        row = {"run": name, "fps": max(rates[name]), "ratio_to_decode": max(rates[name]) / plain}
        if isinstance(outputs[name], pd.DataFrame):
            row.update(score(outputs[name], truth))
        rows.append(row)
    return pd.DataFrame(rows)


def cell_knobs(path: Path, truth: np.ndarray, k: np.ndarray, *, quick: bool) -> pd.DataFrame:
    n = len(truth)
    grid = [dict(refinement=r, roi=roi) for r in ("edges", "subpix", "contour", "apriltag",
                                                   "none") for roi in (True, False)]
    grid += [dict(refinement=r, roi=roi, downscale=2.0) for r in ("edges", "subpix")
             for roi in (True, False)]
    # the face's inner edges in the pose fit, the smoothing along the clip
    grid += [dict(refinement="edges", roi=True, lines=False),
             dict(refinement="edges", roi=True, smooth=False),
             dict(refinement="edges", roi=True, lines=False, smooth=False)]
    if quick:
        grid = [g for g in grid if g["refinement"] in ("edges", "subpix")]
    rows = []
    for options in grid:
        # the reference decode right before each run: the machine's load drifts
        plain, _ = _best_rate(lambda: _plain_decode(path), n, 1)
        rate, table = _best_rate(lambda o=options: ours(open_frames(path), k, PAIRS, **o), n, 1)
        rows.append({"refinement": options["refinement"], "roi": options["roi"],
                     "downscale": options.get("downscale", 1.0),
                     "lines": options.get("lines", options["refinement"] == "edges"),
                     "smooth": options.get("smooth", True), "fps": rate,
                     "ratio_to_decode": rate / plain, **score(table, truth)})
    return pd.DataFrame(rows)


def long_lens_corners(seed: int, n: int = 240, noise: float = 0.3, px: float = 100.0):
    """The stress case: corners of a pair through f = 6000 px, nearly face-on, with Gaussian
    corner noise, folding from +30 through zero to -30 degrees. Returns the poses table input,
    the truth and the oracle's psi (each marker's IPPE solution nearest the truth)."""
    rng = np.random.default_rng(seed)
    k = camera(6000.0, (1920, 1080))
    rot0, t0 = camera_pose(distance_mm=6000.0 * MM / px, tilt_deg=3.0, azimuth_deg=30.0,
                           roll_deg=10.0)
    psi = 30.0 * np.cos(np.linspace(0.0, np.pi, n))
    frame, marker, corners, truth, oracle = [], [], [], [], []
    for i, p in enumerate(psi):
        poses = pair_tile_poses([p], 2 * MM, rot0, t0)
        picked = []
        for m, pose in enumerate(poses):
            c = project(k, marker_corners_3d(pose, MM)) + rng.normal(0.0, noise, (4, 2))
            frame.append(i)
            marker.append(m)
            corners.append(c)
            cands = pose_candidates(c, k, MM)
            picked.append(max(cands, key=lambda s, n_=pose.normal: s.normal @ n_))
        truth.append(pair_psi_deg(*poses))
        oracle.append(psi_deg(picked[0].normal, picked[1].normal, picked[0].tvec,
                              picked[1].tvec))
    return k, (frame, marker, corners), np.array(truth)[:, None], np.array(oracle)


def cell_peers(*, quick: bool) -> pd.DataFrame:
    n = 8 if quick else 48
    size = (960, 540)
    conditions = {
        "frontal, f 1400, 85 px": dict(f=1400.0, px=85, tilt=0.0),
        "40 deg, f 1400, 80 px": dict(f=1400.0, px=80, tilt=40.0, azimuth=30.0, blur=1.0),
        "20 deg, f 900, 50 px": dict(f=900.0, px=50, tilt=20.0, azimuth=-40.0),
        "face-on, f 6000, 90 px": dict(f=6000.0, px=90, tilt=0.0),
        "face-on, f 6000, 90 px, H.264 crf 18": dict(f=6000.0, px=90, tilt=0.0, crf=18,
                                                     seeds=(11, 12, 13)),
        "face-on, f 6000, 90 px, H.264 crf 23": dict(f=6000.0, px=90, tilt=0.0, crf=23,
                                                     seeds=(11, 12, 13)),
        "face-on, f 6000, 90 px, H.264 crf 28": dict(f=6000.0, px=90, tilt=0.0, crf=28,
                                                     seeds=(11, 12, 13)),
    }
    rows = []
    psi = 24.0 * np.cos(np.linspace(0, np.pi, n))
    with tempfile.TemporaryDirectory() as tmp:
        runs = [(name, kw, seed) for i, (name, kw) in enumerate(conditions.items())
                for seed in kw.get("seeds", (i + 1,))[:1 if quick else None]]
        for name, kw, seed in runs:
            kw = {key: v for key, v in kw.items() if key != "seeds"}
            crf = kw.pop("crf", None)
            frames, truth, k = cell_clip(psi, size=size, seed=seed, **kw)
            if crf is not None:
                path = write_h264(frames, Path(tmp) / f"peer{seed}.mp4", crf=crf)
                frames = np.array([f.image for f in open_frames(path)])
            if "seeds" in conditions[name]:
                name = f"{name}, seed {seed}"
            for method, run in (("ours", lambda fr=frames, k_=k: ours(
                    open_frames(fr), k_, [(0, 1)])),
                                ("ours, per frame (no smoothing)", lambda fr=frames, k_=k: ours(
                                    open_frames(fr), k_, [(0, 1)], smooth=False)),
                                ("naive first IPPE", lambda fr=frames, k_=k: naive_psi(
                                    open_frames(fr), k_, [(0, 1)]))):
                rate, table = _best_rate(run, n, 1)
                rows.append({"condition": name, "method": method, **score(table, truth),
                             "fps": rate})
    for seed in range(1 if quick else 3):
        k, (frame, marker, corners), truth, oracle = long_lens_corners(seed, 60 if quick else 240)
        name = f"corners: face-on, f 6000, 100 px, 0.3 px noise, seed {seed}"
        t0 = time.perf_counter()
        table = pair_psi(poses_from_corners(frame, marker, corners, marker_mm=MM,
                                            camera_matrix=k), [(0, 1)])
        rate = len(truth) / (time.perf_counter() - t0)
        rows.append({"condition": name, "method": "ours", **score(table, truth), "fps": rate})
        per_frame = pair_psi(poses_from_corners(frame, marker, corners, marker_mm=MM,
                                                camera_matrix=k), [(0, 1)], smooth=False)
        rows.append({"condition": name, "method": "ours, per frame (no smoothing)",
                     **score(per_frame, truth), "fps": np.nan})
        first = [pose_candidates(c, k, MM)[0] for c in corners]
        naive = [psi_deg(first[2 * i].normal, first[2 * i + 1].normal, first[2 * i].tvec,
                         first[2 * i + 1].tvec) for i in range(len(truth))]
        rows.append({"condition": name, "method": "naive first IPPE",
                     **score(pd.DataFrame({"psi_deg": naive}), truth), "fps": np.nan})
        rows.append({"condition": name, "method": "oracle IPPE choice (floor)",
                     **score(pd.DataFrame({"psi_deg": oracle}), truth), "fps": np.nan})
    return pd.DataFrame(rows)


def cell_coverage(*, quick: bool) -> pd.DataFrame:
    """psi's stated error over seeds: the coverage of its 95 % interval pooled over the clips of
    each condition (the bar: about 0.90 to 0.98) and its range per clip, beside the RMS error
    and the sign errors, for a long lens face-on lossless and through H.264 at crf 18 and 23
    (the codec's errors persist along the clip and hit both tiles alike) and a frontal view."""
    n = 8 if quick else 48
    seeds = (11,) if quick else (11, 12, 13, 14, 15, 16)
    psi = 24.0 * np.cos(np.linspace(0, np.pi, n))
    views = {"face-on, f 6000, 90 px": dict(f=6000.0, px=90, tilt=0.0),
             "frontal, f 1400, 85 px": dict(f=1400.0, px=85, tilt=0.0)}
    conditions = [(view, crf) for view in views for crf in (None, 18, 23)
                  if view.startswith("face-on") or crf in (None, 23)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for view, crf in conditions:
            z, per_clip, rms, signs = [], [], [], 0
            for seed in seeds:
                frames, truth, k = cell_clip(psi, size=(960, 540), seed=seed, **views[view])
                if crf is not None:
                    path = write_h264(frames, Path(tmp) / f"cov{seed}.mp4", crf=crf)
                    frames = np.array([f.image for f in open_frames(path)])
                table = ours(open_frames(frames), k, [(0, 1)])
                err = table["psi_deg"].to_numpy() - truth.ravel()
                z.append(err / table["psi_stderr_deg"].to_numpy())
                per_clip.append(float(np.mean(np.abs(z[-1]) < 1.96)))
                rms.append(float(np.sqrt(np.mean(err**2))))
                signs += score(table, truth)["sign_errors"]
            rows.append({"condition": view, "codec": "lossless" if crf is None else f"crf {crf}",
                         "clips": len(seeds),
                         "coverage95": float(np.mean(np.abs(np.concatenate(z)) < 1.96)),
                         "coverage95_min": min(per_clip), "coverage95_max": max(per_clip),
                         "psi_rms_deg_max": max(rms), "sign_errors": signs})
    return pd.DataFrame(rows)


def _oracle_frame_psi(poses: pd.DataFrame, true_poses: list, pair: tuple[int, int]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame psi (T,) of one pair from each marker's IPPE solution nearest the true
    normal, and its variance (T,) deg^2 from those solutions' normal covariances: the floor
    of any choice between the solutions, without smoothing."""
    picked = []
    for m in pair:
        cands = _candidates(poses[poses["marker"] == m].sort_values("frame"))
        truth = np.array([p[m].normal for p in true_poses])
        alt = np.sum(cands[1][0] * truth, axis=1) > np.sum(cands[0][0] * truth, axis=1)
        # normals, centres and normal covariances of the nearer solution
        picked.append([np.where(alt.reshape((-1,) + (1,) * (cands[0][i].ndim - 1)),
                                cands[1][i], cands[0][i]) for i in (0, 3, 2)])
    (n_a, c_a, cov_a), (n_b, c_b, cov_b) = picked
    g_a, g_b = psi_gradient(n_a, n_b, c_a, c_b)
    var = (np.einsum("ti,tij,tj->t", g_a, cov_a, g_a)
           + np.einsum("ti,tij,tj->t", g_b, cov_b, g_b))
    return psi_deg(n_a, n_b, c_a, c_b), var


H264_VIEWS = {"frontal, f 1400": dict(f=1400.0, tilt=0.0),
              "20 deg, f 1400": dict(f=1400.0, tilt=20.0, azimuth=-40.0),
              "40 deg, f 1400": dict(f=1400.0, tilt=40.0, azimuth=30.0)}


_ENCODES = {(): "", ("-g", "1"): ", all intra", ("-bf", "0"): ", no B-frames"}


def cell_h264(*, quick: bool) -> pd.DataFrame:
    """psi through H.264 (libx264, its default keyframe spacing: one keyframe in these clips)
    over view angles, marker sizes and crf, one row per clip (psi 24 cos through zero, 48
    frames, 960x540): our psi and per-frame psi beside the floor of the solution choice
    (each marker's IPPE solution nearest the truth: per frame, and smoothed as ours is, with
    its sign errors) and, for the frontal view, an all-intra encode of the same frames
    (``-g 1``: every frame coded on its own) and one without B-frames (``-bf 0``). Frontal
    50 px markers: the oracle's smoothed psi keeps sign errors at the crossing, so they come
    from the frames' psi, not from the choice or the smoothing."""
    n = 8 if quick else 48
    seeds = (11,) if quick else (11, 12, 13)
    psi = 24.0 * np.cos(np.linspace(0, np.pi, n))
    runs = [(view, 85.0, crf, ()) for view in H264_VIEWS for crf in (18, 23, 26)]
    runs += [("frontal, f 1400", px, 23, ()) for px in (50.0, 65.0, 120.0)]
    runs += [("frontal, f 1400", px, 23, extra) for px in (50.0, 85.0)
             for extra in (("-g", "1"), ("-bf", "0"))]
    runs += [("20 deg, f 1400", 50.0, 23, ())]
    if quick:
        runs = runs[1:2]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for view, px, crf, extra in runs:
            for seed in seeds:
                kw = dict(H264_VIEWS[view], px=px)
                frames, truth, k = cell_clip(psi, size=(960, 540), seed=seed, **kw)
                path = write_h264(frames, Path(tmp) / "h264.mp4", crf=crf, extra=extra)
                poses = track_markers(open_frames(path), dictionary=DICT, marker_mm=MM,
                                      camera_matrix=k, ids=[0, 1])
                table = pair_psi(poses, [(0, 1)])
                true_poses = clip_poses(psi, azimuth=kw.pop("azimuth", 20.0), **kw)
                oracle, oracle_var = _oracle_frame_psi(poses, true_poses, (0, 1))
                frame_err = table["psi_frame_deg"].to_numpy() - truth.ravel()
                smoothed = score(pd.DataFrame({"psi_deg": smooth_series(
                    table["frame"].to_numpy(), oracle, np.sqrt(oracle_var))[0]}), truth)
                rows.append({"view": view, "marker_px": px,
                             "codec": f"crf {crf}{_ENCODES[extra]}",
                             "seed": seed, **score(table, truth),
                             "frame_rms_deg": float(np.sqrt(np.nanmean(frame_err**2))),
                             "oracle_frame_rms_deg": float(np.sqrt(np.nanmean(
                                 (oracle - truth.ravel()) ** 2))),
                             "oracle_smoothed_rms_deg": smoothed["psi_rms_deg"],
                             "oracle_smoothed_sign_errors": smoothed["sign_errors"]})
    return pd.DataFrame(rows)


KEYFRAME_VIEWS = {"face-on, f 6000, 90 px": dict(f=6000.0, px=90, tilt=0.0),
                  "frontal, f 1400, 85 px": dict(f=1400.0, px=85, tilt=0.0),
                  "20 deg, f 1400, 85 px": dict(f=1400.0, px=85, tilt=20.0, azimuth=-40.0),
                  "40 deg, f 1400, 85 px": dict(f=1400.0, px=85, tilt=40.0, azimuth=30.0)}


def keyframe_steps(frame: np.ndarray, y: np.ndarray, sd: np.ndarray, keyframe: np.ndarray, *,
                   window: int = 45, min_side: int = 8) -> np.ndarray:
    """The step of a per-frame series at each keyframe past the first: a quadratic plus a step
    at the keyframe, weighted by 1 / sd^2, through the inter-coded frames on both sides (up to
    ``window`` frames each way, within the neighbouring keyframes). Rows (k, 3): the step,
    its variance under the stated sd, the mean sd^2 of the frames used. An error that the
    codec renews at each keyframe (and holds through the inter frames) makes the steps
    larger than their variance says; one common to intra and inter frames does not."""
    keys = np.flatnonzero(keyframe)
    rows = []
    for i, k in enumerate(keys[1:], start=1):
        stop = keys[i + 1] if i + 1 < len(keys) else len(y)
        span = np.r_[max(keys[i - 1] + 1, k - window):k, k + 1:min(stop, k + window + 1)]
        span = span[np.isfinite(y[span]) & np.isfinite(sd[span]) & (sd[span] > 0)]
        dt = (frame[span] - frame[k]).astype(float)
        if np.count_nonzero(dt < 0) < min_side or np.count_nonzero(dt > 0) < min_side:
            continue
        x = np.column_stack([np.ones_like(dt), dt, dt**2, dt > 0])
        w = 1.0 / sd[span] ** 2
        cov = np.linalg.inv((x.T * w) @ x)
        rows.append((float((cov @ ((x.T * w) @ y[span]))[3]), cov[3, 3],
                     float(np.mean(sd[span] ** 2))))
    return np.array(rows).reshape(-1, 3)


def cell_keyframes(*, quick: bool) -> pd.DataFrame:
    """psi's stated error through H.264 with keyframes every 30 and 90 frames (1 and 3 s at 30
    fps; libx264 ``-g``), over views, crf 18 / 23 / 28 and seeds (psi 24 cos through zero over
    300 frames, 960x540), beside the lossless clip: per group the pooled coverage of the 95 %
    interval, its range per clip, the RMS of error / stated error, and two diagnostics that
    only the truth gives or that the clip gives: ``frame_z2`` the mean (error / stated)^2 of
    the per-frame psi (the per-frame error's calibration: 1 if right; frames whose solution is
    clear), and ``step_z2`` the mean (step / its stated sd)^2 at the keyframes
    (:func:`keyframe_steps` on the per-frame psi: the part of the codec's error that each
    keyframe renews). The sign's verdict (fitting.sign.sign_verdict): ``clips_flipped`` the
    clips with psi of the wrong sign beyond its 2-stderr band about zero (a mirrored stretch),
    ``clips_undecided`` those the verdict calls undecided, ``flipped_but_decided`` the misses,
    ``sign_nats_min`` the weakest stretch's effective evidence (nats)."""
    n = 60 if quick else 300
    seeds = (11,) if quick else (11, 12)
    encodes = [(23, 30)] if quick else [(c, g) for c in (18, 23, 28) for g in (30, 90)]
    views = dict(list(KEYFRAME_VIEWS.items())[:1]) if quick else KEYFRAME_VIEWS
    psi = 24.0 * np.cos(np.linspace(0, np.pi, n))
    clips: dict[tuple, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for view, kw in views.items():
            for seed in seeds:
                frames, truth, k = cell_clip(psi, size=(960, 540), seed=seed, **kw)
                for crf, gop in [(None, None), *encodes]:
                    source = open_frames(frames, fps=30.0)
                    if crf is not None:
                        source = open_frames(write_h264(frames, Path(tmp) / "kf.mp4", crf=crf,
                                                        extra=("-g", str(gop))))
                    key = np.asarray(source.keyframes)
                    table = ours(source, k, [(0, 1)])
                    err = table["psi_deg"].to_numpy() - truth.ravel()
                    z = err / table["psi_stderr_deg"].to_numpy()
                    frame_sd = table["psi_frame_stderr_deg"].to_numpy()
                    clear = table["ambiguity"].to_numpy() < 0.05
                    frame_z = (table["psi_frame_deg"].to_numpy() - truth.ravel()) / frame_sd
                    steps = (keyframe_steps(table["frame"].to_numpy(),
                                            table["psi_frame_deg"].to_numpy(),
                                            np.where(clear, frame_sd, np.nan), key)
                             if crf is not None else np.zeros((0, 3)))
                    verdict = sign_verdict(table["frame"], table["psi_deg"],
                                           table["psi_stderr_deg"], table["mirror_nats"])
                    est, sd = table["psi_deg"].to_numpy(), table["psi_stderr_deg"].to_numpy()
                    true = truth.ravel()
                    flipped = ((np.abs(true) > 2) & (np.sign(est) != np.sign(true))
                               & (np.abs(est) > NEAR_ZERO_SD * sd))
                    clips.setdefault((view, crf, gop), []).append({
                        "z": z, "rms": float(np.sqrt(np.mean(err**2))),
                        "signs": score(table, truth)["sign_errors"],
                        "flipped": bool(flipped.any()), "undecided": not verdict.decided,
                        "weakest": verdict.effective_nats,
                        "frame_z2": float(np.mean(frame_z[clear] ** 2)),
                        "step_z2": float(np.mean(steps[:, 0] ** 2 / steps[:, 1]))
                        if len(steps) else np.nan})
    rows = []
    for (view, crf, gop), runs in clips.items():
        z = np.concatenate([r["z"] for r in runs])
        per_clip = [float(np.mean(np.abs(r["z"]) < 1.96)) for r in runs]
        rows.append({"view": view, "codec": "lossless" if crf is None else f"crf {crf}",
                     "keyframes_every": gop, "clips": len(runs),
                     "coverage95": float(np.mean(np.abs(z) < 1.96)),
                     "coverage95_min": min(per_clip), "coverage95_max": max(per_clip),
                     "rms_z": float(np.sqrt(np.mean(z**2))),
                     "psi_rms_deg_max": max(r["rms"] for r in runs),
                     "sign_errors": sum(r["signs"] for r in runs),
                     "clips_flipped": sum(r["flipped"] for r in runs),
                     "clips_undecided": sum(r["undecided"] for r in runs),
                     "flipped_but_decided": sum(r["flipped"] and not r["undecided"]
                                                for r in runs),
                     "sign_nats_min": min(r["weakest"] for r in runs),
                     "frame_z2": float(np.mean([r["frame_z2"] for r in runs])),
                     "step_z2": float(np.mean([r["step_z2"] for r in runs]))})
    return pd.DataFrame(rows)


def cell_corners(*, quick: bool) -> pd.DataFrame:
    size = (640, 480)
    k = camera(1400.0, size)
    rng = np.random.default_rng(5)
    tiles = [marker_tile(cv2.aruco.DICT_4X4_50, i, MM) for i in range(2)]
    rows = []
    n_views = 1 if quick else 8
    for px in (40.0, 80.0, 150.0):
        for blur in (0.0, 1.0, 1.5):
            err = {m: [] for m in ("edges", "subpix", "contour", "apriltag", "none")}
            took = dict.fromkeys(err, 0.0)
            for v in range(n_views):
                rot, t = camera_pose(distance_mm=1400.0 * MM / px, tilt_deg=rng.uniform(0, 45),
                                     azimuth_deg=rng.uniform(-90, 90),
                                     roll_deg=rng.uniform(-30, 30))
                poses = pair_tile_poses([rng.uniform(-30, 30)], tiles[0].side_mm, rot, t)
                image = draw_cell_frame(k, zip(tiles, poses, strict=True), size=size,
                                        blur=blur, noise=3.0, seed=v)
                truth = [project(k, marker_corners_3d(p, MM)) for p in poses]
                for method in err:
                    detector = MarkerDetector(DICT, [0, 1], refinement=method, camera_matrix=k,
                                              roi=False)
                    t0 = time.perf_counter()
                    found = detector.find(image, 0)
                    took[method] += time.perf_counter() - t0
                    for m, c in zip(found.ids, found.corners, strict=True):
                        err[method].append(c - truth[m])
            for method, e in err.items():
                e = np.array(e)
                rows.append({"marker_px": px, "blur_px": blur, "method": method,
                             "found": len(e), "corner_rms_px": float(np.sqrt(np.mean(e**2))),
                             "mean_shift_px": float(np.linalg.norm(e.mean(axis=(0, 1)))),
                             "ms_per_frame": 1000 * took[method] / n_views})
    return pd.DataFrame(rows)


def cell_stress(*, quick: bool) -> pd.DataFrame:
    """The long-lens corner stress case (:func:`long_lens_corners`) per seed: psi's RMS and max
    error, sign errors where |psi| > 2 deg and coverage of the 95 % interval, beside the
    oracle's (each marker's IPPE solution nearest the truth, per frame). Measured over seeds 0
    to 29 with the ambiguity spread in psi's variance and the locally linear trend: sign errors
    in 5 seeds, 9 frames, every one at |psi| 2.2 to 3.0 deg and within 2.1 stated sd of the
    truth (the crossing 6 to 8 frames off); without the spread 10 seeds, 160 frames (seed 27
    the mirrored path). With the locally quadratic trend (the default since session 9): 3
    frames in 2 seeds (8 and 9), RMS 0.28 to 1.52 deg, mean 0.69."""
    rows = []
    for seed in range(2 if quick else 30):
        k, (frame, marker, corners), truth, oracle = long_lens_corners(seed, 60 if quick else 240)
        table = pair_psi(poses_from_corners(frame, marker, corners, marker_mm=MM,
                                            camera_matrix=k), [(0, 1)])
        floor = score(pd.DataFrame({"psi_deg": oracle}), truth)
        rows.append({"seed": seed, **score(table, truth),
                     "oracle_rms_deg": floor["psi_rms_deg"],
                     "oracle_sign_errors": floor["sign_errors"]})
    return pd.DataFrame(rows)


ORDER_VIEWS = {"face-on, f 6000, 90 px": dict(f=6000.0, px=90, tilt=0.0),
               "frontal, f 1400, 85 px": dict(f=1400.0, px=85, tilt=0.0),
               "40 deg, f 1400, 80 px": dict(f=1400.0, px=80, tilt=40.0, azimuth=30.0, blur=1.0)}


def cell_order(*, quick: bool) -> pd.DataFrame:
    """psi smoothed by a locally linear (order 2) and a locally quadratic (order 3, the
    default since session 9, restarted at the fast changes tracking.pose.trend_breaks finds)
    trend on the same poses (``pair_psi(..., order=)``): the corner stress case over seeds
    (:func:`long_lens_corners`) and rendered clips (psi 24 cos through zero, 48 frames,
    960x540) lossless and through H.264 crf 18 / 23 over views and seeds: per group the mean
    and max RMS error, sign errors where |psi| > 2 deg, pooled coverage of the 95 % interval
    and the RMS of error / stated error.

    Measured (session 8, load 13 to 16, 418 s): order 3 has the lower RMS in every group
    (stress 0.99 -> 0.69 deg mean, sign errors 9 frames in 5 seeds -> 3 in 2; face-on lossless
    0.167 -> 0.098; frontal crf 23 0.90 -> 0.77, max 1.09 -> 1.00; 40 deg 8 to 24 % lower),
    coverage within 0.01 to 0.03 of order 2's; through H.264 tracking.pose.persistent_variance
    keeps its coverage (face-on crf 18 seed 14: 0.27 -> 1.00). The marginal likelihood cannot
    choose the order (it prefers order 2 by 8 to 12 nats in every stress seed), nor can the
    smoother's leave-one-out error (session 9: per clip it picks order 3 in 50 to 104 of 123
    smooth clips and in 20 to 27 of 34 fast snaps, where order 2 is better); what order 3
    lacked was a restart at snaps (:func:`cell_snaps`), and with it no clip here restarts
    (smooth sweeps gain at most 1.8 nats from the best restart, the threshold is 10), so these
    rows are the session 8 order 3 figures. The stress case's remaining sign errors are the
    floor at the crossing: over seeds 0 to 29 the error where |psi| < 3 deg is 1.18 deg RMS
    (mean -0.08) against a stated 1.26, and the stated sd predicts 4.9 sign-error frames where
    |psi| > 2 deg (Phi(-|psi| / sd) summed); 3 are seen."""
    groups: dict[tuple, list] = {}
    for seed in range(2 if quick else 30):
        k, (frame, marker, corners), truth, _ = long_lens_corners(seed, 60 if quick else 240)
        poses = poses_from_corners(frame, marker, corners, marker_mm=MM, camera_matrix=k)
        groups.setdefault(("corner stress, f 6000, 100 px", "corners"), []).append(
            (poses, truth))
    n = 8 if quick else 48
    psi = 24.0 * np.cos(np.linspace(0, np.pi, n))
    views = dict(list(ORDER_VIEWS.items())[:1]) if quick else ORDER_VIEWS
    with tempfile.TemporaryDirectory() as tmp:
        for view, kw in views.items():
            for crf in (None,) if quick else (None, 18, 23):
                for seed in (11,) if quick else (11, 12, 13):
                    frames, truth, k = cell_clip(psi, size=(960, 540), seed=seed, **kw)
                    if crf is not None:
                        path = write_h264(frames, Path(tmp) / "order.mp4", crf=crf)
                        frames = np.array([f.image for f in open_frames(path)])
                    poses = track_markers(open_frames(frames), dictionary=DICT, marker_mm=MM,
                                          camera_matrix=k, ids=[0, 1])
                    groups.setdefault((view, "lossless" if crf is None else f"crf {crf}"),
                                      []).append((poses, truth))
    rows = []
    for (view, codec), clips in groups.items():
        for order in (2, 3):
            rms, z, signs, per_clip = [], [], [], []
            for poses, truth in clips:
                table = pair_psi(poses, [(0, 1)], order=order)
                err = table["psi_deg"].to_numpy() - truth.ravel()
                rms.append(float(np.sqrt(np.mean(err**2))))
                z.append(err / table["psi_stderr_deg"].to_numpy())
                per_clip.append(float(np.mean(np.abs(z[-1]) < 1.96)))
                signs.append(score(table, truth)["sign_errors"])
            z = np.concatenate(z)
            rows.append({"view": view, "codec": codec, "clips": len(clips), "order": order,
                         "psi_rms_deg_mean": float(np.mean(rms)),
                         "psi_rms_deg_max": max(rms), "sign_errors": sum(signs),
                         "clips_with_sign_errors": int(np.count_nonzero(signs)),
                         "coverage95": float(np.mean(np.abs(z) < 1.96)),
                         "coverage95_min": min(per_clip),
                         "rms_z": float(np.sqrt(np.mean(z**2)))})
    return pd.DataFrame(rows)


def snap_sweep(frames: int, n: int = 36, at: int = 16) -> np.ndarray:
    """psi drifting slowly from +18, snapping to -16 over ``frames`` frames after frame
    ``at - 1`` (on a straight line; 0: a jump between two frames), drifting on."""
    t = np.arange(n, dtype=float)
    out = np.where(t < at, 18.0 - 0.15 * t, -16.0 - 0.15 * (t - at - frames))
    ramp = (t >= at) & (t < at + frames)
    out[ramp] = 15.6 - 31.6 * (t[ramp] - at + 1) / (frames + 1)
    return out


SNAP_VIEWS = {"25 deg, f 1400, 80 px": dict(f=1400.0, px=80, tilt=25.0),
              "face-on, f 6000, 90 px": dict(f=6000.0, px=90, tilt=0.0)}


def cell_snaps(*, quick: bool) -> pd.DataFrame:
    """psi through a fast snap (:func:`snap_sweep`, 36 frames at 480x360, the snap over 1 to 6
    frames) smoothed by the locally linear trend (order 2) and the default (order 3, restarted
    at the snaps tracking.pose.trend_breaks finds), lossless and crf 23 over views and seeds:
    per row the mean RMS error, the largest error in the 16 frames about the snap, sign
    errors and coverage of the 95 % interval. Session 9 (helper A2), the default: face-on
    lossless 1- and 2-frame snaps' coverage 0.75 / 0.82 -> 0.94 / 0.92 (a stretch between
    restarts scales its variance by its own scatter); face-on crf 23 1- and 2-frame snaps
    22.9 / 22.1 deg RMS and 38 / 38 sign errors -> 1.9 / 1.8 deg and 0 / 1 (the search
    that may jump psi's level finds the snap the mirrored path smoothed over); the 4-frame
    one is still broken (seed 12: 21 deg, 18 sign errors) and order 2 is unchanged."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for view, kw in (list(SNAP_VIEWS.items())[:1] if quick else SNAP_VIEWS.items()):
            for crf in (None,) if quick else (None, 23):
                for width in (2,) if quick else (1, 2, 4, 6):
                    clips = []
                    for seed in (11,) if quick else (11, 12):
                        frames, truth, k = cell_clip(snap_sweep(width), size=(480, 360),
                                                     seed=seed, **kw)
                        if crf is not None:
                            path = write_h264(frames, Path(tmp) / "snap.mp4", crf=crf)
                            frames = np.array([f.image for f in open_frames(path)])
                        clips.append((track_markers(open_frames(frames), dictionary=DICT,
                                                    marker_mm=MM, camera_matrix=k,
                                                    ids=[0, 1]), truth.ravel()))
                    for order in (2, 3):
                        rms, near, signs, inside = [], [], 0, []
                        for poses, truth in clips:
                            table = pair_psi(poses, [(0, 1)], order=order)
                            err = table["psi_deg"].to_numpy() - truth
                            rms.append(float(np.sqrt(np.mean(err**2))))
                            near.append(float(np.abs(err[12:28]).max()))
                            signs += score(table, truth)["sign_errors"]
                            inside.append(np.abs(err / table["psi_stderr_deg"]) < 1.96)
                        rows.append({"view": view,
                                     "codec": "lossless" if crf is None else f"crf {crf}",
                                     "snap_frames": width, "clips": len(clips), "order": order,
                                     "psi_rms_deg_mean": float(np.mean(rms)),
                                     "near_snap_max_deg": max(near), "sign_errors": signs,
                                     "coverage95": float(np.mean(np.concatenate(inside)))})
    return pd.DataFrame(rows)


AMBIGUITY_CASES = ((6000.0, 100.0, 0.3, 4.0), (6000.0, 100.0, 0.3, 8.0), (3000.0, 100.0, 0.3, 8.0),
                   (10000.0, 150.0, 0.5, 6.0), (2000.0, 80.0, 0.5, 10.0), (6000.0, 100.0, 0.1, 5.0),
                   (1400.0, 50.0, 0.2, 20.0), (1400.0, 85.0, 0.05, 40.0))
_KAPPA_BINS = (0.0, 1.0, 4.0, 16.0, 64.0, 256.0, 1024.0, np.inf)


def cell_ambiguity(*, quick: bool) -> pd.DataFrame:
    """One marker, random tilts up to ``tilt_max_deg`` from face-on about random axes, random
    roll and a shift across the view, corners with Gaussian noise of ``noise_px`` through a
    lens of ``f`` px (``marker_px`` on the image); each record's IPPE solution nearest the
    truth, its normal error along u (the direction from the other solution's normal to this
    one's) as z^2 against the stated variance along u: the linearised covariance alone
    (``z2_linear``) and with ``_ambiguity_spread`` (``z2_stated``), both 1 if right; binned by
    kappa, the solutions' half distance squared over the linearised variance along u."""
    obj = square_points(MM)
    rng = np.random.default_rng(3)
    flip = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0]  # the marker's face to the camera
    rows = []
    for f, px, noise, tilt_max in AMBIGUITY_CASES[:2] if quick else AMBIGUITY_CASES:
        k = camera(f, (1920, 1080))
        distance = f * MM / px
        records = []
        for _ in range(200 if quick else 1500):
            axis = np.append(rng.normal(size=2), 0.0)
            tilt = np.radians(rng.uniform(0.0, tilt_max)) * axis / np.linalg.norm(axis)
            rot = flip @ cv2.Rodrigues(tilt)[0] @ cv2.Rodrigues(
                np.array([0.0, 0.0, rng.uniform(0.0, 2 * np.pi)]))[0]
            tvec = np.append(rng.uniform(-0.3, 0.3, 2) * distance * 540 / f, distance)
            truth = cv2.projectPoints(obj, cv2.Rodrigues(rot)[0], tvec, k, None)[0].reshape(4, 2)
            cands = pose_candidates(truth + rng.normal(0.0, noise, (4, 2)), k, MM)
            if len(cands) < 2:
                continue
            near = int(np.argmax([c.normal @ rot[:, 2] for c in cands]))
            a, b = cands[near], cands[1 - near]
            chi2 = np.array([a.sse_px2, b.sse_px2]) / noise**2
            spread = _ambiguity_spread(a.normal[None], b.normal[None], chi2[:1], chi2[1:])[0]
            u = (a.normal - b.normal) / np.linalg.norm(a.normal - b.normal)
            linear = u @ a.normal_cov @ u * noise**2
            err2 = ((a.normal - rot[:, 2]) @ u) ** 2
            records.append((np.sum((a.normal - b.normal) ** 2) / 4 / linear, err2 / linear,
                            err2 / (linear + u @ spread @ u)))
        kappa, z2_linear, z2_stated = np.array(records).T
        for lo, hi in zip(_KAPPA_BINS[:-1], _KAPPA_BINS[1:], strict=True):
            inside = (kappa >= lo) & (kappa < hi)
            if np.count_nonzero(inside) >= 20:
                rows.append({"f": f, "marker_px": px, "noise_px": noise, "tilt_max_deg": tilt_max,
                             "kappa": f"{lo:g} to {hi:g}", "n": int(np.count_nonzero(inside)),
                             "z2_linear": float(np.mean(z2_linear[inside])),
                             "z2_stated": float(np.mean(z2_stated[inside]))})
    return pd.DataFrame(rows)


def tables(quick: bool = False) -> dict[str, pd.DataFrame]:
    """Every cell table by name. Quick: a 960x540 clip of 20 frames (f 1100 px, 45 px markers)
    in place of 1920x1080, 150 frames (f 2200 px, 90 px); one repeat; 8 frames per peer
    condition; one view per corner case."""
    n = 20 if quick else 150
    view = dict(size=(960, 540), f=1100.0, px=45.0) if quick else {}
    with tempfile.TemporaryDirectory() as tmp:
        frames, truth, k = cell_clip(snap_psi(n), seed=0, **view)
        path = write_h264(frames, Path(tmp) / "cell1080.mp4", crf=18)
        del frames
        out = {"cell_throughput": cell_throughput(path, truth, k, repeats=1 if quick else 3),
               "cell_knobs": cell_knobs(path, truth, k, quick=quick)}
    out["cell_peers"] = cell_peers(quick=quick)
    out["cell_coverage"] = cell_coverage(quick=quick)
    out["cell_h264"] = cell_h264(quick=quick)
    out["cell_keyframes"] = cell_keyframes(quick=quick)
    out["cell_corners"] = cell_corners(quick=quick)
    out["cell_stress"] = cell_stress(quick=quick)
    out["cell_ambiguity"] = cell_ambiguity(quick=quick)
    out["cell_order"] = cell_order(quick=quick)
    out["cell_snaps"] = cell_snaps(quick=quick)
    return out


def main(argv: list[str] | None = None) -> int:
    return run_main(argv, name="tracking_cell", doc=__doc__, tables=tables,
                    packages=("opencv", "ffmpeg"))


if __name__ == "__main__":
    sys.exit(main())
