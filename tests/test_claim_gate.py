"""The claim decisions of ``service/localization/gates/``, on covariances alone (no scene, no pipeline).

Every caller (the batch's frames in ``answer.py``, the single image, the batch alignment) acts on one verdict of
the gates; these tests pin what each verdict says for a covariance that is tight, too wide, degenerate, or
contradicted by a measured cause.
"""

from __future__ import annotations

import numpy as np

from service.localization.gates.claim import claim_batch_frame, claim_gate, claim_single_image
from service.localization.gates.config import GateConfig
from service.localization.uncertainty import UncertaintyConfig

UNC = UncertaintyConfig()
GATES = GateConfig()


def _cov(rot_deg: float, pos_m: float) -> np.ndarray:
    """(6, 6) diagonal covariance [rotation (rad), translation (m)] with the given sigma per axis."""
    return np.diag([np.radians(rot_deg) ** 2] * 3 + [pos_m**2] * 3)


def test_tight_pose_is_claimed_and_a_wide_one_refused_on_the_wrong_pose_test() -> None:
    ok = claim_gate(_cov(0.05, 0.01), UNC, GATES)
    assert ok.claimed and not ok.refused_on_wrong_pose
    wide = claim_gate(_cov(0.05, 1.0), UNC, GATES, what="alignment")
    assert not wide.claimed and wide.refused_on_wrong_pose
    assert wide.reason.startswith("alignment too uncertain: P(error >")
    assert wide.position_m_limit is not None and wide.position_m_limit > GATES.wrong_position_m


def test_ceiling_refusal_is_not_a_wrong_pose_refusal() -> None:
    """A pose determined by the data (tight estimate) under references whose own errors exceed the ceiling."""
    d = claim_gate(_cov(0.05, 0.01), UNC, GATES, ref_cov=_cov(0.1, 20.0))
    assert not d.claimed and not d.refused_on_wrong_pose
    assert "too uncertain to be useful" in d.reason and "references' own pose errors alone" in d.reason


def test_a_frame_without_accuracy_keeps_the_batch_claim() -> None:
    d = claim_batch_frame(None, UNC, GATES)
    assert d.claimed and d.position_m68 is None and d.reason == ""
    wide = claim_batch_frame(_cov(0.05, 1.0), UNC, GATES)
    assert not wide.claimed and wide.position_m68 is not None and wide.reason.startswith("frame too uncertain")


def test_single_image_epipolar_rotation_is_compared_to_the_gate_radius() -> None:
    cov = _cov(0.5, 0.02)
    free = claim_single_image(cov, UNC, GATES, None)
    assert free.claimed and free.rotation_deg_limit is not None
    within = claim_single_image(cov, UNC, GATES, None, 0.5 * free.rotation_deg_limit)
    assert within.claimed
    beyond = claim_single_image(cov, UNC, GATES, None, 2.0 * free.rotation_deg_limit)
    assert not beyond.claimed and beyond.cause == beyond.reason
    assert beyond.reason.startswith("structure contradicts the epipolar geometry")


def test_single_image_degenerate_covariance_is_refused_without_accuracy() -> None:
    d = claim_single_image(np.full((6, 6), np.nan), UNC, GATES, None)
    assert not d.claimed and d.reason == "pose covariance is degenerate" and d.position_m68 is None
