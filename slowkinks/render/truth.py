"""Ground truth beside each rendered clip: ``truth.json`` and ``truth_tracks.csv``."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pandas as pd

from models.fronts import kink_speed_from_crossings
from slowkinks.io import atomic_write


def interior_cells(n_cells: int, touched: tuple[int, ...] | list[int]) -> np.ndarray:
    """1-based cells that measure the steady kink speed (DESIGN section 4): all but the touched
    cells and the two cells at each end of the strip."""
    cells = np.arange(3, n_cells - 1)
    return cells[~np.isin(cells, touched)]


def kink_truth(t_snap_s: np.ndarray, pitch_mm: float, touched: tuple[int, ...]) -> dict:
    """Kink speed (mm/s), direction, origin and onset from per-cell snap times (n_cells,) in s.

    Speed: the least-squares slope of ``|x_mm - x_origin|`` against snap time over
    :func:`interior_cells`, from :func:`models.fronts.kink_speed_from_crossings`.
    """
    t = np.asarray(t_snap_s, dtype=float)
    n = t.size
    cells = np.arange(1, n + 1)
    out: dict = {"speed_mm_s": None, "direction": 0, "origin_cell": None, "onset_s": None,
                 "cells_used": [], "warnings": []}
    if not np.any(np.isfinite(t)):
        out["warnings"].append("no cell snapped during the clip")
        return out
    origin = int(cells[np.nanargmin(t)])
    out["origin_cell"] = origin
    out["onset_s"] = float(t[origin - 1])
    snapped = np.isfinite(t)
    below = bool(np.any(snapped & (cells < origin)))
    above = bool(np.any(snapped & (cells > origin)))
    out["direction"] = 0 if below == above else (1 if above else -1)
    used = interior_cells(n, tuple(touched) + (origin,))
    used = used[np.isfinite(t[used - 1])]
    out["cells_used"] = [int(c) for c in used]
    speed = kink_speed_from_crossings(t[used - 1], np.abs(used - origin)) if used.size else math.nan
    if math.isfinite(speed):
        out["speed_mm_s"] = float(speed * pitch_mm)
    else:
        out["warnings"].append("fewer than two interior cells snapped: no kink speed")
    return out


def _plain(value):
    """JSON-ready copy: numpy scalars and arrays to Python, non-finite floats to null."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_truth(out_dir: str | os.PathLike, truth: dict, tracks: pd.DataFrame
                ) -> tuple[Path, Path]:
    """Write ``truth.json`` and ``truth_tracks.csv`` (atomically) into ``out_dir``."""
    out_dir = Path(out_dir)
    json_path = out_dir / "truth.json"
    csv_path = out_dir / "truth_tracks.csv"
    with atomic_write(json_path) as fh:
        json.dump(_plain(truth), fh, indent=2, allow_nan=False)
        fh.write("\n")
    with atomic_write(csv_path, newline="") as fh:
        tracks.to_csv(fh, index=False, float_format="%.10g")
    return json_path, csv_path
