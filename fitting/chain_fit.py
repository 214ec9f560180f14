"""Fit a strip's kymograph to the finite discrete chain (DESIGN sections 2, 4 and 5).

Model (DESIGN section 2): every cell starts at ``u_up``, the touched cell carries the bias ``h``
from the touch at ``t_touch`` on,

    dU_i/dt_bar = f(U_i) + L**2 lap(U)_i - h [i == touched],
    strain_i(t) = g (U_i(max(t - t_touch, 0) / tau) - u_up)

with free ends.  The fit is a least-squares fit (lmfit, Levenberg-Marquardt) of every finite
sample of the kymograph, residuals divided by the strain noise ``sigma``, of beta, L, tau_s, h,
the touch time and the jump ``g (u_down - u_up)`` (g itself is derived: fitted directly it is
correlated with beta beyond 0.999).  Starting values come from the data, for each beta of a
grid: the jump gives g; the width of a snap in cells (its 20-80 % duration times the measured
kink speed) gives L; the measured kink speed against the model's gives tau; the touched cell's
rise from 20 to 50 % of the jump gives h, and its half-jump time then the touch time.  In the
continuum limit the front is a tanh whose shape does not depend on beta, so beta is fixed only
by the discreteness, the free ends and the creep before the first snap, and chi-square has local
minima along beta: the grid's starts are ranked by chi-square and the fit runs from the best.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from warnings import catch_warnings, simplefilter

import lmfit
import numpy as np
from tqdm.auto import tqdm

from models.chain import simulate_chain
from models.fronts import nucleation_threshold
from models.truss import roots

from ._stats import (
    Widened,
    correlated_noise_covariance,
    correlated_warning,
    nan_moving_mean,
    noise_sigma,
)
from .kink import END_CELLS, fit_kink
from .report import (
    derived_stderr,
    fit_warnings,
    format_report,
    inflate_covariance,
    param_quantities,
    quantity,
)

BETA_MAX = 4.0 / 27.0
_BETA_BOUNDS = (1e-3, BETA_MAX * (1.0 - 1e-4))
_LEVELS = (0.2, 0.5, 0.8)  # fractions of the jump at which snap times are read off
_ATANH_06 = math.atanh(0.6)
_PARAM_NAMES = ("beta", "L", "tau_s", "h", "g")
_CACHE_SIZE = 8  # dense solutions kept: one Jacobian's worth, so tau and jump reuse them
_COARSE = (1e-6, 1e-8)  # ODE tolerances for starting values only; the fit itself uses rtol <= 1e-8


@dataclass
class ChainFitResult:
    """Outcome of :func:`fit_chain`.  Speeds in mm/s, times in seconds, ``sigma`` in strain.

    ``params``: lmfit ``Parameters`` of the fit (beta, L, tau_s, h, jump), None when the chain
    was not fitted or does not describe the data (the reason is in ``warnings``);
    ``values()``: beta, L, tau_s, h, g as ``{"value", "stderr"}``; ``model_strain`` (n_t,
    n_cells) the fitted kymograph at every input frame; ``kink_speed_mm_s`` the fitted chain's
    steady kink speed (with stderr) beside ``measured_kink_speed_mm_s`` from the data's
    half-jump crossings; ``aic``/``bic`` of the chain and ``line_aic``/``line_bic`` of the
    constant-speed kink line on the same samples, ``preferred`` ("chain" or "line") by BIC and
    ``explanation`` why; ``correlations`` between fitted parameters; ``success`` whether
    least squares converged; ``redchi`` the reduced chi-square; ``offsets`` the fitted per-cell
    strain offsets (``{"value", "stderr"}`` each, cell order; empty without ``offset_sigma``);
    ``stderr_scale`` the factor applied to the stderr when the given sigma was too small for
    the residuals (None when not scaled); ``stderr_lag_frames`` the last lag (frames of the
    fit) of the correlated-noise covariance when it was used (None: white residuals);
    ``stderr_per_cell``: True when the spread of the fits leaving out one cell at a time raised
    a stderr (see :func:`_correlated_noise_covariance`).
    """

    params: lmfit.Parameters | None
    touched_cell: int
    model_strain: np.ndarray | None
    sigma: float
    sigma_estimated: bool
    kink_speed_mm_s: float | None = None
    kink_speed_stderr_mm_s: float | None = None
    measured_kink_speed_mm_s: float | None = None
    aic: float | None = None
    bic: float | None = None
    line_aic: float | None = None
    line_bic: float | None = None
    redchi: float | None = None
    line_redchi: float | None = None
    preferred: str | None = None
    explanation: str = ""
    correlations: dict[tuple[str, str], float] = field(default_factory=dict)
    quantities: dict[str, dict[str, float | None]] = field(default_factory=dict)
    success: bool = False
    offsets: list[dict[str, float | None]] = field(default_factory=list)
    stderr_scale: float | None = None
    stderr_lag_frames: int | None = None
    stderr_per_cell: bool = False
    nfev: int = 0
    n_starts: int = 0
    n_points: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def fitted(self) -> bool:
        return self.params is not None

    def values(self) -> dict[str, dict[str, float | None]]:
        """``{"beta", "L", "tau_s", "h", "g", "t_touch_s"}`` each ``{"value", "stderr"}`` ({} if
        not fitted); t_touch_s the fitted touch time, s from ``t_s[0]``."""
        return dict(self.quantities)

    def report(self) -> str:
        """Readable summary: parameters, kink speeds, model comparison, warnings."""
        noise = f"{self.sigma:.3g}" + (" (estimated)" if self.sigma_estimated else "")
        fit = {"touched cell": self.touched_cell, "sigma (strain)": noise}
        if self.params is not None:
            fit.update({"converged": str(self.success), "model evaluations": self.nfev,
                        "beta starts": self.n_starts, "samples": self.n_points,
                        "reduced chi-square": self.redchi})
        strong = ", ".join(f"{a}-{b} {c:+.3f}" for (a, b), c in self.correlations.items()
                           if abs(c) > 0.8)
        speeds = {"fitted chain (mm/s)": quantity(self.kink_speed_mm_s,
                                                  self.kink_speed_stderr_mm_s),
                  "measured, half-jump crossings (mm/s)": self.measured_kink_speed_mm_s}
        compare = {}
        if self.preferred is not None:
            compare = {"AIC chain / line": f"{self.aic:.1f} / {self.line_aic:.1f}",
                       "BIC chain / line": f"{self.bic:.1f} / {self.line_bic:.1f}",
                       "preferred": self.preferred, "why": self.explanation}
        sections = {"fit": fit, "parameters": self.values(),
                    "correlations above 0.8": {"pairs": strong} if strong else {},
                    "kink speed": speeds, "chain against constant-speed line": compare}
        return format_report("Chain fit (strip kymograph)", sections, self.warnings)

    def __str__(self) -> str:
        return self.report()


@dataclass
class _Data:
    """The kymograph prepared once: samples used, mask, features read off the data."""

    t: np.ndarray            # (n_t,) seconds from the first sample
    y: np.ndarray            # (n_t, n_cells) strain with NaN
    idx: np.ndarray          # frames used in the fit (subsampled)
    mask: np.ndarray         # (len(idx), n_cells) finite samples among them
    sigma: float             # the strain noise (the median of a per-sample one)
    jump: float              # strain of the down plateau (sign included)
    cross: np.ndarray        # (len(_LEVELS), n_cells) crossing times in s, NaN if never
    touched: int             # 0-based
    used: np.ndarray         # bool, the interior cells of the steady speed (DESIGN section 4)
    speed: float | None      # measured kink speed in cells/s
    width: float | None      # measured 20-80 % width of a snap in cells
    end_cells: int = END_CELLS  # cells left out at each end for speed and width (0: no interior)
    offset_sd: np.ndarray | None = None  # (n_cells,) prior sd of each cell's offset, 0 = none
    per_cell: bool = True    # stderr at least the leave-one-cell-out jackknife's
    t_touch: float | None = None  # the touch time (s from t_s[0]) when given, else fitted
    solutions: dict = field(default_factory=dict)  # (beta, L, h, rtol, atol) -> dense solution
    noise: np.ndarray | None = None  # (len(idx), n_cells) per-sample noise, None: ``sigma``

    def scaled(self, r: np.ndarray) -> np.ndarray:
        """Residuals (len(idx), n_cells) in units of each sample's noise."""
        return r / (self.sigma if self.noise is None else self.noise)


def fit_chain(
    t_s: np.ndarray,
    strain: np.ndarray,
    *,
    sigma: float | np.ndarray | None = None,
    touched_cell: int | None = None,
    pitch_mm: float = 1.0,
    stride: int = 1,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    beta_grid: tuple[float, ...] = (0.012, 0.025, 0.045, 0.07, 0.1, 0.13),
    n_fits: int = 1,
    method: str = "leastsq",
    max_nfev: int = 1000,
    progress: bool = False,
    offset_sigma: float | np.ndarray | None = None,
    per_cell_errors: bool = True,
    t_touch_s: float | None = None,
) -> ChainFitResult:
    """Fit the kymograph ``strain`` (n_t, n_cells; NaN = masked) to the discrete chain.

    ``t_s`` (n_t,) are frame times in seconds; every cell rests up until the touch, when the
    bias comes on: its time ``t_touch_s`` (s from ``t_s[0]``) is fitted beside the chain's
    parameters, since a clip seldom starts at the touch (fitted with the touch at ``t_s[0]``, a
    still lead-in of 2 s put h 6 % low at 3.4 stderr, one of 10 s beta 26 % and tau 11 % high;
    with it fitted they come out as without a lead-in).  ``sigma`` is the strain noise per
    sample: a scalar, or an array broadcast to ``strain``'s shape where the samples' errors
    differ (an unmeasured codec lag's part grows with the strain's velocity: each residual is
    then divided by its own sample's; NaN or non-positive entries take the median of the
    others); estimated from the frame-to-frame scatter when None, and said so in
    ``warnings``.  ``touched_cell`` is 1-based (default: the
    first cell to snap).  ``pitch_mm`` converts cells to mm for the kink speeds.  ``stride``
    fits every stride-th frame only; ``rtol`` and ``atol`` are the ODE tolerances (rtol is
    capped at 1e-8).  ``beta_grid``: the beta values at which starting values are built; the
    ``n_fits`` best of them (by chi-square) are fitted and the lowest chi-square wins.
    ``method``: "leastsq" (MINPACK Levenberg-Marquardt) or "least_squares" (scipy's
    trust-region reflective).  ``progress``: a tqdm bar over the starts and fits.
    ``offset_sigma`` (scalar or one per cell, strain): the standard error of each cell's zero,
    common to all its samples -- a strain measured against one reference frame carries that
    frame's error in every sample (tracks.csv's ``strain_ref_stderr``).  Each cell with a
    positive value then gets a strain offset fitted beside the chain, with that sd as a
    Gaussian prior (one extra residual per cell), so the chain parameters' stderr include
    what the offsets leave uncertain.  Each stderr allows for residuals
    correlated in time and, with ``per_cell_errors``, is at least the spread of the fits
    leaving out one cell at a time (``stderr_per_cell``; see
    :func:`_correlated_noise_covariance`): every cell carries errors of its own (its tracking,
    a codec's offset, gain and bend, the sample's own cell-to-cell differences), which the
    chain's shared parameters cannot absorb.  ``t_touch_s`` (s from ``t_s[0]``) fixes the touch
    time where it is known (a trigger); None fits it.  When ``sigma`` is given and the reduced
    chi-square exceeds its expectation by more than three standard deviations, the covariance
    is scaled by the reduced chi-square (with a warning); it is never scaled down.  Never raises
    on hard data (nothing snapped, a pinned strip, gaps): the result then says why in
    ``warnings``.
    """
    t_s = np.asarray(t_s, dtype=float)
    y = np.asarray(strain, dtype=float)
    if y.ndim != 2 or t_s.ndim != 1 or y.shape[0] != t_s.shape[0]:
        raise ValueError(f"strain must be (n_t, n_cells) with n_t = len(t_s) = {t_s.shape}, "
                         f"got {y.shape}")
    if y.shape[1] < 2:
        raise ValueError("the chain fit needs at least two cells")
    if not np.all(np.diff(t_s) > 0):
        raise ValueError("t_s must be strictly increasing")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if method not in ("leastsq", "least_squares"):
        raise ValueError(f"method must be 'leastsq' or 'least_squares', got {method!r}")
    rtol = min(rtol, 1e-8)
    warnings: list[str] = []
    data = _prepare(t_s, y, sigma, touched_cell, stride, warnings)
    if offset_sigma is not None:
        sd = np.broadcast_to(np.asarray(offset_sigma, dtype=float), (y.shape[1],)).copy()
        sd[~(np.isfinite(sd) & (sd > 0))] = 0.0
        data.offset_sd = sd if np.any(sd > 0) else None
    data.per_cell = per_cell_errors
    data.t_touch = None if t_touch_s is None else float(t_touch_s)
    result = ChainFitResult(params=None, touched_cell=data.touched + 1, model_strain=None,
                            sigma=data.sigma, sigma_estimated=sigma is None, warnings=warnings)
    if data.speed is not None and data.end_cells:
        result.measured_kink_speed_mm_s = pitch_mm * data.speed
    snapped = np.flatnonzero(np.isfinite(data.cross[1]))
    if data.jump == 0.0 or snapped.size == 0:
        warnings.append("no cell snapped (no strain jump above the noise): nothing to fit")
        return result
    cells = ", ".join(str(c + 1) for c in snapped)
    if snapped.size < 3:
        warnings.append(f"pinned strip: only cell(s) {cells} reached half of the jump "
                        f"({data.jump:.3g}), so no kink ran whose speed and width would fix L "
                        "and tau; chain fit skipped")
        return result
    if data.speed is None or data.width is None:
        where = "over the interior" if data.end_cells else "(every cell but the touched one)"
        warnings.append(f"cells {cells} snapped, but their snap times do not grow with the "
                        f"distance from the touched cell {where}: no travelling kink "
                        "for the chain to explain; chain fit skipped")
        return result

    # chi-square has local minima along beta (see the module docstring): rank a grid of starts,
    # each matched to the kink speed, snap width and onset, and fit from the best
    bar = tqdm(total=len(beta_grid) + n_fits, desc="chain fit", unit="start",
               disable=not progress)
    starts = []
    for b in beta_grid:
        start = _start_values(data, b)
        bar.update()
        if start is not None:
            starts.append(start)
    if not starts:
        bar.close()
        warnings.append("no starting values found: a chain with the measured kink speed and "
                        "snap width does not propagate at any beta of the grid")
        return result
    best = None
    for start in sorted(starts, key=lambda s: _chi2(data, s))[:n_fits]:
        fit = _fit(data, start, rtol, atol, method, max_nfev, sigma is None)
        bar.update()
        if best is None or fit.chisqr < best.chisqr:
            best = fit
    bar.close()
    result.n_starts = len(starts)
    _finish(result, data, best, pitch_mm, rtol, atol, sigma is None)
    return result


# ---------------------------------------------------------------------------------------------
# data features


def first_crossings(t: np.ndarray, frac: np.ndarray, level: float) -> np.ndarray:
    """First time each column of ``frac`` (n_t, n) reaches ``level``, by linear interpolation.

    NaN for columns that never reach it (or whose neighbouring sample is NaN); a column already
    at or above the level at the first sample crosses at ``t[0]``.
    """
    above = frac >= level
    j = np.argmax(above, axis=0)
    cols = np.arange(frac.shape[1])
    jm = np.maximum(j - 1, 0)
    f0, f1 = frac[jm, cols], frac[j, cols]
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(j > 0, (level - f0) / (f1 - f0), 0.0)
    out = t[jm] + np.clip(w, 0.0, 1.0) * (t[j] - t[jm])
    out[~above.any(axis=0)] = np.nan
    return out


def _level_crossings(t: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """(len(_LEVELS), n) first crossing times of each level of the jump fraction."""
    return np.array([first_crossings(t, frac, level) for level in _LEVELS])


def _last_seen_below_half(t: np.ndarray, frac: np.ndarray) -> float:
    """The last time (s) a cell's jump fraction ``frac`` (n_t,) was seen below one half before
    it first reached it (its last time if never); -inf when it was never seen below."""
    reached = np.flatnonzero(frac >= _LEVELS[1])
    before = frac[: reached[0]] if reached.size else frac
    below = np.flatnonzero(before < _LEVELS[1])
    return float(t[below[-1]]) if below.size else -math.inf


def _end_cells(n: int, touched: int) -> int:
    """Cells left out at each end for the speed and width: DESIGN's END_CELLS, or 0 when that
    leaves fewer than two interior cells besides the touched one (0-based), as on a strip of
    three to five cells: the mean speed and width over every snapped cell but the touched one
    (free ends included) then serve the starting values, data and model measured alike."""
    cells = np.arange(n)
    interior = (cells >= END_CELLS) & (cells < n - END_CELLS) & (cells != touched)
    return END_CELLS if np.count_nonzero(interior) >= 2 else 0


def _kink_speed_width(cross: np.ndarray, n: int, end_cells: int = END_CELLS
                      ) -> tuple[float | None, float | None, np.ndarray]:
    """Steady speed (cells per time unit of ``cross``), 20-80 % snap width (cells), cells used.

    The speed is fitting.kink's over the interior cells (DESIGN section 4; ``end_cells`` left
    out at each end), None unless significantly positive; the width the median over the same
    cells of the 20-80 % duration times that speed.
    """
    kink = fit_kink(np.arange(n, dtype=float), cross[1], n_cells=n, end_cells=end_cells)
    # no kink either where the snap times' growth with distance is within their scatter (the
    # 95 % interval of the speed reaches infinity): cells drifting together, not a front
    if kink.speed_mm_s is None or not kink.speed_mm_s > 0 \
            or (kink.ci95 is not None and not math.isfinite(kink.ci95[1])):
        return None, None, kink.used
    widths = (cross[2] - cross[0])[kink.used]
    widths = widths[np.isfinite(widths)]
    width = float(np.median(widths)) * kink.speed_mm_s if widths.size else None
    return float(kink.speed_mm_s), width, kink.used


def _prepare(t_s, y, sigma, touched_cell, stride, warnings) -> _Data:
    t = t_s - t_s[0]
    n_t, n = y.shape
    noise = None
    if sigma is not None and np.ndim(sigma) > 0:
        noise = np.broadcast_to(np.asarray(sigma, dtype=float), y.shape).copy()
        good = np.isfinite(noise) & (noise > 0)
        # the features read off the data (the jump, the smoothing) take one level: the median
        sigma = float(np.median(noise[good])) if good.any() else math.nan
        noise = np.where(good, noise, sigma) if good.any() else None
    if sigma is None:
        # one pooled series, NaN between cells so no second difference straddles two cells
        sigma = noise_sigma(np.vstack([y, np.full((1, n), np.nan)]).T.ravel())
        warnings.append(f"sigma not given: estimated {sigma:.3g} from the frame-to-frame "
                        "scatter (median absolute second difference)")
    if not (np.isfinite(sigma) and sigma > 0):
        warnings.append("strain noise is zero or could not be estimated; using 1e-6")
        sigma = 1e-6
    sigma = float(sigma)
    idx = np.arange(0, n_t, stride)
    mask = np.isfinite(y[idx])
    # the final plateaus: the record's last 5 %, at most 100 frames (a median of 100 is
    # within 0.13 sigma), so that a long still record before the push cannot swamp them
    tail = y[-min(max(10, n_t // 20), 100):]
    final = np.zeros(n)
    seen = np.isfinite(tail).any(axis=0)
    final[seen] = np.nanmedian(tail[:, seen], axis=0)
    big = int(np.argmax(np.abs(final)))
    jump = 0.0
    if abs(final[big]) > 8.0 * sigma:
        sign = np.sign(final[big])
        jump = float(np.median(final[sign * final >= 0.5 * abs(final[big])]))
    cross = np.full((len(_LEVELS), n), np.nan)
    frac = np.full((n_t, n), np.nan)
    if jump != 0.0:
        # smooth until the fraction's noise is ~0.3 % of the jump: a snap is slow per frame
        win = int(np.clip(math.ceil((sigma / abs(jump) / 0.003) ** 2), 1, max(1, n_t // 30)))
        frac = np.column_stack([nan_moving_mean(y[:, j] / jump, win) for j in range(n)])
        cross = _level_crossings(t, frac)
    half = cross[1]
    first = int(np.nanargmin(half)) if np.isfinite(half).any() else None
    if touched_cell is None:
        touched = 0 if first is None else first
    else:
        if not 1 <= touched_cell <= n:
            raise ValueError(f"touched_cell must be in 1..{n}, got {touched_cell}")
        touched = touched_cell - 1
        # another cell snapped first only if it did so while the touched cell was still seen
        # short of half its jump: a touched cell without data then (a finger over its dots)
        # says nothing about the order
        if first is not None and first != touched \
                and half[first] < _last_seen_below_half(t, frac[:, touched]):
            warnings.append(f"touched cell {touched_cell} is not the first to snap "
                            f"(cell {first + 1} is)")
    end_cells = _end_cells(n, touched)
    if end_cells == 0:
        warnings.append(f"a {n}-cell strip touched at cell {touched + 1} has fewer than two "
                        f"interior cells (the touched cell and {END_CELLS} at each end left out): "
                        "no steady kink speed; the chain is fitted to every cell's snap, free "
                        "ends included")
    speed, width, used = _kink_speed_width(cross, n, end_cells)
    return _Data(t=t, y=y, idx=idx, mask=mask, sigma=sigma, jump=jump, cross=cross,
                 touched=touched, used=used, speed=speed, width=width, end_cells=end_cells,
                 noise=None if noise is None else noise[idx])


# ---------------------------------------------------------------------------------------------
# model


def _solve(beta, L, h, n, touched, t_eval, rtol, atol, **options):
    """simulate_chain (touched 0-based), or None when it fails: a fit steps through parameters
    where the solver may give up, which it must survive (scipy's own warning is silenced; the
    failure is handled here)."""
    try:
        with catch_warnings():
            simplefilter("ignore", UserWarning)
            sol = simulate_chain(beta, L, n, t_eval, h=h, touched=(touched + 1,), rtol=rtol,
                                 atol=atol, **options)
    except (ValueError, ArithmeticError):
        return None
    return sol if sol.success else None


def _model_u(beta, L, h, n, touched, t_bar, rtol, atol):
    """U (len(t_bar), n) of the chain, or None when the solver fails."""
    t_eval = t_bar if t_bar[0] == 0.0 else np.concatenate(([0.0], t_bar))
    sol = _solve(beta, L, h, n, touched, t_eval, rtol, atol)
    if sol is None or not np.all(np.isfinite(sol.u)):
        return None
    return sol.u if t_bar[0] == 0.0 else sol.u[1:]


def _model_crossings(beta, L, h, n, touched, t_end, rtol=_COARSE[0], atol=_COARSE[1],
                     n_out=1500):
    """Model level crossings (len(_LEVELS), n) in time units, NaN where not before ``t_end``."""
    u_down, _, u_up = roots(beta)
    t_bar = np.linspace(0.0, t_end, n_out)
    u = _model_u(beta, L, h, n, touched, t_bar, rtol, atol)
    if u is None:
        return None
    return _level_crossings(t_bar, (u - u_up) / (u_down - u_up))


def _start_values(data: _Data, beta: float) -> dict | None:
    """Starting values at one beta from the jump, kink speed, snap width and onset.

    g from the jump; L from the snap width in cells (continuum tanh front, then corrected by
    the discrete model's own width); tau from the model's speed against the measured one; h by
    bisection on the touched cell's snap time against the measured onset.
    """
    n = data.y.shape[1]
    u_down, u_mid, u_up = roots(beta)
    # tanh front: 20-80 % width 2 atanh(0.6) / k in units of L, k = (u+ - u-) sqrt(beta/2) / 2
    k = (u_up - u_down) * math.sqrt(beta / 2.0) / 2.0
    L = max(0.2, data.width * k / (2.0 * _ATANH_06))
    c = 3.0 * math.sqrt(beta / 2.0) * abs(u_mid)
    nb = 1 if data.touched in (0, n - 1) else 2
    ugrid = np.linspace(u_down, u_up, 200)
    fmax = float(np.max(ugrid - beta * ugrid**3 - 1.0))
    speed = None
    for _ in range(6):
        # a bias that surely snaps the touched cell: the interior speed and width, all this
        # step needs, do not depend on it
        h_big = fmax + nb * L * L * (u_up - u_down) + 1.0
        cross = _model_crossings(beta, L, h_big, n, data.touched, 3.0 * n / (L * c) + 20.0)
        if cross is None:
            return None
        speed, width, _ = _kink_speed_width(cross, n, data.end_cells)
        if speed is None or width is None:
            speed = None
            L *= 1.6  # pinned or too slow within the window: more coupling
            continue
        ratio = data.width / width
        if abs(ratio - 1.0) < 0.03:
            break
        L *= float(np.clip(ratio, 0.5, 2.0))
    if speed is None:
        return None
    tau = speed / data.speed
    onset = _bias_for_onset(data, beta, L, tau)
    if onset is None:
        return None
    h, t_touch = onset
    return {"beta": beta, "L": L, "tau_s": tau, "h": h, "jump": data.jump, "t_touch_s": t_touch}


def _bias_for_onset(data: _Data, beta: float, L: float, tau: float
                    ) -> tuple[float, float] | None:
    """h and the touch time (s) from the touched cell's measured snap: h such that the model's
    20-to-50 % time of the touched cell matches the measured one, then the touch time such
    that its half-jump time matches; when that puts the touch before the record (or the
    20 % time is not measured), the touch at the record's start and h from the half-jump time
    alone (or from the touch time when it is given). The delay is a power of h - h_c near the
    threshold and about 1/h far above it, so both are solved in x = log(h - h_c) by a
    safeguarded secant on log(time). When the touched cell's snap was not seen (a finger over
    its dots), the nearest cell whose snap was stands in for it."""
    n = data.y.shape[1]
    seen = np.flatnonzero(np.isfinite(data.cross[1]))
    if seen.size == 0:
        return None
    ref = int(seen[np.argmin(np.abs(seen - data.touched))])
    t20, t50 = data.cross[0, ref], data.cross[1, ref]
    h_c = nucleation_threshold(beta, L, n_cells=n, touched=data.touched + 1, tol=1e-4)

    def model_times(x: float) -> tuple[float, float] | None:
        horizon = 4.0 * t50 / tau + 2.0
        cross = _model_crossings(beta, L, h_c + math.exp(x), n, data.touched, horizon,
                                 n_out=400)
        if cross is None:
            return None
        a, b = cross[0, ref], cross[1, ref]
        return (a, b) if np.isfinite(b) and b > 0 else (horizon, horizon)

    def solve(mismatch) -> float | None:
        x, fx = math.log(h_c), mismatch(math.log(h_c))
        x_prev = fx_prev = None
        for _ in range(8):
            if fx is None:
                return None
            if abs(fx) < 0.01:
                break
            slope = -0.5 if x_prev is None or fx == fx_prev else (fx - fx_prev) / (x - x_prev)
            slope = min(slope, -0.05)  # the delay falls as the bias grows
            x_prev, fx_prev = x, fx
            x = x - float(np.clip(fx / slope, -3.0, 3.0))
            fx = mismatch(x)
        return x

    touch = 0.0 if data.t_touch is None else data.t_touch
    if not t50 > touch:
        return None

    def by_half(x: float) -> float | None:
        times = model_times(x)
        return None if times is None else math.log(times[1] * tau / (t50 - touch))

    def by_rise(x: float) -> float | None:
        times = model_times(x)
        if times is None:
            return None
        rise = (times[1] - times[0]) * tau
        return math.log(max(rise, 1e-9) / (t50 - t20))

    if data.t_touch is None and np.isfinite(t20) and t50 > t20:
        x = solve(by_rise)
        times = None if x is None else model_times(x)
        if times is not None and t50 - times[1] * tau > 0:
            return h_c + math.exp(x), t50 - times[1] * tau
    x = solve(by_half)
    return None if x is None else (h_c + math.exp(x), touch)


def chain_strain(t_s: np.ndarray, *, beta: float, L: float, tau_s: float, h: float, g: float,
                 n_cells: int, touched_cell: int, t_touch_s: float = 0.0, rtol: float = 1e-8,
                 atol: float = 1e-10) -> np.ndarray | None:
    """The chain's kymograph ``g (U_i((t - t_touch_s) / tau_s) - u_up)`` at times ``t_s`` (s,
    ascending), every cell up until the touch at ``t_touch_s`` (s): (n_t, n_cells),
    touched_cell 1-based; None when the solver fails."""
    t_bar = _since_touch(np.asarray(t_s, dtype=float), t_touch_s) / tau_s
    u = _model_u(beta, L, h, int(n_cells), int(touched_cell) - 1, t_bar, rtol, atol)
    return None if u is None else g * (u - roots(beta)[2])


def _since_touch(t: np.ndarray, t_touch: float) -> np.ndarray:
    """Time since the touch (s), 0 before it: the chain rests in its initial state (every cell
    at u_up, which the bias has not yet moved) until the touch."""
    return np.maximum(t - t_touch, 0.0)


def _g(v: dict) -> float:
    """The gain g from the fitted jump."""
    u_down, _, u_up = roots(v["beta"])
    return v["jump"] / (u_down - u_up)


def _dense_u(data: _Data, beta, L, h, t_bar, rtol, atol) -> np.ndarray | None:
    """U at ``t_bar`` from a cached dense solution: the Jacobian's tau and jump columns and the
    other starts at the same (beta, L, h) resample it instead of integrating again."""
    key = (beta, L, h, rtol, atol)
    dense = data.solutions.get(key)
    if dense is None or dense.t_end < t_bar[-1]:
        sol = _solve(beta, L, h, data.y.shape[1], data.touched, [0.0, 1.2 * float(t_bar[-1])],
                     rtol, atol, dense_output=True)
        if sol is None:
            return None
        dense = sol.dense
        if len(data.solutions) >= _CACHE_SIZE:
            data.solutions.pop(next(iter(data.solutions)))
        data.solutions[key] = dense
    u = dense(t_bar)
    return u if np.all(np.isfinite(u)) else None


def _residual(params, data: _Data, rtol, atol):
    v = params.valuesdict()
    y = data.y[data.idx]
    t_bar = _since_touch(data.t[data.idx], v["t_touch_s"]) / v["tau_s"]
    u = _dense_u(data, v["beta"], v["L"], v["h"], t_bar, rtol, atol)
    off, prior = _offsets(v, data)
    if u is None:  # solver failure: a large but finite residual steers the fit away
        r = data.scaled(-y)[data.mask]
    else:
        model = _g(v) * (u - roots(v["beta"])[2]) + off
        r = data.scaled(model - y)[data.mask]
    return r if prior is None else np.concatenate([r, prior])


def _offset_names(data: _Data) -> list[str]:
    if data.offset_sd is None:
        return []
    return [f"offset_{j + 1}" for j in np.flatnonzero(data.offset_sd > 0)]


def _offsets(v: dict, data: _Data) -> tuple[np.ndarray | float, np.ndarray | None]:
    """Per-cell strain offsets (n_cells,) and their prior residuals (offset / sd), or 0 and
    None without offsets."""
    if data.offset_sd is None:
        return 0.0, None
    off = np.zeros(data.y.shape[1])
    cells = np.flatnonzero(data.offset_sd > 0)
    for j in cells:
        off[j] = v.get(f"offset_{j + 1}", 0.0)
    return off, off[cells] / data.offset_sd[cells]


def _chi2(data: _Data, start: dict) -> float:
    return float(np.sum(_residual(_params(start, data), data, *_COARSE) ** 2))


def _params(start: dict, data: _Data) -> lmfit.Parameters:
    # one-sided bounds only (besides beta's bistable range): lmfit maps a two-sided bound through
    # a sine, whose slope vanishes near the ends, so a wide two-sided range would freeze a value
    # lying near one end
    p = lmfit.Parameters()
    p.add("beta", value=float(np.clip(start["beta"], *_BETA_BOUNDS)), min=_BETA_BOUNDS[0],
          max=_BETA_BOUNDS[1])
    p.add("L", value=start["L"], min=0.0)
    p.add("tau_s", value=start["tau_s"], min=0.0)
    p.add("h", value=start["h"], min=0.0)
    p.add("jump", value=start["jump"])
    # unbounded: a touch before the record's first frame is possible (the clip started late)
    p.add("t_touch_s", value=start["t_touch_s"], vary=data.t_touch is None)
    for name in _offset_names(data):
        p.add(name, value=0.0)
    return p


def _fit(data: _Data, start: dict, rtol, atol, method, max_nfev, sigma_estimated):
    # a given sigma is the noise: the covariance is scaled afterwards only when chi-square says
    # sigma is too small (inflate_covariance), never down; an estimated one scales as lmfit does
    mini = lmfit.Minimizer(_residual, _params(start, data), fcn_args=(data, rtol, atol),
                           scale_covar=sigma_estimated)
    # finite-difference steps well above the ODE's own error (rtol), else the Jacobian is noise
    if method == "leastsq":
        return mini.minimize(method="leastsq", epsfcn=1e-9, max_nfev=max_nfev)
    return mini.minimize(method="least_squares", diff_step=3e-4, x_scale="jac",
                         max_nfev=max_nfev)


def _correlated_noise_covariance(fit, data: _Data, rtol, atol) -> Widened | None:
    """Replace the fit's covariance by one allowing for residuals correlated in time
    (``_stats.correlated_noise_covariance``, as the truss fit does; pooled over cells, the
    lags in fitted frames) and for errors of each cell's own, by the leave-one-cell-out
    jackknife's where larger (``Widened.extra``); None when nothing was replaced.

    Every cell carries errors of its own that last the whole record, which the chain's shared
    parameters cannot absorb and white or time-correlated noise models do not count:
    - lossy inter-coded video: on 10 fps lab-look strips (tests/tracking's lab_clip, six cells)
      at crf 23 and 28 the H.264 track minus a lossless track of the same frames has a per-cell
      offset and gain (0.5 to 1.8 % of the jump), delay (-0.7 to +4 frames) and bend of the
      snap's slow end, which put L 1.9 to 4 % high (a delay model fitted beside the chain moved
      L by under 0.3 %);
    - the tracker's own per-cell errors on lossless clips (a dot's background, its texture:
      0.4 to 0.9 % of the strain's magnitude), and real samples' cell-to-cell differences;
    - exact chain series plus white noise (12 cells, bar case) with a per-cell gain error of
      sd 1 %: L's truth at rms z 4.7 (3 of 8 within 2 stderr) with the white and time-correlated
      covariances, 1.25 with the jackknife; a per-cell delay of sd 0.3 s: rms z 3.7 to 4.3 ->
      0.8; without per-cell errors the jackknife leaves the stderr as they were (median factor
      1.00 over 10 seeds; tests/fitting/test_chain_fit.py).
    The clip itself measures what those errors do to the parameters: the spread of the fits
    that leave out one cell at a time (``_cell_jackknife``; a cluster-robust covariance summing
    each cell's scores came out barely above the white one: with 6 cells and 5 parameters the
    fit absorbs most of what any one cell does); each stderr is then the largest of the three
    estimates. On 12 H.264 encodes of four lab-look strips L's z went from -1.1..+3.9 to within
    2 stderr in 11 of 12; on five lossless lab-look tracks the worst |z| from 2.8 to 2.4.
    """
    time_index, cell = np.nonzero(data.mask)  # the residual's order: frame-major over cells
    n_data = time_index.size

    def jackknife(jac, resid):
        prior = jac[n_data:]
        return _cell_jackknife(jac[:n_data], resid[:n_data], cell, data.mask.shape[1],
                               prior.T @ prior)

    return correlated_noise_covariance(fit, lambda p: _residual(p, data, rtol, atol),
                                       time_index, cell,
                                       extra=jackknife if data.per_cell else None)


def _cell_jackknife(jac: np.ndarray, resid: np.ndarray, cell: np.ndarray, n: int,
                    prior_info: np.ndarray) -> np.ndarray | None:
    """Covariance (k, k) of the parameters from leaving out one cell at a time (linearised:
    one Gauss-Newton step from the fit without that cell's samples), or None when a cell
    cannot be left out. jac (m, k) and resid (m,) of the samples, ``cell`` (m,) their cell
    (0-based, ``n`` cells); ``prior_info`` (k, k) the information of the prior residuals."""
    info = jac.T @ jac + prior_info
    shifts = []
    for j in range(n):
        mine = cell == j
        if not mine.any():
            continue
        jj = jac[mine]
        try:
            shifts.append(np.linalg.solve(info - jj.T @ jj, jj.T @ resid[mine]))
        except np.linalg.LinAlgError:
            return None
    shifts = np.array(shifts)
    g = shifts.shape[0]
    if g < 3:
        return None
    dev = shifts - shifts.mean(axis=0)
    return dev.T @ dev * (g - 1) / g


def _acceptable(fit, sigma_estimated: bool) -> bool:
    """Chi-square consistent with the noise: within 5 sd of its expectation (10 if sigma was
    estimated, which is itself uncertain by a few per cent)."""
    nu = max(fit.nfree, 1)
    slack = 10.0 if sigma_estimated else 5.0
    return bool(fit.redchi <= 1.0 + slack * math.sqrt(2.0 / nu) + (0.05 if sigma_estimated else 0))


# ---------------------------------------------------------------------------------------------
# results


def _line_model(params, data: _Data, t):
    v = params.valuesdict()
    dist = np.abs(np.arange(data.y.shape[1]) - data.touched)
    arg = (t[:, None] - v["t0"] - dist[None, :] / v["v"]) / v["w"]
    return v["J"] / (1.0 + np.exp(-np.clip(arg, -60, 60)))


def _fit_line(data: _Data):
    """Constant-speed kink line: each cell a logistic step at t0 + |cell - touched| / v."""
    half = data.cross[1]
    p = lmfit.Parameters()
    p.add("J", value=data.jump)
    p.add("t0", value=float(half[data.touched]) if np.isfinite(half[data.touched])
          else float(np.nanmin(half)))
    p.add("v", value=data.speed, min=1e-6 * data.speed)
    p.add("w", value=max(data.width / data.speed / (2 * _ATANH_06), 1e-6), min=1e-9)
    t = data.t[data.idx]
    y = data.y[data.idx]

    def resid(params):
        return data.scaled(_line_model(params, data, t) - y)[data.mask]

    return lmfit.minimize(resid, p, method="leastsq"), resid


def _model_speed_fn(data: _Data, tau0: float, rtol, atol):
    """``speed(values)``: the model's steady kink speed in cells/s, fitting.kink on its
    half-jump crossing times (root-found by the solver) over the interior cells, NaN when it has
    none.  Cached on (beta, L, h): tau only rescales time and the jump does not enter."""
    n = data.y.shape[1]
    horizon = 2.0 * data.t[-1] / tau0
    cache: dict[tuple[float, float, float], np.ndarray | None] = {}

    def crossings(beta: float, L: float, h: float) -> np.ndarray | None:
        key = (beta, L, h)
        if key not in cache:
            u_down, _, u_up = roots(beta)
            sol = _solve(beta, L, h, n, data.touched, [0.0, horizon], rtol, atol,
                         level=u_up + _LEVELS[1] * (u_down - u_up))
            cache[key] = None if sol is None else sol.crossing_times
        return cache[key]

    def speed(v: dict) -> float:
        cross = crossings(v["beta"], v["L"], v["h"])
        if cross is None:
            return float("nan")
        kink = fit_kink(np.arange(n, dtype=float), cross * v["tau_s"], n_cells=n)
        return float("nan") if kink.speed_mm_s is None else float(kink.speed_mm_s)

    return speed


def _finish(result: ChainFitResult, data: _Data, fit, pitch_mm, rtol, atol, sigma_estimated):
    w = result.warnings
    n = data.y.shape[1]
    result.params = fit.params
    result.success = bool(fit.success)
    result.nfev = int(fit.nfev)
    result.redchi = float(fit.redchi)
    result.n_points = int(data.mask.sum())
    result.aic, result.bic = float(fit.aic), float(fit.bic)
    result.stderr_scale = inflate_covariance(fit, sigma_estimated=sigma_estimated)
    if result.stderr_scale is not None:
        w.append(f"reduced chi-square {fit.redchi:.3g} with the given sigma: the chain misses "
                 "features of the data or sigma is too small; stderr scaled up by "
                 f"{result.stderr_scale:.3g}")
    hac = _correlated_noise_covariance(fit, data, rtol, atol)
    if hac is not None and hac.extra is not None:
        result.stderr_per_cell = True
        # a jackknife variance over g cells scatters by sqrt(2 / (g - 1)) of itself: say so
        # only where the cells disagree beyond that (2 sd)
        g = int(np.count_nonzero(data.mask.any(axis=0)))
        if g > 1 and hac.extra**2 > 1.0 + 2.0 * math.sqrt(2.0 / (g - 1)):
            w.append(f"the cells disagree beyond their noise: stderr raised up to {hac.extra:.2g} "
                     "times, to the spread of the fits leaving out one cell at a time (each "
                     "cell's own tracking or codec error, or cells that differ)")
    if hac is not None and hac.reach is not None:
        result.stderr_lag_frames = hac.reach
        w.append(correlated_warning(hac.first, hac.reach, "fitted frames"))
    w.extend(fit_warnings(fit))
    acceptable = _acceptable(fit, sigma_estimated)
    if not acceptable and result.stderr_scale is None:
        w.append(f"reduced chi-square {fit.redchi:.3f}: the chain does not explain the data "
                 "to the noise level (or sigma is too small)")
    names = list(fit.var_names)
    covar = None if fit.covar is None else np.asarray(fit.covar)
    for i, a in enumerate(names):
        for b, c in (fit.params[a].correl or {}).items():
            if names.index(b) > i and a in _PARAM_NAMES[:4] + ("jump",) \
                    and b in _PARAM_NAMES[:4] + ("jump",):
                result.correlations[(a, b)] = float(c)
    v = fit.params.valuesdict()
    result.quantities = param_quantities(fit.params, _PARAM_NAMES[:4])
    result.quantities["g"] = quantity(*derived_stderr(_g, fit.params, covar, names))
    result.quantities.update(param_quantities(fit.params, ["t_touch_s"]))
    result.model_strain = chain_strain(
        data.t, beta=v["beta"], L=v["L"], tau_s=v["tau_s"], h=v["h"], g=_g(v), n_cells=n,
        touched_cell=data.touched + 1, t_touch_s=v["t_touch_s"], rtol=rtol, atol=atol)
    if data.offset_sd is not None:
        off, _ = _offsets(v, data)
        if result.model_strain is not None:
            result.model_strain = result.model_strain + off
        result.offsets = [param_quantities(fit.params, [f"offset_{j + 1}"])[f"offset_{j + 1}"]
                          if data.offset_sd[j] > 0 else quantity(0.0) for j in range(n)]
    model_speed = _model_speed_fn(data, v["tau_s"], rtol, atol)
    speed, stderr = derived_stderr(lambda p: pitch_mm * model_speed(p), fit.params, covar, names)
    if math.isfinite(speed):
        result.kink_speed_mm_s, result.kink_speed_stderr_mm_s = speed, stderr
    else:
        w.append("the fitted chain has no steady kink over the interior cells: no fitted speed")
    line, line_resid = _fit_line(data)
    result.line_aic, result.line_bic = float(line.aic), float(line.bic)
    result.line_redchi = float(line.redchi)
    result.preferred = "chain" if result.bic <= result.line_bic else "line"
    r = np.zeros(data.mask.shape)
    r[data.mask] = line_resid(line.params)
    per_cell = (r**2).sum(axis=0) / np.maximum(data.mask.sum(axis=0), 1)
    worst = int(np.argmax(per_cell)) + 1
    d_bic = result.line_bic - result.bic
    if result.preferred == "chain":
        result.explanation = (
            f"BIC favours the chain by {d_bic:.1f}: reduced chi-square {result.redchi:.3f} "
            f"against {result.line_redchi:.3f} for the constant-speed line, which misfits cell "
            f"{worst} most (chi-square per sample {per_cell[worst - 1]:.2f}); the chain has the "
            "creep before the first snap, the snap shape set by the coupling and the speed "
            "change at the touched cell and the free ends")
    elif acceptable:
        result.explanation = (
            f"BIC favours the constant-speed line by {-d_bic:.1f} (reduced chi-square "
            f"{result.line_redchi:.3f} against {result.redchi:.3f} for the chain): the data do "
            "not resolve what the chain adds, so its parameters are weakly constrained")
        w.append("the constant-speed kink line explains the data as well as the chain (BIC)")
    else:
        result.explanation = (
            f"BIC favours the constant-speed line by {-d_bic:.1f} (reduced chi-square "
            f"{result.line_redchi:.3f} against {result.redchi:.3f} for the chain): the chain "
            "misfits beyond the noise and the simpler line does better, so the chain does not "
            "describe these data")
        w.append("the chain does not describe these data (the constant-speed line fits better "
                 "by BIC and the chain misfits beyond the noise): no chain parameters reported")
        result.params, result.quantities, result.model_strain = None, {}, None
        result.offsets = []
        result.kink_speed_mm_s = result.kink_speed_stderr_mm_s = None
