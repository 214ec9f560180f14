"""Synthetic strip frames for the dot tests (independent of slowkinks.render), and their checks.

Dots are exact disc coverages (8 x 8 supersampling per pixel) at sub-pixel centres, on an
albedo with optional texture, cut-line slits and clamps, lit by a gradient with flicker and a
soft shadow, blurred optically (Gaussian) and along a motion, with Gaussian sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


def disc_coverage(shape: tuple[int, int], xy: np.ndarray, radius: float, ss: int = 8):
    """Fraction of each pixel covered by discs of ``radius`` px at centres ``xy`` (n, 2)."""
    h, w = shape
    cov = np.zeros(shape, np.float64)
    hw = int(np.ceil(radius)) + 2
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    off = np.arange(-hw, hw + 1)
    for x, y in np.asarray(xy, float):
        ix, iy = int(round(x)), int(round(y))
        px = (ix + off)[None, :, None, None] + sub[None, None, None, :]
        py = (iy + off)[:, None, None, None] + sub[None, None, :, None]
        inside = ((px - x) ** 2 + (py - y) ** 2 <= radius**2).mean((2, 3))
        r0, c0 = iy - hw, ix - hw
        rs, cs = slice(max(r0, 0), min(r0 + 2 * hw + 1, h)), slice(max(c0, 0),
                                                                    min(c0 + 2 * hw + 1, w))
        if rs.stop <= rs.start or cs.stop <= cs.start:
            continue
        cov[rs, cs] = np.maximum(cov[rs, cs], inside[rs.start - r0:rs.stop - r0,
                                                     cs.start - c0:cs.stop - c0])
    return cov


@dataclass
class Look:
    """How a synthetic frame looks (grey levels, px)."""

    background: float = 170.0
    dot_albedo: float = 0.3  # dot grey = background * dot_albedo
    noise: float = 3.0
    blur: float = 1.0  # Gaussian sigma of the optics
    gradient: float = 0.0  # relative change of illumination across the image width
    flicker: float = 0.0  # relative frame-to-frame illumination change (std)
    texture: float = 0.0  # relative std of a static, low-pass albedo texture
    motion_px: float = 0.0  # length of a horizontal motion blur
    slits: list = field(default_factory=list)  # [(x0, y0, x1, y1, thickness)]
    clamps: list = field(default_factory=list)  # [(x0, y0, x1, y1)]
    shadow: tuple | None = None  # (x, y, sigma_px, depth)


def render(shape, xy: np.ndarray, diameter: float, look: Look, rng: np.random.Generator,
           texture: np.ndarray | None = None) -> np.ndarray:
    """One uint8 grey frame with dark dots of ``diameter`` px at ``xy`` (n, 2)."""
    h, w = shape
    alb = 1.0 - (1.0 - look.dot_albedo) * disc_coverage(shape, xy, diameter / 2)
    for x0, y0, x1, y1, t in look.slits:
        m = np.zeros(shape, np.float32)
        cv2.line(m, (int(x0 * 16), int(y0 * 16)), (int(x1 * 16), int(y1 * 16)), 1.0,
                 thickness=int(t), lineType=cv2.LINE_AA, shift=4)
        alb *= 1.0 - 0.8 * m
    for x0, y0, x1, y1 in look.clamps:
        alb[int(y0):int(y1), int(x0):int(x1)] = 0.12
    if texture is not None:
        alb *= texture
    yy, xx = np.mgrid[0:h, 0:w]
    light = 1.0 + look.gradient * (xx / w - 0.5) + 0.3 * look.gradient * (yy / h - 0.5)
    if look.shadow is not None:
        sx, sy, s, depth = look.shadow
        light *= 1.0 - depth * np.exp(-((xx - sx) ** 2 + (yy - sy) ** 2) / (2 * s * s))
    light *= 1.0 + look.flicker * rng.standard_normal()
    img = (look.background * light * alb).astype(np.float32)
    if look.motion_px > 0:
        n = 2 * int(round(look.motion_px / 2)) + 1  # odd: the blur stays centred
        img = cv2.filter2D(img, -1, np.full((1, n), 1.0 / n, np.float32),
                           borderType=cv2.BORDER_REFLECT)
    if look.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), look.blur)
    img = img + look.noise * rng.standard_normal(shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def make_texture(shape, amount: float, rng: np.random.Generator) -> np.ndarray:
    t = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), 2.0)
    return 1.0 + amount * t / t.std()


def strip_truth(n_cells: int, strain: np.ndarray, *, centre, angle_deg: float, pitch: float,
                width: float, drift: np.ndarray | None = None):
    """Dot positions (n_t, 2 n_cells, 2) of a strip and the contract's cell of each pair.

    strain: (n_t, n_cells) lateral strains, relative to frame 0. angle_deg: the strip's axis,
    counter-clockwise from the image's +x as seen on screen. Returns (xy, cell_of_pair) where
    pair k (dots 2k, 2k+1, in geometric order along the axis) is cell cell_of_pair[k]; the
    numbering is restated from DESIGN section 4: from the left end, or from the top end when
    the strip runs more vertically than horizontally (45 degrees, and anything within half a
    degree of it, counts as horizontal: tracking.link.TIE_DEG).
    """
    a = np.radians(angle_deg)
    u = np.array([np.cos(a), -np.sin(a)])
    v = np.array([np.sin(a), np.cos(a)])
    n_t = strain.shape[0]
    s = (np.arange(n_cells) - (n_cells - 1) / 2) * pitch
    half = 0.5 * width * (1.0 + strain)  # (n_t, n_cells)
    c = np.asarray(centre, float) + s[:, None] * u  # (n_cells, 2)
    xy = np.empty((n_t, 2 * n_cells, 2))
    xy[:, 0::2] = c[None] - half[..., None] * v
    xy[:, 1::2] = c[None] + half[..., None] * v
    if drift is not None:
        xy += drift[:, None, :]
    horizontal = abs(np.sin(a)) <= np.tan(np.radians(45.5)) * abs(np.cos(a))
    key = c[:, 0] if horizontal else c[:, 1]
    cell_of_pair = np.empty(n_cells, int)
    cell_of_pair[np.argsort(key)] = np.arange(1, n_cells + 1)
    return xy, cell_of_pair


def test_coverage_is_exact_area_and_centre():
    cov = disc_coverage((40, 40), np.array([[19.3, 20.7]]), 6.0)
    assert abs(cov.sum() - np.pi * 36) < 0.3
    yy, xx = np.mgrid[0:40, 0:40]
    assert abs((cov * xx).sum() / cov.sum() - 19.3) < 2e-3
    assert abs((cov * yy).sum() / cov.sum() - 20.7) < 2e-3


def test_truth_numbering_follows_the_contract():
    strain = np.zeros((1, 3))
    _, cells = strip_truth(3, strain, centre=(100, 100), angle_deg=10, pitch=30, width=20)
    assert list(cells) == [1, 2, 3]  # axis points right: left end first
    _, cells = strip_truth(3, strain, centre=(100, 100), angle_deg=80, pitch=30, width=20)
    assert list(cells) == [3, 2, 1]  # axis points up: the top end is the far one
