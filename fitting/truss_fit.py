"""Fit of a unit cell's snap to the 0D viscoelastic truss (DESIGN.md sections 2 and 5).

The observed series (psi in degrees, or a strain) is an affine image of the truss coordinate,
`y(t) = A + B U(t / tau_s)`, with `U` the closed-form trajectory from `U(0) = u_mid - delta`
(`models.truss.snap_trajectory`): a creep away from the unstable root at the escape rate
`f'(u_mid) / tau`, the snap, and the relaxation into `u_down` at the rate `|f'(u_down)| / tau`.
Parameters: `beta` (bounded to the bistable range), `tau_s`, `log10_delta` (delta can be 1e-4 or
far less), `A`, `B`.

beta enters a single snap only through its shape, the ratio of the escape to the relaxation
rate, so with A and B free it is weakly identified (about 20 % at 1 % noise, corr(beta, B) near
-1). The well-determined quantities (jump, escape and relaxation rates, onset) are reported
beside it; A or B can be fixed from a calibration, and several trajectories (pairs, repeats)
can be fitted jointly with a shared beta and tau (`fit_truss_joint`).

A logistic step is fitted too: the truss must beat it by AIC on a real snap. When it does not,
or no crossing between two plateaus is detected, or the jump is not significant, the result says
"no bistable snap" and reports no beta, tau or delta (never a made-up number).
"""

from __future__ import annotations

import math
import warnings as _warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import lmfit
import numpy as np
from scipy import optimize

from models.truss import BETA_MAX, reaction_prime, roots, snap_crossing_time, snap_trajectory

from ._stats import (
    correlated_noise_covariance,
    correlated_warning,
    nan_moving_mean,
    noise_sigma,
)
from .events import detect_snap
from .report import (
    correlations,
    derived_stderr,
    fit_warnings,
    format_report,
    inflate_covariance,
    information_criteria,
    param_quantities,
    quantity,
)

BETA_MIN = 1e-5
_BETA_UPPER = BETA_MAX * (1.0 - 1e-7)
LOG10_DELTA_MIN = -15.0
LOG10_DELTA_MAX = math.log10(4.0)  # below u_mid - u_down (>= 4.5) for every bistable beta
_BETA_GRID = (0.003, 0.01, 0.02, 0.035, 0.05, 0.07, 0.09, 0.11, 0.125, 0.137, 0.144, 0.147)
_MIN_SAMPLES = 12
_JUMP_SIGNIFICANCE = 5.0  # the jump must exceed this many of its stderr to count as a snap
_SHARED = ("beta", "tau_s")
# Well-posed fits converge in 150 to 300 evaluations; a degenerate one (beta at a bound, no
# snap) would wander for thousands.
_MAX_NFEV = 1000
_REPORT_CORRELATIONS = 8
_PER_SERIES = ("log10_delta", "A", "B")


def _rates(beta: float) -> tuple[float, float]:
    """Dimensionless (escape, relaxation) rates f'(u_mid) and |f'(u_down)|."""
    u_down, u_mid, _ = roots(beta)
    return float(reaction_prime(u_mid, beta)), float(-reaction_prime(u_down, beta))


def truss_curve(
    t_s: np.ndarray, beta: float, tau_s: float, log10_delta: float, A: float, B: float
) -> np.ndarray:
    """Model series `A + B U(t / tau_s)`, U from `u_mid - 10**log10_delta` (times < 0 as 0)."""
    t_bar = np.clip(np.asarray(t_s, dtype=float), 0.0, None) / tau_s
    return A + B * snap_trajectory(t_bar, beta, 10.0**log10_delta)


def logistic_curve(
    t_s: np.ndarray, y0: float, jump: float, t_mid: float, width: float
) -> np.ndarray:
    """The alternative model: a logistic step `y0 + jump / (1 + exp(-(t - t_mid) / width))`."""
    x = (np.asarray(t_s, dtype=float) - t_mid) / width
    return y0 + jump * 0.5 * (1.0 + np.tanh(0.5 * x))


@dataclass
class _Series:
    t: np.ndarray  # finite samples only
    y: np.ndarray
    sigma: np.ndarray
    n_total: int


@dataclass
class _DataStart:
    """What the data say before any model: plateaus, crossing, rates."""

    y0: float
    y1: float
    t_mid: float
    slope: float
    escape_rate: float | None  # 1/s
    relax_rate: float | None
    crossed: bool
    message: str
    jump_stderr: float  # of y1 - y0 from the plateau medians


def _prepare(t_s, y, sigma) -> _Series:
    t = np.asarray(t_s, dtype=float)
    yy = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != yy.shape:
        raise ValueError(f"t_s and y must be 1-D of equal length, got {t.shape} and {yy.shape}")
    if sigma is None:
        s = np.full(t.shape, np.nan)
    else:
        s = np.broadcast_to(np.asarray(sigma, dtype=float), t.shape)
    ok = np.isfinite(t) & np.isfinite(yy)
    if sigma is not None:
        ok &= np.isfinite(s) & (s > 0)
    order = np.argsort(t[ok], kind="stable")
    return _Series(t[ok][order], yy[ok][order], np.array(s[ok][order], dtype=float), t.size)


def _log_rate(t: np.ndarray, e: np.ndarray, lo: float, hi: float) -> float | None:
    """Slope of ln(e) against t over the samples with lo < e < hi (None with < 4 samples)."""
    sel = np.isfinite(e) & (e > lo) & (e < hi)
    if np.count_nonzero(sel) < 4:
        return None
    slope = np.polyfit(t[sel], np.log(e[sel]), 1)[0]
    return float(slope) if np.isfinite(slope) else None


def _data_start(s: _Series, sigma: float) -> _DataStart:
    n = s.t.size
    k = max(5, n // 20)
    y0, y1 = float(np.median(s.y[:k])), float(np.median(s.y[-k:]))
    # the median of k Gaussian samples has stderr 1.25 sigma / sqrt(k)
    jump_se = 1.2533 * sigma * math.sqrt(2.0 / k)
    level = 0.5 * (y0 + y1)
    ev = detect_snap(s.t, s.y, level=level, sigma=sigma)
    width = max(7, (n // 60) | 1)
    y_s = nan_moving_mean(s.y, width)
    if not ev.snapped or (y1 - y0) == 0:
        # No crossing: a step in the middle as a placeholder start for the model comparison.
        t_mid = float(0.5 * (s.t[0] + s.t[-1]))
        span = float(s.t[-1] - s.t[0]) or 1.0
        return _DataStart(y0, y1, t_mid, (y1 - y0) / span, None, None, False,
                          f"no crossing between the plateaus: {ev.message}", jump_se)
    jump = y1 - y0
    sign = math.copysign(1.0, jump)
    t_mid = ev.t_snap
    slope = ev.slope if np.isfinite(ev.slope) else jump / (s.t[-1] - s.t[0])
    noise = max(4.0 * sigma / math.sqrt(width), 0.02 * abs(jump))
    pre, post = s.t < t_mid, s.t > t_mid
    esc = _log_rate(s.t[pre], sign * (y_s[pre] - y0), noise, 0.2 * abs(jump))
    rel = _log_rate(s.t[post], sign * (y1 - y_s[post]), noise, 0.2 * abs(jump))
    return _DataStart(
        y0, y1, t_mid, slope,
        esc if esc is not None and esc > 0 else None,
        -rel if rel is not None and rel < 0 else None,
        True, "ok", jump_se,
    )


def _beta_from_ratio(ratio: float) -> float | None:
    """beta whose escape/relaxation rate ratio is `ratio` (the ratio falls from 1/2 to 0)."""
    def g(b: float) -> float:
        e, r = _rates(b)
        return e / r - ratio

    lo, hi = BETA_MIN, _BETA_UPPER
    if not (g(lo) > 0 > g(hi)):
        return None
    return float(optimize.brentq(g, lo, hi, xtol=1e-8))


def _betas_from_gap(gap: float) -> list[float]:
    """Every beta whose u_down - u_mid is `gap` (< 0). u_mid - u_down falls from infinity at
    beta -> 0 to a minimum of 4.404 near beta = 0.140 and rises again to 4.5 at 4/27, so a
    calibrated jump gives up to two betas (and pins beta poorly near the minimum)."""
    def g(b: float) -> float:
        u_down, u_mid, _ = roots(b)
        return (u_mid - u_down) + gap

    b_min = optimize.minimize_scalar(g, bounds=(0.1, _BETA_UPPER), method="bounded").x
    out = []
    for lo, hi in ((BETA_MIN, b_min), (b_min, _BETA_UPPER)):
        if g(lo) * g(hi) < 0:
            out.append(float(optimize.brentq(g, lo, hi, xtol=1e-10)))
    return out or [float(b_min)]


def _log10_delta_for_onset(beta: float, t_mid_bar: float) -> float:
    """log10 delta whose snap reaches halfway between u_mid and u_down at t_mid_bar."""
    u_down, u_mid, _ = roots(beta)
    half = 0.5 * (u_mid + u_down)

    def g(ld: float) -> float:
        return snap_crossing_time(beta, 10.0**ld, half) - t_mid_bar

    lo, hi = LOG10_DELTA_MIN, LOG10_DELTA_MAX - 1e-6
    g_lo, g_hi = g(lo), g(hi)
    if g_hi >= 0:
        return hi
    if g_lo <= 0:
        return lo
    return float(optimize.brentq(g, lo, hi, xtol=1e-6))


def _starts_for_beta(beta: float, d: _DataStart, tau: float, fix: Mapping[str, float]) -> dict:
    u_down, u_mid, _ = roots(beta)
    B = fix.get("B", (d.y1 - d.y0) / (u_down - u_mid))
    A = fix.get("A", d.y0 - B * u_mid)
    return dict(beta=beta, tau_s=tau, A=A, B=B,
                log10_delta=_log10_delta_for_onset(beta, d.t_mid / tau))


def _tau_candidates(beta: float, d: _DataStart) -> list[float]:
    e, r = _rates(beta)
    out = []
    if d.escape_rate:
        out.append(e / d.escape_rate)
    if d.relax_rate:
        out.append(r / d.relax_rate)
    if not out:
        # From the slope at the crossing: |dU/dt_bar| there is of order max |f| on the path.
        u_down, u_mid, _ = roots(beta)
        uu = np.linspace(u_down, u_mid, 64)
        fmax = float(np.max(np.abs(uu - beta * uu**3 - 1.0)))
        jump_u = abs(u_down - u_mid)
        rate = abs(d.slope) / max(abs(d.y1 - d.y0), 1e-300) * jump_u
        out.append(fmax / rate if rate > 0 else 1.0)
    return out


def _quiet_start(s: _Series, d: _DataStart, sigma: float, fix: Mapping[str, float]) -> dict:
    """Start for data without a crossing: the truss creeping at its start level for the whole
    window (the snap due long after the last sample), i.e. the truss's own account of "nothing
    happened here"; the fit then has nothing to gain from a snap it cannot see."""
    beta = fix.get("beta", 0.05)
    u_down, u_mid, _ = roots(beta)
    span = float(s.t[-1] - s.t[0]) or 1.0
    size = max(abs(d.y1 - d.y0), 6.0 * sigma)
    B = fix.get("B", math.copysign(size, d.y1 - d.y0 or 1.0) / (u_down - u_mid))
    return dict(beta=beta, tau_s=fix.get("tau_s", span / 5.0),
                log10_delta=fix.get("log10_delta", LOG10_DELTA_MIN + 1.0),
                A=fix.get("A", float(np.median(s.y)) - B * u_mid), B=B)


def _best_start(s: _Series, d: _DataStart, fix: Mapping[str, float]) -> dict | None:
    """Starting values: beta from the measured rate ratio plus a grid over the bistable range,
    each completed from the plateaus, rates and crossing time; the best chi-square wins."""
    beta_ratio = None
    if d.escape_rate and d.relax_rate:
        beta_ratio = _beta_from_ratio(d.escape_rate / d.relax_rate)
    betas = list(_BETA_GRID) + ([beta_ratio] if beta_ratio else [])
    if "B" in fix:
        # A calibrated gain turns the jump into u_down - u_mid, which fixes beta.
        betas += _betas_from_gap((d.y1 - d.y0) / fix["B"])
    if "beta" in fix:
        betas = [fix["beta"]]
    best, best_chi2 = None, math.inf
    for b in betas:
        for tau in ([fix["tau_s"]] if "tau_s" in fix else _tau_candidates(b, d)):
            if not (np.isfinite(tau) and tau > 0):
                continue
            p = _starts_for_beta(b, d, tau, fix)
            if "log10_delta" in fix:
                p["log10_delta"] = fix["log10_delta"]
            r = (truss_curve(s.t, **p) - s.y) / s.sigma
            chi2 = float(r @ r)
            if np.isfinite(chi2) and chi2 < best_chi2:
                best, best_chi2 = p, chi2
    return best


def _normalise_fix(fix: Mapping[str, float] | None) -> dict[str, float]:
    out = {}
    for key, value in (fix or {}).items():
        if key == "delta":
            out["log10_delta"] = math.log10(float(value))
        elif key in ("beta", "tau_s", "log10_delta", "A", "B"):
            out[key] = float(value)
        else:
            raise ValueError(
                f"fix: unknown parameter {key!r} (known: beta, tau_s, delta, log10_delta, A, B)"
            )
    if "beta" in out and not (0.0 < out["beta"] < BETA_MAX):
        raise ValueError(f"fix: beta = {out['beta']} is outside the bistable range (0, 4/27)")
    return out


def _suffix(i: int, n: int) -> str:
    return "" if n == 1 else f"_{i + 1}"


def _make_params(starts: list[dict], fixes: list[dict], shared_fix: dict) -> lmfit.Parameters:
    n = len(starts)
    p = lmfit.Parameters()
    beta0 = float(np.median([s["beta"] for s in starts]))
    tau0 = float(np.exp(np.median([math.log(s["tau_s"]) for s in starts])))
    beta0 = shared_fix.get("beta", min(max(beta0, 2 * BETA_MIN), 0.999 * _BETA_UPPER))
    p.add("beta", value=beta0, min=BETA_MIN, max=_BETA_UPPER, vary="beta" not in shared_fix)
    p.add("tau_s", value=shared_fix.get("tau_s", tau0), min=1e-9, vary="tau_s" not in shared_fix)
    for i, (st, fx) in enumerate(zip(starts, fixes, strict=True)):
        sfx = _suffix(i, n)
        ld = min(max(st["log10_delta"], LOG10_DELTA_MIN + 1e-3), LOG10_DELTA_MAX - 1e-3)
        p.add("log10_delta" + sfx, value=fx.get("log10_delta", ld), min=LOG10_DELTA_MIN,
              max=LOG10_DELTA_MAX, vary="log10_delta" not in fx)
        p.add("A" + sfx, value=fx.get("A", st["A"]), vary="A" not in fx)
        p.add("B" + sfx, value=fx.get("B", st["B"]), vary="B" not in fx)
    return p


def _series_params(values: Mapping[str, float], i: int, n: int) -> dict:
    sfx = _suffix(i, n)
    return dict(beta=values["beta"], tau_s=values["tau_s"],
                log10_delta=values["log10_delta" + sfx], A=values["A" + sfx], B=values["B" + sfx])


def _derived_funcs(i: int, n: int) -> dict:
    """Well-determined quantities of series i as functions of the parameter values."""

    def sp(v):
        return _series_params(v, i, n)

    def jump(v):
        p = sp(v)
        u_down, u_mid, _ = roots(p["beta"])
        return p["B"] * (u_down - u_mid)

    def onset(v):
        p = sp(v)
        u_down, u_mid, _ = roots(p["beta"])
        t_bar = snap_crossing_time(p["beta"], 10.0 ** p["log10_delta"], 0.5 * (u_mid + u_down))
        return p["tau_s"] * t_bar

    def level(which):
        def f(v):
            p = sp(v)
            u_down, u_mid, _ = roots(p["beta"])
            return p["A"] + p["B"] * (u_mid if which == 0 else u_down)
        return f

    return {
        "jump": jump,
        "escape_rate_per_s": lambda v: _rates(v["beta"])[0] / v["tau_s"],
        "relaxation_rate_per_s": lambda v: _rates(v["beta"])[1] / v["tau_s"],
        "onset_s": onset,
        "start_level": level(0),
        "end_level": level(1),
        "delta": lambda v: 10.0 ** sp(v)["log10_delta"],
    }


@dataclass
class TrussFitResult:
    """Result of `fit_truss` / `fit_truss_joint`.

    `params`: lmfit Parameters (beta, tau_s, log10_delta, A, B; per-series names carry a suffix
    _1, _2, ... in a joint fit), None when nothing could be fitted. `snap`: True when the data
    show a bistable snap that the truss explains better than a logistic step; otherwise
    `values()` holds None and `verdict` says why. `derived_series`: per series, the
    well-determined quantities (jump in series units, escape and relaxation rates in 1/s,
    onset_s = time halfway through the snap, start and end levels, delta) as
    {"value","stderr"}; `derived` is the first series' (a single fit's). Times in s.
    """

    params: lmfit.Parameters | None
    snap: bool
    verdict: str
    n_series: int
    n_data: int
    n_varys: int
    chi2: float | None
    chi2_red: float | None
    aic: float | None
    bic: float | None
    logistic_aic: float | None
    logistic_bic: float | None
    sigma: list[float]
    sigma_estimated: bool
    correlations: dict[tuple[str, str], float] = field(default_factory=dict)
    derived_series: list[dict[str, dict]] = field(default_factory=list)
    start: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    result: lmfit.minimizer.MinimizerResult | None = None
    logistic: list[lmfit.Parameters] = field(default_factory=list)

    @property
    def derived(self) -> dict[str, dict]:
        """The first (in a single fit the only) series' derived quantities."""
        return self.derived_series[0] if self.derived_series else {}

    def values(self) -> dict[str, dict[str, float | None]]:
        """fit.json's "truss" quantities beta, tau_s, delta (first series' delta in a joint fit)
        as {"value","stderr"}; all None when there is no bistable snap."""
        if not self.snap or self.params is None:
            return {k: quantity(None) for k in ("beta", "tau_s", "delta")}
        out = param_quantities(self.params, ["beta", "tau_s"])
        out["delta"] = dict(self.derived["delta"])
        return out

    def model(self, t_s: np.ndarray, series: int = 0) -> np.ndarray:
        """The fitted truss curve of one series at times t_s (s)."""
        if self.params is None:
            return np.full(np.shape(t_s), np.nan)
        v = {k: p.value for k, p in self.params.items()}
        return truss_curve(t_s, **_series_params(v, series, self.n_series))

    def report(self) -> str:
        """Readable report: parameters, derived quantities, fit statistics, model comparison."""
        sections: dict[str, dict] = {}
        if self.params is not None:
            sections["parameters"] = param_quantities(self.params)
            for i, d in enumerate(self.derived_series):
                sections[f"derived{_suffix(i, self.n_series) or ''}"] = d
        sections["fit"] = {
            "verdict": self.verdict,
            "data points": self.n_data,
            "free parameters": self.n_varys,
            "noise sigma": ", ".join(f"{s:.4g}" for s in self.sigma)
            + (" (estimated from the data)" if self.sigma_estimated else " (given)"),
            "reduced chi-square": self.chi2_red,
            "AIC": self.aic,
            "BIC": self.bic,
            "AIC logistic step": self.logistic_aic,
            "BIC logistic step": self.logistic_bic,
        }
        strong = sorted(self.correlations.items(), key=lambda kv: -abs(kv[1]))
        strong = {f"corr({a}, {b})": c for (a, b), c in strong[:_REPORT_CORRELATIONS]
                  if abs(c) > 0.9}
        if strong:
            sections["strongest correlations"] = strong
        title = "Truss fit (0D viscoelastic truss)" + (
            f", {self.n_series} series, shared beta and tau" if self.n_series > 1 else ""
        )
        return format_report(title, sections, self.warnings)

    def __str__(self) -> str:
        return self.report()


def _no_fit(verdict: str, n_series: int, n_data: int, sigma: list[float], est: bool,
            warnings: list[str]) -> TrussFitResult:
    return TrussFitResult(
        params=None, snap=False, verdict=verdict, n_series=n_series, n_data=n_data, n_varys=0,
        chi2=None, chi2_red=None, aic=None, bic=None, logistic_aic=None, logistic_bic=None,
        sigma=sigma, sigma_estimated=est, warnings=warnings + [verdict],
    )


def _fit_logistic(s: _Series, d: _DataStart, method: str) -> tuple[lmfit.Parameters, float]:
    """Least-squares logistic step; returns (params, chi2)."""
    jump = d.y1 - d.y0
    width = abs(jump) / (4.0 * abs(d.slope)) if d.slope else 0.1 * (s.t[-1] - s.t[0])
    span = float(s.t[-1] - s.t[0]) or 1.0
    p = lmfit.Parameters()
    p.add("y0", value=d.y0)
    p.add("jump", value=jump)
    p.add("t_mid", value=d.t_mid, min=s.t[0] - span, max=s.t[-1] + span)
    p.add("width", value=min(max(width, 1e-6 * span), span), min=1e-9 * span, max=10 * span)

    def resid(q):
        v = q.valuesdict()
        return (logistic_curve(s.t, v["y0"], v["jump"], v["t_mid"], v["width"]) - s.y) / s.sigma

    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", RuntimeWarning)
        out = lmfit.minimize(resid, p, method=method)
    return out.params, float(np.sum(resid(out.params) ** 2))


def _fit(
    raw: Sequence[tuple], fixes: list[dict], shared_fix: dict, *, method: str, single: bool,
    max_nfev: int, correlated: bool,
) -> TrussFitResult:
    n_series = len(raw)
    warnings: list[str] = []
    series = [_prepare(*r) for r in raw]
    sig_est = False
    sigmas = []
    for i, s in enumerate(series):
        label = "" if single else f"series {i + 1}: "
        if s.t.size < _MIN_SAMPLES:
            return _no_fit(f"no bistable snap: {label}only {s.t.size} finite samples",
                           n_series, sum(x.t.size for x in series), [], False, warnings)
        if not np.all(np.isfinite(s.sigma)):
            sig = noise_sigma(s.y)
            if not (np.isfinite(sig) and sig > 0):
                sig = max(1e-12, 1e-9 * float(np.ptp(s.y)) or 1e-12)
            s.sigma = np.full(s.t.size, sig)
            sig_est = True
        if s.n_total > s.t.size:
            warnings.append(f"{label}{s.n_total - s.t.size} missing samples (NaN) left out")
        sigmas.append(float(np.median(s.sigma)))
    n_data = sum(s.t.size for s in series)
    data = [_data_start(s, sigmas[i]) for i, s in enumerate(series)]
    starts = []
    for i, (s, d) in enumerate(zip(series, data, strict=True)):
        fx = {**shared_fix, **fixes[i]}
        st = _best_start(s, d, fx) if d.crossed else _quiet_start(s, d, sigmas[i], fx)
        if st is None:
            return _no_fit("no bistable snap: no usable starting values", n_series, n_data,
                           sigmas, sig_est, warnings)
        starts.append(st)
    params = _make_params(starts, fixes, shared_fix)
    start_values = {k: p.value for k, p in params.items()}

    def resid(p: lmfit.Parameters) -> np.ndarray:
        v = p.valuesdict()
        parts = [
            (truss_curve(s.t, **_series_params(v, i, n_series)) - s.y) / s.sigma
            for i, s in enumerate(series)
        ]
        r = np.concatenate(parts)
        return np.where(np.isfinite(r), r, 1e6)

    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", RuntimeWarning)
        out = lmfit.minimize(resid, params, method=method, scale_covar=sig_est,
                             max_nfev=max_nfev)
    chi2 = float(np.sum(resid(out.params) ** 2))
    k = int(out.nvarys)
    dof = max(n_data - k, 1)
    # a given sigma too small for these residuals (or a feature the model misses): stderr
    # scaled up by sqrt(reduced chi-square) rather than reported too small
    inflated = inflate_covariance(out, sigma_estimated=sig_est, dof=dof)
    # a video's per-frame errors are not independent (H.264 keeps them for tens of frames:
    # lag-one autocorrelation 0.7 to 0.8 on rendered cells at crf 23, where the white-noise
    # stderr put beta's truth at 3 to 7 stderr)
    hac = None
    if correlated:
        hac = correlated_noise_covariance(
            out, resid, np.concatenate([np.arange(s.t.size) for s in series]),
            np.concatenate([np.full(s.t.size, i) for i, s in enumerate(series)]))
    aic, bic = information_criteria(chi2, n_data, k)
    logistic, l_chi2 = [], 0.0
    for s, d in zip(series, data, strict=True):
        lp, c2 = _fit_logistic(s, d, method)
        logistic.append(lp)
        l_chi2 += c2
    l_aic, l_bic = information_criteria(l_chi2, n_data, 4 * n_series)
    warnings += fit_warnings(out)
    corr = correlations(out.params)
    derived = []
    covar = out.covar if getattr(out, "errorbars", False) else None
    for i in range(n_series):
        entry = {}
        for name, func in _derived_funcs(i, n_series).items():
            v, e = derived_stderr(func, out.params, covar, list(out.var_names))
            entry[name] = quantity(v, e)
        derived.append(entry)

    reasons = []
    for i, d in enumerate(data):
        label = "" if single else f"series {i + 1}: "
        if not d.crossed:
            reasons.append(f"{label}{d.message}")
        jump = d.y1 - d.y0
        if abs(jump) < _JUMP_SIGNIFICANCE * d.jump_stderr:
            reasons.append(f"{label}the change from start to end, {jump:.3g}, is below "
                           f"{_JUMP_SIGNIFICANCE:g} stderr ({d.jump_stderr:.2g})")
    if not aic < l_aic:
        reasons.append(f"a logistic step explains the data as well (AIC {l_aic:.1f} against "
                       f"{aic:.1f} for the truss)")
    snap = not reasons
    verdict = "bistable snap" if snap else "no bistable snap: " + "; ".join(reasons)
    if not snap:
        warnings.append(verdict + " (beta, tau and delta not reported)")
    elif out.params["beta"].vary and out.params["beta"].stderr:
        rel = out.params["beta"].stderr / out.params["beta"].value
        if rel > 0.3:
            warnings.append(
                f"beta is weakly determined ({100 * rel:.0f} % stderr): a single snap pins beta "
                "only through the ratio of escape to relaxation rate; fix A or B from a "
                "calibration or fit several trajectories jointly"
            )
    if inflated is not None:
        warnings.append(f"reduced chi-square {out.redchi:.3g} with the given sigma: the model "
                        "misses features of the data or sigma is too small; stderr scaled up "
                        f"by {inflated:.3g}")
    if hac is not None:
        warnings.append(correlated_warning(hac.first, hac.reach, "samples"))
    return TrussFitResult(
        params=out.params, snap=snap, verdict=verdict, n_series=n_series, n_data=n_data,
        n_varys=k, chi2=chi2, chi2_red=float(out.redchi), aic=aic, bic=bic,
        logistic_aic=l_aic, logistic_bic=l_bic, sigma=sigmas, sigma_estimated=sig_est,
        correlations=corr, derived_series=derived, start=start_values, warnings=warnings,
        result=out, logistic=logistic,
    )


def fit_truss(
    t_s: np.ndarray,
    y: np.ndarray,
    *,
    sigma: float | np.ndarray | None = None,
    fix: Mapping[str, float] | None = None,
    method: str = "leastsq",
    max_nfev: int = _MAX_NFEV,
    correlated: bool = True,
) -> TrussFitResult:
    """Fit one snap, `y = A + B U(t_s / tau_s)` with `U(0) = u_mid - delta`.

    t_s: sample times (n,), s, from the start of the creep (times < 0 count as 0). y: the series
    (n,), psi in degrees or a strain; NaN samples are left out. sigma: its noise level (scalar
    or (n,)); estimated from second differences when omitted (the covariance is then scaled by
    the reduced chi-square). fix: parameters held at given values, e.g. {"B": 7.5} from a
    calibration (keys beta, tau_s, delta or log10_delta, A, B). method: an lmfit method;
    max_nfev: its budget of model evaluations (a fit that runs out is flagged in warnings).
    correlated: allow for noise correlated in time (video: compression, slow tracking errors),
    measured from the residuals' autocorrelation; False counts every sample as independent.
    Never raises on data: a series without a bistable snap gives `snap=False` and a verdict.
    """
    return fit_truss_joint([(t_s, y, sigma)], fix=fix, method=method, max_nfev=max_nfev,
                           correlated=correlated)


def fit_truss_joint(
    series: Sequence[tuple],
    *,
    fix: Sequence[Mapping[str, float] | None] | Mapping[str, float] | None = None,
    method: str = "leastsq",
    max_nfev: int = _MAX_NFEV,
    correlated: bool = True,
) -> TrussFitResult:
    """Joint fit of several snaps with a shared beta and tau_s (per series delta, A, B).

    series: sequence of (t_s, y) or (t_s, y, sigma) as in `fit_truss`. fix: one mapping for all
    series (beta and tau_s apply to the shared parameters) or one mapping (or None) per series
    for A, B, delta. Parameters of series i carry the suffix _i (1-based): log10_delta_1, A_1...
    correlated as in `fit_truss` (each series' residuals correlated within it, not across).
    """
    raw = [tuple(s) + (None,) * (3 - len(s)) for s in series]
    if not raw:
        raise ValueError("fit_truss_joint needs at least one series")
    if fix is None or isinstance(fix, Mapping):
        common = _normalise_fix(fix)
        shared = {k: v for k, v in common.items() if k in _SHARED}
        per = [{k: v for k, v in common.items() if k in _PER_SERIES} for _ in raw]
    else:
        if len(fix) != len(raw):
            raise ValueError(f"fix: {len(fix)} mappings for {len(raw)} series")
        per = [_normalise_fix(f) for f in fix]
        shared = {}
        for f in per:
            for k in _SHARED:
                if k in f:
                    shared[k] = f.pop(k)
    return _fit(raw, per, shared, method=method, single=len(raw) == 1, max_nfev=max_nfev,
                correlated=correlated)
