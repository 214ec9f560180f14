"""A report against the ground truth of a rendered clip: what accuracy a planned experiment gives.

``slowkinks render`` writes ``truth.json`` and ``truth_tracks.csv`` beside the clip; after
``slowkinks analyze ... --truth truth.json`` (or ``fit``) the report's folder also holds
``accuracy.csv``, one row per quantity: the truth, the measured value and its stderr, the error
and z = error / stderr; the per-frame series (strain or psi) and the snap times as summary rows
(RMS error, RMS z, the share of samples inside their 95 % interval, psi's sign errors).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from slowkinks.errors import InputError
from slowkinks.io import atomic_write
from slowkinks.pipeline import _SERIES, ACCURACY, EVENTS, FIT, TRACKS

COLUMNS = ("quantity", "unit", "truth", "value", "stderr", "error", "z", "rms_z", "cover95",
           "sign_errors", "n")
# the fitted parameters that truth.json holds, per fit.json part
_PARAMETERS = {"chain": (("beta", ""), ("L", ""), ("tau_s", "s"), ("h", ""), ("t_touch_s", "s")),
               "truss": (("beta", ""), ("tau_s", "s"), ("delta", ""))}
_UNITS = {"strip": "", "cell": "deg"}  # of each kind's series (pipeline._SERIES)
# psi's sign is judged only where the truth is this far from zero (the contract's bar)
_SIGN_DEG = 2.0


def truth_tracks_path(truth_json: Path) -> Path:
    """``truth_tracks.csv`` beside ``truth.json`` (``X_truth.json`` -> ``X_truth_tracks.csv``)."""
    return truth_json.with_name(f"{truth_json.stem}_tracks.csv")


def read_truth(path: str | Path, kind: str | None = None) -> dict:
    """truth.json's content; InputError naming the file when it is not one (or, given
    ``kind``, not the truth of a clip of that kind)."""
    path = Path(path)
    try:
        truth = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"{path}: cannot read the truth file ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not a truth file ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(truth, dict) or truth.get("kind") not in _SERIES:
        raise InputError(f"{path}: not a truth file of `slowkinks render` (no kind strip/cell)")
    if kind is not None and truth["kind"] != kind:
        raise InputError(f"{path}: the truth of a {truth['kind']} clip, but the scene is a "
                         f"{kind} scene")
    return truth


def _row(quantity: str, unit: str, truth: float, measured: dict | None) -> dict:
    value = stderr = math.nan
    if isinstance(measured, dict):
        value = _number(measured.get("value"))
        stderr = _number(measured.get("stderr"))
    error = value - truth
    return {"quantity": quantity, "unit": unit, "truth": truth, "value": value,
            "stderr": stderr, "error": error, "z": error / stderr if stderr > 0 else math.nan}


def _number(x) -> float:
    return float(x) if isinstance(x, (int, float)) else math.nan


def _summary_row(quantity: str, unit: str, error: np.ndarray, stderr: np.ndarray,
                 sign_errors: float = math.nan) -> dict:
    ok = np.isfinite(error)
    e, s = error[ok], stderr[ok]
    z = e / s
    return {"quantity": quantity, "unit": unit, "error": float(np.sqrt(np.mean(e**2))) if
            e.size else math.nan, "stderr": float(np.sqrt(np.mean(s**2))) if s.size else math.nan,
            "rms_z": float(np.sqrt(np.mean(z**2))) if z.size else math.nan,
            "cover95": float(np.mean(np.abs(z) < 1.96)) if z.size else math.nan,
            "sign_errors": sign_errors, "n": int(e.size)}


def compare(out: str | Path, truth_json: str | Path) -> pd.DataFrame:
    """The report in ``out`` (fit.json, events.csv, tracks.csv) against ``truth_json`` (and
    ``truth_tracks.csv`` beside it, when there); returns the table (COLUMNS; errors in the
    quantity's unit, snap times in s)."""
    out, truth_json = Path(out), Path(truth_json)
    truth = read_truth(truth_json)
    kind = truth["kind"]
    fit = json.loads((out / FIT).read_text())
    if fit.get("kind", kind) != kind:
        raise InputError(f"{truth_json}: the truth of a {kind} clip, but {out / FIT} is "
                         f"a {fit.get('kind')} report")
    rows = []
    if kind == "strip" and truth.get("kink", {}).get("speed_mm_s") is not None:
        rows.append(_row("kink speed_mm_s", "mm/s", float(truth["kink"]["speed_mm_s"]),
                         fit.get("kink", {}).get("speed_mm_s")))
    part = "chain" if kind == "strip" else "truss"
    for name, unit in _PARAMETERS[part]:
        if truth.get(part, {}).get(name) is not None:
            rows.append(_row(f"{part} {name}", unit, float(truth[part][name]),
                             fit.get(part, {}).get(name)))
    label = _SERIES[kind][0]
    events = pd.read_csv(out / EVENTS)
    true_t = {int(e[label]): _number(e.get("t_snap_s")) for e in truth.get("events", [])}
    t_err, t_sd = [], []
    for ev in events.itertuples(index=False):
        t0 = true_t.get(int(getattr(ev, label)), math.nan)
        if math.isfinite(t0):
            row = _row(f"t_snap_s {label} {int(getattr(ev, label))}", "s", t0,
                       {"value": ev.t_snap_s, "stderr": ev.t_snap_stderr_s})
            rows.append(row)
            t_err.append(row["error"])
            t_sd.append(row["stderr"])
    if t_err:
        fps = _number(truth.get("fps"))
        summary = _summary_row("snap times (all)", "s", np.array(t_err), np.array(t_sd))
        if summary["n"]:
            summary["value"] = float(np.nanmean(t_err)) * fps if math.isfinite(fps) else math.nan
            summary["quantity"] = "snap times (all; value = mean lateness in frames)"
        else:  # (a clip whose snap the events missed)
            summary["quantity"] = f"snap times (all): {len(t_err)} true snap(s), none found"
        rows.append(summary)
    tracks_truth = truth_tracks_path(truth_json)
    if tracks_truth.is_file():
        rows.append(_series_row(out, tracks_truth, kind))
    table = pd.DataFrame(rows).reindex(columns=list(COLUMNS))
    with atomic_write(out / ACCURACY, newline="") as fh:
        table.to_csv(fh, index=False, float_format="%.10g")
    return table


def _series_row(out: Path, truth_tracks: Path, kind: str) -> dict:
    label, value, err = _SERIES[kind]
    unit = _UNITS[kind]
    measured = pd.read_csv(out / TRACKS)
    truth = pd.read_csv(truth_tracks)
    measured["frame_truth"] = _truth_frames(measured, truth)
    both = measured.merge(truth[["frame", label, value]].rename(columns={"frame": "frame_truth"}),
                          on=["frame_truth", label], suffixes=("", "_truth"))
    if kind == "strip":  # the reference frame's own strain is 0 by definition on both sides
        both = both[both[value + "_truth"].ne(0.0) | both[value].ne(0.0)]
    error = (both[value] - both[value + "_truth"]).to_numpy(float)
    stderr = (both[err] if err in both else pd.Series(np.nan, index=both.index)).to_numpy(float)
    signs = math.nan
    if kind == "cell":
        far = np.abs(both[value + "_truth"].to_numpy(float)) > _SIGN_DEG
        signs = float(np.sum(far & (np.sign(both[value].to_numpy(float))
                                    != np.sign(both[value + "_truth"].to_numpy(float)))
                             & np.isfinite(both[value].to_numpy(float))))
    return _summary_row(f"{value} (every frame)", unit, error, stderr, signs)


def _truth_frames(measured: pd.DataFrame, truth: pd.DataFrame) -> np.ndarray:
    """The truth's frame of the moment of each row of ``measured`` (tracks.csv): the truth
    frame within a quarter interval of its ``t_s`` when most rows have one (a rendered clip
    re-encoded at another frame rate, or interlaced and thinned to every other frame: the
    frame numbers then name other moments, as the snap times' comparison does not); else its
    own frame number (a clip whose clock is not the truth's, such as slow motion without the
    scene's fps, still compares frame by frame)."""
    frames = measured["frame"].to_numpy(int)
    if "t_s" not in truth or not np.isfinite(measured["t_s"].to_numpy(float)).all():
        return frames
    clock = truth.drop_duplicates("frame").sort_values("frame")
    t_true, f_true = clock["t_s"].to_numpy(float), clock["frame"].to_numpy(int)
    if t_true.size < 2 or not np.all(np.diff(t_true) > 0):
        return frames
    t = measured["t_s"].to_numpy(float)
    j = np.clip(np.searchsorted(t_true, t), 1, t_true.size - 1)
    j = np.where(np.abs(t - t_true[j - 1]) <= np.abs(t - t_true[j]), j - 1, j)
    near = np.abs(t - t_true[j]) <= np.median(np.diff(t_true)) / 4
    if near.mean() < 0.5:
        return frames
    return np.where(near, f_true[j], -1)


def summary(table: pd.DataFrame, truth_json: Path) -> str:
    """A few lines for the terminal: each quantity's error and z, the series' RMS error."""
    lines = [f"against the truth ({truth_json}):"]
    for r in table.itertuples(index=False):
        if r.quantity.startswith("t_snap_s"):
            continue
        unit = f" {r.unit}" if r.unit else ""
        if math.isfinite(r.truth) and not math.isfinite(r.value):
            lines.append(f"  {r.quantity}: not measured (truth {r.truth:.5g}; see fit.json's "
                         "warnings)")
        elif math.isfinite(r.truth):
            # a truth of zero (the touch at the first frame) has no relative error
            off = (f"{100 * r.error / r.truth:+.2f} %" if r.truth
                   else f"{r.error:+.3g}{unit}")
            lines.append(f"  {r.quantity}: {r.value:.5g} vs {r.truth:.5g} ({off}, z {r.z:+.1f})")
        elif r.n == 0:
            lines.append(f"  {r.quantity}")
        else:
            extra = f", {r.sign_errors:.0f} sign errors" if math.isfinite(r.sign_errors) else ""
            lines.append(f"  {r.quantity}: RMS error {r.error:.3g}{unit}, RMS z {r.rms_z:.2f}, "
                         f"{100 * r.cover95:.0f} % inside the 95 % interval{extra}"
                         + (f"; mean lateness {r.value:+.2f} frames"
                            if math.isfinite(r.value) else ""))
    return "\n".join(lines)
