"""Models benchmarks: the chain solver's work against precision, its cost against N, the 0D
closed form against numerical integration.

    python -m benchmarks.models            # every table, markdown on stdout
    python benchmarks/models.py --quick    # smaller sizes (a smoke run)

Tables (each a pandas DataFrame from its function; ``tables()`` returns them all):

- ``chain_work_precision``: the front speed of a long free-end chain with L = 20 (the method
  of lines for ``U_t = f(U) + U_XX`` at dx = 0.05), measured from the snap times of the interior
  cells, for every method and tolerance that ``models.chain.simulate_chain`` offers, beside
  scipy's explicit RK45 (the reference peer) and scipy's BDF with a dense Jacobian (the naive
  peer), in one run: wall time, error of the speed against the analytic continuum value
  ``L c(beta)`` (floor: the grid's own error, 1.1e-4 at dx = 0.05) and against a tight
  reference of the same discrete chain.
- ``chain_cost_vs_n``: the 12-cell bar problem (beta 0.05, L = 1, h = 3 on cell 1) on chains of
  1e3, 1e4 and 1e5 cells: time, time per cell and step, and the ratio to the next smaller N.
- ``chain_fit_size``: what one evaluation of a 12-cell chain fit costs (1500 sample times) per
  method and tolerance, and its error in the snap times and the speed of cells 4..9.
- ``truss_closed_form``: ``models.truss.snap_trajectory`` at 1500 times against solve_ivp at
  several tolerances: time, speed-up, and error against the closed form.
- ``implicit_stage_floor``: why there is no custom implicit integrator. The cost of one LSODA
  step against the floor of one stage of any custom linearly implicit method in numpy (one
  right-hand side, one tridiagonal LAPACK solve ``dgttrs`` with a factorisation made once, two
  vector updates); a 4th-order Rosenbrock method (RODAS) needs 6 stages per step plus its
  Jacobian and factorisation, so it can only win where ``stages_per_lsoda_step`` exceeds 6.

Times are wall-clock seconds on a shared machine: compare ratios within one run.
"""

from __future__ import annotations

import os

# One BLAS thread unless the caller chose: on a shared 2-core machine a threaded OpenBLAS made
# the dense-Jacobian peer's LU 20 times slower (17 s against 0.8 s), which measures contention,
# not the method. Only effective when this module is the first to load numpy (``python -m``).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.linalg import lapack  # noqa: E402
from scipy.optimize import brentq  # noqa: E402

if __package__ in (None, ""):  # run as a script: make the checkout importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._common import main as run_main  # noqa: E402
from benchmarks._common import timed  # noqa: E402
from models.chain import METHODS, chain_jacobian, chain_rhs, simulate_chain  # noqa: E402
from models.fronts import (  # noqa: E402
    continuum_speed,
    kink_speed_from_crossings,
    launched_front,
)
from models.truss import roots, snap_crossing_time, snap_trajectory  # noqa: E402

BETA = 0.05


# --- chain: work against precision ------------------------------------------------------------


def _front_problem(L: float) -> dict:
    """A front launched at the free left end of a long chain, and its measuring window."""
    u0, first, last = launched_front(BETA, L)
    cells = np.arange(first, last + 1)
    t_end = 1.15 * last / (L * continuum_speed(BETA))
    return {"L": L, "n": u0.size, "u0": u0, "cells": cells, "t_end": t_end}


def _crossings_from_dense(sol, cells: np.ndarray, level: float, t_end: float) -> np.ndarray:
    """Per-cell first downward crossings of a solve_ivp dense solution (peers only)."""
    grid = np.linspace(0.0, t_end, 4001)
    u = sol.sol(grid)[cells - 1]
    out = np.full(cells.size, np.nan)
    for i, row in enumerate(u):
        below = np.flatnonzero(row <= level)
        if below.size and below[0] > 0:
            j = below[0]
            out[i] = brentq(lambda t, c=cells[i] - 1: sol.sol(t)[c] - level, grid[j - 1],
                            grid[j], xtol=1e-13)
    return out


def _peer(name: str, prob: dict, rtol: float) -> tuple[float, np.ndarray]:
    """Time one scipy solve_ivp peer and return (seconds, crossing times of the window)."""
    n, L = prob["n"], prob["L"]
    rhs = chain_rhs(BETA, L, np.zeros(n))
    kwargs: dict = {"method": "RK45"} if name == "RK45" else {
        "method": "BDF", "jac": chain_jacobian(BETA, L, n, form="dense")}
    seconds, sol = timed(lambda: solve_ivp(rhs, (0.0, prob["t_end"]), prob["u0"], rtol=rtol,
                                            atol=rtol * 1e-2, dense_output=True, **kwargs))
    return seconds, _crossings_from_dense(sol, prob["cells"], roots(BETA)[1], prob["t_end"])


def _ours(method: str, prob: dict, rtol: float, repeat: int = 1) -> tuple[float, np.ndarray, int]:
    seconds, sol = timed(lambda: simulate_chain(
        BETA, prob["L"], prob["n"], [0.0, prob["t_end"]], touched=(), u0=prob["u0"],
        rtol=rtol, atol=rtol * 1e-2, method=method), repeat)
    return seconds, sol.crossing_times[prob["cells"] - 1], sol.n_steps


def chain_work_precision(L: float = 20.0, rtols: tuple = (1e-4, 1e-6, 1e-8, 1e-10),
                         peer_rtols: tuple = (1e-4, 1e-6, 1e-8), repeat: int = 3,
                         ref_rtol: float = 1e-12) -> pd.DataFrame:
    """Wall time against front-speed error, our methods and scipy's peers, in one run.

    Our times are the best of ``repeat`` runs; the peers (10 to 100 times slower) run once.
    The reference is Radau at ``ref_rtol``."""
    prob = _front_problem(L)
    cells = prob["cells"]
    _, ref_ct, _ = _ours("Radau", prob, ref_rtol)
    v_ref = kink_speed_from_crossings(ref_ct, cells)
    v_cont = L * continuum_speed(BETA)
    rows = []

    def row(label, method, rtol, seconds, ct, steps=None):
        v = kink_speed_from_crossings(ct, cells)
        rows.append({"solver": label, "method": method, "rtol": rtol, "seconds": seconds,
                     "steps": steps, "speed": v, "err_vs_continuum": abs(v / v_cont - 1),
                     "err_vs_reference": abs(v / v_ref - 1),
                     "snap_time_err": float(np.nanmax(np.abs(ct - ref_ct)))})

    for method in METHODS:
        for rtol in rtols:
            seconds, ct, steps = _ours(method, prob, rtol, repeat)
            row("models.chain", method, rtol, seconds, ct, steps)
    for name, label in (("RK45", "scipy RK45 (explicit peer)"),
                        ("BDF-dense", "scipy BDF, dense Jacobian (naive peer)")):
        for rtol in peer_rtols:
            seconds, ct = _peer(name, prob, rtol)
            row(label, name, rtol, seconds, ct)
    frame = pd.DataFrame(rows)
    base = frame.query("solver == 'models.chain' and method == 'LSODA' and rtol == 1e-8")
    if not base.empty:
        frame["time_ratio_to_default"] = frame["seconds"] / float(base["seconds"].iloc[0])
    frame.attrs["problem"] = (f"beta={BETA}, L={L}, {prob['n']} cells, window cells "
                              f"{cells[0]}..{cells[-1]}, t_end={prob['t_end']:.1f}, "
                              f"L c = {v_cont:.6f}, reference speed {v_ref:.8f} (Radau, rtol "
                              f"{ref_rtol:g})")
    return frame


# --- chain: cost against N ----------------------------------------------------------------------


def chain_cost_vs_n(sizes: tuple = (1_000, 10_000, 100_000), t_end: float = 20.0,
                    methods: tuple = ("LSODA", "BDF"), repeat: int = 3) -> pd.DataFrame:
    """Cost of the bar problem against the number of cells (target: about linear); best of
    ``repeat`` runs."""
    rows = []
    for method in methods:
        prev = None
        for n in sizes:
            seconds, sol = timed(lambda n=n, m=method: simulate_chain(
                BETA, 1.0, n, [0.0, t_end], h=3.0, method=m), repeat)
            rows.append({"method": method, "n_cells": n, "seconds": seconds,
                         "steps": sol.n_steps, "us_per_cell_step": 1e6 * seconds /
                         (n * sol.n_steps), "ratio_to_previous_n": seconds / prev if prev else
                         np.nan, "crossed": int(np.isfinite(sol.crossing_times).sum())})
            prev = seconds
    return pd.DataFrame(rows)


# --- chain: one evaluation of a 12-cell fit ----------------------------------------------------


def chain_fit_size(rtols: tuple = (1e-6, 1e-8), repeat: int = 5, L2s: tuple = (0.3, 1.0),
                   ref_rtol: float = 1e-12) -> pd.DataFrame:
    """Cost of one 12-cell, 1500-sample evaluation per method and tolerance, and its error
    against Radau at ``ref_rtol``."""
    t = np.linspace(0.0, 120.0, 1500)
    cells = np.arange(4, 10)
    rows = []
    for L2 in L2s:
        L = float(np.sqrt(L2))
        ref = simulate_chain(BETA, L, 12, t, h=3.0, method="Radau", rtol=ref_rtol,
                             atol=ref_rtol * 1e-2)
        v_ref = kink_speed_from_crossings(ref.crossing_times[cells - 1], cells)
        for method in METHODS:
            for rtol in rtols:
                seconds, sol = timed(lambda L=L, m=method, r=rtol: simulate_chain(
                    BETA, L, 12, t, h=3.0, method=m, rtol=r, atol=r * 1e-2), repeat)
                v = kink_speed_from_crossings(sol.crossing_times[cells - 1], cells)
                rows.append({"L2": L2, "method": method, "rtol": rtol, "ms": 1e3 * seconds,
                             "steps": sol.n_steps, "nfev": sol.nfev,
                             "snap_time_err": float(np.max(np.abs(sol.crossing_times
                                                                   - ref.crossing_times))),
                             "u_err": float(np.max(np.abs(sol.u - ref.u))),
                             "speed_rel_err": abs(v / v_ref - 1)})
    return pd.DataFrame(rows)


# --- 0D: closed form against numerical integration ----------------------------------------------


def truss_closed_form(deltas: tuple = (1e-2, 1e-9), n_t: int = 1500,
                      repeat: int = 20) -> pd.DataFrame:
    """Closed-form snap trajectory against solve_ivp: time, speed-up, error."""
    u_down, u_mid, u_up = roots(BETA)
    rows = []
    for delta in deltas:
        t_snap = snap_crossing_time(BETA, delta, 0.5 * (u_down + u_mid))
        t = np.linspace(0.0, 2.0 * t_snap, n_t)
        t_closed, exact = timed(lambda t=t, d=delta: snap_trajectory(t, BETA, d), repeat)
        rows.append({"delta": delta, "solver": "closed form", "rtol": np.nan,
                     "ms": 1e3 * t_closed, "speedup_of_closed_form": 1.0, "max_rel_err": 0.0})

        def rhs(_t, v):
            # integrate the offset from u_mid, so that delta enters exactly as in the closed form
            u = u_mid + v
            return -BETA * (u - u_down) * v * (u - u_up)

        for method, rtol in (("DOP853", 1e-6), ("DOP853", 1e-9), ("DOP853", 1e-12),
                             ("LSODA", 1e-9), ("Radau", 1e-9)):
            seconds, sol = timed(lambda t=t, d=delta, m=method, r=rtol: solve_ivp(
                rhs, (0.0, t[-1]), [-d], method=m, rtol=r, atol=r * 1e-6 * d, t_eval=t),
                max(1, repeat // 5))
            err = np.max(np.abs(u_mid + sol.y[0] - exact) / np.abs(exact))
            rows.append({"delta": delta, "solver": f"solve_ivp {method}", "rtol": rtol,
                         "ms": 1e3 * seconds, "speedup_of_closed_form": seconds / t_closed,
                         "max_rel_err": err})
    return pd.DataFrame(rows)


# --- why no custom integrator -----------------------------------------------------------------


def implicit_stage_floor(sizes: tuple = (12, 100_000), t_end: float = 20.0) -> pd.DataFrame:
    """LSODA's cost per step against the floor cost of one stage of a custom implicit method."""
    rows = []
    for n in sizes:
        bias = np.zeros(n)
        bias[0] = 3.0
        rhs = chain_rhs(BETA, 1.0, bias)
        u = np.full(n, roots(BETA)[2])
        lu = lapack.dgttrf(np.ones(n - 1), np.full(n, -3.0), np.ones(n - 1))

        def stage(u=u, rhs=rhs, lu=lu):
            k = rhs(0.0, u)
            x = lapack.dgttrs(*lu[:5], k)[0]
            return u + 0.3 * x - 0.1 * k

        number = 2000 if n < 1000 else 20
        stage_s, _ = timed(lambda stage=stage, number=number: [stage() for _ in range(number)],
                            5)
        step_s, sol = timed(lambda n=n: simulate_chain(BETA, 1.0, n, [0.0, t_end], h=3.0), 3)
        per_step = step_s / sol.n_steps
        per_stage = stage_s / number
        rows.append({"n_cells": n, "lsoda_us_per_step": 1e6 * per_step,
                     "stage_us": 1e6 * per_stage, "stages_per_lsoda_step": per_step / per_stage})
    return pd.DataFrame(rows)


# --- driver -----------------------------------------------------------------------------------


def tables(quick: bool = False) -> dict[str, pd.DataFrame]:
    """Every table of this benchmark, full or quick sizes, by name. Quick: one tolerance per
    method against a reference at rtol 1e-10 (not 1e-12), shorter runs, one repeat."""
    if quick:
        return {
            "chain_work_precision": chain_work_precision(L=5.0, rtols=(1e-8,),
                                                         peer_rtols=(1e-6,), repeat=1,
                                                         ref_rtol=1e-10),
            "chain_cost_vs_n": chain_cost_vs_n(sizes=(1_000, 10_000), t_end=5.0,
                                               methods=("LSODA",), repeat=1),
            "chain_fit_size": chain_fit_size(rtols=(1e-8,), repeat=1, L2s=(1.0,),
                                             ref_rtol=1e-10),
            "truss_closed_form": truss_closed_form(deltas=(1e-9,), repeat=5),
            "implicit_stage_floor": implicit_stage_floor(sizes=(12, 10_000), t_end=5.0),
        }
    return {
        "chain_work_precision": chain_work_precision(),
        "chain_cost_vs_n": chain_cost_vs_n(),
        "chain_fit_size": chain_fit_size(),
        "truss_closed_form": truss_closed_form(),
        "implicit_stage_floor": implicit_stage_floor(),
    }


def main(argv: list[str] | None = None) -> int:
    return run_main(argv, name="models", doc=__doc__, tables=tables)


if __name__ == "__main__":
    sys.exit(main())
