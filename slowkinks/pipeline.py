"""The pipeline: video -> tracks.csv -> events.csv -> fit.json and plots (DESIGN section 5).

Each stage reads the files of the one before, so a user can re-fit without re-tracking. Every
file is written atomically (``slowkinks.io``); a stage that writes a new file removes the files
derived from the old one (events, fit, plots), so a folder never mixes two runs.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING
from warnings import catch_warnings, simplefilter

import numpy as np
import pandas as pd

from slowkinks.errors import InputError
from slowkinks.io import atomic_write
from slowkinks.scene import Scene

if TYPE_CHECKING:
    from slowkinks.plots import KinkLine

log = logging.getLogger("slowkinks")

TRACKS, EVENTS, FIT = "tracks.csv", "events.csv", "fit.json"
SHARED_STDERR = "t_snap_shared_stderr_s"  # events.csv: see fitting.events.SnapEvent
ACCURACY = "accuracy.csv"  # written by slowkinks.accuracy from the report and a truth.json
REF_STDERR = "strain_ref_stderr"  # optional tracks.csv column (strip): see Series.ref_stderr
GAIN_STDERR = "strain_gain_stderr"  # optional tracks.csv column (strip): see Series.gain_stderr
KEYFRAME = "keyframe"  # optional tracks.csv column: see Series.keyframe
LAG_STDERR = "lag_stderr"  # optional tracks.csv column: see Series.lag_stderr
LAG_CORRECTION = "lag_correction"  # optional tracks.csv column: see _undo_codec_lag
# optional cell columns: psi per frame before the tracker's smoothing along the clip
PSI_FRAME, PSI_FRAME_STDERR = "psi_frame_deg", "psi_frame_stderr_deg"
FRAME_WIDTH, FRAME_HEIGHT = "frame_width_px", "frame_height_px"  # cell: see _camera_warnings
MIRROR_NATS = "mirror_nats"  # optional cell column: see Series.mirror_nats
PLOTS = {
    "strip": ("kymograph.png", "strain.png", "snap_times.png"),
    "cell": ("psi.png",),
}
TRACK_COLUMNS = {
    "strip": ("frame", "t_s", "cell", "strain"),
    "cell": ("frame", "t_s", "pair", "psi_deg"),
}
EVENT_COLUMNS = {
    "strip": ("cell", "x_mm", "t_snap_s", "t_snap_stderr_s"),
    "cell": ("pair", "t_snap_s", "t_snap_stderr_s"),
}
# (label column, value column, its stderr column) of each kind's tracks
_SERIES = {
    "strip": ("cell", "strain", "strain_stderr"),
    "cell": ("pair", "psi_deg", "psi_stderr_deg"),
}
DEMO_SCENE = "strip12.toml"


# --- file handling ----------------------------------------------------------------------------


def _write_csv(path: Path, frame: pd.DataFrame) -> None:
    with atomic_write(path, newline="") as fh:
        frame.to_csv(fh, index=False, na_rep="", float_format="%.9g")


def _remove_derived(out: Path, stage: str) -> None:
    """Remove the outputs computed from the previous version of ``stage``'s file: the later
    stages' files, the comparison with a truth, and the plots of either kind (a folder
    re-used for a clip of the other kind kept the first one's plots and accuracy.csv)."""
    later = {"track": (EVENTS, FIT), "events": (FIT,), "fit": ()}[stage]
    plots = (name for names in PLOTS.values() for name in names)
    for name in (*later, ACCURACY, *plots):
        (out / name).unlink(missing_ok=True)


def _read_csv(path: Path, columns: Sequence[str], stage: str) -> pd.DataFrame:
    if not path.is_file():
        raise InputError(f"{path}: not found (run `slowkinks {stage}` first)")
    with open(path, encoding="utf-8", errors="replace") as fh:
        header = fh.readline()
    if ";" in header and "," not in header:
        raise InputError(f"{path}: fields separated by ';' (saved by a spreadsheet set to "
                         "decimal commas?): save it as comma-separated with decimal points")
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a readable CSV file ({exc})") from None
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise InputError(
            f"{path}: column {missing[0]!r} missing (expected {', '.join(columns)}; "
            "was it made with a scene of another kind?)"
        )
    for column in columns:
        if not pd.api.types.is_numeric_dtype(frame[column]):
            raise InputError(f"{path}: column {column!r} holds non-numbers")
    return frame


@dataclass(frozen=True)
class Series:
    """Tracks in wide form: ``t_s`` (n_t,), ``frames`` (n_t,), ``labels`` (n,) cell or pair
    numbers, ``values`` (n_t, n) strain or psi (NaN where missing), ``stderr`` (n_t, n) or None;
    ``ref_stderr`` (n_t, n) or None: the part of a strain's stderr from the reference frame
    (tracks.csv's optional ``strain_ref_stderr``), an offset common to all frames of a cell;
    ``keyframe`` (n_t,) bool or None: the frame was coded on its own (tracks.csv's optional
    ``keyframe``; the other frames of a lossy video lag behind slow motion); ``lag_stderr``
    (n_t, n) or None: the part of the stderr from that lag (tracks.csv's optional
    ``lag_stderr``; the track stage has already taken the lag out of the values), large only
    while the series moves; ``lag_correction`` (n_t, n) or None: what the track stage added
    to the values to take that lag out; ``frame_values``, ``frame_stderr`` (n_t, n) or None:
    a cell's psi per frame before the tracker smoothed it along the clip (tracks.csv's
    optional ``psi_frame_deg``, ``psi_frame_stderr_deg``), whose errors the smoothing has not
    spread over neighbouring frames (lossy video still correlates them: the truss fit measures
    that from its residuals); ``mirror_nats`` (n_t, n) or None: each frame's evidence for
    psi's sign against the tiles' mirrored poses (tracks.csv's optional ``mirror_nats``);
    ``gain_stderr`` (n_t, n) or None: the relative stderr of a strain's scale, one value for
    the whole clip (tracks.csv's optional ``strain_gain_stderr``: a static pattern under the
    moving dots reads each cell's strain 1 + kappa times the true one).
    """

    t_s: np.ndarray
    frames: np.ndarray
    labels: np.ndarray
    values: np.ndarray
    stderr: np.ndarray | None
    ref_stderr: np.ndarray | None = None
    keyframe: np.ndarray | None = None
    lag_stderr: np.ndarray | None = None
    lag_correction: np.ndarray | None = None
    frame_values: np.ndarray | None = None
    frame_stderr: np.ndarray | None = None
    mirror_nats: np.ndarray | None = None
    gain_stderr: np.ndarray | None = None


def read_tracks(out: Path, scene: Scene) -> Series:
    """``out/tracks.csv`` in wide form, checked against the scene (kind, cells or pairs)."""
    path = out / TRACKS
    label, value, err = _SERIES[scene.kind]
    tracks = _read_csv(path, TRACK_COLUMNS[scene.kind], "track")
    if tracks.empty:
        raise InputError(f"{path}: no rows")
    expected = (
        np.arange(1, scene.strip.cells + 1)
        if scene.kind == "strip"
        else np.arange(1, len(scene.cell.pairs) + 1)
    )
    labels = np.sort(tracks[label].dropna().unique()).astype(int)
    if not np.array_equal(labels, expected):
        raise InputError(
            f"{path}: {label}s {labels.tolist()} do not match the scene {scene.path} "
            f"({label}s 1..{len(expected)})"
        )
    try:
        wide = tracks.pivot(index="frame", columns=label, values=value).reindex(columns=expected)
    except ValueError:
        raise InputError(f"{path}: more than one row for a frame and {label}") from None
    times = tracks.groupby("frame")["t_s"].first().reindex(wide.index)
    t_s = times.to_numpy(float)
    if not np.all(np.isfinite(t_s)):
        raise InputError(f"{path}: frames without a time t_s (set `fps` in {scene.path})")
    if np.any(np.diff(t_s) <= 0):
        bad = int(wide.index[1:][np.diff(t_s) <= 0][0])
        raise InputError(f"{path}: t_s does not increase at frame {bad}")
    stderr = None
    if err in tracks.columns:
        stderr = tracks.pivot(index="frame", columns=label, values=err)
        stderr = stderr.reindex(index=wide.index, columns=expected).to_numpy(float)
    parts = {}
    for column in (REF_STDERR, GAIN_STDERR, LAG_STDERR, LAG_CORRECTION, PSI_FRAME,
                   PSI_FRAME_STDERR, MIRROR_NATS):
        if column in tracks.columns and pd.api.types.is_numeric_dtype(tracks[column]):
            part = tracks.pivot(index="frame", columns=label, values=column)
            parts[column] = part.reindex(index=wide.index, columns=expected).to_numpy(float)
    ref_stderr = parts.get(REF_STDERR) if scene.kind == "strip" else None
    keyframe = None
    if KEYFRAME in tracks.columns:
        flags = tracks.groupby("frame")[KEYFRAME].first().reindex(wide.index)
        if flags.notna().all() and flags.isin([0, 1, True, False]).all():
            keyframe = flags.to_numpy(bool)
    return Series(t_s, wide.index.to_numpy(int), expected, wide.to_numpy(float), stderr,
                  ref_stderr, keyframe, parts.get(LAG_STDERR), parts.get(LAG_CORRECTION),
                  parts.get(PSI_FRAME), parts.get(PSI_FRAME_STDERR), parts.get(MIRROR_NATS),
                  parts.get(GAIN_STDERR) if scene.kind == "strip" else None)


def _noise_level(series: Series) -> np.ndarray | None:
    """Per-series frame-to-frame noise from the tracker's own stderr (median over frames), or
    None. The reference frame's part (``ref_stderr``, inside ``strain_stderr``) is taken out:
    it is an offset common to every frame, passed on separately (``_per_series(ref_stderr)``); so is
    the codec lag's part (``lag_stderr``), which the events take out themselves."""
    if series.stderr is None:
        return None
    return _frame_noise(series.stderr, (series.ref_stderr, series.lag_stderr))


def _frame_noise(stderr: np.ndarray, parts: Sequence[np.ndarray | None]) -> np.ndarray:
    """Median over frames (axis 0) of ``stderr`` with the ``parts`` (same shape, or None) taken
    out in quadrature; NaN where that is not a positive number."""
    var = stderr**2
    for part in parts:
        if part is not None:
            var = var - np.nan_to_num(part) ** 2
    with np.errstate(all="ignore"), catch_warnings():
        simplefilter("ignore", RuntimeWarning)
        level = np.sqrt(np.nanmedian(var, axis=0))
    return np.where(np.isfinite(level) & (level > 0), level, np.nan)


def _per_series(part: np.ndarray | None) -> np.ndarray | float:
    """Per-series median over frames of a tracks.csv part (n_t, n) common to every frame of a
    series, 0 where the tracks do not report it (or it is not a positive number)."""
    if part is None:
        return 0.0
    with np.errstate(all="ignore"), catch_warnings():
        simplefilter("ignore", RuntimeWarning)
        level = np.nanmedian(part, axis=0)
    return np.where(np.isfinite(level) & (level > 0), level, 0.0)


# --- stage 1: track ---------------------------------------------------------------------------


def _video_of(video: str | Path | None, scene: Scene) -> Path:
    if video is not None:
        return Path(video)
    if scene.video is None:
        raise InputError(f"{scene.path}: no video on the command line and no `video` key")
    return scene.video


def track(
    video: str | Path | None, scene: Scene, out: str | Path, *, progress: bool = False
) -> Path:
    """Track ``video`` (default: the scene's) into ``out/tracks.csv``; returns its path.

    Strip: ``frame,t_s,cell,strain`` (+ the tracker's extra columns); cell:
    ``frame,t_s,pair,psi_deg`` (+ extras). Raises the trackers' input errors with the video named.
    """
    from tracking.aruco import MarkerError, lens_bow, pair_psi, track_markers
    from tracking.dots import DotError
    from tracking.frames import open_frames

    out = Path(out)
    path = _video_of(video, scene)
    frames = open_frames(path, fps=scene.fps, progress=progress)
    if len(frames) and not np.isfinite(frames.times_s).any():
        raise InputError(f"{path}: frames without a clock (images, or a raw stream such as "
                         f"a Raspberry Pi camera's .h264); set `fps` in {scene.path}")
    _check_clock(frames, scene, path)
    size = _check_camera(frames, scene, path) if scene.kind == "cell" else None
    log.info("tracking %s (%d frames, %s)", path, len(frames), scene.kind)
    try:
        if scene.kind == "strip":
            tracks = _track_strip(frames, scene, path)
            readout = float(tracks["readout_s"].max()) if "readout_s" in tracks else 0.0
            if readout > 0:  # a rolling shutter on a moving camera: said, as it moves strain
                log.warning("%s: a rolling shutter's readout of %.1f ms measured and undone "
                            "(tracks.csv readout_s)", path, 1e3 * readout)
        else:
            ids = sorted({i for pair in scene.cell.pairs for i in pair})
            poses = track_markers(
                frames,
                dictionary=scene.cell.dictionary,
                marker_mm=scene.cell.marker_mm,
                camera_matrix=scene.camera.matrix_array,
                distortion=scene.camera.distortion_array,
                ids=ids,
            )
            tracks = pair_psi(poses, scene.cell.pairs)
            lens = lens_bow(poses)
            tracks["lens_k1"], tracks["lens_k1_stderr"] = lens.k1, lens.stderr
            if size is not None:
                tracks[FRAME_WIDTH], tracks[FRAME_HEIGHT] = size
            if lens.warning:
                log.warning("%s: camera: %s (scene %s)", path, lens.warning, scene.path)
    except (DotError, MarkerError) as exc:
        message = str(exc)
        if str(path) not in message and path.name not in message:
            message = f"{path}: {message}"
        if isinstance(exc, MarkerError):
            message += _markers_in_view(frames, scene)
        raise InputError(f"{message} (scene {scene.path})") from exc
    if frames.skipped:
        log.warning("%s: %d frames failed to decode (first: %d)", path, len(frames.skipped),
                    frames.skipped[0])
    tracks = _undo_codec_lag(tracks, frames.keyframes, scene.kind)
    columns = list(TRACK_COLUMNS[scene.kind])
    tracks = tracks[columns + [c for c in tracks.columns if c not in columns]]
    target = out / TRACKS
    _write_csv(target, tracks)
    _remove_derived(out, "track")
    log.info("wrote %s", target)
    return target


def _check_clock(frames, scene: Scene, path: Path) -> None:
    """InputError for a slow-motion or time-lapse clip, whose metadata records a capture rate
    far from the rate of its timestamps (a phone filming at 240 fps and stamping at 30, or
    filming one frame a second), when the scene does not set ``fps``: every time, tau and
    speed would be off by their ratio. Phones record the capture rate of plain clips too, and
    their frame rate drops in dim light: a ratio within _RETIMED is no retiming."""
    capture, stamped = frames.capture_fps, frames.fps
    if scene.fps is not None or not capture or not stamped:
        return
    if 1 / _RETIMED < capture / stamped < _RETIMED:
        return
    kind = "slow-motion" if capture > stamped else "time-lapse"
    raise InputError(f"{path}: filmed at {capture:g} fps but stamped at {stamped:g} fps (a "
                     f"{kind} clip): set `fps = {capture:g}` in {scene.path} for the "
                     f"experiment's own times (or `fps = {stamped:g}` for the playback's)")


_RETIMED = 1.5  # the smallest ratio of capture to playback rate taken as a retimed clip


# a principal point further than this share of the frame from its centre is not a calibration
# of the clip's own frames: right for a region of interest read off a calibrated sensor (its
# matrix's point moved by the region's offset), wrong for a calibration of another resolution
# or camera; a warning, since only the user knows which
_CENTRE_SHARE = 0.10
# a principal point this close (as a ratio) to the centre of a frame of the clip's aspect but
# another size is a calibration at that size (calibrated points lie within a few % of centre)
_ASPECT_MATCH = 0.05
_ROI_HINT = ("; if the clip is a region of interest of the calibrated sensor, give the "
             "sensor's own matrix and the region's top-left pixel as camera.roi_offset = "
             "[x0, y0]")


def _check_camera(frames, scene: Scene, path: Path) -> tuple[int, int] | None:
    """InputError when the scene's camera matrix cannot belong to the clip's frames (the
    video shown turned, or :func:`_principal_point` fatal); the warning of an off-centre
    principal point into the log. Returns the frames' (width, height), None when the first
    frame does not decode (the tracker reports that)."""
    try:
        height, width = frames.read(0).image.shape[:2]
    except ValueError:
        return None
    if scene.camera.roi_offset is not None:  # the user says where the frames lie on the sensor
        return width, height
    key = f"camera.matrix in {scene.path}"
    _check_turn(frames, scene, path, (width, height), key)
    verdict = _principal_point(scene.camera.matrix_array, (width, height))
    if verdict is not None:
        text, fatal = verdict
        if fatal:
            raise InputError(f"{path}: {key}: {text}{_ROI_HINT}")
        log.warning("%s: %s: %s", path, key, text)
    return width, height


def _principal_point(k: np.ndarray, size: tuple[int, int]) -> tuple[str, bool] | None:
    """What the camera matrix ``k`` (3, 3)'s principal point says against frames of ``size``
    (width, height px): None when within _CENTRE_SHARE of their centre, else (sentence,
    fatal). Fatal: outside the frame, or at the centre of a frame of the same aspect and
    another size (a camera calibrated at 1920x1080 filming at 1280x720: angles wrong without
    a word; the sentence gives the scale factor). Otherwise far from the centre only, which a
    region of interest of a calibrated sensor is: a warning (helper D, session 9: cropped from
    a 1280x960 cell clip, a region's own point 12 to 27 % off gave psi 0.010 deg RMS, the
    frame's centre in its place 0.8 to 1.5 deg)."""
    width, height = size
    cx, cy = float(k[0, 2]), float(k[1, 2])
    frame = f"the clip's frames are {width}x{height}"
    if not (0.0 <= cx <= width and 0.0 <= cy <= height):
        return (f"its principal point ({cx:g}, {cy:g}) lies outside the frame ({frame}): a "
                f"calibration for another resolution?", True)
    off = _off_centre((cx, cy), size)
    if off <= _CENTRE_SHARE:
        return None
    if max(cx, cy) < 1.0:
        return (f"its principal point is ({cx:g}, {cy:g}), a placeholder, not a calibration "
                f"({frame}): give cx, cy from calibrating this camera (`slowkinks calibrate`)",
                True)
    sx, sy = width / (2 * cx + 1), height / (2 * cy + 1)
    if abs(sx / sy - 1) < _ASPECT_MATCH:
        return (f"its principal point ({cx:g}, {cy:g}) is the centre of a "
                f"{2 * cx + 1:.0f}x{2 * cy + 1:.0f} frame, but {frame}: calibrate at the "
                f"clip's resolution, or multiply fx, fy, cx + 0.5 and cy + 0.5 by {sx:.4g} if "
                f"the camera scales its whole sensor to it", True)
    return (f"its principal point ({cx:g}, {cy:g}) is {100 * off:.0f} % of the frame from its "
            f"centre ({frame}): right for a region of interest of a calibrated sensor, but a "
            f"calibration for another resolution or aspect would put psi off by a degree or "
            f"more (set camera.roi_offset to say it is a region)", False)


def _off_centre(point: tuple[float, float], size: tuple[int, int]) -> float:
    """How far ``point`` (px) lies from the centre of a frame of ``size`` (width, height),
    as the larger share of the frame's width or height."""
    return max(abs(c - (n - 1) / 2) / n for c, n in zip(point, size, strict=True))


def _check_turn(frames, scene: Scene, path: Path, size: tuple[int, int], key: str) -> None:
    """InputError when the video is shown turned a quarter (a phone held upright: its frames
    come turned, as its display matrix asks) and the camera matrix is the stored frames' (a
    calibration in landscape): the message gives the matrix and distortion of the upright
    frames (axes swapped, one of them reversed: tangential terms turned with them)."""
    turn = getattr(frames, "rotation_deg", 0)
    k = scene.camera.matrix_array
    (fx, cx), (fy, cy) = k[0, [0, 2]], k[1, [1, 2]]
    width, height = size
    if turn not in (90, 270) or not (
            _off_centre((cx, cy), (height, width)) <= _CENTRE_SHARE
            < _off_centre((cx, cy), size)):
        return
    if turn == 270:  # the stored frame turned counter-clockwise: (u, v) -> (v, W - 1 - u)
        centre, tangential = (cy, height - 1 - cx), (-1, 1)  # (p1, p2) -> (-p2, p1)
    else:  # clockwise: (u, v) -> (H - 1 - v, u)
        centre, tangential = (width - 1 - cy, cx), (1, -1)  # (p1, p2) -> (p2, -p1)
    matrix = (f"[[{fy:g}, 0.0, {centre[0]:g}], [0.0, {fx:g}, {centre[1]:g}], "
              "[0.0, 0.0, 1.0]]")
    dist = list(scene.camera.distortion)
    hint = ""
    if any(dist[2:4]):
        if len(dist) > 8:
            hint = "; turn the distortion's tangential, prism and tilt terms with it"
        else:
            dist[2], dist[3] = tangential[0] * dist[3], tangential[1] * dist[2]
            hint = f", distortion = [{', '.join(f'{v:g}' for v in dist)}]"
    raise InputError(
        f"{path}: the video is shown turned by {turn} deg (a phone held upright) and its "
        f"frames come turned ({width}x{height}), but {key} is for the stored {height}x{width} "
        f"frames: give the upright frames' camera, matrix = {matrix}{hint}")


# the predefined families, each probed with its largest dictionary (the smaller ones are its
# first ids); AprilTag 16h5 left out: it finds markers in plain texture
_FAMILIES = ("4X4", "5X5", "6X6", "7X7")
_EXTRA_DICTIONARIES = ("DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h11")


def _markers_in_view(frames, scene: Scene, n_probe: int = 5) -> str:
    """For a cell clip where none of the scene's markers was found: what markers the clip
    shows instead (other ids of the scene's dictionary, or another dictionary's), read from a
    few frames across it, as a clause to add to the error; "" when it shows none."""
    import cv2

    from tracking.aruco import get_dictionary

    named = scene.cell.dictionary
    family = next((f for f in _FAMILIES if f"_{f}_" in named), None)
    probes = [named] + [f"DICT_{f}_1000" for f in _FAMILIES if f != family]
    probes += [d for d in _EXTRA_DICTIONARIES if d != named]
    found: dict[str, set[int]] = {}
    for index in np.unique(np.linspace(0, len(frames) - 1, n_probe).astype(int)):
        try:
            grey = frames.read(int(index)).grey()
        except ValueError:  # a frame that fails to decode: the others still tell
            continue
        for name in probes:
            detector = cv2.aruco.ArucoDetector(get_dictionary(name))
            _, ids, _ = detector.detectMarkers(grey)
            if ids is not None and len(ids):
                found.setdefault(name, set()).update(int(i) for i in ids.ravel())
    if named in found:
        return f"; the clip shows {named} markers {sorted(found[named])}: check cell.pairs"
    others = [f"{_smallest(name, max(ids))} ids {sorted(ids)}" for name, ids in found.items()]
    if others:
        return (f"; the clip shows markers of another dictionary ({', '.join(others)}): check "
                f"cell.dictionary = {named!r}")
    return f"; no ArUco marker of any common dictionary was seen in {n_probe} frames across it"


def _smallest(name: str, top_id: int) -> str:
    """The smallest predefined dictionary of ``name``'s family (DICT_5X5_1000 -> DICT_5X5_50,
    100, 250 or 1000) that holds ``top_id``; other names as they are."""
    if not name.endswith("_1000"):
        return name
    size = next(n for n in (50, 100, 250, 1000) if top_id < n)
    return f"{name[:-len('1000')]}{size}"


def _track_strip(frames, scene: Scene, path: Path) -> pd.DataFrame:
    """``track_strip`` over the clip; when its first frame does not show the strip (a hand
    over it while the rig is set up) and the scene's reference frame is later, over the clip
    from the reference frame on, with a warning naming the frames left out. When the
    reference frame does not show it either, the DotError names the first frame after it
    that does (:func:`_first_clear_frame`)."""
    from tracking.dots import DotError, track_strip

    ref = scene.strip.reference_frame
    if ref >= len(frames):
        raise DotError(f"strip.reference_frame = {ref} in {getattr(scene, 'path', 'the scene')}"
                       f" is past the clip's last frame {len(frames) - 1}")

    def run(source):
        return track_strip(source, n_cells=scene.strip.cells, reference_frame=ref)

    try:
        try:
            return run(frames)
        except DotError as exc:
            if ref == 0:
                raise
            tracks = run(frames.starting_at(ref))  # its own DotError if the reference fails too
            log.warning("%s: frames 0..%d left out (%s); tracked from the reference frame %d",
                        path, ref - 1, exc, ref)
            return tracks
    except DotError as exc:
        clear = _first_clear_frame(frames, ref + 1, 2 * scene.strip.cells)
        if clear is None:
            edge = _edge_hint(frames, ref, 2 * scene.strip.cells)
            if not edge:
                raise
            raise DotError(f"{exc}{edge}") from exc
        raise DotError(f"{exc}; frame {clear} is the first after it to show all "
                       f"{2 * scene.strip.cells} dots (a dark camera start-up or a hand in "
                       f"the opening frames?): set strip.reference_frame = {clear} or later, "
                       f"before anything moves") from exc


def _edge_hint(frames, ref: int, n_dots: int) -> str:
    """``; ... edge ...`` when fewer than ``n_dots`` dots are found in frame ``ref``, whole
    cells of them (an even number: a lone dot missing is a dot the locator did not see), and
    the row of those found ends within a cell's pitch of the image's edge (a strip partly out
    of the frame), else empty."""
    from tracking.dots import locate_dots

    try:
        image = frames.read(ref).image
    except ValueError:
        return ""
    dots = locate_dots(image, n_expected=n_dots)
    if not 4 <= len(dots) < n_dots or len(dots) % 2:
        return ""
    height, width = image.shape[:2]
    xy = dots[["x", "y"]].to_numpy()
    axis = int(np.ptp(xy[:, 1]) > np.ptp(xy[:, 0]))  # along the strip: x, or y if upright
    pitch = np.ptp(xy[:, axis]) / (len(dots) / 2 - 1)
    lo, hi = xy[:, axis].min(), (width, height)[axis] - 1 - xy[:, axis].max()
    if min(lo, hi) > 1.2 * pitch:
        return ""
    side = (("left", "right"), ("top", "bottom"))[axis][int(hi < lo)]
    return (f"; the {len(dots)} dots found reach to within a cell of the image's {side} edge: "
            f"is the strip partly out of the frame (every cell's two dots must be in view), "
            f"or has it fewer cells than strip.cells = {n_dots // 2}?")


_PROBE_FRAMES = 200  # frames after a failed reference searched for one that shows the strip
_PROBE_STEP = 10  # of those, every this many frames are located first (a scene's wrong cell
# count fails on all of them: 20 locator calls and one decode of the frames before the error)
_BRIGHT = 0.8  # a frame this bright against the brightest of those is past a camera's start-up


def _first_clear_frame(frames, start: int, n_dots: int) -> int | None:
    """The first frame from ``start`` (within _PROBE_FRAMES) that is lit (its mean grey at
    least _BRIGHT of the brightest's: a frame of a camera's start-up can show the dots at a
    grey level or two, and a strain measured from it is noise) and whose dots the locator
    finds, exactly ``n_dots`` of them; None when there is none. Every _PROBE_STEP-th frame
    is located, then the step before the first that shows the dots frame by frame."""
    from tracking.dots import locate_dots

    def clear(frame) -> bool:
        return len(locate_dots(frame.image, n_expected=n_dots)) == n_dots

    means, coarse, frame = [], [], None
    for frame in frames.iter_range(start, start + _PROBE_FRAMES, grey=True):
        means.append(frame.image.mean())
        if (frame.index - start) % _PROBE_STEP == 0:
            coarse.append((frame, means[-1]))
    if frame is None:
        return None
    if not coarse or coarse[-1][0] is not frame:  # the frames after the last step's
        coarse.append((frame, means[-1]))
    lit = _BRIGHT * max(means)
    previous = start - 1  # the last located frame that did not show the dots
    for frame, mean in coarse:
        if mean >= lit and clear(frame):
            for earlier in frames.iter_range(previous + 1, frame.index, grey=True):
                if earlier.image.mean() >= lit and clear(earlier):
                    return earlier.index
            return frame.index
        previous = frame.index
    return None


def _psi_per_frame(series: Series) -> tuple[np.ndarray, np.ndarray | None]:
    """A cell's psi and stderr per frame, as the events and the truss fit take them: the
    tracker's per-frame values when tracks.csv has them (errors not spread by the smoothing),
    else psi_deg."""
    if series.frame_values is not None and series.frame_stderr is not None:
        return series.frame_values, series.frame_stderr
    return series.values, series.stderr


def _undo_codec_lag(tracks: pd.DataFrame, keyframes: np.ndarray, kind: str) -> pd.DataFrame:
    """``tracks`` with the ``keyframe`` column (the frame was coded on its own) and, for lossy
    inter-coded video, the codec's lag (fitting.compression, measured at the keyframes) taken
    out of the values: ``lag_correction`` is what was added, ``lag_stderr`` its uncertainty,
    folded into the stderr column. The image measurements (d_px, the dot positions) stay as
    they were."""
    from fitting.compression import lag_correction, measure_lag

    label, value, err = _SERIES[kind]
    tracks = tracks.copy()
    tracks[KEYFRAME] = keyframes[tracks["frame"].to_numpy(int)]
    # strip only: a cell's psi is smoothed along the clip by the tracker (which blurs the
    # keyframe jumps), and the codec's error on psi is not a delay (shifting the truth by 0.5 to
    # 4 frames never lowered psi's RMS error on long-lens H.264 clips). Nor can a tilt bias be
    # measured at the keyframes and taken out: on rendered long-lens face-on cells (crf 23,
    # seeds 1 to 3, keyframes every 250 or 50 frames) the inter frames' psi_frame_deg is
    # (1 - eps) x the truth with eps -0.003 to -0.001 (0.02 to 0.07 deg at 20 deg), while the
    # keyframe jumps give eps 0.000 to +0.003 (+- 0.0015 to 0.004): scaling the inter frames by
    # it raised psi_frame_deg's RMS error in all six clips. On benchmarks/tracking_cell's clips
    # (cell_clip: noise 3, psi 24 cos over 300 frames; bias -0.2 deg) the jumps had the wrong
    # sign in 4 of 6 clips.
    if kind != "strip" or keyframes.all() or err not in tracks.columns or tracks.empty:
        return tracks
    wide = tracks.pivot(index="frame", columns=label, values=value)
    t_s = tracks.groupby("frame")["t_s"].first().reindex(wide.index).to_numpy(float)
    if not np.all(np.isfinite(t_s)):
        return tracks
    key = keyframes[wide.index.to_numpy(int)]
    ref = (tracks.pivot(index="frame", columns=label, values=REF_STDERR).to_numpy(float)
           if REF_STDERR in tracks.columns else None)
    sigma = _frame_noise(tracks.pivot(index="frame", columns=label, values=err).to_numpy(float),
                         (ref,))
    lag = measure_lag(t_s, wide.to_numpy(float), key, sigma=sigma)
    log.info("%s", lag.message)
    parts = lag_correction(t_s, wide.to_numpy(float), key, lag, sigma=sigma)
    for name, part in zip((LAG_CORRECTION, LAG_STDERR), parts, strict=True):
        long = pd.DataFrame(part, index=wide.index, columns=wide.columns).stack()
        tracks = tracks.join(long.rename(name), on=["frame", label])
        tracks[name] = tracks[name].fillna(0.0)
    tracks[value] = tracks[value] + tracks[LAG_CORRECTION]
    tracks[err] = np.hypot(tracks[err], tracks[LAG_STDERR])
    return tracks


# --- stage 2: events --------------------------------------------------------------------------


def events(out: str | Path, scene: Scene) -> Path:
    """Snap time of every cell or pair in ``out/tracks.csv`` into ``out/events.csv``."""
    from fitting.compression import compensated_snaps

    out = Path(out)
    series = read_tracks(out, scene)
    sigma = _noise_level(series)
    if scene.kind == "strip":
        ref = np.flatnonzero(series.frames >= scene.strip.reference_frame)
        if ref.size == 0:
            raise InputError(
                f"{scene.path}: strip.reference_frame = {scene.strip.reference_frame} is past "
                f"the last frame {series.frames[-1]} of {out / TRACKS}"
            )
        # the strain as tracked: the events measure the whole lag again and widen each
        # snap's stderr by its stderr and its scatter from snap to snap (on the corrected
        # strain they would see only a residual near 0, and no uncertainty of the lag)
        found, lag = compensated_snaps(
            series.t_s, _as_tracked(series), series.keyframe,
            threshold=scene.strip.snap_threshold,
            reference_index=int(ref[0]), sigma=sigma, offset_sigma=_per_series(series.ref_stderr),
            gain_sigma=_per_series(series.gain_stderr),
        )
    else:
        # psi per frame with each frame's own error: the smoothed psi's errors are correlated
        # over tens of frames and grow near a face-on crossing, which one noise level per
        # series cannot say (long lens, H.264: the crossing's stderr came out 6 to 74 times
        # too small); no codec lag for psi (see _undo_codec_lag)
        values, noise = _psi_per_frame(series)
        found, lag = compensated_snaps(series.t_s, values, None, level=0.0,
                                       sigma=noise if noise is not None else sigma)
    if lag is not None and lag.gop_frames > 1:
        log.info("%s: %s", out / TRACKS, lag.message)
    label = _SERIES[scene.kind][0]
    table = pd.DataFrame({label: series.labels})
    if scene.kind == "strip":
        table["x_mm"] = (series.labels - 1) * scene.strip.pitch_mm
    table["t_snap_s"] = [e.t_snap if e.snapped else np.nan for e in found]
    table["t_snap_stderr_s"] = [e.stderr if e.snapped else np.nan for e in found]
    table[SHARED_STDERR] = [e.shared_stderr if e.snapped else np.nan for e in found]
    table["message"] = [e.message for e in found]
    target = out / EVENTS
    _write_csv(target, table)
    _remove_derived(out, "events")
    log.info("wrote %s", target)
    return target


def read_events(out: Path, scene: Scene) -> pd.DataFrame:
    """``out/events.csv``, one row per cell or pair of the scene in order."""
    path = out / EVENTS
    table = _read_csv(path, EVENT_COLUMNS[scene.kind], "events")
    label = _SERIES[scene.kind][0]
    n = scene.strip.cells if scene.kind == "strip" else len(scene.cell.pairs)
    if sorted(table[label].tolist()) != list(range(1, n + 1)):
        raise InputError(f"{path}: {label}s do not match the scene {scene.path} (1..{n})")
    return table.sort_values(label).reset_index(drop=True)


# --- stage 3: fit -----------------------------------------------------------------------------


def _checked(part: dict, prefix: str, warnings: list[str]) -> dict:
    """A fit.json part whose quantities are ``{"value", "stderr"}``: each stderr that could not
    be estimated (None) is explained in ``warnings`` (DESIGN section 5)."""
    for name, q in part.items():
        if isinstance(q, dict) and q.get("stderr", 0.0) is None:
            warnings.append(f"{prefix}.{name}: stderr could not be estimated")
    return part


def _fitted(values: dict, names: Sequence[str]) -> bool:
    return all(values.get(n, {}).get("value") is not None for n in names)


@dataclass
class _Models:
    """What the plots draw besides the data."""

    kink: KinkLine | None = None
    curves: np.ndarray | None = None  # (n_t, n) model of the series


# A reference frame that measures the dots this many times less precisely than a typical frame
# of the clip (median over cells) is worth a warning: its error is in every strain of the cell.
# Clean clips give 0.8 to 1.1; the lab-look clip whose first frame has 3 % of the light 3.8.
REF_PRECISION_RATIO = 2.0
# A snapped cell whose jump from the reference falls short of the snapped cells' median by more
# than this fraction of the snap threshold was already moving at the reference frame: its snap
# is timed at a level that much further from its rest. Ten lab-look encodes (60 fps, 4K, HEVC
# among them) and the shipped sample fall short by 0.0024 at most (2 % of the jump) for every
# cell whose plateau is in the clip; the lab clip cut 3.3 s in (cell 1 a quarter of the way
# down) by 0.020, its snap 21 frames late; started while cell 1 snaps by 0.035, 41 frames late.
JUMP_DEFICIT = 0.25


def _reference_warnings(series: Series, table: pd.DataFrame, scene: Scene) -> list[str]:
    """What makes a strip's reference frame a poor zero for its strains (DESIGN section 4:
    strain is measured from that frame, which should be a clear view before anything moves):
    a cell that reached the snap threshold before it (then measured from its snapped state),
    a snapped cell whose jump from it falls short of the others' by over a quarter of the
    threshold (the reference caught it moving: its snap comes out late), a reference
    measured much less precisely than the clip's other frames (dark, blurred, low contrast).
    Each names the cell or frame."""
    strip = scene.strip
    ref = strip.reference_frame
    where = f"strip.reference_frame = {ref} in {scene.path}"
    advice = "set strip.reference_frame to a clear frame before anything moves"
    warnings = []
    before = series.frames < ref
    for j, cell in enumerate(series.labels):
        hits = np.flatnonzero(before & (np.abs(series.values[:, j]) >= strip.snap_threshold))
        if hits.size:
            peak = np.nanmax(np.abs(series.values[before, j]))
            warnings.append(
                f"reference: cell {cell} reached |strain| {peak:.3g} before the reference frame "
                f"(first at frame {series.frames[hits[0]]}; {where}): it had snapped, and is "
                f"measured from its snapped state; {advice}")
    t_snap = table["t_snap_s"].to_numpy(float)
    snapped = np.flatnonzero(np.isfinite(t_snap))
    if snapped.size >= 3:
        after = series.t_s[:, None] >= t_snap[None, snapped]
        with catch_warnings():
            simplefilter("ignore", RuntimeWarning)
            jumps = np.nanpercentile(np.where(after, np.abs(series.values[:, snapped]), np.nan),
                                     95, axis=0)
        median = float(np.nanmedian(jumps))
        for k, j in enumerate(snapped):
            # a cell's plateau is in the clip once the kink has passed two more cells
            settled = np.sum(t_snap[snapped] > t_snap[j]) >= 2
            if settled and median - jumps[k] > JUMP_DEFICIT * strip.snap_threshold:
                warnings.append(
                    f"reference: cell {series.labels[j]}'s jump from the reference frame "
                    f"({jumps[k]:.3g}) falls short of the snapped cells' median "
                    f"({median:.3g}) by {median - jumps[k]:.2g}: it was already moving at frame "
                    f"{ref} ({where}), so its snap time and the kink's onset come out late; "
                    f"{advice}")
    if series.ref_stderr is not None and series.stderr is not None:
        with np.errstate(all="ignore"), catch_warnings():
            simplefilter("ignore", RuntimeWarning)
            ratio = float(np.nanmedian(_per_series(series.ref_stderr) / _noise_level(series)))
        if np.isfinite(ratio) and ratio > REF_PRECISION_RATIO:
            warnings.append(
                f"reference: frame {ref} measures the dots {ratio:.1f} times less precisely "
                f"than the clip's typical frame (dark, blurred or low contrast?), and its "
                f"error is in every strain ({where}); {advice}")
    return warnings


def _unseen_neighbours(series: Series, table: pd.DataFrame, origin: int | None,
                       onset_s: float | None) -> list[str]:
    """Warnings for cells beside the kink's origin that never snapped and have no strain from
    the onset on: such a cell may be the one touched (a finger or probe over its dots for the
    rest of the clip, which the tracker blanks), and the chain is then fitted as touched one
    cell off."""
    if origin is None or onset_s is None or not math.isfinite(onset_s):
        return []
    out = []
    after = series.t_s >= onset_s
    for nb in (origin - 1, origin + 1):
        row = table.loc[table["cell"] == nb]
        col = np.flatnonzero(series.labels == nb)
        if row.empty or col.size == 0 or np.isfinite(row["t_snap_s"].to_numpy(float)).any():
            continue
        if not np.isfinite(series.values[after, col[0]]).any():
            out.append(f"kink: cell {nb} beside the origin has no strain from the onset on: it "
                       f"may be the touched cell (a finger or probe over its dots); the chain "
                       f"is fitted as touched at cell {origin}")
    return out


def _fit_strip(series: Series, table: pd.DataFrame, scene: Scene, report: dict,
               progress: bool) -> _Models:
    from fitting.chain_fit import fit_chain
    from fitting.kink import fit_kink
    from slowkinks.plots import KinkLine

    warnings = report["warnings"]
    warnings.extend(_reference_warnings(series, table, scene))
    models = _Models()
    x_mm = table["x_mm"].to_numpy(float)
    t_snap = table["t_snap_s"].to_numpy(float)
    cells = table["cell"].to_numpy(int)
    # the part of the snaps' stderr shared by all (an unmeasured codec lag's prior,
    # fitting.compression.compensated_snaps) is one shift of every snap: it moves the onset,
    # not the speed (counted per snap, it raised the speed's stderr from 0.081 to 0.61 mm/s on
    # a 20 fps 6-cell strip through libx264 crf 20)
    prior = (np.nan_to_num(table[SHARED_STDERR].to_numpy(float)) if SHARED_STDERR in table
             else np.zeros(len(table)))
    stderr = table["t_snap_stderr_s"].to_numpy(float)
    kink = fit_kink(x_mm, t_snap, np.sqrt(np.maximum(stderr**2 - prior**2, 0.0)), cells=cells,
                    n_cells=scene.strip.cells)
    warnings.extend(f"kink: {w}" for w in kink.warnings)
    warnings.extend(_unseen_neighbours(series, table, kink.origin_cell, kink.onset_s))
    if kink.speed_mm_s is None:
        warnings.append("kink: not fitted (no steady speed)")
    else:
        values = kink.values()
        onset = values["onset_s"]
        if np.any(prior > 0) and onset.get("stderr") is not None:
            values["onset_s"] = {**onset, "stderr": math.hypot(onset["stderr"], np.max(prior))}
        part = _checked(values, "kink", warnings)
        used = np.asarray(kink.used, bool)
        part["cells_used"] = cells[used].tolist()
        if kink.ci95 is not None:
            part["speed_ci95_mm_s"] = list(kink.ci95)
        report["kink"] = part
        x0 = float(x_mm[cells == kink.origin_cell][0])
        # the plotted line: the fitted slope through the used cells' mean
        t0 = float(np.mean(t_snap[used] - np.abs(x_mm[used] - x0) / kink.speed_mm_s))
        models.kink = KinkLine(kink.speed_mm_s, t0, x0, kink.direction, kink.ci95, x_mm[used])

    sigma = _noise_level(series)
    chain = fit_chain(
        series.t_s - series.t_s[0],
        series.values,
        sigma=None if sigma is None or not np.isfinite(sigma).any() else float(np.nanmedian(sigma)),
        touched_cell=kink.origin_cell,
        pitch_mm=scene.strip.pitch_mm,
        progress=progress,
    )
    warnings.extend(f"chain: {w}" for w in chain.warnings)
    values = chain.values()
    if not _fitted(values, ("beta", "L", "tau_s", "h")):
        warnings.append("chain: not fitted")
        return models
    part = {name: values[name] for name in ("beta", "L", "tau_s", "h")}
    part["touched_cell"] = int(chain.touched_cell)
    part["g"] = values["g"]
    # the touch, on the clip's clock like the kink's onset
    touch = values["t_touch_s"]
    part["t_touch_s"] = {"value": touch["value"] + float(series.t_s[0]),
                         "stderr": touch["stderr"]}
    if chain.kink_speed_mm_s is not None:
        part["model_kink_speed_mm_s"] = chain.kink_speed_mm_s
    report["chain"] = _checked(part, "chain", warnings)
    models.curves = chain.model_strain
    return models


def _fit_cell(series: Series, table: pd.DataFrame, scene: Scene, report: dict) -> _Models:
    from fitting.truss_fit import fit_truss

    warnings = report["warnings"]
    models = _Models(curves=np.full_like(series.values, np.nan))
    snapped = table.loc[np.isfinite(table["t_snap_s"]), "pair"].to_numpy(int)
    if snapped.size == 0:
        warnings.append("truss: not fitted (no pair snapped)")
        return models
    # pair 1 is the snappy half (DESIGN section 3); the first snapped pair otherwise
    pair = 1 if 1 in snapped else int(snapped[0])
    j = pair - 1
    values, noise = _psi_per_frame(series)
    good = np.isfinite(values[:, j])
    t_fit = series.t_s[good] - series.t_s[0]
    sigma = None
    if noise is not None and np.isfinite(noise[good, j]).any():
        # each frame's own error: psi's grows near the face-on crossing, where the snap is
        # (long lens, H.264: beta's truth at 3.9, 3.5, 11.6 stderr with one noise level on
        # the smoothed psi; 1.3, 1.7, 0.1 this way)
        sigma = noise[good, j]
        sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, np.nanmedian(sigma))
    fit = fit_truss(t_fit, values[good, j], sigma=sigma)
    warnings.extend(f"truss: {w}" for w in fit.warnings)
    values = fit.values()
    if not _fitted(values, ("beta", "tau_s", "delta")):
        warnings.append(f"truss: not fitted (pair {pair}): {fit.verdict}")
        return models
    part = {"pair": pair, **{name: values[name] for name in ("beta", "tau_s", "delta")}}
    report["truss"] = _checked(part, "truss", warnings)
    models.curves[good, j] = fit.model(t_fit)
    return models


def fit(out: str | Path, scene: Scene, *, progress: bool = False) -> dict:
    """Fit the kink and chain (strip) or the truss (cell) from ``out``'s tracks and events;
    write ``out/fit.json`` and the plots; return the report (the content of fit.json)."""
    out = Path(out)
    series = read_tracks(out, scene)
    table = read_events(out, scene)
    log.info("fitting %s", out)
    report: dict = {"kind": scene.kind, "warnings": []}
    _codec_report(series, report, scene.kind)
    if scene.kind == "cell":
        report["warnings"].extend(_sign_warnings(series))
        report["warnings"].extend(_camera_warnings(out, scene))
    if scene.kind == "strip":
        models = _fit_strip(series, table, scene, report, progress)
    else:
        models = _fit_cell(series, table, scene, report)
    _remove_derived(out, "fit")
    _plot(out, scene, series, table, models)
    with atomic_write(out / FIT) as fh:
        json.dump(_json_ready(report), fh, indent=2, allow_nan=False)
        fh.write("\n")
    log.info("wrote %s", out / FIT)
    return report


def _as_tracked(series: Series) -> np.ndarray:
    """The series' values (n_t, n) with the track stage's codec-lag correction taken back
    out: what the tracker measured."""
    if series.lag_correction is None:
        return series.values
    return series.values - np.nan_to_num(series.lag_correction)


def _sign_warnings(series: Series) -> list[str]:
    """psi's sign per pair where the video does not decide it (fitting.sign); none for a
    tracks.csv written before ``mirror_nats``."""
    from fitting.sign import sign_verdict, sign_warning

    if series.mirror_nats is None or series.stderr is None:
        return []
    texts = [sign_warning(sign_verdict(series.frames, series.values[:, j], series.stderr[:, j],
                                       series.mirror_nats[:, j]), int(pair))
             for j, pair in enumerate(series.labels)]
    return [t for t in texts if t]


def _camera_warnings(out: Path, scene: Scene) -> list[str]:
    """fit.json's ``camera: ...``: the principal point far from the frames' centre (of the
    frame size the track stage recorded, see :func:`_principal_point`), and the markers'
    straight edges bowed as by a lens the scene's distortion leaves uncorrected
    (tracking.aruco.lens_bow); none of either for a tracks.csv written before its columns."""
    from tracking.aruco import lens_warning

    cols = ("lens_k1", "lens_k1_stderr", FRAME_WIDTH, FRAME_HEIGHT)
    tracks = pd.read_csv(out / TRACKS, usecols=lambda c: c in cols, nrows=1)
    texts = []
    if {FRAME_WIDTH, FRAME_HEIGHT} <= set(tracks.columns) and not tracks.empty and (
            scene.camera.roi_offset is None):
        size = int(tracks[FRAME_WIDTH].iloc[0]), int(tracks[FRAME_HEIGHT].iloc[0])
        verdict = _principal_point(scene.camera.matrix_array, size)
        if verdict is not None and not verdict[1]:
            texts.append(verdict[0])
    if {"lens_k1", "lens_k1_stderr"} <= set(tracks.columns) and not tracks.empty:
        texts.append(lens_warning(float(tracks["lens_k1"].iloc[0]),
                                  float(tracks["lens_k1_stderr"].iloc[0])))
    return [f"camera: {t}" for t in texts if t]


def _codec_report(series: Series, report: dict, kind: str) -> None:
    """For inter-coded video, the codec's lag as the track stage found it (``report["codec"]``:
    ``lag_s`` value and stderr, ``keyframes_every`` in frames, ``removed`` whether it was taken
    out of the values), or a warning when it could not be measured (too few keyframes), since
    the snap times are then as late as the codec left them."""
    from fitting.compression import measure_lag

    if kind != "strip" or series.keyframe is None or series.keyframe.all():
        return  # (a cell's psi has no codec delay to speak of: see _undo_codec_lag)
    lag = measure_lag(series.t_s, _as_tracked(series), series.keyframe,
                      sigma=_noise_level(series))
    if not lag.measured:
        report["warnings"].append(f"codec: {lag.message}")
        return
    removed = bool(series.lag_correction is not None and np.any(series.lag_correction))
    report["codec"] = {"lag_s": {"value": lag.lag_s, "stderr": lag.stderr_s},
                       "keyframes_every": lag.gop_frames, "removed": removed}
    if lag.drift is not None and np.any(lag.drift.measured):
        # the level (strain) every cell's inter-coded frames share above the keyframes (taken
        # out of the strain with the lag): the mean over the keyframe intervals that measured it
        measured = lag.drift.measured
        report["codec"]["drift"] = {
            "value": float(np.mean(lag.drift.offset[measured])),
            "stderr": float(np.sqrt(np.sum(lag.drift.stderr[measured] ** 2))
                            / np.count_nonzero(measured))}


def _json_ready(obj):
    """Plain Python types for json (numpy scalars become int/float, NaN None)."""
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def _plot(out: Path, scene: Scene, series: Series, table: pd.DataFrame, models: _Models) -> None:
    from slowkinks import plots

    t_snap = table["t_snap_s"].to_numpy(float)
    t_err = table["t_snap_stderr_s"].to_numpy(float)
    name = scene.path.name
    if scene.kind == "strip":
        kymo, strain, snaps = PLOTS["strip"]
        plots.kymograph(
            out / kymo, series.t_s, series.labels, series.values, t_snap_s=t_snap,
            t_snap_stderr_s=t_err, kink=models.kink, pitch_mm=scene.strip.pitch_mm,
            title=f"{name}: lateral strain per cell",
        )
        plots.series_with_fit(
            out / strain, series.t_s, series.labels, series.values, models.curves,
            t_snap_s=t_snap, model_name="chain fit", title=f"{name}: strain and chain fit",
        )
        plots.snap_times(
            out / snaps, table["x_mm"].to_numpy(float), t_snap, t_err, models.kink,
            labels=series.labels, title=f"{name}: snap time against position",
        )
    else:
        (psi,) = PLOTS["cell"]
        plots.series_with_fit(
            out / psi, series.t_s, series.labels, series.values, models.curves,
            t_snap_s=t_snap, quantity="psi (deg)", label_name="pair", model_name="truss fit",
            title=f"{name}: psi per pair and truss fit",
        )


# --- all stages, the summary, the demo ---------------------------------------------------------


def analyze(
    video: str | Path | None, scene: Scene, out: str | Path, *, progress: bool = False
) -> dict:
    """track, events and fit in turn; returns the report (fit.json's content)."""
    out = Path(out)
    track(video, scene, out, progress=progress)
    events(out, scene)
    return fit(out, scene, progress=progress)


def _pm(q: dict, fmt: str = ".4g", unit: str = "") -> str:
    """``value +- stderr`` with the stderr to two significant digits and the value to match."""
    value, err = q["value"], q["stderr"]
    if err is None or not math.isfinite(err) or err <= 0:
        return f"{value:{fmt}}{unit}"
    decimals = max(0, 1 - math.floor(math.log10(err)))
    return f"{value:.{decimals}f} +- {err:.{decimals}f}{unit}"


def summary(report: dict, out: Path) -> str:
    """A few lines for the terminal: kink speed, beta, L, tau, warnings, where the files are."""
    lines = []
    if "kink" in report:
        k = report["kink"]
        towards = {1: "towards higher cells", -1: "towards lower cells", 0: "both ways"}
        lines.append(
            f"kink speed {_pm(k['speed_mm_s'], unit=' mm/s')} {towards[k['direction']]}, "
            f"from cell {k['origin_cell']} at {_pm(k['onset_s'], unit=' s')}"
        )
    if "chain" in report:
        c = report["chain"]
        lines.append(
            f"chain: beta {_pm(c['beta'])}, L {_pm(c['L'])}, tau {_pm(c['tau_s'], unit=' s')}, "
            f"h {_pm(c['h'])}, touched cell {c['touched_cell']}"
            + (f" at {_pm(c['t_touch_s'], unit=' s')}" if "t_touch_s" in c else "")
        )
    if "truss" in report:
        c = report["truss"]
        lines.append(
            f"truss (pair {c['pair']}): beta {_pm(c['beta'])}, tau {_pm(c['tau_s'], unit=' s')}, "
            f"delta {_pm(c['delta'], '.3g')}"
        )
    if "codec" in report:
        c = report["codec"]
        lines.append(
            f"codec lag {_pm(c['lag_s'], unit=' s')} (keyframes every "
            f"{c['keyframes_every']:.0f} frames), measured at the keyframes and "
            + ("taken out" if c["removed"] else "in the stderr; snaps timed from keyframes")
        )
    lines += [f"warning: {w}" for w in report["warnings"]] or ["no warnings"]
    lines.append(f"report: {out}/ ({', '.join((FIT, TRACKS, EVENTS, *PLOTS[report['kind']]))})")
    return "\n".join(lines)


def demo_truth_path() -> Path | None:
    """The shipped sample's truth.json beside its scene (None when it is not there)."""
    path = demo_scene_path().with_name(f"{Path(DEMO_SCENE).stem}_truth.json")
    return path if path.is_file() else None


def demo_scene_path() -> Path:
    """The shipped sample strip scene: in the installed package (``slowkinks/samples``, also
    what a checkout uses), else ``data_samples/`` beside the package in a checkout."""
    candidates = [
        Path(str(resources.files("slowkinks") / "samples" / DEMO_SCENE)),
        Path(__file__).resolve().parent.parent / "data_samples" / DEMO_SCENE,
    ]
    for path in candidates:
        if path.is_file():
            return path
    raise InputError(f"the demo sample {DEMO_SCENE} is missing (looked in "
                     f"{', '.join(str(p.parent) for p in candidates)})")
