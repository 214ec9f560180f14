"""Front (kink) speeds of the chain: continuum, discrete, pinning and nucleation thresholds.

Continuum ``U_t = f(U) + U_XX``: the Nagumo front joining ``u_down`` and ``u_up`` runs into the up
region at ``c = 3 sqrt(beta/2) |u_mid|`` with the profile
``U = (u_up + u_down)/2 + (u_up - u_down)/2 tanh(xi / w)`` with
``w = 2 / ((u_up - u_down) sqrt(beta/2))``.

Discrete chain: the speed is measured on a long free-end chain from the snap times of cells far
from both ends. Propagation failure (pinning) is decided exactly, not from a slow simulation:
below ``L_c**2`` a stable stationary front exists (found by Newton continuation and bisection
on ``L**2``), and :func:`discrete_front_speed` returns speed 0 with ``pinned=True``; above it
the simulation runs as long as the slow stick-slip motion needs. The nucleation threshold of a
bias is found the same way, as the end of the branch of stable equilibria near the up state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import eigvalsh_tridiagonal, solve_banded

from models.chain import chain_jacobian, chain_rhs, simulate_chain
from models.truss import check_beta, roots

_NEWTON_TOL = 1e-12


def continuum_speed(beta: float) -> float:
    """Front speed of ``U_t = f(U) + U_XX``: ``3 sqrt(beta/2) |u_mid|`` (length per unit time)."""
    b = check_beta(beta)
    return 3.0 * math.sqrt(b / 2.0) * abs(roots(b)[1])


def continuum_width(beta: float) -> float:
    """Width ``w`` of the continuum tanh front, ``2 / ((u_up - u_down) sqrt(beta/2))``."""
    b = check_beta(beta)
    u_down, _, u_up = roots(b)
    return 2.0 / ((u_up - u_down) * math.sqrt(b / 2.0))


def continuum_profile(x: ArrayLike, beta: float, x0: float = 0.0) -> NDArray[np.float64]:
    """The continuum front ``U(x)`` centred at ``x0``: ``u_down`` for ``x << x0``, up beyond."""
    u_down, _, u_up = roots(beta)
    xi = (np.asarray(x, dtype=float) - x0) / continuum_width(beta)
    return 0.5 * (u_up + u_down) + 0.5 * (u_up - u_down) * np.tanh(xi)


def kink_speed_from_crossings(crossing_times: ArrayLike, cells: ArrayLike) -> float:
    """Least-squares slope of cell number against crossing time (cells per unit time).

    Positive for a kink running towards higher cell numbers. NaN times are left out; NaN when
    fewer than two crossings remain or all crossings coincide.
    """
    t = np.asarray(crossing_times, dtype=float)
    c = np.asarray(cells, dtype=float)
    if t.shape != c.shape:
        raise ValueError("kink_speed_from_crossings: crossing_times and cells differ in shape")
    ok = np.isfinite(t)
    t, c = t[ok], c[ok]
    if t.size < 2 or np.ptp(t) == 0.0:
        return float("nan")
    return float(_line_fit(t, c)[0])


def _line_fit(t: NDArray, c: NDArray) -> tuple[float, float]:
    """(slope, stderr of slope) of ``c`` against ``t``; stderr NaN with fewer than 3 points."""
    tm = t - t.mean()
    sxx = float(tm @ tm)
    slope = float(tm @ (c - c.mean())) / sxx
    if t.size < 3:
        return slope, float("nan")
    resid = c - c.mean() - slope * tm
    return slope, math.sqrt(float(resid @ resid) / (t.size - 2) / sxx)


@dataclass(frozen=True)
class FrontSpeed:
    """Steady speed of a discrete front, in cells per unit (dimensionless) time.

    ``speed`` is exactly 0.0 when ``pinned`` (propagation failure); NaN if the front did not cross
    the measuring window within ``max_time`` (``message`` says so). ``stderr`` is the
    regression's standard error (NaN when pinned). ``cells`` (1-based) and ``crossing_times`` are
    the window the speed was measured on.
    """

    speed: float
    pinned: bool
    stderr: float
    message: str
    n_cells: int = 0
    cells: NDArray[np.int_] = field(default_factory=lambda: np.zeros(0, dtype=int))
    crossing_times: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))


def launched_front(
    beta: float, L: float, *, n_cells: int | None = None, window: tuple[int, int] | None = None
) -> tuple[NDArray[np.float64], int, int]:
    """Start state of a front at the free left end of a long chain and its measuring window.

    Returns ``(u0, first, last)``: the first ``max(3, 2 w L)`` cells down, the rest up
    (``w L`` the front width in cells), and the 1-based window (inclusive), by default several
    front widths from the launch region and from the far end. ``n_cells`` defaults to
    ``80 + 16 w L`` so that the window is free of end effects.
    """
    width = continuum_width(beta) * L
    n = int(n_cells) if n_cells is not None else int(math.ceil(80 + 16 * width))
    launch = max(3, int(math.ceil(2 * width)))
    if window is None:
        margin = int(math.ceil(4 * width)) + 5
        first, last = launch + margin, n - margin
    else:
        first, last = int(window[0]), int(window[1])
    if not (launch < first < last <= n) or last - first < 2:
        raise ValueError(f"launched_front: window {first}..{last} does not fit {n} cells "
                         f"with a launch region of {launch} cells; give more n_cells")
    u_down, _, u_up = roots(beta)
    u0 = np.full(n, u_up)
    u0[:launch] = u_down
    return u0, first, last


def discrete_front_speed(
    beta: float,
    L: float,
    *,
    n_cells: int | None = None,
    window: tuple[int, int] | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    method: str | None = None,
    max_time: float | None = None,
) -> FrontSpeed:
    """Steady speed of a front in a long free-end chain (cells per unit time), away from its ends.

    The chain starts with its first cells in the down state and the rest up (a fully formed
    front at the left end, no bias) and the speed is the least-squares slope of cell number
    against the cells' crossing times of ``u_mid`` over ``window`` (1-based, inclusive; default
    the middle of the chain, several front widths from either end). For ``L**2`` at or below
    :func:`pinning_threshold` the front is pinned: speed 0.0, ``pinned=True``, no simulation.

    n_cells: default grows with the front width ``w L`` so the window is free of end effects.
    max_time: simulated-time budget (default generous: long enough for the slow stick-slip
    motion just above the threshold); if it runs out the speed is NaN and ``message`` says why.
    """
    b = check_beta(beta)
    L = float(L)
    if not L > 0.0 or not np.isfinite(L):
        raise ValueError(f"discrete_front_speed: L must be finite and > 0, got {L!r}")
    lc2 = pinning_threshold(b)
    if L * L <= lc2:
        return FrontSpeed(0.0, True, float("nan"),
                          f"pinned: L^2 = {L * L:.6g} <= L_c^2 = {lc2:.6g} (a stable stationary "
                          "front exists; propagation failure)")
    u, first, last = launched_front(b, L, n_cells=n_cells, window=window)
    n = u.size
    # Speed guess for the time budget: the continuum value, slowed by the square-root law
    # v ~ 0.4 sqrt(L^2 - L_c^2) near the threshold (the coefficient only sets the budget).
    v_guess = min(L * continuum_speed(b), 0.4 * math.sqrt(L * L - lc2))
    budget = max_time if max_time is not None else 20.0 * (last + 5) / v_guess + 100.0
    chunk = min(budget, 2.0 * (last + 5) / v_guess + 20.0)
    crossing = np.full(n, np.nan)
    t0 = 0.0
    while np.isnan(crossing[last - 1]) and t0 < budget:
        dt = min(chunk, budget - t0)
        sol = simulate_chain(b, L, n, [0.0, dt], h=0.0, touched=(), u0=u, rtol=rtol,
                             atol=atol, method=method)
        if not sol.success:
            return FrontSpeed(float("nan"), False, float("nan"),
                              f"integration failed: {sol.message}", n)
        new = np.isnan(crossing) & np.isfinite(sol.crossing_times)
        crossing[new] = sol.crossing_times[new] + t0
        u = sol.u[-1]
        t0 += dt
    cells = np.arange(first, last + 1)
    times = crossing[cells - 1]
    if np.any(np.isnan(times)):
        return FrontSpeed(float("nan"), False, float("nan"),
                          f"the front did not cross cells {first}..{last} within t = {budget:.6g}",
                          n, cells, times)
    speed, stderr = _line_fit(times, cells.astype(float))
    return FrontSpeed(speed, False, stderr, f"steady speed over cells {first}..{last}", n,
                      cells, times)


# --- stationary states: Newton on f(U) + p Lap(U) - bias = 0 ---------------------------------


def _stationary_newton(
    beta: float, p: float, bias: NDArray, u: NDArray, max_iter: int = 80
) -> NDArray | None:
    """A zero of ``f(U) + p Lap U - bias`` (free ends) by damped Newton from ``u``; None if none.

    The banded (tridiagonal) solve keeps each iteration linear in the number of cells. Steps are
    capped at a quarter of the jump ``u_up - u_down`` (the natural scale of U at this beta), and
    the residual is judged against the size of the terms, so that beta -> 0 (U ~ beta**-0.5)
    converges as reliably as beta = 0.05.
    """
    u_down, _, u_up = roots(beta)
    jump = u_up - u_down
    L = math.sqrt(p)
    rhs = chain_rhs(beta, L, bias)
    jac = chain_jacobian(beta, L, u.shape[0], form="banded")  # solve_banded's layout
    band = min(1, u.shape[0] - 1)
    u = u.copy()
    tol = _NEWTON_TOL * (1.0 + float(np.max(np.abs(bias))) + jump * (1.0 + p))
    for _ in range(max_iter):
        res = rhs(0.0, u)
        if np.max(np.abs(res)) <= tol:
            return u
        try:
            step = solve_banded((band, band), jac(0.0, u), -res)
        except (np.linalg.LinAlgError, ValueError):
            return None
        big = np.max(np.abs(step))
        if not np.isfinite(big):
            return None
        u += step * min(1.0, 0.25 * jump / big)
    return None


def _is_stable(beta: float, p: float, u: NDArray) -> bool:
    """True when the Jacobian of the chain at the equilibrium ``u`` is negative definite."""
    n = u.shape[0]
    band = chain_jacobian(beta, math.sqrt(p), n, form="banded")(0.0, u)
    if n == 1:
        return bool(band[0, 0] < 0.0)
    top = eigvalsh_tridiagonal(band[1], band[0, 1:], select="i", select_range=(n - 1, n - 1))
    return bool(top[0] < 0.0)


def _branch_end(solve_at, p_lo: float, u_lo: NDArray, p_hi: float, tol: float) -> float:
    """End (fold) of a branch of stable equilibria in the parameter p, continued from ``p_lo``.

    ``solve_at(p, u_start)`` returns the stable equilibrium on the branch near ``u_start`` or
    None; the branch exists at ``p_lo`` (solution ``u_lo``). Doubling ``p_hi - p_lo`` brackets the
    end, bisection narrows it to relative ``tol``, and the failure at the upper end is then
    confirmed from the nearby solution (a Newton failure from a distant start is not an end).
    """
    while True:
        while (u_hi := solve_at(p_hi, u_lo)) is not None:
            p_lo, u_lo, p_hi = p_hi, u_hi, p_hi + 2.0 * (p_hi - p_lo)
        while p_hi - p_lo > tol * max(1.0, abs(p_hi)):
            p_mid = 0.5 * (p_lo + p_hi)
            u_mid = solve_at(p_mid, u_lo)
            if u_mid is None:
                p_hi = p_mid
            else:
                p_lo, u_lo = p_mid, u_mid
        if solve_at(p_hi, u_lo) is None:
            return 0.5 * (p_lo + p_hi)
        p_hi = p_lo + 2.0 * (p_hi - p_lo)


@lru_cache(maxsize=256)
def pinning_threshold(beta: float, *, tol: float = 1e-10) -> float:
    """``L_c**2``: below it a stable stationary front exists and a kink is pinned.

    Found on a free-end chain of 40 cells (the pinned front decays to the uniform states within
    a few cells, so the ends do not matter) by Newton continuation of the stable front in
    ``L**2`` and bisection for the end of its branch, to relative ``tol``.
    """
    b = check_beta(beta)
    u_down, u_mid, u_up = roots(b)
    n, k = 40, 20
    bias = np.zeros(n)

    def solve_at(p: float, u_start: NDArray) -> NDArray | None:
        u = _stationary_newton(b, p, bias, u_start)
        # same front position (k cells down) and stable, else the branch has ended
        if u is None or int(np.sum(u < u_mid)) != k or not _is_stable(b, p, u):
            return None
        return u

    step = np.where(np.arange(n) < k, u_down, u_up)
    # weak enough coupling always pins a step; near beta = 4/27 "weak" means very weak, since the
    # up state is barely metastable there (L_c -> 0)
    p_lo = 1e-3
    while (u_lo := solve_at(p_lo, step)) is None:
        p_lo *= 0.125
        if p_lo < 1e-15:  # pragma: no cover - a step is stationary as the coupling vanishes
            raise RuntimeError(f"pinning_threshold: no pinned front at beta = {b}")
    return _branch_end(solve_at, p_lo, u_lo, 2.0 * p_lo, tol)


def nucleation_threshold(
    beta: float,
    L: float,
    *,
    n_cells: int = 12,
    touched: Sequence[int] | int = 1,
    tol: float = 1e-10,
) -> float:
    """``h_c``: the bias on the touched cell(s) above which the up state has no equilibrium left.

    Below ``h_c`` the chain, started at ``u_up``, settles into a stable equilibrium with every cell
    above ``u_mid`` (nothing snaps); above it the touched cell creeps and snaps, after a delay
    that diverges as ``h -> h_c``. Newton continuation in ``h`` from 0 and bisection for the end
    of the stable branch, to relative ``tol``.
    """
    b = check_beta(beta)
    p = float(L) ** 2
    n = int(n_cells)
    cells = np.atleast_1d(np.asarray(touched, dtype=int))
    if n < 1 or cells.size == 0 or cells.min() < 1 or cells.max() > n:
        raise ValueError(f"nucleation_threshold: touched cells {touched!r} must lie in 1..{n}")
    _, u_mid, u_up = roots(b)
    mask = np.zeros(n)
    mask[cells - 1] = 1.0

    def solve_at(h: float, u_start: NDArray) -> NDArray | None:
        u = _stationary_newton(b, p, h * mask, u_start)
        if u is None or np.any(u <= u_mid) or not _is_stable(b, p, u):
            return None
        return u

    return _branch_end(solve_at, 0.0, np.full(n, u_up), 0.25, tol)


def continuum_front_speed_mol(
    beta: float, dx: float, *, n_cells: int | None = None, rtol: float = 1e-10,
    atol: float = 1e-12, method: str | None = None,
) -> float:
    """Front speed of ``U_t = f(U) + U_XX`` by the method of lines on a grid of spacing ``dx``.

    The second-order three-point Laplacian on ``X = i dx`` is the chain with ``L = 1/dx``, so
    the speed is the discrete one times ``dx`` (length per unit time); it converges to
    :func:`continuum_speed` as ``dx**2``.
    """
    fs = discrete_front_speed(beta, 1.0 / dx, n_cells=n_cells, rtol=rtol, atol=atol,
                              method=method)
    return fs.speed * dx
