"""1D chain: the 12-cell speeds of DESIGN, free-end effects, crossing times and the hard cases."""

import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from models.chain import METHODS, chain_rhs, simulate_chain
from models.fronts import kink_speed_from_crossings
from models.truss import roots, snap_crossing_time, snap_trajectory

BETA = 0.05
U_DOWN, U_MID, U_UP = roots(BETA)
T12 = np.linspace(0.0, 120.0, 1500)


def twelve_cell(L2, **kw):
    return simulate_chain(BETA, np.sqrt(L2), 12, T12, h=3.0, touched=(1,), **kw)


@pytest.mark.parametrize("L2, speed", [(0.3, 0.209), (1.0, 0.478)])
def test_twelve_cell_speed_from_cells_4_to_9(L2, speed):
    sol = twelve_cell(L2)
    assert sol.success
    cells = np.arange(4, 10)
    v = kink_speed_from_crossings(sol.crossing_times[cells - 1], cells)
    assert v == pytest.approx(speed, rel=0.01)
    # and it is not the continuum value L c = 0.275 at L^2 = 0.3 (the short discrete chain)
    if L2 == 0.3:
        assert abs(v - np.sqrt(0.3) * 0.5025) > 0.05


def test_kink_speeds_up_at_the_free_far_end():
    mid_jump = 0.5 * (U_UP + U_DOWN)
    sol = twelve_cell(1.0, level=mid_jump)
    local = 1.0 / np.diff(sol.crossing_times)
    assert 1.2 <= local[-1] <= 1.5  # between cells 11 and 12
    assert local[5] == pytest.approx(0.478, rel=0.01)  # interior, cells 6 to 7
    # at the default level (u_mid) the rise is there too, smaller
    default = 1.0 / np.diff(twelve_cell(1.0).crossing_times)
    assert default[-1] > 1.5 * default[5]


def test_crossing_times_are_root_found_not_sampled():
    coarse = simulate_chain(BETA, 1.0, 12, [0.0, 60.0], h=3.0)
    fine = twelve_cell(1.0)
    assert np.max(np.abs(coarse.crossing_times - fine.crossing_times)) < 1e-7
    # the state at a crossing time sits on the level
    k = 5
    at = simulate_chain(BETA, 1.0, 12, [0.0, fine.crossing_times[k]], h=3.0)
    assert at.u[-1, k] == pytest.approx(U_MID, abs=1e-7)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_methods_agree_with_a_tight_reference(method):
    """Every method against a tight DOP853 reference of the same 12-cell chain."""
    n, L, h = 12, 1.0, 3.0
    bias = np.zeros(n)
    bias[0] = h

    def rhs(_t, u):
        lap = np.empty_like(u)
        lap[1:-1] = u[2:] - 2 * u[1:-1] + u[:-2]
        lap[0], lap[-1] = u[1] - u[0], u[-2] - u[-1]
        return u - BETA * u**3 - 1 + L**2 * lap - bias

    t = np.linspace(0.0, 40.0, 81)
    ref = solve_ivp(rhs, (0, 40.0), np.full(n, U_UP), method="DOP853", rtol=1e-12, atol=1e-12,
                    t_eval=t)
    sol = simulate_chain(BETA, L, n, t, h=h, method=method, rtol=1e-9, atol=1e-11)
    assert sol.success and sol.nfev > 0
    assert np.max(np.abs(sol.u - ref.y.T)) < 1e-6 * (U_UP - U_DOWN)


def test_free_ends_mirror_and_interior_touch_spreads_both_ways():
    left = simulate_chain(BETA, 1.0, 12, [0.0, 60.0], h=3.0, touched=(1,))
    right = simulate_chain(BETA, 1.0, 12, [0.0, 60.0], h=3.0, touched=(12,))
    assert np.allclose(left.crossing_times, right.crossing_times[::-1], rtol=1e-6)
    mid = simulate_chain(BETA, 1.0, 13, [0.0, 60.0], h=4.0, touched=(7,))
    ct = mid.crossing_times
    assert np.allclose(ct[:6], ct[7:][::-1], rtol=1e-6)
    assert np.argmin(ct) == 6


def test_bias_per_touched_cell_and_u0():
    two = simulate_chain(BETA, 1.0, 12, [0.0, 80.0], h=[3.0, 0.0], touched=(1, 12))
    one = simulate_chain(BETA, 1.0, 12, [0.0, 80.0], h=3.0, touched=(1,))
    assert np.allclose(two.crossing_times, one.crossing_times, rtol=1e-9)
    # a single cell offset alone: pulled back up for L^2 >= 1, runs for weaker coupling
    u0 = np.full(12, U_UP)
    u0[0] = -2.0
    back = simulate_chain(BETA, 1.0, 12, [0.0, 500.0], u0=u0)
    assert np.all(np.isnan(back.crossing_times)) and back.u[-1, 0] == pytest.approx(U_UP)
    runs = simulate_chain(BETA, np.sqrt(0.3), 12, [0.0, 500.0], u0=u0)
    assert np.isnan(runs.crossing_times[0])  # started below the level: no downward crossing
    assert np.all(np.isfinite(runs.crossing_times[1:]))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"touched": (0,)}, "touched"),
        ({"touched": (13,)}, "touched"),
        ({"u0": np.zeros(5)}, "u0"),
        ({"method": "RK45"}, "method"),
        ({"h": [1.0, 2.0]}, "h must be"),
        ({"h": float("nan")}, "h must be"),
        ({"rtol": 0.0}, "rtol"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        simulate_chain(BETA, 1.0, 12, [0.0, 1.0], **kwargs)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_single_uncoupled_cell_is_the_truss(method):
    t = np.linspace(0.0, 30.0, 61)
    sol = simulate_chain(BETA, 0.0, 1, t, u0=[U_MID - 1e-3], level=0.0, method=method,
                         rtol=1e-10, atol=1e-12)
    assert sol.success
    assert np.max(np.abs(sol.u[:, 0] - snap_trajectory(t, BETA, 1e-3))) < 1e-5
    assert sol.crossing_times[0] == pytest.approx(snap_crossing_time(BETA, 1e-3, 0.0), rel=1e-6)


def test_bad_times_and_beta_raise():
    with pytest.raises(ValueError, match="ascending"):
        simulate_chain(BETA, 1.0, 12, [0.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="4/27"):
        simulate_chain(0.2, 1.0, 12, [0.0, 1.0])
    with pytest.raises(ValueError, match="n_cells"):
        simulate_chain(BETA, 1.0, 0, [0.0, 1.0])


# --- hard cases, every warning an error ---------------------------------------------------


@pytest.fixture
def strict():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


@pytest.mark.parametrize("beta", [1e-6, 4 / 27 * (1 - 1e-6)])
def test_extreme_beta_uniform_chain_is_the_closed_form_truss(strict, beta):
    """A uniform chain is the 0D truss exactly: compare with the closed form."""
    r = roots(beta)
    delta = 1e-3
    level = 0.5 * (r[0] + r[1])
    t_snap = snap_crossing_time(beta, delta, level)
    t = np.linspace(0.0, 2.0 * t_snap, 300)
    sol = simulate_chain(beta, 1.0, 12, t, u0=np.full(12, r[1] - delta), level=level,
                         rtol=1e-12, atol=1e-14)
    ref = snap_trajectory(t, beta, delta)
    assert sol.success
    assert np.max(np.abs(sol.u - ref[:, None]) / np.abs(ref[:, None])) < 1e-5
    assert np.allclose(sol.crossing_times, t_snap, rtol=1e-8)


def test_extreme_beta_kinks_run_or_pin(strict):
    near_max = 4 / 27 * (1 - 1e-6)  # up state barely metastable: a tiny bias starts a kink
    sol = simulate_chain(near_max, 1.0, 12, np.linspace(0, 1e4, 50), h=0.01)
    assert sol.success and np.all(np.diff(sol.crossing_times) > 0)
    tiny = 1e-6  # nearly symmetric wells: L^2 = 1 is below L_c^2 = 1.23, the front stays put
    r = roots(tiny)
    u0 = np.full(12, r[2])
    u0[:3] = r[0]
    pinned = simulate_chain(tiny, 1.0, 12, np.linspace(0, 1e4, 50), u0=u0)
    assert pinned.success and np.all(np.isnan(pinned.crossing_times))


def test_stiff_coupling_moves_as_one_cell(strict):
    """L^2 = 1e4: the chain is nearly rigid, its mean follows dU/dt = f(U) - h/N."""
    n, h = 12, 12.0
    t = np.linspace(0.0, 20.0, 201)
    sol = simulate_chain(BETA, 100.0, n, t, h=h)
    ref = solve_ivp(lambda _t, u: u - BETA * u**3 - 1 - h / n, (0, 20.0), [U_UP], rtol=1e-12,
                    atol=1e-12, t_eval=t, method="DOP853")
    assert sol.success
    spread = np.ptp(sol.u, axis=1)
    assert np.max(spread) < 0.02
    assert np.max(np.abs(sol.u.mean(axis=1) - ref.y[0])) < 0.02


def test_long_times_settle_in_the_down_state(strict):
    t = np.linspace(0.0, 1e4, 1500)
    sol = simulate_chain(BETA, 1.0, 12, t, h=3.0)
    short = simulate_chain(BETA, 1.0, 12, [0.0, 60.0], h=3.0)
    assert sol.success
    assert np.allclose(sol.crossing_times, short.crossing_times, rtol=1e-9)
    # at rest in the biased down equilibrium: stationary, the far cells at u_down
    bias = np.zeros(12)
    bias[0] = 3.0
    assert np.max(np.abs(chain_rhs(BETA, 1.0, bias)(0.0, sol.u[-1]))) < 1e-8
    assert np.max(np.abs(sol.u[-1, 10:] - U_DOWN)) < 1e-6


def test_hundred_thousand_cells(strict):
    n = 100_000
    sol = simulate_chain(BETA, 1.0, n, [0.0, 12.0], h=3.0)
    small = simulate_chain(BETA, 1.0, 300, [0.0, 12.0], h=3.0)
    assert sol.success and sol.u.shape == (2, n)
    crossed = np.isfinite(small.crossing_times)
    assert crossed.sum() >= 5
    assert np.allclose(sol.crossing_times[:300][crossed], small.crossing_times[crossed],
                       rtol=1e-7)
    assert np.all(np.isnan(sol.crossing_times[300:]))
    assert np.max(np.abs(sol.u[-1, 1000:] - U_UP)) < 1e-9


def test_dense_output_resamples_without_integrating():
    t = np.linspace(0.0, 60.0, 301)
    sol = simulate_chain(BETA, 1.0, 12, t, h=3.0, dense_output=True)
    assert np.max(np.abs(sol.dense(t) - sol.u)) < 1e-12
    # a time-rescaled sampling (a fit over tau) equals a new integration at those times (same
    # end time, so the same steps)
    t2 = np.append(0.93 * np.linspace(0.0, 60.0, 97), 60.0)
    again = simulate_chain(BETA, 1.0, 12, t2, h=3.0)
    assert np.max(np.abs(sol.dense(t2) - again.u)) < 1e-12
    at = sol.dense(sol.crossing_times)
    assert np.allclose(np.diag(at), U_MID, atol=1e-9)
    with pytest.raises(ValueError, match="times must lie"):
        sol.dense([61.0])
    assert simulate_chain(BETA, 1.0, 12, t, h=3.0).dense is None
