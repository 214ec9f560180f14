"""Top view of a kirigami strip: a plate with cut-line slits and two dark dots per cell.

The drawing functions take plain arguments, so tests can make hard cases (any strip angle, a
hidden dot, drift, large or tiny dots) without a scene file::

    layout = StripLayout.fit((960, 540), n_cells=12, pitch_mm=13.0, rotation_deg=30.0)
    background = strip_background(layout, (960, 540), seed=1)
    image, dots = draw_strip_frame(layout, strain, size=(960, 540), dot_px=14.0,
                                   background=background, hidden=[(5, 0)], noise=2.0)

``dots`` (n_cells, 2, 2) are the exact dot centres drawn, in px (x right, y down, pixel centres
at integer coordinates as in OpenCV); the geometric strain ``|dots[i,1] - dots[i,0]| / d_ref - 1``
equals the ``strain`` passed in, because the strip plane stays parallel to the sensor (the image
is a similarity transform of the strip).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slowkinks.render.sensor import expose, illumination, textured_background

_SS = 4  # supersampling of the static background (plate edges and slits)
_DOT_SUBCOLUMNS = 16  # dots: exact coverage along y, midpoint rule over 16 sub-columns in x
PLATE_LEVEL = 190.0
SLIT_LEVEL = 40.0
DOT_LEVEL = 25.0
_END_MARGIN_PITCH = 0.8  # plate beyond the first and last cell centre, in pitches


@dataclass(frozen=True)
class StripLayout:
    """Where the strip sits in the image.

    ``centre_px`` is the image position of the strip's mid-point (x, y) in px; ``rotation_deg``
    the counter-clockwise angle of the strip axis in the image (0 = horizontal). Cells are
    numbered per DESIGN section 4: cell 1 is the end nearest the image's left edge, or the top
    edge when the strip runs more vertically than horizontally.
    """

    n_cells: int
    pitch_mm: float
    px_per_mm: float
    centre_px: tuple[float, float]
    rotation_deg: float = 0.0
    dot_gap_mm: float = 7.8
    plate_width_mm: float = 20.8

    @property
    def plate_length_mm(self) -> float:
        """Length of the plate along the strip axis."""
        return (self.n_cells - 1 + 2 * _END_MARGIN_PITCH) * self.pitch_mm

    @classmethod
    def fit(cls, size: tuple[int, int], n_cells: int, pitch_mm: float, *,
            rotation_deg: float = 0.0, dot_gap_mm: float | None = None,
            plate_width_mm: float | None = None, px_per_mm: float | None = None,
            fill: float = 0.85, margin_px: tuple[float, float] = (0.0, 0.0)) -> StripLayout:
        """A layout centred in an image of ``size = (width, height)``.

        Without ``px_per_mm`` the plate fills ``fill`` of the image along its tighter direction,
        leaving ``margin_px`` (x, y) free for drift.
        """
        dot_gap_mm = 0.6 * pitch_mm if dot_gap_mm is None else dot_gap_mm
        plate_width_mm = 1.6 * pitch_mm if plate_width_mm is None else plate_width_mm
        layout = cls(n_cells, pitch_mm, 1.0, ((size[0] - 1) / 2, (size[1] - 1) / 2),
                     rotation_deg, dot_gap_mm, plate_width_mm)
        if px_per_mm is None:
            c, s = abs(math.cos(math.radians(rotation_deg))), abs(math.sin(math.radians(
                rotation_deg)))
            ext_x = layout.plate_length_mm * c + plate_width_mm * s
            ext_y = layout.plate_length_mm * s + plate_width_mm * c
            px_per_mm = fill * min((size[0] - abs(margin_px[0])) / ext_x,
                                   (size[1] - abs(margin_px[1])) / ext_y)
        return cls(n_cells, pitch_mm, float(px_per_mm), layout.centre_px, rotation_deg,
                   dot_gap_mm, plate_width_mm)

    def axes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Unit vectors (u, v) in image coordinates: u towards higher cell numbers, v across."""
        a = math.radians(self.rotation_deg)
        u = np.array([math.cos(a), -math.sin(a)])
        vertical = abs(u[1]) > abs(u[0]) + 1e-12
        if (vertical and u[1] < 0) or (not vertical and u[0] < 0):
            u = -u
        return u, np.array([-u[1], u[0]])

    def to_image(self, along_mm: ArrayLike, across_mm: ArrayLike,
                 offset_px: ArrayLike = (0.0, 0.0)) -> NDArray[np.float64]:
        """Image positions (..., 2) of points given in strip coordinates (mm from the middle)."""
        u, v = self.axes()
        along = np.asarray(along_mm, dtype=float)[..., None]
        across = np.asarray(across_mm, dtype=float)[..., None]
        centre = np.asarray(self.centre_px, dtype=float) + np.asarray(offset_px, dtype=float)
        return centre + self.px_per_mm * (along * u + across * v)

    def cell_along_mm(self) -> NDArray[np.float64]:
        """Position of each cell's centre along the axis, mm from the strip's middle (n_cells,)."""
        return (np.arange(self.n_cells) - (self.n_cells - 1) / 2) * self.pitch_mm

    def dot_centres(self, strain: ArrayLike, offset_px: ArrayLike = (0.0, 0.0)
                    ) -> NDArray[np.float64]:
        """Dot centres (n_cells, 2, 2) [cell, dot, (x, y)] for lateral strains ``strain``.

        ``strain`` is a scalar or (n_cells,); each cell's two dots sit symmetrically about its
        centre, ``dot_gap_mm (1 + strain)`` apart across the strip.
        """
        strain = np.broadcast_to(np.asarray(strain, dtype=float), (self.n_cells,))
        half = 0.5 * self.dot_gap_mm * (1.0 + strain)
        along = np.repeat(self.cell_along_mm()[:, None], 2, axis=1)
        across = np.stack([-half, half], axis=1)
        return self.to_image(along, across, offset_px)


@dataclass(frozen=True)
class StripBackground:
    """The static part of a strip frame: reflectance (grey levels) and illumination (about 1)."""

    reflectance: NDArray[np.float32]
    illumination: NDArray[np.float32]


def _fill_coverage(size: tuple[int, int], polygons: list[NDArray[np.float64]]
                   ) -> NDArray[np.float32]:
    """Anti-aliased coverage (height, width) in [0, 1] of polygons given in image px."""
    width, height = size
    canvas = np.zeros((height * _SS, width * _SS), np.uint8)
    shift = 4
    # image x -> supersampled pixel index j = SS (x + 0.5) - 0.5, in 1/16 px fixed point
    pts = [np.rint(((p + 0.5) * _SS - 0.5) * (1 << shift)).astype(np.int32) for p in polygons]
    cv2.fillPoly(canvas, pts, 255, lineType=cv2.LINE_8, shift=shift)
    small = cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA)
    return small.astype(np.float32) / 255.0


def _rectangle(layout: StripLayout, along: tuple[float, float], across: tuple[float, float]
               ) -> NDArray[np.float64]:
    a0, a1 = along
    c0, c1 = across
    return layout.to_image(np.array([a0, a1, a1, a0]), np.array([c0, c0, c1, c1]))


def slit_rectangles(layout: StripLayout) -> list[NDArray[np.float64]]:
    """The cut-line slits between neighbouring cells, each a (4, 2) polygon in image px.

    Boundaries alternate between one central slit and two slits entering from the plate's edges,
    the usual brick pattern of a kirigami plate.
    """
    w = layout.plate_width_mm
    thick = max(0.35, 1.3 / layout.px_per_mm) / 2
    rects = []
    for k, s in enumerate(layout.cell_along_mm()[:-1] + layout.pitch_mm / 2):
        if k % 2 == 0:
            rects.append(_rectangle(layout, (s - thick, s + thick), (-0.28 * w, 0.28 * w)))
        else:
            rects.append(_rectangle(layout, (s - thick, s + thick), (-0.5 * w, -0.26 * w)))
            rects.append(_rectangle(layout, (s - thick, s + thick), (0.26 * w, 0.5 * w)))
    return rects


def strip_background(layout: StripLayout, size: tuple[int, int], *, seed: int = 0,
                     gradient: float = 0.25) -> StripBackground:
    """Bench texture, plate and slits (anti-aliased) and an illumination field with a gradient."""
    rng = np.random.default_rng(seed)
    bench = textured_background(size, rng, level=70.0, contrast=10.0)
    plate_tex = textured_background(size, rng, level=PLATE_LEVEL, contrast=2.0, grain_px=3.0)
    half_l, half_w = layout.plate_length_mm / 2, layout.plate_width_mm / 2
    plate = _fill_coverage(size, [_rectangle(layout, (-half_l, half_l), (-half_w, half_w))])
    slits = _fill_coverage(size, slit_rectangles(layout))
    refl = bench + plate * (plate_tex - bench)
    refl += slits * (np.float32(SLIT_LEVEL) - refl)
    return StripBackground(refl.astype(np.float32),
                           illumination(size, rng, strength=gradient))


def disk_coverage(centres: ArrayLike, diameter_px: float
                  ) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """Exact-in-y, 16-sub-column-in-x pixel coverage of disks, all disks at once.

    Returns ``(y0, x0, cov)``: for disk k the patch ``cov[k]`` (P, P) covers pixels
    ``y0[k] .. y0[k] + P - 1``, ``x0[k] .. x0[k] + P - 1``. Pixel (x, y) covers
    [x - 0.5, x + 0.5] x [y - 0.5, y + 0.5].
    """
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    r = 0.5 * float(diameter_px)
    p = int(math.ceil(2 * r)) + 3
    x0 = np.floor(c[:, 0] - r - 1).astype(np.intp)
    y0 = np.floor(c[:, 1] - r - 1).astype(np.intp)
    xs = x0[:, None] + np.arange(p)  # (n, P)
    ys = y0[:, None] + np.arange(p)
    sub = (np.arange(_DOT_SUBCOLUMNS) + 0.5) / _DOT_SUBCOLUMNS - 0.5
    dx = xs[:, :, None] + sub - c[:, 0, None, None]  # (n, P, S)
    hh = np.sqrt(np.maximum(r * r - dx * dx, 0.0))
    cy = c[:, 1, None, None, None]
    top = np.maximum(ys[:, :, None, None] - 0.5, cy - hh[:, None])  # (n, Py, Px, S)
    bottom = np.minimum(ys[:, :, None, None] + 0.5, cy + hh[:, None])
    cov = np.clip(bottom - top, 0.0, 1.0).mean(axis=-1)
    return y0, x0, cov


def dots_coverage(size: tuple[int, int], centres: ArrayLike, diameter_px: float
                  ) -> NDArray[np.float32]:
    """Coverage image (height, width) of disks of ``diameter_px`` at ``centres`` (n, 2)."""
    width, height = size
    out = np.zeros((height, width), np.float32)
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    if c.size == 0:
        return out
    y0, x0, cov = disk_coverage(c, diameter_px)
    p = cov.shape[1]
    ar = np.arange(p)
    yy, xx = np.broadcast_arrays(y0[:, None, None] + ar[None, :, None],
                                 x0[:, None, None] + ar[None, None, :])
    inside = (yy >= 0) & (yy < height) & (xx >= 0) & (xx < width) & (cov > 0)
    np.add.at(out, (yy[inside], xx[inside]), cov[inside].astype(np.float32))
    return np.minimum(out, 1.0)


def _shift(image: NDArray[np.float32], offset_px: ArrayLike) -> NDArray[np.float32]:
    dx, dy = (float(v) for v in offset_px)
    if dx == 0.0 and dy == 0.0:
        return image
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return cv2.warpAffine(image, m, (image.shape[1], image.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


def compose_strip(background: StripBackground, dots_xy: ArrayLike, dot_px: float, *,
                  offset_px: ArrayLike = (0.0, 0.0), gain: float = 1.0) -> NDArray[np.float32]:
    """The ideal (noise-free, unblurred) image: background moved by ``offset_px``, dots drawn."""
    refl = _shift(background.reflectance, offset_px)
    size = (refl.shape[1], refl.shape[0])
    cov = dots_coverage(size, dots_xy, dot_px)
    img = refl + cov * (np.float32(DOT_LEVEL) - refl)
    return img * (background.illumination * np.float32(gain))


def draw_strip_frame(layout: StripLayout, strain: ArrayLike, *, size: tuple[int, int],
                     dot_px: float = 14.0, offset_px: ArrayLike = (0.0, 0.0),
                     hidden: Iterable[tuple[int, int]] = (),
                     background: StripBackground | None = None, blur: float = 0.0,
                     noise: float = 0.0, gain: float = 1.0, seed: int = 0
                     ) -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """One grey strip frame (height, width) uint8 and its exact dot centres (n_cells, 2, 2) px.

    strain: lateral strain per cell (scalar or (n_cells,)); offset_px: (dx, dy) translation of
    the whole scene (drift); hidden: (cell, dot) pairs not drawn, cell 1-based, dot 0 or 1 (0 is
    the dot on the -v side, see :meth:`StripLayout.axes`); background: from
    :func:`strip_background` (made from ``seed`` when None); blur, noise, gain: see
    :func:`slowkinks.render.sensor.expose` (noise drawn from ``seed``).
    """
    if background is None:
        background = strip_background(layout, size, seed=seed)
    dots = layout.dot_centres(strain, offset_px)
    keep = np.ones((layout.n_cells, 2), bool)
    for cell, dot in hidden:
        keep[cell - 1, dot] = False
    ideal = compose_strip(background, dots[keep], dot_px, offset_px=offset_px, gain=gain)
    image = expose(ideal, blur=blur, noise=noise, rng=np.random.default_rng(seed + 1))
    return image, dots
