"""Fitting benchmarks: chain fit (strip) and truss fit (cell), speed against parameter error.

    python -m benchmarks.fitting            # every table, markdown on stdout
    python -m benchmarks.fitting --quick    # fewer seeds and truths (a smoke run)

Tables (each a pandas DataFrame from its function; ``tables(quick)`` returns them all):

- ``chain_options``: the chain fit on the bar case (12 cells, 1500 frames, tau 6 s, 10 fps,
  L^2 = 1, beta = 0.05, h = 3, touched cell 1, jump 0.12, sigma 0.002) over the options it
  offers (ODE rtol, frame stride, least-squares method, starts): fit time (wall and
  CPU), the CPU ratio to the default run in the same process, and the parameter errors.
- ``chain_seeds``: the bar case over noise seeds: errors, |error| / stderr (the truth inside
  2 stderr in >= 90 % of the seeds), fit time.
- ``chain_truths``: random truths, beta in [0.01, 0.14], L^2 in [0.3, 5] (log-uniform), bias
  h = (1.15 .. 2) h_c, touched cell 1 or N, tau so that the last cell snaps at 55 to 85 % of the
  record: converged (chi-square at the fit at most 5 above that at the truth) and errors.
- ``chain_still_noise``: the bar case in AR(1) noise after a still lead-in of 0 to 300 s whose
  noise is weaker and white (as a codec gives still frames): rms z per parameter of the
  time-correlated stderr alone, which the still frames must not dilute.
- ``truss_options``: fitting.truss_fit.fit_truss on 0D snaps with 1 % noise, over method and a
  fixed B: time and errors.
- ``truss_video``: the truss fit on psi tracked from rendered cell clips (the shipped sample's
  scene through H.264, varied in view, frame rate, crf, marker size, tau, beta and seed, and
  lossless): beta's and tau's error and z = error / stderr with the stderr that allows for
  noise correlated in time (the default) and with the white-noise one, and the fit's time.

Times are wall-clock seconds on a shared machine: compare ratios within one run.
"""

from __future__ import annotations

import math
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

if __package__ in (None, ""):  # run as a script: make the checkout importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


from benchmarks._common import main as run_main  # noqa: E402
from fitting.chain_fit import chain_strain, fit_chain  # noqa: E402
from models.chain import simulate_chain  # noqa: E402
from models.fronts import nucleation_threshold  # noqa: E402
from models.truss import roots, snap_trajectory  # noqa: E402

N_CELLS = 12
N_FRAMES = 1500
FPS = 10.0
SIGMA = 0.002
JUMP = 0.12
# converged: the fit's chi-square at most this far above the truth's (a wrong local minimum is
# hundreds to millions above; LM stops within a few tenths of the minimum)
CONVERGED_DCHI2 = 5.0
BAR_TRUTH = {"beta": 0.05, "L": 1.0, "tau_s": 6.0, "h": 3.0, "touched_cell": 1}


def bar_truth() -> dict:
    """The issue's bar case, with g such that the strain jump is +0.12."""
    u_down, _, u_up = roots(BAR_TRUTH["beta"])
    return dict(BAR_TRUTH, g=JUMP / (u_down - u_up))


def synthetic_strip(truth: dict, *, sigma: float = SIGMA, seed: int = 0, n_cells: int = N_CELLS,
                    n_frames: int = N_FRAMES, fps: float = FPS) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, strain) of the exact chain solution plus white noise of ``sigma``."""
    t = np.arange(n_frames) / fps
    params = {k: truth[k] for k in ("beta", "L", "tau_s", "h", "g")}
    y = chain_strain(t, **params, n_cells=n_cells, touched_cell=truth["touched_cell"])
    return t, y + sigma * np.random.default_rng(seed).standard_normal(y.shape)


def random_chain_truth(rng: np.random.Generator, *, n_cells: int = N_CELLS,
                       n_frames: int = N_FRAMES, fps: float = FPS) -> dict:
    """A random truth in the issue's ranges whose kink runs through the strip in the record."""
    record = (n_frames - 1) / fps
    while True:
        beta = rng.uniform(0.01, 0.14)
        L = math.sqrt(math.exp(rng.uniform(math.log(0.3), math.log(5.0))))
        touched = int(rng.choice([1, n_cells]))
        h = nucleation_threshold(beta, L, n_cells=n_cells, touched=touched) * rng.uniform(1.15, 2)
        u_down, _, u_up = roots(beta)
        sol = simulate_chain(beta, L, n_cells, [0.0, 3000.0], h=h, touched=(touched,),
                             rtol=1e-6, atol=1e-8)
        if not np.all(np.isfinite(sol.crossing_times)):
            continue  # the kink stalls within the strip: not this sweep's case
        tau = rng.uniform(0.55, 0.85) * record / float(np.max(sol.crossing_times))
        g = float(rng.choice([-1.0, 1.0])) * JUMP / (u_up - u_down)
        return {"beta": beta, "L": L, "tau_s": tau, "h": h, "g": g, "touched_cell": touched}


def _chi2(t, y, params: dict, touched: int, sigma: float) -> float:
    model = chain_strain(t, **params, n_cells=y.shape[1], touched_cell=touched)
    r = (model - y) / sigma
    return float(np.nansum(r**2))


def _errors(fit, truth: dict) -> dict:
    out = {}
    vals = fit.values()
    for name in ("beta", "L", "tau_s", "h"):
        v = vals.get(name, {"value": None, "stderr": None})
        if v["value"] is None:
            out[f"err_{name}_%"] = np.nan
            out[f"z_{name}"] = np.nan
            continue
        out[f"err_{name}_%"] = 100.0 * (v["value"] - truth[name]) / truth[name]
        out[f"z_{name}"] = (abs(v["value"] - truth[name]) / v["stderr"]
                            if v["stderr"] else np.inf)
    return out


def _error_summary(errs: pd.DataFrame, prefix: str = "") -> dict:
    """RMS error (%) of each parameter over the rows of ``_errors`` and the largest |z|."""
    out = {f"{prefix}rms_err_{name}_%": float(np.sqrt(np.mean(errs[f"err_{name}_%"] ** 2)))
           for name in ("beta", "L", "tau_s", "h")}
    out[f"{prefix}max_z"] = float(errs[[c for c in errs if c.startswith("z_")]].to_numpy().max())
    return out


def _timed_fit(t, y, truth, **kw):
    """The fit, its wall time and its CPU time (the machine is shared: CPU time is steadier)."""
    t0, c0 = time.perf_counter(), time.process_time()
    fit = fit_chain(t, y, sigma=SIGMA, touched_cell=truth["touched_cell"], pitch_mm=13.0, **kw)
    return fit, time.perf_counter() - t0, time.process_time() - c0


OPTIONS = (  # the first is the default, the reference of cpu_ratio
    {},
    {"rtol": 1e-9, "atol": 1e-11},
    {"rtol": 1e-10, "atol": 1e-12},
    {"stride": 2},
    {"stride": 5},
    {"stride": 10},
    {"method": "least_squares"},
    {"n_fits": 2},
    {"beta_grid": (0.02, 0.06, 0.12)},
)
QUICK_OPTIONS = (OPTIONS[0], OPTIONS[4])


def chain_options(n_seeds: int = 3, options: tuple[dict, ...] = OPTIONS) -> pd.DataFrame:
    """Fit time against parameter error over rtol, stride and method on the bar case: per
    option the mean wall and CPU time over ``n_seeds`` noise seeds, the CPU ratio to the default,
    the RMS error of each parameter over the seeds and the largest |error| / stderr."""
    truth = bar_truth()
    data = [synthetic_strip(truth, seed=seed) for seed in range(n_seeds)]
    rows = []
    ref = None
    for opt in options:
        runs = [_timed_fit(t, y, truth, **opt) for t, y in data]
        errs = pd.DataFrame([_errors(fit, truth) for fit, _, _ in runs])
        cpu = float(np.mean([c for _, _, c in runs]))
        ref = cpu if ref is None else ref
        row = {"options": ", ".join(f"{k}={v}" for k, v in opt.items()) or "default",
               "time_s": float(np.mean([w for _, w, _ in runs])), "cpu_s": cpu,
               "cpu_ratio": cpu / ref, "nfev": float(np.mean([f.nfev for f, _, _ in runs]))}
        row.update(_error_summary(errs))
        rows.append(row)
    return pd.DataFrame(rows)


def chain_seeds(n_seeds: int = 20) -> pd.DataFrame:
    """The bar case over noise seeds: error, |error|/stderr, fit time."""
    truth = bar_truth()
    rows = []
    for seed in range(n_seeds):
        t, y = synthetic_strip(truth, seed=seed)
        fit, dt, cpu = _timed_fit(t, y, truth)
        rows.append({"seed": seed, "time_s": dt, "cpu_s": cpu, "redchi": fit.redchi,
                     "speed_fit_mm_s": fit.kink_speed_mm_s,
                     "speed_measured_mm_s": fit.measured_kink_speed_mm_s,
                     **_errors(fit, truth)})
    return pd.DataFrame(rows)


def chain_truths(n_truths: int = 50, seed: int = 1234) -> pd.DataFrame:
    """Random truths: converged (chi-square at most CONVERGED_DCHI2 above the truth's), errors."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_truths):
        truth = random_chain_truth(rng)
        t, y = synthetic_strip(truth, seed=1000 + i)
        fit, dt, cpu = _timed_fit(t, y, truth)
        params = {k: truth[k] for k in ("beta", "L", "tau_s", "h", "g")}
        chi2_truth = _chi2(t, y, params, truth["touched_cell"], SIGMA)
        chi2_fit = (fit.redchi * (fit.n_points - 5)) if fit.fitted else np.inf
        rows.append({"truth": i, "beta": truth["beta"], "L2": truth["L"] ** 2,
                     "tau_s": truth["tau_s"], "h": truth["h"], "touched": truth["touched_cell"],
                     "time_s": dt, "cpu_s": cpu, "chi2_fit_minus_truth": chi2_fit - chi2_truth,
                     "converged": bool(fit.fitted and chi2_fit <= chi2_truth + CONVERGED_DCHI2),
                     **_errors(fit, truth)})
    return pd.DataFrame(rows)


def per_cell_strip(truth: dict, *, seed: int = 0, gain_sd: float = 0.0,
                   delay_sd_s: float = 0.0, **size) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, strain) of the exact chain with each cell's strain scaled by a gain of its own (sd
    ``gain_sd``) and delayed by its own time (sd ``delay_sd_s``, s), plus white noise of
    SIGMA; ``size``: synthetic_strip's n_cells, n_frames, fps."""
    t, clean = synthetic_strip(truth, sigma=0.0, **size)
    rng = np.random.default_rng(100 + seed)
    n = clean.shape[1]
    gain = 1.0 + gain_sd * rng.standard_normal(n)
    delay = delay_sd_s * rng.standard_normal(n)
    y = np.column_stack([g * np.interp(t - d, t, clean[:, c])
                         for c, (g, d) in enumerate(zip(gain, delay, strict=True))])
    return t, y + SIGMA * rng.standard_normal(y.shape)


CELL_ERRORS = ({"gain_sd": 0.0, "delay_sd_s": 0.0}, {"gain_sd": 0.005, "delay_sd_s": 0.0},
               {"gain_sd": 0.01, "delay_sd_s": 0.0}, {"gain_sd": 0.02, "delay_sd_s": 0.0},
               {"gain_sd": 0.0, "delay_sd_s": 0.1}, {"gain_sd": 0.0, "delay_sd_s": 0.3})


def chain_cell_errors(n_seeds: int = 8, cases: tuple[dict, ...] = CELL_ERRORS) -> pd.DataFrame:
    """The bar case with errors of each cell's own (a gain of sd ``gain_sd`` on its strain, a
    delay of sd ``delay_sd_s``), fitted with and without the leave-one-cell-out stderr
    (``per_cell_errors``): share of the truth within 2 stderr and rms z per parameter, CPU
    time ratio (with / without)."""
    truth = bar_truth()
    rows = []
    for case in cases:
        z = {True: [], False: []}
        cpu = {True: 0.0, False: 0.0}
        for seed in range(n_seeds):
            t, y = per_cell_strip(truth, seed=seed, **case)
            for per_cell in (False, True):
                fit, _, c = _timed_fit(t, y, truth, per_cell_errors=per_cell)
                cpu[per_cell] += c
                e = _errors(fit, truth)
                z[per_cell].append([e[f"z_{name}"] for name in ("beta", "L", "tau_s")])
        row = dict(case)
        for per_cell, label in ((False, "without"), (True, "with")):
            a = np.array(z[per_cell], dtype=float)
            for i, name in enumerate(("beta", "L", "tau_s")):
                row[f"{label}_within2_{name}"] = float(np.mean(a[:, i] <= 2.0))
                row[f"{label}_rmsz_{name}"] = float(np.sqrt(np.mean(a[:, i] ** 2)))
        row["cpu_ratio"] = cpu[True] / cpu[False]
        rows.append(row)
    return pd.DataFrame(rows)


LEAD_INS_S = (0.0, 2.0, 5.0, 10.0, 30.0)


def chain_lead_in(n_seeds: int = 3, leads_s: tuple[float, ...] = LEAD_INS_S) -> pd.DataFrame:
    """The bar case after a still lead-in of ``leads_s`` seconds before the touch (white noise
    only), fitted with the touch time fixed at the record's start (``t_touch_s=0``, the model
    before session 6) and fitted (the default): RMS error of each parameter over the seeds,
    the largest |z|, the fitted touch's error and the CPU time ratio (fitted / fixed)."""
    truth = bar_truth()
    rows = []
    for lead in leads_s:
        n = int(round(lead * FPS))
        runs = {"fixed": [], "fitted": []}
        cpu = {"fixed": 0.0, "fitted": 0.0}
        for seed in range(n_seeds):
            t, y = synthetic_strip(truth, seed=seed)
            still = SIGMA * np.random.default_rng(500 + seed).standard_normal((n, y.shape[1]))
            t_all = np.arange(n + t.size) / FPS
            for label, touch in (("fixed", 0.0), ("fitted", None)):
                fit, _, c = _timed_fit(t_all, np.vstack([still, y]), truth, t_touch_s=touch)
                cpu[label] += c
                runs[label].append((_errors(fit, truth), fit.values().get("t_touch_s")))
        row = {"lead_in_s": lead}
        for label, got in runs.items():
            row.update(_error_summary(pd.DataFrame([e for e, _ in got]), f"{label}_"))
        touch_err = [q["value"] - lead for _, q in runs["fitted"] if q is not None]
        row["touch_rms_err_s"] = (float(np.sqrt(np.mean(np.square(touch_err))))
                                  if touch_err else np.nan)
        row["cpu_ratio"] = cpu["fitted"] / cpu["fixed"]
        rows.append(row)
    return pd.DataFrame(rows)


STILL_LEADS_S = (0.0, 150.0, 300.0)


def _ar1(shape: tuple[int, ...], rho: float, sd: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary AR(1) noise along axis 0: marginal sd ``sd``, lag-one correlation ``rho``."""
    from scipy.signal import lfilter

    e = rng.standard_normal(shape)
    e[1:] *= math.sqrt(1.0 - rho**2)
    return sd * lfilter([1.0], [1.0, -rho], e, axis=0)


def chain_still_noise(n_seeds: int = 8, leads_s: tuple[float, ...] = STILL_LEADS_S,
                      rho: float = 0.9, still_sd: float = 0.25) -> pd.DataFrame:
    """The bar case in AR(1) noise (lag-one ``rho``, sd SIGMA) after a still lead-in of
    ``leads_s`` seconds whose noise is white and weaker (sd ``still_sd`` SIGMA: a codec codes
    still frames almost perfectly), without the jackknife (``per_cell_errors=False``, so the
    time-correlated covariance alone is measured): rms z and share within 2 stderr per
    parameter, the modelled lag (frames) and the CPU time per fit."""
    truth = bar_truth()
    rows = []
    for lead in leads_s:
        n = int(round(lead * FPS))
        z, lags, cpu = [], [], []
        for seed in range(n_seeds):
            t, clean = synthetic_strip(truth, sigma=0.0)
            # the same moving record at every lead-in: the rows differ by the lead-in alone
            moving = _ar1(clean.shape, rho, SIGMA, np.random.default_rng(700 + seed))
            still = np.random.default_rng(800 + seed).standard_normal((n, clean.shape[1]))
            y = np.vstack([still_sd * SIGMA * still, clean + moving])
            fit, _, c = _timed_fit(np.arange(y.shape[0]) / FPS, y, truth, per_cell_errors=False)
            e = _errors(fit, truth)
            z.append([e[f"z_{name}"] for name in ("beta", "L", "tau_s", "h")])
            lags.append(fit.stderr_lag_frames)
            cpu.append(c)
        a = np.array(z, dtype=float)
        row = {"lead_in_s": lead}
        for i, name in enumerate(("beta", "L", "tau_s", "h")):
            row[f"rmsz_{name}"] = float(np.sqrt(np.mean(a[:, i] ** 2)))
            row[f"within2_{name}"] = float(np.mean(a[:, i] <= 2.0))
        row["median_lag_frames"] = float(np.median([g if g is not None else 0 for g in lags]))
        row["cpu_s"] = float(np.median(cpu))
        rows.append(row)
    return pd.DataFrame(rows)


def truss_options(n_seeds: int = 5) -> pd.DataFrame:
    """fitting.truss_fit.fit_truss on 0D snaps with 1 % noise: time and errors by option."""
    from fitting.truss_fit import fit_truss

    beta, tau, delta, a, b = 0.05, 6.0, 1e-3, 2.0, -5.0
    t = np.arange(N_FRAMES) / FPS
    clean = a + b * snap_trajectory(t / tau, beta, delta)
    noise = 0.01 * abs(np.ptp(clean))
    rows = []
    ref = None
    for label, kw in [("leastsq", {}), ("least_squares", {"method": "least_squares"}),
                      ("leastsq, B fixed", {"fix": {"B": b}})]:
        for seed in range(n_seeds):
            y = clean + noise * np.random.default_rng(seed).standard_normal(t.shape)
            t0, c0 = time.perf_counter(), time.process_time()
            fit = fit_truss(t, y, sigma=noise, **kw)
            dt, cpu = time.perf_counter() - t0, time.process_time() - c0
            ref = cpu if ref is None else ref
            v = fit.values()
            row = {"options": label, "seed": seed, "time_s": dt, "cpu_s": cpu,
                   "cpu_ratio": cpu / ref}
            for name, truth in (("beta", beta), ("tau_s", tau)):
                val, err = v[name]["value"], v[name]["stderr"]
                row[f"err_{name}_%"] = np.nan if val is None else 100 * (val - truth) / truth
                row[f"z_{name}"] = (np.nan if val is None or not err
                                    else abs(val - truth) / err)
            rows.append(row)
    return pd.DataFrame(rows)


# (label, [simulate] values replaced in the sample's cell scene); the sample is crf 23, 10 fps,
# 90 px markers viewed at 25 deg, tau 6 s, beta 0.05, seed 3
TRUSS_VIDEOS = (
    ("sample", {}),
    ("sample, seed 9", {"seed": "9"}),
    ("frontal", {"tilt_deg": "0.0", "azimuth_deg": "0.0", "roll_deg": "0.0"}),
    ("frontal, seed 7", {"tilt_deg": "0.0", "azimuth_deg": "0.0", "roll_deg": "0.0",
                         "seed": "7"}),
    ("30 fps", {"fps": "30.0"}),
    ("30 fps, seed 5", {"fps": "30.0", "seed": "5"}),
    ("crf 26", {"crf": "26"}),
    ("55 px markers", {"marker_px": "55.0"}),
    ("tau 2 s, 25 fps", {"tau_s": "2.0", "fps": "25.0"}),
    ("beta 0.12", {"beta": "0.12", "delta": "0.01"}),
    ("lossless", {"codec": '"ffv1"'}),
    ("lossless, 30 fps", {"fps": "30.0", "codec": '"ffv1"'}),
)
QUICK_TRUSS_VIDEOS = ("sample",)


def _cell_scene(folder, values: dict):
    """The shipped cell scene with some [simulate] values replaced, written to ``folder``."""
    from slowkinks.scene import load_scene

    sample = Path(__file__).resolve().parents[1] / "data_samples" / "cell.toml"
    text = sample.read_text()
    for key, value in values.items():
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        if n != 1:
            raise KeyError(f"{sample}: no single {key} line to replace")
    path = Path(folder) / "scene.toml"
    path.write_text(text)
    return load_scene(path)


def truss_video(quick: bool = False) -> pd.DataFrame:
    """The truss fit on psi tracked from rendered cell clips, with and without the covariance
    that allows for noise correlated in time (fitting.truss_fit.fit_truss's ``correlated``)."""
    from fitting.truss_fit import fit_truss
    from slowkinks import pipeline
    from slowkinks.render import render

    rows = []
    for label, values in TRUSS_VIDEOS:
        if quick and label not in QUICK_TRUSS_VIDEOS:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            scene = _cell_scene(tmp, values)
            made = render(scene, tmp, progress=False)
            truth = pd.read_json(made.truth_json, typ="series")["truss"]
            pipeline.track(made.video, scene, Path(tmp) / "out")
            tracks = pd.read_csv(Path(tmp) / "out" / "tracks.csv")
        pair = tracks[tracks["pair"] == truth["pair"]]
        t = pair["t_s"].to_numpy(float)
        y = pair["psi_frame_deg"].to_numpy(float)
        sd = pair["psi_frame_stderr_deg"].to_numpy(float)
        good = np.isfinite(y) & np.isfinite(sd) & (sd > 0)
        row = {"clip": label, "frames": int(good.sum())}
        for tag, correlated in (("", True), ("white_", False)):
            start = time.process_time()
            fit = fit_truss(t[good] - t[0], y[good], sigma=sd[good], correlated=correlated)
            row[f"{tag}cpu_s"] = time.process_time() - start
            v = fit.values()
            for name in ("beta", "tau_s"):
                val, err = v[name]["value"], v[name]["stderr"]
                row[f"err_{name}_%"] = 100 * (val - truth[name]) / truth[name]  # same both ways
                row[f"{tag}z_{name}"] = (val - truth[name]) / err
        rows.append(row)
    return pd.DataFrame(rows)


def _summary_seeds(df: pd.DataFrame) -> str:
    lines = []
    for name in ("beta", "L", "tau_s", "h"):
        lines.append(f"- {name}: max |error| {df[f'err_{name}_%'].abs().max():.2f} %, truth "
                     f"inside 2 stderr in {100 * (df[f'z_{name}'] <= 2).mean():.0f} % of "
                     f"{len(df)} seeds")
    lines.append(f"- fit time: median {df['time_s'].median():.2f} s wall, "
                 f"{df['cpu_s'].median():.2f} s CPU; max {df['cpu_s'].max():.2f} s CPU")
    return "\n".join(lines)


def _summary_truths(df: pd.DataFrame) -> str:
    ok = df["converged"]
    good = df[ok]
    return (f"- converged from the default starts: {int(ok.sum())} of {len(df)} "
            f"({100 * ok.mean():.0f} %)\n"
            f"- among those, median |error| beta {good['err_beta_%'].abs().median():.2f} %, "
            f"L {good['err_L_%'].abs().median():.2f} %, "
            f"tau {good['err_tau_s_%'].abs().median():.2f} %\n"
            f"- fit time: median {df['time_s'].median():.2f} s wall, "
            f"{df['cpu_s'].median():.2f} s CPU; max {df['cpu_s'].max():.2f} s CPU")


def tables(quick: bool = False) -> dict[str, pd.DataFrame]:
    """Every fitting table by name, full or quick sizes (quick: one seed or two, the options
    that matter most; the same columns)."""
    if quick:
        frames = {"chain_options": chain_options(1, options=QUICK_OPTIONS),
                  "chain_seeds": chain_seeds(2), "chain_truths": chain_truths(2),
                  "chain_cell_errors": chain_cell_errors(1, cases=CELL_ERRORS[2:3]),
                  "chain_lead_in": chain_lead_in(1, leads_s=(10.0,)),
                  "chain_still_noise": chain_still_noise(1, leads_s=(0.0, 150.0)),
                  "truss_options": truss_options(1), "truss_video": truss_video(quick=True)}
    else:
        frames = {"chain_options": chain_options(3), "chain_seeds": chain_seeds(20),
                  "chain_truths": chain_truths(50), "chain_cell_errors": chain_cell_errors(),
                  "chain_lead_in": chain_lead_in(), "chain_still_noise": chain_still_noise(),
                  "truss_options": truss_options(5),
                  "truss_video": truss_video()}
    n_opt = 1 if quick else 3
    frames["chain_options"].attrs["problem"] = f"bar case, mean over {n_opt} noise seed(s)"
    frames["chain_seeds"].attrs["problem"] = f"bar case, {len(frames['chain_seeds'])} noise seeds"
    frames["chain_seeds"].attrs["summary"] = _summary_seeds(frames["chain_seeds"])
    frames["chain_truths"].attrs["problem"] = f"{len(frames['chain_truths'])} random truths"
    frames["chain_truths"].attrs["summary"] = _summary_truths(frames["chain_truths"])
    frames["chain_cell_errors"].attrs["problem"] = (
        "bar case, each cell's strain scaled by its own gain and delayed by its own time, "
        f"{8 if not quick else 1} seed(s); without / with the leave-one-cell-out stderr")
    frames["chain_lead_in"].attrs["problem"] = (
        "bar case after a still lead-in before the touch; the touch fixed at the record's start "
        "against fitted")
    frames["chain_still_noise"].attrs["problem"] = (
        "bar case in AR(1) noise (lag-one 0.9) after a still lead-in whose noise is white and a "
        "quarter as strong; the time-correlated stderr alone (no jackknife)")
    frames["truss_options"].attrs["problem"] = "beta 0.05, tau 6 s, delta 1e-3, 1 % noise"
    frames["truss_video"].attrs["problem"] = (
        "data_samples/cell.toml rendered and tracked (slowkinks.render, pipeline.track), varied "
        "as the clip column says; the fit to psi_frame_deg weighted by psi_frame_stderr_deg; "
        "z = error / stderr, white_ = every frame counted as independent")
    return frames


def main(argv: list[str] | None = None) -> int:
    """Run every table and print them as markdown."""
    return run_main(argv, name="fitting", doc=__doc__, tables=tables, packages=("lmfit",))


if __name__ == "__main__":
    sys.exit(main())
