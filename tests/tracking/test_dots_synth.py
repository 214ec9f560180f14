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


def ellipse_coverage(shape: tuple[int, int], xy: np.ndarray, diameters: np.ndarray,
                     aspect: float, angle_deg: float, ss: int = 8) -> np.ndarray:
    """Fraction of each pixel covered by ellipses at centres ``xy`` (n, 2): major axes
    ``diameters`` (n,) px across the strip, minor ones ``aspect`` times that along its axis
    (angle_deg counter-clockwise from +x on screen): a strip seen off-normal along its axis."""
    h, w = shape
    m = np.zeros((h * ss, w * ss), np.uint8)
    for (x, y), dm in zip(np.asarray(xy, float), np.asarray(diameters, float), strict=True):
        axes = (int(round(dm / 2 * aspect * ss * 16)), int(round(dm / 2 * ss * 16)))
        cv2.ellipse(m, (int(round((x + 0.5) * ss * 16)), int(round((y + 0.5) * ss * 16))),
                    axes, -angle_deg, 0, 360, 255, -1, lineType=cv2.LINE_8, shift=4)
    return cv2.resize(m.astype(np.float32) / 255, (w, h), interpolation=cv2.INTER_AREA)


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
           texture: np.ndarray | None = None, coverage: np.ndarray | None = None) -> np.ndarray:
    """One uint8 grey frame with dark dots of ``diameter`` px at ``xy`` (n, 2), or of
    ``coverage`` (h, w) when given (``ellipse_coverage``)."""
    h, w = shape
    if coverage is None:
        coverage = disc_coverage(shape, xy, diameter / 2)
    alb = 1.0 - (1.0 - look.dot_albedo) * coverage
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


# ----------------------------------------------------------------------------------------------
# A lab camera's look, made another way: a tilted strip plane seen through a pinhole camera
# with barrel distortion, every pixel cast back onto the plane (cv2.undistortPoints, then the
# ray-plane intersection), dots as 4 x 4 supersampled disc tests in plane millimetres (tilted
# dots come out elliptical), colour, vignetting, mains flicker, exposure-time motion blur,
# signal-dependent noise and a gamma curve, encoded by libx264 as a lab camera would; optionally
# something in front of the strip (Occluder: a probe's tip, a fingertip, a hand, a shadow).


OCCLUDERS = ("rod", "finger", "hand", "shadow")


@dataclass
class Occluder:
    """Something between the camera and the strip over frames ``first`` to ``last``.

    kind: "rod" (a dark probe's round tip, grey ``grey`` of the clip's 0..255 after the gamma
    curve, pressing on ``cell`` beside its dot ``dot``, sharp-edged, a tremor of 0.3 px), "finger"
    (a skin-toned soft-edged fingertip over that dot's edge), "hand" (a skin-toned hand a few
    dots wide sweeping across the strip, from cell 1's end to the far one), "shadow" (a soft
    shadow ``depth`` darker at its centre, 1.5 cell pitches wide, moving along the strip).
    reach: distance of the rod's or the finger's edge from the dot's centre, in dot diameters
    (0.5: touching the dot's edge; less: over the dot). Its own generator (``seed``) picks the
    direction it comes from and its tremor, so the clip's other pixels stay as they were.
    """

    kind: str
    cell: int = 1
    dot: int = 0
    first: int = 10
    last: int = 40
    reach: float = 0.5
    grey: float = 50.0
    depth: float = 0.3
    seed: int = 0


@dataclass
class LabScene:
    """A strip seen by a lab camera (px, mm, degrees; colours BGR 0..1)."""

    width: int = 640
    height: int = 360
    n_cells: int = 6
    dot_px: float = 14.0  # dot diameter in the image (at the image centre)
    pitch_dots: float = 3.2  # cell pitch in dot diameters (shrunk to fit the frame)
    gap_dots: float = 3.4  # distance of a cell's two dots in dot diameters
    angle_deg: float = 20.0  # strip axis in the plane, counter-clockwise on screen
    tilt_deg: float = 0.0  # plane tilt about the image x axis (elliptical dots)
    k1: float = 0.0  # OpenCV radial distortion (negative: barrel)
    focal_px: float | None = None  # default: the image width
    colour: bool = True
    plate_bgr: tuple = (0.80, 0.86, 0.90)
    ink_bgr: tuple = (0.10, 0.09, 0.08)
    bench_bgr: tuple = (0.30, 0.36, 0.28)
    slit_depth: float = 0.7
    clamps: bool = True  # dark clamp blocks over both ends of the plate, screws included
    exposure: float = 200.0  # grey level of the plate's white before the gamma curve
    vignette: float = 0.3  # relative loss of light in the corners
    gradient: float = 0.2
    flicker: float = 0.02  # mains flicker amplitude (relative)
    blur: float = 1.0
    read_noise: float = 1.5  # grey levels
    shot: float = 0.08  # shot-noise variance per grey level of signal
    texture: float = 0.04
    motion_frames: float = 0.0  # exposure time in frames: motion blur of the moving dots
    drift_px: tuple = (0.3, 0.1)  # per frame
    shake_px: float = 0.0  # camera shake: sd of an AR(1) jitter of the image (px, r 0.6)
    stretch: float = 0.002  # axial stretch of the strip per 100 frames (dots move along it)
    plate_margin_dots: float = 1.1  # plate beyond each dot's centre, in dot diameters (less:
    # the bench beyond the plate's edge comes into the dots' windows)
    dust: float = 0.0  # darkness of a static speck of dust (3 px) beside each dot, 0.7 to 0.8
    # diameters from its first-frame centre, as on a lens (0: none)
    occluder: Occluder | None = None  # something in front of the strip (None: nothing)
    seed: int = 0


def _pose(sc: LabScene, px_per_mm: float):
    f = float(sc.focal_px or sc.width)
    K = np.array([[f, 0, (sc.width - 1) / 2], [0, f, (sc.height - 1) / 2], [0, 0, 1.0]])
    t = np.radians(sc.tilt_deg)
    R = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    tvec = np.array([0.0, 0.0, f / px_per_mm])  # the plane's origin on the optical axis
    dist = np.array([sc.k1, 0.0, 0.0, 0.0, 0.0])
    return K, R, tvec, dist


def _plane_maps(sc: LabScene, K, R, tvec, dist):
    """Plane coordinates (mm) seen by every pixel centre: two float32 maps (h, w)."""
    yy, xx = np.mgrid[0:sc.height, 0:sc.width].astype(np.float64)
    pts = np.column_stack([xx.ravel(), yy.ravel()])[:, None, :]
    und = cv2.undistortPoints(pts, K, dist, criteria=(cv2.TERM_CRITERIA_COUNT
                                                      | cv2.TERM_CRITERIA_EPS, 40, 1e-10))
    rays = np.column_stack([und[:, 0, :], np.ones(len(und))]) @ R  # R^T ray, in the world
    centre = -R.T @ tvec
    lam = -centre[2] / rays[:, 2]
    world = centre + lam[:, None] * rays
    return (world[:, 0].reshape(sc.height, sc.width).astype(np.float32),
            world[:, 1].reshape(sc.height, sc.width).astype(np.float32))


def lab_clip(sc: LabScene, strain: np.ndarray, *, hidden=None, with_cover: bool = False):
    """Frames (n, h, w, 3) BGR uint8 (grey (n, h, w) when not ``sc.colour``) of a strip with
    lateral strains ``strain`` (n, n_cells), and the truth.

    Returns (frames, truth strain (n, n_cells) and dot centres (n, n_cells, 2, 2) image px, both
    in the contract's cell order). hidden: (cell, dot, first, last), cell 1-based in the
    contract's numbering: a dot not drawn in those frames. with_cover: a fourth item, (n,
    n_cells) bool, the frames and cells whose dots' surroundings (2 diameters from either
    centre) ``sc.occluder`` covers or shades by over 1 %.
    """
    rng = np.random.default_rng(sc.seed)
    n_t, n = strain.shape
    a = np.radians(sc.angle_deg)
    dot_mm = 3.0
    # scale: dots of dot_px; pitch shrunk until the plate fits the frame's tighter direction
    px_per_mm = sc.dot_px / dot_mm
    ext = (n + 1.6) * np.abs([np.cos(a), np.sin(a)]) + (sc.gap_dots + 2.2) / sc.pitch_dots * \
        np.abs([np.sin(a), np.cos(a)])
    room = np.array([sc.width, sc.height]) * 0.9 - np.abs(sc.drift_px) * n_t - 6 * sc.shake_px
    pitch_px = min(sc.pitch_dots * sc.dot_px, float(np.min(room / ext)))
    if pitch_px < 2.0 * sc.dot_px:
        raise ValueError(f"{n} cells of {sc.dot_px:g} px dots do not fit {sc.width} x "
                         f"{sc.height} px")
    pitch_mm, gap_mm = pitch_px / px_per_mm, sc.gap_dots * dot_mm
    K, R, tvec, dist = _pose(sc, px_per_mm)
    rvec = cv2.Rodrigues(R)[0]
    X, Y = _plane_maps(sc, K, R, tvec, dist)
    u = np.array([np.cos(a), -np.sin(a)])  # counter-clockwise on screen (image y down)
    v = np.array([-u[1], u[0]])
    frames_i = np.arange(n_t)
    drift = frames_i[:, None] * np.asarray(sc.drift_px, float)[None] / px_per_mm
    if sc.shake_px:  # its own generator: clips without shake stay as they were
        kick = np.random.default_rng(sc.seed + 7919).normal(0, sc.shake_px * 0.8, (n_t, 2))
        jitter = np.zeros((n_t, 2))
        for i in range(1, n_t):
            jitter[i] = 0.6 * jitter[i - 1] + kick[i]
        drift = drift + jitter / px_per_mm
    s_cell = (np.arange(n) - (n - 1) / 2) * pitch_mm
    stretch = 1.0 + sc.stretch * frames_i / 100.0

    def centres_mm(tf: float, k: int) -> np.ndarray:
        """Plane positions (n, 2, 2) at (fractional) frame tf with the strains of frame k."""
        st = np.interp(tf, frames_i, stretch)
        dr = np.array([np.interp(tf, frames_i, drift[:, j]) for j in (0, 1)])
        half = 0.5 * gap_mm * (1 + strain[k])
        c = (s_cell * st)[:, None] * u + dr
        return np.stack([c - half[:, None] * v, c + half[:, None] * v], axis=1)

    def project(c_mm: np.ndarray) -> np.ndarray:
        w3 = np.column_stack([c_mm.reshape(-1, 2), np.zeros(c_mm.size // 2)])
        return cv2.projectPoints(w3, rvec, tvec, K, dist)[0].reshape(c_mm.shape)

    cen = np.stack([project(centres_mm(k, k)) for k in range(n_t)])  # geometric pair order
    order = _contract_order(cen[0])
    skip = None if hidden is None else (int(order[hidden[0] - 1]), hidden[1], *hidden[2:])
    occ_rng = np.random.default_rng(sc.seed + 15485863 + (sc.occluder.seed if sc.occluder
                                                           else 0))
    if sc.occluder is not None and sc.occluder.kind not in OCCLUDERS:
        raise ValueError(f"unknown occluder {sc.occluder.kind!r}; one of {', '.join(OCCLUDERS)}")
    occ_turn = occ_rng.uniform(-0.7, 0.7)
    cover = []
    tex_bench = make_texture((sc.height, sc.width), 0.15, rng).astype(np.float32)
    tex_plate = make_texture((sc.height, sc.width), sc.texture, rng).astype(np.float32)
    yy, xx = np.mgrid[0:sc.height, 0:sc.width].astype(np.float32)
    rr = ((xx - sc.width / 2) ** 2 + (yy - sc.height / 2) ** 2) / (
        (sc.width / 2) ** 2 + (sc.height / 2) ** 2)
    light = (1 - sc.vignette * rr) * (1 + sc.gradient * (xx / sc.width - 0.5))
    mm_px = 1.0 / px_per_mm

    def edge(dist_mm):  # anti-aliased inside-ness of a signed distance (mm, > 0 inside)
        return np.clip(dist_mm / mm_px + 0.5, 0, 1)

    L = (n - 1) * pitch_mm / 2 + 0.8 * pitch_mm
    W = gap_mm / 2 + sc.plate_margin_dots * dot_mm
    ss = (np.arange(4) + 0.5) / 4 - 0.5
    sub_t = np.linspace(-0.5, 0.5, 5) * sc.motion_frames if sc.motion_frames else np.zeros(1)
    hw = int(np.ceil(0.9 * sc.dot_px + sc.motion_frames * np.abs(sc.drift_px).max())) + 3
    dust = None
    if sc.dust:  # its own generator: clips without dust stay as they were
        drng = np.random.default_rng(sc.seed + 104729)
        dust = np.zeros((sc.height, sc.width), np.float32)
        for x, y in cen[0].reshape(-1, 2):
            a, r = drng.uniform(0, 2 * np.pi), drng.uniform(0.7, 0.8) * sc.dot_px
            cv2.circle(dust, (int(round((x + r * np.cos(a)) * 16)),
                              int(round((y + r * np.sin(a)) * 16))), 24, 1.0, -1, cv2.LINE_AA, 4)
        dust = cv2.GaussianBlur(dust, (0, 0), 0.7)
    frames = []
    for k in range(n_t):
        px, py = X - drift[k, 0], Y - drift[k, 1]
        s_ax = (px * u[0] + py * u[1]) / stretch[k]
        p_ax = px * v[0] + py * v[1]
        plate = edge(W - np.abs(p_ax)) * edge(L - np.abs(s_ax))
        slit = np.zeros_like(plate)
        for j in range(n - 1):  # brick pattern: a central slit, then two from the edges
            sj = (j - (n - 2) / 2) * pitch_mm
            span = edge(0.6 * W - np.abs(p_ax)) if j % 2 == 0 else edge(np.abs(p_ax) - 0.45 * W)
            slit = np.maximum(slit, edge(0.25 - np.abs(s_ax - sj)) * span)
        shift = np.float32([[1, 0, drift[k, 0] * px_per_mm], [0, 1, drift[k, 1] * px_per_mm]])
        ptex = cv2.warpAffine(tex_plate, shift, (sc.width, sc.height),
                              borderMode=cv2.BORDER_REFLECT)
        refl = [sc.bench_bgr[c] * tex_bench * (1 - plate)
                + sc.plate_bgr[c] * ptex * plate * (1 - sc.slit_depth * slit) for c in range(3)]
        if sc.clamps:  # dark blocks over the ends; bright screw heads with a dark socket
            block = edge(np.abs(s_ax) - L + 0.3 * pitch_mm) * edge(
                L + 1.5 * pitch_mm - np.abs(s_ax)) * edge(W + 2 * dot_mm - np.abs(p_ax))
            head = np.zeros_like(block)
            socket = np.zeros_like(block)
            for sx in (-L - 0.4 * pitch_mm, L + 0.4 * pitch_mm):
                for sy in (-0.6 * W, 0.6 * W):
                    r = np.hypot(s_ax - sx, p_ax - sy)
                    head = np.maximum(head, edge(0.8 * dot_mm - r))
                    socket = np.maximum(socket, edge(0.3 * dot_mm - r))
            level = 0.1 + 0.6 * head * (1 - socket)
            refl = [r_ * (1 - block) + level * block for r_ in refl]
        cov = np.zeros((sc.height, sc.width), np.float32)
        for tf in sub_t:  # time samples over the exposure: motion blur
            cm = centres_mm(k + tf, k).reshape(-1, 2)
            for j in range(2 * n):
                if skip is not None and skip[2] <= k <= skip[3] and divmod(j, 2) == skip[:2]:
                    continue
                ix, iy = np.rint(cen[k].reshape(-1, 2)[j]).astype(int)
                x0, x1 = max(ix - hw, 0), min(ix + hw + 1, sc.width)
                y0, y1 = max(iy - hw, 0), min(iy + hw + 1, sc.height)
                if x1 <= x0 or y1 <= y0:
                    continue
                gx, gy = np.broadcast_arrays(
                    np.arange(x0, x1)[None, :, None, None] + ss[None, None, None, :],
                    np.arange(y0, y1)[:, None, None, None] + ss[None, None, :, None])
                gx = gx.reshape(y1 - y0, -1).astype(np.float32)
                gy = gy.reshape(y1 - y0, -1).astype(np.float32)
                mx = cv2.remap(X, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                my = cv2.remap(Y, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                inside = (mx - cm[j, 0]) ** 2 + (my - cm[j, 1]) ** 2 <= (dot_mm / 2) ** 2
                cov[y0:y1, x0:x1] += inside.reshape(y1 - y0, x1 - x0, 4, 4).mean((2, 3)) / \
                    len(sub_t)
        cov = np.minimum(cov, 1.0)
        alpha, occ_bgr, shade = (None, None, None) if sc.occluder is None else \
            _occluder_layers(sc, sc.occluder, cen[k], order, k, occ_rng, occ_turn)
        if with_cover:
            near = _dot_surroundings(sc, cen[k][order])
            amount = np.zeros((sc.height, sc.width), np.float32)
            if alpha is not None:
                amount = np.maximum(amount, alpha)
            if shade is not None:
                amount = np.maximum(amount, 1.0 - shade)
            cover.append([bool((amount[m] > 0.01).any()) for m in near])
        gain = sc.exposure * (1 + sc.flicker * np.sin(2 * np.pi * 0.37 * k)
                              + 0.3 * sc.flicker * rng.standard_normal())
        chans = []
        for c in range(3):
            lin = (gain * light * (refl[c] * (1 - cov) + sc.ink_bgr[c] * cov)).astype(np.float32)
            if shade is not None:
                lin *= shade
            if alpha is not None:  # in front of the plate, lit by the same light
                lin = lin * (1 - alpha) + (gain * occ_bgr[c]) * light * alpha
            if sc.blur > 0:
                lin = cv2.GaussianBlur(lin, (0, 0), sc.blur)
            lin = lin + np.sqrt(sc.read_noise**2 + sc.shot * np.maximum(lin, 0)) * \
                rng.standard_normal(lin.shape).astype(np.float32)
            chans.append(255.0 * np.clip(lin / 255.0, 0, 1) ** (1 / 2.2))  # gamma curve
        img = np.stack(chans, -1)
        if sc.dust:
            img *= 1.0 - sc.dust * dust[..., None]
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        frames.append(img if sc.colour else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    cen = cen[:, order]
    dist_px = np.linalg.norm(cen[:, :, 1] - cen[:, :, 0], axis=2)
    if with_cover:
        return np.stack(frames), dist_px / dist_px[0] - 1, cen, np.array(cover, bool)
    return np.stack(frames), dist_px / dist_px[0] - 1, cen


def _dot_surroundings(sc: LabScene, cen_k: np.ndarray) -> list[np.ndarray]:
    """Per cell (contract order), the pixels within 2 dot diameters of either dot's centre."""
    yy, xx = np.mgrid[0:sc.height, 0:sc.width]
    return [((xx - c[:, 0, None, None]) ** 2 + (yy - c[:, 1, None, None]) ** 2
             <= (2 * sc.dot_px) ** 2).any(0) for c in cen_k]


def _occluder_layers(sc: LabScene, oc: Occluder, cen_k: np.ndarray, order: np.ndarray, k: int,
                     rng: np.random.Generator, turn: float):
    """Frame k's occluder: its coverage alpha (h, w) and linear BGR reflectance (3,), and the
    light's shading factor (h, w), each None when absent (before ``first``, after ``last``).
    turn: the rod's or finger's direction from straight across the strip (radians)."""
    if k < oc.first or k > oc.last:
        return None, None, None
    d = sc.dot_px
    pair = int(order[oc.cell - 1])
    dot = cen_k[pair, oc.dot]
    mid = cen_k[pair].mean(0)
    axis = cen_k[order[-1]].mean(0) - cen_k[order[0]].mean(0)
    axis /= np.linalg.norm(axis)
    out = (dot - mid) / np.linalg.norm(dot - mid)  # away from the strip's axis
    e = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]]) @ out
    mask = np.zeros((sc.height, sc.width), np.float32)
    frac = (k - oc.first) / max(oc.last - oc.first, 1)

    def pt(p):
        return int(round(p[0] * 16)), int(round(p[1] * 16))

    skin = (0.38, 0.48, 0.66)  # BGR: between the ink (0.1) and the plate (0.8 to 0.9)
    if oc.kind in ("rod", "finger"):  # a round-ended bar from beyond the frame to its tip
        r = (0.4 if oc.kind == "rod" else 1.1) * d
        tip = dot + e * (oc.reach * d + r) + rng.normal(0, 0.3, 2)
        cv2.line(mask, pt(tip), pt(tip + 4 * sc.width * e), 1.0, int(round(2 * r)),
                 cv2.LINE_AA, 4)
        cv2.circle(mask, pt(tip), int(round(r * 16)), 1.0, -1, cv2.LINE_AA, 4)
        if oc.kind == "rod":  # sharp, as dark as asked
            return mask, (255.0 * (oc.grey / 255.0) ** 2.2 / sc.exposure,) * 3, None
        return cv2.GaussianBlur(mask, (0, 0), 0.25 * d), skin, None  # out of focus
    centres = cen_k.mean(1)
    ends = centres[order[0]] - 1.5 * d * axis, centres[order[-1]] + 1.5 * d * axis
    here = ends[0] + frac * (ends[1] - ends[0])
    if oc.kind == "hand":
        across = np.array([-axis[1], axis[0]])
        cv2.line(mask, pt(here - 4 * sc.width * across), pt(here + 4 * sc.width * across), 1.0,
                 int(round(3 * d)), cv2.LINE_AA, 4)
        return cv2.GaussianBlur(mask, (0, 0), 0.3 * d), skin, None
    yy, xx = np.mgrid[0:sc.height, 0:sc.width].astype(np.float32)
    pitch = float(np.median(np.linalg.norm(np.diff(centres[order], axis=0), axis=1)))
    s = 0.75 * pitch
    g = np.exp(-((xx - here[0]) ** 2 + (yy - here[1]) ** 2) / (2 * s * s))
    return None, None, (1.0 - oc.depth * g).astype(np.float32)


def _contract_order(c0: np.ndarray) -> np.ndarray:
    """Pair indices in the order of DESIGN section 4 (cell 1 first) from frame-0 centres
    (pairs, 2, 2), restated here: by x, or by y when the strip runs more vertically (within
    half a degree of 45 counts as horizontal)."""
    mid = c0.mean(1)
    span = mid[-1] - mid[0]
    horizontal = abs(span[1]) <= np.tan(np.radians(45.5)) * abs(span[0])
    return np.argsort(mid[:, 0] if horizontal else mid[:, 1])


def encode_h264(frames, path, *, fps: float = 30.0, crf: int = 23,
                keyint_s: float = 2.0, preset: str = "veryfast"):
    """Frames (an array (n, h, w[, 3]) or a sequence of (h, w[, 3]) arrays) as H.264 (yuv420p,
    B-frames, a keyframe every ``keyint_s``)."""
    import imageio_ffmpeg

    h, w = frames[0].shape[:2]
    fmt = "bgr24" if frames[0].ndim == 3 else "gray"
    gen = imageio_ffmpeg.write_frames(
        str(path), (w, h), fps=fps, codec="libx264", pix_fmt_in=fmt, pix_fmt_out="yuv420p",
        quality=None, macro_block_size=1, ffmpeg_log_level="error",
        output_params=["-crf", str(crf), "-preset", preset, "-g", str(max(1, round(keyint_s
                                                                                 * fps)))])
    gen.send(None)
    for f in frames:
        gen.send(np.ascontiguousarray(f))
    gen.close()
    return path
