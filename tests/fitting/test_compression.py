"""fitting.compression: the codec's lag measured at keyframes, and snap times freed of it.

The decoded series is modelled the way libx264 treats slow motion, measured on real encodes with
known truth (see ``codec_delay``): intra frames show the scene where it is; the frames after one
hold its blocks, so their delay grows by about a frame per frame, overshoots the clip's level
and settles to it (sparse keyframes), or never catches up before the next keyframe (dense
keyframes: a pure hold).
"""

import math

import numpy as np
import pytest

from fitting.compression import (
    PRIOR_LAG_FRAMES,
    CompressionLag,
    compensated_snaps,
    keyframe_jumps,
    lag_correction,
    local_velocity,
    measure_lag,
)
from fitting.events import detect_snaps

FPS = 10.0
N = 1500
THRESHOLD = 0.06
T_SNAP = np.linspace(20.0, 130.0, 12)  # s
SIGMA = 3e-4


def true_strain(t: np.ndarray) -> np.ndarray:
    """Twelve logistic snaps (n, 12) reaching -THRESHOLD at T_SNAP, 0.0004 per frame there."""
    return -2 * THRESHOLD / (1.0 + np.exp(-(t[:, None] - T_SNAP[None, :]) / 7.5))


def codec_delay(phase: np.ndarray, level: float) -> np.ndarray:
    """Delay (frames) of a frame ``phase`` frames after the last keyframe, settling at ``level``.

    Measured on libx264 encodes with known truth (the tracked strain minus the render's truth
    or the lossless FFV1 track of the same frames, regressed on the truth's velocity per phase
    after the keyframe, an offset per cell: benchmarks/compression.py's ``delay_*`` columns):
    the 10 fps sample's scene (12 cells) at crf 18, 23, 28 with keyframes every 30 and 250
    frames, and the 25 and 30 fps lab-look strips (tests/tracking's lab_clip) at crf 18, 23,
    28 every 1 s, 2 s and 250 frames. After a keyframe the delay grows by 0.7 to 1 frame per
    frame (skipped blocks hold the keyframe's image): crf 23 at 10 fps, keyframes every 30,
    0.26, 1.37, 2.25, 3.16 frames at phases 1 to 4 (level 3.1); crf 28 0.7, 1.7, 2.6, 3.6; the
    30 fps lab strip at crf 23 0.8, 1.6, 2.5, 3.2. It reaches the level within 3 to 6 frames,
    mostly overshoots it and settles back: up to 1.1 (crf 23) and 1.26 (crf 28) times the level
    5 to 20 frames after the keyframe at 10 fps; at 25 and 30 fps and crf 23 a peak of 2 to
    4.6 frames at phase 4 over a level of 0.3 to 2. The model of the last session (a delay
    rising linearly over 8 frames) kept it below the level twice as long and never above.
    Here: a rise of one frame per frame from phase 0.8 to 1.25 times the level, then back to it
    with a time constant of 8 frames (the 10 fps sample's shape)."""
    peak = 1.25 * level
    rise = np.clip(np.asarray(phase, dtype=float) - 0.8, 0.0, None)
    return np.where(rise < peak, rise, level + (peak - level) * np.exp(-(rise - peak) / 8.0))


def decoded(gop: int, delay_frames: float | None, seed: int) -> tuple[np.ndarray, ...]:
    """Times, the decoded series and keyframe flags: keyframes every ``gop`` frames; after each
    one the delay settles at ``delay_frames`` (``codec_delay``; None: a hold until the next)."""
    t = np.arange(N) / FPS
    key = np.arange(N) % gop == 0
    phase = np.arange(N) - np.flatnonzero(key)[np.searchsorted(np.flatnonzero(key),
                                                               np.arange(N), "right") - 1]
    delay = phase if delay_frames is None else codec_delay(phase, delay_frames)
    y = true_strain(t - delay / FPS)
    y = y + np.random.default_rng(seed).normal(0.0, SIGMA, y.shape)
    return t, y, key


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lag_measured_at_sparse_keyframes(seed):
    t, y, key = decoded(250, 3.0, seed)
    lag = measure_lag(t, y, key, sigma=SIGMA)
    assert lag.measured and not lag.keyframes_only
    assert lag.gop_frames == 250
    assert abs(lag.lag_s - 0.3) < 3 * lag.stderr_s
    assert lag.stderr_s < 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_snaps_within_a_frame_after_the_correction(seed):
    t, y, key = decoded(250, 3.0, seed)
    plain = np.array([e.t_snap for e in detect_snaps(t, y, threshold=THRESHOLD, sigma=SIGMA)])
    assert np.mean(plain - T_SNAP) * FPS > 2.0  # the lag the correction must take out
    events, lag = compensated_snaps(t, y, key, threshold=THRESHOLD, sigma=SIGMA)
    t_snap = np.array([e.t_snap for e in events])
    stderr = np.array([e.stderr for e in events])
    # with the measured profile (codec_delay) the centred fit's after side sees the rise and
    # the overshoot, which nearly cancel: seeds 0 to 7 -0.19 to +0.32 frames mean (under the
    # last session's 8-frame build-up 0.1 to 0.6 late; the real encodes of codec_lag, whose
    # overshoot is larger at crf 28: -0.71 to -0.17)
    assert abs(np.mean(t_snap - T_SNAP)) * FPS < 0.5
    assert np.sqrt(np.mean((t_snap - T_SNAP) ** 2)) * FPS < 1.0
    assert np.mean(np.abs(t_snap - T_SNAP) < 2 * stderr) >= 10 / 12
    assert all("compression lag" in e.message for e in events)


def test_stderr_covers_a_delay_that_differs_from_snap_to_snap():
    """Each snap with its own delay (about the mean by 40 %: on the 10 fps sample's encodes a
    snap's delay was 24 to 54 % off the clip's mean, crf 23: 1.1 to 4.4 frames about 2.8): the
    snaps' stderr covers that scatter at its stated level, and is not a blanket either."""
    z = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        t, _, key = decoded(250, 0.0, seed)
        phase = np.arange(N) % 250
        delay = 3.0 * np.clip(1 + 0.4 * rng.standard_normal(T_SNAP.size), 0.2, None)
        y = true_strain(t)
        for j in range(T_SNAP.size):
            y[:, j] = true_strain(t - codec_delay(phase, delay[j]) / FPS)[:, j]
        y = y + rng.normal(0.0, SIGMA, y.shape)
        events, _ = compensated_snaps(t, y, key, threshold=THRESHOLD, sigma=SIGMA)
        z.extend((e.t_snap - ts) / e.stderr for e, ts in zip(events, T_SNAP, strict=True))
    z = np.array(z)
    assert np.mean(np.abs(z) < 2) >= 0.95
    assert 0.5 < np.sqrt(np.mean(z**2)) < 1.3


def test_dense_keyframes_time_the_snaps_from_keyframes_alone():
    t, y, key = decoded(10, None, 4)
    events, lag = compensated_snaps(t, y, key, threshold=THRESHOLD, sigma=SIGMA)
    assert lag.keyframes_only
    t_snap = np.array([e.t_snap for e in events])
    assert np.sqrt(np.mean((t_snap - T_SNAP) ** 2)) * FPS < 1.0
    assert all(key[e.index] for e in events)  # indices into the full arrays, at keyframes


def test_intra_only_video_is_left_alone():
    t, y, key = decoded(1, 0.0, 5)
    events, lag = compensated_snaps(t, y, key, threshold=THRESHOLD, sigma=SIGMA)
    assert lag.lag_s == 0.0 and lag.gop_frames == 1.0 and lag.drift is None
    plain = detect_snaps(t, y, threshold=THRESHOLD, sigma=SIGMA)
    assert [e.t_snap for e in events] == [e.t_snap for e in plain]
    correction, stderr = lag_correction(t, y, key, lag, sigma=SIGMA)
    assert not correction.any() and not stderr.any()


def test_no_keyframe_information_is_plain_detection():
    t, y, _ = decoded(250, 3.0, 6)
    events, lag = compensated_snaps(t, y, None, threshold=THRESHOLD, sigma=SIGMA)
    assert lag is None
    assert [e.t_snap for e in events] == [
        e.t_snap for e in detect_snaps(t, y, threshold=THRESHOLD, sigma=SIGMA)]


def wandering(seed: int, gop: int, lag_frames: float = 1.0, fps: float = 30.0, n: int = 4500
              ) -> tuple[np.ndarray, ...]:
    """A 30 fps series whose inter frames lag by ``lag_frames`` (``codec_delay``) under a codec
    error that wanders: what libx264 did to a 30 fps lab-look strip (tests/tracking's
    lab_clip, crf 18 and 23, keyframes every 30 to 250 frames), measured against the lossless
    track of the same frames: strain errors of 1.2e-3 RMS correlated over tens of frames (blocks
    held, then updated, as the dots drift across the pixel grid), about half as large in the
    keyframes themselves; snaps moving 2.5e-4 per frame."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fps
    key = np.arange(n) % gop == 0
    phase = np.arange(n) % gop
    a = math.exp(-1.0 / 20.0)
    steps = rng.normal(0.0, 1.2e-3 * math.sqrt(1 - a * a), (n, T_SNAP.size))
    wander = np.empty_like(steps)
    wander[0] = rng.normal(0.0, 1.2e-3, T_SNAP.size)
    for i in range(1, n):
        wander[i] = a * wander[i - 1] + steps[i]
    delay = codec_delay(phase, lag_frames)[:, None] / fps
    y = -2 * THRESHOLD / (1.0 + np.exp(-(t[:, None] - delay - T_SNAP[None, :]) / 4.0))
    y = y + np.where(key[:, None], 0.5, 1.0) * wander + rng.normal(0.0, 4e-4, y.shape)
    return t, y, key


@pytest.mark.parametrize(("seed", "gop"), [(0, 30), (1, 60)])
def test_lag_under_a_wandering_codec_error(seed, gop):
    """The jumps against lines centred on the keyframes: a line through the frames before a
    keyframe alone moves its value there against its slope with the wander (the lab clip read
    -2.9 frames where the codec's lag was +0.7; in this model that regression needed the
    instrumented fallback, which read the lag to +- 2.1 to 2.7 frames)."""
    t, y, key = wandering(seed, gop)
    lag = measure_lag(t, y, key, sigma=4e-4)
    assert lag.measured and not lag.keyframes_only
    assert abs(lag.lag_s * 30.0 - 1.0) < max(2 * lag.stderr_s * 30.0, 0.3)
    assert abs(lag.lag_s * 30.0 - 1.0) < 0.5
    assert lag.stderr_s * 30.0 < 0.5


def test_one_keyframe_cannot_measure_and_says_so():
    t, y, _ = decoded(250, 3.0, 7)
    key = np.zeros(N, dtype=bool)
    key[0] = True
    lag = measure_lag(t, y, key, sigma=SIGMA)
    assert not lag.measured and "cannot be measured" in lag.message
    events, _ = compensated_snaps(t, y, key, threshold=THRESHOLD, sigma=SIGMA)
    assert all(e.snapped for e in events)  # timed as they are, not dropped


def _short_clip(seed: int, drift: float) -> tuple[np.ndarray, ...]:
    """A 268-frame clip at libx264's default spacing (keyframes at 0 and 250: too few to
    measure the lag) of ten logistic snaps 2 s apart, 3 frames late after the settling of
    ``codec_delay``, plus an error growing by ``drift`` per frame since the last keyframe (the
    codec's drift: on a 20 fps 6-cell strip through libx264 crf 23 and libx265 it grows to
    +0.001 to +0.003 by frame 250 and drops back to 0 at the keyframe). Returns times, the
    truth, the decoded series and the keyframe flags."""
    n = 268
    t = np.arange(n) / FPS
    key = np.isin(np.arange(n), [0, 250])
    phase = np.arange(n) - np.where(np.arange(n) >= 250, 250, 0)
    t_snap = np.linspace(5.0, 23.0, 10)

    def strain(at: np.ndarray) -> np.ndarray:
        return -2 * THRESHOLD / (1.0 + np.exp(-(at[:, None] - t_snap[None, :]) / 1.5))

    y = strain(t - codec_delay(phase, 3.0) / FPS) + drift * phase[:, None]
    y = y + np.random.default_rng(seed).normal(0.0, SIGMA, y.shape)
    return t, strain(t), y, key


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unmeasured_lag_is_in_the_stated_errors(seed):
    """Too few keyframes to measure the lag: the snaps (3 frames late) stay where they are but
    their stderr covers the lag, and the strain's stated error covers the lag x velocity and
    the codec's drift measured at the one keyframe past the first. Before the prior (seeds 0 to
    2) the snaps were 55 to 108 stderr late and the strain interval covered 0.20 to 0.21 of the
    samples; now 1.3 to 1.7 stderr and 1.00."""
    t, truth, y, key = _short_clip(seed, 1e-5)
    lag = measure_lag(t, y, key, sigma=SIGMA)
    assert not lag.measured and f"0 +- {PRIOR_LAG_FRAMES:g} frames" in lag.message
    events, _ = compensated_snaps(t, y, key, threshold=THRESHOLD, sigma=SIGMA)
    t_true = [detect_snaps(t, truth[:, [j]], threshold=THRESHOLD, sigma=SIGMA)[0].t_snap
              for j in range(truth.shape[1])]
    z = np.array([(e.t_snap - tt) / e.stderr for e, tt in zip(events, t_true, strict=True)
                  if e.snapped])
    assert z.size >= 8 and np.all(np.abs(z) < 2.5) and np.mean(np.abs(z) < 2) >= 0.9
    assert np.all(z > 0)  # still late: nothing was taken out
    _, stderr = lag_correction(t, y, key, lag, sigma=SIGMA)
    inside = np.abs(y - truth) < 1.96 * np.hypot(SIGMA, stderr)
    assert inside.mean() >= 0.9


@pytest.mark.parametrize("seed", [0, 1])
def test_a_drift_common_to_every_series_is_taken_out(seed):
    """The codec's drift as on the team renderer's strips: every series' inter-coded frames
    rise to a common level (0.0015, five times the noise, within about 20 frames of each
    keyframe) and fall back at the next; each series also wanders on its own (sd 0.0005, per
    keyframe interval). Taken out (the level from the jumps at frame 250), the drift's RMS
    error left is under half of it (the series' own parts, a third of it, stay; so does the
    lag of 3 frames, unmeasured), the interval still
    covering the truth; where the series' own parts have no common level (the tests' lab
    look), nothing is taken out. Before the drift (session 8), nothing was."""
    t, truth, y, key = _short_clip(seed, 0.0)
    phase = np.arange(t.size) - np.where(np.arange(t.size) >= 250, 250, 0)
    rng = np.random.default_rng(10 + seed)
    own = 5e-4 * rng.standard_normal((2, y.shape[1]))[(np.arange(t.size) >= 250).astype(int)]
    rise = (1.0 - np.exp(-phase / 8.0))[:, None]
    for common, check in ((1.5e-3, "taken out"), (0.0, "kept")):
        drift = (common + own) * rise
        decoded = y + drift
        lag = measure_lag(t, decoded, key, sigma=SIGMA)
        correction, stderr = lag_correction(t, decoded, key, lag, sigma=SIGMA)
        before = np.sqrt(np.mean(drift**2))
        after = np.sqrt(np.mean((drift + correction) ** 2))
        inside = np.abs(decoded + correction - truth) < 1.96 * np.hypot(SIGMA, stderr)
        assert inside.mean() >= 0.93, (check, inside.mean())
        if check == "taken out":
            assert lag.drift is not None and lag.drift.measured[0]
            assert abs(lag.drift.offset[0] - common) < 2.5 * lag.drift.stderr[0]
            assert after < 0.5 * before, (before, after)
        else:
            assert np.abs(correction).max() < SIGMA and after <= 1.02 * before


def test_jumps_at_fewer_than_three_keyframes_cannot_measure():
    """Two keyframes past the first (a 60 s clip at libx264's default spacing): the jumps at
    one keyframe share its coding, so however many series move there, too few to measure."""
    t, y, key = decoded(250, 3.0, 9)
    short = measure_lag(t[:600], y[:600], key[:600], sigma=SIGMA)
    assert not short.measured and "3 keyframes" in short.message
    longer = measure_lag(t[:1000], y[:1000], key[:1000], sigma=SIGMA)
    assert longer.measured and abs(longer.lag_s - 0.3) < 3 * longer.stderr_s


def test_jumps_are_delay_times_velocity():
    """Noise-free: the jumps regress on the velocities with the slope of the delay (a line's
    miss of the curvature cancels over the snap's two sides), and each one is near it."""
    t = np.arange(N) / FPS
    key = np.arange(N) % 100 == 0
    y = np.where(key[:, None], true_strain(t), true_strain(t - 0.3))
    jumps = keyframe_jumps(t, y, key, sigma=1e-6)
    moving = np.abs(jumps.velocity) > 1e-3
    assert moving.sum() >= 20
    np.testing.assert_allclose(jumps.jump[moving] / jumps.velocity[moving], 0.3, rtol=0.6)
    lag = measure_lag(t, y, key, sigma=SIGMA)
    assert lag.lag_s == pytest.approx(0.3, rel=0.05)


def test_local_velocity_of_ramps_with_gaps():
    t = np.arange(200) / FPS
    y = np.column_stack([0.002 * t, -0.01 * t + 1.0])
    y[50:55, 0] = np.nan
    v = local_velocity(t, y)
    np.testing.assert_allclose(v[:, 0], 0.002, rtol=1e-9)
    np.testing.assert_allclose(v[:, 1], -0.01, rtol=1e-9)


def test_lag_correction_is_the_lag_times_the_velocity_at_inter_frames():
    t = np.arange(300) / FPS
    y = np.column_stack([0.004 * t, np.zeros_like(t)])
    key = np.arange(300) % 100 == 0
    lag = CompressionLag(0.3, 0.04, 0.03, 30, 100.0, False, "")
    correction, stderr = lag_correction(t, y, key, lag)
    for part in (correction, stderr):
        assert np.all(part[key] == 0.0) and np.all(part[:, 1] == 0.0)
    np.testing.assert_allclose(correction[~key, 0], 0.3 * 0.004, rtol=1e-9)
    np.testing.assert_allclose(stderr[~key, 0], 0.05 * 0.004, rtol=1e-9)
    unmeasured = CompressionLag(np.nan, np.nan, np.nan, 0, 250.0, False, "")
    correction, stderr = lag_correction(t, y, key, unmeasured, sigma=SIGMA)
    assert not correction.any() and np.all(stderr[key] == 0.0)
    # the prior on the lag times the velocity, and the RMS of the jumps at the keyframes
    jumps = keyframe_jumps(t, y, key, sigma=SIGMA)
    drift = np.sqrt(np.mean(jumps.jump**2))
    np.testing.assert_allclose(stderr[~key, 0], np.hypot(PRIOR_LAG_FRAMES * 0.004 / FPS, drift),
                               rtol=1e-9)
    unsettled = CompressionLag(0.3, 0.04, 0.0, 30, 10.0, True, "")
    correction, stderr = lag_correction(t, y, key, unsettled)
    assert not correction.any()
    np.testing.assert_allclose(stderr[~key, 0], np.hypot(0.3, 0.04) * 0.004, rtol=1e-9)


def test_corrected_series_measure_no_lag_and_keep_their_snaps():
    """Undoing the measured lag in the samples leaves no lag to measure, and the snaps of the
    corrected series come out as the compensated snaps of the raw ones."""
    t, y, key = decoded(250, 3.0, 8)
    lag = measure_lag(t, y, key, sigma=SIGMA)
    correction, _ = lag_correction(t, y, key, lag)
    again = measure_lag(t, y + correction, key, sigma=SIGMA)
    assert abs(again.lag_s) < 2 * again.stderr_s + 0.01
    direct = detect_snaps(t, y + correction, threshold=THRESHOLD, sigma=SIGMA)
    compensated, _ = compensated_snaps(t, y, key, threshold=THRESHOLD, sigma=SIGMA)
    dt = np.array([a.t_snap - b.t_snap for a, b in zip(direct, compensated, strict=True)])
    assert np.sqrt(np.mean(dt**2)) * FPS < 0.5


def test_rows_before_the_first_keyframe_have_no_drift_and_no_warning():
    """Rows before the first keyframe (a clip tracked from a later reference frame, a stream
    cut mid-GOP) have a negative phase: log1p warned 'divide by zero' / 'invalid value' on
    the user's terminal (helper R's review); they take no drift."""
    import warnings

    from fitting.compression import _rise

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        share = _rise(np.array([-7.0, -5.0, -1.0, 0.0, 10.0]), 20.0)
    assert np.array_equal(share[:4], np.zeros(4)) and 0.0 < share[4] < 1.0
