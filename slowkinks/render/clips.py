"""Scenes to clips: the model sampled at the frame times, the drawing set up, and the truth.

A :class:`Clip` draws any frame on demand (``clip.frame(k)`` is a pure function of the scene, the
seed and ``k``), so tests can look at frames without encoding a video.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from models.chain import simulate_chain
from models.fronts import continuum_speed
from models.truss import roots, snap_crossing_time, snap_trajectory
from slowkinks.render import cell as celldraw
from slowkinks.render import strip as stripdraw
from slowkinks.render.sensor import expose, flicker_gains
from slowkinks.render.truth import kink_truth
from slowkinks.scene import Scene, SceneError

MAX_AUTO_DURATION_S = 600.0


@dataclass
class Clip:
    """A rendered clip before encoding: ``frame(k)`` gives frame k (grey uint8)."""

    n_frames: int
    fps: float
    size: tuple[int, int]
    frame: Callable[[int], np.ndarray]
    truth: dict
    tracks: pd.DataFrame
    warnings: list[str] = field(default_factory=list)

    @property
    def t_s(self) -> np.ndarray:
        """Frame times (n_frames,) in s."""
        return np.arange(self.n_frames) / self.fps


def _frame_count(duration_s: float, fps: float) -> int:
    return max(2, int(math.floor(duration_s * fps + 1e-9)) + 1)


def _frame_rng(seed: int, k: int) -> np.random.Generator:
    return np.random.default_rng([seed, 7, k])


def prepare(scene: Scene, seed: int | None = None) -> Clip:
    """The clip of ``scene`` (strip or cell); ``seed`` None uses the scene's ``simulate.seed``."""
    seed = scene.simulate.seed if seed is None else int(seed)
    return prepare_strip(scene, seed) if scene.kind == "strip" else prepare_cell(scene, seed)


# --- strip ----------------------------------------------------------------------------------


def _strip_levels(sim, threshold: float, u_ref: np.ndarray) -> np.ndarray:
    """Per cell, the U at which the strain measured from the reference frame reaches the
    threshold: ``(1 + g (U - U+)) / (1 + g (U_ref - U+)) - 1 = -sign(g) threshold``."""
    u_up = roots(sim.beta)[2]
    ref = 1.0 + sim.g * (u_ref - u_up)
    return u_up + (ref * (1.0 - math.copysign(threshold, sim.g)) - 1.0) / sim.g


def _chain_crossings(scene: Scene, t_bar: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Crossing times (n_cells,) of each cell's own level, dimensionless."""
    sim, n = scene.simulate, scene.strip.cells
    out = np.full(n, np.nan)
    for level in np.unique(levels):
        sol = simulate_chain(sim.beta, sim.L, n, t_bar[-1:], h=sim.h, touched=sim.touched,
                             level=float(level))
        mine = levels == level
        out[mine] = sol.crossing_times[mine]
    return out


def _strip_duration(scene: Scene, warnings: list[str]) -> float:
    sim, n = scene.simulate, scene.strip.cells
    if sim.duration_s is not None:
        return sim.duration_s
    horizon = min(4.0 * n / max(sim.L * continuum_speed(sim.beta), 0.02) + 100.0,
                  MAX_AUTO_DURATION_S / sim.tau_s)
    u_up = roots(sim.beta)[2]
    levels = _strip_levels(sim, scene.strip.snap_threshold, np.full(n, u_up))
    crossings = _chain_crossings(scene, np.array([0.0, horizon]), levels)
    if not np.any(np.isfinite(crossings)):
        warnings.append(f"no cell snaps within {horizon * sim.tau_s:.0f} s; duration_s set to that")
        return horizon * sim.tau_s
    last = float(np.nanmax(crossings))
    if np.any(np.isnan(crossings)):
        warnings.append(f"{int(np.sum(np.isnan(crossings)))} cells never snap "
                        f"within {horizon * sim.tau_s:.0f} s")
    return min(sim.touch_s + (last + max(0.1 * last, 2.0)) * sim.tau_s, MAX_AUTO_DURATION_S)


def prepare_strip(scene: Scene, seed: int) -> Clip:
    """Sample the chain at the frame times and set up the strip drawing."""
    sim, strip = scene.simulate, scene.strip
    warnings: list[str] = []
    size = (sim.width, sim.height)
    duration = _strip_duration(scene, warnings)
    n_frames = _frame_count(duration, sim.fps)
    if strip.reference_frame >= n_frames:
        raise SceneError(f"{scene.path}: strip.reference_frame: {strip.reference_frame} is past "
                         f"the rendered clip's last frame {n_frames - 1}")
    t_s = np.arange(n_frames) / sim.fps
    # dimensionless time since the touch; every cell rests up before it
    t_bar = np.maximum(t_s - sim.touch_s, 0.0) / sim.tau_s
    after = t_s > sim.touch_s
    u_down, u_mid, u_up = roots(sim.beta)
    levels = _strip_levels(sim, strip.snap_threshold, np.full(strip.cells, u_up))
    sol = simulate_chain(sim.beta, sim.L, strip.cells, np.concatenate(([0.0], t_bar[after])),
                         h=sim.h, touched=sim.touched, level=float(levels[0]))
    if not sol.success:
        raise RuntimeError(f"chain simulation failed: {sol.message}")
    crossings = sol.crossing_times.copy()
    u = np.full((n_frames, strip.cells), u_up)
    u[after] = sol.u[1:]
    model_strain = sim.g * (u - u_up)  # (n_frames, n_cells)

    layout = stripdraw.StripLayout.fit(
        size, strip.cells, strip.pitch_mm, rotation_deg=sim.rotation_deg,
        dot_gap_mm=sim.dot_gap_mm, plate_width_mm=sim.plate_width_mm, px_per_mm=sim.px_per_mm,
        margin_px=tuple(2 * abs(d) for d in sim.drift_px))
    drift = np.asarray(sim.drift_px) * (t_s / max(t_s[-1], 1e-12))[:, None]  # (n_frames, 2)
    dots = np.stack([layout.dot_centres(model_strain[k], drift[k]) for k in range(n_frames)])
    _check_inside(scene, dots, size, sim.dot_px)
    d = np.linalg.norm(dots[:, :, 1] - dots[:, :, 0], axis=-1)  # (n_frames, n_cells)
    closest = min(float(d.min()), layout.pitch_mm * layout.px_per_mm)
    if closest - sim.dot_px < 2.0:
        raise SceneError(f"{scene.path}: simulate.dot_px: dots of {sim.dot_px:g} px would touch "
                         f"(centres {closest:.1f} px apart at the closest); use smaller dots or a "
                         "larger px_per_mm")
    strain = d / d[strip.reference_frame] - 1.0

    if strip.reference_frame > 0:  # strain from a later frame: each cell has its own level
        levels = _strip_levels(sim, strip.snap_threshold, u[strip.reference_frame])
        crossings = _chain_crossings(scene, t_bar, levels)
        crossings[crossings < t_bar[strip.reference_frame]] = np.nan
    t_snap = sim.touch_s + crossings * sim.tau_s
    kink = kink_truth(t_snap, strip.pitch_mm, sim.touched)
    warnings += kink.pop("warnings")

    background = stripdraw.strip_background(layout, size, seed=seed)
    gains = flicker_gains(n_frames, sim.flicker, np.random.default_rng([seed, 3]))

    def frame(k: int) -> np.ndarray:
        ideal = stripdraw.compose_strip(background, dots[k].reshape(-1, 2), sim.dot_px,
                                        offset_px=drift[k], gain=gains[k])
        return expose(ideal, blur=sim.blur, noise=sim.noise, rng=_frame_rng(seed, k))

    cells = np.arange(1, strip.cells + 1)
    x_mm = (cells - 1) * strip.pitch_mm
    tracks = pd.DataFrame({
        "frame": np.repeat(np.arange(n_frames), strip.cells),
        "t_s": np.repeat(t_s, strip.cells),
        "cell": np.tile(cells, n_frames),
        "strain": strain.ravel(),
        "d_px": d.ravel(),
        "x1_px": dots[:, :, 0, 0].ravel(), "y1_px": dots[:, :, 0, 1].ravel(),
        "x2_px": dots[:, :, 1, 0].ravel(), "y2_px": dots[:, :, 1, 1].ravel(),
    })
    truth = {
        "kind": "strip",
        **_common_truth(scene, seed, n_frames, duration),
        "strip": {**asdict(strip), "d_ref_px": float(d[strip.reference_frame].mean()),
                  "px_per_mm": layout.px_per_mm, "dot_px": sim.dot_px,
                  "rotation_deg": sim.rotation_deg, "drift_px": list(sim.drift_px),
                  "centre_px": list(layout.centre_px)},
        "chain": {"beta": sim.beta, "L": sim.L, "tau_s": sim.tau_s, "h": sim.h,
                  "t_touch_s": sim.touch_s,
                  "touched_cell": int(sim.touched[0]), "touched_cells": list(sim.touched),
                  "g": sim.g, "u_down": u_down, "u_mid": u_mid, "u_up": u_up},
        "kink": kink,
        "events": [{"cell": int(c), "x_mm": float(x), "t_snap_s": float(t),
                    "snap_level_u": float(lv)}
                   for c, x, t, lv in zip(cells, x_mm, t_snap, levels, strict=True)],
        "warnings": warnings,
    }
    return Clip(n_frames, sim.fps, size, frame, truth, tracks, warnings)


def _check_inside(scene: Scene, dots: np.ndarray, size: tuple[int, int], dot_px: float) -> None:
    r = dot_px / 2
    x, y = dots[..., 0], dots[..., 1]
    if x.min() - r < 0 or y.min() - r < 0 or x.max() + r > size[0] - 1 or y.max() + r > size[1] - 1:
        raise SceneError(f"{scene.path}: simulate: the strip leaves the {size[0]} x {size[1]} "
                         "image (check px_per_mm, drift_px, width and height)")


def _common_truth(scene: Scene, seed: int, n_frames: int, duration: float) -> dict:
    sim = scene.simulate
    return {
        "scene_file": scene.path.name,
        "scene": scene.raw,
        "simulate": {**asdict(sim), "duration_s": duration, "seed": seed},
        "fps": sim.fps,
        "n_frames": n_frames,
        "duration_s": (n_frames - 1) / sim.fps,
        "width": sim.width,
        "height": sim.height,
        "seed": seed,
    }


# --- cell -----------------------------------------------------------------------------------


def prepare_cell(scene: Scene, seed: int) -> Clip:
    """Sample the truss psi(t) at the frame times and set up the camera and tiles."""
    sim, spec, cam = scene.simulate, scene.cell, scene.camera
    warnings: list[str] = []
    size = (sim.width, sim.height)
    u_down, u_mid, _ = roots(sim.beta)
    level = -sim.A_deg / sim.B_deg
    snaps = u_down < level < u_mid - sim.delta
    t_snap_bar = snap_crossing_time(sim.beta, sim.delta, level) if snaps else math.nan
    if not snaps:
        warnings.append("psi = A + B U never crosses zero between Um - delta and U-: pair 1 never "
                        "snaps")
    if sim.duration_s is not None:
        duration = sim.duration_s
    else:
        settle = t_snap_bar if snaps else snap_crossing_time(
            sim.beta, sim.delta, u_down + 0.01 * (u_mid - u_down))
        duration = min((settle + max(0.3 * settle, 3.0)) * sim.tau_s, MAX_AUTO_DURATION_S)
    n_frames = _frame_count(duration, sim.fps)
    t_s = np.arange(n_frames) / sim.fps
    n_pairs = len(spec.pairs)
    psi_cmd = np.full((n_frames, n_pairs), sim.fold2_deg)
    psi_cmd[:, 0] = sim.A_deg + sim.B_deg * snap_trajectory(t_s / sim.tau_s, sim.beta, sim.delta)

    k_matrix = cam.matrix_array
    focal = 0.5 * (k_matrix[0, 0] + k_matrix[1, 1])
    distance = sim.distance_mm if sim.distance_mm is not None else (
        focal * spec.marker_mm / sim.marker_px)
    r_ca, t_ca = celldraw.camera_pose(distance, sim.tilt_deg, sim.azimuth_deg, sim.roll_deg)
    ids = [i for pair in spec.pairs for i in pair]
    tiles = [celldraw.marker_tile(spec.dictionary_id, i, spec.marker_mm) for i in ids]
    tile_mm = tiles[0].side_mm
    poses = [celldraw.pair_tile_poses(psi_cmd[k], tile_mm, r_ca, t_ca) for k in range(n_frames)]
    psi = np.array([[celldraw.pair_psi_deg(p[2 * j], p[2 * j + 1]) for j in range(n_pairs)]
                    for p in poses])
    corners = np.array([[celldraw.project(k_matrix, celldraw.marker_corners_3d(q, spec.marker_mm))
                         for q in p] for p in poses])  # (n_frames, n_tiles, 4, 2), undistorted
    sides = np.linalg.norm(corners - np.roll(corners, -1, axis=2), axis=-1).max(axis=-1)
    _check_tiles_inside(scene, poses, tiles, k_matrix, size)

    background = celldraw.cell_background(size, seed=seed)
    gains = flicker_gains(n_frames, sim.flicker, np.random.default_rng([seed, 3]))
    distortion = cam.distortion_array

    def frame(k: int) -> np.ndarray:
        ideal = celldraw.render_cell_ideal(k_matrix, list(zip(tiles, poses[k], strict=True)),
                                           size=size, background=background,
                                           distortion=distortion)
        return expose(ideal * np.float32(gains[k]), blur=sim.blur, noise=sim.noise,
                      rng=_frame_rng(seed, k))

    pairs = np.arange(1, n_pairs + 1)
    tracks = pd.DataFrame({
        "frame": np.repeat(np.arange(n_frames), n_pairs),
        "t_s": np.repeat(t_s, n_pairs),
        "pair": np.tile(pairs, n_frames),
        "psi_deg": psi.ravel(),
        "size_px_a": sides[:, 0::2].ravel(),
        "size_px_b": sides[:, 1::2].ravel(),
    })
    truth = {
        "kind": "cell",
        **_common_truth(scene, seed, n_frames, duration),
        "cell": {"dictionary": spec.dictionary, "marker_mm": spec.marker_mm,
                 "tile_mm": tile_mm, "pairs": [list(p) for p in spec.pairs]},
        "camera": {"matrix": k_matrix, "distortion": distortion, "distance_mm": distance,
                   "tilt_deg": sim.tilt_deg, "azimuth_deg": sim.azimuth_deg,
                   "roll_deg": sim.roll_deg, "R_assembly": r_ca, "t_assembly_mm": t_ca,
                   "marker_px_max": float(sides.max()), "marker_px_min": float(sides.min())},
        "truss": {"pair": 1, "beta": sim.beta, "tau_s": sim.tau_s, "delta": sim.delta,
                  "A_deg": sim.A_deg, "B_deg": sim.B_deg, "u_down": u_down, "u_mid": u_mid},
        "events": [{"pair": int(j), "t_snap_s": (t_snap_bar * sim.tau_s if j == 1 else None),
                    "psi_start_deg": float(psi[0, j - 1]), "psi_end_deg": float(psi[-1, j - 1])}
                   for j in pairs],
        "warnings": warnings,
    }
    return Clip(n_frames, sim.fps, size, frame, truth, tracks, warnings)


def _check_tiles_inside(scene: Scene, poses, tiles, k_matrix, size) -> None:
    worst = np.concatenate([
        celldraw.project(k_matrix, celldraw.marker_corners_3d(q, tiles[i].side_mm))
        for p in (poses[0], poses[-1]) for i, q in enumerate(p)])
    if (worst[:, 0].min() < 0 or worst[:, 1].min() < 0 or worst[:, 0].max() > size[0] - 1
            or worst[:, 1].max() > size[1] - 1):
        raise SceneError(f"{scene.path}: simulate: the tiles leave the {size[0]} x {size[1]} "
                         "image (check marker_px or distance_mm, width and height)")
