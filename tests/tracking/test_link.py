"""tracking.link: cell numbering per DESIGN section 4, linking, strain and its error."""

import numpy as np
import pytest
from test_dots_synth import strip_truth

from tracking.link import (
    VELOCITY_GAIN,
    DotLinker,
    PairingError,
    assign_cells,
    cell_strain,
    gain_error,
    jitter_scale,
    match_nearest,
    midline_scale,
    strip_axis,
)


@pytest.mark.parametrize("angle", [0, 10, 30, 44.9, 45, 45.1, 45.4, 45.7, 46, 60, 80, 90, -20,
                                   135, 170])
def test_cells_numbered_from_left_or_top_end(angle):
    rng = np.random.default_rng(int(abs(angle) * 10))
    n = 7
    xy, cell_of_pair = strip_truth(n, np.zeros((1, n)), centre=(300, 200), angle_deg=angle,
                                   pitch=40, width=30)
    xy = xy[0] + rng.normal(0, 0.2, xy[0].shape)
    perm = rng.permutation(2 * n)  # detections come in no particular order
    pairs = assign_cells(xy[perm], n)
    got = perm[pairs]  # back to the generator's dot numbers, cell 1 first
    for cell, (i, j) in enumerate(got, start=1):
        assert {i // 2} == {j // 2}  # both dots of one pair
        assert cell_of_pair[i // 2] == cell


def test_exactly_45_degrees_counts_as_horizontal():
    # cell centres on the diagonal running down to the right, and up to the right
    for sign in (1, -1):
        c = np.array([[k * 30.0, sign * k * 30.0] for k in range(4)])
        off = np.array([10.0, -sign * 10.0])
        xy = np.concatenate([c + off, c - off])
        u = strip_axis(xy)
        assert u[0] > 0 and np.isclose(abs(u[0]), abs(u[1]))
        pairs = assign_cells(xy, 4)
        assert xy[pairs[0]].mean(0)[0] == pytest.approx(0.0)  # cell 1 at the left end


def test_noisy_45_degree_strip_is_numbered_from_the_left():
    # the measured axis of a 45 degree strip wobbles by hundredths of a degree with the noise
    # and the strains; the numbering must not
    for seed in range(20):
        rng = np.random.default_rng(seed)
        strain = rng.uniform(-0.1, 0.05, (1, 8))
        xy, _ = strip_truth(8, strain, centre=(300, 300), angle_deg=45.0, pitch=50, width=35)
        pairs = assign_cells(xy[0] + rng.normal(0, 0.3, xy[0].shape), 8)
        assert xy[0][pairs[0]].mean(0)[0] < xy[0][pairs[-1]].mean(0)[0]


def test_wrong_count_and_skewed_pairs_are_refused():
    xy, _ = strip_truth(3, np.zeros((1, 3)), centre=(100, 100), angle_deg=0, pitch=40, width=30)
    with pytest.raises(PairingError, match="5 dots for 3 cells"):
        assign_cells(xy[0][:5], 3)
    skew = xy[0].copy()
    skew[1::2, 0] += 35  # each pair's second dot moved far along the axis
    with pytest.raises(PairingError, match="perpendicular"):
        assign_cells(skew, 3)


def test_match_nearest_is_one_to_one_within_the_gate():
    pred = np.array([[0.0, 0.0], [10.0, 0.0], [50.0, 50.0]])
    cand = np.array([[1.0, 0.0], [9.5, 0.0], [0.5, 0.2], [80.0, 80.0]])
    j = match_nearest(pred, cand, gate=3.0)
    assert list(j) == [2, 1, -1]


def test_linker_predicts_constant_velocity_and_holds_after_memory():
    lk = DotLinker(np.array([[0.0, 0.0], [100.0, 0.0]]), 0, memory=3)
    lk.update(1, np.array([[2.0, 1.0], [100.0, 0.0]]), np.array([True, True]))
    assert np.allclose(lk.predict(2)[0], [4.0, 2.0])
    lk.update(2, np.array([[np.nan, np.nan], [100.0, 0.0]]), np.array([False, True]))
    assert np.allclose(lk.predict(3)[0], [6.0, 3.0])  # lost: still moving
    assert np.allclose(lk.predict(10)[0], [8.0, 4.0])  # beyond memory: held
    assert lk.gate == pytest.approx(40.0)


def test_strain_and_its_error_from_centre_errors():
    n_t = 5
    xy = np.zeros((n_t, 2, 2))
    d = np.array([50.0, 51.0, 52.0, np.nan, 49.0])
    xy[:, 1, 1] = d  # dots joined along y
    err = np.full((n_t, 2, 2), 0.1)
    err[:, :, 1] = 0.2  # only the error along the joining line counts
    d_px, strain, se, scale = cell_strain(xy, err, np.array([[0, 1]]), ref=1)
    assert scale == 1.0  # too short to judge the jitter
    assert np.allclose(strain[:, 0], d / 51.0 - 1, equal_nan=True)
    var_d = 2 * 0.2**2
    expect = np.sqrt(var_d + (d / 51) ** 2 * var_d) / 51
    expect[1] = 0.0  # the reference frame's strain is 0 by definition
    assert np.allclose(se[:, 0], expect, equal_nan=True)
    assert np.isnan(strain[3, 0]) and np.isnan(se[3, 0])  # a lost dot: nothing invented


def test_jitter_scale_finds_underestimated_errors():
    rng = np.random.default_rng(0)
    t = np.arange(300)[:, None]
    trend = 60 + 3 * np.tanh((t - 150) / 30.0)  # a slow snap
    d = trend + rng.normal(0, 0.05, (300, 4))
    assert jitter_scale(d, np.full_like(d, 0.05**2)) == pytest.approx(1.0, abs=0.1)
    assert jitter_scale(d, np.full_like(d, 0.025**2)) == pytest.approx(2.0, rel=0.1)
    assert jitter_scale(d, np.full_like(d, 0.1**2)) == 1.0  # never shrinks


def test_reference_part_of_the_strain_error():
    # the part of strain_stderr from d_ref alone: common to every frame of the cell, also in
    # the reference frame; the rest is the frame's own error
    n_t = 4
    xy = np.zeros((n_t, 2, 2))
    d = np.array([50.0, 51.0, 52.0, np.nan])
    xy[:, 1, 1] = d
    err = np.full((n_t, 2, 2), 0.2)
    *plain, = cell_strain(xy, err, np.array([[0, 1]]), ref=1)
    d_px, strain, se, scale, ref_se = cell_strain(xy, err, np.array([[0, 1]]), ref=1,
                                                  reference_part=True)
    assert len(plain) == 4 and np.allclose(plain[2], se, equal_nan=True)
    var_d = 2 * 0.2**2
    assert np.allclose(ref_se[:, 0], (d / 51) * np.sqrt(var_d) / 51, equal_nan=True)
    own = np.sqrt(var_d) / 51
    assert np.allclose(se[[0, 2], 0] ** 2, own**2 + ref_se[[0, 2], 0] ** 2)
    assert np.isnan(ref_se[3, 0])


def test_linker_averages_steps_and_carried_dots_follow_the_strip():
    lk = DotLinker(np.array([[0.0, 0.0], [100.0, 0.0]]), 0, memory=3)
    lk.update(1, np.array([[2.0, 0.0], [102.0, 0.0]]), np.array([True, True]))
    lk.update(2, np.array([[2.0, 0.0], [102.0, 0.0]]), np.array([True, True]))
    # a shaking camera's step back is averaged with the one before, not extrapolated alone
    assert np.allclose(lk.predict(3)[0], [2.0 + 2.0 * (1 - VELOCITY_GAIN), 0.0])
    carried = np.array([[9.0, 9.0], [50.0, 5.0]])
    lk.update(3, np.array([[np.nan, np.nan], [110.0, 0.0]]), np.array([False, True]),
              carried=carried)
    assert np.allclose(lk.last, [[9.0, 9.0], [110.0, 0.0]]) and (lk.seen == 3).all()


def _codec_like_strip(seed, *, n_t=240, n_cells=8, sd=0.08, rho=0.9, stated=0.02,
                      key_every=0, key_sd=None, shared=0.0):
    """A tilted, drifting strip whose cells snap one after another, with dot errors that
    are AR(1) in time (lag-one correlation ``rho``, sd ``sd`` px) as a codec's are, and a
    smaller stated error ``stated`` (the noise the codec leaves in the image). key_every:
    a keyframe every so many frames, whose errors have sd ``key_sd`` and are fresh.
    shared: the share of each cell's error common to its two dots."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_t)[:, None]
    strain = -0.04 * (1 + np.tanh((t - 40 - 20 * np.arange(n_cells)[None]) / 40.0))
    strain -= strain[0]
    drift = np.column_stack([0.2 * np.arange(n_t), 0.05 * np.arange(n_t)])
    xy, cell_of_pair = strip_truth(n_cells, strain, centre=(300, 200), angle_deg=25,
                                   pitch=40, width=45, drift=drift)
    noise = np.zeros((n_t, 2 * n_cells, 2))
    kick = rng.normal(0, sd * np.sqrt(1 - rho**2), noise.shape)
    common = rng.normal(0, sd * np.sqrt(1 - rho**2), (n_t, n_cells, 1, 2))
    kick = np.sqrt(1 - shared) * kick + np.sqrt(shared) * np.repeat(common, 2, 2).reshape(
        kick.shape)
    noise[0] = kick[0] / np.sqrt(1 - rho**2)
    key = np.zeros(n_t, bool)
    if key_every:
        key[::key_every] = True
    for i in range(1, n_t):
        noise[i] = rho * noise[i - 1] + kick[i]
    if key_every:  # keyframes coded on their own: a fresh, smaller error
        noise[key] = rng.normal(0, key_sd, noise[key].shape)
    meas = xy + noise
    # the contract's cell order, as track_strip hands the dots over
    order = np.argsort(cell_of_pair)
    idx = np.stack([2 * order, 2 * order + 1], 1).ravel()
    truth = np.linalg.norm(xy[:, 1::2] - xy[:, 0::2], axis=2)[:, order]
    return meas[:, idx], np.full_like(meas, stated), truth / truth[0] - 1, key


def _coverage(strain, se, truth):
    z = (strain - truth)[1:] / se[1:]
    return float(np.mean(np.abs(z) <= 1.96))


def test_errors_alike_over_many_frames_are_covered():
    """Dot errors four times the stated ones and alike over about ten frames (a codec's):
    the scatter of d about local trends sees only part of them (coverage 0.78 to 0.85 with
    jitter_scale alone over these seeds, its scale 2.3 to 2.7), the cells' mid-points see
    all of them."""
    pairs = np.arange(16).reshape(8, 2)
    covered = []
    for seed in range(4):
        xy, err, truth, _ = _codec_like_strip(seed)
        d, strain, se, scale = cell_strain(xy, err, pairs, 0)
        assert 3.0 <= scale <= 5.0  # truth: 4
        covered.append(_coverage(strain, se, truth))
    assert 0.92 <= np.mean(covered) <= 0.98, covered


def test_midline_scale_leaves_honest_errors_alone():
    """White errors as stated: no scale (the chi2's own sampling noise is not a codec)."""
    pairs = np.arange(16).reshape(8, 2)
    for seed in range(3):
        xy, err, truth, _ = _codec_like_strip(seed, rho=0.0, sd=0.02)
        d = np.linalg.norm(xy[:, 1::2] - xy[:, 0::2], axis=2)
        var_d = np.full_like(d, 2 * 0.02**2)
        assert midline_scale(xy, err, pairs, d, var_d) == (1.0, None)
        assert 0.93 <= _coverage(*cell_strain(xy, err, pairs, 0)[1:3], truth) <= 0.98


def test_errors_the_two_dots_share_do_not_widen_the_strain():
    """Half of each cell's error common to its two dots: it moves the mid-point, not d, so
    the fast errors' ratio takes it out (the mid-points alone read 4 sqrt(1.5) = 4.9)."""
    pairs = np.arange(16).reshape(8, 2)
    xy, err, truth, _ = _codec_like_strip(1, shared=0.5)
    d, strain, se, scale = cell_strain(xy, err, pairs, 0)
    assert 2.4 <= scale <= 3.5  # truth: 4 sqrt(0.5) = 2.8 on d
    assert 0.92 <= _coverage(strain, se, truth) <= 0.99


def test_keyframes_keep_their_own_smaller_errors():
    """A keyframe every 20 frames with errors a third of the others': its scale is its own,
    so the reference frame (a keyframe) does not widen every frame's interval by the inter
    frames' error (pooled, the clip covers 0.97 to 0.98 over seeds 0 to 3)."""
    pairs = np.arange(16).reshape(8, 2)
    xy, err, truth, key = _codec_like_strip(2, key_every=20, key_sd=0.027, rho=0.6)
    d = np.linalg.norm(xy[:, 1::2] - xy[:, 0::2], axis=2)
    var_d = np.full_like(d, 2 * 0.02**2)
    inter, at_key = midline_scale(xy, err, pairs, d, var_d, keyframe=key)
    assert 3.3 <= inter <= 4.7 and 1.0 <= at_key <= 1.8  # truth: 4 and 1.35
    _, strain, se, _ = cell_strain(xy, err, pairs, 0, keyframe=key)
    _, _, se_pooled, _ = cell_strain(xy, err, pairs, 0)
    assert np.nanmedian(se[1:] / se_pooled[1:]) < 0.85
    assert 0.92 <= _coverage(strain, se, truth) <= 0.98


def test_one_dot_off_for_a_few_frames_is_no_codec():
    """A dot the tracker took 0.5 px off in 10 frames (something at its edge): an outlier
    among the mid-points, left out; without the cut the clip's scale read 2.0."""
    pairs = np.arange(16).reshape(8, 2)
    xy, err, truth, _ = _codec_like_strip(0, rho=0.0, sd=0.02)
    xy[100:110, 5] += 0.5
    d = np.linalg.norm(xy[:, 1::2] - xy[:, 0::2], axis=2)
    var_d = np.full_like(d, 2 * 0.02**2)
    assert midline_scale(xy, err, pairs, d, var_d) == (1.0, None)


def _with_gains(xy, sd_gain, rng):
    """Each dot of the strip ``xy`` (n_t, 2 n_cells, 2) reads its motion along its pair's
    line, relative to the pair's mid-point, a random fraction (sd ``sd_gain``) off, as over
    a static texture; and the cells' true strain gains (g_a + g_b) / 2."""
    a, b = xy[:, 0::2], xy[:, 1::2]
    mid = 0.5 * (a + b)
    e = (b - a) / np.linalg.norm(b - a, axis=2, keepdims=True)
    g = rng.normal(0, sd_gain, (2, a.shape[1]))
    out = xy.copy()
    for k, dot in enumerate((a, b)):
        travel = ((dot - mid) - (dot[0] - mid[0]))
        along = (travel * e).sum(2, keepdims=True)
        out[:, k::2] += g[k][None, :, None] * along * e
    return out, g.mean(0)


def test_gain_error_measures_the_spread_of_the_cells_strain_scales():
    """Dots that read their travel 1 % off each (a static texture under them): the cells'
    strains are scaled by 1 + kappa, kappa 0.7 % RMS, which no scatter shows; the mid-points
    across the axis move by (g_b - g_a) / 4 of d's change, and give kappa's spread. No gains
    give none, errors alike over a few frames (a codec's) little."""
    pairs = np.arange(16).reshape(8, 2)
    rng = np.random.default_rng(5)
    stated, true, codec = [], [], []
    for seed in range(4):
        xy, err, truth, _ = _codec_like_strip(seed, rho=0.0, sd=0.02)
        biased, kappa = _with_gains(xy, 0.01, rng)
        d = np.linalg.norm(biased[:, 1::2] - biased[:, 0::2], axis=2)
        stated.append(gain_error(biased, err, pairs, d, 0))
        true.append(np.sqrt(np.mean(kappa**2)))
        # without gains: the white errors' slopes, or a codec's alike over tens of frames
        d0 = np.linalg.norm(xy[:, 1::2] - xy[:, 0::2], axis=2)
        assert gain_error(xy, err, pairs, d0, 0) <= 0.001
        xc, ec, _, _ = _codec_like_strip(seed, rho=0.6, sd=0.04)
        dc = np.linalg.norm(xc[:, 1::2] - xc[:, 0::2], axis=2)
        codec.append(gain_error(xc, ec, pairs, dc, 0))
    # the pooled spread's own sampling noise, clipped at 0, leaves a floor (0 to 0.3 %; a
    # codec's errors at lag-one 0.9 and 0.06 px read 0.6 to 1.2 %: over-stated, not under)
    assert np.mean(codec) <= 0.002, codec
    # the pooled statement against the truth's spread (each clip's has 8 cells' sampling)
    ratio = np.sqrt(np.mean(np.square(stated)) / np.mean(np.square(true)))
    assert 0.7 <= ratio <= 1.4, (stated, true)
    assert np.isnan(gain_error(xy[:, :4], err[:, :4], pairs[:2], d0[:, :2], 0))


def test_a_frame_with_fewer_cells_than_the_curve_has_terms_is_no_crash():
    """Precise dots (0.001 px: an all-intra H.264 clip's) and a frame where only two of
    eight cells (the two ends) are seen: that frame's curve (three terms) is underdetermined,
    which made midline_scale raise LinAlgError; the frame now adds nothing."""
    pairs = np.arange(16).reshape(8, 2)
    xy, err, truth, _ = _codec_like_strip(0, rho=0.0, sd=0.001)
    err = np.full_like(xy, 0.001)
    xy[12, 2:14] = np.nan
    err[12, 2:14] = np.nan
    d = np.linalg.norm(xy[:, 1::2] - xy[:, 0::2], axis=2)
    var_d = np.full_like(d, 2 * 0.001**2)
    inter, _ = midline_scale(xy, err, pairs, d, var_d)
    assert 1.0 <= inter < 1.5
    _, strain, se, _ = cell_strain(xy, err, pairs, 0)
    assert np.isnan(strain[12, 1:7]).all() and np.isfinite(strain[12, [0, 7]]).all()


def test_cells_lost_for_most_of_the_clip_leave_the_codec_scale():
    """Cells hidden from frame 60 on (a hand over part of the strip), two of four: the frames
    left with two cells fit the per-frame line exactly, and counting their zero residuals
    as degrees of freedom read the codec's scale as 1.0 (the stated error then 2.5 times
    too small); those frames now add nothing (all cells seen: 2.4 to 3.2 over these seeds)."""
    for seed in range(2):
        xy, err, _, _ = _codec_like_strip(seed, n_cells=4)
        xy[60:, :4] = np.nan
        err[60:, :4] = np.nan
        d = np.linalg.norm(xy[:, 1::2] - xy[:, 0::2], axis=2)
        var_d = (err[:, 0::2] ** 2 + err[:, 1::2] ** 2).sum(2)
        inter, _ = midline_scale(xy, err, np.arange(8).reshape(4, 2), d, var_d)
        assert 1.6 <= inter <= 4.5, (seed, inter)  # truth: 4


def test_gain_error_of_a_still_strip_is_not_measured():
    """No strain, only the dots' noise: the cells' travel is noise and their slopes say
    nothing about a gain (it read up to 0.045 in one seed of six): NaN."""
    pairs = np.arange(16).reshape(8, 2)
    rng = np.random.default_rng(3)
    xy, cell_of_pair = strip_truth(8, np.zeros((240, 8)), centre=(300, 200), angle_deg=25,
                                   pitch=40, width=45)
    order = np.argsort(cell_of_pair)
    xy = xy[:, np.stack([2 * order, 2 * order + 1], 1).ravel()] + rng.normal(0, 0.05, (240, 16, 2))
    d = np.linalg.norm(xy[:, 1::2] - xy[:, 0::2], axis=2)
    assert np.isnan(gain_error(xy, np.full_like(xy, 0.05), pairs, d, 0))
