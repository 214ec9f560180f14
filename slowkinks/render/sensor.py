"""What the camera adds to an ideal image: illumination, optical blur, flicker, sensor noise."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray


def textured_background(size: tuple[int, int], rng: np.random.Generator, *, level: float = 70.0,
                        contrast: float = 12.0, grain_px: float = 6.0) -> NDArray[np.float32]:
    """A smooth random texture (a lab bench) of shape (height, width), grey levels 0..255.

    Coarse blotches of about ``8 grain_px`` plus a fine grain of about ``grain_px``; ``contrast``
    is the standard deviation of each.
    """
    width, height = size
    texture = np.zeros((height, width), np.float32)
    for scale, weight in ((8.0 * grain_px, 1.0), (grain_px, 0.6)):
        field = rng.standard_normal((height, width), dtype=np.float32)
        field = cv2.GaussianBlur(field, (0, 0), scale)
        field *= weight * contrast / max(float(field.std()), 1e-12)
        texture += field
    return texture + np.float32(level)


def illumination(size: tuple[int, int], rng: np.random.Generator, *,
                 strength: float = 0.25) -> NDArray[np.float32]:
    """A multiplicative illumination field (mean about 1): a random linear gradient and a vignette.

    ``strength`` is the peak-to-peak relative change of the gradient across the image.
    """
    width, height = size
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    xn = (x - (width - 1) / 2) / max(width, height)
    yn = (y - (height - 1) / 2) / max(width, height)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    gradient = strength * (np.cos(angle) * xn + np.sin(angle) * yn)
    vignette = 0.12 * (xn**2 + yn**2)
    return (1.0 + gradient - vignette).astype(np.float32)


def expose(image: NDArray, *, blur: float = 0.0, noise: float = 0.0, gain: float = 1.0,
           rng: np.random.Generator | None = None) -> NDArray[np.uint8]:
    """Turn an ideal image (float, grey levels) into a camera frame (uint8).

    ``gain`` multiplies the brightness (flicker), ``blur`` is the standard deviation in px of a
    Gaussian point-spread function, ``noise`` the standard deviation in grey levels of additive
    Gaussian sensor noise (needs ``rng``). Order: illumination gain, blur, noise, quantisation.
    """
    out = np.asarray(image, dtype=np.float32)
    if gain != 1.0:
        out = out * np.float32(gain)
    if blur > 0.0:
        out = cv2.GaussianBlur(out, (0, 0), blur, borderType=cv2.BORDER_REPLICATE)
    if noise > 0.0:
        if rng is None:
            raise ValueError("expose: noise > 0 needs a random generator rng")
        out = out + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def flicker_gains(n_frames: int, flicker: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """Per-frame brightness gains (n_frames,): 1 + a slow wobble + frame-to-frame jitter.

    The relative RMS of the gains about 1 is ``flicker``.
    """
    if flicker == 0.0 or n_frames == 0:
        return np.ones(n_frames)
    k = np.arange(n_frames)
    period = rng.uniform(20.0, 60.0)
    slow = np.sin(2 * np.pi * k / period + rng.uniform(0, 2 * np.pi))
    jitter = rng.standard_normal(n_frames)
    return 1.0 + flicker * (0.6 * slow * np.sqrt(2.0) + 0.8 * jitter)
