"""Chain fit of strip kymographs: exact chain solutions plus noise (issue 5, DESIGN 2, 4, 5).

The full sweeps (20 noise seeds, 50 random truths) are in benchmarks/fitting.py with their
figures in benchmarks/RESULTS.md; here a smaller sweep of the same kind, which fails if the
stderr are not honest or the default starts do not converge.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from correlated_noise import ar1

from fitting.chain_fit import chain_strain, fit_chain
from fitting.kink import fit_kink
from models.chain import simulate_chain
from models.truss import roots

_BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "fitting.py"
_spec = importlib.util.spec_from_file_location("_bench_fitting", _BENCH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

SIGMA = bench.SIGMA
PITCH_MM = 13.0
NAMES = ("beta", "L", "tau_s")
# One start where a test is about the stderr, not the starts: the one the default grid picks
# on these strips (the same fits to the last digit, or to 3 digits of every z, for about half
# the work); the bar case, the random truths and the hard cases keep the default grid.
ONE_START = (0.045,)


def _truth(**over) -> dict:
    truth = dict(bench.bar_truth(), **over)
    u_down, _, u_up = roots(truth["beta"])
    truth["g"] = bench.JUMP / (u_down - u_up)
    return truth


def _truth_speed_mm_s(truth: dict, n_cells: int = 12) -> float:
    """The true chain's steady speed: fitting.kink on its exact half-jump crossing times."""
    u_down, _, u_up = roots(truth["beta"])
    sol = simulate_chain(truth["beta"], truth["L"], n_cells, [0.0, 200.0], h=truth["h"],
                         touched=(truth["touched_cell"],), level=0.5 * (u_up + u_down))
    x = np.arange(n_cells) * PITCH_MM
    return fit_kink(x, sol.crossing_times * truth["tau_s"], n_cells=n_cells).speed_mm_s


@pytest.fixture(scope="module")
def bar_fits():
    truth = _truth()
    fits = []
    for seed in range(5):
        t, y = bench.synthetic_strip(truth, seed=seed)
        fits.append(fit_chain(t, y, sigma=SIGMA, touched_cell=1, pitch_mm=PITCH_MM))
    return truth, fits


def test_bar_case_within_5_percent(bar_fits):
    truth, fits = bar_fits
    for fit in fits:
        assert fit.success and fit.fitted
        v = fit.values()
        assert set(v) == {"beta", "L", "tau_s", "h", "g", "t_touch_s"}
        for name in NAMES:
            assert abs(v[name]["value"] / truth[name] - 1) < 0.05, (name, v[name])
        # the bar case is touched at its first frame
        assert abs(v["t_touch_s"]["value"]) < 2.5 * v["t_touch_s"]["stderr"], v["t_touch_s"]
        assert fit.touched_cell == 1
        assert fit.model_strain.shape == (1500, 12)


def test_bar_case_stderr_honest(bar_fits):
    # 2-stderr coverage per parameter over the seeds (the 20-seed sweep is in the benchmark):
    # at most one seed of five outside; stderr three times too small fails this
    truth, fits = bar_fits
    for name in (*NAMES, "h", "g"):
        z = [abs(f.values()[name]["value"] - truth[name]) / f.values()[name]["stderr"]
             for f in fits]
        assert sum(zi <= 2.0 for zi in z) >= 4, (name, z)
        # and not absurdly loose either: the errors are not all far inside 2 stderr
        assert max(z) > 0.3, (name, z)


def test_bar_case_kink_speed_and_model_choice(bar_fits):
    truth, fits = bar_fits
    speed = _truth_speed_mm_s(truth)
    for fit in fits:
        assert abs(fit.kink_speed_mm_s / speed - 1) < 0.01
        assert abs(fit.measured_kink_speed_mm_s / speed - 1) < 0.01
        assert fit.kink_speed_stderr_mm_s is not None and fit.kink_speed_stderr_mm_s > 0
        assert fit.preferred == "chain" and fit.bic < fit.line_bic - 100
        assert abs(fit.redchi - 1) < 0.05
    report = fits[0].report()
    for word in ("beta", "tau_s", "kink speed", "preferred", "chain"):
        assert word in report


@pytest.mark.parametrize("index", [0, 1])
def test_random_truths_converge(index):
    # the first two of the benchmark's 50 random truths (seed 1234): beta 0.137 with a bias just
    # above threshold, and beta 0.025; the benchmark runs all 50
    rng = np.random.default_rng(1234)
    for _ in range(index + 1):
        truth = bench.random_chain_truth(rng)
    t, y = bench.synthetic_strip(truth, seed=1000 + index)
    fit = fit_chain(t, y, sigma=SIGMA, touched_cell=truth["touched_cell"])
    params = {k: truth[k] for k in ("beta", "L", "tau_s", "h", "g")}
    model = chain_strain(t, **params, n_cells=12, touched_cell=truth["touched_cell"])
    chi2_truth = float(np.sum(((model - y) / SIGMA) ** 2))
    assert fit.redchi * (fit.n_points - 5) <= chi2_truth + bench.CONVERGED_DCHI2
    for name in NAMES:
        assert abs(fit.values()[name]["value"] / truth[name] - 1) < 0.05


def test_interior_touch_two_kinks():
    # touched cell 6: two kinks spread out (a V); the touched cell is found as the first to snap
    truth = _truth(touched_cell=6, h=4.5)  # h_c = 3.02 for an interior cell at L = 1
    t, y = bench.synthetic_strip(truth, seed=4)
    fit = fit_chain(t, y, sigma=SIGMA, pitch_mm=PITCH_MM)
    assert fit.touched_cell == 6
    for name in NAMES:
        assert abs(fit.values()[name]["value"] / truth[name] - 1) < 0.05
    assert abs(fit.kink_speed_mm_s / fit.measured_kink_speed_mm_s - 1) < 0.01


def test_beta_near_both_ends():
    for beta, h, tau in ((0.011, 7.5, 2.5), (0.145, 0.2, 3.0)):
        truth = _truth(beta=beta, h=h, tau_s=tau)
        t, y = bench.synthetic_strip(truth, seed=3, n_cells=8, n_frames=900)
        fit = fit_chain(t, y, sigma=SIGMA, touched_cell=1)
        assert fit.fitted
        v = fit.values()
        for name in NAMES:
            assert abs(v[name]["value"] / truth[name] - 1) < 0.05, (beta, name, v[name])
            assert v[name]["stderr"] is not None


def test_gaps_unsnapped_cells_and_estimated_sigma():
    truth = _truth()
    t, y = bench.synthetic_strip(truth, seed=11)
    rng = np.random.default_rng(5)
    y[rng.random(y.shape) < 0.1] = np.nan
    y[300:500, 4] = np.nan
    y[:, 8] = np.nan  # a cell never tracked
    t, y = t[:1250], y[:1250]  # the record ends before the last cell snaps
    fit = fit_chain(t, y, touched_cell=1, pitch_mm=PITCH_MM)
    assert abs(fit.sigma / SIGMA - 1) < 0.1
    assert any("estimated" in w for w in fit.warnings)
    v = fit.values()
    for name in NAMES:
        assert abs(v[name]["value"] / truth[name] - 1) < 0.05, (name, v[name])
    assert np.isfinite(fit.model_strain).all()  # the model covers masked samples too
    assert fit.n_points == int(np.isfinite(y).sum())


def test_no_kink_gives_warnings_not_numbers():
    pinned = _truth(L=math.sqrt(0.08), h=6.0)  # below the pinning threshold L_c^2 = 0.127
    t, y = bench.synthetic_strip(pinned, seed=0)
    fit = fit_chain(t, y, sigma=SIGMA, touched_cell=1)
    assert not fit.fitted and fit.values() == {} and fit.kink_speed_mm_s is None
    assert any("pinned" in w for w in fit.warnings)
    noise = SIGMA * np.random.default_rng(1).standard_normal((1500, 12))
    fit = fit_chain(t, noise)
    assert not fit.fitted and fit.values() == {}
    assert any("no cell snapped" in w for w in fit.warnings)
    # no bistable snap: every cell drifts linearly to 0.1; the chain cannot describe it
    drift = np.outer(t / t[-1], np.full(12, 0.1)) + noise
    fit = fit_chain(t, drift, sigma=SIGMA, max_nfev=100)
    assert not fit.fitted and fit.values() == {} and fit.kink_speed_mm_s is None
    assert any("does not describe" in w or "no travelling kink" in w for w in fit.warnings)
    # snaps in random order: no travelling kink. The chain runs into beta's bound and never
    # converges here: reduced chi-square 385 after 200 evaluations, 379 after the default
    # limit of 1000 (five times the time), the same verdict
    order = np.random.default_rng(3).permutation(12)
    steps = 0.12 / (1 + np.exp(-(t[:, None] - 20.0 - 9.0 * order[None, :]) / 2.0)) + noise
    fit = fit_chain(t, steps, sigma=SIGMA, max_nfev=200)
    assert not fit.fitted and fit.values() == {}
    assert any("does not describe" in w or "no travelling kink" in w for w in fit.warnings)
    assert "warnings" in fit.report()


def test_constant_speed_line_wins_on_line_data():
    # a kymograph made of identical logistic steps at constant speed: the line explains it, the
    # chain (creep, free-end speed-up, asymmetric snaps) cannot, and BIC must say so
    t = np.arange(900) / 10.0
    cells = np.arange(8)
    y = 0.12 / (1 + np.exp(-(t[:, None] - 10.0 - cells[None, :] * 8.0) / 2.0))
    y = y + SIGMA * np.random.default_rng(2).standard_normal(y.shape)
    # the chain need not converge on data it cannot explain: a short fit shows it is worse
    fit = fit_chain(t, y, sigma=SIGMA, touched_cell=1, max_nfev=60)
    assert fit.preferred == "line"
    assert fit.line_bic < fit.bic
    assert any("line" in w for w in fit.warnings)


def test_bad_input_raises_clearly():
    t = np.arange(10.0)
    with pytest.raises(ValueError, match="strain must be"):
        fit_chain(t, np.zeros((9, 3)))
    with pytest.raises(ValueError, match="touched_cell"):
        fit_chain(t, np.zeros((10, 3)), touched_cell=7)
    with pytest.raises(ValueError, match="increasing"):
        fit_chain(t[::-1], np.zeros((10, 3)))


def test_time_correlated_noise_widens_the_stderr():
    # noise correlated over ~20 frames (AR(1), rho 0.9) with its marginal sd given as sigma:
    # white-noise stderr is ~4x too small (seeds 0, 1: truth up to 3.3 and 7.0 stderr off).
    # With the Newey-West covariance (8 seeds: 75-100 % within 2 stderr per parameter, the
    # misses at 2.1-2.4), over 4 seeds: 3 of 4 z within 2 pooled, the median z of each
    # parameter at most 2, none beyond 3; stderr 3x too small fails this
    truth = _truth()
    z = []
    for seed in range(4):
        t, y = bench.synthetic_strip(truth, sigma=0.0, n_cells=8, n_frames=900)
        y = y + ar1(y.shape, 0.9, SIGMA, seed)
        fit = fit_chain(t, y, sigma=SIGMA, touched_cell=1, beta_grid=ONE_START)
        assert fit.fitted and fit.stderr_lag_frames is not None and fit.stderr_lag_frames > 5
        assert any("correlated in time" in w for w in fit.warnings)
        v = fit.values()
        z.append([abs(v[n]["value"] - truth[n]) / v[n]["stderr"] for n in (*NAMES, "h")])
    z = np.array(z)
    assert (z <= 2.0).mean() >= 0.75, z
    assert np.all(np.median(z, axis=0) <= 2.0), z
    assert np.all(z <= 3.0), z


def test_given_sigma_too_small_scales_the_stderr_up():
    truth = _truth()
    t, y = bench.synthetic_strip(truth, seed=2, n_cells=8, n_frames=900)
    honest = fit_chain(t, y, sigma=SIGMA, touched_cell=1, beta_grid=ONE_START)
    small = fit_chain(t, y, sigma=SIGMA / 2, touched_cell=1, beta_grid=ONE_START)
    assert honest.stderr_scale is None
    assert small.stderr_scale is not None and abs(small.stderr_scale - 2.0) < 0.1
    assert any("stderr scaled up" in w for w in small.warnings)
    for name in NAMES:
        a, b = honest.values()[name]["stderr"], small.values()[name]["stderr"]
        assert abs(b / a - 1) < 0.05, (name, a, b)


def test_per_cell_offsets_with_a_prior():
    # every cell's zero off by a constant (the reference frame's error, sd 3 sigma here):
    # the offsets are fitted back within their stderr and the chain stays within 5 %
    truth = _truth()
    t, y = bench.synthetic_strip(truth, seed=5, n_cells=8, n_frames=900)
    sd = 3 * SIGMA
    off = sd * np.random.default_rng(9).standard_normal(8)
    fit = fit_chain(t, y + off, sigma=SIGMA, touched_cell=1, offset_sigma=sd)
    assert fit.fitted and len(fit.offsets) == 8
    got = np.array([o["value"] for o in fit.offsets])
    err = np.array([o["stderr"] for o in fit.offsets])
    assert np.sum(np.abs(got - off) <= 2 * err) >= 7, (got, off, err)
    for name in NAMES:
        assert abs(fit.values()[name]["value"] / truth[name] - 1) < 0.05
    assert set(fit.values()) == {"beta", "L", "tau_s", "h", "g", "t_touch_s"}
    assert np.allclose(fit.model_strain[0], got, atol=5e-4)  # the model includes the offsets


def _lab_h264_strain(tmp_path, crf: int):
    """A six-cell lab-look strip (tests/tracking's lab_clip, 60 deg, 10 fps, 27 s) drawing the
    chain of the lab truth, encoded with libx264 at ``crf`` with keyframes every 2 s, tracked,
    and the codec's lag taken out as the track stage does: (t_s, strain, sigma, keyframe,
    touched cell, truth)."""
    from fitting.compression import lag_correction, measure_lag
    from tracking.dots import track_strip
    from tracking.frames import open_frames

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tracking"))
    from test_dots_synth import LabScene, encode_h264, lab_clip

    truth = {"beta": 0.05, "L": 1.0, "tau_s": 2.0, "h": 3.0}
    t = np.arange(270) / 10.0
    strain = chain_strain(t, **truth, g=0.0137, n_cells=6, touched_cell=1)
    look = LabScene(width=480, height=270, n_cells=6, dot_px=12.0, angle_deg=60.0, seed=2,
                    drift_px=(0.02, 0.01), stretch=0.0)
    frames, drawn, _ = lab_clip(look, strain)
    # the generator numbers the cells by the contract: the chain's cell 1 may be the last
    touched = int(np.argmin(np.abs(drawn - strain[:, :1]).mean(axis=0))) + 1
    video = encode_h264(frames, tmp_path / "clip.mp4", fps=10.0, crf=crf, keyint_s=2.0)
    source = open_frames(video)
    tracks = track_strip(source, n_cells=6)
    wide = tracks.pivot(index="frame", columns="cell", values="strain").to_numpy(float)
    var = (tracks["strain_stderr"] ** 2 - tracks["strain_ref_stderr"] ** 2).to_numpy()
    sigma = float(np.sqrt(np.nanmedian(var)))
    key = source.keyframes[: wide.shape[0]]
    lag = measure_lag(t, wide, key, sigma=sigma)
    wide = wide + lag_correction(t, wide, key, lag)[0]
    return t, wide, sigma, key, touched, truth


def test_lossy_video_stderr_allow_for_each_cells_codec_error(tmp_path):
    """Through H.264 each cell carries its own offset, gain and bend of the snap's shape, which
    moved L by 1.9 to 4 % on 10 fps lab-look strips (2.2 to 3.9 stderr): this clip's L is 2.6 %
    high, 2.5 stderr without the per-cell errors, within 2 with them (the leave-one-cell-out
    jackknife's stderr); the fit itself is the same."""
    t, y, sigma, key, touched, truth = _lab_h264_strain(tmp_path, crf=23)
    assert key.any() and not key.all()
    plain = fit_chain(t, y, sigma=sigma, touched_cell=touched, per_cell_errors=False,
                      beta_grid=ONE_START)
    lossy = fit_chain(t, y, sigma=sigma, touched_cell=touched, beta_grid=ONE_START)
    assert lossy.stderr_per_cell and not plain.stderr_per_cell
    assert any("leaving out one cell" in w for w in lossy.warnings)
    z_plain = (plain.values()["L"]["value"] - 1.0) / plain.values()["L"]["stderr"]
    assert z_plain > 2.0  # the problem this fixes: L high beyond its stated stderr
    for name, value in truth.items():
        q = lossy.values()[name]
        assert q["value"] == plain.values()[name]["value"]  # the fit itself is the same
        assert abs(q["value"] - value) < 2 * q["stderr"], (name, q)


def _per_cell_z(seeds, *, gain_sd: float, **options) -> np.ndarray:
    """|z| (seeds, beta L tau) of fits to the bar case (8 cells) with each cell's strain scaled
    by a gain of its own (sd ``gain_sd``), plus white noise."""
    truth = _truth()
    z = []
    for seed in seeds:
        t, y = bench.per_cell_strip(truth, seed=seed, gain_sd=gain_sd, n_cells=8, n_frames=900)
        fit = fit_chain(t, y, sigma=SIGMA, touched_cell=1, beta_grid=ONE_START, **options)
        assert fit.fitted
        v = fit.values()
        z.append([abs(v[n]["value"] - truth[n]) / v[n]["stderr"] for n in NAMES])
    return np.array(z)


def test_each_cells_own_error_is_in_the_stderr():
    """Cells that differ (their tracking, a codec, the sample itself): a gain of sd 1 % or a
    delay of sd 0.3 s per cell put L's truth at rms z 3.7 to 4.7 stderr with the white and
    time-correlated covariances (12 cells, 8 seeds); with the leave-one-cell-out jackknife's
    stderr, rms z 0.8 to 1.25. Since the residuals' correlation in time is counted where the
    parameters are determined (fitting._stats.influence_weights), the time-correlated
    covariance alone carries most of a per-cell gain's misfit (here 8 cells and the gain: L's
    rms z 1.1 without the jackknife, where it was above 2)."""
    seeds = range(4)
    without = _per_cell_z(seeds, gain_sd=0.01, per_cell_errors=False)
    assert np.sqrt(np.mean(without[:, 1] ** 2)) < 1.6, without
    z = _per_cell_z(seeds, gain_sd=0.01)
    assert (z <= 2.0).mean() >= 0.9 and np.all(z <= 3.0), z


def test_without_per_cell_errors_the_jackknife_keeps_the_stderr(bar_fits):
    """White noise alone: the per-cell stderr leave the stderr as the plain fit's (median factor
    1.00 over 10 seeds, at most 1.7 in one), so honest data keep their precision."""
    truth, fits = bar_fits
    ratios = []
    for seed, fit in enumerate(fits[:3]):
        t, y = bench.synthetic_strip(truth, seed=seed)
        plain = fit_chain(t, y, sigma=SIGMA, touched_cell=1, pitch_mm=PITCH_MM,
                          per_cell_errors=False, beta_grid=ONE_START)
        ratios.append([fit.values()[n]["stderr"] / plain.values()[n]["stderr"] for n in NAMES])
    ratios = np.array(ratios)
    assert np.all(ratios >= 1.0 - 1e-9) and np.median(ratios) < 1.1, ratios


LEAD = 100  # frames at 10 fps: the touch at 10 s


def _lead_in_strip(truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, strain) of the bar case (seed 0) after LEAD frames of still strip."""
    t, y = bench.synthetic_strip(truth, seed=0)
    still = SIGMA * np.random.default_rng(5).standard_normal((LEAD, y.shape[1]))
    return np.arange(LEAD + t.size) / 10.0, np.vstack([still, y])


def _assert_lead_in_fit(fit, truth: dict) -> None:
    """Every parameter within 5 % and 2 stderr of the truth, the touch at 10 s."""
    v = fit.values()
    for name in (*NAMES, "h"):
        assert abs(v[name]["value"] / truth[name] - 1) < 0.05, (name, v[name])
        assert abs(v[name]["value"] - truth[name]) < 2 * v[name]["stderr"], (name, v[name])
    assert abs(v["t_touch_s"]["value"] - 10.0) < max(2 * v["t_touch_s"]["stderr"], 0.1), v


def test_a_still_lead_in_before_the_touch_is_fitted():
    """A clip seldom starts at the touch: 10 s of still strip before it. With the touch at the
    record's start, beta came out 26 % high, tau 11 % and h 30 % low; with the touch time
    fitted, every parameter as without the lead-in, and the touch at 10 s."""
    truth = _truth()
    t_lead, y_lead = _lead_in_strip(truth)
    at_start = fit_chain(t_lead, y_lead, sigma=SIGMA, touched_cell=1, t_touch_s=0.0).values()
    assert at_start["beta"]["value"] / truth["beta"] - 1 > 0.1  # the problem this fixes
    fit = fit_chain(t_lead, y_lead, sigma=SIGMA, touched_cell=1)
    _assert_lead_in_fit(fit, truth)
    # the model's kymograph rests until the touch
    assert np.all(fit.model_strain[: LEAD - 1] == 0.0)


def test_a_touched_cell_unseen_during_the_touch():
    """A finger over the touched cell's dots: the tracker blanks its strain from just before
    the touch (at 10 s, after a still lead-in) to past its snap. The fit warned "touched cell 1
    is not the first to snap" and found no starting values (no chain parameters at all); now
    the next cell's snap stands in for the start, the parameters come out within 5 % and 2
    stderr, and the warning is left for a strip where another cell really snaps first."""
    truth = _truth()
    t_lead, y_lead = _lead_in_strip(truth)
    # cell 2 snapping first while cell 1 is seen resting: the warning stays
    swapped = y_lead[:, [1, 0, *range(2, y_lead.shape[1])]]
    y_lead[LEAD - 5 : LEAD + 320, 0] = np.nan  # cell 1 reaches 80 % of its jump at 26.6 s
    fit = fit_chain(t_lead, y_lead, sigma=SIGMA, touched_cell=1)
    assert not any("not the first" in w for w in fit.warnings), fit.warnings
    _assert_lead_in_fit(fit, truth)
    quick = fit_chain(t_lead, swapped, sigma=SIGMA, touched_cell=1, beta_grid=(0.05,),
                      max_nfev=5, per_cell_errors=False)
    assert any("touched cell 1 is not the first to snap (cell 2 is)" in w for w in quick.warnings)


def test_a_still_lead_in_does_not_shrink_the_correlated_stderr():
    """150 s of still strip before the touch, its codec noise weak and white (sd 0.0005), then
    the bar case in AR(1) noise (lag-one 0.9): pooled over the record, the still frames halved
    the residuals' variance and correlation, and every stderr came out 0.707 of the same fit
    without the lead-in (rms z of beta, L, tau 1.13, 1.41, 1.19 over 12 seeds with 300 s of it,
    against 0.65, 0.82, 0.69 without). Counted where the parameters are determined, the
    stderr are those without the lead-in."""
    truth = _truth()
    t = np.arange(1500) / 10.0
    clean = chain_strain(t, **{k: truth[k] for k in ("beta", "L", "tau_s", "h", "g")},
                         n_cells=12, touched_cell=1)
    y = clean + ar1(clean.shape, 0.9, SIGMA, 0)
    still = 0.25 * SIGMA * np.random.default_rng(100).standard_normal((1500, 12))
    y_lead = np.vstack([still, y])
    t_lead = np.arange(y_lead.shape[0]) / 10.0
    plain = fit_chain(t, y, sigma=SIGMA, touched_cell=1, per_cell_errors=False,
                      beta_grid=ONE_START).values()
    lead = fit_chain(t_lead, y_lead, sigma=SIGMA, touched_cell=1, per_cell_errors=False,
                     beta_grid=ONE_START).values()
    for name in (*NAMES, "h"):
        assert abs(lead[name]["stderr"] / plain[name]["stderr"] - 1.0) < 0.05, name


@pytest.mark.parametrize(("n_cells", "seed"), [(3, 0), (5, 2)])
def test_a_strip_without_interior_cells_is_fitted(n_cells, seed):
    # 3 to 5 cells touched at an end have fewer than two interior cells (DESIGN section 4):
    # no steady kink speed, but the finite chain still explains every cell's snap (helper D's
    # 3-cell clip was skipped); the render's settings: 20 fps, 7.5 s, the tracked noise
    truth = dict(beta=0.05, L=1.0, tau_s=1.0, h=3.0, g=0.0137)
    t = np.arange(151) / 20.0
    sigma = 7e-4
    y = chain_strain(t, **truth, n_cells=n_cells, touched_cell=1)
    y = y + sigma * np.random.default_rng(seed).standard_normal(y.shape)
    fit = fit_chain(t, y, sigma=sigma, touched_cell=1, pitch_mm=PITCH_MM)
    assert fit.fitted, fit.warnings
    v = fit.values()
    for name in NAMES:
        err = v[name]["value"] - truth[name]
        # beta, set only by the creep and the free ends here, may miss 5 % (the 5-cell seed by
        # 6.8 %) where its stderr says it is that loose (14 %); L and tau never
        assert abs(err / truth[name]) < 0.05 or (name == "beta" and v[name]["stderr"] > 0.05 *
                                                 truth[name]), (name, v[name])
        assert abs(err) < 2.5 * v[name]["stderr"], (name, v[name])
    assert fit.kink_speed_mm_s is None and fit.measured_kink_speed_mm_s is None
    assert any("fewer than two interior cells" in w for w in fit.warnings)


def test_per_sample_sigma_weights_each_residual():
    """sigma as an array: the same everywhere it is the scalar's fit to the last digit; where
    a stretch of frames is far noisier (a third of the record at 8 sigma, as an unmeasured
    codec lag x velocity makes the moving samples), weighting by it keeps chi-square at 1 and
    the fit within its stderr, where the scalar's chi-square says the noise was too small."""
    truth = _truth()
    t, y = bench.synthetic_strip(truth, seed=3, n_cells=6, n_frames=300)
    one = fit_chain(t, y, sigma=SIGMA, touched_cell=1, beta_grid=ONE_START)
    same = fit_chain(t, y, sigma=np.full(y.shape, SIGMA), touched_cell=1, beta_grid=ONE_START)
    assert same.values() == one.values() and np.array_equal(same.model_strain, one.model_strain)

    t, y = bench.synthetic_strip(truth, seed=4, n_cells=8, n_frames=900)
    sigma = np.full(y.shape, SIGMA)
    sigma[300:600] = 8 * SIGMA
    y = y + np.sqrt(sigma**2 - SIGMA**2) * np.random.default_rng(5).standard_normal(y.shape)
    plain = fit_chain(t, y, sigma=SIGMA, touched_cell=1, beta_grid=ONE_START)
    weighted = fit_chain(t, y, sigma=sigma, touched_cell=1, beta_grid=ONE_START)
    assert plain.redchi > 10 and plain.stderr_scale is not None
    assert abs(weighted.redchi - 1) < 0.1 and weighted.stderr_scale is None
    for name in NAMES:
        v = weighted.values()[name]
        assert abs(v["value"] - truth[name]) < 2.5 * v["stderr"], (name, v, truth[name])
