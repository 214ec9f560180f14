"""tracking.dots: detection at the dots' own scale, rejection of what is not a dot, centres."""

import numpy as np
import pytest
from test_dots_synth import (
    LabScene,
    Look,
    ellipse_coverage,
    lab_clip,
    make_texture,
    render,
    strip_truth,
)

from tracking import dots
from tracking.dots import locate_dots, refine_centres, track_strip

SHAPE = (240, 320)


def _strip_scene(rng, d, angle, *, look=None, n=5):
    """Dots of one frame, with cut-line slits between the cells and clamps at both ends."""
    pitch, width = 3.0 * d, 4.5 * d
    centre = np.array([160.0, 120.0]) + rng.uniform(-3, 3, 2)
    xy, _ = strip_truth(n, np.zeros((1, n)), centre=centre, angle_deg=angle, pitch=pitch,
                        width=width)
    a = np.radians(angle)
    u, v = np.array([np.cos(a), -np.sin(a)]), np.array([np.sin(a), np.cos(a)])
    slits = []
    for k in range(n - 1):  # kirigami cut lines: thin, across the strip, between the cells
        c = centre + (k - (n - 2) / 2) * pitch * u
        p0, p1 = c - 0.7 * width * v, c + 0.7 * width * v
        slits.append((*p0, *p1, 2))
    look = look or Look()
    look.slits = slits
    look.clamps = [(0, 60, 22, 180), (298, 60, 320, 180)]
    return xy[0], look


@pytest.mark.parametrize("d,angle,seed", [(8, 0, 0), (12, 35, 1), (12, 90, 2), (20, 60, 3)])
def test_finds_every_dot_at_its_scale_and_nothing_else(d, angle, seed):
    rng = np.random.default_rng(seed)
    look = Look(gradient=0.5, texture=0.03, shadow=(80, 200, 25, 0.35))
    xy, look = _strip_scene(rng, d, angle, look=look, n=3 if d >= 20 else 5)
    img = render(SHAPE, xy, d, look, rng, texture=make_texture(SHAPE, 0.03, rng))
    det = locate_dots(img)  # no diameter given
    assert len(det) == len(xy)
    assert abs(det.attrs["diameter_px"] / d - 1) < 0.08
    err = np.linalg.norm(det[["x", "y"]].to_numpy()[:, None] - xy[None], axis=2).min(1)
    assert err.max() < 0.3  # a found dot (accuracy under texture: test_subpixel_*)


# Printed dots of varied size (sd 15 %: the smallest of 20 is 0.65 times the mean), seen at
# aspect 0.5 to 0.7 (a strip filmed 45 to 60 deg off its normal, along its axis).
VARIED = np.array([1.0, 0.65, 1.1, 0.9, 1.3, 1.05, 0.85, 1.15, 0.95, 1.2])


def _oblique(aspect: float, seed: int, strain: np.ndarray):
    """Frames (n_t, h, w) of a 5-cell strip of elliptical dots of sizes VARIED x 16 px, with
    slits, clamps and texture, and the dots' true centres (n_t, 10, 2)."""
    rng = np.random.default_rng(seed)
    angle, d = 8.0, 16.0
    xy, look = _strip_scene(rng, d, angle, look=Look(texture=0.03, gradient=0.3))
    a = np.radians(angle)
    u, v = np.array([np.cos(a), -np.sin(a)]), np.array([np.sin(a), np.cos(a)])
    mid = 0.5 * (xy[0::2] + xy[1::2])
    # a pitch of 5.4 d face-on (as printed: _strip_scene's is 3 d), foreshortened with the dots
    mid = mid.mean(0) + ((mid - mid.mean(0)) @ u)[:, None] * 1.8 * aspect * u
    half = 0.5 * np.linalg.norm(xy[1::2] - xy[0::2], axis=1)
    cuts = 0.5 * (mid[1:] + mid[:-1])  # the slits foreshortened with the cells
    look.slits = [(*(c - 1.4 * half[0] * v), *(c + 1.4 * half[0] * v), 2) for c in cuts]
    tex = make_texture(SHAPE, 0.03, rng)
    frames, truth = [], []
    for s in strain:
        h = (half * (1 + s))[:, None] * v
        p = np.empty_like(xy)
        p[0::2], p[1::2] = mid - h, mid + h
        cov = ellipse_coverage(SHAPE, p, d * VARIED, aspect, angle)
        frames.append(render(SHAPE, p, d, look, rng, texture=tex, coverage=cov))
        truth.append(p)
    return np.array(frames), np.array(truth)


@pytest.mark.parametrize("aspect,seed", [(0.5, 0), (0.6, 1), (0.72, 2)])
def test_oblique_dots_of_varied_sizes_are_all_found(aspect, seed):
    """Elliptical dots (aspect 0.72 and below) and a 15 % spread of sizes, the strip's dot
    count known: every dot is found and nothing else (slits, clamps, texture). Before the
    scale vote took ellipses, these frames gave no dot at all; before the size limits
    widened, the 0.65 dot was lost."""
    frames, truth = _oblique(aspect, seed, np.zeros((1, 5)))
    det = locate_dots(frames[0], n_expected=10)
    assert len(det) == 10
    err = np.linalg.norm(det[["x", "y"]].to_numpy()[:, None] - truth[0][None], axis=2).min(1)
    assert err.max() < 0.5  # each a dot (the smallest, 0.65 d beside a slit: 0.31 px off)


def test_oblique_dots_of_varied_sizes_are_tracked():
    """The same strip (aspect 0.55) stretched over four frames: every cell's strain within
    0.002 of the truth (cells of 20 to 28 px at 0.1 px centres)."""
    strain = np.outer(np.arange(4) / 3, np.linspace(0.0, 0.04, 5))
    frames, truth = _oblique(0.55, 3, strain)
    df = track_strip(frames, n_cells=5, fps=30.0)
    assert df["found"].all()
    s = df.pivot(index="frame", columns="cell", values="strain").to_numpy()
    d = np.linalg.norm(truth[:, 1::2] - truth[:, 0::2], axis=2)
    true = d / d[0] - 1  # pairs in geometric order: cell k is pair k for this left-to-right strip
    assert np.abs(s - true).max() < 0.002


def test_diameter_hint_and_bgr_input_agree_with_estimate():
    rng = np.random.default_rng(4)
    xy, look = _strip_scene(rng, 12, 20)
    img = render(SHAPE, xy, 12, look, rng)
    bgr = np.repeat(img[:, :, None], 3, axis=2)
    a, b = locate_dots(img), locate_dots(bgr, diameter_px=12)
    assert len(a) == len(b) == len(xy)
    assert np.allclose(np.sort(a.x), np.sort(b.x), atol=0.02)


def test_low_contrast_dots_are_found():
    rng = np.random.default_rng(5)
    xy, look = _strip_scene(rng, 12, 10, look=Look(dot_albedo=0.88, gradient=0.3))
    det = locate_dots(render(SHAPE, xy, 12, look, rng))  # 20 grey levels, noise 3
    assert len(det) == len(xy)


def test_blank_frame_has_no_dots():
    rng = np.random.default_rng(6)
    img = render(SHAPE, np.zeros((0, 2)), 12, Look(gradient=0.4), rng)
    det = locate_dots(img)
    assert len(det) == 0 and list(det.columns[:2]) == ["x", "y"]


def _centre_errors(method, d, look, n_frames=8, seed=7):
    rng = np.random.default_rng(seed)
    err, se = [], []
    grid = np.stack(np.meshgrid(np.arange(40, 300, 4 * d), np.arange(40, 220, 4 * d)), -1)
    grid = grid.reshape(-1, 2).astype(float)
    for _ in range(n_frames):
        xy = grid + rng.uniform(-0.5, 0.5, grid.shape)
        img = render(SHAPE, xy, d, look, rng)
        start = xy + rng.uniform(-1.5, 1.5, xy.shape)  # as a prediction would be
        c = refine_centres(img, start, d, method=method)
        err.append(np.column_stack([c.x, c.y]) - xy)
        se.append(np.column_stack([c.x_err, c.y_err]))
    return np.concatenate(err), np.concatenate(se)


@pytest.mark.parametrize("method,bound", [("centroid", 0.018), ("fit", 0.015),
                                          ("radial", 0.017)])
def test_subpixel_accuracy_and_honest_errors(method, bound):
    # 12 px dots, noise 3 grey levels, blur 1 px, an illumination gradient of 60 %
    err, se = _centre_errors(method, 12, Look(gradient=0.6))
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms < bound
    assert abs(float(err.mean())) < 0.006  # no bias from the gradient
    if method != "radial":
        z = err / se
        assert 0.8 < float(np.sqrt(np.mean(z**2))) < 1.2
    else:
        assert np.isnan(se).all()


def test_errors_of_a_noiseless_low_level_image_keep_the_quantisation():
    """A dim frame without sensor noise (15 grey levels of background, as a 12-bit camera's
    frames cast to 8 bits used to be): the patches' rings are flat, but the centres still carry
    the rounding of the levels, and the stated errors say so (without the floor: 1e-13 px)."""
    err, se = _centre_errors("centroid", 12, Look(background=15.0, noise=0.0, blur=0.8),
                             n_frames=3)
    assert float(np.sqrt(np.mean((err / se) ** 2))) < 2.0
    assert float(np.sqrt(np.mean(err**2))) < 0.1


def test_centres_survive_motion_blur():
    err, _ = _centre_errors("centroid", 14, Look(motion_px=6), n_frames=4)
    assert float(np.sqrt(np.mean(err**2))) < 0.025


@pytest.mark.parametrize("gap", [13.0, 15.0])
def test_a_dark_bench_beyond_the_plates_edge_does_not_pull_the_centres(gap):
    """Dots of 14 px whose centres lie ``gap`` px from the plate's edge, a dark bench beyond
    it (the lab look: 15 px, the bench in the corners of each patch's background ring; a
    narrow plate: 13 px, the bench in much of the ring). The ring's plane kept the edge's
    blurred rim and tilted, which pulled every dot 0.045 px away from the edge at 15 px (a
    strain magnitude 0.5 % low at the snap threshold), and at 13 px was a ramp from bench to
    plate that threw the centres 0.4 +- 0.6 px off; now 0.002 and 0.005 px."""
    rng = np.random.default_rng(3)
    err = []
    for _ in range(6):
        xy = np.column_stack([np.arange(40, 300, 40.0) + rng.uniform(-0.5, 0.5, 7),
                              np.full(7, 80 + rng.uniform(-0.5, 0.5))])
        img = render(SHAPE, xy, 14, Look(clamps=[(0, xy[0, 1] + gap, 320, 240)]), rng)
        c = refine_centres(img, xy + rng.uniform(-1, 1, xy.shape), 14)
        err.append(c.y - xy[:, 1])
    err = np.concatenate(err)
    assert abs(float(err.mean())) < 0.008  # towards the edge; the noise: 0.0017 px
    assert float(err.std()) < 0.02


def _shadowed_centre_errors(sigma_px: float, depth: float) -> np.ndarray:
    """Centre errors (px) of noise-free 14 px dots on the flank of a soft round shadow of
    ``sigma_px`` and ``depth``, 0.6 to 1.4 sigma from its centre, on every side."""
    rng = np.random.default_rng(0)
    err = []
    for k in range(16):
        ang, dist = 2 * np.pi * k / 16, sigma_px * (0.6 + 0.8 * (k % 4) / 3)
        xy = np.array([[100.0, 100.0]]) + rng.uniform(-0.5, 0.5, (1, 2))
        look = Look(noise=0.0, shadow=(xy[0, 0] + dist * np.cos(ang),
                                       xy[0, 1] + dist * np.sin(ang), sigma_px, depth))
        c = refine_centres(render((200, 200), xy, 14.0, look, rng), xy + 0.3, 14.0)
        err.append(np.hypot(c.x[0] - xy[0, 0], c.y[0] - xy[0, 1]))
    return np.array(err)


@pytest.mark.parametrize("sigma_px, depth, bound, plane", [(30.0, 0.5, 0.06, 0.1),
                                                         (22.0, 0.5, 0.25, 0.4)])
def test_a_soft_shadow_across_a_dot_does_not_pull_its_centre(sigma_px, depth, bound, plane,
                                                             monkeypatch):
    """The light curves across a dot's window on the flank of a soft shadow (one or two
    cell pitches wide): a plane over the ring left the curvature in the darkness and threw
    the centre towards the shadow's dark side (noise-free: 0.14 px RMS, 0.22 at most, for a
    shadow of 30 px sigma, 50 % deep; 0.55 / 1.04 px at 22 px). Where the ring's residuals
    say the light curves, the background is a quadratic: 0.038 / 0.052 and 0.15 / 0.31 px."""
    rms = float(np.sqrt(np.mean(_shadowed_centre_errors(sigma_px, depth) ** 2)))
    assert rms < bound, rms
    monkeypatch.setattr(dots, "CURVED_BACKGROUND", False)
    assert float(np.sqrt(np.mean(_shadowed_centre_errors(sigma_px, depth) ** 2))) > plane


def test_specks_of_dust_beside_the_dots_do_not_pull_the_centres():
    """Static specks of dust (3 px, 60 % darkness, as on a lens) 9.5 to 11.5 px from 14 px
    dots, in the rim of each dot's window: they pulled the centres by 0.30 px RMS (0.45 at
    most), 0.046 (0.13) with the mirror repair; clean dots here: 0.015."""
    import cv2

    rng = np.random.default_rng(8)
    base = np.column_stack([np.arange(40, 300, 40.0), np.full(7, 120.0)])
    ang, rad = rng.uniform(0, 2 * np.pi, 7), rng.uniform(9.5, 11.5, 7)
    dust = np.zeros(SHAPE, np.float32)
    for (x, y), a, r in zip(base, ang, rad, strict=True):
        centre = (int(round((x + r * np.cos(a)) * 16)), int(round((y + r * np.sin(a)) * 16)))
        cv2.circle(dust, centre, 24, 1.0, -1, cv2.LINE_AA, 4)
    dust = cv2.GaussianBlur(dust, (0, 0), 0.7)
    err = []
    for k in range(8):  # the dots move past the specks
        xy = base + np.column_stack([np.full(7, 0.2 * k), rng.uniform(-1.5, 1.5, 7)])
        img = np.clip(render(SHAPE, xy, 14, Look(), rng) * (1 - 0.6 * dust), 0, 255)
        c = refine_centres(img.astype(np.uint8), xy + rng.uniform(-1, 1, xy.shape), 14)
        err.append(np.hypot(c.x - xy[:, 0], c.y - xy[:, 1]))
    err = np.array(err)
    assert float(np.sqrt(np.mean(err**2))) < 0.08
    assert float(err.max()) < 0.25


def test_point_asymmetry_sees_a_covered_dot_not_a_shadow_or_a_blur():
    """A dot's point asymmetry (``Centres.asymmetry``, the strip tracker's test of whether a
    dot still looks like itself) stays near the clean dots' under what darkens or spreads a
    dot evenly (a soft shadow over it, motion blur), and rises by orders of magnitude when a
    probe's dark tip touches the dot's edge (which pulls its centre by pixels)."""
    rng = np.random.default_rng(12)
    xy = np.column_stack([np.arange(50, 300, 50.0) + rng.uniform(-0.5, 0.5, 5),
                          np.full(5, 120.0) + rng.uniform(-0.5, 0.5, 5)])

    def asym(look, extra=None):
        out = []
        for _ in range(4):
            img = render(SHAPE, xy if extra is None else np.vstack([xy, extra]), 14, look, rng)
            out.append(refine_centres(img, xy + rng.uniform(-1, 1, xy.shape), 14).asymmetry)
        return np.median(out, axis=0)

    clean = asym(Look())
    assert np.all(asym(Look(shadow=(150, 120, 30, 0.35))) < 2.0 * clean + 2.0)
    assert np.all(asym(Look(motion_px=6)) < 2.0 * clean + 2.0)
    # a disc of the dots' size (a rod's round tip) just touching dots 1 and 3 (0-based)
    touch = xy[[1, 3]] + np.array([[0.0, 14.5], [10.3, -10.3]])
    covered = asym(Look(), touch)
    assert np.all(covered[[1, 3]] > 20.0 * clean[[1, 3]])
    assert np.all(covered[[0, 2, 4]] < 2.0 * clean[[0, 2, 4]] + 2.0)


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="centre method"):
        locate_dots(np.zeros((20, 20), np.uint8), method="gauss")


@pytest.mark.parametrize("kw", [
    {},  # clamps with screw heads whose dark sockets are round, beside the strip's ends
    {"n_cells": 4, "angle_deg": 0.0, "k1": -0.2},
    {"ink_bgr": (0.5, 0.5, 0.5), "tilt_deg": 20.0},  # faint ink beside darker bench texture
    {"n_cells": 30, "dot_px": 8.0, "width": 1280, "height": 720, "angle_deg": 5.0},
])
def test_lab_look_first_frame_finds_exactly_the_strip(kw):
    # another generator's look (tests/tracking/test_dots_synth.lab_clip): colour, gamma,
    # vignetting, a tilted plane through a barrel lens; the count is what the tracker knows
    sc = LabScene(seed=3, **kw)
    frames, _, cen = lab_clip(sc, np.zeros((1, sc.n_cells)))
    det = locate_dots(frames[0], n_expected=2 * sc.n_cells)
    truth = cen[0].reshape(-1, 2)
    assert len(det) == len(truth)
    err = np.linalg.norm(det[["x", "y"]].to_numpy()[:, None] - truth[None], axis=2).min(1)
    assert err.max() < 0.5


def test_centres_on_a_luma_plane_are_those_on_its_grey_levels():
    """refine_centres(levels=) maps the patches of a luma plane as Frame.grey() maps the
    frame (limited range: grey = 255/219 (Y - 16)), so the centres are the same."""
    from tracking.frames import Frame

    rng = np.random.default_rng(12)
    xy = np.array([[60.3, 70.6], [150.8, 90.2], [240.1, 160.7]])
    grey = render(SHAPE, xy, 12, Look(gradient=0.4), rng)
    y = np.clip(np.rint(16 + grey * (219 / 255)), 0, 255).astype(np.uint8)
    levels = (255 / 219, -16 * 255 / 219)
    a = refine_centres(y, xy + 0.7, 12, levels=levels)
    b = refine_centres(Frame(0, 0.0, y, levels).grey(), xy + 0.7, 12)
    np.testing.assert_array_equal(np.column_stack([a.x, a.y]), np.column_stack([b.x, b.y]))
    np.testing.assert_array_equal(a.noise, b.noise)
    assert np.abs(np.column_stack([a.x, a.y]) - xy).max() < 0.05


def test_a_jumped_pattern_is_relaid_whole_not_by_one_cell():
    """The full-frame fallback lays the predicted pattern onto the dots found: a jump of 37 px
    with a 1.2 deg turn across a 12-cell strip (the far end moves 10 px more than the near
    one), where a single shift matches only part of the strip and one by a cell's pitch
    matches as many."""
    from tracking.dots import _consensus_motion

    s, p = np.meshgrid(np.arange(12) * 63.0, [0.0, 38.0])
    pred = np.column_stack([s.ravel() + 120, p.ravel() + 250])
    a = np.radians(1.2)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    truth = (pred - [480, 270]) @ rot.T + [480 - 26, 270 + 27]
    clutter = np.random.default_rng(0).uniform([0, 0], [960, 540], (15, 2))
    relaid = _consensus_motion([pred], np.vstack([truth, clutter]), 7.6)
    assert np.abs(relaid - truth).max() < 0.5
    assert np.array_equal(_consensus_motion([pred], np.empty((0, 2)), 7.6), pred)


def test_row_median_is_the_median_of_each_rows_finite_values():
    from tracking.dots import _row_median

    rng = np.random.default_rng(0)
    for trial in range(50):
        a = rng.normal(size=(rng.integers(1, 20), rng.integers(1, 70)))
        a[rng.random(a.shape) < 0.4] = np.nan
        a[0, : trial % 3] = np.inf  # not finite: left out like NaN
        if trial % 5 == 0:
            a[-1] = np.nan  # no finite value: NaN
        ref = np.array([np.median(r[np.isfinite(r)]) if np.isfinite(r).any() else np.nan
                        for r in a])
        assert np.allclose(_row_median(a), ref, equal_nan=True), trial
