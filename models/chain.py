"""The 1D chain of viscoelastic trusses with free ends (DESIGN section 2).

    dU_i/dt = f(U_i) + L**2 (U_{i+1} - 2 U_i + U_{i-1}) - h_i,   U_0 = U_1, U_{N+1} = U_N

integrated by an implicit (stiff) method with the exact tridiagonal Jacobian, sampled at the
requested times, with the per-cell snap times (first downward crossing of a level) found by root
finding on the integrator's own dense output of each step, not from the nearest sample.

Methods (``method=``), all scipy solvers driven step by step here with the exact Jacobian
(measured in ``benchmarks/models.py``, tables in ``benchmarks/RESULTS.md``):

- ``"LSODA"`` (default): ODEPACK's variable-order BDF/Adams with automatic stiffness switching;
  the steps and the banded (tridiagonal) LU run in Fortran, so the Python cost per step is one
  or two right-hand sides and a few array operations. The fastest at every tolerance measured:
  2 to 4 times cheaper than BDF and Radau on a 543-cell front at the same speed error, 4 to 20
  times on the 12-cell fit problem, and linear in ``n_cells`` (time(1e5) / time(1e4) = 7).
- ``"BDF"``: scipy's Python BDF (orders 1-5) with a dense Jacobian for short chains and a
  ``scipy.sparse`` tridiagonal one otherwise; measured super-linear beyond 1e4 cells.
- ``"Radau"``: implicit Runge-Kutta of order 5, same Jacobians; most work per step, the most
  accurate at a given rtol: an independent check at tight tolerances.

No custom integrator: the cost of a short chain is Python overhead per step, which LSODA keeps
lowest (its steps run in Fortran), and a Python-level implicit method of lower order would need
more steps at the same error.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import BDF, LSODA, Radau
from scipy.integrate._ivp.bdf import BdfDenseOutput
from scipy.integrate._ivp.lsoda import LsodaDenseOutput
from scipy.integrate._ivp.radau import RadauDenseOutput

from models.truss import check_beta, roots

METHODS = {"LSODA": LSODA, "BDF": BDF, "Radau": Radau}
DEFAULT_METHOD = "LSODA"
_DENSE_JAC_MAX_CELLS = 100


@dataclass
class ChainSolution:
    """Result of :func:`simulate_chain` (dimensionless time and displacement).

    ``t`` (n_t,) sample times; ``u`` (n_t, n_cells) the state at them; ``crossing_times``
    (n_cells,) first downward crossing of ``level`` per cell, NaN where the cell never crossed;
    ``success`` / ``message`` from the integrator; ``nfev``, ``njev``, ``nlu`` its work counts;
    ``dense`` the whole dense solution when asked for (``dense_output=True``), else None.
    """

    t: NDArray[np.float64]
    u: NDArray[np.float64]
    crossing_times: NDArray[np.float64]
    level: float
    success: bool
    message: str
    nfev: int
    njev: int
    nlu: int
    n_steps: int
    dense: ChainDense | None = None


def _laplacian_coefficients(n: int) -> tuple[NDArray, NDArray]:
    """(diagonal, off-diagonal) of the free-end discrete Laplacian."""
    diag = np.full(n, -2.0)
    diag[0] = diag[-1] = -1.0
    if n == 1:
        diag[0] = 0.0
    return diag, np.ones(max(n - 1, 0))


def chain_rhs(beta: float, L: float, bias: NDArray[np.float64]) -> Callable:
    """``rhs(t, u)`` of the chain with per-cell bias ``bias`` (n_cells,)."""
    c = float(L) ** 2
    n = bias.shape[0]
    shift = bias + 1.0
    if n <= _DENSE_JAC_MAX_CELLS:
        # short chains: one small matrix-vector product beats several slicing operations
        lap_d, lap_o = _laplacian_coefficients(n)
        a = c * (np.diag(lap_d) + np.diag(lap_o, 1) + np.diag(lap_o, -1)) + np.eye(n)

        def rhs_small(_t: float, u: NDArray) -> NDArray:
            return a @ u - beta * u * u * u - shift

        return rhs_small

    bond = np.empty(n - 1)

    def rhs(_t: float, u: NDArray) -> NDArray:
        # in place, one new array per call: long chains are memory-bound, and every temporary
        # of 1e5 cells is a fresh allocation
        out = np.multiply(u, u)
        out *= u
        out *= -beta
        out += u
        out -= shift
        np.subtract(u[1:], u[:-1], out=bond)
        np.multiply(bond, c, out=bond)
        out[:-1] += bond
        out[1:] -= bond
        return out

    return rhs


def chain_jacobian(beta: float, L: float, n: int, *, form: str) -> Callable:
    """``jac(t, u)``: the tridiagonal Jacobian as ``form`` = "dense" (n, n), "sparse" (CSC) or
    "banded" (3, n) with ``jac[i - j + 1, j] = df_i/du_j`` (LSODA's packed format)."""
    c = float(L) ** 2
    lap_d, lap_o = _laplacian_coefficients(n)
    if form == "banded":
        if n == 1:  # LSODA needs bandwidths below n: one cell is its own diagonal
            return lambda _t, u: (1.0 - 3.0 * beta * u * u).reshape(1, 1)
        base = np.empty((3, n))
        base[0], base[1], base[2] = c, c * lap_d, c

        def jac_banded(_t: float, u: NDArray) -> NDArray:
            m = base.copy()
            m[1] += 1.0 - 3.0 * beta * u * u
            return m

        return jac_banded
    if form == "dense":
        base = c * (np.diag(lap_d) + np.diag(lap_o, 1) + np.diag(lap_o, -1))
        idx = np.arange(n)

        def jac_dense(_t: float, u: NDArray) -> NDArray:
            m = base.copy()
            m[idx, idx] += 1.0 - 3.0 * beta * u * u
            return m

        return jac_dense
    if form != "sparse":
        raise ValueError(f"chain_jacobian: form must be dense, sparse or banded, got {form!r}")
    # CSC with a fixed pattern (column j holds rows j-1, j, j+1); only the diagonal changes.
    rows, cols = [], []
    for off in (-1, 0, 1):
        j = np.arange(max(0, -off), n - max(0, off))
        rows.append(j + off)
        cols.append(j)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    order = np.lexsort((rows, cols))
    rows, cols = rows[order], cols[order]
    base = np.where(rows == cols, c * lap_d[cols], c)
    diag_pos = np.flatnonzero(rows == cols)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))])

    def jac_sparse(_t: float, u: NDArray) -> sp.csc_matrix:
        data = base.copy()
        data[diag_pos] += 1.0 - 3.0 * beta * u**2
        return sp.csc_matrix((data, rows, indptr), shape=(n, n))

    return jac_sparse


class _StepPolynomial:
    """One step's dense output as ``y(t) = c0 + sum_j c[:, j] prod_{i <= j} (t - s_i) / d_i``.

    That product form covers scipy's LSODA (Nordsieck: ``s_i = t``, ``d_i = h``), Radau
    (``s_i = t_old``) and BDF (its own shifts), so steps can be evaluated in batches and, for
    crossings, for a few components only, without scipy's per-call overhead.
    """

    def __init__(self, dense: object) -> None:
        # shift and denom are scalars for the power forms (broadcast on use): fewer numpy calls
        # per step, which is what a short chain's cost is made of
        if isinstance(dense, LsodaDenseOutput):
            self.c0, self.c = dense.yh[:, 0], dense.yh[:, 1:]
            self.shift, self.denom = dense.t, dense.h
        elif isinstance(dense, RadauDenseOutput):
            self.c0, self.c = dense.y_old, dense.Q
            self.shift, self.denom = dense.t_old, dense.h
        elif isinstance(dense, BdfDenseOutput):
            self.c0, self.c = dense.D[0], dense.D[1:].T
            self.shift, self.denom = dense.t_shift, dense.denom
        else:  # pragma: no cover - the three solvers above are the only ones offered
            raise TypeError(f"no polynomial form for {type(dense).__name__}")

    def paired(self, idx: NDArray[np.intp]) -> Callable[[NDArray], NDArray]:
        """``g(t)``: component ``idx[k]`` at time ``t[k]`` for every k."""
        c0, c = self.c0[idx], self.c[idx].T
        q = self.c.shape[1]
        shift, denom = np.reshape(self.shift, (-1, 1)), np.reshape(self.denom, (-1, 1))
        return lambda t: c0 + np.sum(
            c * np.cumprod(np.broadcast_to((t[None, :] - shift) / denom, (q, t.size)), axis=0),
            axis=0)


_Stack = tuple[NDArray, NDArray, NDArray, NDArray]


def _stack(polys: list[_StepPolynomial]) -> _Stack:
    """Steps' polynomials padded to one order: c0 (S, n), c (S, q, n), shift and denom (S, q)."""
    q = max(p.c.shape[1] for p in polys)
    size, n = len(polys), polys[0].c0.size
    c0, c = np.empty((size, n)), np.zeros((size, q, n))
    shift, denom = np.zeros((size, q)), np.ones((size, q))
    for i, p in enumerate(polys):
        r = p.c.shape[1]
        c0[i], c[i, :r] = p.c0, p.c.T
        shift[i, :r], denom[i, :r] = p.shift, p.denom
    return c0, c, shift, denom


def _evaluate(stack: _Stack, step: NDArray[np.intp], t: NDArray) -> NDArray:
    """All components at times ``t`` (m,), each on its step ``step`` (m,): (m, n)."""
    c0, c, shift, denom = stack
    basis = np.cumprod((t[None, :] - shift[step].T) / denom[step].T, axis=0)  # (q, m)
    return c0[step] + np.einsum("qm,mqn->mn", basis, c[step])


class _Sampler:
    """Fills ``out[k:j]`` from the steps' polynomials, many steps per numpy call.

    Buffers the polynomials of the steps that hold sample times and evaluates them together
    once the buffer holds ``limit`` numbers or at the end.
    """

    def __init__(self, t: NDArray, out: NDArray, limit: int = 1 << 20) -> None:
        self.t, self.out, self.limit = t, out, limit
        self.items: list[tuple[int, int, _StepPolynomial]] = []
        self.size = 0

    def add(self, k: int, j: int, poly: _StepPolynomial) -> None:
        self.items.append((k, j, poly))
        self.size += poly.c.size + (j - k) * poly.c0.size
        if self.size >= self.limit:
            self.flush()

    def flush(self) -> None:
        if not self.items:
            return
        k0, j1 = self.items[0][0], self.items[-1][1]
        step = np.repeat(np.arange(len(self.items)), [j - k for k, j, _ in self.items])
        stack = _stack([p for _, _, p in self.items])
        self.out[k0:j1] = _evaluate(stack, step, self.t[k0:j1])
        self.items, self.size = [], 0


@dataclass(frozen=True)
class ChainDense:
    """The whole dense solution of :func:`simulate_chain` (``dense_output=True``).

    ``dense(t)`` -> (len(t), n_cells) for any times in ``[0, t_end]`` (one vectorised evaluation
    of the integrator's own step polynomials). Rescaling time (a fit over ``tau``) needs no new
    integration, only a new call.
    """

    t_end: float
    step_ends: NDArray[np.float64]
    stack: _Stack

    def __call__(self, t: ArrayLike) -> NDArray[np.float64]:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if np.any(t < 0.0) or np.any(t > self.t_end * (1 + 1e-12)):
            raise ValueError(f"ChainDense: times must lie in [0, {self.t_end:g}]")
        step = np.minimum(np.searchsorted(self.step_ends, t, side="left"),
                          self.step_ends.size - 1)
        return _evaluate(self.stack, step, t)


def _crossing_in_step(
    g: Callable[[NDArray], NDArray], t0: float, t1: float, y0: NDArray, y1: NDArray, level: float
) -> NDArray[np.float64]:
    """Times in [t0, t1] where each component's interpolant meets ``level`` (Illinois method).

    ``y0 > level >= y1`` for every component; regula falsi with the Illinois modification keeps
    the bracket and converges superlinearly; the tolerance is the rounding level of ``t``.
    """
    m = y0.shape[0]
    a, b = np.full(m, t0), np.full(m, t1)
    fa, fb = y0 - level, y1 - level
    tol = 4e-16 * max(abs(t0), abs(t1), 1.0)
    x = b.copy()
    for _ in range(100):
        with np.errstate(invalid="ignore", divide="ignore"):
            x = np.where(fa != fb, b - fb * (b - a) / (fb - fa), 0.5 * (a + b))
        x = np.clip(x, np.minimum(a, b), np.maximum(a, b))
        fx = g(x) - level
        keep_a = np.sign(fx) == np.sign(fb)
        # x and b on one side: keep a and halve its value (Illinois), else b becomes the new a
        a, fa = np.where(keep_a, a, b), np.where(keep_a, 0.5 * fa, fb)
        b, fb = x, fx
        if np.all((np.abs(b - a) <= tol) | (fx == 0.0)):
            break
    return x


def simulate_chain(
    beta: float,
    L: float,
    n_cells: int,
    t_eval: ArrayLike,
    *,
    h: float | ArrayLike = 0.0,
    touched: Sequence[int] | int = (1,),
    u0: ArrayLike | None = None,
    level: float | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    method: str | None = None,
    max_step: float = np.inf,
    dense_output: bool = False,
    progress: bool = False,
) -> ChainSolution:
    """Integrate the free-end chain and return samples and per-cell crossing times.

    beta: in (0, 4/27). L: coupling (its square multiplies the Laplacian). n_cells: N >= 1.
    t_eval: dimensionless sample times, ascending, >= 0 (the integration starts at 0).
    h: bias on the touched cells (scalar, or one value per touched cell), subtracted from their
    dU/dt. touched: 1-based cell numbers. u0: start state (n_cells,), default every cell at
    ``u_up``. level: crossing level, default ``u_mid``; crossing times are the first downward
    crossings of ``level`` (from above to at-or-below) per cell, root-found on the dense output.
    rtol, atol: integrator tolerances. method: ``"LSODA"`` (default), ``"BDF"`` or ``"Radau"``
    (see the module docstring). max_step: cap on the step. dense_output: also return the whole
    dense solution (``.dense``; memory: steps x (order + 1) x n_cells numbers, fine for short
    chains, not for 1e5 cells). progress: tqdm bar over simulated time.
    A cell whose crossing and re-crossing both fall inside one integrator step is not seen (the
    steps resolve the snap, so this needs a state that wiggles faster than the dynamics).
    """
    beta = check_beta(beta)
    n = int(n_cells)
    if n < 1:
        raise ValueError(f"simulate_chain: n_cells must be >= 1, got {n_cells!r}")
    if not np.isfinite(L) or L < 0:
        raise ValueError(f"simulate_chain: L must be finite and >= 0, got {L!r}")
    name = DEFAULT_METHOD if method is None else method
    if name not in METHODS:
        raise ValueError(f"simulate_chain: method must be one of {sorted(METHODS)}, got {method!r}")
    t_eval = np.atleast_1d(np.asarray(t_eval, dtype=float))
    if t_eval.ndim != 1 or t_eval.size == 0 or not np.all(np.isfinite(t_eval)):
        raise ValueError("simulate_chain: t_eval must be a non-empty 1D array of finite times")
    if t_eval[0] < 0 or np.any(np.diff(t_eval) < 0):
        raise ValueError("simulate_chain: t_eval must be ascending and start at or after 0")

    touched_arr = np.atleast_1d(np.asarray(touched, dtype=int))
    if touched_arr.size and (touched_arr.min() < 1 or touched_arr.max() > n):
        raise ValueError(f"simulate_chain: touched cells must lie in 1..{n}, got {touched!r}")
    h_arr = np.asarray(h, dtype=float)
    if h_arr.ndim > 1 or (h_arr.ndim == 1 and h_arr.shape != touched_arr.shape) or not np.all(
            np.isfinite(h_arr)):
        raise ValueError(f"simulate_chain: h must be one finite number or one per touched cell "
                         f"({touched_arr.size}), got {h!r}")
    bias = np.zeros(n)
    np.add.at(bias, touched_arr - 1, np.broadcast_to(h_arr, touched_arr.shape))
    if not (rtol > 0 and atol >= 0):
        raise ValueError(f"simulate_chain: need rtol > 0 and atol >= 0, got {rtol!r}, {atol!r}")

    u_down, u_mid, u_up = roots(beta)
    lev = u_mid if level is None else float(level)
    y0 = np.full(n, u_up) if u0 is None else np.array(u0, dtype=float).reshape(-1)
    if y0.shape != (n,) or not np.all(np.isfinite(y0)):
        raise ValueError(f"simulate_chain: u0 must hold {n} finite values")

    rhs = chain_rhs(beta, L, bias)
    options: dict = {}
    if name == "LSODA":
        jac = chain_jacobian(beta, L, n, form="banded")
        band = min(1, n - 1)
        options = {"lband": band, "uband": band}
    else:
        jac = chain_jacobian(beta, L, n, form="sparse" if n > _DENSE_JAC_MAX_CELLS else "dense")
    u_out = np.empty((t_eval.size, n))
    crossing = np.full(n, np.nan)
    # cells that can make their first downward crossing, and cells below the level that must
    # rise above it first (possible only for a given u0)
    watch = y0 > lev
    wait = ~watch
    waiting = bool(wait.any())
    hit = np.empty(n, dtype=bool)
    t_end = float(t_eval[-1])
    n_t = t_eval.size

    k = int(np.searchsorted(t_eval, 0.0, side="right"))
    u_out[:k] = y0
    if t_end <= 0.0:
        return ChainSolution(t_eval, u_out, crossing, lev, True, "no integration needed",
                             0, 0, 0, 0)

    solver = METHODS[name](rhs, 0.0, y0, t_end, rtol=rtol, atol=atol, jac=jac,
                           max_step=max_step, **options)
    bar = _progress_bar(progress, t_end)
    n_steps = 0
    message = "reached the last sample time"
    y_prev = y0
    sampler = _Sampler(t_eval, u_out)
    kept: list[_StepPolynomial] = []
    ends: list[float] = []
    while solver.status == "running":
        t_prev = solver.t
        msg = solver.step()
        n_steps += 1
        if solver.status == "failed":
            message = f"{name} failed at t = {solver.t:.6g}: {msg}"
            break
        t_now, y_now = solver.t, solver.y  # the solvers hand out a new y array every step
        poly = _StepPolynomial(solver.dense_output()) if dense_output else None
        if dense_output:
            kept.append(poly)
            ends.append(t_now)
        if k < n_t and t_eval[k] <= t_now:
            j = int(np.searchsorted(t_eval, t_now, side="right"))
            poly = poly or _StepPolynomial(solver.dense_output())
            sampler.add(k, j, poly)
            k = j
        # boolean masks, not index arrays: two passes of one byte per cell for a long chain
        np.less_equal(y_now, lev, out=hit)
        hit &= watch
        if hit.any():
            new = np.flatnonzero(hit)
            watch[new] = False
            poly = poly or _StepPolynomial(solver.dense_output())
            crossing[new] = _crossing_in_step(poly.paired(new), t_prev, t_now,
                                              y_prev[new], y_now[new], lev)
        if waiting:
            rose = wait & (y_now > lev)
            if rose.any():
                watch |= rose
                wait &= ~rose
                waiting = bool(wait.any())
        y_prev = y_now
        if bar is not None:
            bar.update(t_now - bar.n)
    sampler.flush()
    if bar is not None:
        bar.close()
    success = solver.status == "finished"
    if not success:
        u_out[k:] = np.nan
    dense = ChainDense(ends[-1], np.array(ends), _stack(kept)) if kept and success else None
    return ChainSolution(t_eval, u_out, crossing, lev, success, message,
                         solver.nfev, solver.njev, solver.nlu, n_steps, dense)


def _progress_bar(progress: bool, total: float):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="chain", unit="t", disable=None)
