"""tracking.dots.track_strip end to end on synthetic clips: strain against known truth."""

import cv2
import imageio_ffmpeg
import numpy as np
import pytest
from test_dots_synth import (
    LabScene,
    Look,
    Occluder,
    encode_h264,
    lab_clip,
    make_texture,
    render,
    strip_truth,
)

from tracking.dots import DotError, track_strip

SHAPE = (240, 320)
N = 5


def clip(seed, *, d=12, angle=20.0, look=None, n_t=40, drift_px=0.6, hide=None,
         texture=0.0):
    """Frames (n_t, h, w) of a strip whose cells snap one after another, and the truth.

    Returns frames, truth strain (n_t, N) by the contract's cell number, and the dot truth.
    hide: (pair, dot, first, last) frames during which one dot is not drawn.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_t)[:, None]
    # snaps of -8 % strain, one cell after the other; strain moves up to 0.002 per frame,
    # faster than a real kink (0.0002 to 0.0005 per frame at the crossing)
    onset = 0.2 * n_t + 0.12 * n_t * np.arange(N)[None, :]
    strain = -0.04 * (1 + np.tanh((t - onset) / 20.0))
    strain -= strain[0]
    drift = np.column_stack([drift_px * np.arange(n_t), 0.3 * drift_px * np.arange(n_t)])
    centre = np.array([135.0, 110.0]) + rng.uniform(-2, 2, 2)
    xy, cell_of_pair = strip_truth(N, strain, centre=centre, angle_deg=angle, pitch=3.2 * d,
                                   width=4 * d, drift=drift)
    look = look or Look()
    tex = make_texture(SHAPE, texture, rng) if texture else None
    frames = []
    for i in range(n_t):
        pts = xy[i]
        if hide is not None and hide[2] <= i <= hide[3]:
            pts = np.delete(pts, 2 * hide[0] + hide[1], axis=0)
        moved = None  # the surface texture moves with the strip
        if tex is not None:
            shift = np.float32([[1, 0, drift[i, 0]], [0, 1, drift[i, 1]]])
            moved = cv2.warpAffine(tex, shift, SHAPE[::-1], borderMode=cv2.BORDER_REFLECT)
        frames.append(render(SHAPE, pts, d, look, rng, texture=moved))
    a, b = xy[:, 0::2], xy[:, 1::2]
    dist = np.linalg.norm(b - a, axis=2)
    truth = np.empty_like(strain)
    truth[:, cell_of_pair - 1] = dist / dist[0] - 1
    return np.stack(frames), truth


def _table(df, col):
    return df.pivot(index="frame", columns="cell", values=col).to_numpy()


def _check(df, truth, rms_bound, coverage=0.9):
    s, se = _table(df, "strain"), _table(df, "strain_stderr")
    err = s - truth
    rms = float(np.sqrt(np.nanmean(err[1:] ** 2)))
    assert rms <= rms_bound, rms
    ok = np.isfinite(err[1:])
    inside = np.abs(err[1:][ok]) <= 1.96 * se[1:][ok]
    assert inside.mean() >= coverage, inside.mean()
    return rms


CONDITIONS = [  # seed, diameter px, strip angle deg, look, texture
    (0, 12, 0.0, Look(gradient=0.5, flicker=0.05), 0.0),
    (1, 12, 70.0, Look(), 0.01),
    (2, 16, 35.0, Look(shadow=(90, 150, 30, 0.35)), 0.0),
    (3, 12, 90.0, Look(blur=1.0, noise=3.0, gradient=-0.4), 0.0),
    (10, 13, 50.0, Look(blur=1.3, flicker=0.1), 0.01),
]


def test_strain_bar_over_conditions():
    """RMS <= 0.001 for 12 px dots, noise 3, blur 1 px; the stderr covers the truth."""
    inside = []
    for seed, d, angle, look, texture in CONDITIONS:
        frames, truth = clip(seed, d=d, angle=angle, look=look, texture=texture)
        df = track_strip(frames, n_cells=N)
        assert df["found"].all()
        assert not df["full_search"].iloc[N:].any()  # windows did all the work after frame 0
        # truth is by the contract's numbering: a wrong cell number fails here
        _check(df, truth, 0.001, coverage=0.0)
        err = _table(df, "strain")[1:] - truth[1:]
        inside.append(np.abs(err) <= 1.96 * _table(df, "strain_stderr")[1:])
    # pooled over 25 cells and 975 frames: the 95 % interval holds about 95 % of the time
    assert 0.9 <= np.mean(inside) <= 0.99


def test_h264_clip(tmp_path):
    frames, truth = clip(4, d=14, angle=25.0, n_t=60)
    path = tmp_path / "strip.mp4"
    w = imageio_ffmpeg.write_frames(str(path), SHAPE[::-1], pix_fmt_in="gray", fps=30,
                                    codec="libx264", output_params=["-crf", "16"],
                                    macro_block_size=8)
    w.send(None)
    for f in frames:
        w.send(f.tobytes())
    w.close()
    df = track_strip(path, n_cells=N)
    assert df["t_s"].iloc[N] == pytest.approx(1 / 30, abs=1e-3)
    _check(df, truth, 0.001, coverage=0.85)


def test_hidden_dot_leaves_empty_strain_never_a_guess():
    frames, truth = clip(5, hide=(2, 1, 15, 21))  # pair 2's second dot gone for 7 frames
    df = track_strip(frames, n_cells=N)
    s = _table(df, "strain")
    gone = np.isnan(s)
    assert gone[15:22].sum(0).max() == 7 and gone.sum() == 7  # one cell, exactly those frames
    assert not _table(df, "found")[15:22].all()
    err = np.abs(s - truth)
    assert np.nanmax(err[22:]) < 0.004  # picked up again after the gap, same dot
    _check(df, truth, 0.001)


def test_low_contrast_and_motion_blur():
    frames, truth = clip(6, d=16, look=Look(dot_albedo=0.85))  # 25 grey levels, noise 3
    df = track_strip(frames, n_cells=N)
    assert df["found"].all()
    _check(df, truth, 0.0025)
    frames, truth = clip(7, d=14, look=Look(motion_px=5))
    _check(track_strip(frames, n_cells=N), truth, 0.001)


def test_fast_strip_and_knobs_agree():
    frames, truth = clip(8, d=14, drift_px=3.0, n_t=30)  # 3 px per frame
    base = track_strip(frames, n_cells=N)
    _check(base, truth, 0.001)
    whole = track_strip(frames, n_cells=N, window_search=False)
    assert whole["full_search"].all()
    assert np.nanmax(np.abs(whole["strain"] - base["strain"])) < 5e-4
    fit = track_strip(frames, n_cells=N, method="fit")
    _check(fit, truth, 0.001)
    half = track_strip(frames, n_cells=N, downscale=2.0, diameter_px=14)
    _check(half, truth, 0.002)


def test_clock_and_errors_name_the_frame():
    frames, _ = clip(9, n_t=12, hide=(0, 0, 5, 6))
    df = track_strip(frames, n_cells=N, fps=10.0)
    assert np.allclose(df["t_s"], df["frame"] / 10.0)
    with pytest.raises(DotError, match=r"^frame 0: found 10 dots, expected 12"):
        track_strip(frames, n_cells=N + 1)
    with pytest.raises(DotError, match="^frame 5: a dot is missing"):
        track_strip(frames, n_cells=N, reference_frame=5)
    with pytest.raises(DotError, match="^frame 40: the reference frame is not in the clip"):
        track_strip(frames, n_cells=N, reference_frame=40)


def test_frame_that_fails_to_decode_has_empty_rows(tmp_path):
    frames, truth = clip(11, n_t=20)
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), f)
    (tmp_path / "f007.png").write_bytes(b"broken")
    df = track_strip(tmp_path, n_cells=N, fps=10.0)
    assert len(df) == 20 * N and list(df["frame"].unique()) == list(range(20))
    bad = df[df["frame"] == 7]
    assert not bad["decoded"].any() and bad["strain"].isna().all()
    assert bad["t_s"].eq(0.7).all()
    assert df.loc[df["frame"] != 7, "found"].all()
    _check(df[df["frame"] != 7], truth[np.arange(20) != 7], 0.001)
    with pytest.raises(DotError, match="^frame 7: the reference frame failed to decode"):
        track_strip(tmp_path, n_cells=N, fps=10.0, reference_frame=7)


def _lab_strain(n_t, n, amp=-0.08):
    t = np.arange(n_t)[:, None]
    s = 0.5 * amp * (1 + np.tanh((t - 0.2 * n_t - 0.6 * n_t * np.arange(n)[None] / n) / 12.0))
    return s - s[0]


@pytest.mark.parametrize("kw", [
    {"angle_deg": 0.0, "k1": -0.15, "tilt_deg": 15.0},
    {"angle_deg": 62.0, "motion_frames": 0.8, "drift_px": (2.0, 0.7), "seed": 1},
    {"angle_deg": 90.0, "colour": False, "vignette": 0.6, "flicker": 0.08, "seed": 2},
])
def test_lab_look_strain_and_numbering(kw):
    """Another generator's look (colour, gamma, barrel lens, tilted plane, clamps with screws,
    motion blur): the bar holds and the cells are numbered per the contract."""
    sc = LabScene(dot_px=12.0, **kw)
    frames, truth, _ = lab_clip(sc, _lab_strain(30, sc.n_cells))
    df = track_strip(frames, n_cells=sc.n_cells)
    assert df["found"].all()
    _check(df, truth, 0.001, coverage=0.85)


def test_lab_look_h264_colour_60fps(tmp_path):
    sc = LabScene(dot_px=14.0, angle_deg=35.0, k1=-0.1, seed=4)
    frames, truth, _ = lab_clip(sc, _lab_strain(40, sc.n_cells))
    path = encode_h264(frames, tmp_path / "lab.mp4", fps=60, crf=20, keyint_s=0.5)
    df = track_strip(path, n_cells=sc.n_cells)
    assert df["found"].all() and df["decoded"].all()
    # Compression costs precision (sweep in benchmarks/RESULTS.md: 0.0012 at crf 18 and 0.0015
    # at crf 23 over 90 frames). Its errors are alike over the frames of a group of pictures
    # and do not show as scatter about a local trend of d (the interval covered 0.73 here
    # when only that scatter scaled it); the cells' mid-points show them (0.97 now).
    _check(df, truth, 0.002, coverage=0.9)
    _check_not_over(df, truth)


def _check_not_over(df, truth, most=0.99):
    s, se = _table(df, "strain"), _table(df, "strain_stderr")
    err = (s - truth)[1:]
    ok = np.isfinite(err)
    inside = np.abs(err[ok]) <= 1.96 * se[1:][ok]
    assert inside.mean() <= most, inside.mean()


def test_lab_look_h264_interval_covers_at_its_level(tmp_path):
    """libx264 crf 23 on the lab look (480 x 270, 12 px dots, 40 deg): the stated error
    covered the truth 0.70 of the time when only d's scatter about local trends scaled it;
    the cells' mid-points across the axis measure the codec's error on every time scale
    (tracking.link.midline_scale): 0.95."""
    sc = LabScene(width=480, height=270, dot_px=12.0, seed=3, angle_deg=40.0)
    frames, truth, _ = lab_clip(sc, _lab_strain(60, sc.n_cells))
    df = track_strip(encode_h264(frames, tmp_path / "lab.mp4", crf=23), n_cells=sc.n_cells)
    assert df["found"].all()
    _check(df, truth, 0.003, coverage=0.92)
    _check_not_over(df, truth, 0.98)


def test_camera_shake_keeps_every_dot_and_its_identity():
    """A camera that shakes by several px a frame (steps beyond the windows' reach) and a
    strip of eight cells: no dot is lost for good or taken for a neighbour. Before the tracker
    followed the dots' common motion this clip kept 40 % of its dots (seeds 5 and 7: 10 %)."""
    sc = LabScene(dot_px=12.0, n_cells=8, angle_deg=12.0, shake_px=6.0, seed=6)
    frames, truth, _ = lab_clip(sc, _lab_strain(50, sc.n_cells))
    df = track_strip(frames, n_cells=sc.n_cells)
    assert df["found"].all()
    _check(df, truth, 0.001)


OCCLUDERS = [  # Occluder keywords (frames 0..17 of a 4-cell strip; cell 2 is the touched one)
    {"kind": "rod", "cell": 2, "dot": 0, "first": 4, "last": 12, "reach": 0.5},
    {"kind": "rod", "cell": 2, "dot": 1, "first": 4, "last": 12, "reach": 0.65, "grey": 30.0},
    {"kind": "finger", "cell": 2, "dot": 1, "first": 4, "last": 12, "reach": 0.5},
    {"kind": "hand", "first": 3, "last": 15},
]


def _occluded(occluder, seed=5):
    """A 4-cell strip clip of 18 frames with ``occluder``: the tracks, truth and cover."""
    sc = LabScene(width=480, height=270, n_cells=4, dot_px=14.0, seed=seed,
                  occluder=Occluder(**occluder, seed=1))
    frames, truth, _, cover = lab_clip(sc, _lab_strain(18, sc.n_cells), with_cover=True)
    df = track_strip(frames, n_cells=sc.n_cells)
    covered = cover.copy()
    covered[0] = False
    assert covered.any()
    return df, truth, cover, covered


@pytest.mark.parametrize("occluder", OCCLUDERS, ids=lambda o: f"{o['kind']}-{o.get('reach', '')}")
def test_something_in_front_of_the_dots(occluder):
    """A probe's dark tip pressing beside a dot, a fingertip over a dot's edge, a hand sweeping
    across the strip: in every frame they cover, a cell's strain is either empty or within 3
    of its stated stderr, and nothing they do not cover is lost. Before the dots were tested
    against their own history, the probe's tip pulled its dot by 3 px (a strain 0.47 off: the
    window followed the tip) and a fingertip by 0.1 to 0.25 px (11 stderr)."""
    df, truth, cover, covered = _occluded(occluder)
    s, se = _table(df, "strain"), _table(df, "strain_stderr")
    measured = covered & np.isfinite(s)
    z = np.abs(s - truth)[measured] / se[measured]
    assert np.all(z <= 3.0), np.sort(z)[-3:]
    assert np.isfinite(s[~cover]).all()  # nothing lost that was not covered
    clear = ~cover.any(1)
    _check(df[np.repeat(clear, 4)], truth[clear], 0.001, coverage=0.8)


def test_a_soft_shadow_leaves_the_dots_measured():
    """A shadow 35 % deep, 1.5 pitches wide, moving along the strip darkens the dots all round:
    every one stays measured, within the strain bar. Its edge still pulls a dot towards the
    dark side, through the curvature of the light that each patch's background plane does not
    follow (noise-free, 0.06 px at most for this width and 0.2 px for one two thirds as wide):
    on this clip the strain RMS is 0.00072 against 0.00050 without the shadow and the 95 %
    interval covers 0.82 of the frames against 0.93, the worst 3.6 stderr off. The plate's
    texture (4 %) hides the curvature from the ring's residuals here, so the background stays
    a plane (tracking.dots._curved); on a plain plate it curves (the next test)."""
    df, truth, cover, covered = _occluded({"kind": "shadow", "first": 2, "last": 16,
                                           "depth": 0.35})
    assert np.isfinite(_table(df, "strain")).all()
    assert covered.sum() >= 40
    _check(df, truth, 0.001, coverage=0.8)


def test_a_soft_shadow_on_a_plain_plate_is_followed():
    """A shadow 50 % deep moving along a plain plate (no texture): the light curves across
    each window, and a plane over the ring threw the dots towards the dark side and cut the
    ring's shaded side as off it (strain RMS 0.00076, 6 covered cell-frames beyond 3 stderr,
    the worst 4.7). The background curves where the ring's residuals say so strongly: RMS
    0.00059, one cell-frame beyond 3 stderr (3.7)."""
    sc = LabScene(width=480, height=270, n_cells=4, dot_px=14.0, seed=5, texture=0.0,
                  occluder=Occluder(kind="shadow", first=2, last=16, depth=0.5, seed=1))
    frames, truth, _, cover = lab_clip(sc, _lab_strain(18, sc.n_cells), with_cover=True)
    df = track_strip(frames, n_cells=sc.n_cells)
    s, se = _table(df, "strain"), _table(df, "strain_stderr")
    cover[0] = False
    assert np.isfinite(s).all() and cover.sum() >= 40
    assert int((np.abs(s - truth)[cover] > 3 * se[cover]).sum()) <= 2
    _check(df, truth, 0.00066, coverage=0.8)


def test_static_texture_strain_gain_is_stated():
    """A 4 % surface texture that the dots move over scales each cell's strain by 1 + kappa
    for the whole clip (kappa 1.8 % RMS here), an error no frame's scatter shows (before:
    no statement of it); the tracker states its spread per clip in strain_gain_stderr, and
    next to nothing on a plain plate."""
    frames, truth = clip(0, texture=0.04, n_t=60)
    df = track_strip(frames, n_cells=N)
    s = _table(df, "strain")
    kappa = [np.polyfit(truth[:, j], s[:, j] - truth[:, j], 1)[0] for j in range(N)]
    true = float(np.sqrt(np.mean(np.square(kappa))))
    stated = float(df["strain_gain_stderr"].iloc[0])
    assert (df["strain_gain_stderr"] == stated).all() and stated == df.attrs["gain_stderr"]
    assert 0.5 * true <= stated <= 2.0 * true, (stated, true)
    plain, _ = clip(0, n_t=60)
    assert track_strip(plain, n_cells=N).attrs["gain_stderr"] <= 0.15 * stated


def _vibrating(seed, readout, *, angle, n_t=48, fps=30.0, amp_px=3.0, hz=5.0, d=12):
    """A strip (N cells snapping) filmed by a camera vibrating ``amp_px`` at ``hz`` through a
    rolling shutter of ``readout`` frame intervals (top row to bottom): each dot is drawn where
    it is when its row is exposed. Returns frames and the truth at each frame's top row."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_t)[:, None]
    onset = 0.2 * n_t + 0.12 * n_t * np.arange(N)[None, :]
    strain = -0.04 * (1 + np.tanh((t - onset) / 8.0))
    strain -= strain[0]
    centre = np.array([160.0, 120.0]) + rng.uniform(-2, 2, 2)
    xy, cell_of_pair = strip_truth(N, strain, centre=centre, angle_deg=angle, pitch=3.2 * d,
                                   width=4 * d)
    w = 2 * np.pi * hz / fps

    def camera(tt):  # px; tt in frame intervals
        return amp_px * np.stack([np.sin(1.3 * w * tt + 1.0), np.sin(w * tt)], -1)

    frames = []
    for i in range(n_t):
        # the strain moves too while the rows are read: interpolated to each row's time
        late = readout * xy[i, :, 1] / SHAPE[0]
        j = np.minimum(i + 1, n_t - 1)
        pts = xy[i] + (xy[j] - xy[i]) * late[:, None] + camera(i + late)
        frames.append(render(SHAPE, pts, d, Look(), rng))
    a, b = xy[:, 0::2], xy[:, 1::2]
    dist = np.linalg.norm(b - a, axis=2)
    truth = np.empty_like(strain)
    truth[:, cell_of_pair - 1] = dist / dist[0] - 1
    return np.stack(frames), truth


@pytest.mark.parametrize("angle,seed", [(10.0, 0), (50.0, 1)])
def test_a_rolling_shutter_on_a_vibrating_camera_is_measured_and_undone(angle, seed):
    """A 30 ms readout at 30 fps (0.9 frame intervals) and a 3 px 5 Hz vibration: the cells'
    distances are off by the camera's velocity times their dots' row difference (strain RMS
    0.013 at 10 deg, 0.0077 at 50 deg uncorrected). The readout is fitted (30.9 and 31.5 ms)
    and undone: RMS 0.0022 and 0.0033, most of it one offset of every frame, the reference
    frame's: at the clip's first frame the velocity is the one-sided quartic's, which a
    vibration of 6 frames a period defeats. Its stated part (the quartic against the cubic,
    tracking.link.readout_ref_error) is rough: the 95 % interval covers 0.70 and 1.0."""
    frames, truth = _vibrating(seed, 0.9, angle=angle)
    df = track_strip(frames, n_cells=N, fps=30.0)
    assert abs(df["readout_s"].iloc[0] / 0.030 - 1) < 0.08, df["readout_s"].iloc[0]
    assert df["readout_stderr_s"].iloc[0] < 0.003
    _check(df, truth, 0.004, coverage=0.6)


def test_the_readout_is_the_same_when_frames_are_downscaled():
    """With downscale the positions are the full frame's, so the readout's rows must be too:
    the reported readout_s was off by the factor (halved at downscale 2)."""
    frames, _ = _vibrating(0, 0.9, angle=10.0)
    df = track_strip(frames, n_cells=N, fps=30.0, downscale=2.0)
    assert abs(df["readout_s"].iloc[0] / 0.030 - 1) < 0.15, df["readout_s"].iloc[0]


def test_a_global_shutter_on_a_vibrating_camera_changes_nothing():
    """The same vibration through a global shutter: no readout is applied (it is not
    significant), so the strain is the tracker's without the correction."""
    frames, truth = _vibrating(2, 0.0, angle=10.0)
    df = track_strip(frames, n_cells=N, fps=30.0)
    assert df["readout_s"].iloc[0] == 0.0
    assert abs(df["readout_fit_s"].iloc[0]) < 5 * df["readout_stderr_s"].iloc[0]
    _check(df, truth, 0.0006)
