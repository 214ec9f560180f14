"""tracking.pose: IPPE candidates, psi and its gradient, the Viterbi and trend choosers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tracking.pose import (
    line_pose_candidates,
    persistent_variance,
    pose_candidates,
    psi_deg,
    psi_gradient,
    smooth_series,
    smoothing_matrix,
    square_points,
    trend_breaks,
    trend_path,
    viterbi,
)


def test_pose_candidates_recover_an_exact_pose_and_its_mirror():
    k = np.array([[1500.0, 0, 640], [0, 1500.0, 360], [0, 0, 1]])
    rvec, tvec = np.array([0.4, -0.3, 0.2]), np.array([10.0, -5.0, 300.0])
    img, _ = cv2.projectPoints(square_points(12.0), rvec, tvec, k, None)
    cands = pose_candidates(img.reshape(4, 2), k, 12.0, corner_cov=np.eye(8) * 1e-4)
    assert len(cands) == 2 and cands[0].sse_px2 < 1e-12 < cands[1].sse_px2
    np.testing.assert_allclose(cands[0].tvec, tvec, atol=1e-6)
    np.testing.assert_allclose(cands[0].normal, cv2.Rodrigues(rvec)[0][:, 2], atol=1e-9)
    assert cands[0].chi2 == pytest.approx(0.0, abs=1e-6)
    # the covariance scales with the corner covariance and is tangent to the unit normal
    half = pose_candidates(img.reshape(4, 2), k, 12.0, corner_cov=np.eye(8) * 0.5e-4)[0]
    np.testing.assert_allclose(half.normal_cov, cands[0].normal_cov / 2, rtol=1e-6)
    assert abs(cands[0].normal @ cands[0].normal_cov @ cands[0].normal) < 1e-12


def test_psi_sign_convention_and_smooth_gradient():
    def tiles(psi):
        h = np.radians(psi) / 2
        n_a = np.array([-np.sin(h), 0, -np.cos(h)])  # camera looks along +z
        n_b = np.array([np.sin(h), 0, -np.cos(h)])
        c_a = np.array([-10 * np.cos(h), 0, 300 + 10 * np.sin(h)])
        c_b = np.array([10 * np.cos(h), 0, 300 + 10 * np.sin(h)])
        return n_a, n_b, c_a, c_b

    # with z away from the camera a ridge (hinge nearer) is positive
    assert psi_deg(*tiles(30.0)) == pytest.approx(30.0)
    assert psi_deg(*tiles(-12.0)) == pytest.approx(-12.0)
    for psi in (25.0, 0.0, -7.0):
        n_a, n_b, c_a, c_b = tiles(psi)
        g_a, g_b = psi_gradient(n_a, n_b, c_a, c_b)
        # turning one tile by a small angle about the hinge changes psi by that angle, turning
        # both together leaves it; away from zero this is psi_deg's own derivative
        eps = 1e-5
        turn = cv2.Rodrigues(np.array([0.0, eps, 0.0]))[0]
        d_a, d_b = g_a @ (turn @ n_a - n_a), g_b @ (turn @ n_b - n_b)
        assert abs(d_b) == pytest.approx(np.degrees(eps), rel=1e-3)
        assert d_a + d_b == pytest.approx(0.0, abs=1e-9)
        if psi != 0.0:
            moved = psi_deg(n_a, turn @ n_b, c_a, c_b) - psi_deg(n_a, n_b, c_a, c_b)
            assert d_b == pytest.approx(moved, rel=1e-3)


def test_viterbi_takes_the_cheapest_path():
    rng = np.random.default_rng(0)
    data = rng.uniform(0, 1, (30, 3))
    trans = rng.uniform(0, 1, (29, 3, 3))
    path = viterbi(data, trans)

    def cost(p):
        return data[np.arange(30), p].sum() + trans[np.arange(29), p[:-1], p[1:]].sum()

    # no single-state change of the path lowers its cost, and a few random paths are dearer
    for t in range(30):
        for s in range(3):
            other = path.copy()
            other[t] = s
            assert cost(other) >= cost(path) - 1e-12
    for _ in range(200):
        assert cost(rng.integers(0, 3, 30)) >= cost(path) - 1e-12


def test_line_pose_candidates_recover_a_pose_from_points_on_lines():
    """Points on the images of a marker's outer sides and two inner lines: both minima found,
    the better one at the true pose, its covariance from the points' scatter."""
    k = np.array([[3000.0, 0, 320], [0, 3000.0, 240], [0, 0, 1]])
    rvec, tvec = np.array([0.3, -0.2, 0.1]), np.array([5.0, -3.0, 400.0])
    rot = cv2.Rodrigues(rvec)[0]
    h = 6.0
    rng = np.random.default_rng(1)
    lines, pts, cluster = [], [], []
    # marker-plane lines a x + b y + c = 0 with a parameter along each
    for c_id, (a, b, c) in enumerate([(0, 1, -h), (1, 0, -h), (0, 1, h), (1, 0, h), (1, 0, -2.0),
                                      (0, 1, 1.0)]):
        t = np.linspace(-0.8 * h, 0.8 * h, 20)
        fixed = -c * np.ones_like(t)
        xy = np.column_stack([fixed, t]) if a else np.column_stack([t, fixed])
        world = np.column_stack([xy, np.zeros(len(t))]) @ rot.T + tvec
        img = world @ k.T
        pts.append(img[:, :2] / img[:, 2:] + rng.normal(0, 0.02, (len(t), 2)))
        lines.append(np.tile([a, b, c], (len(t), 1)))
        cluster.append(np.full(len(t), c_id))
    corners = cv2.projectPoints(square_points(12.0), rvec, tvec, k, None)[0].reshape(4, 2)
    edges = (np.vstack(pts), np.vstack(lines).astype(float), np.ones(120),
             np.concatenate(cluster))
    (cands,) = line_pose_candidates(corners[None], [edges], k, 12.0)
    assert len(cands) == 2
    best = cands[0]
    true_normal = rot[:, 2]
    assert np.degrees(np.arccos(best.normal @ true_normal)) < 0.5
    assert np.allclose(best.tvec, tvec, atol=0.5)
    sd = np.sqrt(np.trace(best.normal_cov))
    assert 0.0 < sd < 0.02


def test_smooth_series_follows_a_trend_through_uninformative_samples():
    """A smooth curve with precise samples except a stretch of vague ones: the posterior runs
    through the stretch, its 95 % interval covers the truth, and q comes from the data."""
    rng = np.random.default_rng(3)
    frame = np.arange(200)
    truth = 20.0 * np.cos(np.linspace(0.0, np.pi, 200))
    sd = np.full(200, 0.3)
    sd[90:110] = 8.0
    y = truth + rng.normal(0.0, sd)
    y[95] = 60.0  # an outlier against its stated error
    sd[95] = 0.3
    mean, post, q = smooth_series(frame, y, sd)
    assert np.isfinite(q) and q > 0
    assert np.sqrt(np.mean((mean - truth)[90:110] ** 2)) < 1.0
    assert np.mean(np.abs(mean - truth) < 1.96 * post) >= 0.9
    assert np.all(post[90:110] < 8.0)


def test_quadratic_trend_bridges_a_gap_in_a_parabola_exactly():
    """Order 3 (a locally quadratic trend): a parabola sampled precisely on both sides of a
    40-frame gap is carried through the gap within the samples' error, as its steady
    curvature costs nothing; the locally linear trend (order 2) bends it 0.1 off."""
    frame = np.arange(100.0)
    truth = 5.0 + 0.3 * frame - 0.01 * frame**2
    sd = np.full(100, 0.01)
    sd[30:70] = np.inf
    y = np.where(np.isfinite(sd), truth + np.random.default_rng(1).normal(0.0, 0.01, 100),
                 np.nan)
    mean, post, _ = smooth_series(frame, y, sd, order=3)
    assert np.abs(mean - truth)[30:70].max() < 0.01
    assert np.all(np.abs(mean - truth)[30:70] < 1.96 * post[30:70] + 1e-3)
    linear, _, _ = smooth_series(frame, y, sd)
    assert np.abs(linear - truth)[30:70].max() > 0.05


def test_quadratic_trend_through_a_vague_crossing():
    """A cosine measured precisely where it curves and vaguely through its inflection (as psi
    through a long lens face-on): the locally quadratic trend's error there is under 0.75 of
    the locally linear one's over six seeds, and its 95 % interval still covers."""
    frame = np.arange(240)
    truth = 30.0 * np.cos(np.linspace(0.0, np.pi, 240))
    sd = np.where(np.abs(truth) > 10.0, 0.5, 6.0)
    mid = np.abs(truth) < 10.0
    err = {2: [], 3: []}
    covered = []
    for seed in range(6):
        y = truth + np.random.default_rng(seed).normal(0.0, sd)
        for order in (2, 3):
            mean, post, _ = smooth_series(frame, y, sd, order=order)
            err[order].append((mean - truth)[mid])
            if order == 3:
                covered.append(np.abs(mean - truth) < 1.96 * post)
    rms = {o: np.sqrt(np.mean(np.concatenate(e) ** 2)) for o, e in err.items()}
    assert rms[3] < 0.75 * rms[2]
    assert np.mean(covered) >= 0.9


def _snap(n: int, at: int, frames: int) -> np.ndarray:
    """A slow curved drift from +15 that snaps to -15 over ``frames`` frames after frame
    ``at`` (0: a jump between two samples), the intermediate frames on a straight line."""
    t = np.arange(n, dtype=float)
    drift = 0.002 * (t - n / 2) ** 2
    out = np.where(t <= at, 15.0, -15.0) + drift
    ramp = (t > at) & (t <= at + frames)
    out[ramp] = 15.0 - 30.0 * (t[ramp] - at) / (frames + 1) + drift[ramp]
    return out


@pytest.mark.parametrize("frames", [0, 1, 3, 6])
def test_trend_breaks_find_a_snap_and_the_quadratic_trend_no_longer_bends_into_it(frames):
    """A snap over 0 to 6 frames in a curved drift (samples of 0.1 sd, two seeds; one with
    sd ten times larger in a stretch): the restarts are found just before the snap's first
    frame and its last frame's successor; with them the locally quadratic trend stays within
    3 sd of the truth next to the snap and its RMS error is under half that of either trend
    without them (both bend into the snap and, to follow it, smooth the whole clip less)."""
    n, at = 60, 30
    truth = _snap(n, at, frames)
    frame = np.arange(n)
    for seed in (0, 1):
        sd = np.full(n, 0.1)
        if seed:
            sd[5:20] = 1.0
        y = truth + np.random.default_rng(seed).normal(0.0, sd)
        breaks = trend_breaks(frame, y, sd, order=3)
        assert set(np.flatnonzero(breaks)) == {at + 1, at + frames + 1}
        mean, _, _ = smooth_series(frame, y, sd, order=3, breaks=breaks)
        assert np.abs(mean - truth)[at - 4:at + frames + 6].max() < 0.3
        rms = {o: np.sqrt(np.mean((smooth_series(frame, y, sd, order=o)[0] - truth) ** 2))
               for o in (2, 3)}
        assert np.sqrt(np.mean((mean - truth) ** 2)) < 0.5 * min(rms.values())


def test_trend_breaks_none_in_smooth_sweeps():
    """No restart in smooth series however they are measured: a cosine through a vague
    crossing (sd 0.5, 6 through the middle), the same with errors correlated over frames
    (AR(1), lag-one 0.8, as compression leaves them, at twice their stated sd), and a 4-frame
    clip (too short to tell a snap from a curvature)."""
    frame = np.arange(240)
    truth = 30.0 * np.cos(np.linspace(0.0, np.pi, 240))
    sd = np.where(np.abs(truth) > 10.0, 0.5, 6.0)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        y = truth + rng.normal(0.0, sd)
        assert not trend_breaks(frame, y, sd, order=3).any()
        slow = _ar1(rng, 240, 0.8, 1.0) * 2.0 * sd
        assert not trend_breaks(frame, truth + slow, sd, order=3).any()
    assert not trend_breaks(np.arange(4), np.array([20.0, 20.0, -20.0, -20.0]),
                            np.full(4, 0.1), order=3).any()


def _path_cost(frame, y, r, data, q, path):
    """The cost trend_path gives one fixed path (a one-state chain)."""
    rows = np.arange(len(frame))
    return trend_path(frame, y[rows, path][:, None], r[rows, path][:, None],
                      data[rows, path][:, None], q, width=1)[1]


def test_trend_path_finds_the_cheapest_path_exhaustively():
    """On a chain short enough to try every path, the beam's path is the cheapest of all
    (the cost of a fixed path is the same function's on a one-state chain)."""
    rng = np.random.default_rng(4)
    n_t, n_s = 9, 2
    frame = np.arange(n_t)
    truth = np.linspace(6.0, -6.0, n_t)
    y = np.stack([truth, -truth], axis=1)[..., None] + rng.normal(0.0, 1.0, (n_t, n_s, 1))
    r = np.full((n_t, n_s, 1), 1.0)
    data = rng.uniform(0.0, 2.0, (n_t, n_s))
    q = np.array([[0.01], [1.0]])
    path, cost = trend_path(frame, y, r, data, q)
    every = np.array(np.meshgrid(*[[0, 1]] * n_t, indexing="ij")).reshape(n_t, -1).T
    costs = np.array([_path_cost(frame, y, r, data, q, p) for p in every])  # (paths, Q)
    for row in range(len(q)):
        assert cost[row] == pytest.approx(costs[:, row].min(), abs=1e-9)
        np.testing.assert_array_equal(every[int(np.argmin(costs[:, row]))], path[row])


def test_trend_path_keeps_the_sign_through_a_crossing():
    """Two mirrored branches (psi and -psi, 3 degrees of noise) whose own costs favour the true
    one only slightly and noisily, so that the cheaper branch is wrong in about 40 % of single
    frames: the path follows the true branch through zero rather than reflect there (a V,
    which bends the trend) or take the mirror (dearer over the whole clip), and psi smoothed
    on it keeps its sign wherever |psi| > 2; missing samples are no obstacle."""
    rng = np.random.default_rng(5)
    n_t = 200
    frame = np.arange(n_t)
    truth = 30.0 * np.cos(np.linspace(0.0, np.pi, n_t))
    y = np.stack([truth, -truth], axis=1)[..., None] + rng.normal(0.0, 3.0, (n_t, 2, 1))
    r = np.full((n_t, 2, 1), 9.0)
    r[60:66] = np.nan  # a stretch without samples, and a first sample missing
    r[0, 1] = np.nan
    data = np.column_stack([rng.normal(0.0, 1.0, n_t), rng.normal(0.5, 1.0, n_t)])
    assert 0.3 < np.mean(np.argmin(data, axis=1) == 1) < 0.5
    q = 9.0 * 2.0 ** np.arange(-20.0, 2.0, 2.0)[:, None]
    path, cost = trend_path(frame, y, r, data, q)
    best = path[int(np.argmin(cost))]
    # single frames near zero may take the other branch where it lies nearer the trend, and
    # where there is no sample only the states' own costs choose
    seen = np.isfinite(r[frame, best, 0])
    assert np.all(best[(np.abs(truth) > 8.0) & seen] == 0)
    smooth, _, _ = smooth_series(frame, y[frame, best, 0], np.sqrt(r[frame, best, 0]))
    assert np.all(np.sign(smooth[np.abs(truth) > 2.0]) == np.sign(truth[np.abs(truth) > 2.0]))
    v_path = np.where(frame < n_t // 2, 0, 1)
    assert _path_cost(frame, y, r, data, q, v_path).min() > cost.min() + 10.0


def test_smoothing_matrix_is_the_smoothing_map():
    """Row t of the map, applied to the samples, is the smoothed value at t (with a gap;
    errors well inside their stated sd, so that no sample is down-weighted as an outlier)."""
    frame = np.arange(60.0)
    rng = np.random.default_rng(3)
    y = np.sin(frame / 9.0) + rng.normal(0.0, 0.02, 60)
    sd = np.full(60, 0.05)
    sd[20:26] = np.inf
    for order in (2, 3):
        mean, _, q = smooth_series(frame, np.where(np.isfinite(sd), y, np.nan), sd,
                                   order=order)
        hat = smoothing_matrix(frame, sd, q, order=order)
        assert np.allclose(hat @ np.where(np.isfinite(sd), y, 0.0), mean, atol=1e-9)
        assert np.allclose(hat[:, 20:26], 0.0)


def _ar1(rng, n: int, rho: float, sigma: float) -> np.ndarray:
    e = np.empty(n)
    e[0] = rng.normal(0.0, sigma)
    for t in range(1, n):
        e[t] = rho * e[t - 1] + rng.normal(0.0, sigma * np.sqrt(1.0 - rho**2))
    return e


@pytest.mark.parametrize("order", [2, 3])
def test_persistent_variance_restores_coverage_of_correlated_errors(order):
    """Errors correlated over frames (AR(1), lag-one 0.8) stated at a quarter of their
    variance, as psi through H.264: the smoothed series' posterior alone covers the truth in
    under 55 % of frames (0.38 to 0.42 measured), with the persistent variance from the
    residuals' autocorrelation in over 80 % (0.87: the slowest share stays absorbed), pooled
    over six seeds; white errors stated right get none in most seeds."""
    frame = np.arange(120.0)
    truth = 24.0 * np.cos(np.linspace(0.0, np.pi, 120))
    sd = np.full(120, 0.25)
    bare, fixed, white_added = [], [], 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        y = truth + _ar1(rng, 120, 0.8, 0.5)
        mean, post, q = smooth_series(frame, y, sd, order=order)
        extra = persistent_variance(frame, y - mean, sd**2, sd, q, order=order)
        bare.append(np.abs(mean - truth) < 1.96 * post)
        fixed.append(np.abs(mean - truth) < 1.96 * np.sqrt(post**2 + extra))
        y = truth + rng.normal(0.0, 0.25, 120)
        mean, post, q = smooth_series(frame, y, sd, order=order)
        white_added += bool(np.any(persistent_variance(frame, y - mean, sd**2, sd, q,
                                                       order=order) > 0))
    assert np.mean(bare) < 0.55
    assert np.mean(fixed) > 0.8
    assert white_added <= 2
