"""Snap times against the exact crossings of model solutions (DESIGN section 4 and 6)."""

from __future__ import annotations

import numpy as np
import pytest
from correlated_noise import ar1

from fitting.events import detect_snap, detect_snaps
from models.chain import simulate_chain
from models.truss import roots, snap_crossing_time, snap_trajectory

BETA, L2, N_CELLS = 0.05, 0.3, 12
TAU_S, FPS, JUMP, THRESHOLD, NOISE = 6.0, 10.0, 0.12, 0.06, 0.001
N_SEEDS = 25


@pytest.fixture(scope="module")
def strip():
    """The issue's bar: 12 cells, tau 6 s, 10 fps, strain jump 0.12 (negative strain, so that
    |strain| matters), threshold 0.06 at the middle of the jump. Truth: the root-found crossing
    of U = (u_up + u_down) / 2, which is exactly |strain| = 0.06."""
    u_down, _, u_up = roots(BETA)
    t_s = np.arange(0.0, 340.0, 1.0 / FPS)
    sol = simulate_chain(BETA, np.sqrt(L2), N_CELLS, t_s / TAU_S, h=2.0, touched=(1,),
                         level=0.5 * (u_up + u_down))
    assert sol.success and np.all(np.isfinite(sol.crossing_times))
    strain = JUMP / (u_up - u_down) * (sol.u - u_up)  # 0 -> -0.12
    return t_s, strain, sol.crossing_times * TAU_S


@pytest.fixture(scope="module")
def noisy_events(strip):
    t_s, strain, truth = strip
    t_fit, stderr, t_raw = [], [], []
    for seed in range(N_SEEDS):
        y = strain + np.random.default_rng(seed).normal(0.0, NOISE, strain.shape)
        found = detect_snaps(t_s, y, threshold=THRESHOLD)
        assert all(e.snapped for e in found)
        t_fit.append([e.t_snap for e in found])
        stderr.append([e.stderr for e in found])
        t_raw.append(t_s[np.argmax(np.abs(y) >= THRESHOLD, axis=0)])
    return np.array(t_fit), np.array(stderr), np.array(t_raw), truth


def test_snap_times_within_one_frame_where_raw_crossings_are_frames_off(noisy_events):
    t_fit, _, t_raw, truth = noisy_events
    err = np.abs(t_fit - truth) * FPS  # frames
    raw = np.abs(t_raw - truth) * FPS
    # the first noisy frame past the threshold is frames off (the bar's premise)
    assert np.mean(raw) > 1.5 and np.quantile(raw, 0.9) > 3.0
    assert np.mean(err <= 1.0) >= 0.99
    assert err.max() < 1.5
    assert np.sqrt(np.mean(err**2)) < 0.45


def test_stderr_covers_the_truth_at_its_stated_level(noisy_events):
    t_fit, stderr, _, truth = noisy_events
    assert np.all(np.isfinite(stderr)) and np.all(stderr > 0)
    pull = (t_fit - truth) / stderr
    # 300 events: binomial sd of the 1-sigma coverage is 0.027
    assert 0.60 <= np.mean(np.abs(pull) < 1.0) <= 0.77
    assert np.mean(np.abs(pull) < 2.0) >= 0.92
    assert 0.8 < np.std(pull) < 1.2


def test_stderr_covers_the_truth_in_time_correlated_noise(strip):
    # Tracked strain errors persist from frame to frame (H.264's GOP, a dot moving over
    # texture): AR(1) noise of lag-one 0.9 with the same marginal sd. The lag-one inflation
    # (1 + rho) / (1 - rho) of the window's residuals (the fit absorbs the slow part of the
    # noise, so they understate it) gave rms z 1.79, 78 % within 2 stderr over 10 seeds; with
    # the noise matched after the fit (fitting._stats.time_correlated_covariance) 1.00, 92 %.
    t_s, strain, truth = strip
    z = []
    for seed in range(8):
        found = detect_snaps(t_s, strain + ar1(strain.shape, 0.9, NOISE, seed),
                             threshold=THRESHOLD, sigma=NOISE)
        z.extend((e.t_snap - tr) / e.stderr for e, tr in zip(found, truth, strict=True))
    z = np.array(z)
    assert 0.8 < np.sqrt(np.mean(z**2)) < 1.25, np.sqrt(np.mean(z**2))
    assert np.mean(np.abs(z) < 2.0) >= 0.9


def test_offset_sigma_covers_the_noise_of_a_single_reference_frame(strip):
    # A tracker's strain d / d_ref - 1 with d_ref from one frame carries that frame's noise in
    # every sample: an offset of about the per-frame noise, i.e. noise / slope in time.
    t_s, strain, truth = strip
    pulls, pulls_without = [], []
    for seed in range(10):
        e = np.random.default_rng(100 + seed).normal(0.0, NOISE, strain.shape)
        y = (1.0 + strain) * (1.0 + e) / (1.0 + e[0]) - 1.0
        for off, out in ((NOISE, pulls), (0.0, pulls_without)):
            found = detect_snaps(t_s, y, threshold=THRESHOLD, offset_sigma=off)
            out.append([(f.t_snap - tr) / f.stderr for f, tr in zip(found, truth, strict=True)])
    pulls, pulls_without = np.abs(pulls), np.abs(pulls_without)
    assert np.mean(pulls < 2.0) >= 0.9 and 0.55 <= np.mean(pulls < 1.0) <= 0.8
    assert np.mean(pulls_without < 2.0) < 0.5  # the white-noise stderr alone is far too small


def test_gain_sigma_covers_a_scale_error_of_each_series(strip):
    # A static texture under a tracker's moving dots scales each cell's strain by 1 + kappa
    # for the whole clip: at the threshold an offset kappa x threshold, the same in every
    # frame near the crossing, which no fit of the window sees.
    t_s, strain, truth = strip
    rng = np.random.default_rng(7)
    pulls, pulls_without = [], []
    for _ in range(8):
        kappa = rng.normal(0.0, 0.03, N_CELLS)
        y = strain * (1.0 + kappa) + rng.normal(0.0, NOISE, strain.shape)
        for gain, out in ((0.03, pulls), (0.0, pulls_without)):
            found = detect_snaps(t_s, y, threshold=THRESHOLD, gain_sigma=gain)
            out.append([(f.t_snap - tr) / f.stderr for f, tr in zip(found, truth, strict=True)])
    pulls, pulls_without = np.abs(pulls), np.abs(pulls_without)
    assert np.mean(pulls < 2.0) >= 0.9 and 0.8 <= np.sqrt(np.mean(pulls**2)) <= 1.25
    assert np.mean(pulls_without < 2.0) < 0.5
    # a scale error leaves a crossing of 0 (psi's) where it is
    y = strain[:, 0] + 0.03
    plain = detect_snap(t_s, y, level=0.03 - JUMP / 2)
    assert detect_snap(t_s, y, level=0.0, gain_sigma=0.5).stderr == detect_snap(
        t_s, y, level=0.0).stderr
    assert detect_snap(t_s, y, level=0.03 - JUMP / 2, gain_sigma=0.01).stderr > plain.stderr


def test_noise_free_crossing_is_exact(strip):
    t_s, strain, truth = strip
    found = detect_snaps(t_s, strain, threshold=THRESHOLD, sigma=NOISE)
    err = np.array([e.t_snap for e in found]) - truth
    assert np.abs(err).max() * FPS < 0.2
    assert all(e.sign == -1 and e.slope < 0 for e in found)


def test_nan_gaps_and_variable_frame_rate(strip):
    t_s, strain, truth = strip
    rng = np.random.default_rng(7)
    # jittered presentation times (a phone's variable frame rate); the model at those times
    t_vfr = t_s + rng.uniform(-0.03, 0.03, t_s.size)
    t_vfr[0] = 0.0
    y = np.column_stack([np.interp(t_vfr, t_s, strain[:, j]) for j in range(N_CELLS)])
    y += rng.normal(0.0, NOISE, y.shape)
    y[rng.random(y.shape) < 0.05] = np.nan  # dropped detections
    k = int(truth[5] * FPS)
    y[k - 15 : k + 10, 5] = np.nan  # a 2.5 s gap right over cell 6's crossing
    found = detect_snaps(t_vfr, y, threshold=THRESHOLD)
    err = np.abs(np.array([e.t_snap for e in found]) - truth) * FPS
    assert all(e.snapped for e in found)
    assert np.all(err < 1.5)
    assert found[5].stderr > np.median([e.stderr for e in found])  # the gap costs precision


def test_cell_psi_zero_crossing_of_the_truss():
    beta, tau, delta, A, B = 0.05, 2.0, 1e-3, 12.0, 7.5  # psi from +20 to -25 deg
    t_s = np.arange(0.0, 40.0, 0.1)
    psi = A + B * snap_trajectory(t_s / tau, beta, delta)
    truth = tau * snap_crossing_time(beta, delta, -A / B)
    errs = []
    for seed in range(10):
        y = psi + np.random.default_rng(seed).normal(0.0, 0.45, t_s.size)
        ev = detect_snap(t_s, y, level=0.0)
        assert ev.snapped and ev.sign == -1
        errs.append((ev.t_snap - truth) / 0.1)
    assert np.max(np.abs(errs)) < 1.0


def test_never_snapping_and_noise_only_series_are_reported_as_such():
    t_s = np.arange(0.0, 100.0, 0.1)
    rng = np.random.default_rng(3)
    creep = 0.03 * (1 - np.exp(-t_s / 30.0)) + rng.normal(0, NOISE, t_s.size)
    ev = detect_snap(t_s, creep, threshold=THRESHOLD)
    assert not ev.snapped and np.isnan(ev.t_snap) and np.isnan(ev.stderr)
    assert "threshold" in ev.message
    flat = rng.normal(0, 0.3, t_s.size)  # psi hovering at zero
    ev = detect_snap(t_s, flat, level=0.0)
    assert not ev.snapped and "level" in ev.message
    ev = detect_snap(t_s[:5], creep[:5], threshold=THRESHOLD)
    assert not ev.snapped and "finite samples" in ev.message
    all_nan = np.full(t_s.size, np.nan)
    assert not detect_snap(t_s, all_nan, threshold=THRESHOLD).snapped


def test_hysteresis_ignores_a_spike_and_a_noise_excursion_before_the_snap(strip):
    t_s, strain, truth = strip
    y = strain[:, 3] + np.random.default_rng(11).normal(0, NOISE, t_s.size)
    y[200:202] = -0.2  # a two-frame tracking glitch far past the threshold
    y[400:420] = -0.07  # a short excursion that falls back
    ev = detect_snap(t_s, y, threshold=THRESHOLD)
    assert abs(ev.t_snap - truth[3]) * FPS < 1.0


def test_reference_index_skips_samples_before_the_reference(strip):
    t_s, strain, truth = strip
    y = strain[:, 2].copy()
    y[:50] = -0.1  # before the reference frame the strain means nothing
    ev = detect_snap(t_s, y, threshold=THRESHOLD, reference_index=50)
    assert abs(ev.t_snap - truth[2]) * FPS < 0.2
    assert ev.index == int(round(truth[2] * FPS))
    ev = detect_snap(t_s, y, threshold=THRESHOLD)  # past the threshold from the first frame
    assert not ev.snapped and "reference frame" in ev.message


def test_bad_arguments_raise():
    t = np.arange(10.0)
    with pytest.raises(ValueError, match="equal length"):
        detect_snap(t, np.zeros(9), threshold=0.06)
    with pytest.raises(ValueError, match="threshold"):
        detect_snap(t, np.zeros(10))
    with pytest.raises(ValueError, match="Y must be"):
        detect_snaps(t, np.zeros(10), threshold=0.06)


def test_per_sample_noise_weights_the_crossing_and_covers_it():
    """psi's error grows near a face-on crossing (30 times here): with each sample's own noise
    the local fit is weighted by it and its stderr covers the truth (one noise level for the
    series: 0.83 of 60 seeds within 2 stderr)."""
    t = np.arange(1000) / 10.0
    true = -10.0 * np.tanh((t - 50.0) / 8.0)
    sd = 0.05 + 1.5 * np.exp(-(((t - 50.0) / 4.0) ** 2))
    covered, errors = [], []
    for seed in range(60):
        y = true + np.random.default_rng(seed).normal(0.0, 1.0, t.size) * sd
        ev = detect_snap(t, y, level=0.0, sigma=sd)
        covered.append(abs(ev.t_snap - 50.0) < 2 * ev.stderr)
        errors.append(ev.t_snap - 50.0)
    assert np.mean(covered) >= 0.9
    assert np.sqrt(np.mean(np.square(errors))) < 0.25  # s: 2.5 frames at 10 fps
    Y = np.column_stack([true, true])
    both = detect_snaps(t, Y, level=0.0, sigma=np.column_stack([sd, sd]))
    assert both[0].t_snap == both[1].t_snap == detect_snap(t, true, level=0.0, sigma=sd).t_snap


@pytest.fixture(scope="module")
def fast_snaps():
    """Chain snaps at 10 fps with tau 0.2, 0.6 and 2 s: a rise (jump over slope at the
    crossing) of about 12, 34 and 110 frames, the fast ones where a tracker loses the dot in
    the snap's blur. Truth: the root-found crossing of |strain| = 0.06."""
    u_down, _, u_up = roots(BETA)
    out = []
    for tau in (0.2, 0.6, 2.0):
        t_s = np.arange(0.0, 60.0 * tau, 1.0 / FPS)
        sol = simulate_chain(BETA, np.sqrt(L2), N_CELLS, t_s / tau, h=2.0, touched=(1,),
                             level=0.5 * (u_up + u_down))
        out.append((t_s, JUMP / (u_up - u_down) * (sol.u - u_up), sol.crossing_times * tau))
    return out


def _gapped(t_s, series, truth, gap, rng):
    """The series with `gap` frames missing somewhere over its crossing."""
    y = series + rng.normal(0.0, NOISE, t_s.size)
    k = int(np.floor(truth * FPS)) + 1 - int(rng.integers(0, gap))
    y[k : k + gap] = np.nan
    return y, t_s[k - 1], t_s[k + gap]


def test_a_crossing_inside_a_gap_gets_a_stderr_that_covers_it(fast_snaps):
    """1 to 10 frames missing over the crossing (the dot lost in the blur, a covered frame):
    the local fit found no rising root in up to 31 of 40 fast snaps (stderr NaN) and, where it
    gave a stderr, rms pulls up to 4.5. Now every event has one, the estimate lies inside the
    gap, and the truth is within 2 stderr in at least 90 % of events at each rise time."""
    for t_s, strain, truth in fast_snaps:
        pulls, inside = [], []
        for gap in range(1, 11):
            for seed in range(8):
                rng = np.random.default_rng(1000 * gap + seed)
                j = 3 + seed % 6
                y, lo, hi = _gapped(t_s, strain[:, j], truth[j], gap, rng)
                ev = detect_snap(t_s, y, threshold=THRESHOLD, sigma=NOISE)
                assert ev.snapped and np.isfinite(ev.stderr) and ev.stderr > 0
                pulls.append((ev.t_snap - truth[j]) / ev.stderr)
                inside.append(lo - 0.5 / FPS <= ev.t_snap <= hi + 0.5 / FPS)
        pulls = np.abs(pulls)
        assert np.all(inside)
        assert np.mean(pulls < 2.0) >= 0.9
        assert 0.6 < np.sqrt(np.mean(pulls**2)) < 1.4


def test_a_long_gap_over_a_fast_snap_gives_the_gap_itself():
    """A step within one frame, 8 frames unseen around it: the midpoint, gap / sqrt(12)."""
    t_s = np.arange(200) / FPS
    y = np.where(t_s < 10.03, 0.0, -0.12) + np.random.default_rng(5).normal(0, NOISE, 200)
    y[97:105] = np.nan  # samples 96 (t 9.6 s) and 105 (10.5 s) bracket the step
    ev = detect_snap(t_s, y, threshold=THRESHOLD, sigma=NOISE)
    assert abs(ev.t_snap - 10.05) < 0.01
    assert abs(ev.stderr - 0.9 / np.sqrt(12.0)) < 0.01
    assert "gap of 8" in ev.message
