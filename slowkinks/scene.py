"""Scene files: what is in a video, and what ``slowkinks render`` draws.

A scene is a TOML file (DESIGN section 3) read with :mod:`tomllib` into frozen dataclasses.
Every key is validated; an unknown key, a wrong type or a value out of range raises
:class:`SceneError` with one line naming the file and the dotted key, e.g.
``scene.toml: strip.cells: must be an integer >= 2, got 1``.

Top level
---------
``kind``            "strip" (dark dots, lateral strain per cell) or "cell" (ArUco tiles, psi per
                    pair); required.
``video``           path of the clip, relative to the scene file; optional (a video given on the
                    command line wins). ``render`` writes its clip under this file name.
``fps``             frame rate that overrides the container's (``t_s = frame / fps``); optional.

``[strip]`` (required when kind = "strip", not allowed otherwise)
``cells``           number of snappy half unit cells, integer >= 2; required.
``pitch_mm``        distance between neighbouring cells along the strip, > 0; required.
``snap_threshold``  |lateral strain| that counts as a snap, in (0, 1); default 0.06.
``reference_frame`` frame from which strain is measured, integer >= 0; default 0.

``[cell]`` (required when kind = "cell", not allowed otherwise)
``dictionary``      an OpenCV predefined ArUco dictionary name, e.g. "DICT_4X4_50"; required.
``marker_mm``       side of the marker's black square, > 0; required.
``pairs``           list of [id_a, id_b] marker-id pairs, each giving one psi; pair 1 is the
                    snappy half; ids distinct and inside the dictionary; default [[0, 1], [2, 3]].

``[camera]`` (required when kind = "cell", not allowed otherwise)
``matrix``          3x3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], fx, fy > 0; required.
``distortion``      OpenCV distortion coefficients k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]
                    (4, 5, 8, 12 or 14 numbers); default five zeros.
``roi_offset``      [x0, y0]: the clip is a region of interest of the calibrated sensor, its
                    top-left pixel at (x0, y0) of the sensor's frame (a machine-vision camera's
                    OffsetX, OffsetY), integers >= 0; ``matrix`` and ``distortion`` are then
                    the whole sensor's calibration, and the principal point is not checked
                    against the clip's frame. Default: the calibration is of the clip's frames.

``[simulate]`` (optional; every key has a physical default, so an empty or missing section
renders a sensible clip)

Common to both kinds:
``width``, ``height``  image size in px, even integers in 32..8192; default 960 x 540 for a
                    strip, and for a cell twice the camera's principal point rounded up (1920 x
                    1080 for cx, cy = 960, 540 or 959.5, 539.5).
``fps``             frame rate of the rendered clip, > 0; default the scene's ``fps``, else 10.
                    If both are given they must agree.
``duration_s``      clip length in s, > 0; default: until the model's last snap plus a tail
                    (strip: + max(10 %, 2 tau); cell: + max(30 %, 3 tau)).
``noise``           sensor noise, standard deviation in grey levels (0..255 scale), >= 0; default 2.
``blur``            Gaussian optical blur, standard deviation in px, >= 0; default 0.7.
``flicker``         relative RMS frame-to-frame brightness flicker, in [0, 0.5); default 0.01.
``codec``           "ffv1", "mjpg", "mp4v" or "h264" (H.264 through imageio-ffmpeg); default from
                    the ``video`` file's extension (.mkv ffv1, .avi mjpg, .mp4 mp4v), else "mp4v".
``crf``             H.264 constant rate factor, integer in 0..51 (lower is better quality and a
                    bigger file; 23 is libx264's default); default 23.
``seed``            integer seed of every random element (texture, noise, flicker); default 0.

Strip (kind = "strip"); the chain model of DESIGN section 2,
``strain_i(t) = g (U_i(t / tau) - U+)``:
``beta``            cubic coefficient of the reaction, in (0, 4/27); default 0.05.
``L``               coupling (its square multiplies the Laplacian), > 0; default 1.0.
``tau_s``           time scale tau in s, > 0; default 6.0 (a kink of about 1 mm/s at 13 mm pitch).
``h``               bias on the touched cells, >= 0; default 3.0.
``touched``         1-based touched cells, distinct, inside 1..cells; default [1].
``touch_s``         time of the touch in s, >= 0: the strip rests until then (a clip started
                    before the touch, as most are); default 0.
``g``               strain gain, non-zero; default 0.0137 (a strain jump of about -0.12 as the
                    cell snaps from the anti-symmetric to the symmetric mode).
                    The jump |g| (U+ - U-) must exceed ``strip.snap_threshold`` and stay below 0.9.
``dot_px``          dot diameter in px, >= 3; default 14.
``dot_gap_mm``      lateral separation of a cell's two dot centres in the reference state, > 0;
                    default 0.6 pitch_mm.
``plate_width_mm``  width of the kirigami plate, > 0; default 1.6 pitch_mm.
``px_per_mm``       image scale, > 0; default: the strip fills about 85 % of the image.
``rotation_deg``    angle of the strip axis in the image, counter-clockwise, in [-360, 360];
                    default 0 (horizontal).
``drift_px``        [dx, dy], total slow translation of the strip over the clip in px; default
                    [0, 0]. The strip plane stays parallel to the sensor, so strains are exact.

Cell (kind = "cell"); the 0D truss of DESIGN section 2, pair 1 follows
``psi(t) = A + B U(t / tau)`` with ``U(0) = Um - delta``, the other pairs hold a constant fold:
``beta``            cubic coefficient, in (0, 4/27); default 0.05.
``tau_s``           time scale tau in s, > 0; default 10.0 (a snap after about 100 s).
``delta``           initial offset past the unstable root, in (0, Um - U-); default 1e-3.
``A_deg``           offset of psi in degrees; default 13.0.
``B_deg``           gain of psi in degrees per unit U, non-zero; default 6.7 (psi from about +20
                    to -20 deg). psi must stay within +-80 deg between Um and U-.
``fold2_deg``       constant fold psi of every pair after the first, in (-80, 80); default -12.0.
``marker_px``       marker side in the image at the assembly's centre, > 0; sets the camera
                    distance as f * marker_mm / marker_px; default 100 (not with distance_mm).
``distance_mm``     camera-to-assembly distance along the optical axis, > 0; overrides marker_px.
``tilt_deg``        angle between the optical axis and the flat assembly's normal, in [0, 75];
                    default 20 (the accuracy bars are measured up to 40).
``azimuth_deg``     direction of the tilt axis in the assembly plane, in [-360, 360]; default 0
                    (tilted about the hinge direction).
``roll_deg``        rotation of the assembly about its normal, in [-360, 360]; default 0.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from slowkinks.errors import InputError

CODECS = ("ffv1", "mjpg", "mp4v", "h264")
_EXTENSION_CODEC = {".mkv": "ffv1", ".avi": "mjpg", ".mp4": "mp4v", ".mov": "mp4v"}
_BETA_MAX = 4.0 / 27.0
_REQUIRED = object()


class SceneError(InputError):
    """An invalid scene file; the message is one line naming the file and the dotted key."""


@dataclass(frozen=True)
class StripSpec:
    """The ``[strip]`` table: a strip of ``cells`` snappy half unit cells."""

    cells: int
    pitch_mm: float
    snap_threshold: float = 0.06
    reference_frame: int = 0


@dataclass(frozen=True)
class CellSpec:
    """The ``[cell]`` table: ArUco tiles in hinged pairs."""

    dictionary: str
    marker_mm: float
    pairs: tuple[tuple[int, int], ...] = ((0, 1), (2, 3))

    @property
    def dictionary_id(self) -> int:
        """The OpenCV constant of ``dictionary`` (e.g. ``cv2.aruco.DICT_4X4_50``)."""
        import cv2

        return int(getattr(cv2.aruco, self.dictionary))


@dataclass(frozen=True)
class CameraSpec:
    """The ``[camera]`` table: pinhole intrinsics in px and OpenCV distortion."""

    matrix: tuple[tuple[float, float, float], ...]
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    roi_offset: tuple[int, int] | None = None

    @property
    def matrix_array(self):
        """The camera matrix of the clip's frames as a (3, 3) float64 array: ``matrix`` with
        its principal point moved by ``roi_offset`` when the clip is a region of interest."""
        import numpy as np

        k = np.array(self.matrix, dtype=float)
        if self.roi_offset is not None:
            k[:2, 2] -= self.roi_offset
        return k

    @property
    def distortion_array(self):
        """The distortion coefficients as a (k,) float64 array."""
        import numpy as np

        return np.array(self.distortion, dtype=float)


@dataclass(frozen=True)
class Simulate:
    """``[simulate]`` keys common to both kinds (see the module docstring for units)."""

    width: int
    height: int
    fps: float = 10.0
    duration_s: float | None = None
    noise: float = 2.0
    blur: float = 0.7
    flicker: float = 0.01
    codec: str = "mp4v"
    crf: int = 23
    seed: int = 0


@dataclass(frozen=True)
class StripSimulate(Simulate):
    """``[simulate]`` for a strip: the chain model and the look of the strip."""

    beta: float = 0.05
    L: float = 1.0
    tau_s: float = 6.0
    h: float = 3.0
    touched: tuple[int, ...] = (1,)
    touch_s: float = 0.0
    g: float = 0.0137
    dot_px: float = 14.0
    dot_gap_mm: float = 7.8
    plate_width_mm: float = 20.8
    px_per_mm: float | None = None
    rotation_deg: float = 0.0
    drift_px: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class CellSimulate(Simulate):
    """``[simulate]`` for a unit cell: the truss model and the camera pose."""

    beta: float = 0.05
    tau_s: float = 10.0
    delta: float = 1e-3
    A_deg: float = 13.0
    B_deg: float = 6.7
    fold2_deg: float = -12.0
    marker_px: float | None = 100.0
    distance_mm: float | None = None
    tilt_deg: float = 20.0
    azimuth_deg: float = 0.0
    roll_deg: float = 0.0


@dataclass(frozen=True)
class Scene:
    """A validated scene file. ``video`` is absolute (resolved against the scene file)."""

    path: Path
    kind: str
    simulate: StripSimulate | CellSimulate
    video: Path | None = None
    fps: float | None = None
    strip: StripSpec | None = None
    cell: CellSpec | None = None
    camera: CameraSpec | None = None
    raw: dict = field(default_factory=dict, repr=False, compare=False)


# --- validation helpers ---------------------------------------------------------------------


def _type_name(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(value), type(value).__name__)


class _Table:
    """Reads one TOML table key by key and reports what is left over as unknown."""

    def __init__(self, file: str, prefix: str, table: Any):
        self.file = file
        self.prefix = prefix
        if not isinstance(table, dict):
            self.fail("", f"must be a table, got {_type_name(table)}")
        self.table = dict(table)

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def fail(self, name: str, message: str):
        where = self.key(name) if name else self.prefix
        raise SceneError(f"{self.file}: {where}: {message}")

    def has(self, name: str) -> bool:
        return name in self.table

    def take(self, name: str, default: Any) -> tuple[bool, Any]:
        """(present, value): pop ``name``, or give ``default`` (failing if it is required)."""
        if name not in self.table:
            if default is _REQUIRED:
                self.fail(name, "is required")
            return False, default
        return True, self.table.pop(name)

    def number(self, name: str, default: Any = _REQUIRED, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
               nonzero: bool = False) -> Any:
        present, value = self.take(name, default)
        if not present:
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(name, f"must be a number, got {_type_name(value)} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            self.fail(name, f"must be finite, got {value!r}")
        lo_ok = lo is None or (value > lo if lo_open else value >= lo)
        hi_ok = hi is None or (value < hi if hi_open else value <= hi)
        if not (lo_ok and hi_ok) or (nonzero and value == 0.0):
            self.fail(name, f"must be {_range_text(lo, hi, lo_open, hi_open, nonzero)}, "
                            f"got {value:g}")
        return value

    def integer(self, name: str, default: Any = _REQUIRED, *, lo: int | None = None,
                hi: int | None = None) -> Any:
        present, value = self.take(name, default)
        if not present:
            return value
        bounds = _int_range_text(lo, hi)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(name, f"must be an integer{bounds}, got {_type_name(value)} {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            self.fail(name, f"must be an integer{bounds}, got {value}")
        return value

    def string(self, name: str, default: Any = _REQUIRED, *,
               choices: tuple[str, ...] | None = None) -> Any:
        present, value = self.take(name, default)
        if not present:
            return value
        if not isinstance(value, str):
            self.fail(name, f"must be a string, got {_type_name(value)} {value!r}")
        if choices is not None and value not in choices:
            options = ", ".join(f'"{c}"' for c in choices)
            self.fail(name, f"must be one of {options}, got {value!r}")
        return value

    def array(self, name: str, default: Any = _REQUIRED) -> Any:
        present, value = self.take(name, default)
        if present and not isinstance(value, list):
            self.fail(name, f"must be an array, got {_type_name(value)} {value!r}")
        return value

    def sub(self, name: str, required: bool) -> _Table | None:
        if name not in self.table:
            if required:
                self.fail(name, "is required")
            return None
        return _Table(self.file, self.key(name), self.table.pop(name))

    def finish(self) -> None:
        if self.table:
            name = next(iter(self.table))
            self.fail(name, "unknown key")


def _range_text(lo, hi, lo_open, hi_open, nonzero) -> str:
    text = None
    if lo is not None and hi is not None:
        text = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    elif lo is not None:
        text = f"{'>' if lo_open else '>='} {lo:g}"
    elif hi is not None:
        text = f"{'<' if hi_open else '<='} {hi:g}"
    if nonzero:
        return "non-zero" if text is None else f"{text} and non-zero"
    return text or "a finite number"


def _int_range_text(lo, hi) -> str:
    if lo is not None and hi is not None:
        return f" in {lo}..{hi}"
    if lo is not None:
        return f" >= {lo}"
    if hi is not None:
        return f" <= {hi}"
    return ""


def _number_list(t: _Table, name: str, value: list, lengths: tuple[int, ...]) -> tuple:
    if len(value) not in lengths:
        want = " or ".join(str(n) for n in lengths)
        t.fail(name, f"must have {want} numbers, got {len(value)}")
    for x in value:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            t.fail(name, f"must contain only finite numbers, got {x!r}")
    return tuple(float(x) for x in value)


# --- sections -------------------------------------------------------------------------------


def _read_strip(t: _Table) -> StripSpec:
    spec = StripSpec(
        cells=t.integer("cells", lo=2),
        pitch_mm=t.number("pitch_mm", lo=0.0, lo_open=True),
        snap_threshold=t.number("snap_threshold", 0.06, lo=0.0, hi=1.0, lo_open=True,
                                hi_open=True),
        reference_frame=t.integer("reference_frame", 0, lo=0),
    )
    t.finish()
    return spec


def _aruco_dictionaries() -> dict[str, int]:
    import cv2

    return {name: int(getattr(cv2.aruco, name)) for name in dir(cv2.aruco)
            if name.startswith("DICT_") and isinstance(getattr(cv2.aruco, name), int)}


def _read_cell(t: _Table) -> CellSpec:
    import cv2

    name = t.string("dictionary")
    dictionaries = _aruco_dictionaries()
    if name not in dictionaries:
        t.fail("dictionary", f"unknown ArUco dictionary {name!r} (one of "
                             f"{', '.join(sorted(dictionaries))})")
    n_ids = cv2.aruco.getPredefinedDictionary(dictionaries[name]).bytesList.shape[0]
    marker_mm = t.number("marker_mm", lo=0.0, lo_open=True)
    raw_pairs = t.array("pairs", [[0, 1], [2, 3]])
    if not raw_pairs:
        t.fail("pairs", "must list at least one pair")
    pairs: list[tuple[int, int]] = []
    seen: dict[int, int] = {}
    for k, pair in enumerate(raw_pairs, start=1):
        if (not isinstance(pair, list) or len(pair) != 2
                or any(isinstance(i, bool) or not isinstance(i, int) for i in pair)):
            t.fail("pairs", f"pair {k} must be two integer marker ids, got {pair!r}")
        a, b = pair
        if a == b:
            t.fail("pairs", f"pair {k} names marker id {a} twice")
        for i in (a, b):
            if not 0 <= i < n_ids:
                t.fail("pairs", f"pair {k}: marker id {i} is not in {name} (ids 0..{n_ids - 1})")
            if i in seen:
                t.fail("pairs", f"marker id {i} appears in pairs {seen[i]} and {k}")
            seen[i] = k
        pairs.append((a, b))
    t.finish()
    return CellSpec(dictionary=name, marker_mm=marker_mm, pairs=tuple(pairs))


def _read_camera(t: _Table) -> CameraSpec:
    rows = t.array("matrix")
    if len(rows) != 3 or any(not isinstance(r, list) or len(r) != 3 for r in rows):
        t.fail("matrix", f"must be a 3x3 array of numbers, got {rows!r}")
    matrix = tuple(_number_list(t, "matrix", r, (3,)) for r in rows)
    if matrix[0][0] <= 0 or matrix[1][1] <= 0:
        t.fail("matrix", f"focal lengths fx, fy must be > 0, got {matrix[0][0]:g}, "
                         f"{matrix[1][1]:g}")
    if matrix[1][0] != 0 or matrix[2] != (0.0, 0.0, 1.0):
        t.fail("matrix", "must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    distortion = t.array("distortion", [0.0] * 5)
    roi = t.array("roi_offset", None)
    if roi is not None:
        if len(roi) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 0
                                for v in roi):
            t.fail("roi_offset", f"must be two integers >= 0 (px), got {roi!r}")
        roi = (int(roi[0]), int(roi[1]))
    camera = CameraSpec(matrix=matrix,
                        distortion=_number_list(t, "distortion", distortion, (4, 5, 8, 12, 14)),
                        roi_offset=roi)
    t.finish()
    return camera


def _read_common(t: _Table, scene_fps: float | None, video: Path | None,
                 default_size: tuple[int, int]) -> dict:
    fps = t.number("fps", None, lo=0.0, lo_open=True)
    if fps is not None and scene_fps is not None and abs(fps - scene_fps) > 1e-9 * scene_fps:
        t.fail("fps", f"{fps:g} disagrees with the scene's fps = {scene_fps:g}")
    default_codec = "mp4v"
    if video is not None:
        default_codec = _EXTENSION_CODEC.get(video.suffix.lower(), "mp4v")
    width = t.integer("width", default_size[0], lo=32, hi=8192)
    height = t.integer("height", default_size[1], lo=32, hi=8192)
    for name, value in (("width", width), ("height", height)):
        if value % 2:  # every codec here subsamples chroma 2 x 2 and crops odd sizes
            t.fail(name, f"must be even, got {value}")
    codec = t.string("codec", default_codec, choices=CODECS)
    return dict(
        width=width,
        height=height,
        fps=fps if fps is not None else (scene_fps if scene_fps is not None else 10.0),
        duration_s=t.number("duration_s", None, lo=0.0, lo_open=True),
        noise=t.number("noise", 2.0, lo=0.0, hi=100.0),
        blur=t.number("blur", 0.7, lo=0.0, hi=50.0),
        flicker=t.number("flicker", 0.01, lo=0.0, hi=0.5, hi_open=True),
        codec=codec,
        crf=t.integer("crf", 23, lo=0, hi=51),
        seed=t.integer("seed", 0, lo=0),
    )


def _read_strip_simulate(t: _Table, strip: StripSpec, common: dict) -> StripSimulate:
    from models.truss import roots

    beta = t.number("beta", 0.05, lo=0.0, hi=_BETA_MAX, lo_open=True, hi_open=True)
    touched_raw = t.array("touched", [1])
    if not touched_raw:
        t.fail("touched", "must list at least one cell")
    for c in touched_raw:
        if isinstance(c, bool) or not isinstance(c, int) or not 1 <= c <= strip.cells:
            t.fail("touched", f"must list cells in 1..{strip.cells}, got {c!r}")
    if len(set(touched_raw)) != len(touched_raw):
        t.fail("touched", f"names a cell twice: {touched_raw!r}")
    g = t.number("g", 0.0137, nonzero=True)
    u_down, _, u_up = roots(beta)
    jump = abs(g) * (u_up - u_down)
    if jump >= 0.9:
        t.fail("g", f"strain jump |g| (U+ - U-) = {jump:.3g} must be below 0.9")
    if jump <= strip.snap_threshold:
        t.fail("g", f"strain jump |g| (U+ - U-) = {jump:.3g} does not reach "
                    f"strip.snap_threshold = {strip.snap_threshold:g}")
    drift = t.array("drift_px", [0.0, 0.0])
    sim = StripSimulate(
        **common,
        beta=beta,
        L=t.number("L", 1.0, lo=0.0, lo_open=True),
        tau_s=t.number("tau_s", 6.0, lo=0.0, lo_open=True),
        h=t.number("h", 3.0, lo=0.0),
        touched=tuple(touched_raw),
        touch_s=t.number("touch_s", 0.0, lo=0.0),
        g=g,
        dot_px=t.number("dot_px", 14.0, lo=3.0, hi=500.0),
        dot_gap_mm=t.number("dot_gap_mm", 0.6 * strip.pitch_mm, lo=0.0, lo_open=True),
        plate_width_mm=t.number("plate_width_mm", 1.6 * strip.pitch_mm, lo=0.0, lo_open=True),
        px_per_mm=t.number("px_per_mm", None, lo=0.0, lo_open=True),
        rotation_deg=t.number("rotation_deg", 0.0, lo=-360.0, hi=360.0),
        drift_px=_number_list(t, "drift_px", drift, (2,)),
    )
    if sim.plate_width_mm <= sim.dot_gap_mm:
        t.fail("plate_width_mm", f"must exceed simulate.dot_gap_mm = {sim.dot_gap_mm:g}")
    t.finish()
    return sim


def _read_cell_simulate(t: _Table, common: dict) -> CellSimulate:
    from models.truss import roots

    beta = t.number("beta", 0.05, lo=0.0, hi=_BETA_MAX, lo_open=True, hi_open=True)
    u_down, u_mid, _ = roots(beta)
    delta = t.number("delta", 1e-3, lo=0.0, hi=u_mid - u_down, lo_open=True, hi_open=True)
    a = t.number("A_deg", 13.0)
    b = t.number("B_deg", 6.7, nonzero=True)
    worst = max(abs(a + b * u_mid), abs(a + b * u_down))
    if worst >= 80.0:
        t.fail("B_deg", f"psi = A + B U reaches {worst:.3g} deg between Um and U-; it must stay "
                        "within +-80 deg")
    if t.has("distance_mm") and t.has("marker_px"):
        t.fail("distance_mm", "give either distance_mm or marker_px, not both")
    distance = t.number("distance_mm", None, lo=0.0, lo_open=True)
    marker_px = t.number("marker_px", 100.0 if distance is None else None, lo=0.0, lo_open=True)
    sim = CellSimulate(
        **common,
        beta=beta,
        tau_s=t.number("tau_s", 10.0, lo=0.0, lo_open=True),
        delta=delta,
        A_deg=a,
        B_deg=b,
        fold2_deg=t.number("fold2_deg", -12.0, lo=-80.0, hi=80.0, lo_open=True, hi_open=True),
        marker_px=marker_px,
        distance_mm=distance,
        tilt_deg=t.number("tilt_deg", 20.0, lo=0.0, hi=75.0),
        azimuth_deg=t.number("azimuth_deg", 0.0, lo=-360.0, hi=360.0),
        roll_deg=t.number("roll_deg", 0.0, lo=-360.0, hi=360.0),
    )
    t.finish()
    return sim


def parse_scene(data: dict, path: str | os.PathLike) -> Scene:
    """Validate a decoded TOML document ``data`` as the scene file ``path``.

    Relative paths (``video``) resolve against ``path``'s folder. Raises :class:`SceneError`.
    """
    path = Path(path)
    top = _Table(str(path), "", data)
    kind = top.string("kind", choices=("strip", "cell"))
    video_raw = top.string("video", None)
    video = None
    if video_raw is not None:
        if not video_raw.strip():
            top.fail("video", "must not be empty")
        video = Path(video_raw).expanduser()
        if not video.is_absolute():
            video = (path.resolve().parent / video).resolve()
    fps = top.number("fps", None, lo=0.0, lo_open=True)

    strip = cell = camera = None
    if kind == "strip":
        strip = _read_strip(top.sub("strip", required=True))
        default_size = (960, 540)
    else:
        cell = _read_cell(top.sub("cell", required=True))
        camera = _read_camera(top.sub("camera", required=True))
        default_size = (max(32, 2 * math.ceil(camera.matrix[0][2])),
                        max(32, 2 * math.ceil(camera.matrix[1][2])))
    for other in ("strip", "cell", "camera"):
        if top.has(other) and (other == "strip") != (kind == "strip"):
            top.fail(other, f'not allowed for kind = "{kind}"')

    sim_table = top.sub("simulate", required=False) or _Table(str(path), "simulate", {})
    common = _read_common(sim_table, fps, video, default_size)
    if kind == "strip":
        simulate: StripSimulate | CellSimulate = _read_strip_simulate(sim_table, strip, common)
    else:
        simulate = _read_cell_simulate(sim_table, common)
    top.finish()
    return Scene(path=path, kind=kind, simulate=simulate, video=video, fps=fps, strip=strip,
                 cell=cell, camera=camera, raw=data)


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate the scene file ``path``; raises :class:`SceneError` (one line)."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
        # Windows editors (Notepad before 2019) start UTF-8 files with a byte-order mark,
        # which TOML does not allow ("invalid statement at line 1, column 1")
        data = tomllib.loads(raw.decode("utf-8-sig"))
    except OSError as exc:
        raise SceneError(f"{path}: cannot read scene file: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise SceneError(f"{path}: not UTF-8 text (byte {exc.start}); save the scene as "
                         "UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: invalid TOML: {exc}") from None
    return parse_scene(data, path)
