"""Kink speed from snap times against position (DESIGN.md section 4).

The steady speed of one kink is the slope of |x_mm - x_origin| against snap time over the
interior cells: the touched (first-snapping) cell creeps for a long time before it snaps and the
kink speeds up by 20 to 150 % near a free end, so the origin and the two cells at each end of
the strip are left out. The noise is in the snap times, not in the positions, so the fit is of
time against distance, t = t0 + d / v (least squares weighted by the snap-time stderr when
given, robust only against a wild snap time: Huber's bend at 5 robust sigma), and v is its
inverse slope; the 95 % interval is the inverted interval of the slope, which keeps the
asymmetry of 1/slope.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from .report import format_report, quantity

# Huber's bend in robust sigma (the MAD of the residuals, never below the stated stderr): only a
# wild snap time is downweighted. The exact snap times are off a line where the launch or a free
# end reaches past the cells left out (a 40-cell strip at L = 2: cell 3 late by 7 stderr, cells
# 37, 38 early by 3), and the usual 1.345 downweighted those, which moved the fit's estimand off
# DESIGN's slope by an amount that grows as the noise falls: z = -5.5 against the least-squares
# slope of the exact times on helper D's 4K clip (-3.6 mean over noise seeds; -0.1 at 5).
_HUBER_K = 5.0
END_CELLS = 2  # cells left out at each end of the strip (DESIGN section 4)
_MIN_SNAPS = 3  # one or two snaps: a pinned strip, no kink


@dataclass
class KinkResult:
    """Kink of one strip. Speeds in mm/s, times in s, cells 1-based.

    `speed_mm_s`, `stderr`, `ci95` are None when no steady speed can be measured (pinned strip,
    too few interior cells); `direction` (+1, -1, or 0 for a V from an interior origin) and
    `origin_cell`/`onset_s` are None when nothing snapped. `local_speed_mm_s` (n_cells,) is the
    speed at each cell from its neighbours' snap times along its arm (NaN where undefined);
    `used` (n_cells,) marks the cells in the steady-speed fit.
    """

    speed_mm_s: float | None
    stderr: float | None
    ci95: tuple[float, float] | None
    direction: int | None
    origin_cell: int | None
    onset_s: float | None
    onset_stderr_s: float | None
    local_speed_mm_s: np.ndarray
    used: np.ndarray
    pinned: bool
    cells: np.ndarray
    n_snapped: int
    chi2_red: float | None = None
    warnings: list[str] = field(default_factory=list)

    def values(self) -> dict:
        """fit.json's "kink" block: quantities as {"value","stderr"}, labels as plain ints."""
        return {
            "speed_mm_s": quantity(self.speed_mm_s, self.stderr),
            "direction": self.direction,
            "origin_cell": self.origin_cell,
            "onset_s": quantity(self.onset_s, self.onset_stderr_s),
        }

    def report(self) -> str:
        """Readable summary of the kink with its warnings."""
        ci = (
            f"[{self.ci95[0]:.6g}, {self.ci95[1]:.6g}]" if self.ci95 is not None else None
        )
        local = ", ".join(
            f"{c}:{v:.3g}" for c, v in zip(self.cells, self.local_speed_mm_s, strict=True)
            if np.isfinite(v)
        )
        sections = {
            "kink": {
                "speed_mm_s": quantity(self.speed_mm_s, self.stderr),
                "95 % interval (mm/s)": ci,
                "direction": self.direction,
                "origin_cell": self.origin_cell,
                "onset_s": quantity(self.onset_s, self.onset_stderr_s),
                "pinned": str(self.pinned),
                "cells snapped": self.n_snapped,
                "cells in the fit": ", ".join(str(c) for c in self.cells[self.used]) or None,
                "reduced chi-square": self.chi2_red,
            },
            "local speed per cell (mm/s)": {"cell:speed": local or None},
        }
        return format_report("Kink (snap time against position)", sections, self.warnings)

    def __str__(self) -> str:
        return self.report()


def _huber_line(
    d: np.ndarray, t: np.ndarray, sigma: np.ndarray, known_sigma: bool
) -> tuple[np.ndarray, np.ndarray, float, float, int]:
    """Robust weighted line t = a + b d. Returns (coef, cov, chi2, scale, dof)."""
    X = np.column_stack([np.ones_like(d), d])
    w0 = 1.0 / sigma**2
    # Theil-Sen start: insensitive to a wild snap time.
    if d.size >= 3:
        b0, a0, *_ = stats.theilslopes(t, d)
        coef = np.array([a0, b0])
    else:
        coef = np.linalg.lstsq(X, t, rcond=None)[0]
    dof = d.size - 2
    h = np.ones_like(d)
    for _ in range(50):
        r = (t - X @ coef) / sigma
        mad = 1.4826 * np.median(np.abs(r - np.median(r)))
        scale = mad if mad > 0 else max(float(np.sqrt(np.mean(r**2))), 1e-300)
        if known_sigma:
            # never below the stated noise; above it where the snaps scatter beyond it
            scale = max(scale, 1.0)
        u = np.abs(r) / scale
        h = np.where(u <= _HUBER_K, 1.0, _HUBER_K / np.maximum(u, 1e-300))
        W = w0 * h
        new = np.linalg.solve(X.T @ (W[:, None] * X), X.T @ (W * t))
        if np.allclose(new, coef, rtol=1e-12, atol=1e-12 * (1 + np.abs(coef).max())):
            coef = new
            break
        coef = new
    r = (t - X @ coef) / sigma
    chi2 = float(np.sum(h * r**2))
    gram_inv = np.linalg.inv(X.T @ ((w0 * h)[:, None] * X))
    if known_sigma:
        scale2 = 1.0
    else:
        scale2 = chi2 / dof if dof > 0 else math.nan
    return coef, gram_inv * scale2, chi2, math.sqrt(scale2), dof


def _local_speeds(d: np.ndarray, t: np.ndarray, arm: np.ndarray, origin: int) -> np.ndarray:
    """d|x - x0|/dt at each cell from its neighbours on the same arm (central where possible;
    the origin is the inner end of both arms)."""
    out = np.full(d.size, np.nan)
    for side in (-1, 1):
        idx = np.flatnonzero((arm == side) & np.isfinite(t))
        idx = idx[np.argsort(d[idx])]
        chain = np.concatenate([[origin], idx])
        for k in range(1, chain.size):
            lo = chain[k - 1]
            hi = chain[k + 1] if k + 1 < chain.size else chain[k]
            dt = t[hi] - t[lo]
            if dt > 0:
                out[chain[k]] = (d[hi] - d[lo]) / dt
    return out


def fit_kink(
    x_mm: np.ndarray,
    t_snap_s: np.ndarray,
    t_snap_stderr_s: np.ndarray | None = None,
    *,
    cells: np.ndarray | None = None,
    n_cells: int | None = None,
    end_cells: int = END_CELLS,
) -> KinkResult:
    """Steady kink speed from per-cell snap times.

    x_mm: cell positions (n,), mm. t_snap_s: snap times (n,), s, NaN where a cell never
    snapped. t_snap_stderr_s: their stderr (n,), s (optional: without it the scatter of the
    snap times about the line sets the uncertainty). cells: 1-based cell numbers (n,), default
    1..n. n_cells: cells in the strip (default max(cells)); the two lowest and two highest
    numbers of the strip are its ends. end_cells: cells left out at each end (DESIGN's steady
    speed leaves out END_CELLS; 0 gives the mean speed over every snapped cell but the origin,
    free ends included, which a chain fit on a strip too short for an interior uses only for
    its starting values). Never raises on data; the reason for a missing speed is
    in `.warnings`.
    """
    x = np.asarray(x_mm, dtype=float)
    t = np.asarray(t_snap_s, dtype=float)
    if x.ndim != 1 or t.shape != x.shape:
        raise ValueError(f"x_mm and t_snap_s must be 1-D of equal length: {x.shape}, {t.shape}")
    n = x.size
    cell_no = np.arange(1, n + 1) if cells is None else np.asarray(cells, dtype=int)
    if cell_no.shape != x.shape:
        raise ValueError(f"cells must have the shape of x_mm {x.shape}, got {cell_no.shape}")
    sig = None
    if t_snap_stderr_s is not None:
        sig = np.asarray(t_snap_stderr_s, dtype=float)
        if sig.shape != x.shape:
            raise ValueError(f"t_snap_stderr_s must have shape {x.shape}, got {sig.shape}")
    n_strip = int(n_cells) if n_cells is not None else int(cell_no.max(initial=0))
    warnings: list[str] = []
    snapped = np.isfinite(t) & np.isfinite(x)
    n_snapped = int(np.count_nonzero(snapped))
    local = np.full(n, np.nan)
    used = np.zeros(n, dtype=bool)

    def result(**kw) -> KinkResult:
        base = dict(
            speed_mm_s=None, stderr=None, ci95=None, direction=None, origin_cell=None,
            onset_s=None, onset_stderr_s=None, local_speed_mm_s=local, used=used,
            pinned=False, cells=cell_no, n_snapped=n_snapped, warnings=warnings,
        )
        base.update(kw)
        return KinkResult(**base)

    if n_snapped == 0:
        warnings.append("no cell snapped: no kink")
        return result(pinned=True)
    origin = int(np.flatnonzero(snapped)[np.argmin(t[snapped])])
    onset = float(t[origin])
    onset_se = float(sig[origin]) if sig is not None and np.isfinite(sig[origin]) else None
    arm = np.sign(x - x[origin]).astype(int)
    arm[~snapped] = 0
    # direction in cell numbers, which increase with x (DESIGN section 4)
    sides = {int(s) for s in np.sign(cell_no[snapped] - cell_no[origin]) if s != 0}
    direction = 0 if len(sides) == 2 else next(iter(sides)) if sides else None
    common = dict(origin_cell=int(cell_no[origin]), onset_s=onset, onset_stderr_s=onset_se)
    if n_snapped < _MIN_SNAPS:
        warnings.append(
            f"pinned strip: only {n_snapped} cell(s) snapped (cell "
            f"{', '.join(str(c) for c in cell_no[snapped])}); no kink ran, no speed"
        )
        return result(pinned=True, **common)

    d = np.abs(x - x[origin])
    local[:] = _local_speeds(d, t, arm, origin)
    never = cell_no[~snapped]
    if never.size:
        warnings.append(
            f"cells {', '.join(map(str, never))} never snapped: the kink stopped or was not seen"
        )
    for side in (-1, 1):
        idx = np.flatnonzero(arm == side)
        idx = idx[np.argsort(d[idx])]
        late = np.diff(t[idx]) <= 0
        if np.any(late):
            bad = cell_no[idx[1:][late]]
            warnings.append(
                f"snap times do not increase away from the origin at cells "
                f"{', '.join(map(str, bad))}: not a single travelling kink there"
            )
    ends = (cell_no <= end_cells) | (cell_no > n_strip - end_cells)
    used[:] = snapped & ~ends & (np.arange(n) != origin)
    n_used = int(np.count_nonzero(used))
    if n_used < 2:
        warnings.append(
            f"only {n_used} interior cell(s) snapped (origin and the {end_cells} cells at each "
            "end are left out): no steady speed"
        )
        return result(direction=direction, **common)

    du, tu = d[used], t[used]
    if np.unique(du).size < 2:
        warnings.append(
            "the interior cells that snapped all lie at one distance from the origin: no "
            "steady speed"
        )
        return result(direction=direction, **common)
    known = sig is not None and bool(np.all(np.isfinite(sig[used]) & (sig[used] > 0)))
    if sig is not None and not known:
        warnings.append("some snap-time stderr missing or zero: fit weighted by the scatter")
    sigma = sig[used] if known else np.ones(n_used)
    coef, cov, chi2, _, dof = _huber_line(du, tu, sigma, known)
    chi2_red = chi2 / dof if dof > 0 else None
    # The speed's stderr is the larger of the snaps' stderr and their scatter about the line:
    # the kink is not steady to within a snap's precision (the exact crossings of a 12-cell
    # chain scatter about their line by a reduced chi-square of 0.85 to 1.08 at the stderr
    # of 10 fps tracking), so the scatter is physics as well as noise. Scaling only where
    # the scatter was beyond chance (p < 0.01) left the speed's rms pull at 1.35 over four
    # rendered 12-cell strips (reduced chi-square 1.4 to 2.0, none beyond chance).
    inflated = known and dof > 0 and chi2_red > 1.0
    if inflated:
        cov = cov * chi2_red
    if inflated and stats.chi2.sf(chi2, dof) < 0.01:
        warnings.append(
            f"snap times scatter about the line more than their stderr (reduced chi-square "
            f"{chi2_red:.3g}): uncertainty scaled up accordingly"
        )
    slowness = float(coef[1])
    var = float(cov[1, 1])
    if not slowness > 0:
        warnings.append("snap times do not increase with distance from the origin: no speed")
        return result(direction=direction, chi2_red=chi2_red, **common)
    speed = 1.0 / slowness
    if not math.isfinite(var):
        warnings.append("two interior cells and no snap-time stderr: speed without stderr")
        return result(
            speed_mm_s=speed, direction=direction, chi2_red=chi2_red, **common
        )
    se_slow = math.sqrt(var)
    # Student's t whenever the scatter, not the given stderr, sets the scale
    q = stats.norm.ppf(0.975) if known and not inflated else stats.t.ppf(0.975, dof)
    lo_slow, hi_slow = slowness - q * se_slow, slowness + q * se_slow
    ci = (1.0 / hi_slow, 1.0 / lo_slow if lo_slow > 0 else math.inf)
    return result(
        speed_mm_s=speed,
        stderr=se_slow / slowness**2,
        ci95=ci,
        direction=direction,
        chi2_red=chi2_red,
        **common,
    )
