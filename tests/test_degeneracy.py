"""Issue 20 §2: geometric causes of a confident wrong pose, each reproduced synthetically, and its check.

The held-out failure (a texture-poor cabinet scene: ``aliked`` claiming a batch ~8° / ~14 cm off, ``xfeat`` one
of four batches wrong) cannot be run here. Each cause the issue names is built as geometry (exact projections,
pixel noise, the error the cause brings), the batch alignment is estimated as the pipeline does
(:func:`~service.localization.pnp.estimate_alignment`, the gate's covariance with the reference term), and the
check of :mod:`service.localization.gates.degeneracy` must refuse the confident wrong case and let the sound one pass:

- too little parallax: structure triangulated from two frames 5 cm apart at 1.5 m (≈ 2°) with the VIO relative
  rotation error the VIO states (0.2° per axis: four steps of 0.1°) — the PnP (structure held exact) ends degrees
  off while its gate states a 99 % radius of 2–4°; the same error at 30 cm of baseline costs a fraction of one;
- repeated structure: the reference views hold two identical patches, the matches split between them;
- matches on edges (the aperture problem) and matches concentrated in a corner: the measured quantities.
"""

from __future__ import annotations

import math

import numpy as np

from evaluation.synthetic import cam_from_world_look
from service.geometry import Rigid3, pose_errors, rotvec_to_matrix
from service.localization.camera import Camera, image_to_normalized, project
from service.localization.gates.degeneracy import (
    DegeneracyLimits,
    competing_alignment_reason,
    concentration_reason,
    edge_reason,
    edge_share,
    inlier_spread,
    middle_cam,
    pair_rotation_covariance,
    parallax_reason,
    reference_parallax,
    reference_parallax_reason,
    structure_pose_covariance,
)
from service.localization.pnp import Correspondences, PnPConfig, estimate_alignment, reference_pose_covariance
from service.localization.triangulation import TriangulatedPoints, triangulate_dlt
from service.localization.uncertainty import UncertaintyConfig, accuracy_radii

WRONG_M, WRONG_DEG = 0.5, 5.0
CAM = Camera.pinhole(535.0, 535.0, 319.5, 239.5, 640, 480)
TARGET = np.array([0.0, 0.0, 1.0])


def _look(c: np.ndarray, target: np.ndarray, roll: float = 0.0) -> Rigid3:
    d = target - c
    return cam_from_world_look(c, math.atan2(d[1], d[0]), math.atan2(d[2], math.hypot(d[0], d[1])), roll)


def _patch(rng: np.random.Generator, n: int = 150, size=(0.5, 0.7), relief: float = 0.02) -> np.ndarray:
    """(n, 3) points on a cabinet-like front facing -y (two panels ``relief`` apart), world metres."""
    return np.c_[rng.uniform(-size[0] / 2, size[0] / 2, n), -relief * (rng.uniform(size=n) > 0.5),
                 1.0 + rng.uniform(-size[1] / 2, size[1] / 2, n)]


def _references(rng: np.random.Generator, near: np.ndarray, k: int = 4) -> list[Rigid3]:
    out = []
    for _ in range(k):
        off = rng.normal(0, 1, 3)
        out.append(_look(near + rng.uniform(0.1, 0.4) * off / np.linalg.norm(off), TARGET + rng.normal(0, 0.05, 3)))
    return out


def _corr(rows: list[tuple]) -> Correspondences:
    """Correspondences of frame 0 from rows (device point, reference pixel, reference index, keypoint)."""
    return Correspondences(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                           np.array([r[2] for r in rows]), np.zeros(len(rows), np.int64),
                           np.array([r[3] for r in rows]))


def _low_parallax_case(seed: int, baseline_m: float, vio_rot_sigma_deg: float) -> dict:
    """Two frames ``baseline_m`` apart 1.5 m from the patch; frame 1's VIO pose carries a relative rotation
    error drawn from what the VIO states (``vio_rot_sigma_deg`` per axis: 0.1° per step, 0.2° for frames four
    steps apart); the structure is triangulated from them and aligned to 4 references. Returns the PnP's true error at
    frame 0, the gate's 99 % radii (noise + reference term) and the structure check's verdict."""
    rng = np.random.default_rng([20, seed])
    P = _patch(rng)
    c0 = TARGET + np.array([0, -1.5, 0.2])
    c1 = c0 + np.array([baseline_m, 0, 0])
    T0, T1 = _look(c0, TARGET), _look(c1, TARGET, 0.01)  # cam_from_world
    wfd = Rigid3(rotvec_to_matrix(rng.normal(0, 1, 3)), rng.normal(0, 1, 3))  # world_from_device
    dfc0 = wfd.inverse() @ T0.inverse()
    err = Rigid3(rotvec_to_matrix(rng.normal(0, math.radians(vio_rot_sigma_deg), 3)), np.zeros(3))
    dfc1 = wfd.inverse() @ T1.inverse() @ err  # the VIO's (wrong) device_from_cam of frame 1
    uv0 = project(CAM, T0.transform(P))[0] + rng.normal(0, 0.3, (len(P), 2))
    uv1 = project(CAM, T1.transform(P))[0] + rng.normal(0, 0.3, (len(P), 2))
    X = triangulate_dlt(image_to_normalized(CAM, uv0), image_to_normalized(CAM, uv1), dfc0.inverse(), dfc1.inverse())
    n = len(P)
    tris = [TriangulatedPoints(np.arange(n), X, np.zeros(n), np.ones(n, np.int64), np.arange(n)),
            TriangulatedPoints.empty()]
    refs = _references(rng, (c0 + c1) / 2)
    rows = []
    for k, Tr in enumerate(refs):
        uvr, front = project(CAM, Tr.transform(P))
        uvr = uvr + rng.normal(0, 0.5, uvr.shape)
        rows += [(X[m], uvr[m], k, m) for m in np.flatnonzero(front)]
    corr = _corr(rows)
    cams = [CAM] * len(refs)
    est = estimate_alignment(corr, refs, cams, PnPConfig(max_error_px=4.0))
    assert est is not None
    inl = corr.subset(est.inlier_mask)
    unc = UncertaintyConfig()
    # every reference's pose known to 0.05 deg / 2 mm per axis ([rotation (rad), centre (m)] world axes)
    block = np.diag([math.radians(0.05) ** 2] * 3 + [0.002**2] * 3)
    ref_cov = reference_pose_covariance(est.world_from_device, inl, refs, cams, [block] * len(refs))
    gate = middle_cam(est.covariance + ref_cov, dfc0)
    lim_m, lim_deg = accuracy_radii(gate, unc, 0.99)
    cov_s, info = structure_pose_covariance(est.world_from_device, inl, tris, [uv0, uv1], [CAM, CAM], [dfc0, dfc1],
                                            refs, cams, vio_rot_sigma_deg, 0.01)
    reason, p_info = parallax_reason(gate, middle_cam(cov_s, dfc0), unc, DegeneracyLimits())
    dt, dr = pose_errors((est.world_from_device @ dfc0).inverse(), T0)
    return {"err_m": dt, "err_deg": dr, "gate_m": lim_m, "gate_deg": lim_deg, "reason": reason, **info, **p_info}


def test_low_parallax_structure_confident_wrong_is_refused() -> None:
    """5 cm of baseline at 1.5 m, a VIO relative rotation error of 0.2° per axis: without the check some PnP
    alignments are wrong (> 5°) while the gate states a 99 % radius under 5° (the held-out failure's shape:
    degrees of rotation, ~0.15 m of shift); with it, every alignment that passes is right; at 30 cm the same
    error costs under 2°."""
    low = [_low_parallax_case(s, 0.05, 0.2) for s in range(8)]
    fooled = [c for c in low if c["err_deg"] > WRONG_DEG and c["gate_deg"] < WRONG_DEG and c["gate_m"] < WRONG_M]
    assert fooled, "the low-parallax case should fool the noise + reference gate"
    for c in low + [_low_parallax_case(s, 0.3, 0.2) for s in range(8)]:
        if c["reason"] is None:
            assert c["err_deg"] <= WRONG_DEG and c["err_m"] <= WRONG_M, c
    wide = [_low_parallax_case(s, 0.3, 0.2) for s in range(8)]
    assert all(c["err_deg"] < 2.0 for c in wide)
    assert all(c["reason"] is not None for c in fooled)


def test_structure_term_shrinks_with_parallax() -> None:
    """The structure term's 68 % rotation radius falls as the baseline grows (same error model, same scene)."""
    r = [_low_parallax_case(0, b, 0.1)["structure_rotation_deg68"] for b in (0.05, 0.15, 0.6)]
    assert r[0] > 1.5 * r[1] > 0 and r[1] > r[2] and r[0] > 3 * r[2], r


def test_refined_pair_rotation_has_a_smaller_sigma() -> None:
    """A pair whose rotation is re-estimated from 150 matches (0.5 px), its baseline held: two axes are far better
    known than the VIO's 0.1°; the third (a turn that moves points along their epipolar lines, which a depth change
    does too) stays at the prior: the refinement cannot remove the error that bends the structure."""
    rng = np.random.default_rng(3)
    P = _patch(rng)
    c0 = TARGET + np.array([0, -1.5, 0.2])
    T0, T1 = _look(c0, TARGET), _look(c0 + np.array([0.2, 0, 0]), TARGET)
    xy0 = image_to_normalized(CAM, project(CAM, T0.transform(P))[0])
    xy1 = image_to_normalized(CAM, project(CAM, T1.transform(P))[0])
    cov = pair_rotation_covariance(xy0, xy1, T1 @ T0.inverse(), 535.0, 0.5, math.radians(0.1))
    sig = np.sqrt(np.linalg.eigvalsh(cov))
    assert sig[1] < 0.7 * math.radians(0.1) and sig[0] < 0.1 * math.radians(0.1)
    assert sig[2] > 0.9 * math.radians(0.1)


def _repeated_case(seed: int, copy_offset_m: float | None) -> tuple[str | None, float, float]:
    """The query batch's structure (exact) sees one patch; the references see it and, ``copy_offset_m``
    sideways, an identical copy; a repeated texture sends 45 % of the matches to the copy."""
    rng = np.random.default_rng([21, seed])
    P = _patch(rng, 200)
    wfd = Rigid3(rotvec_to_matrix(rng.normal(0, 1, 3)), rng.normal(0, 1, 3))
    Xd = wfd.inverse().transform(P)
    c0 = TARGET + np.array([0, -1.8, 0.2])
    refs = _references(rng, c0, 3)
    shift = np.array([copy_offset_m or 0.0, 0, 0])
    rows = []
    for k, Tr in enumerate(refs):
        to_copy = rng.uniform(size=len(P)) < (0.45 if copy_offset_m else 0.0)
        uvr, front = project(CAM, Tr.transform(P + shift * to_copy[:, None]))
        uvr = uvr + rng.normal(0, 0.5, uvr.shape)
        rows += [(Xd[m], uvr[m], k, m) for m in np.flatnonzero(front)]
    corr = _corr(rows)
    est = estimate_alignment(corr, refs, [CAM] * 3, PnPConfig(max_error_px=4.0))
    assert est is not None
    mid = wfd.inverse() @ _look(c0, TARGET).inverse()  # device_from_cam of a camera at c0
    reason, _ = competing_alignment_reason(est, refs, [CAM] * 3, PnPConfig(max_error_px=4.0), mid, 25,
                                           DegeneracyLimits())
    dt, dr = pose_errors((est.world_from_device @ mid).inverse(), (wfd @ mid).inverse())
    return reason, dt, dr


def test_repeated_structure_is_refused_and_a_unique_one_is_not() -> None:
    """Two identical patches 0.6 m apart: the two consensus sets are found and the batch refused (whichever won,
    it could have been the other); one patch: no competing alignment."""
    for s in range(3):
        reason, dt, _ = _repeated_case(s, 0.6)
        assert reason is not None and "repeated" in reason, (s, reason, dt)
        reason, dt, dr = _repeated_case(s, None)
        assert reason is None and dt < 0.05 and dr < 1.0, (s, reason, dt, dr)


def test_edge_share_tells_edges_from_corners() -> None:
    """A grey image with one bright rectangle: keypoints on its sides are edges, on its corners are not."""
    img = np.full((120, 160), 60.0)
    img[30:90, 40:120] = 200.0
    img += np.random.default_rng(0).normal(0, 1.0, img.shape)
    on_sides = np.array([[60.0, 30.0], [80.0, 30.0], [100.0, 89.5], [40.0, 50.0], [119.5, 70.0]])
    corners = np.array([[40.0, 30.0], [119.5, 30.0], [40.0, 89.5], [119.5, 89.5]])
    for kps, want in ((on_sides, 1.0), (corners, 0.0)):
        n = len(kps)
        inl = Correspondences(np.zeros((n, 3)), np.zeros((n, 2)), np.zeros(n, np.int64), np.zeros(n, np.int64),
                              np.arange(n))
        assert edge_share(inl, [kps], [img]) == want
    lim = DegeneracyLimits(max_edge_share=0.8)
    assert edge_reason(0.9, lim) is not None and edge_reason(0.5, lim) is None and edge_reason(None, lim) is None


def test_inlier_spread_sees_a_corner() -> None:
    """Inliers in one corner of the reference image occupy one cell of 16; spread ones most of them."""
    rng = np.random.default_rng(1)
    corner = rng.uniform([0, 0], [150, 110], (50, 2))
    spread = rng.uniform([0, 0], [640, 480], (200, 2))
    for uv, lo, hi in ((corner, 0.0, 1 / 16), (spread, 0.8, 1.0)):
        n = len(uv)
        inl = Correspondences(np.zeros((n, 3)), uv, np.zeros(n, np.int64), np.zeros(n, np.int64), np.arange(n))
        assert lo <= inlier_spread(inl, [CAM]) <= hi
    assert concentration_reason(1 / 16, DegeneracyLimits(min_spread=0.1)) is not None
    assert concentration_reason(1 / 16, DegeneracyLimits()) is None


def test_reference_parallax_of_one_and_two_views() -> None:
    """One supporting reference: 0° (a resection against a single view); two 0.3 m apart, 1.5 m from the patch:
    about 11°; a reference with fewer than 8 inliers does not count."""
    rng = np.random.default_rng(5)
    P = _patch(rng, 60)
    c0 = TARGET + np.array([0, -1.5, 0.0])
    refs = [_look(c0, TARGET), _look(c0 + np.array([0.3, 0, 0]), TARGET), _look(c0 - np.array([0.3, 0, 0]), TARGET)]
    ident = Rigid3.identity()
    for ref_idx, want, n_refs in ((np.zeros(60, np.int64), 0.0, 1),
                                  (np.r_[np.zeros(30, np.int64), np.ones(30, np.int64)], 11.4, 2),
                                  (np.r_[np.zeros(55, np.int64), np.full(5, 2)], 0.0, 1)):
        inl = Correspondences(P, np.zeros((60, 2)), ref_idx, np.zeros(60, np.int64), np.arange(60))
        angle, n = reference_parallax(inl, ident, refs)
        assert n == n_refs and abs(angle - want) < 0.5, (angle, n)
    lim = DegeneracyLimits(min_reference_parallax_deg=2.0)
    assert reference_parallax_reason(0.0, 1, lim) is not None and reference_parallax_reason(11.4, 2, lim) is None
    assert reference_parallax_reason(0.0, 1, DegeneracyLimits()) is None
