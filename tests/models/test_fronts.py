"""Front speeds: continuum, discrete (DESIGN's values), pinning, nucleation, method of lines."""

import math
import warnings

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from models.chain import simulate_chain
from models.fronts import (
    continuum_front_speed_mol,
    continuum_profile,
    continuum_speed,
    continuum_width,
    discrete_front_speed,
    kink_speed_from_crossings,
    nucleation_threshold,
    pinning_threshold,
)
from models.truss import roots

BETA = 0.05
U_DOWN, U_MID, U_UP = roots(BETA)


def test_continuum_speed_and_width():
    assert continuum_speed(BETA) == pytest.approx(0.5025, abs=1e-4)
    assert continuum_width(BETA) == pytest.approx(1.445, abs=1e-3)
    assert continuum_speed(BETA) == pytest.approx(3 * math.sqrt(BETA / 2) * U_MID, rel=1e-15)


@pytest.mark.parametrize("beta", [0.01, 0.05, 0.1, 0.14])
def test_long_chain_with_large_coupling_runs_at_the_continuum_speed(beta):
    fs = discrete_front_speed(beta, 10.0)
    assert not fs.pinned
    assert fs.speed == pytest.approx(10.0 * continuum_speed(beta), rel=0.005)


@pytest.mark.parametrize(
    "L2, speed", [(0.2, 0.130), (0.5, 0.312), (1.0, 0.477), (2.0, 0.694), (5.0, 1.114),
                  (20.0, 2.242)],
)
def test_discrete_steady_speeds(L2, speed):
    fs = discrete_front_speed(BETA, math.sqrt(L2))
    assert not fs.pinned and fs.stderr < 1e-6
    assert fs.speed == pytest.approx(speed, rel=0.01)


def test_pinning_threshold_value_and_flag():
    lc2 = pinning_threshold(BETA)
    assert lc2 == pytest.approx(0.1270, abs=1e-4)
    below = discrete_front_speed(BETA, math.sqrt(lc2 - 1e-5))
    assert below.pinned and below.speed == 0.0 and "pinned" in below.message
    # just above, the slow stick-slip motion is measured, not stopped early
    above = discrete_front_speed(BETA, math.sqrt(lc2 + 1e-5), n_cells=30)
    assert not above.pinned
    assert above.speed == pytest.approx(0.417 * math.sqrt(1e-5), rel=0.02)


def test_pinning_threshold_agrees_with_the_dynamics():
    """Independent of the static decision: a front launched at the free end stops below L_c."""
    lc2 = pinning_threshold(BETA)
    n = 20
    u0 = np.full(n, U_UP)
    u0[:3] = U_DOWN
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stop = simulate_chain(BETA, math.sqrt(lc2 - 2e-4), n, [0.0, 3000.0], u0=u0)
        run = simulate_chain(BETA, math.sqrt(lc2 + 2e-4), n, [0.0, 3000.0], u0=u0)
    assert np.all(np.isnan(stop.crossing_times))
    assert np.sum(np.isfinite(run.crossing_times)) >= 5


def test_square_root_law_near_the_threshold():
    lc2 = pinning_threshold(BETA)
    d = np.array([1e-4, 4e-4, 1e-3])
    v = np.array([discrete_front_speed(BETA, math.sqrt(lc2 + di), n_cells=30).speed for di in d])
    # v^2 / d = K^2 + a d (next order of the saddle-node); the intercept gives K
    slope, intercept = np.polyfit(d, v**2 / d, 1)
    assert math.sqrt(intercept) == pytest.approx(0.417, abs=0.01)


def test_method_of_lines_converges_at_second_order():
    c = continuum_speed(BETA)
    dxs = [0.2, 0.1, 0.05]
    err = np.array([continuum_front_speed_mol(BETA, dx) - c for dx in dxs])
    orders = np.log2(err[:-1] / err[1:])
    assert np.all(np.abs(orders - 2.0) < 0.05)
    assert abs(err[1] / c) == pytest.approx(4e-4, rel=0.25)


def test_method_of_lines_profile_is_the_tanh_front():
    dx = 0.1
    n = 300
    u0 = np.full(n, U_UP)
    u0[:30] = U_DOWN
    sol = simulate_chain(BETA, 1 / dx, n, [0.0, 12.0], u0=u0, rtol=1e-10, atol=1e-12)
    x = np.arange(n) * dx
    u = sol.u[-1]
    centre = x[np.argmin(np.abs(u - 0.5 * (U_UP + U_DOWN)))]
    fit = minimize_scalar(lambda x0: np.sum((continuum_profile(x, BETA, x0) - u) ** 2),
                          bracket=(centre - 0.5, centre + 0.5))
    worst = np.max(np.abs(continuum_profile(x, BETA, fit.x) - u)) / (U_UP - U_DOWN)
    assert worst < 2e-3


def test_nucleation_threshold_against_the_dynamics():
    hc = nucleation_threshold(BETA, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        below = simulate_chain(BETA, 1.0, 12, [0.0, 1e4], h=hc - 1e-3)
        above = simulate_chain(BETA, 1.0, 12, [0.0, 1e4], h=hc + 1e-3)
    assert np.all(np.isnan(below.crossing_times))
    assert np.all(np.isfinite(above.crossing_times))


def test_onset_delay_diverges_at_the_threshold():
    hc = nucleation_threshold(BETA, 1.0)
    dh = np.array([1e-1, 1e-2, 1e-3, 1e-4])
    delay = np.array([simulate_chain(BETA, 1.0, 12, [0.0, 1e4], h=hc + d).crossing_times[0]
                      for d in dh])
    assert np.all(np.diff(delay) > 0)
    # saddle-node bottleneck: delay ~ (h - h_c)^(-1/2), so about sqrt(10) per decade
    ratio = delay[-1] / delay[-2]
    assert 2.5 < ratio < 3.6


@pytest.mark.parametrize("beta", [0.01, 0.05, 0.14])
def test_nucleation_threshold_of_a_lone_cell_is_the_top_of_f(beta):
    """Uncoupled (or a single cell): the bias must exceed max f on the up side,
    f(1/sqrt(3 beta)) = 2 / (3 sqrt(3 beta)) - 1."""
    top = 2.0 / (3.0 * math.sqrt(3.0 * beta)) - 1.0
    assert nucleation_threshold(beta, 0.0) == pytest.approx(top, rel=1e-9)
    assert nucleation_threshold(beta, 2.0, n_cells=1) == pytest.approx(top, rel=1e-9)


def test_nucleation_threshold_validation_and_interior_cell():
    assert nucleation_threshold(BETA, 1.0, n_cells=13, touched=7) > nucleation_threshold(BETA,
                                                                                       1.0)
    with pytest.raises(ValueError, match="touched"):
        nucleation_threshold(BETA, 1.0, touched=13)


def test_kink_speed_from_crossings():
    cells = np.arange(1, 7)
    t = 2.0 + (cells - 1) / 0.5
    assert kink_speed_from_crossings(t, cells) == pytest.approx(0.5)
    assert kink_speed_from_crossings(t[::-1], cells) == pytest.approx(-0.5)
    t_nan = t.copy()
    t_nan[2] = np.nan
    assert kink_speed_from_crossings(t_nan, cells) == pytest.approx(0.5)
    assert math.isnan(kink_speed_from_crossings([1.0, np.nan], [1, 2]))
    with pytest.raises(ValueError, match="shape"):
        kink_speed_from_crossings([1.0, 2.0], [1, 2, 3])


def test_discrete_front_speed_rejects_bad_window():
    with pytest.raises(ValueError, match="window"):
        discrete_front_speed(BETA, 1.0, n_cells=20, window=(15, 30))
