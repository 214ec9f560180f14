"""The 0D viscoelastic von Mises truss, ``dU/dt = f(U) = U - beta U**3 - 1`` (DESIGN section 2).

Everything is dimensionless: displacement ``U`` in units of ``k a b / alpha`` and time in units of
``tau = c a / alpha`` (see :class:`PhysicalTruss`).

The ODE is solved without numerical integration. With the roots ``r1 < r2 < r3`` of ``f``,
``f(U) = -beta (U - r1)(U - r2)(U - r3)``, so ``dt = dU / f`` splits into partial fractions and

    t(U) = -(1/beta) * sum_i A_i ln((U - r_i) / (U0 - r_i)),    A_i = 1 / prod_{j != i}(r_i - r_j).

``U(t)`` is then a monotone one-dimensional root-find (vectorised over all sample times), and a
crossing time costs a handful of logarithms.

Precision: the state is carried as its distances to the three roots, never as ``U`` alone, so
that a start ``Um - delta`` with ``delta = 1e-9`` keeps ``delta`` exact (``Um - 1e-9`` rounded to a
float would carry a relative error of 1e-7 in ``delta``, i.e. a visible shift of the snap time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from numpy.typing import ArrayLike, NDArray

BETA_MAX = 4.0 / 27.0
"""Upper end of the bistable range ``0 < beta < 4/27``."""

_MAX_NEWTON = 60


def check_beta(beta: float) -> float:
    """Return ``beta`` as a float; raise ``ValueError`` unless ``0 < beta < 4/27`` (bistable)."""
    try:
        b = float(beta)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"beta must be a number in the bistable range (0, 4/27), got {beta!r}") \
            from exc
    if not (0.0 < b < 1.0 and Fraction(b) * 27 < 4):
        raise ValueError(
            f"beta = {b!r} is outside the bistable range (0, 4/27) = (0, {BETA_MAX:.6f}); "
            "f(U) = U - beta U^3 - 1 has three real roots only there"
        )
    return b


def is_bistable(beta: float) -> bool:
    """True when ``f`` has three distinct real roots, i.e. ``0 < beta < 4/27``."""
    try:
        check_beta(beta)
    except ValueError:
        return False
    return True


def reaction(u: ArrayLike, beta: float) -> NDArray[np.float64] | float:
    """The reaction ``f(U) = U - beta U**3 - 1`` (same shape as ``u``)."""
    u = np.asarray(u, dtype=float)
    return u - beta * u**3 - 1.0


def reaction_prime(u: ArrayLike, beta: float) -> NDArray[np.float64] | float:
    """``f'(U) = 1 - 3 beta U**2`` (same shape as ``u``)."""
    u = np.asarray(u, dtype=float)
    return 1.0 - 3.0 * beta * u**2


def potential(u: ArrayLike, beta: float) -> NDArray[np.float64] | float:
    """The potential ``V(U) = -U**2/2 + beta U**4/4 + U`` with ``V' = -f`` and ``V(0) = 0``."""
    u = np.asarray(u, dtype=float)
    return -0.5 * u**2 + 0.25 * beta * u**4 + u


def _trig(b: float) -> tuple[float, float]:
    """``(R, psi)`` of the trigonometric solution; ``1 - 27 b / 4`` formed in exact arithmetic."""
    s = Fraction(b) * 27 / 4
    return 2.0 / math.sqrt(3.0 * b), math.atan2(math.sqrt(float(1 - s)), math.sqrt(float(s)))


def _gap_up_mid(rad: float, psi: float) -> float:
    """``u_up - u_mid = 2 R sin(pi/3) sin(psi/3)``, exact even when the two roots nearly merge."""
    return 2.0 * rad * math.sin(math.pi / 3.0) * math.sin(psi / 3.0)


def roots(beta: float) -> tuple[float, float, float]:
    """The three roots ``(u_down, u_mid, u_up)`` of ``f``, ascending, for ``0 < beta < 4/27``.

    Trigonometric solution of ``U**3 - U/beta + 1/beta = 0``: with ``s = 27 beta / 4`` and
    ``psi = atan2(sqrt(1 - s), sqrt(s))`` the roots are ``R cos(pi/3 - psi/3)`` (up),
    ``-R cos(psi/3)`` (down) and ``u_mid = -1 / (beta u_down u_up)`` (Vieta), with
    ``R = 2/sqrt(3 beta)``.
    ``1 - s`` is formed exactly (rational arithmetic), so the nearly merging pair at
    ``beta -> 4/27`` keeps full relative precision; Vieta keeps ``u_mid`` exact at ``beta -> 0``
    where the trigonometric form would cancel.
    """
    b = check_beta(beta)
    rad, psi = _trig(b)
    u_up = rad * math.cos(math.pi / 3.0 - psi / 3.0)
    u_down = -rad * math.cos(psi / 3.0)
    # Near 4/27 take u_mid from the exact gap u_up - u_mid (no cancellation of the merging pair);
    # elsewhere from Vieta (no cancellation of the small cosine near beta -> 0).
    if psi < 0.5:
        u_mid = u_up - _gap_up_mid(rad, psi)
    else:
        u_mid = -1.0 / (b * u_down * u_up)
    return (u_down, u_mid, u_up)


@dataclass(frozen=True)
class _Cubic:
    """Roots, root gaps and partial-fraction weights of ``1/f`` for one beta."""

    beta: float
    r: tuple[float, float, float]
    gap: NDArray[np.float64]  # gap[i, j] = r_i - r_j, accurate even when two roots nearly merge
    weight: NDArray[np.float64]  # -A_i / beta: t = sum_i weight_i ln(d_i / d0_i)

    @classmethod
    def of(cls, beta: float) -> _Cubic:
        b = check_beta(beta)
        r = roots(b)
        g_up_mid = _gap_up_mid(*_trig(b))
        gap = np.subtract.outer(np.array(r), np.array(r))
        gap[2, 1], gap[1, 2] = g_up_mid, -g_up_mid
        weight = np.empty(3)
        for i in range(3):
            j, k = [m for m in range(3) if m != i]
            weight[i] = -1.0 / (b * gap[i, j] * gap[i, k])
        return cls(b, r, gap, weight)

    def distances(self, u0: float) -> NDArray[np.float64]:
        return float(u0) - np.array(self.r)

    def distances_from_mid(self, offset: float) -> NDArray[np.float64]:
        """Distances to the roots of ``u_mid + offset``, with the offset kept exact."""
        return np.array([self.gap[1, 0] + offset, offset, self.gap[1, 2] + offset])

def _log_ratio(d: NDArray[np.float64], d0: NDArray[np.float64]) -> NDArray[np.float64]:
    """``ln(d / d0)`` for same-signed ``d``, ``d0``; log1p when the ratio is close to one."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (d - d0) / d0
        return np.where(np.abs(q) < 0.5, np.log1p(q), np.log(np.abs(d) / np.abs(d0)))


def _time_between(cubic: _Cubic, d0: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray:
    """Time from the state with root distances ``d0`` (3,) to ``d`` (3, ...) along the flow.

    ``d`` must lie on the path of the flow (same root interval, between start and attractor).
    """
    w = cubic.weight.reshape((3,) + (1,) * (d.ndim - 1))
    return np.sum(w * _log_ratio(d, d0.reshape(w.shape)), axis=0)


def _basin(cubic: _Cubic, d0: NDArray[np.float64]) -> tuple[int, int | None]:
    """(attractor index, repeller index or None) of the interval holding the start ``d0``."""
    if d0[0] <= 0.0:
        return 0, None
    if d0[1] < 0.0:
        return 0, 1
    if d0[2] < 0.0:
        return 2, 1
    return 2, None


def _time_to_level(cubic: _Cubic, d0: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray:
    """Time to reach each ``u`` from the start ``d0``; inf where the flow never gets there."""
    u = np.asarray(u, dtype=float)
    out = np.full(u.shape, np.inf)
    r = np.array(cubic.r)
    on_root = np.flatnonzero(d0 == 0.0)
    if on_root.size:
        out[u == r[on_root[0]]] = 0.0
        return out
    a, _ = _basin(cubic, d0)
    u0 = r[a] + d0[a]
    # reachable: between the start and the attractor (attractor itself excluded)
    lo, hi = (u0, r[a]) if u0 < r[a] else (r[a], u0)
    ok = (u >= lo) & (u <= hi) & (u != r[a])
    d = u[ok][None, :] - r[:, None]
    out[ok] = np.maximum(_time_between(cubic, d0, d), 0.0)
    out[u == u0] = 0.0
    return out


def _trajectory(cubic: _Cubic, t: NDArray[np.float64], d0: NDArray[np.float64]) -> NDArray:
    """U(t) from the start with root distances ``d0``, by safeguarded Newton in ``z``.

    ``z`` parametrises the path so that ``t(z)`` is smooth and asymptotically linear at both ends
    (exponential departure from the repeller, exponential approach to the attractor):
    between a repeller ``rb`` and attractor ``ra``, ``u - ra = (rb - ra) expit(-z)``,
    ``u - rb = (ra - rb) expit(z)``; beyond the outer roots ``u - ra = (u0 - ra) exp(-z)``.
    ``dt/dz`` is then explicit and bounded, which gives the bracket.
    """
    t = np.asarray(t, dtype=float)
    r = np.array(cubic.r)
    if np.any(d0 == 0.0):
        return np.full(t.shape, r[np.flatnonzero(d0 == 0.0)[0]])
    a, b = _basin(cubic, d0)
    beta = cubic.beta
    others = [i for i in range(3) if i != a]

    if b is not None:
        c = next(i for i in range(3) if i not in (a, b))
        g_ba = cubic.gap[b, a]  # rb - ra

        def dist(z: NDArray) -> NDArray:
            # distances of u(z) to all three roots; the two ends from the logistic directly
            da = g_ba * _expit(-z)
            db = -g_ba * _expit(z)
            d = np.empty((3,) + z.shape)
            d[a], d[b] = da, db
            d[c] = da + cubic.gap[a, c]
            return d

        def slope(d: NDArray) -> NDArray:
            return -1.0 / (g_ba * beta * d[c])

        z0 = math.log(-d0[b] / g_ba) - math.log(d0[a] / g_ba)
        dc_ext = np.abs([cubic.gap[a, c], cubic.gap[b, c]])
        s_min = 1.0 / (abs(g_ba) * beta * dc_ext.max())
        s_max = 1.0 / (abs(g_ba) * beta * dc_ext.min())
    else:
        da0 = d0[a]

        def dist(z: NDArray) -> NDArray:
            da = da0 * np.exp(-z)
            d = np.empty((3,) + z.shape)
            d[a] = da
            for i in others:
                d[i] = da + cubic.gap[a, i]
            return d

        def slope(d: NDArray) -> NDArray:
            return 1.0 / (beta * d[others[0]] * d[others[1]])

        z0 = 0.0
        # |u - r_i| over the path lies between |ra - r_i| and |u0 - r_i|
        p_near = abs(cubic.gap[a, others[0]] * cubic.gap[a, others[1]])
        p_far = abs(d0[others[0]] * d0[others[1]])
        s_min, s_max = 1.0 / (beta * p_far), 1.0 / (beta * p_near)

    finite = np.isfinite(t) & (t > 0.0)
    tf = t[finite]
    lo = z0 + tf / s_max
    hi = z0 + tf / s_min
    z = lo.copy()  # t(z) is concave or convex; from the bracket end Newton converges fast
    for _ in range(_MAX_NEWTON):
        d = dist(z)
        g = _time_between(cubic, d0, d) - tf
        lo = np.where(g < 0.0, z, lo)
        hi = np.where(g > 0.0, z, hi)
        step = g / slope(d)
        z_new = z - step
        # stop at rounding level of z or of t (t carries ~1e-16 relative error of its own)
        converged = (np.abs(step) <= 1e-14 * np.maximum(1.0, np.abs(z))) | (
            np.abs(g) <= 1e-14 * (1.0 + tf)
        )
        outside = (z_new < lo) | (z_new > hi)
        z = np.where(outside & ~converged, 0.5 * (lo + hi), z_new)
        if np.all(converged):
            break
    u = np.empty(t.shape)
    u0 = r[a] + d0[a]
    u[finite] = r[a] + dist(z)[a]
    u[t == 0.0] = u0
    u[np.isinf(t) & (t > 0)] = r[a]
    u[np.isnan(t)] = np.nan
    if np.any(t < 0.0):
        raise ValueError("trajectory: times must be >= 0")
    return u


def _expit(z: NDArray) -> NDArray:
    """Logistic ``1 / (1 + exp(-z))`` without overflow."""
    e = np.exp(-np.abs(z))
    return np.where(z >= 0.0, 1.0 / (1.0 + e), e / (1.0 + e))


def _start(cubic: _Cubic, u0: float | None, delta: float | None) -> NDArray[np.float64]:
    if delta is not None:
        return cubic.distances_from_mid(-float(delta))
    return cubic.distances(float(u0))


def time_to(u: ArrayLike, beta: float, u0: float) -> NDArray[np.float64]:
    """Closed-form time (dimensionless) for ``U`` to go from ``u0`` to each ``u``.

    Shape of ``u``; ``inf`` where the flow from ``u0`` never reaches ``u`` (other side of ``u0``,
    past the attractor, or the attractor itself).
    """
    cubic = _Cubic.of(beta)
    return _time_to_level(cubic, cubic.distances(u0), np.asarray(u, dtype=float))


def trajectory(t: ArrayLike, beta: float, u0: float) -> NDArray[np.float64]:
    """``U(t)`` for ``U(0) = u0``, closed form (no ODE integration); ``t >= 0`` of any shape."""
    cubic = _Cubic.of(beta)
    return _trajectory(cubic, np.asarray(t, dtype=float), cubic.distances(u0))


def snap_trajectory(t: ArrayLike, beta: float, delta: float) -> NDArray[np.float64]:
    """``U(t)`` for ``U(0) = u_mid - delta``: the creep and snap towards ``u_down`` for delta > 0.

    ``delta`` is carried exactly (not rounded into ``u_mid - delta``), so tiny offsets keep their
    full relative precision. Negative delta creeps up to ``u_up`` instead.
    """
    cubic = _Cubic.of(beta)
    return _trajectory(cubic, np.asarray(t, dtype=float), _start(cubic, None, delta))


def crossing_time(beta: float, u0: float, level: float) -> float:
    """Time at which ``U(t)`` from ``U(0) = u0`` reaches ``level`` (``inf`` if never)."""
    return float(time_to(np.array([level]), beta, u0)[0])


def snap_crossing_time(beta: float, delta: float, level: float) -> float:
    """Time at which the snap from ``u_mid - delta`` reaches ``level`` (``delta`` kept exact)."""
    cubic = _Cubic.of(beta)
    return float(_time_to_level(cubic, _start(cubic, None, delta), np.array([level]))[0])


@dataclass(frozen=True)
class PhysicalTruss:
    """The full viscoelastic von Mises truss of the paper's ESI, in physical units.

    ``c dU/dt = -K U + K d0 U / sqrt(a**2 + U**2) - k (U + b)``: ``K`` (N/m, the two inclined
    springs ``K/2``), ``k`` (N/m, the pre-strained spring), ``b`` (m, its offset), ``d0`` (m,
    natural length of the springs ``K/2``), ``a`` (m, half the distance of the fixed joints),
    ``c`` (N s/m, dashpot). The cubic reduction expands the square root to third order about
    ``U = 0``.
    """

    K: float
    k: float
    b: float
    d0: float
    a: float
    c: float

    def __post_init__(self) -> None:
        for name in ("K", "k", "d0", "a", "c"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"PhysicalTruss: {name} must be > 0, got {getattr(self, name)!r}")
        if not self.alpha > 0.0:
            raise ValueError(
                f"PhysicalTruss: alpha = (-K - k) a + K d0 = {self.alpha!r} must be > 0 "
                "(the straight configuration must be unstable for a snap-through truss)"
            )

    @property
    def alpha(self) -> float:
        """``(-K - k) a + K d0`` (N): the net linear stiffness times ``a``."""
        return (-self.K - self.k) * self.a + self.K * self.d0

    @property
    def beta(self) -> float:
        """``K k**2 b**2 d0 / (2 alpha**3)`` (dimensionless)."""
        return self.K * self.k**2 * self.b**2 * self.d0 / (2.0 * self.alpha**3)

    @property
    def u_scale(self) -> float:
        """Displacement scale ``k a b / alpha`` (m): ``U = u_scale * U_bar``."""
        return self.k * self.a * self.b / self.alpha

    @property
    def tau(self) -> float:
        """Time scale ``c a / alpha`` (s): ``t = tau * t_bar``."""
        return self.c * self.a / self.alpha

    def rate(self, u: ArrayLike) -> NDArray[np.float64] | float:
        """The full nonlinear ``dU/dt`` (m/s) at displacement ``u`` (m), any shape."""
        u = np.asarray(u, dtype=float)
        force = -self.K * u + self.K * self.d0 * u / np.sqrt(self.a**2 + u**2) \
            - self.k * (u + self.b)
        return force / self.c
