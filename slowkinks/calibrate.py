"""Camera intrinsics from views of a ChArUco board (``slowkinks calibrate``).

psi needs the camera matrix (DESIGN section 3, ``[camera]``); this module detects the board's
chessboard corners in each view with ``cv2.aruco.CharucoDetector``, solves
``cv2.calibrateCameraExtended`` and formats the result as a ``[camera]`` TOML section.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from slowkinks.errors import InputError

# Fewer corners than this in a view do not constrain a homography well enough to help.
MIN_CORNERS_PER_VIEW = 6
# calibrateCamera needs several views at different angles to separate focal length from distance.
MIN_VIEWS = 3


@dataclass(frozen=True)
class BoardSpec:
    """A printed ChArUco board: ``squares`` (columns, rows), square and marker sides in mm."""

    squares: tuple[int, int]
    square_mm: float
    marker_mm: float
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object; raises ``InputError`` for an impossible specification."""
        cols, rows = self.squares
        if cols < 2 or rows < 2:
            raise InputError(f"--board {cols}x{rows}: a ChArUco board needs at least 2x2 squares")
        if not 0 < self.marker_mm < self.square_mm:
            raise InputError(
                f"--marker-mm {self.marker_mm} must be positive and smaller than "
                f"--square-mm {self.square_mm}"
            )
        code = getattr(cv2.aruco, self.dictionary, None)
        if not self.dictionary.startswith("DICT_") or not isinstance(code, int):
            raise InputError(f"--dictionary {self.dictionary}: not an OpenCV ArUco dictionary")
        board = cv2.aruco.CharucoBoard(
            (cols, rows), self.square_mm, self.marker_mm, cv2.aruco.getPredefinedDictionary(code)
        )
        if len(board.getIds()) > cv2.aruco.getPredefinedDictionary(code).bytesList.shape[0]:
            raise InputError(f"--dictionary {self.dictionary} has too few markers for the board")
        board.setLegacyPattern(self.legacy)
        return board


@dataclass(frozen=True)
class Calibration:
    """Intrinsics in pixels: ``matrix`` (3, 3), ``distortion`` (5,) k1 k2 p1 p2 k3.

    ``stderr`` holds the standard deviations of fx, fy, cx, cy, k1, k2, p1, p2, k3 from the
    solver's covariance; ``rms_px`` the RMS reprojection error over all corners.
    """

    matrix: np.ndarray
    distortion: np.ndarray
    stderr: np.ndarray
    rms_px: float
    image_size: tuple[int, int]
    n_views: int
    n_rejected: int

    def to_toml(self) -> str:
        """The ``[camera]`` section to paste into a scene, with the quality as comments."""
        k, e = self.matrix, self.stderr
        w, h = self.image_size
        rows = ", ".join("[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in k)
        dist = ", ".join(f"{v:.6g}" for v in self.distortion)
        return "\n".join(
            [
                f"# slowkinks calibrate: {self.n_views} views of {w}x{h} px "
                f"({self.n_rejected} rejected), RMS reprojection error {self.rms_px:.3f} px",
                f"# fx = {k[0, 0]:.2f} +- {e[0]:.2f}, fy = {k[1, 1]:.2f} +- {e[1]:.2f}, "
                f"cx = {k[0, 2]:.2f} +- {e[2]:.2f}, cy = {k[1, 2]:.2f} +- {e[3]:.2f} (px)",
                "[camera]",
                f"matrix = [{rows}]",
                f"distortion = [{dist}]",
                "",
            ]
        )


def detect_corners(
    image: np.ndarray, board: cv2.aruco.CharucoBoard, detector: cv2.aruco.CharucoDetector
) -> tuple[np.ndarray, np.ndarray, int]:
    """Board corners in one image: object points (n, 3) mm, image points (n, 2) px, markers seen."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, _, marker_ids = detector.detectBoard(grey)
    n_markers = 0 if marker_ids is None else len(marker_ids)
    if ids is None or len(ids) < MIN_CORNERS_PER_VIEW:
        return np.empty((0, 3)), np.empty((0, 2)), n_markers
    if board.checkCharucoCornersCollinear(ids):
        return np.empty((0, 3)), np.empty((0, 2)), n_markers
    obj, img = board.matchImagePoints(corners, ids)
    return obj.reshape(-1, 3), img.reshape(-1, 2), n_markers


def read_views(
    sources: Sequence[str], *, max_views: int = 40, progress: bool = False
) -> list[np.ndarray]:
    """Images of the board from image files, folders of images and videos.

    Of a folder or video at most ``max_views`` frames are kept, evenly spread: neighbouring
    frames of a video show the same view and only slow the solver down.
    """
    from tracking.frames import IMAGE_SUFFIXES, open_frames

    views: list[np.ndarray] = []
    for source in sources:
        path = Path(source)
        if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise InputError(f"{path}: not a readable image")
            views.append(image)
            continue
        frames = open_frames(path, progress=progress)
        step = max(1, math.ceil(len(frames) / max_views))
        views.extend(f.image for f in frames if f.index % step == 0)
    return views


def calibrate_charuco(
    images: Iterable[np.ndarray],
    spec: BoardSpec,
    *,
    source: str = "the images",
    fix_k3: bool = True,
) -> Calibration:
    """Calibrate from views of the board (BGR or grey uint8 images of one size).

    ``fix_k3`` keeps the third radial term at 0: ordinary lenses do not need it and a free k3
    trades off against k1, k2 on a board that does not reach the image corners. Raises
    ``InputError`` naming ``source`` when too few views show the board.
    """
    board = spec.board()
    detector = cv2.aruco.CharucoDetector(board)
    obj_points, img_points = [], []
    size: tuple[int, int] | None = None
    n_rejected = 0
    markers_seen = 0
    for image in images:
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise InputError(f"{source}: images of different sizes ({size} and {(w, h)})")
        obj, img, n_markers = detect_corners(image, board, detector)
        markers_seen += n_markers
        if len(obj) == 0:
            n_rejected += 1
            continue
        obj_points.append(obj.astype(np.float32))
        img_points.append(img.astype(np.float32))
    if size is None:
        raise InputError(f"{source}: no images")
    if len(obj_points) < MIN_VIEWS:
        hint = (
            " (markers were found but no corners: try --legacy for boards from OpenCV < 4.6 "
            "or calib.io, and check --board)"
            if markers_seen
            else f" (no {spec.dictionary} markers found: check --dictionary)"
        )
        raise InputError(
            f"{source}: the board was found in {len(obj_points)} views, "
            f"at least {MIN_VIEWS} needed{hint}"
        )
    rms, matrix, dist, _, _, std_intr, _, _ = cv2.calibrateCameraExtended(
        obj_points, img_points, size, None, None, flags=cv2.CALIB_FIX_K3 if fix_k3 else 0
    )
    return Calibration(
        matrix=np.asarray(matrix, float),
        distortion=np.asarray(dist, float).ravel()[:5],
        stderr=np.asarray(std_intr, float).ravel()[:9],
        rms_px=float(rms),
        image_size=size,
        n_views=len(obj_points),
        n_rejected=n_rejected,
    )
