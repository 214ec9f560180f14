"""Video writers: FFV1, MJPG and mp4v through OpenCV, H.264 through imageio-ffmpeg (libx264).

Every writer takes grey uint8 frames (height, width) and writes them at a constant frame rate.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from slowkinks.errors import InputError

EXTENSIONS = {"ffv1": ".mkv", "mjpg": ".avi", "mp4v": ".mp4", "h264": ".mp4"}
"""The container each codec is written in."""

_FOURCC = {"ffv1": "FFV1", "mjpg": "MJPG", "mp4v": "mp4v"}


class VideoWriteError(InputError):
    """A clip could not be written (codec unavailable, H.264 without imageio-ffmpeg)."""


@contextlib.contextmanager
def open_writer(path: str | os.PathLike, codec: str, fps: float, size: tuple[int, int], *,
                crf: int = 23) -> Iterator[Callable[[np.ndarray], None]]:
    """Yield ``write(frame)`` for grey uint8 frames of ``size = (width, height)``.

    ``codec`` is one of :data:`EXTENSIONS`; ``crf`` is the H.264 constant rate factor (lower is
    better quality, 23 is libx264's default). The file is complete when the block exits.
    """
    path = Path(path)
    width, height = size
    if codec == "h264":
        try:
            import imageio_ffmpeg
        except ImportError:
            raise VideoWriteError(
                f"{path}: codec h264 needs imageio-ffmpeg (pip install 'slowkinks[h264]')"
            ) from None
        if width % 2 or height % 2:
            raise VideoWriteError(f"{path}: H.264 needs an even width and height, got "
                                  f"{width} x {height}")
        gen = imageio_ffmpeg.write_frames(
            str(path), (width, height), fps=fps, codec="libx264", pix_fmt_in="gray",
            pix_fmt_out="yuv420p", quality=None, macro_block_size=1,
            output_params=["-crf", str(int(crf)), "-preset", "medium"],
            ffmpeg_log_level="error",
        )
        gen.send(None)

        def write(frame: np.ndarray) -> None:
            gen.send(np.ascontiguousarray(frame, dtype=np.uint8))

        try:
            yield write
        finally:
            gen.close()
        return
    if codec not in _FOURCC:
        raise VideoWriteError(f"{path}: unknown codec {codec!r} (one of {', '.join(EXTENSIONS)})")
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*_FOURCC[codec]), float(fps),
                             (width, height), True)
    if not writer.isOpened():
        raise VideoWriteError(f"{path}: OpenCV cannot write codec {codec} here")

    def write(frame: np.ndarray) -> None:
        writer.write(cv2.cvtColor(np.ascontiguousarray(frame, dtype=np.uint8),
                                  cv2.COLOR_GRAY2BGR))

    try:
        yield write
    finally:
        writer.release()
