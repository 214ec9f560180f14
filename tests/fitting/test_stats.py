"""fitting._stats: the covariance for residuals correlated in time, on records with still
stretches and on short and long ones (white and AR(1) noise of known correlation)."""

from __future__ import annotations

import lmfit
import numpy as np
from correlated_noise import ar1

from fitting._stats import correlated_noise_covariance, residual_correlation


def _fit(t: np.ndarray, y: np.ndarray, model, start: dict):
    params = lmfit.Parameters()
    for name, value in start.items():
        params.add(name, value=value)

    def residual(p):
        return model(t, **p.valuesdict()) - y  # unit noise: residuals in its units

    return lmfit.minimize(residual, params, scale_covar=False), residual


def _line(t, a, b):
    return a + b * t


def _step(t, t0, w, jump):
    return jump / (1.0 + np.exp(-(t - t0) / w))


STEP = {"t0": 0.0, "w": 20.0, "jump": 10.0}  # a snap over about 100 samples


def _step_z(lead: int, seed: int) -> tuple[float, float]:
    """A snap in 600 samples of AR(1) noise (lag-one 0.9, sd 1) after ``lead`` samples of a
    still strip, whose codec noise is weaker and white (sd 0.25): (t0's z, its stderr)."""
    t_move = np.arange(-300.0, 300.0)
    t = np.concatenate([np.arange(-300.0 - lead, -300.0), t_move])
    y = _step(t, **STEP)
    y[lead:] += ar1(t_move.shape, 0.9, 1.0, seed)
    y[:lead] += 0.25 * np.random.default_rng(1000 + seed).standard_normal(lead)
    fit, residual = _fit(t, y, _step, STEP)
    n = t.size
    assert correlated_noise_covariance(fit, residual, np.arange(n), np.zeros(n, int))
    p = fit.params["t0"]
    return (p.value - STEP["t0"]) / p.stderr, p.stderr


def test_a_long_still_stretch_does_not_dilute_the_correlation():
    """Minutes of a strip at rest before the snap: pooled over the whole record, the residuals'
    correlation and variance were those of the still stretch, and t0's rms z went from 1.5
    without it to 3.6 (3000 still samples; 0.42 of seeds within 2 stderr, its stderr 2.3 times
    too small). Counted where the parameters are determined, the stderr are as without the
    lead-in (rms z 1.56 both: the AR(1) model's own shortfall on 600 samples)."""
    lead = np.array([_step_z(3000, seed) for seed in range(24)])
    plain = np.array([_step_z(0, seed) for seed in range(24)])
    z, z_plain = lead[:, 0], plain[:, 0]
    rms, rms_plain = np.sqrt(np.mean(np.square(z))), np.sqrt(np.mean(np.square(z_plain)))
    assert rms < 1.8 and abs(rms / rms_plain - 1.0) < 0.1, (rms, rms_plain)
    assert np.mean(np.abs(z) < 2.0) >= 0.7
    assert abs(lead[0, 1] / plain[0, 1] - 1.0) < 0.02


def test_white_residuals_keep_the_white_stderr_at_any_length():
    """The white-noise test scales with the record: a lag-one autocorrelation of 0.1 is chance
    on 30 samples (sd 0.18) and real on 5000 (sd 0.014). With the fixed 0.1, white residuals
    of a line fit were called correlated in 20 % of 30-sample and 14 % of 100-sample records
    (a false warning, a stderr from noise); now in under 5 % at every length."""
    for n in (30, 100, 300, 1000, 5000):
        t = np.linspace(-1.0, 1.0, n)
        widened = 0
        seeds = 100 if n <= 300 else 30
        for seed in range(seeds):
            y = 0.5 * t + np.random.default_rng(seed).standard_normal(n)
            fit, residual = _fit(t, y, _line, {"a": 0.0, "b": 0.0})
            white = fit.params["b"].stderr
            done = correlated_noise_covariance(fit, residual, np.arange(n), np.zeros(n, int))
            widened += done is not None
            if done is None:
                assert fit.params["b"].stderr == white
        assert widened <= 0.05 * seeds, (n, widened)


def test_weak_correlation_on_a_long_record_is_not_white():
    """AR(1) noise of lag-one correlation 0.08 over 5000 samples: below the fixed 0.1, so it
    was taken for white in every seed; its own sampling error is 0.014, and now it counts
    (the slope's stderr 8 % wider, as (1 + rho) / (1 - rho) says), while 0.3 and 0.9 still
    count from 300 samples on."""
    ti, si = np.arange(5000), np.zeros(5000, int)
    found = [residual_correlation(ar1((5000,), 0.08, 1.0, seed), ti, si) for seed in range(20)]
    assert sum(f is not None for f in found) >= 18
    for rho in (0.3, 0.9):
        for n in (300, 1000, 5000):
            ti, si = np.arange(n), np.zeros(n, int)
            hits = [residual_correlation(ar1((n,), rho, 1.0, s), ti, si) for s in range(20)]
            assert sum(h is not None for h in hits) >= 19, (rho, n)




def _true_stderr(t: np.ndarray, value: dict, c: np.ndarray) -> np.ndarray:
    """The step's stderr under noise of covariance ``c`` (n, n): sqrt diag B J^T C J B at the
    parameters ``value``."""
    jac = []
    for name, v in value.items():
        h = 1e-5 * max(abs(v), 1.0)
        jac.append((_step(t, **dict(value, **{name: v + h}))
                    - _step(t, **dict(value, **{name: v - h}))) / (2 * h))
    jac = np.column_stack(jac)
    bread = np.linalg.inv(jac.T @ jac)
    return np.sqrt(np.diag(bread @ jac.T @ c @ jac @ bread))


def _absorbed_step(components: tuple[tuple[float, float], ...]) -> tuple[np.ndarray, np.ndarray]:
    """A snap fitted in 600 samples of a sum of AR(1) noises (lag-one, sd) over 24 seeds:
    (rms z per parameter, median of its stderr over the true C's)."""
    t = np.arange(-300.0, 300.0)
    lag = np.abs(np.subtract.outer(t, t))
    c = sum(sd**2 * rho**lag for rho, sd in components)
    z, ratio = [], []
    for seed in range(24):
        y = _step(t, **STEP) + sum(ar1(t.shape, rho, sd, seed + 500 * i)
                                   for i, (rho, sd) in enumerate(components))
        fit, residual = _fit(t, y, _step, STEP)
        white = np.array([fit.params[n].stderr for n in STEP])
        assert correlated_noise_covariance(fit, residual, np.arange(t.size), np.zeros(t.size, int))
        value = {n: fit.params[n].value for n in STEP}
        stderr = np.array([fit.params[n].stderr for n in STEP])
        assert np.all(stderr >= white)
        z.append((np.array(list(value.values())) - np.array(list(STEP.values()))) / stderr)
        ratio.append(stderr / _true_stderr(t, value, c))
    return np.sqrt(np.mean(np.square(z), axis=0)), np.median(ratio, axis=0)


def test_the_noise_a_fit_absorbs_is_counted():
    """A snap fitted in 600 samples of AR(1) noise (lag-one 0.9): the fit follows part of the
    slow noise, so its residuals show less variance and correlation than the noise has. C
    matched to the residuals themselves gave stderr 0.80 of those from the true C (median over
    24 seeds) and rms z 1.38 to 1.57 per parameter; C whose expected residual autocovariance
    (I - H) C (I - H) matches theirs gives 1.06 to 1.14 and rms z 1.03 to 1.33 (the true C:
    t0's 1.25)."""
    rms, median = _absorbed_step(((0.9, 1.0),))
    assert np.all(rms < 1.45), rms
    assert np.all(median > 0.92) and np.all(median < 1.25), median


def test_a_fast_and_a_slow_noise_together():
    """A codec's fast error and a tracker's slow one: AR(1) noises of lag-one 0.7 (sd 0.8) and
    0.99 (sd 0.6) under the snap. With C matched to the residuals, t0 / w / jump at rms z
    1.98 / 1.47 / 2.48 and t0's stderr 0.59 of the true C's (one AR(1) matched after the fit:
    1.71 / 1.28 / 2.19, 0.68); with white plus a mixture of AR(1)s 1.30 / 1.17 / 1.52, 1.01."""
    rms, median = _absorbed_step(((0.7, 0.8), (0.99, 0.6)))
    assert np.all(rms < 1.65), rms
    assert median[0] > 0.85, median
