"""Kink speed from snap times of exact chain solutions with noise (DESIGN section 4 and 6)."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.kink import fit_kink
from models.chain import simulate_chain
from models.fronts import discrete_front_speed

BETA, L, N_CELLS, H = 0.05, np.sqrt(0.3), 12, 2.0
TAU_S, PITCH_MM = 6.0, 13.0
X_MM = np.arange(N_CELLS) * PITCH_MM
SNAP_SE_S = 0.03  # about the events' stderr at strain noise 0.001, 10 fps


@pytest.fixture(scope="module")
def steady_speed_mm_s() -> float:
    """The discrete kink's steady speed in a long chain (cells per unit time), in mm/s."""
    front = discrete_front_speed(BETA, L)
    assert not front.pinned
    return front.speed * PITCH_MM / TAU_S


def _snap_times(touched: int) -> np.ndarray:
    sol = simulate_chain(BETA, L, N_CELLS, np.linspace(0.0, 120.0, 241), h=H, touched=(touched,))
    assert sol.success
    return sol.crossing_times * TAU_S


@pytest.fixture(scope="module")
def snaps():
    return {k: _snap_times(k) for k in (1, 6, 12)}


@pytest.mark.parametrize("touched, direction", [(1, 1), (12, -1), (6, 0)])
def test_speed_within_one_percent_with_noise(snaps, steady_speed_mm_s, touched, direction):
    t_true = snaps[touched]
    exact = fit_kink(X_MM, t_true).speed_mm_s
    if direction:
        # from an end: the interior cells of the 12-cell chain run at the long chain's speed
        assert exact == pytest.approx(steady_speed_mm_s, rel=2e-3)
    else:
        # a V in a 12-cell chain: arms of 3 and 4 cells, still launching (1.3 % fast); the
        # measured quantity is the interior slope itself
        assert exact == pytest.approx(steady_speed_mm_s, rel=0.02)
    rng = np.random.default_rng(touched)
    for _ in range(10):
        t = t_true + rng.normal(0.0, SNAP_SE_S, N_CELLS)
        k = fit_kink(X_MM, t, np.full(N_CELLS, SNAP_SE_S))
        assert k.speed_mm_s == pytest.approx(exact, rel=0.01)
        assert k.direction == direction and k.origin_cell == touched and not k.pinned
        assert k.onset_s == pytest.approx(t[touched - 1])
        assert k.ci95[0] < k.speed_mm_s < k.ci95[1]
        # at 0.03 s the third cell from a free end already runs early: at most a scatter note
        assert all("scatter" in w for w in k.warnings)
    # the touched cell and the two cells at each end are left out
    expected = np.ones(N_CELLS, bool)
    expected[[0, 1, N_CELLS - 2, N_CELLS - 1, touched - 1]] = False
    np.testing.assert_array_equal(k.used, expected)


def test_interval_covers_the_truth_at_95_percent():
    speed, onset = 0.45, 20.0
    t_true = onset + X_MM / speed
    rng = np.random.default_rng(0)
    hits, pulls = 0, []
    n = 400
    for _ in range(n):
        se = rng.uniform(0.5, 2.0, N_CELLS) * SNAP_SE_S  # per-cell stderr, honest
        k = fit_kink(X_MM, t_true + rng.normal(0.0, se), se)
        hits += k.ci95[0] <= speed <= k.ci95[1]
        pulls.append((k.speed_mm_s - speed) / k.stderr)
    assert 0.925 <= hits / n <= 0.975  # binomial sd 0.011
    assert 0.85 < np.std(pulls) < 1.15


def test_without_stderr_the_scatter_sets_the_uncertainty(snaps, steady_speed_mm_s):
    rng = np.random.default_rng(5)
    k = fit_kink(X_MM, snaps[1] + rng.normal(0.0, SNAP_SE_S, N_CELLS))
    assert k.speed_mm_s == pytest.approx(steady_speed_mm_s, rel=0.01)
    assert 0.0 < k.stderr < 0.01 * k.speed_mm_s


def test_a_wild_snap_time_is_downweighted(snaps, steady_speed_mm_s):
    t = snaps[1] + np.random.default_rng(2).normal(0.0, SNAP_SE_S, N_CELLS)
    t[6] += 3.0  # one cell's snap time 100 stderr off (a missed frame range)
    k = fit_kink(X_MM, t, np.full(N_CELLS, SNAP_SE_S))
    assert k.speed_mm_s == pytest.approx(steady_speed_mm_s, rel=0.01)
    assert any("scatter" in w for w in k.warnings)


def test_local_speed_is_steady_inside_and_rises_at_the_free_end(snaps, steady_speed_mm_s):
    k = fit_kink(X_MM, snaps[1])
    local = k.local_speed_mm_s
    assert np.isnan(local[0])  # the origin
    np.testing.assert_allclose(local[3:9], steady_speed_mm_s, rtol=0.01)
    # near a free end the kink speeds up by 20 to 150 % (DESIGN section 4)
    assert 1.2 < local[-1] / steady_speed_mm_s < 2.5
    v = fit_kink(X_MM, snaps[6]).local_speed_mm_s
    assert np.isnan(v[5]) and np.all(np.isfinite(np.delete(v, 5)))


@pytest.mark.parametrize("n_snapped", [0, 1, 2])
def test_pinned_strip_gives_no_speed(snaps, n_snapped):
    t = np.full(N_CELLS, np.nan)
    t[:n_snapped] = snaps[1][:n_snapped]
    k = fit_kink(X_MM, t, np.full(N_CELLS, SNAP_SE_S))
    assert k.pinned and k.speed_mm_s is None and k.stderr is None and k.ci95 is None
    assert any("pinned" in w or "no cell" in w for w in k.warnings)
    values = k.values()
    assert values["speed_mm_s"] == {"value": None, "stderr": None}
    assert "n/a" in k.report()
    if n_snapped:
        assert k.origin_cell == 1 and values["onset_s"]["value"] == pytest.approx(t[0])


def test_a_kink_that_stops_is_reported(snaps, steady_speed_mm_s):
    t = snaps[1].copy()
    t[7:] = np.nan  # cells 8..12 never snap
    k = fit_kink(X_MM, t, np.full(N_CELLS, SNAP_SE_S))
    assert not k.pinned and k.speed_mm_s == pytest.approx(steady_speed_mm_s, rel=0.01)
    assert any("never snapped" in w for w in k.warnings)
    t[4:] = np.nan  # only cells 1..4 snap: two interior cells (3, 4), no stderr possible
    k = fit_kink(X_MM, t)
    assert k.stderr is None and any("without stderr" in w for w in k.warnings)
    t[3:] = np.nan  # cells 1..3: one interior cell, no steady speed
    k = fit_kink(X_MM, t)
    assert k.speed_mm_s is None and not k.pinned
    assert any("interior" in w for w in k.warnings)


def test_disordered_snaps_are_flagged(snaps):
    t = snaps[1].copy()
    t[[5, 6]] = t[[6, 5]]
    k = fit_kink(X_MM, t)
    assert any("do not increase" in w for w in k.warnings)


def test_subset_of_cells_and_bad_shapes():
    cells = np.arange(2, N_CELLS + 1, 2)  # even cells only, as in the paper's figure
    x = (cells - 1) * PITCH_MM
    t = 10.0 + x / 0.45
    k = fit_kink(x, t, cells=cells, n_cells=N_CELLS)
    assert k.speed_mm_s == pytest.approx(0.45, rel=1e-9)
    np.testing.assert_array_equal(cells[k.used], [4, 6, 8, 10])
    with pytest.raises(ValueError, match="equal length"):
        fit_kink(x, t[:-1])
    with pytest.raises(ValueError, match="cells"):
        fit_kink(x, t, cells=cells[:-1])


def test_interior_cells_at_one_distance_give_no_speed():
    # a V from cell 5 of 9 where only its two neighbours count as interior: one distance, no line
    x = np.arange(9) * 13.0
    t = np.array([np.nan, np.nan, np.nan, 20.0, 0.0, 20.0, np.nan, np.nan, np.nan])
    res = fit_kink(x, t, np.full(9, 0.1))
    assert res.speed_mm_s is None and res.stderr is None
    assert any("one distance" in w for w in res.warnings)


def test_snaps_unseen_in_gaps_keep_their_weight():
    """Fast snaps (tau 0.2 s at 10 fps: a rise of about 12 frames) with 2 to 8 frames missing
    over three interior cells' crossings, as detect_snaps times them: each keeps a stderr
    (the gap's), so the fit stays weighted. When the events gave those cells no stderr, the
    fit fell back to the scatter in 21 of 30 seeds and the speed's rms error was 0.60 %
    (0.12 % now, as 0.09 % without gaps)."""
    from fitting.events import detect_snaps
    from models.truss import roots

    tau, fps, noise = 0.2, 10.0, 0.001
    u_down, _, u_up = roots(BETA)
    t_s = np.arange(0.0, 12.0, 1.0 / fps)
    sol = simulate_chain(BETA, L, N_CELLS, t_s / tau, h=H, touched=(1,),
                         level=0.5 * (u_up + u_down))
    strain = 0.12 / (u_up - u_down) * (sol.u - u_up)
    truth = fit_kink(X_MM, sol.crossing_times * tau).speed_mm_s
    errors = []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        y = strain + rng.normal(0.0, noise, strain.shape)
        for j in rng.choice(np.arange(3, 10), 3, replace=False):
            gap = int(rng.integers(2, 9))
            k = int(np.floor(sol.crossing_times[j] * tau * fps)) + 1 - int(rng.integers(0, gap))
            y[k : k + gap, j] = np.nan
        ev = detect_snaps(t_s, y, threshold=0.06, sigma=noise)
        k = fit_kink(X_MM, np.array([e.t_snap for e in ev]), np.array([e.stderr for e in ev]))
        assert not any("stderr missing" in w for w in k.warnings)
        errors.append(k.speed_mm_s / truth - 1.0)
    assert np.sqrt(np.mean(np.square(errors))) < 0.003
