"""Frame sources: video files, folders of images and numpy arrays behind one iterator.

Every source yields :class:`Frame` objects numbered from 0 with a time ``t_s`` in seconds
(DESIGN section 4): for a video the frame's presentation timestamp from the container, the first
frame at 0; ``index / fps`` when the caller gives ``fps``; NaN for images and arrays without
``fps`` (they carry no clock).

Video timestamps. OpenCV's ``CAP_PROP_POS_MSEC`` is a property of the decoder's position, not of
the frame, and differs between OpenCV builds and containers (older builds repeat the first
frame's stamp; seeks land on a nearby key frame, not on the requested one). So the container's
timestamps are read once, from the demuxer alone (OpenCV's raw-packet mode, no decoding), sorted
into presentation order; each decoded frame is then matched to that list by its reported stamp,
which only has to be near the right one. The same matching numbers the frames that fail to
decode (``FrameSource.skipped``) and makes seeks exact.

Grey passes (``iter_range(grey=True)``). OpenCV converts every decoded frame to BGR, which
costs a fifth to a third of decoding H.264. Without that conversion it hands out a frame's
first plane, for 8-bit YUV the luma: its levels are an affine map of cv2's grey of the BGR
frame, fitted on the first frame and trusted only where it reproduces it (``_luma_map``).
"""

from __future__ import annotations

import copy
import math
import os
import re
import struct
import sys
import threading
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ["Frame", "FrameSource", "FrameSourceError", "open_frames", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")


class FrameSourceError(ValueError):
    """A missing or unreadable frame source; the message names the file or folder."""


@dataclass(frozen=True)
class Frame:
    """One frame: ``index`` from 0, ``t_s`` in seconds, ``image`` BGR (h, w, 3) or grey (h, w)
    uint8. ``levels``: None, or (gain, offset) when ``image`` is a video's luma plane as
    decoded (``FrameSource.iter_range(luma=True)``) and ``gain * image + offset`` (saturated)
    its grey levels."""

    index: int
    t_s: float
    image: np.ndarray
    levels: tuple[float, float] | None = None

    def grey(self) -> np.ndarray:
        """The grey levels (h, w) uint8 of the image (cv2's BGR-to-grey for colour)."""
        if self.levels is not None:
            return _grey_of_luma(self.image, self.levels)
        return _grey(self.image)


def _natural_key(name: str) -> list:
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def _progress(iterable, *, total: int | None, enabled: bool, desc: str):
    """Wrap ``iterable`` in tqdm when asked for and stderr is a terminal."""
    if not (enabled and sys.stderr.isatty()):
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit="frame", leave=False)


class FrameSource:
    """Iterable over the frames of one source; iterate as often as you like.

    ``len()`` is the number of frames in the source (decodable or not), ``skipped`` the numbers
    of the frames that failed to decode in the latest iteration, ``fps`` the nominal rate (the
    caller's, else the container's, else None), ``times_s`` the time of every frame (n,),
    ``keyframes`` (n,) bool: the frame is coded on its own (an intra frame of a video; every
    image or array frame); ``capture_fps`` the rate a phone filmed at where the file's
    metadata records one (Android's slow motion: filmed at 240 fps, stamped at 30), else
    None: the times stay the container's; ``rotation_deg`` (0, 90, 180 or 270) the turn a
    video's display matrix asks for (a phone held upright), which its frames come with
    already: clockwise, so 270 turns the stored frames a quarter counter-clockwise. A video's
    other frames are predicted from earlier
    ones, and lossy codecs leave slow motion behind in them (fitting.compression measures
    that lag).
    """

    def __init__(self, name: str, n_frames: int, times_s: np.ndarray, fps: float | None,
                 progress: bool, keyframes: np.ndarray | None = None):
        self.name = name
        self.fps = fps
        self.times_s = times_s
        self.keyframes = (np.ones(n_frames, dtype=bool) if keyframes is None
                          else np.asarray(keyframes, dtype=bool))
        self.skipped: list[int] = []
        self.capture_fps: float | None = None  # see the class docstring
        self.rotation_deg = 0  # see the class docstring
        self._n = n_frames
        self._progress = progress
        self._read_ahead = False
        self._first = 0  # iterations begin here (see starting_at)

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[Frame]:
        return self.iter_range()

    def iter_range(self, start: int = 0, stop: int | None = None, *, grey: bool = False,
                   luma: bool = False) -> Iterator[Frame]:
        """Frames ``start <= index < stop`` (all to the end when ``stop`` is None).

        grey: yield grey (h, w) images, cv2's BGR-to-grey levels. A video whose luma plane
        maps onto those levels (an affine map, measured on its first frame) then decodes that
        plane alone, skipping the colour conversion (a fifth to a third of the decode's time):
        the levels agree within a fraction of a grey level on average, a few levels at most
        where the colour conversion clips saturated colours. luma (with grey): such a video's
        frames come as the luma plane itself with ``Frame.levels`` set, for a caller that maps
        only the pixels it uses (mapping a whole 1080p frame costs most of what the colour
        conversion would); ``Frame.grey()`` maps all of it.
        """
        stop = self._n if stop is None else min(stop, self._n)
        start = max(self._first, start)
        self.skipped = []
        frames = self._frames(start, stop, grey, grey and luma)
        if self._read_ahead:
            frames = _read_ahead(frames)
        seen = start
        try:
            for frame in _progress(frames, total=stop - start, enabled=self._progress,
                                   desc=Path(self.name).name):
                self.skipped.extend(range(seen, frame.index))
                seen = frame.index + 1
                yield frame
        finally:
            frames.close()  # (as in read)
        self.skipped.extend(range(seen, stop))

    def starting_at(self, first: int) -> FrameSource:
        """A view of this source whose iterations begin at frame ``first``; frame numbers,
        times and ``len()`` stay this source's (a clip whose opening frames cannot be
        tracked: a hand over the strip while the rig is set up)."""
        view = copy.copy(self)
        view.skipped = []
        view._first = max(0, int(first))
        return view

    def read(self, index: int) -> Frame:
        """The one frame ``index``; FrameSourceError when it is out of range or undecodable."""
        if not 0 <= index < self._n:
            raise FrameSourceError(f"{self.name}: frame {index} out of range 0..{self._n - 1}")
        # closed here, not when collected: a Ctrl-C landing while the capture is released
        # would be lost there ("Exception ignored in generator") and the run would go on
        frames = self._frames(index, index + 1)
        try:
            for frame in frames:
                return frame
        finally:
            frames.close()
        raise FrameSourceError(f"{self.name}: frame {index} could not be decoded")

    def _frames(self, start: int, stop: int, grey: bool = False, luma: bool = False
                ) -> Iterator[Frame]:
        raise NotImplementedError


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


class _ArrayFrames(FrameSource):
    def __init__(self, array: np.ndarray, fps: float | None, progress: bool):
        if array.dtype != np.uint8:
            raise FrameSourceError(f"array of frames: dtype must be uint8, got {array.dtype}")
        if array.ndim not in (3, 4) or (array.ndim == 4 and array.shape[3] != 3):
            raise FrameSourceError(
                f"array of frames: shape must be (n, h, w) or (n, h, w, 3), got {array.shape}")
        if len(array) == 0:
            raise FrameSourceError("array of frames: no frames")
        n = len(array)
        super().__init__("array", n, _clock(n, fps), fps, progress)
        self._array = array

    def _frames(self, start: int, stop: int, grey: bool = False, luma: bool = False
                ) -> Iterator[Frame]:
        for i in range(start, stop):
            image = self._array[i]
            yield Frame(i, float(self.times_s[i]), _grey(image) if grey else image)


class _ImageFrames(FrameSource):
    def __init__(self, name: str, files: list[Path | None], fps: float | None,
                 progress: bool):
        super().__init__(name, len(files), _clock(len(files), fps), fps, progress)
        self.files = files
        self._gain: float | None = None  # 8-bit levels per stored level, from the first image
        self._probed = False  # image 0 read (it sets the gain of a high-depth sequence)

    def _read(self, i: int) -> np.ndarray | None:
        """Image i as 8-bit grey or BGR (None when unreadable or missing from a numbered
        sequence).

        Scientific cameras store 10- to 14-bit samples in 16-bit (or float) files, often in the
        low bits: OpenCV's own 16-to-8-bit conversion (a shift by 8 bits) would leave such a
        frame a handful of grey levels (a 12-bit camera's 0..4095 as 0..15). One gain for the
        whole sequence, so that the levels of every frame compare, set by the first such image
        read (the sequence's first: a seek reads it first): full scale at its bit depth (the
        smallest power of two above its largest sample), or 1.0 for float images in [0, 1]."""
        file = self.files[i]
        image = (None if file is None
                 else cv2.imread(str(file), cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH))
        self._probed |= i == 0
        if image is None:
            return None
        if image.dtype != np.uint8:
            if self._gain is None:
                top = float(np.max(image))
                if np.issubdtype(image.dtype, np.integer):
                    full = 2.0 ** max(8, math.ceil(math.log2(top + 1.0))) - 1.0
                else:
                    full = 1.0 if top <= 1.0 else top
                self._gain = 255.0 / full
            image = cv2.convertScaleAbs(image, alpha=self._gain)
        if image.ndim == 3 and image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        return image

    def _frames(self, start: int, stop: int, grey: bool = False, luma: bool = False
                ) -> Iterator[Frame]:
        if not self._probed and start > 0:
            self._read(0)  # the sequence's gain comes from its first image
        for i in range(start, stop):
            image = self._read(i)
            if image is not None:
                yield Frame(i, float(self.times_s[i]), _grey(image) if grey else image)


_INTRA_ONLY = {"ffv1", "mjpg", "hfyu", "ffvh", "utvd", "png "}
_RAW_MJPEG = (".mjpeg", ".mjpg")  # a bare MJPEG stream: no container, no clock


class _VideoFrames(FrameSource):
    def __init__(self, path: Path, fps: float | None, progress: bool):
        pts_ms, keyframes = _packets(path)
        if pts_ms.size == 0:
            raise FrameSourceError(f"{path}: no video frames could be read")
        # a raw elementary stream (a Raspberry Pi camera's .h264 or .mjpeg) has no clock: an
        # H.264 or HEVC one stamps every packet at 0 ms, a raw MJPEG one gets FFmpeg's guess
        # of 25 fps. Its frames come in order, numbered by count, without a clock unless the
        # caller gives fps
        unstamped = bool(pts_ms.size > 1 and np.ptp(pts_ms) == 0)
        self._clockless = unstamped or path.suffix.lower() in _RAW_MJPEG
        if unstamped:
            pts_ms = np.arange(pts_ms.size, dtype=float)
        moov = _mp4_moov(path)
        if not unstamped and not self._clockless:
            pts_ms, keyframes = _shown_packets(path, pts_ms, keyframes, _hidden_video_s(moov))
        self._pts_ms = pts_ms
        cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        container_fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
        fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)) if cap.isOpened() else 0
        rotation = int(cap.get(cv2.CAP_PROP_ORIENTATION_META)) % 360 if cap.isOpened() else 0
        cap.release()
        if fourcc.to_bytes(4, "little").decode("latin-1").lower() in _INTRA_ONLY:
            # these code every frame on its own; their "keyframes" only reset entropy contexts
            keyframes = np.ones_like(keyframes)
        n = pts_ms.size
        if fps is not None or self._clockless:
            times = _clock(n, fps)
        else:
            times = (pts_ms - pts_ms[0]) / 1000.0
        nominal = fps if fps is not None or self._clockless else (
            container_fps if container_fps > 0 else None)
        super().__init__(str(path), n, times, nominal, progress, keyframes)
        self.capture_fps = _capture_fps(moov)
        self.rotation_deg = rotation if rotation in (90, 180, 270) else 0
        # decoding releases the GIL: decode the next frames while the caller works on this one
        self._read_ahead = True
        self._luma: tuple | None = None  # ((gain, offset) of the luma map, or None) once measured
        # a reported stamp identifies a frame when it is nearer to it than to its neighbours
        gaps = np.diff(pts_ms)
        half = np.full(n, np.inf)
        if n > 1:
            half[:-1] = gaps / 2
            half[1:] = np.minimum(half[1:], gaps / 2)
        self._tol_ms = np.maximum(half, 0.5)

    def _match(self, msec: float, after: int) -> int:
        """Frame number of a decoded frame whose decoder reports ``msec``; ``after`` + 1 when
        the stamp identifies no frame beyond ``after`` (an unreliable stamp)."""
        j = int(np.searchsorted(self._pts_ms, msec))
        for k in (j - 1, j):
            if after < k < self._n and abs(self._pts_ms[k] - msec) <= self._tol_ms[k]:
                return k
        return after + 1

    def _open(self, luma: bool = False) -> cv2.VideoCapture:
        """A capture from the start; ``luma``: one that returns the decoded luma plane (with
        OpenCV's decoder threads: fewer made the tracker's share of a loaded 2-core machine
        smaller, 0.56 of the plain decode's rate against 0.82)."""
        with _quiet_opencv():  # OpenCV warns on every raw open that it is untested
            cap = cv2.VideoCapture(str(self.name), cv2.CAP_FFMPEG,
                                   [cv2.CAP_PROP_CONVERT_RGB, 0] if luma else [])
        if not cap.isOpened():
            raise FrameSourceError(f"{self.name}: cannot be opened as a video")
        return cap

    def _switch_to_luma(self, cap: cv2.VideoCapture, k: int, bgr: np.ndarray
                        ) -> tuple[cv2.VideoCapture, tuple[float, float] | None]:
        """After frame ``k`` (its BGR image ``bgr``) of a grey pass from the start: a capture
        of the luma plane positioned after frame k and its map to grey levels when the luma
        plane gives cv2's grey of ``bgr`` (``_luma_map``), else ``cap`` and None. The answer
        is kept for later passes."""
        luma = self._open(luma=True)
        last, y = -1, None
        while last < k:
            ok, y = _read(luma, True)
            if not ok:
                break
            last = self._match(luma.get(cv2.CAP_PROP_POS_MSEC), last)
        gain_offset = _luma_map(bgr, y) if last == k else None
        self._luma = (gain_offset,)
        if gain_offset is None:
            luma.release()
            return cap, None
        cap.release()
        return luma, gain_offset

    def _seek(self, start: int, luma: bool = False
              ) -> tuple[cv2.VideoCapture, int, np.ndarray | None]:
        """A capture positioned at or before ``start``, the last frame number it read (-1 when
        none) and, if that is ``start``, its image."""
        cap = self._open(luma)
        target = 0 if self._clockless else start  # (no stamps to seek to: read from the start)
        while target > 0:
            cap.set(cv2.CAP_PROP_POS_MSEC, float(self._pts_ms[target]))
            ok, image = _read(cap, luma)
            if ok:
                k = self._match(cap.get(cv2.CAP_PROP_POS_MSEC), -1)
                if k <= start:
                    return cap, k, image if k == start else None
            # landed past the frame (or on nothing): seek further back
            target = max(0, target - max(1, start - target + 1) * 2)
        # seeking towards the start is unreliable in some containers (MPEG-TS): reopen
        cap.release()
        return self._open(luma), -1, None

    def _frames(self, start: int, stop: int, grey: bool = False, luma: bool = False
                ) -> Iterator[Frame]:
        # grey: the luma plane when an earlier pass found that it gives the grey levels; the
        # first grey pass from the start decodes colour and tries the luma plane on its first
        # frame (the read-ahead thread does that while the caller works on the frame)
        measure = grey and self._luma is None and start == 0
        gain_offset = self._luma[0] if grey and self._luma is not None else None

        def frame(k: int, image: np.ndarray) -> Frame:
            t = float(self.times_s[k])
            if gain_offset is None:
                return Frame(k, t, _grey(image) if grey else image)
            if luma:
                return Frame(k, t, image, gain_offset)
            return Frame(k, t, _grey_of_luma(image, gain_offset))

        cap, last, image = (self._seek(start, gain_offset is not None) if start > 0
                            else (self._open(gain_offset is not None), -1, None))
        try:
            if image is not None:
                yield frame(last, image)
            # a failed read consumes one frame; the end is near when reads fail past the count
            failures = 0
            while last < stop - 1 and failures <= self._n - last:
                ok, image = _read(cap, gain_offset is not None)
                if not ok:
                    failures += 1
                    continue
                failures = 0
                k = self._match(cap.get(cv2.CAP_PROP_POS_MSEC), last)
                if k >= self._n:
                    break
                last = k
                if start <= k < stop:
                    yield frame(k, image)
                    if measure:
                        measure = False
                        cap, gain_offset = self._switch_to_luma(cap, k, image)
        finally:
            cap.release()


@contextmanager
def _quiet_opencv():
    """OpenCV's log at errors only, for the duration."""
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        log.setLogLevel(level)


def _read(cap: cv2.VideoCapture, luma: bool) -> tuple[bool, np.ndarray | None]:
    """``cap.read()``; for a luma capture with OpenCV's log quiet: it warns of the unknown
    format until a warning gets through."""
    if not luma:
        return cap.read()
    with _quiet_opencv():
        return cap.read()


def _grey_of_luma(y: np.ndarray, gain_offset: tuple[float, float]) -> np.ndarray:
    """The grey levels (h, w) uint8 of a luma plane: saturate(round(gain y + offset)) (cv2's
    addWeighted, at a third of the time of a look-up table)."""
    gain, offset = gain_offset
    return cv2.addWeighted(y, gain, y, 0.0, offset)


def _luma_map(bgr: np.ndarray, y: np.ndarray | None) -> tuple[float, float] | None:
    """The affine map (gain, offset) from the levels of ``y``, a frame's first plane as OpenCV
    hands it out without colour conversion, to cv2's grey of the same frame decoded to BGR
    (``bgr``), or None when that plane does not give those levels.

    For 8-bit YUV (4:2:0, 4:2:2, 4:4:4, NV12, limited or full range) and grey streams the first
    plane is the luma, an affine map of the grey levels (limited range: 255/219 (Y - 16), plus
    the colour conversion's own rounding); for anything else (10-bit, packed RGB) it is not.
    So the map is fitted on the frame and kept only when it reproduces the grey levels there:
    within half a level on average and two at the 99.9th percentile. A frame too flat to fit
    (a spread of less than 32 levels) keeps the colour decode.
    """
    if y is None or bgr.ndim != 3 or y.dtype != np.uint8 or y.shape != bgr.shape[:2]:
        return None
    g = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)[::4, ::4]
    y = np.ascontiguousarray(y[::4, ::4])
    use = (g > 0) & (g < 255)  # clipped levels say nothing of the map
    if use.sum() < 100:
        return None
    lo, hi = np.percentile(y[use], [1, 99])
    if hi - lo < 32:
        return None
    gain, offset = np.polyfit(y[use].astype(np.float64), g[use].astype(np.float64), 1)
    if not 0.95 <= gain <= 1.25:  # full range 1, limited 255/219
        return None
    err = np.abs(_grey_of_luma(y, (gain, offset)).astype(np.float64) - g)
    if err.mean() > 0.5 or np.percentile(err, 99.9) > 2.0:
        return None
    return float(gain), float(offset)


_DONE = object()


def _read_ahead(frames: Iterator[Frame], budget_bytes: int = 128 << 20, depth: int = 64
                ) -> Iterator[Frame]:
    """Run ``frames`` in a thread, ahead of the consumer by up to ``depth`` frames and
    ``budget_bytes`` of images (at least one frame): 64 luma planes of 1080p, 20 colour
    frames. A consumer's slow frame (a tracker's full search of the first) then overlaps the
    decoding of the next ones instead of stalling it."""
    items: deque = deque()
    held = [0]  # bytes of the frames in ``items``
    cond = threading.Condition()
    stop = threading.Event()

    def produce() -> None:
        end: object = _DONE
        try:
            for frame in frames:
                size = frame.image.nbytes
                with cond:
                    while items and not stop.is_set() and (
                            len(items) >= depth or held[0] + size > budget_bytes):
                        cond.wait()
                    if stop.is_set():
                        break
                    items.append(frame)
                    held[0] += size
                    cond.notify_all()
        except BaseException as exc:  # handed to the consumer, raised there
            end = exc
        finally:
            frames.close()
        with cond:
            items.append(end)
            cond.notify_all()

    worker = threading.Thread(target=produce, name="frame-reader", daemon=True)
    worker.start()
    try:
        while True:
            with cond:
                while not items:
                    cond.wait()
                item = items.popleft()
                if isinstance(item, Frame):
                    held[0] -= item.image.nbytes
                cond.notify_all()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        with cond:
            stop.set()
            cond.notify_all()
        worker.join()


def _packets(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Presentation times (ms, sorted) of every video packet and whether each is a keyframe,
    read by demuxing alone (no decoding)."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_FORMAT, -1])
    if not cap.isOpened():
        raise FrameSourceError(f"{path}: cannot be opened as a video")
    try:
        stamps, key = [], []
        while cap.grab():
            stamps.append(cap.get(cv2.CAP_PROP_POS_MSEC))
            key.append(cap.get(cv2.CAP_PROP_LRF_HAS_KEY_FRAME) > 0)
    finally:
        cap.release()
    stamps_ms, first = np.unique(np.asarray(stamps, dtype=float), return_index=True)
    if stamps_ms.size == 1 and len(stamps) > 1:  # a stream without stamps: every packet
        return np.asarray(stamps, dtype=float), np.asarray(key, dtype=bool)
    return stamps_ms, np.asarray(key, dtype=bool)[first]


_NUMBERED = re.compile(r"^(.*?)(\d+)(\D*)$")


def _numbered_slots(files: list[Path]) -> list[Path | None]:
    """The images of a numbered sequence in the slots of their numbers, None where a number
    is missing (a frame the camera dropped: it is then a frame that fails to read, reported by
    number, and the later frames keep their times), or ``files`` as they are.

    Numbered: every name is one prefix, a number and one suffix, the numbers distinct; the
    slot is (number - first) / step, step the numbers' greatest common step (a camera that
    saves every other frame has step 2). A sequence with more missing numbers than images is
    taken as not counting frames (time stamps, take numbers): its images follow one another.
    """
    parts = [_NUMBERED.match(p.name) for p in files]
    if len(files) < 2 or not all(parts) or len({(m[1], m[3]) for m in parts}) != 1:
        return list(files)
    numbers = np.array([int(m[2]) for m in parts])
    steps = np.diff(numbers)
    if np.any(steps <= 0):
        return list(files)
    step = int(np.gcd.reduce(steps))
    slots = (numbers - numbers[0]) // step
    if slots[-1] + 1 > 2 * len(files):
        return list(files)
    out: list[Path | None] = [None] * int(slots[-1] + 1)
    for slot, p in zip(slots, files, strict=True):
        out[slot] = p
    return out


def _mp4_boxes(buf: bytes, start: int = 0, end: int | None = None) -> Iterator[tuple]:
    """(type, payload start, box end) of the ISO-BMFF boxes in ``buf[start:end]``."""
    end = len(buf) if end is None else end
    while start + 8 <= end:
        size, kind = struct.unpack(">I4s", buf[start:start + 8])
        head = 8
        if size == 1:
            size, head = struct.unpack(">Q", buf[start + 8:start + 16])[0], 16
        elif size == 0:
            size = end - start
        if size < head:
            return
        yield kind, start + head, start + size
        start += size


def _mp4_moov(path: Path) -> bytes | None:
    """The ``moov`` box of an MP4/MOV file (None for other files or when it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(12)
            if head[4:8] not in (b"ftyp", b"moov", b"mdat", b"wide", b"free", b"skip", b"pnot"):
                return None
            fh.seek(0)
            while True:  # the top-level boxes (moov often after a large mdat)
                top = fh.read(16)
                if len(top) < 8:
                    return None
                size, kind = struct.unpack(">I4s", top[:8])
                if size == 1:
                    size = struct.unpack(">Q", top[8:16])[0]
                if size < 8:
                    return None
                if kind == b"moov":
                    fh.seek(-len(top), os.SEEK_CUR)
                    return fh.read(size)
                fh.seek(size - len(top), os.SEEK_CUR)
    except OSError:
        return None


def _hidden_video_s(moov: bytes | None) -> float:
    """Seconds of an MP4/MOV video track (its ``moov`` box; None for other files: 0.0) that
    its edit list keeps off screen: a clip cut without re-encoding (``ffmpeg -ss ... -c
    copy``, a phone's trim) keeps the packets from the keyframe before the cut, and the
    decoder drops those frames."""
    if moov is None:
        return 0.0
    _, start, end = next(_mp4_boxes(moov), (None, 8, len(moov)))
    movie_scale, hidden = None, 0.0
    for kind, a, b in _mp4_boxes(moov, start, end):
        if kind == b"mvhd":
            movie_scale = struct.unpack(">I", moov[a + (20 if moov[a] else 12):][:4])[0]
        elif kind == b"trak" and movie_scale:
            hidden = max(hidden, _track_hidden_s(moov, a, b, movie_scale))
    return hidden


# the metadata key of the frame rate a phone filmed at, where it differs from the playback
# rate of the file's timestamps (Android's slow-motion clips: filmed at 120 or 240 fps, stamped
# at 30 fps)
_CAPTURE_FPS_KEYS = (b"com.android.capture.fps",)


def _capture_fps(moov: bytes | None) -> float | None:
    """The capture frame rate that an MP4/MOV's metadata (``moov/meta`` or ``moov/udta/meta``:
    ``keys`` and ``ilst``, as Android and ``ffmpeg -movflags use_metadata_tags`` write them)
    records, or None."""
    if moov is None:
        return None
    _, start, end = next(_mp4_boxes(moov), (None, 8, len(moov)))
    metas = []
    for kind, a, b in _mp4_boxes(moov, start, end):
        if kind == b"meta":
            metas.append((a, b))
        elif kind == b"udta":
            metas.extend((c, d) for sub, c, d in _mp4_boxes(moov, a, b) if sub == b"meta")
    for a, b in metas:
        if moov[a + 4:a + 8] != b"hdlr":  # an ISO full box: version and flags first
            a += 4
        boxes = {kind: (c, d) for kind, c, d in _mp4_boxes(moov, a, b)}
        if b"keys" not in boxes or b"ilst" not in boxes:
            continue
        c, d = boxes[b"keys"]
        names, at = [], c + 8  # (version, flags, entry count)
        while at + 8 <= d:
            size = struct.unpack(">I", moov[at:at + 4])[0]
            if size < 8:
                break
            names.append(moov[at + 8:at + size])
            at += size
        c, d = boxes[b"ilst"]
        for kind, e, f in _mp4_boxes(moov, c, d):
            index = struct.unpack(">I", kind)[0] - 1
            if not 0 <= index < len(names) or names[index] not in _CAPTURE_FPS_KEYS:
                continue
            for sub, g, h in _mp4_boxes(moov, e, f):
                if sub != b"data" or h - g < 8:
                    continue
                kind_code, value = int.from_bytes(moov[g + 1:g + 4], "big"), moov[g + 8:h]
                try:
                    fps = {1: lambda v: float(v.decode("utf-8")),
                           23: lambda v: struct.unpack(">f", v)[0],
                           24: lambda v: struct.unpack(">d", v)[0]}[kind_code](value)
                except (KeyError, ValueError, UnicodeDecodeError, struct.error):
                    continue
                if math.isfinite(fps) and fps > 0:
                    return float(fps)
    return None


def _track_hidden_s(moov: bytes, a: int, b: int, movie_scale: int) -> float:
    """Seconds of a video ``trak`` box (``moov[a:b]``) outside its edit list (0.0 for other
    tracks or without an edit list)."""
    shown = media = None
    handler = b""
    for kind, c, d in _mp4_boxes(moov, a, b):
        if kind == b"edts":
            for sub, e, _ in _mp4_boxes(moov, c, d):
                if sub == b"elst":
                    version, count = moov[e], struct.unpack(">I", moov[e + 4:e + 8])[0]
                    fmt = ">Qq" if version else ">Ii"
                    step = 20 if version else 12
                    entries = [struct.unpack(fmt, moov[e + 8 + i * step:][:struct.calcsize(fmt)])
                               for i in range(count)]
                    shown = sum(dur for dur, media_time in entries if media_time >= 0)
        elif kind == b"mdia":
            for sub, e, _ in _mp4_boxes(moov, c, d):
                if sub == b"mdhd":
                    fmt = ">IQ" if moov[e] else ">II"
                    scale, duration = struct.unpack(fmt, moov[e + (20 if moov[e] else 12):]
                                                    [:struct.calcsize(fmt)])
                    media = duration / scale if scale else None
                elif sub == b"hdlr":
                    handler = moov[e + 8:e + 12]
    if handler != b"vide" or shown is None or media is None:
        return 0.0
    return max(0.0, media - shown / movie_scale)


def _shown_packets(path: Path, pts_ms: np.ndarray, keyframes: np.ndarray, hidden_s: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The packets' stamps and keyframe flags without the frames an edit list hides.

    The demuxer alone lists every packet, the decoder shows only the edit, its first shown
    frame at 0 ms: counted from the packets, every frame after a cut at the start would take
    a hidden frame's keyframe flag (the codec-lag measurement then reads the jumps at the
    wrong frames) and the last ones would be reported as failing to decode. Where the edit
    list hides frames, the decoded clip's last stamp (one seek near the end) says how much was
    cut at the start."""
    interval = float(np.median(np.diff(pts_ms))) if pts_ms.size > 1 else 0.0
    if pts_ms.size < 2 or hidden_s * 1000.0 < interval / 2:
        return pts_ms, keyframes
    last = None
    back = interval
    while last is None and back < 4 * (pts_ms[-1] - pts_ms[0]) + interval:
        cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        cap.set(cv2.CAP_PROP_POS_MSEC, float(max(0.0, pts_ms[-1] - back)))
        while cap.read()[0]:
            last = cap.get(cv2.CAP_PROP_POS_MSEC)
        cap.release()
        back *= 2
    if last is None:
        return pts_ms, keyframes
    cut = pts_ms[-1] - last  # at the start; the decoded stamps are the packets' minus this
    keep = (pts_ms >= cut - interval / 2) & (pts_ms <= cut + last + interval / 2)
    if not keep.any():
        return pts_ms, keyframes
    shown = pts_ms[keep]
    return shown - shown[0], keyframes[keep]


def _clock(n: int, fps: float | None) -> np.ndarray:
    if fps is None:
        return np.full(n, np.nan)
    return np.arange(n) / float(fps)


def open_frames(source: str | os.PathLike | np.ndarray, *, fps: float | None = None,
                progress: bool = False) -> FrameSource:
    """Open a video file, a folder of images (PNG, TIFF, JPEG, natural order; hidden files
    left out; a numbered sequence by its numbers, a missing number a frame that fails to read)
    or an array.

    source: path of a video or an image, a folder, or a uint8 array (n, h, w) or (n, h, w, 3).
    fps: frames per second; when given ``t_s = index / fps`` instead of the container's times.
    progress: show a tqdm bar over the frames when stderr is a terminal.
    Raises FrameSourceError (a ValueError) naming the source when it is missing or unreadable.
    """
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise FrameSourceError(f"fps must be a positive number, got {fps!r}")
    if isinstance(source, np.ndarray):
        return _ArrayFrames(source, fps, progress)
    path = Path(source)
    if not path.exists():
        raise FrameSourceError(f"{path}: no such file or folder")
    if path.is_dir():
        # hidden files are not frames: a Mac writes "._name" beside each file it copies to a
        # foreign disk (its metadata, with the image's suffix)
        files = sorted((p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")
                        and p.suffix.lower() in IMAGE_SUFFIXES),
                       key=lambda p: _natural_key(p.name))
        if not files:
            raise FrameSourceError(
                f"{path}: folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        return _ImageFrames(str(path), _numbered_slots(files), fps, progress)
    if path.suffix.lower() in IMAGE_SUFFIXES:
        if cv2.imread(str(path), cv2.IMREAD_ANYCOLOR) is None:
            raise FrameSourceError(f"{path}: unreadable image")
        return _ImageFrames(str(path), [path], fps, progress)
    if not os.access(path, os.R_OK):
        raise FrameSourceError(f"{path}: not readable")
    return _VideoFrames(path, fps, progress)
