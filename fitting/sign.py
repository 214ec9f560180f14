"""Does the clip decide psi's sign? The frames' evidence with their correlation in time.

Through a long lens nearly face-on the pair of tiles has an exact second solution, the mirrored
one (both tiles' poses flipped, psi of the other sign: a Necker reversal); only the faint
perspective in each frame tells them apart. ``tracking.aruco.pair_psi`` gives that per-frame
evidence as ``mirror_nats`` (the mirrored combination's cost less the chosen one's). Summed
over a clip as if the frames' errors were independent it can read as hundreds of nats, but
through lossy video the errors persist for tens of frames, so the clip holds far fewer
independent looks: the sum is worth that share of itself.

psi's sign can only be wrong for a whole stretch between the places where psi passes near
zero (there the mirrored and chosen combinations meet, and a path may cross or bounce), so the
verdict is per stretch, and the clip's is its weakest stretch's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from fitting._stats import residual_correlation

DECIDED_NATS = 10.0
"""Effective evidence (nats) a stretch needs for its sign to count as decided. The effective
number of frames comes from an autocorrelation fitted to a few independent stretches (often 3
to 6 through H.264), so it is itself rough; the margin is thin: on 92 clips of the team
renderer (face-on f 6000 px, frontal, 20 and 40 deg; lossless and H.264 crf 18 to 28) the
stretches of the wrong sign reach 7.7 nats at most and the right ones 8.0, 14.1 and above (any
threshold from 8 to 12 sorts them the same)."""
NEAR_ZERO_SD = 2.0
"""Frames where |psi| is within this many standard errors of zero separate the stretches."""
MIN_STRETCH_FRAMES = 10
"""Shorter stretches between near-zero frames are left out (a blip of psi past the band)."""


@dataclass(frozen=True)
class SignStretch:
    """One stretch of frames on one side of zero: its frame numbers (first, last inclusive),
    number of frames, the evidence summed as if independent (nats), the effective number of
    independent frames, the effective evidence (nats) and whether it decides the sign."""

    first_frame: int
    last_frame: int
    n_frames: int
    nats: float
    n_effective: float
    effective_nats: float
    decided: bool


@dataclass(frozen=True)
class SignVerdict:
    """The clip's verdict on psi's sign: ``decided`` when every stretch is (and there is at
    least one); ``effective_nats`` the weakest stretch's (NaN without a stretch); ``message``
    says why not when undecided (empty otherwise)."""

    decided: bool
    effective_nats: float
    stretches: tuple[SignStretch, ...]
    message: str


def effective_evidence(frame: ArrayLike, evidence: ArrayLike, shape: ArrayLike | None = None
                       ) -> tuple[float, float]:
    """The evidence of frames whose errors are correlated in time: (effective nats, effective
    number of independent frames).

    frame (n,) frame numbers (gaps allowed); evidence (n,) nats per frame; shape (n,) or (n, k)
    what the evidence's expected value follows (None: a constant), so that its fluctuations are
    taken about a least-squares fit of a constant plus ``shape`` (a trend of the expected
    evidence left in would read as correlated noise). The fluctuations get a
    white-plus-AR(1) autocorrelation (fitting._stats.residual_correlation); its integral
    1 + 2 sum_k rho_k is how many frames make one independent look, and the summed evidence is
    worth that share of itself (the log-likelihood ratio of a shift seen through correlated
    noise, to first order)."""
    frame = np.asarray(frame, dtype=int)
    e = np.asarray(evidence, dtype=float)
    total = float(np.sum(e))
    if e.size == 0:
        return 0.0, 0.0
    basis = np.ones((e.size, 1))
    if shape is not None:
        basis = np.column_stack([basis, np.asarray(shape, dtype=float).reshape(e.size, -1)])
    fluctuation = e - basis @ np.linalg.lstsq(basis, e, rcond=None)[0]
    # white (None) unless the lag-one autocorrelation stands out of its own sampling noise
    # (fitting._stats.white_level: a fixed level would model a short stretch's chance
    # correlation as persistent)
    found = residual_correlation(fluctuation, frame - frame.min(), np.zeros(e.size, int))
    if found is None:
        return total, float(e.size)
    autocov = found[1]
    inflation = max(float(2.0 * autocov.sum() - autocov[0]) / float(autocov[0]), 1.0)
    return total / inflation, e.size / inflation


def sign_verdict(frame: ArrayLike, psi_deg: ArrayLike, psi_stderr_deg: ArrayLike,
                 mirror_nats: ArrayLike, *, decided_nats: float = DECIDED_NATS) -> SignVerdict:
    """Whether one pair's clip decides psi's sign (all arrays (n,), one row per frame as in
    pair_psi's output for one pair; NaN rows, where a marker is missing, are left out).

    psi_deg, psi_stderr_deg: the smoothed psi and its standard error (degrees), which place
    the stretches; mirror_nats: each frame's evidence for the chosen sign (nats). A stretch is
    decided when its effective evidence reaches ``decided_nats``; evidence against the chosen
    sign (the path's trends chose it over the frames) is never decided."""
    frame = np.asarray(frame, dtype=int)
    psi = np.asarray(psi_deg, dtype=float)
    sd = np.asarray(psi_stderr_deg, dtype=float)
    e = np.asarray(mirror_nats, dtype=float)
    ok = np.isfinite(psi) & np.isfinite(sd) & np.isfinite(e)
    frame, psi, sd, e = frame[ok], psi[ok], sd[ok], e[ok]
    order = np.argsort(frame)
    frame, psi, sd, e = frame[order], psi[order], sd[order], e[order]
    away = np.abs(psi) > NEAR_ZERO_SD * sd
    # a new stretch wherever psi enters or leaves the band about zero, or changes sign
    label = np.cumsum(np.r_[True, (away[1:] != away[:-1]) | (psi[1:] * psi[:-1] < 0)])
    stretches = []
    for number in np.unique(label[away]):
        rows = np.flatnonzero(label == number)
        if rows.size < MIN_STRETCH_FRAMES:
            continue
        # the perspective that tells a tile from its mirror grows with the tilt: the expected
        # evidence with about psi squared
        eff, n_eff = effective_evidence(frame[rows], e[rows], psi[rows] ** 2)
        stretches.append(SignStretch(int(frame[rows[0]]), int(frame[rows[-1]]), int(rows.size),
                                     float(np.sum(e[rows])), n_eff, eff, eff >= decided_nats))
    if not stretches:
        return SignVerdict(False, float("nan"), (), f"no stretch of {MIN_STRETCH_FRAMES} frames "
                           f"or more with |psi| beyond {NEAR_ZERO_SD:g} standard errors of zero")
    weakest = min(stretches, key=lambda s: s.effective_nats)
    if weakest.decided:
        return SignVerdict(True, weakest.effective_nats, tuple(stretches), "")
    side = "psi's sign" if weakest.effective_nats >= 0 else "the mirrored sign"
    return SignVerdict(False, weakest.effective_nats, tuple(stretches), (
        f"frames {weakest.first_frame} to {weakest.last_frame} favour {side} by "
        f"{abs(weakest.effective_nats):.1f} nats allowing for errors correlated in time "
        f"({weakest.nats:.0f} as if independent; {weakest.n_effective:.1f} independent frames "
        f"of {weakest.n_frames}), below the {decided_nats:g} that decide"))


def sign_warning(verdict: SignVerdict, pair: int) -> str | None:
    """The warning for fit.json when a pair's sign is undecided (None when decided)."""
    if verdict.decided:
        return None
    return (f"psi sign: pair {pair}: the video does not decide psi's sign (the tiles' mirrored "
            f"poses fit almost as well, as in a nearly face-on view through a long lens): psi "
            f"may have the wrong sign there, and a snap may be a bounce or the reverse; "
            f"{verdict.message}")
