"""Truss fit on closed-form 0D solutions with 1 % noise (issue bars, DESIGN section 6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from correlated_noise import ar1

from fitting.truss_fit import fit_truss, fit_truss_joint, truss_curve
from models.truss import roots

TRUTH = dict(beta=0.05, tau_s=2.0, log10_delta=-3.0, A=12.0, B=7.5)  # psi +20 -> -25 deg
T_S = np.arange(0.0, 40.0, 0.1)  # 10 fps
N_SEEDS = 20


def _noise(beta: float, B: float) -> float:
    """1 % of the snap's jump."""
    u_down, u_mid, _ = roots(beta)
    return 0.01 * abs(B * (u_down - u_mid))


def _series(seed: int, truth: dict = TRUTH, t_s: np.ndarray = T_S) -> tuple[np.ndarray, float]:
    sigma = _noise(truth["beta"], truth["B"])
    clean = truss_curve(t_s, **truth)
    return clean + np.random.default_rng(seed).normal(0.0, sigma, t_s.size), sigma


@pytest.fixture(scope="module")
def sweep():
    return [fit_truss(T_S, _series(seed)[0]) for seed in range(N_SEEDS)]


def test_everything_free_tau_within_5_percent_and_honest_stderr(sweep):
    inside = dict.fromkeys(TRUTH, 0)
    for fit in sweep:
        assert fit.snap and fit.verdict == "bistable snap"
        assert fit.params["tau_s"].value == pytest.approx(TRUTH["tau_s"], rel=0.05)
        for name, true in TRUTH.items():
            p = fit.params[name]
            inside[name] += abs(p.value - true) <= 2.0 * p.stderr
        assert 0.7 < fit.chi2_red < 1.45  # sigma itself estimated from 400 samples
    assert all(n >= 0.9 * N_SEEDS for n in inside.values()), inside


def test_weakly_identified_beta_is_flagged_and_derived_quantities_are_sharp(sweep):
    u_down, u_mid, _ = roots(TRUTH["beta"])
    jump = TRUTH["B"] * (u_down - u_mid)
    fit = sweep[0]
    # beta only through the shape: corr(beta, B) near +1 is reported as a warning
    assert any("correlations above 0.99" in w and "corr(B, beta)" in w for w in fit.warnings)
    assert abs(fit.correlations[("B", "beta")]) > 0.99
    rel_beta = fit.params["beta"].stderr / fit.params["beta"].value
    assert 0.05 < rel_beta < 0.35
    d = fit.derived
    assert fit.derived_series == [d]
    assert d["jump"]["value"] == pytest.approx(jump, abs=3 * d["jump"]["stderr"])
    assert d["jump"]["stderr"] < 0.005 * abs(jump)
    escape = (1.0 - 3.0 * TRUTH["beta"] * u_mid**2) / TRUTH["tau_s"]
    relax = (3.0 * TRUTH["beta"] * u_down**2 - 1.0) / TRUTH["tau_s"]
    assert d["escape_rate_per_s"]["value"] == pytest.approx(escape, rel=0.1)
    assert d["relaxation_rate_per_s"]["value"] == pytest.approx(relax, rel=0.05)
    assert d["onset_s"]["stderr"] < 0.05  # half a frame
    delta = d["delta"]
    assert delta["value"] == pytest.approx(1e-3, abs=3 * delta["stderr"])


def test_model_beats_a_logistic_step_on_a_real_snap(sweep):
    for fit in sweep:
        assert fit.aic < fit.logistic_aic - 50.0
        assert fit.bic < fit.logistic_bic


def test_beta_within_2_percent_when_B_is_fixed():
    for seed in range(6):
        y, _ = _series(seed)
        fit = fit_truss(T_S, y, fix={"B": TRUTH["B"]})
        assert not fit.params["B"].vary and fit.params["B"].value == TRUTH["B"]
        assert fit.params["beta"].value == pytest.approx(TRUTH["beta"], rel=0.02)
        assert abs(fit.params["beta"].value - TRUTH["beta"]) < 3 * fit.params["beta"].stderr


def test_A_fixed_from_a_calibration_and_a_strain_series_of_negative_gain():
    y, sigma = _series(3)
    fit = fit_truss(T_S, y, fix={"A": TRUTH["A"]}, sigma=sigma)
    assert fit.snap and not fit.params["A"].vary
    assert fit.params["beta"].value == pytest.approx(TRUTH["beta"], rel=0.05)
    # a strain series 0 -> +0.12 (B < 0, U falls), fitted with the given noise level
    truth = dict(beta=0.05, tau_s=6.0, log10_delta=-4.0, A=0.0, B=0.0)
    u_down, u_mid, _ = roots(0.05)
    truth["B"] = 0.12 / (u_down - u_mid)
    truth["A"] = -truth["B"] * u_mid
    t_s = np.arange(0.0, 150.0, 0.2)
    y, sigma = _series(4, truth, t_s)
    fit = fit_truss(t_s, y, sigma=sigma)
    assert fit.snap and not fit.sigma_estimated
    assert fit.params["B"].value < 0
    assert fit.params["tau_s"].value == pytest.approx(6.0, rel=0.05)


def test_a_too_small_given_sigma_scales_the_stderr_up():
    y, sigma = _series(6)
    honest = fit_truss(T_S, y, sigma=sigma)
    small = fit_truss(T_S, y, sigma=0.4 * sigma)
    assert small.chi2_red == pytest.approx(honest.chi2_red / 0.16, rel=1e-3)
    assert any("stderr scaled up" in w for w in small.warnings)
    assert not any("stderr scaled up" in w for w in honest.warnings)
    for name in ("beta", "tau_s", "log10_delta"):
        # sigma 0.4x gives a covariance 0.16x, scaled back by chi2_red / 0.16
        assert small.params[name].stderr == pytest.approx(
            honest.params[name].stderr * math.sqrt(honest.chi2_red), rel=0.02)


def test_joint_fit_shares_beta_and_tau():
    beta, tau = TRUTH["beta"], TRUTH["tau_s"]
    configs = [(-3.0, 12.0, 7.5), (-2.0, -5.0, -4.0), (-4.5, 0.0, 3.0)]
    rng = np.random.default_rng(1)
    series = []
    for ld, A, B in configs:
        clean = truss_curve(T_S, beta, tau, ld, A, B)
        series.append((T_S, clean + rng.normal(0.0, _noise(beta, B), T_S.size)))
    joint = fit_truss_joint(series)
    assert joint.snap and joint.n_series == 3 and len(joint.derived_series) == 3
    for name, true in (("beta", beta), ("tau_s", tau)):
        p = joint.params[name]
        assert abs(p.value - true) <= 2.0 * p.stderr
    for i, (ld, _, _) in enumerate(configs):
        p = joint.params[f"log10_delta_{i + 1}"]
        assert abs(p.value - ld) <= 3.0 * p.stderr
    single = fit_truss(*series[0])
    assert joint.params["beta"].stderr < 0.8 * single.params["beta"].stderr
    np.testing.assert_allclose(joint.model(T_S, 1), truss_curve(
        T_S, joint.params["beta"].value, joint.params["tau_s"].value,
        joint.params["log10_delta_2"].value, joint.params["A_2"].value,
        joint.params["B_2"].value))
    assert "3 series, shared beta and tau" in joint.report()
    # per-series fixes: B of the first series from a calibration
    fixed = fit_truss_joint(series, fix=[{"B": 7.5}, None, None])
    assert not fixed.params["B_1"].vary and fixed.params["B_2"].vary


def test_noise_only_trace_has_no_bistable_snap():
    for seed in range(5):
        y = 20.0 + np.random.default_rng(seed).normal(0.0, 0.45, T_S.size)
        fit = fit_truss(T_S, y)
        assert not fit.snap and fit.verdict.startswith("no bistable snap")
        assert fit.aic > fit.logistic_aic  # the logistic step wins on noise
        assert fit.values() == {k: {"value": None, "stderr": None}
                                for k in ("beta", "tau_s", "delta")}
        assert any("no bistable snap" in w for w in fit.warnings)


def test_a_cell_that_never_snaps_in_the_window():
    truth = dict(TRUTH, log10_delta=-12.0)  # creeps for ~33 unit times: after the window
    y, _ = _series(2, truth)
    fit = fit_truss(T_S, y)
    assert not fit.snap and "no crossing" in fit.verdict
    assert fit.values()["beta"]["value"] is None


def test_pure_relaxation_is_not_called_a_bistable_snap():
    t_s = T_S[::2]  # 5 fps keeps this (wandering, bound-hitting) fit cheap
    y = -25.0 + 45.0 * np.exp(-t_s / 3.0)
    y = y + np.random.default_rng(0).normal(0.0, 0.45, t_s.size)
    fit = fit_truss(t_s, y)
    assert not fit.snap and fit.values()["beta"]["value"] is None


def test_nan_gaps_are_left_out():
    y, _ = _series(5)
    y[100:130] = np.nan
    y[np.random.default_rng(0).random(y.size) < 0.05] = np.nan
    fit = fit_truss(T_S, y)
    assert fit.snap and fit.n_data == np.count_nonzero(np.isfinite(y))
    assert fit.params["tau_s"].value == pytest.approx(TRUTH["tau_s"], rel=0.05)
    assert any("missing samples" in w for w in fit.warnings)


@pytest.mark.parametrize(
    "beta, t_end, log10_delta",
    [(0.01, 40.0, -5.0), (0.14, 150.0, -3.0)],
)
def test_beta_near_both_ends_of_the_bistable_range(beta, t_end, log10_delta):
    truth = dict(TRUTH, beta=beta, log10_delta=log10_delta)
    t_s = np.arange(0.0, t_end, 0.1)
    y, _ = _series(0, truth, t_s)
    fit = fit_truss(t_s, y)
    assert fit.snap
    assert fit.params["tau_s"].value == pytest.approx(TRUTH["tau_s"], rel=0.05)
    p = fit.params["beta"]
    assert 0.0 < p.value < 4.0 / 27.0
    if p.stderr is not None and p.stderr < 0.3 * p.value:
        assert abs(p.value - beta) <= 3.0 * p.stderr
    else:
        # weakly determined near beta -> 0: said so, never a confident made-up number
        assert any("weakly determined" in w or "bound" in w for w in fit.warnings)


def test_too_few_samples_and_bad_arguments():
    fit = fit_truss(T_S[:8], np.zeros(8))
    assert not fit.snap and fit.params is None and "finite samples" in fit.verdict
    assert math.isnan(fit.model(np.array([1.0]))[0])
    with pytest.raises(ValueError, match="unknown parameter"):
        fit_truss(T_S, np.zeros(T_S.size), fix={"gain": 1.0})
    with pytest.raises(ValueError, match="bistable"):
        fit_truss(T_S, np.zeros(T_S.size), fix={"beta": 0.2})
    with pytest.raises(ValueError, match="equal length"):
        fit_truss(T_S, np.zeros(3))


def test_report_is_readable(sweep):
    fit = sweep[1]
    text = fit.report()
    assert str(fit) == text
    for word in ("beta", "tau_s", "log10_delta", "jump", "escape_rate_per_s", "onset_s",
                 "reduced chi-square", "AIC logistic step", "[warnings]"):
        assert word in text
    values = fit.values()
    assert set(values) == {"beta", "tau_s", "delta"}
    assert values["delta"]["value"] == pytest.approx(10 ** fit.params["log10_delta"].value)
    assert values["tau_s"]["stderr"] == pytest.approx(fit.params["tau_s"].stderr)


def test_time_correlated_noise_widens_the_stderr():
    # H.264 keeps a frame's psi error for tens of frames (rendered cells at crf 23: the per-frame
    # error's autocorrelation 0.7 to 0.8 at one frame, 0.3 at 30). AR(1) noise with rho 0.9 at
    # 30 fps, its marginal sd given as sigma: the white-noise stderr is 4 to 7x too small (rms z
    # 4.5 to 6.8 per parameter, 15 % of |z| < 2 over seeds 0 to 7); with the noise covariance
    # whose residual autocorrelation after the fit matches theirs rms z 0.95 to 1.38 (matched
    # to the residuals themselves, before session 7: 1.2 to 1.5; the true one: 1.0 to 1.4)
    t_s = np.arange(0.0, 40.0, 1.0 / 30.0)
    sigma = _noise(TRUTH["beta"], TRUTH["B"])
    z = []
    for seed in range(8):
        y = truss_curve(t_s, **TRUTH) + ar1(t_s.shape, 0.9, sigma, seed)
        fit = fit_truss(t_s, y, sigma=sigma)
        assert fit.snap and any("correlated in time" in w for w in fit.warnings)
        z.append([(fit.params[n].value - TRUTH[n]) / fit.params[n].stderr for n in TRUTH])
    rms_z = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all(rms_z < 1.8), rms_z
    assert np.mean(np.abs(z) < 2.0) >= 0.8, np.round(z, 2)
    white = fit_truss(t_s, y, sigma=sigma, correlated=False)  # the old, white-noise stderr
    assert white.params["tau_s"].stderr < 0.5 * fit.params["tau_s"].stderr


def test_white_noise_keeps_the_white_noise_stderr():
    """The robust covariance is not a blanket: on independent noise the stderr stays put."""
    y, sigma = _series(3)
    fit = fit_truss(T_S, y, sigma=sigma)
    assert not any("correlated in time" in w for w in fit.warnings)
