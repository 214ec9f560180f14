"""fitting.sign: the clip's verdict on psi's sign from per-frame evidence correlated in time."""

from __future__ import annotations

import numpy as np
import pytest
from correlated_noise import ar1

from fitting.sign import DECIDED_NATS, effective_evidence, sign_verdict, sign_warning


def test_effective_frames_of_ar1_evidence_match_the_analytic_count():
    """AR(1) fluctuations with lag-one correlation phi: one independent look per
    (1 + phi) / (1 - phi) frames (19 at phi = 0.9); white ones: every frame counts."""
    n = 20000
    frame = np.arange(n)
    counts = []
    for seed in (1, 2, 3):
        _, n_eff = effective_evidence(frame, 0.1 + ar1((n,), 0.9, 1.0, seed))
        counts.append(n_eff)
    assert np.mean(counts) == pytest.approx(n / 19.0, rel=0.25)
    white = np.random.default_rng(4).normal(0.1, 1.0, n)
    assert effective_evidence(frame, white) == (pytest.approx(white.sum()), n)


def sweep_through_zero(n: int = 300):
    """psi 24 cos from +24 through zero to -24 degrees, 1 degree of standard error."""
    frame = np.arange(n)
    psi = 24.0 * np.cos(np.pi * frame / (n - 1))
    return frame, psi, np.ones(n)


def test_correlated_evidence_that_sums_to_46_nats_does_not_decide():
    """The case that prompted this: 300 frames whose evidence sums to about 46 nats as if
    independent, but persists for tens of frames (lossy video): undecided, and the warning
    names the stretch; the same mean evidence in independent frames decides."""
    frame, psi, sd = sweep_through_zero()
    for seed in (5, 6, 7):
        evidence = 46.0 / 300 + ar1((300,), 0.97, 1.0, seed)
        verdict = sign_verdict(frame, psi, sd, evidence)
        assert not verdict.decided, verdict
        assert verdict.effective_nats < DECIDED_NATS
        assert len(verdict.stretches) == 2  # one each side of zero
        text = sign_warning(verdict, 1)
        assert text.startswith("psi sign: pair 1:") and "frames " in text and "nats" in text
        white = 46.0 / 300 + np.random.default_rng(seed).normal(0.0, 0.5, 300)
        assert sign_verdict(frame, psi, sd, white).decided


def test_each_side_of_zero_needs_its_own_evidence():
    """psi's sign is chosen per stretch between passes near zero (a path may cross or bounce
    there): strong evidence before the crossing says nothing of the stretch after it; evidence
    against the chosen sign is never a decision; missing frames are left out."""
    frame, psi, sd = sweep_through_zero()
    evidence = np.where(psi > 0, 50.0, 0.02) + ar1((300,), 0.5, 0.1, 8)
    verdict = sign_verdict(frame, psi, sd, evidence)
    assert not verdict.decided
    first, second = verdict.stretches
    assert first.decided and not second.decided and second.first_frame > 150
    assert str(second.first_frame) in verdict.message
    against = sign_verdict(frame, psi, sd, np.where(psi > 0, 50.0, -50.0))
    assert not against.decided and against.effective_nats < 0
    both = sign_verdict(frame, psi, sd, np.full(300, 50.0))
    assert both.decided and sign_warning(both, 1) is None
    gappy = np.where((frame > 40) & (frame < 60), np.nan, 50.0)
    assert sign_verdict(frame, psi, sd, gappy).decided
    flat = sign_verdict(frame, np.zeros(300), sd, np.full(300, 50.0))
    assert not flat.decided and "no stretch" in flat.message
