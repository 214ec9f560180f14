"""Synthetic clips with ground truth: ``render(scene, out_dir)`` (DESIGN sections 3 and 4).

Writes the clip (named after the scene's ``video``, else after the scene file), ``truth.json``
(every parameter; per-cell or per-pair snap times from the continuous model; kink speed,
direction, origin and onset) and ``truth_tracks.csv`` in the tracks.csv layout
(strip ``frame,t_s,cell,strain`` plus the dot centres; cell ``frame,t_s,pair,psi_deg`` plus the
markers' sizes in px). Every file is written atomically.

The drawing functions with plain arguments live in :mod:`slowkinks.render.strip`
(:func:`~slowkinks.render.strip.draw_strip_frame`) and :mod:`slowkinks.render.cell`
(:func:`~slowkinks.render.cell.draw_cell_frame`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from slowkinks.errors import InputError
from slowkinks.io import atomic_path
from slowkinks.render.clips import Clip, prepare
from slowkinks.render.truth import write_truth
from slowkinks.render.video import EXTENSIONS, open_writer
from slowkinks.scene import CODECS, Scene, SceneError

__all__ = ["Clip", "RenderResult", "prepare", "render", "video_name"]

_ALLOWED_SUFFIXES = {"ffv1": (".mkv", ".avi"), "mjpg": (".avi",), "mp4v": (".mp4", ".mov"),
                     "h264": (".mp4", ".mov", ".mkv")}


@dataclass(frozen=True)
class RenderResult:
    """What :func:`render` wrote."""

    video: Path
    truth_json: Path
    truth_tracks: Path
    n_frames: int
    fps: float
    codec: str
    warnings: tuple[str, ...]


def video_name(scene: Scene, codec: str) -> str:
    """File name of the rendered clip: the scene's ``video`` name when its extension suits
    ``codec``, else its stem (or the scene file's) with the codec's extension."""
    stem = scene.video.stem if scene.video is not None else scene.path.stem
    if scene.video is not None and scene.video.suffix.lower() in _ALLOWED_SUFFIXES[codec]:
        return scene.video.name
    return stem + EXTENSIONS[codec]


def render(scene: Scene, out_dir: str | os.PathLike, *, seed: int | None = None,
           progress: bool = True, codec: str | None = None, crf: int | None = None) -> RenderResult:
    """Render ``scene`` into ``out_dir``: the clip, ``truth.json`` and ``truth_tracks.csv``.

    seed: None uses the scene's ``simulate.seed``; codec: None uses ``simulate.codec`` (one of
    "ffv1", "mjpg", "mp4v", "h264"); crf: H.264 quality, None uses ``simulate.crf``; progress:
    a tqdm bar over frames. Raises :class:`~slowkinks.scene.SceneError` for a scene that cannot
    be drawn and :class:`~slowkinks.render.video.VideoWriteError` when the codec is unavailable.
    """
    codec = scene.simulate.codec if codec is None else codec
    crf = scene.simulate.crf if crf is None else int(crf)
    if codec not in CODECS:
        raise SceneError(f"{scene.path}: simulate.codec: must be one of "
                         f"{', '.join(CODECS)}, got {codec!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise InputError(f"render: the seed must be an integer >= 0, got {seed!r}")
    clip = prepare(scene, seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    video = out_dir / video_name(scene, codec)
    with atomic_path(video) as tmp, open_writer(tmp, codec, clip.fps, clip.size, crf=crf) as write:
        for k in tqdm(range(clip.n_frames), desc=f"render {video.name}", unit="frame",
                      disable=not progress, leave=False):
            write(clip.frame(k))
    truth = {**clip.truth, "video": video.name, "codec": codec}
    if codec == "h264":
        truth["crf"] = crf
    json_path, csv_path = write_truth(out_dir, truth, clip.tracks)
    return RenderResult(video, json_path, csv_path, clip.n_frames, clip.fps, codec,
                        tuple(clip.warnings))
