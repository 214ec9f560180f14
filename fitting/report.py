"""Shared reporting for fits: {"value", "stderr"} dicts, fit warnings, derived stderr, text tables.

Every fit in this package reports its quantities as DESIGN section 5 asks (`{"value": v,
"stderr": s}`, None where it cannot be estimated) and warns about what a referee would flag:
a correlation above 0.99 (the parameters are not separately determined), a parameter at a bound
(its stderr is meaningless), a covariance that could not be estimated, a fit that did not
converge.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping

import lmfit
import numpy as np

CORRELATION_LIMIT = 0.99
# A parameter within this fraction of its bounded range (or of its magnitude, for a one-sided
# bound) from a bound counts as sitting at that bound.
BOUND_TOLERANCE = 1e-3


def _finite_or_none(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def quantity(value: float | None, stderr: float | None = None) -> dict[str, float | None]:
    """`{"value": v, "stderr": s}` with NaN, inf and a missing value turned into None."""
    v = _finite_or_none(value)
    return {"value": v, "stderr": _finite_or_none(stderr) if v is not None else None}


def param_quantities(
    params: lmfit.Parameters, names: Iterable[str] | None = None
) -> dict[str, dict[str, float | None]]:
    """`quantity` of each named lmfit parameter (all when `names` is None); a fixed parameter
    has stderr None."""
    names = list(params) if names is None else list(names)
    out = {}
    for name in names:
        p = params[name]
        out[name] = quantity(p.value, p.stderr if p.vary else None)
    return out


def at_bound(param: lmfit.Parameter, tolerance: float = BOUND_TOLERANCE) -> str | None:
    """'lower' or 'upper' when a varied parameter sits at that bound, else None."""
    if not param.vary or param.value is None:
        return None
    lo, hi = param.min, param.max
    span = hi - lo if np.isfinite(lo) and np.isfinite(hi) else None
    for side, bound in (("lower", lo), ("upper", hi)):
        if not np.isfinite(bound):
            continue
        scale = span if span is not None else max(abs(bound), abs(param.value), 1e-300)
        if abs(param.value - bound) <= tolerance * scale:
            return side
    return None


def fit_warnings(
    result: lmfit.minimizer.MinimizerResult,
    *,
    correlation_limit: float = CORRELATION_LIMIT,
    names: Mapping[str, str] | None = None,
) -> list[str]:
    """Warnings for an lmfit result: no convergence, covariance not estimated, parameters at a
    bound, pairs of parameters correlated beyond `correlation_limit`. `names` maps parameter
    names to the labels used in the messages (default: the names themselves)."""
    label = (lambda n: names.get(n, n)) if names else (lambda n: n)
    warnings: list[str] = []
    if not result.success:
        warnings.append(f"fit did not converge: {result.message}")
    params = result.params
    varied = [n for n in params if params[n].vary]
    for n in varied:
        side = at_bound(params[n])
        if side is not None:
            warnings.append(
                f"{label(n)} = {params[n].value:.6g} sits at its {side} bound; its stderr is "
                "not meaningful"
            )
    if not getattr(result, "errorbars", False) and varied:
        warnings.append("covariance could not be estimated: stderr unavailable")
        return warnings
    high = []
    for (a, b), c in correlations(params).items():
        if abs(c) > correlation_limit:
            high.append((abs(c), f"corr({label(a)}, {label(b)}) = {c:+.4f}"))
    if high:
        high.sort(reverse=True)
        warnings.append(
            f"correlations above {correlation_limit:g} (these parameters are not separately "
            "determined by the data): " + ", ".join(text for _, text in high)
        )
    return warnings


def correlations(params: lmfit.Parameters) -> dict[tuple[str, str], float]:
    """Each pair of varied parameters (names sorted) with its finite correlation coefficient."""
    out: dict[tuple[str, str], float] = {}
    for n, p in params.items():
        if not p.vary:
            continue
        for m, c in (p.correl or {}).items():
            if c is not None and np.isfinite(c):
                out[tuple(sorted((n, m)))] = float(c)
    return out


def derived_stderr(
    func: Callable[[Mapping[str, float]], float],
    params: lmfit.Parameters,
    covar: np.ndarray | None,
    var_names: list[str],
) -> tuple[float, float | None]:
    """Value and delta-method stderr of `func(values)` (values: name -> float of `params`).

    `covar` is lmfit's covariance of `var_names`; central differences with steps of 1e-4 of
    each parameter's stderr (or of its magnitude when stderr is unknown) give the gradient.
    """
    values = {n: float(p.value) for n, p in params.items()}
    f0 = float(func(values))
    if covar is None or not np.all(np.isfinite(covar)) or not math.isfinite(f0):
        return f0, None
    grad = np.zeros(len(var_names))
    for i, n in enumerate(var_names):
        sd = math.sqrt(max(covar[i, i], 0.0))
        h = 1e-4 * sd if sd > 0 else 1e-6 * max(abs(values[n]), 1e-8)
        # keep the steps inside the bounds (the model may be undefined beyond them)
        hi = min(values[n] + h, params[n].max)
        lo = max(values[n] - h, params[n].min)
        if not hi > lo:
            return f0, None
        try:
            f_hi = float(func(dict(values, **{n: hi})))
            f_lo = float(func(dict(values, **{n: lo})))
        except (ValueError, ArithmeticError):
            return f0, None
        grad[i] = (f_hi - f_lo) / (hi - lo)
    if not np.all(np.isfinite(grad)):
        return f0, None
    var = float(grad @ covar @ grad)
    return f0, math.sqrt(var) if var >= 0 else None


def information_criteria(chi2: float, n_data: int, n_params: int) -> tuple[float, float]:
    """(AIC, BIC) in lmfit's convention: n ln(chi2 / n) + 2k and n ln(chi2 / n) + k ln n."""
    n = max(int(n_data), 1)
    base = n * math.log(max(chi2, 1e-300) / n)
    return base + 2.0 * n_params, base + math.log(n) * n_params


def format_value(value: float | None, stderr: float | None) -> str:
    """'v +/- s (r %)' with the stderr's relative size; 'n/a' parts where unknown."""
    if value is None:
        return "n/a"
    if stderr is None:
        return f"{value:.6g} +/- n/a"
    rel = f" ({100 * abs(stderr / value):.2g} %)" if value != 0 else ""
    return f"{value:.6g} +/- {stderr:.2g}{rel}"


def format_report(
    title: str,
    sections: Mapping[str, Mapping[str, dict[str, float | None] | float | int | str | None]],
    warnings: Iterable[str],
) -> str:
    """A plain-text report: the title, one block per section (`{"value", "stderr"}` dicts or
    plain entries), then the warnings."""
    lines = [title, "=" * len(title)]
    for head, entries in sections.items():
        if not entries:
            continue
        lines.append(f"[{head}]")
        width = max(len(k) for k in entries)
        for key, entry in entries.items():
            if isinstance(entry, dict):
                text = format_value(entry.get("value"), entry.get("stderr"))
            elif isinstance(entry, float):
                text = f"{entry:.6g}"
            else:
                text = "n/a" if entry is None else str(entry)
            lines.append(f"  {key:<{width}}  {text}")
    warnings = list(warnings)
    lines.append("[warnings]" if warnings else "[warnings] none")
    lines.extend(f"  - {w}" for w in warnings)
    return "\n".join(lines)


def inflate_covariance(
    result: lmfit.minimizer.MinimizerResult, *, sigma_estimated: bool, dof: int | None = None
) -> float | None:
    """Scale `result`'s covariance and stderr by the reduced chi-square when a *given* sigma is
    too small for the residuals: reduced chi-square above 1 + 3 sqrt(2 / dof), three standard
    deviations of its expectation (dof: degrees of freedom, default the result's nfree).

    The fit must have run with ``scale_covar=False`` when sigma was given (lmfit's default
    scales always, also down when the reduced chi-square is below 1, which would shrink an
    honest stderr). Returns the factor sqrt(redchi) applied to the stderr, or None when
    nothing was scaled (sigma estimated, chi-square consistent with the noise, or no
    covariance). The caller says so in its warnings.
    """
    if sigma_estimated or result.redchi is None or not math.isfinite(result.redchi):
        return None
    nu = max(int(result.nfree if dof is None else dof), 1)
    if not result.redchi > 1.0 + 3.0 * math.sqrt(2.0 / nu):
        return None
    if not getattr(result, "errorbars", False) or result.covar is None:
        return None
    result.covar = np.asarray(result.covar) * result.redchi
    factor = math.sqrt(result.redchi)
    for name in result.var_names:
        p = result.params[name]
        if p.stderr is not None:
            p.stderr *= factor
    return factor
