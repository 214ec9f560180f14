"""0D truss: roots, closed-form trajectories and the physical truss, against exact references."""

import inspect
import math
import warnings
from fractions import Fraction

import mpmath
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from models.truss import (
    BETA_MAX,
    PhysicalTruss,
    check_beta,
    crossing_time,
    is_bistable,
    potential,
    reaction,
    reaction_prime,
    roots,
    snap_crossing_time,
    snap_trajectory,
    time_to,
    trajectory,
)

BETA_NEAR_MAX_9 = 4 / 27 * (1 - 1e-9)
BETA_NEAR_MAX_6 = 4 / 27 * (1 - 1e-6)


def exact_roots(beta: float) -> list[mpmath.mpf]:
    """Roots of beta U^3 - U + 1 for the float beta, in 60-digit arithmetic."""
    ascending = [1, -1, 0, mpmath.mpf(beta)]
    # mpmath 1.4 deprecates the descending order that older versions alone take
    order = ({"asc": True} if "asc" in inspect.signature(mpmath.polyroots).parameters
             else None)
    with mpmath.workdps(60):
        rs = mpmath.polyroots(ascending if order else ascending[::-1], maxsteps=400,
                              extraprec=400, **(order or {}))
        return sorted(mpmath.re(r) for r in rs)


def test_roots_beta_005_paper_values():
    u_down, u_mid, u_up = roots(0.05)
    assert u_down == pytest.approx(-4.90673, abs=1e-5)
    assert u_mid == pytest.approx(1.05946, abs=1e-5)
    assert u_up == pytest.approx(3.84727, abs=1e-5)


@pytest.mark.parametrize("beta", [1e-6, BETA_NEAR_MAX_9, BETA_NEAR_MAX_6, 0.05, 0.1])
def test_roots_relative_precision_at_both_ends(beta):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = roots(beta)
    for g, ref in zip(got, exact_roots(beta), strict=True):
        assert abs((mpmath.mpf(g) - ref) / ref) < 1e-12


def test_roots_residual_over_the_whole_range():
    betas = np.logspace(-6, math.log10(BETA_MAX), 200, endpoint=False)
    worst = 0.0
    for beta in betas:
        for r in roots(beta):
            # scale of the terms of f at r: |r| + beta |r|^3 + 1
            scale = abs(r) + beta * abs(r) ** 3 + 1.0
            worst = max(worst, abs(float(reaction(r, beta))) / scale)
    assert worst < 1e-10


def test_near_merging_roots_keep_their_gap():
    u_down, u_mid, u_up = roots(BETA_NEAR_MAX_9)
    ref = exact_roots(BETA_NEAR_MAX_9)
    gap_ref = ref[2] - ref[1]
    assert abs((mpmath.mpf(u_up - u_mid) - gap_ref) / gap_ref) < 1e-9


ABOVE_MAX = float(np.nextafter(4 / 27, 1))


@pytest.mark.parametrize("bad", [0.0, -0.1, ABOVE_MAX, 0.2, float("nan"), float("inf"), "x"])
def test_check_beta_rejects_outside_range(bad):
    with pytest.raises(ValueError, match=r"\(0, 4/27\)"):
        check_beta(bad)
    assert not is_bistable(bad)
    with pytest.raises(ValueError, match="4/27"):
        roots(bad)


def test_is_bistable_inside():
    assert is_bistable(1e-12) and is_bistable(0.05) and is_bistable(BETA_NEAR_MAX_9)
    # the largest float below 4/27 is still bistable, 4/27 rounded up is not
    assert is_bistable(np.nextafter(4 / 27, 0)) == (Fraction(np.nextafter(4 / 27, 0)) * 27 < 4)


def test_reaction_prime_and_potential_are_consistent():
    u = np.linspace(-6, 6, 101)
    beta = 0.05
    eps = 1e-6
    num_prime = (reaction(u + eps, beta) - reaction(u - eps, beta)) / (2 * eps)
    assert np.max(np.abs(num_prime - reaction_prime(u, beta))) < 1e-8
    num_vprime = (potential(u + eps, beta) - potential(u - eps, beta)) / (2 * eps)
    assert np.max(np.abs(num_vprime + reaction(u, beta))) < 1e-7
    assert potential(0.0, beta) == 0.0
    # the middle root is a maximum of V, the outer roots minima
    d, m, up = roots(beta)
    assert potential(m, beta) > max(potential(d, beta), potential(up, beta))


def reference_snap(beta: float, delta: float, t: np.ndarray) -> np.ndarray:
    """Tight DOP853 integration in v = U - u_mid, so delta enters exactly."""
    r = roots(beta)

    def rhs(_t, v):
        u = r[1] + v
        return -beta * (u - r[0]) * v * (u - r[2])

    sol = solve_ivp(rhs, (0.0, t[-1]), [-delta], method="DOP853", rtol=1e-13,
                    atol=1e-16 * abs(delta), t_eval=t)
    assert sol.success
    return r[1] + sol.y[0]


@pytest.mark.parametrize(
    "beta, delta",
    [(0.05, 1e-2), (0.05, 1e-9), (1e-6, 1e-3), (1e-6, 1e-9), (BETA_NEAR_MAX_6, 1e-9),
     (BETA_NEAR_MAX_9, 1e-12), (0.1, -1e-3)],
)
def test_snap_trajectory_matches_tight_integration(beta, delta):
    r = roots(beta)
    target = 0.5 * (r[0] + r[1]) if delta > 0 else 0.5 * (r[1] + r[2])
    t_snap = snap_crossing_time(beta, delta, target)
    t = np.linspace(0.0, 2.0 * t_snap, 600)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = snap_trajectory(t, beta, delta)
    ref = reference_snap(beta, delta, t)
    assert np.max(np.abs(got - ref) / np.abs(ref)) < 1e-8
    # the whole snap is covered: from the start to within 1 % of the attractor
    end = r[0] if delta > 0 else r[2]
    assert abs(got[-1] - end) < 0.01 * abs(end)


def test_trajectory_from_outside_the_roots_and_limits():
    beta = 0.05
    d, m, up = roots(beta)
    t = np.array([0.0, 0.5, 3.0, np.inf])
    above = trajectory(t, beta, 10.0)
    assert above[0] == 10.0 and above[-1] == up
    assert np.all(np.diff(above) < 0)
    below = trajectory(t, beta, -10.0)
    assert below[0] == -10.0 and below[-1] == d
    assert np.all(np.diff(below) > 0)
    assert np.all(trajectory(t, beta, m) == m)
    with pytest.raises(ValueError, match=">= 0"):
        trajectory([-1.0], beta, 2.0)


@settings(max_examples=60, deadline=None)
@given(
    beta=st.floats(1e-5, 0.148),
    frac=st.floats(0.001, 0.999),
    t=st.floats(1e-3, 40.0),
)
def test_time_to_inverts_trajectory(beta, frac, t):
    d, m, up = roots(beta)
    u0 = m + frac * (up - m)  # creeps up towards u_up
    u = trajectory(np.array([t]), beta, u0)[0]
    if u == up:
        return
    back = time_to(np.array([u]), beta, u0)[0]
    # t(U) is ill-conditioned where U has all but converged; compare in U instead
    assert trajectory(np.array([back]), beta, u0)[0] == pytest.approx(u, rel=1e-12, abs=1e-12)


def test_time_to_unreachable_and_crossing_time():
    beta = 0.05
    d, m, up = roots(beta)
    tt = time_to(np.array([m, 2.0, 1.2, up, 3.9, 0.0]), beta, 1.2)
    assert tt[0] == np.inf  # against the flow
    assert 0 < tt[1] < np.inf
    assert tt[2] == 0.0
    assert tt[3] == np.inf  # the attractor itself
    assert tt[4] == np.inf and tt[5] == np.inf
    tc = crossing_time(beta, 1.2, 3.0)
    assert trajectory(np.array([tc]), beta, 1.2)[0] == pytest.approx(3.0, rel=1e-13)


def test_snap_crossing_time_keeps_delta_exact():
    beta = 0.05
    # linear escape from the repeller: t ~ ln(gap/delta) / f'(u_mid), so a decade of delta
    # adds ln(10)/f'(u_mid) to the snap time
    lam = float(reaction_prime(roots(beta)[1], beta))
    t9 = snap_crossing_time(beta, 1e-9, 0.0)
    t10 = snap_crossing_time(beta, 1e-10, 0.0)
    assert t10 - t9 == pytest.approx(math.log(10) / lam, rel=1e-7)


def test_physical_truss_reduces_to_the_cubic_to_fifth_order():
    truss = PhysicalTruss(K=10.0, k=1.0, b=0.05, d0=1.3, a=1.0, c=2.0)
    assert truss.alpha == pytest.approx((-10 - 1) * 1.0 + 10 * 1.3)
    assert truss.beta == pytest.approx(10 * 1 * 0.05**2 * 1.3 / (2 * truss.alpha**3))
    assert truss.u_scale == pytest.approx(1.0 * 1.0 * 0.05 / truss.alpha)
    assert truss.tau == pytest.approx(2.0 * 1.0 / truss.alpha)
    # dimensionless rate of the full truss against f: the difference is the U^5 term of the
    # square root's expansion, 3 K d0 U^5 / (8 a^5), so it scales with the fifth power
    errs = []
    xs = np.array([0.02, 0.04, 0.08])
    for x in xs:
        v = x / truss.u_scale
        full = float(truss.rate(x)) * truss.tau / truss.u_scale
        errs.append(abs(full - float(reaction(v, truss.beta))))
        expected = 3 * truss.K * truss.d0 * x**5 / (8 * truss.a**5) * truss.a / truss.alpha
        assert full - float(reaction(v, truss.beta)) == pytest.approx(expected / truss.u_scale,
                                                                       rel=0.05)
    orders = np.diff(np.log(errs)) / np.diff(np.log(xs))
    assert np.all(np.abs(orders - 5.0) < 0.1)


def test_physical_truss_rejects_bad_parameters():
    with pytest.raises(ValueError, match="alpha"):
        PhysicalTruss(K=1.0, k=1.0, b=0.1, d0=1.0, a=1.0, c=1.0)
    with pytest.raises(ValueError, match="c must be > 0"):
        PhysicalTruss(K=10.0, k=1.0, b=0.1, d0=1.3, a=1.0, c=0.0)
