"""ArUco tracking and psi against the ground truth of rendered clips and synthetic corners.

Two independent renderers are used: the package's (slowkinks.render.cell) and the small one in
test_aruco_scene.py, with focal lengths, view angles, marker sizes, blur, noise, lighting,
compression and seeds varied, so that nothing here is tuned to one look.
"""

from __future__ import annotations

import subprocess

import cv2
import numpy as np
import pandas as pd
import pytest
from test_aruco_scene import draw_tiles, hinge_pair, marker_corners

from slowkinks.render.cell import (
    camera_pose,
    cell_background,
    draw_cell_frame,
    marker_corners_3d,
    marker_tile,
    pair_psi_deg,
    pair_tile_poses,
    project,
)
from tracking.aruco import (
    MarkerDetector,
    MarkerError,
    _ambiguity_spread,
    lens_bow,
    lens_warning,
    pair_psi,
    poses_from_corners,
    track_markers,
)
from tracking.frames import open_frames
from tracking.pose import pose_candidates, psi_deg, square_points

DICT = "DICT_4X4_50"
MM = 12.0
SIZE = (480, 360)


def camera(f: float, size=SIZE, centre=None) -> np.ndarray:
    cx, cy = (size[0] / 2, size[1] / 2) if centre is None else centre
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def package_clip(psi: np.ndarray, *, f: float, px: float, tilt: float, azimuth: float = 20.0,
                 blur: float = 0.8, noise: float = 3.0, seed: int = 0, hide=None,
                 n_pairs: int = 1, size=SIZE, stride: int = 1000, distortion=None,
                 shift_px=(0.0, 0.0)):
    """Frames of the package renderer: pairs folding through ``psi`` (n_frames, n_pairs);
    frame i's noise is seeded ``seed * stride + i`` (10 000: benchmarks.tracking_cell's
    clips); the lens's ``distortion`` (OpenCV order); the assembly moved ``shift_px`` off the
    optical axis."""
    k = camera(f, size)
    tiles = [marker_tile(cv2.aruco.DICT_4X4_50, i, MM) for i in range(2 * n_pairs)]
    distance = f * MM / px
    rot, t = camera_pose(distance_mm=distance, tilt_deg=tilt, azimuth_deg=azimuth)
    t = np.asarray(t, float) + np.array([*shift_px, 0.0]) * distance / f
    background = cell_background(size, seed=seed)
    frames, truth = [], []
    for i, p in enumerate(np.asarray(psi).reshape(len(psi), -1)):
        poses = pair_tile_poses(list(p), tiles[0].side_mm, rot, t)
        shown = [(tile, pose) for m, (tile, pose) in enumerate(zip(tiles, poses, strict=True))
                 if not (hide is not None and hide(i, m))]
        frames.append(draw_cell_frame(k, shown, size=size, background=background, blur=blur,
                                      noise=noise, seed=seed * stride + i,
                                      distortion=distortion))
        truth.append([pair_psi_deg(poses[2 * q], poses[2 * q + 1]) for q in range(n_pairs)])
    return np.array(frames), np.array(truth), k


def own_clip(psi: np.ndarray, *, f: float, px: float, view, blur: float, noise: float,
             light: float = 0.0, seed: int = 0, distortion=None, shift_mm=(0.0, 0.0),
             size=SIZE, centre=None):
    """Frames of the tests' own renderer: one pair at view angles ``view`` (deg)."""
    k = camera(f, size, centre)
    rng = np.random.default_rng(seed)
    frames, truth = [], []
    for p in psi:
        tiles = hinge_pair(p, offset_mm=0.8 * MM, view_deg=view, distance_mm=f * MM / px,
                           shift_mm=shift_mm)
        frames.append(draw_tiles(size, k, tiles, MM, distortion=distortion, blur=blur,
                                 noise=noise, light=light, rng=rng))
        truth.append(psi_deg(tiles[0][0][:, 2], tiles[1][0][:, 2], tiles[0][1], tiles[1][1]))
    return np.array(frames), np.array(truth)[:, None], k


def track_psi(frames, k, *, pairs=((0, 1),), distortion=None, **options) -> pd.DataFrame:
    ids = sorted({m for p in pairs for m in p})
    poses = track_markers(frames if not isinstance(frames, np.ndarray)
                          else open_frames(frames, fps=30.0), dictionary=DICT, marker_mm=MM,
                          camera_matrix=k, distortion=distortion, ids=ids, **options)
    return pair_psi(poses, [list(p) for p in pairs])


def errors(table: pd.DataFrame, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """psi error and z-score per (frame, pair), pair-major like pair_psi's rows."""
    est = table["psi_deg"].to_numpy()
    err = est - truth.T.ravel()
    return err, err / table["psi_stderr_deg"].to_numpy()


def sign_errors(table: pd.DataFrame, truth: np.ndarray) -> int:
    t = truth.T.ravel()
    return int(np.sum((np.abs(t) > 2.0) & (np.sign(table["psi_deg"].to_numpy()) != np.sign(t))))


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


SWEEP = 24.0 * np.cos(np.linspace(0.0, np.pi, 22))  # through zero (the snap), curved: no
# straight line that the smoothing would follow exactly

CASES = {
    # name: (clip maker, kwargs, psi RMS bar in degrees)
    "package frontal 85px": (package_clip, dict(f=1400.0, px=85, tilt=0.0, seed=1), 0.5),
    "package 40deg 80px": (package_clip, dict(f=1400.0, px=80, tilt=40.0, azimuth=30.0,
                                              blur=1.0, seed=2), 0.5),
    "own frontal 100px light": (own_clip, dict(f=2000.0, px=100, view=(0.0, 0.0, 15.0),
                                               blur=0.5, noise=2.0, light=0.3, seed=3), 0.5),
    "own 40deg 80px blur": (own_clip, dict(f=1000.0, px=80, view=(40.0, 0.0, -20.0),
                                           blur=1.3, noise=4.0, seed=4), 0.5),
    "package long lens face-on": (package_clip, dict(f=6000.0, px=90, tilt=0.0, seed=5), 1.0),
    "own long lens face-on": (own_clip, dict(f=6000.0, px=110, view=(2.0, 3.0, 30.0),
                                             blur=0.7, noise=3.0, seed=6), 1.0),
}


@pytest.fixture(scope="module")
def case_results():
    out = {}
    for name, (make, kwargs, bar) in CASES.items():
        frames, truth, k = make(SWEEP, **kwargs)
        out[name] = (track_psi(frames, k), truth, bar)
    return out


@pytest.mark.parametrize("name", list(CASES))
def test_psi_accuracy_and_sign_on_rendered_clips(case_results, name):
    table, truth, bar = case_results[name]
    assert table["found"].all()
    err, _ = errors(table, truth)
    assert rms(err) <= bar, f"{name}: psi RMS {rms(err):.3f} deg > {bar}"
    assert sign_errors(table, truth) == 0
    assert (table["pair"] == 1).all() and (table["size_px"] > 60).all()


def test_stated_uncertainty_covers_the_truth_on_rendered_clips(case_results):
    z = np.concatenate([errors(t, truth)[1] for t, truth, _ in case_results.values()])
    coverage = np.mean(np.abs(z) < 1.96)
    assert 0.88 <= coverage <= 0.995, f"95 % interval covers {coverage:.3f} of {len(z)} frames"


def test_uncertainty_coverage_with_known_corner_noise():
    """Many frames of exactly known Gaussian corner noise (no renderer): the 95 % interval of
    psi covers the truth about 95 % of the time, through a normal and a long lens."""
    rng = np.random.default_rng(11)
    z_all = []
    for f, view, noise in ((1400.0, (10.0, 35.0, 5.0), 0.08), (4000.0, (25.0, 15.0, 0.0), 0.05)):
        k = camera(f, (1920, 1080))
        psi = 15.0 + 10.0 * np.sin(np.linspace(0, 6, 400))
        frame, marker, corners, truth = [], [], [], []
        for i, p in enumerate(psi):
            tiles = hinge_pair(p, offset_mm=10.0, view_deg=view, distance_mm=f * MM / 90)
            for m, tile in enumerate(tiles):
                frame.append(i)
                marker.append(m)
                corners.append(marker_corners(tile, k, MM) + rng.normal(0, noise, (4, 2)))
            truth.append(psi_deg(tiles[0][0][:, 2], tiles[1][0][:, 2], tiles[0][1], tiles[1][1]))
        poses = poses_from_corners(frame, marker, corners, marker_mm=MM, camera_matrix=k)
        # the noise estimate from the residuals alone is close to the truth
        assert poses["sigma_px"].median() == pytest.approx(noise, rel=0.15)
        table = pair_psi(poses, [(0, 1)])
        z_all.append((table["psi_deg"] - np.array(truth)) / table["psi_stderr_deg"])
    coverage = float(np.mean(np.abs(np.concatenate(z_all)) < 1.96))
    assert 0.92 <= coverage <= 0.98, coverage


def long_lens_face_on(seed: int, n: int = 240, *, renderer: str = "own"):
    """Corners of a hinged pair of 100 px markers through a long lens (f = 6000 px), nearly
    face-on, 0.3 px corner noise, folding slowly from +30 through zero to -30 degrees; the
    pair's geometry from the tests' renderer (``"own"``) or the package's (``"package"``: a
    different tilt, azimuth and roll of the view, the package's hinge gap).
    Returns the camera, the measurements, the true psi, the psi of the oracle that picks
    each marker's IPPE solution nearest the truth and of the naive peer that picks the lower-
    error one, and how often the lower-error one is wrong.
    """
    rng = np.random.default_rng(seed)
    k = camera(6000.0, (1920, 1080))
    psi = 30.0 * np.cos(np.linspace(0.0, np.pi, n))
    rot0, t0 = camera_pose(distance_mm=720.0, tilt_deg=3.0, azimuth_deg=30.0, roll_deg=10.0)
    frame, marker, corners, truth, oracle, naive, lower_wrong = [], [], [], [], [], [], []
    for i, p in enumerate(psi):
        if renderer == "own":
            tiles = hinge_pair(p, offset_mm=10.0, view_deg=(3.0, 2.0, 10.0), distance_mm=720.0)
            views = [(marker_corners(t, k, MM), t[0][:, 2]) for t in tiles]
            truth.append(psi_deg(tiles[0][0][:, 2], tiles[1][0][:, 2], tiles[0][1],
                                 tiles[1][1]))
        else:
            tiles = pair_tile_poses([p], 2 * MM, rot0, t0)
            views = [(project(k, marker_corners_3d(t, MM)), t.normal) for t in tiles]
            truth.append(pair_psi_deg(*tiles))
        picked, first = [], []
        for m, (exact, normal) in enumerate(views):
            c = exact + rng.normal(0.0, 0.3, (4, 2))
            frame.append(i)
            marker.append(m)
            corners.append(c)
            cands = pose_candidates(c, k, MM)
            near = [c.normal @ normal for c in cands]
            lower_wrong.append(near[0] < near[1])
            picked.append(cands[int(np.argmax(near))])
            first.append(cands[0])
        for chosen, out in ((picked, oracle), (first, naive)):
            out.append(psi_deg(chosen[0].normal, chosen[1].normal, chosen[0].tvec,
                               chosen[1].tvec))
    return (k, np.array(frame), np.array(marker), np.array(corners), np.array(truth),
            np.array(oracle), np.array(naive), float(np.mean(lower_wrong)))


@pytest.mark.parametrize(("renderer", "seeds"), [("own", (0, 1, 9)),
                                                 ("package", (0, 4, 17, 24))])
def test_long_lens_ambiguity_against_the_oracle_and_the_peer(renderer, seeds):
    """0.3 px of corner noise on a 100 px marker at f = 6000 px leaves each frame's psi several
    degrees uncertain near the snap even for an oracle that always picks the right IPPE
    solution (4 to 8 sign errors a clip). The combinations are chosen for the whole clip
    against smooth trends of psi and of the pair's mean normal: no sign error in any seed, a
    lower RMS than the oracle's and under 2 degrees in each (the naive first-solution peer: 17
    to 18 degrees). Seeds own 9, package 4 and 24 had 2, 9 and 11 sign errors while each
    frame's psi variance left out the spread towards each tile's other solution; package 17
    had 1 with the locally linear trend (the locally quadratic one, now the default: none,
    RMS 1.09 -> 0.92 deg)."""
    for seed in seeds:
        k, frame, marker, corners, truth, oracle, naive, lower_wrong = long_lens_face_on(
            seed, renderer=renderer)
        assert 0.2 <= lower_wrong <= 0.4  # the premise: the lower-error pose is often wrong
        table = pair_psi(poses_from_corners(frame, marker, corners, marker_mm=MM,
                                            camera_matrix=k), [(0, 1)])
        est, sd = table["psi_deg"].to_numpy(), table["psi_stderr_deg"].to_numpy()

        def wrong_sign(x, t=truth):
            return int(np.sum((np.abs(t) > 2.0) & (np.sign(x) != np.sign(t))))

        assert wrong_sign(est) == 0, f"{renderer} seed {seed}"
        assert wrong_sign(naive) >= 40
        assert rms(est - truth) < min(rms(oracle - truth), 2.0), f"{renderer} seed {seed}"
        assert np.mean(np.abs(est - truth) < 1.96 * sd) >= 0.85


def test_ambiguity_spread_states_the_error_towards_the_other_solution():
    """Single markers within 6 deg of face-on through f = 6000 px, 0.3 px Gaussian corner
    noise: each pose's normal error along the direction to its other IPPE solution, where the
    two are 2 to 8 linearised sd apart, is 3 to 14 times its linearised variance (biased away
    from the line of sight); with the spread towards the other solution it is stated within a
    factor of 2 either way, and untouched where the solutions are far apart (tilts of 30 to 40
    deg through f = 1400 px)."""
    rng = np.random.default_rng(21)
    obj = square_points(MM)
    for tilt_min, tilt_max, lens in ((0.0, 6.0, 6000.0), (30.0, 40.0, 1400.0)):
        k = camera(lens, (1920, 1080))
        z2_linear, z2_stated, kappa = [], [], []
        for _ in range(400):
            axis = np.append(rng.normal(size=2), 0.0)
            tilt = np.radians(rng.uniform(tilt_min, tilt_max)) * axis / np.linalg.norm(axis)
            rot = np.diag([1.0, -1.0, -1.0]) @ cv2.Rodrigues(tilt)[0]
            tvec = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), lens * MM / 100.0])
            exact = cv2.projectPoints(obj, cv2.Rodrigues(rot)[0], tvec, k, None)[0].reshape(4, 2)
            cands = pose_candidates(exact + rng.normal(0.0, 0.3, (4, 2)), k, MM)
            near = int(np.argmax([c.normal @ rot[:, 2] for c in cands]))
            a, b = cands[near], cands[1 - near]
            chi2 = np.array([a.sse_px2, b.sse_px2]) / 0.09
            u = (a.normal - b.normal) / np.linalg.norm(a.normal - b.normal)
            linear = u @ a.normal_cov @ u * 0.09
            spread = u @ _ambiguity_spread(a.normal[None], b.normal[None], chi2[:1],
                                           chi2[1:])[0] @ u
            err2 = ((a.normal - rot[:, 2]) @ u) ** 2
            kappa.append(np.sum((a.normal - b.normal) ** 2) / 4 / linear)
            z2_linear.append(err2 / linear)
            z2_stated.append(err2 / (linear + spread))
        kappa, z2_linear, z2_stated = map(np.array, (kappa, z2_linear, z2_stated))
        if tilt_max < 10:
            weak = (kappa > 4) & (kappa < 64)
            assert np.count_nonzero(weak) > 100
            assert np.mean(z2_linear[weak]) > 2.5  # the premise: linearised, understated
            assert 0.5 <= np.mean(z2_stated[weak]) <= 2.0
        else:
            assert np.allclose(z2_stated, z2_linear, rtol=1e-3)
            assert 0.7 <= np.mean(z2_stated) <= 1.4


def encode_h264(frames: np.ndarray, path, crf: int, *, colour: bool = False):
    """Grey frames (n, h, w) to a libx264 file (yuv420p, 30 fps), as grey or BGR input."""
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    h, w = frames.shape[1:]
    data = (cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if colour else f for f in frames)
    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-f",
                    "rawvideo", "-pix_fmt", "bgr24" if colour else "gray", "-s", f"{w}x{h}",
                    "-r", "30", "-i", "-", "-c:v", "libx264", "-crf", str(crf), "-preset",
                    "fast", "-pix_fmt", "yuv420p", str(path)],
                   input=b"".join(np.ascontiguousarray(f).tobytes() for f in data), check=True)
    return path


def h264_frames(frames: np.ndarray, path, crf: int) -> np.ndarray:
    """Grey frames through libx264 and back."""
    return np.array([f.image for f in open_frames(encode_h264(frames, path, crf))])


H264_CASES = [(18, seed) for seed in (41, 42, 43, 44, 45, 46)] + [(23, seed)
                                                                   for seed in (21, 22, 23)]


@pytest.fixture(scope="module")
def h264_results(tmp_path_factory):
    """What lab cameras record: a long lens (f 6000 px) face-on to 90 px markers, H.264 at
    crf 18 and 23, psi through the snap."""
    out = {}
    psi = 24.0 * np.cos(np.linspace(0.0, np.pi, 40))
    for crf, seed in H264_CASES:
        frames, truth, k = package_clip(psi, f=6000.0, px=90, tilt=0.0, seed=seed)
        path = tmp_path_factory.mktemp("h264") / f"c{crf}_{seed}.mp4"
        out[crf, seed] = (track_psi(h264_frames(frames, path, crf), k), truth)
    return out


@pytest.mark.parametrize(("crf", "seed"), H264_CASES)
def test_long_lens_face_on_through_h264(h264_results, crf, seed):
    """The bar (psi RMS <= 1 deg, no sign error) at crf 18. At crf 23 the codec's inter-frame
    prediction leaves the tiles' foreshortening up to a degree short of the truth (an
    all-intra encode of the same frames does not), so the RMS there reaches the bar in some
    seeds (0.4 to 1.3 deg in benchmarks/RESULTS.md): held to 1.25 deg, signs still exact."""
    table, truth = h264_results[crf, seed]
    err, _ = errors(table, truth)
    assert table["found"].all()
    bar = 1.0 if crf <= 18 else 1.25
    assert rms(err) <= bar, f"crf {crf} seed {seed}: psi RMS {rms(err):.2f} deg"
    assert sign_errors(table, truth) == 0


def test_long_lens_h264_uncertainty_coverage(h264_results):
    """Through H.264 both tiles' foreshortening comes out short together over many frames,
    an error that no smoothing averages and that the frames' scatter about the trend shows
    only as being too small for their stated variance: the 95 % interval still covers the
    truth about 95 % of the time (crf 18 alone: 0.88 before the persistent share was
    measured from that scatter and summed over the tiles coherently), and is not so wide
    that it covers everything."""
    z = {key: errors(t, truth)[1] for key, (t, truth) in h264_results.items()}
    at_18 = np.concatenate([v for (crf, _), v in z.items() if crf == 18])
    pooled = np.concatenate(list(z.values()))
    for name, values in (("crf 18", at_18), ("all", pooled)):
        coverage = np.mean(np.abs(values) < 1.96)
        assert 0.90 <= coverage <= 0.995, f"{name}: 95 % interval covers {coverage:.3f} of " \
            f"{len(values)} frames"


def test_quadratic_trend_through_h264_states_its_persistent_error(tmp_path):
    """benchmarks.tracking_cell's face-on crf 18 clip of seed 14 (f 6000 px, 90 px, 960x540,
    48 frames): the frames' psi errors are 4.3 times their stated variance and persist over
    frames, and the locally quadratic trend's residuals scatter at 0.92 of that variance, so
    the stated-variance share adds nothing and its 95 % interval covered 0.27 of the frames.
    The residuals' autocorrelation shows the persistent error: it covers at least 0.9 (1.00
    measured), with order 3's lower RMS (0.45 against 0.55 deg) kept."""
    psi = 24.0 * np.cos(np.linspace(0.0, np.pi, 48))
    frames, truth, k = package_clip(psi, f=6000.0, px=90, tilt=0.0, seed=14,
                                    size=(960, 540), stride=10_000)
    video = h264_frames(frames, tmp_path / "c18.mp4", 18)
    poses = track_markers(open_frames(video, fps=30.0), dictionary=DICT, marker_mm=MM,
                          camera_matrix=k, ids=[0, 1])
    quadratic, linear = (pair_psi(poses, [(0, 1)], order=order) for order in (3, 2))
    err, z = errors(quadratic, truth)
    assert np.mean(np.abs(z) < 1.96) >= 0.9
    assert rms(err) < 0.9 * rms(errors(linear, truth)[0])
    assert sign_errors(quadratic, truth) == 0


def snap_sweep(frames: int, n: int = 36, at: int = 16) -> np.ndarray:
    """psi drifting slowly from +15.6, snapping to -16 over ``frames`` frames after frame
    ``at`` (on a straight line), drifting on."""
    t = np.arange(n, dtype=float)
    out = np.where(t < at, 18.0 - 0.15 * t, -16.0 - 0.15 * (t - at - frames))
    ramp = (t >= at) & (t < at + frames)
    out[ramp] = 15.6 - 31.6 * (t[ramp] - at + 1) / (frames + 1)
    return out


@pytest.mark.parametrize(("frames", "seed"), [(2, 5), (6, 9)])
def test_a_fast_snap_is_neither_bent_nor_smoothed_away_through_h264(tmp_path, frames, seed):
    """The tests' renderer (f 1400 px, 80 px, a view tilted 20 deg), a snap over 2 or 6
    frames, libx264 crf 23: psi (the default, a locally quadratic trend restarted at the
    snap) is within 0.4 deg of the truth in the 16 frames about the snap (measured 0.16),
    where the locally linear trend that was the default bent it by 0.97 to 1.37 deg."""
    frames_, truth, k = own_clip(snap_sweep(frames), f=1400.0, px=80, view=(-20.0, 15.0, 0.0),
                                 blur=0.5, noise=1.0, seed=seed)
    video = h264_frames(frames_, tmp_path / "snap.mp4", 23)
    poses = track_markers(open_frames(video, fps=30.0), dictionary=DICT, marker_mm=MM,
                          camera_matrix=k, ids=[0, 1])
    table = pair_psi(poses, [(0, 1)])
    assert np.abs(errors(table, truth)[0][12:28]).max() < 0.4
    assert sign_errors(table, truth) == 0
    assert np.abs(errors(pair_psi(poses, [(0, 1)], order=2), truth)[0][12:28]).max() > 0.8


def test_a_snap_through_a_long_lens_face_on_keeps_its_branch_after_it():
    """The package renderer face-on through a long lens (f 6000 px, 90 px), a snap of two
    frames: psi after it is nearly the mirrored path's smooth continuation, which the trend
    search took (RMS 4.6 deg, 2 sign errors); the search that may jump psi's level finds the
    snap, and restarted there it keeps the true branch (measured RMS 0.37 deg)."""
    frames, truth, k = package_clip(snap_sweep(2), f=6000.0, px=90, tilt=0.0, seed=5)
    poses = track_markers(open_frames(frames, fps=30.0), dictionary=DICT, marker_mm=MM,
                          camera_matrix=k, ids=[0, 1])
    table = pair_psi(poses, [(0, 1)])
    assert sign_errors(table, truth) == 0
    assert rms(errors(table, truth)[0]) < 1.0


def test_the_stated_error_covers_the_truth_after_a_snap_through_a_long_lens():
    """The package renderer face-on through a long lens (f 6000 px, 90 px), lossless, a snap
    of one frame: after the restart the frames scatter up to 2.7 times their stated variance
    and the trend's posterior alone is short. Seeds where it shows (a stretch's own scatter
    now scales its variance: measured pooled coverage 0.944, 0.898 before); psi itself is
    not changed by it."""
    inside = []
    for seed in (0, 4, 6):
        frames, truth, k = package_clip(snap_sweep(1), f=6000.0, px=90, tilt=0.0, seed=seed)
        poses = track_markers(open_frames(frames, fps=30.0), dictionary=DICT, marker_mm=MM,
                              camera_matrix=k, ids=[0, 1])
        table = pair_psi(poses, [(0, 1)])
        err, z = errors(table, truth)
        assert rms(err) < 0.35 and sign_errors(table, truth) == 0
        inside.append(np.abs(z) < 1.96)
    assert np.mean(inside) >= 0.93


def test_marker_missing_for_several_frames():
    psi = np.column_stack([np.linspace(20, -20, 24), np.linspace(-15, 15, 24)])
    frames, truth, k = package_clip(psi, f=1400.0, px=70, tilt=30.0, n_pairs=2, seed=7,
                                    size=(640, 480), hide=lambda i, m: m == 1 and 8 <= i < 14)
    table = track_psi(frames, k, pairs=((0, 1), (2, 3)))
    first = table[table["pair"] == 1].set_index("frame")
    gone = (first.index >= 8) & (first.index < 14)
    assert (~first["found"][gone]).all() and first["psi_deg"][gone].isna().all()
    assert first["psi_stderr_deg"][gone].isna().all()
    assert first["found"][~gone].all()
    err, _ = errors(table, truth)
    ok = np.isfinite(err)
    assert np.count_nonzero(~ok) == 6
    t = truth.T.ravel()
    assert rms(err[ok]) < 0.5
    assert not np.any(ok & (np.abs(t) > 2) & (np.sign(table["psi_deg"].to_numpy()) != np.sign(t)))


def test_frame_that_fails_to_decode(tmp_path):
    frames, truth, k = package_clip(np.linspace(15, -15, 16), f=1400.0, px=80, tilt=35.0,
                                    seed=8, noise=2.0)
    path = tmp_path / "cell.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, SIZE)
    for image in frames:
        writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    writer.release()
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data) - 3) if data[i:i + 3] == b"\xff\xd8\xff"]
    data[starts[6]:starts[6] + 600] = bytes(600)
    path.write_bytes(bytes(data))
    source = open_frames(path)
    poses = track_markers(source, dictionary=DICT, marker_mm=MM, camera_matrix=k, ids=[0, 1])
    table = pair_psi(poses, [(0, 1)])
    assert source.skipped == [6]
    assert len(table) == 16 and table["t_s"].iloc[6] == pytest.approx(6 / 25)
    assert not table["found"].iloc[6] and np.isnan(table["psi_deg"].iloc[6])
    err, _ = errors(table, truth)
    assert rms(np.delete(err, 6)) < 0.5


def test_no_requested_marker_raises(tmp_path):
    frames, _, k = package_clip(np.array([10.0, 5.0]), f=1400.0, px=80, tilt=20.0)
    with pytest.raises(MarkerError, match=r"\[7, 9\]"):
        track_markers(open_frames(frames), dictionary=DICT, marker_mm=MM, camera_matrix=k,
                      ids=[7, 9])
    blank = np.full((3, 120, 160), 128, np.uint8)
    with pytest.raises(ValueError):
        track_markers(blank, dictionary=DICT, marker_mm=MM, camera_matrix=k, ids=[0, 1])
    with pytest.raises(ValueError, match="DICT_NOPE"):
        track_markers(blank, dictionary="DICT_NOPE", marker_mm=MM, camera_matrix=k, ids=[0])


def test_lens_distortion_is_removed():
    distortion = np.array([-0.3, 0.12, 0.001, -0.001, 0.0])
    psi = np.linspace(18.0, -18.0, 12)
    frames, truth, k = own_clip(psi, f=700.0, px=90, view=(20.0, 30.0, 10.0), blur=0.6,
                                noise=2.0, seed=9, distortion=distortion, size=(640, 480),
                                shift_mm=(-24.0, -15.0))
    corners = marker_corners(hinge_pair(0.0, offset_mm=9.6, view_deg=(20.0, 30.0, 10.0),
                                        distance_mm=700.0 * MM / 90, shift_mm=(-24.0, -15.0))[0],
                             k, MM)
    assert np.linalg.norm(corners.mean(axis=0) - [320, 240]) > 200  # far off-axis
    good = errors(track_psi(frames, k, distortion=distortion), truth)[0]
    ignored = errors(track_psi(frames, k), truth)[0]
    assert rms(good) < 0.5
    assert rms(ignored) > 2.0 * rms(good)


def test_h264_colour_video(tmp_path):
    psi = np.linspace(20.0, -20.0, 20)
    frames, truth, k = package_clip(psi, f=1400.0, px=85, tilt=40.0, azimuth=-30.0, seed=10,
                                    noise=2.0)
    path = encode_h264(frames, tmp_path / "cell.mp4", 23, colour=True)
    source = open_frames(path)
    table = track_psi(source, k)
    assert len(table) == 20 and table["found"].all()
    np.testing.assert_allclose(table["t_s"], np.arange(20) / 30.0, atol=1e-6)
    err, _ = errors(table, truth)
    assert rms(err) < 0.5 and sign_errors(table, truth) == 0


def test_sign_convention_ridge_positive_in_both_renderers():
    for make, kwargs in ((package_clip, dict(f=1400.0, px=80, tilt=25.0)),
                         (own_clip, dict(f=1400.0, px=80, view=(-20.0, 15.0, 0.0), blur=0.5,
                                         noise=1.0))):
        frames, truth, k = make(np.array([20.0, 20.0, -20.0, -20.0]), **kwargs)
        np.testing.assert_allclose(truth.ravel(), [20, 20, -20, -20], atol=1e-9)
        table = track_psi(frames, k)
        np.testing.assert_allclose(table["psi_deg"], truth.ravel(), atol=0.6)


def test_refinement_and_search_options_agree_and_edges_win():
    psi = np.linspace(15.0, -15.0, 10)
    frames, truth, k = own_clip(psi, f=1400.0, px=90, view=(30.0, 20.0, 5.0), blur=1.2,
                                noise=3.0, seed=12)
    results = {}
    for options in (dict(), dict(roi=False), dict(downscale=2.0), dict(refinement="subpix"),
                    dict(refinement="contour"), dict(refinement="apriltag"),
                    dict(refinement="none")):
        err, _ = errors(track_psi(frames, k, **options), truth)
        results[tuple(options.items())] = rms(err)
    assert all(v < 3.0 for v in results.values()), results
    assert results[()] < 0.5 and results[(("roi", False),)] < 0.5
    assert results[()] < results[(("refinement", "subpix"),)]
    with pytest.raises(ValueError, match="refinement"):
        MarkerDetector(DICT, [0], refinement="magic", camera_matrix=k)


@pytest.mark.parametrize("blur", [0.0, 1.5])
def test_edge_corners_are_unbiased_under_blur(blur):
    """The corner refinement the psi accuracy rests on: against the projected truth, the edge
    fits stay within a few hundredths of a pixel, sharp or blurred, where ArUco's own
    sub-pixel refinement drifts inwards by tenths."""
    k = camera(1400.0, (640, 480))
    rng = np.random.default_rng(13)
    err = {"edges": [], "subpix": []}
    for _ in range(4):
        view = tuple(rng.uniform(-35, 35, 3))
        tiles = hinge_pair(rng.uniform(-30, 30), offset_mm=10.0, view_deg=view,
                           distance_mm=1400.0 * MM / rng.uniform(50, 120),
                           shift_mm=tuple(rng.normal(0, 2, 2)))
        image = draw_tiles((640, 480), k, tiles, MM, blur=blur, noise=2.0, rng=rng)
        for method in err:
            detector = MarkerDetector(DICT, [0, 1], refinement=method, camera_matrix=k)
            found = detector.find(image, 0)
            assert found.ids == [0, 1]
            for m, c in zip(found.ids, found.corners, strict=True):
                err[method].append(c - marker_corners(tiles[m], k, MM))
    edges, subpix = np.array(err["edges"]), np.array(err["subpix"])
    assert rms(edges) < 0.05 and np.abs(edges.mean(axis=(0, 1))).max() < 0.02
    assert rms(subpix) > 2.0 * rms(edges)


def test_true_corners_projection_matches_package_renderer():
    """The package renderer's own corner function agrees with ours (shared ArUco order)."""
    k = camera(1400.0)
    rot, t = camera_pose(distance_mm=200.0, tilt_deg=30.0)
    poses = pair_tile_poses([10.0], 2 * MM, rot, t)
    for pose in poses:
        np.testing.assert_allclose(project(k, marker_corners_3d(pose, MM)),
                                   marker_corners((pose.R, pose.t), k, MM), atol=1e-9)


def test_followed_marker_whose_identity_changes_is_dropped():
    """Following markers without detection must not keep a marker that was replaced by
    another one in place: the cells are read every verify_every frames."""
    k = camera(1400.0)
    rot, t = camera_pose(distance_mm=1400.0 * MM / 80, tilt_deg=30.0)
    poses = pair_tile_poses([12.0], 2 * MM, rot, t)
    background = cell_background(SIZE, seed=3)
    frames = []
    for i in range(30):
        ids = (0, 1) if i < 12 else (5, 1)
        tiles = [marker_tile(cv2.aruco.DICT_4X4_50, m, MM) for m in ids]
        frames.append(draw_cell_frame(k, zip(tiles, poses, strict=True), size=SIZE,
                                      background=background, noise=2.0, seed=i))
    table = track_markers(np.array(frames), dictionary=DICT, marker_mm=MM, camera_matrix=k,
                          ids=[0, 1])
    zero = table[table["marker"] == 0].set_index("frame")["found"]
    assert zero[:11].all() and not zero[12 + 10:].any()
    assert table[table["marker"] == 1]["found"].all()


@pytest.mark.parametrize("gate", [True, False])
def test_a_corner_moved_by_an_occluder_is_not_measured(gate, monkeypatch):
    """A finger over one corner can pass the edge checks with that corner moved along a side
    (the team renderer's 86 px tiles through H.264: 6 to 7 px, psi 20 deg off, the smoothed
    psi then 3 deg off with a sign error). The pose cannot explain its own corners there (chi2
    in the tens of thousands against the clip's noise): the marker is not measured in those
    frames, and every other frame keeps its psi. ``gate=False`` is the code before the gate,
    which must fail the bar this way."""
    import tracking.aruco as aruco

    if not gate:
        monkeypatch.setattr(aruco, "_GROSS_CHI2", np.inf)
    k = camera(1400.0)
    rng = np.random.default_rng(3)
    psi = 20.0 * np.cos(np.linspace(0.0, np.pi, 40))
    moved = np.arange(18, 23)  # around the zero crossing, where a wrong sign is cheap
    frame, marker, corners, truth = [], [], [], []
    for i, p in enumerate(psi):
        tiles = hinge_pair(p, offset_mm=0.8 * MM, view_deg=(20.0, 10.0, 5.0),
                           distance_mm=1400.0 * MM / 86.0)
        truth.append(psi_deg(tiles[0][0][:, 2], tiles[1][0][:, 2], tiles[0][1], tiles[1][1]))
        for m, tile in enumerate(tiles):
            c = marker_corners(tile, k, MM) + rng.normal(0.0, 0.05, (4, 2))
            if m == 1 and i in moved:
                c[2] += (-1.0, -6.5)  # along the side, towards corner 1
            frame.append(i), marker.append(m), corners.append(c)
    poses = poses_from_corners(frame, marker, np.array(corners), marker_mm=MM, camera_matrix=k)
    table = pair_psi(poses, [(0, 1)])
    found = table["found"].to_numpy()
    err = table["psi_deg"].to_numpy() - np.array(truth)
    if gate:
        assert not found[moved].any()
        assert found[np.setdiff1d(np.arange(len(psi)), moved)].all()
        assert np.nanmax(np.abs(err)) < 0.5
    else:
        assert found[moved].all() and np.nanmax(np.abs(err[moved])) > 2.0


def _pair_from_corners(f: float, view, px: float, seed: int, n: int = 80) -> tuple:
    """pair_psi of a hinged pair folding from +24 through zero to -24 degrees, 0.3 px of
    independent corner noise, and the true psi."""
    rng = np.random.default_rng(seed)
    k = camera(f, (1920, 1080))
    frame, marker, corners, truth = [], [], [], []
    for i, p in enumerate(24.0 * np.cos(np.linspace(0.0, np.pi, n))):
        tiles = hinge_pair(p, offset_mm=10.0, view_deg=view, distance_mm=f * MM / px)
        truth.append(psi_deg(tiles[0][0][:, 2], tiles[1][0][:, 2], tiles[0][1], tiles[1][1]))
        for m, tile in enumerate(tiles):
            frame.append(i), marker.append(m)
            corners.append(marker_corners(tile, k, MM) + rng.normal(0.0, 0.3, (4, 2)))
    poses = poses_from_corners(frame, marker, np.array(corners), marker_mm=MM, camera_matrix=k)
    return pair_psi(poses, [(0, 1)]), np.array(truth)


def test_sign_evidence_says_when_the_clip_cannot_tell_the_mirror():
    """Through a lens so long that the view is orthographic (f = 1e6 px, 100 px tiles), the
    mirrored pair (both tiles flipped, psi of the other sign) fits every frame exactly as well:
    mirror_nats is nil, and the verdict is undecided however psi came out (here half the clip
    has the wrong sign: a bounce at zero). An oblique view (40 deg, f = 1400 px) rules the
    mirror out in every frame and decides."""
    from fitting.sign import sign_verdict

    def verdict(table):
        return sign_verdict(table["frame"], table["psi_deg"], table["psi_stderr_deg"],
                            table["mirror_nats"])

    flat, truth = _pair_from_corners(1e6, (3.0, 2.0, 10.0), 100, seed=1)
    assert np.nanmax(np.abs(flat["mirror_nats"])) < 0.1
    assert not verdict(flat).decided
    oblique, truth = _pair_from_corners(1400.0, (40.0, 0.0, -20.0), 90, seed=1)
    assert sign_errors(oblique, truth[:, None]) == 0
    assert np.nanmin(oblique["mirror_nats"]) > 0.0
    decided = verdict(oblique)
    assert decided.decided and decided.effective_nats > 100.0


LENS_CASES = {
    # name: (clip maker, kwargs, lens k1); markers off the principal point, where a lens bows
    # opposite sides of a marker the same way
    "package 90px crf 23": (package_clip, dict(f=600.0, px=90, tilt=25.0, shift_px=(130.0, 85.0),
                                               seed=7), -0.3, 23),
    "own 80px lossless": (own_clip, dict(f=600.0, px=80, view=(20.0, 15.0, 10.0), blur=0.7,
                                         noise=2.0, seed=8, shift_mm=(17.0, 10.0)), -0.2, 0),
}


@pytest.mark.parametrize("name", list(LENS_CASES))
def test_lens_bow_names_a_missing_distortion_and_stays_quiet_with_it(tmp_path, name):
    """The markers' edges bow as the lens does when the scene leaves its distortion out
    (a warning with k1 near the lens's), and not when it is given."""
    make, kwargs, k1, crf = LENS_CASES[name]
    dist = np.array([k1, 0.0, 0.0, 0.0, 0.0])
    frames, _, k = make(np.linspace(20.0, -20.0, 20), distortion=dist, **kwargs)
    source = encode_h264(frames, tmp_path / "lens.mp4", crf) if crf else frames
    results = {}
    for given in (True, False):
        src = open_frames(source, fps=10.0) if isinstance(source, np.ndarray) else source
        poses = track_markers(src, dictionary=DICT, marker_mm=MM, camera_matrix=k,
                              distortion=dist if given else None, ids=[0, 1])
        results[given] = lens_bow(poses)
    right, missing = results[True], results[False]
    assert right.warning is None, right
    assert abs(right.k1) < 3.0 * right.stderr + 0.05, right
    assert missing.warning is not None and "k1 about" in missing.warning, missing
    assert lens_warning(missing.k1, missing.stderr) == missing.warning  # as a later stage reads
    # first order in k1: it may overstate the lens's by up to about 20 % this far off-axis
    assert abs(missing.k1 - k1) < 3.0 * missing.stderr + 0.2 * abs(k1), missing


def test_markers_without_a_white_border_on_a_dark_sheet_raise_no_lens_alarm():
    """Markers printed without their white border on a dark sheet (helper D's clip read k1
    +1.64 +- 0.13 with no distortion rendered; this one +0.45 +- 0.06): their faint outer edge
    is pulled along each side by the marker's own cells, a bow alike in every frame. They
    are left out of the lens check (not measured); on a white-bordered sheet it stays."""
    k = camera(600.0, SIZE, None)
    results = {}
    for sheet, black in ((60.0, 25.0), (215.0, 30.0)):
        rng = np.random.default_rng(8)
        pose = dict(offset_mm=0.8 * MM, view_deg=(20.0, 15.0, 10.0),
                    distance_mm=600.0 * MM / 80, shift_mm=(17.0, 10.0))
        frames = [draw_tiles(SIZE, k, hinge_pair(p, **pose), MM, tile_scale=1.0,
                             background=sheet, black=black, blur=0.7, noise=2.0, rng=rng)
                  for p in np.linspace(20.0, -20.0, 12)]
        poses = track_markers(open_frames(np.array(frames), fps=10.0), dictionary=DICT,
                              marker_mm=MM, camera_matrix=k, ids=[0, 1])
        assert poses["found"].all()
        results[sheet] = lens_bow(poses)
    assert results[60.0].warning is None and np.isnan(results[60.0].k1)
    assert results[215.0].warning is None and abs(results[215.0].k1) < 3 * results[215.0].stderr
