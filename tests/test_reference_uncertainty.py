"""Issue 18 §2: the references' own pose errors in the stated accuracy, and the one claim gate.

Synthetic geometry (no data): a device frame far from the scene with a large rotation, points in front of one or
two references; the first-order propagation of ``pnp.reference_pose_covariance`` is checked against what a rigid
shift of the references does exactly, against sampling, and for one capture's errors not averaging down.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.camera import Camera, project
from service.localization.gates.claim import claim_gate
from service.localization.gates.config import GateConfig
from service.localization.pnp import (
    Correspondences,
    reference_pose_covariance,
    reprojection_residuals,
    rigid_carry_jacobian,
    rigid_reference_bound,
)
from service.localization.refinement import cam_covariance_from_device
from service.localization.types import ReferenceView
from service.localization.uncertainty import (
    UncertaintyConfig,
    accuracy_radii,
    carried_reference_covariance,
    excess_over,
    joint_reference_covariance,
    psd_upper_bound,
    reference_pose_block,
    stated_covariance,
)

CAM = Camera("PINHOLE", 640, 480, (500.0, 500.0, 319.5, 239.5))
WORLD_FROM_DEVICE = Rigid3(rotvec_to_matrix([0.9, -1.4, 0.6]), [40.0, -25.0, 8.0])
# two references 3 m apart looking along +z at a wall of points 6-10 m away
REFS_CFW = [Rigid3(rotvec_to_matrix([0.0, 0.02, 0.0]), [0.0, 0.0, 0.0]),
            Rigid3(rotvec_to_matrix([0.0, -0.02, 0.0]), [-3.0, 0.0, 0.0])]


def _corr(ref_ids: tuple[int, ...], n: int = 150, seed: int = 0) -> Correspondences:
    """Exact correspondences of world points seen by ``ref_ids`` (points given in the device frame)."""
    rng = np.random.default_rng(seed)
    parts = []
    for r in ref_ids:
        c = REFS_CFW[r].inverse().t
        Xw = c + np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(6, 10, n)])
        uv, front = project(CAM, REFS_CFW[r].transform(Xw))
        assert front.all()
        Xd = WORLD_FROM_DEVICE.inverse().transform(Xw)
        parts.append(Correspondences(Xd, uv, np.full(n, r), np.zeros(n, np.int64), np.arange(n)))
    return Correspondences.concat(parts)


def _least_squares_alignment(corr: Correspondences, refs_cfw: list[Rigid3]) -> np.ndarray:
    """The least-squares alignment on perturbed references, as the right perturbation of the true one."""

    def res(x: np.ndarray) -> np.ndarray:
        T = WORLD_FROM_DEVICE @ Rigid3(rotvec_to_matrix(x[:3]), x[3:])
        return reprojection_residuals(T, corr, refs_cfw, [CAM, CAM]).reshape(-1)

    return least_squares(res, np.zeros(6), method="lm", xtol=1e-12, ftol=1e-12).x


def _block(pos_m: float, rot_deg: float) -> np.ndarray:
    return np.diag([np.radians(rot_deg) ** 2] * 3 + [pos_m**2] * 3)


def test_a_reference_shift_moves_the_alignment_by_the_shift() -> None:
    corr = _corr((0,))
    cov = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], [_block(0.5, 0.0)] * 2)
    assert cov is not None
    # at any camera of the batch: the world position moves by exactly the reference's shift, no rotation
    cam = cam_covariance_from_device(cov, Rigid3(rotvec_to_matrix([0.1, 0.2, -0.3]), [1.0, 2.0, 0.5]))
    assert np.allclose(cam[3:, 3:], 0.25 * np.eye(3), atol=1e-6)
    assert np.allclose(cam[:3, :3], 0.0, atol=1e-10)


def test_first_order_covariance_matches_re_estimated_alignments() -> None:
    """Sampled reference errors (1 cm, 0.3 deg), the alignment re-estimated on the perturbed references: its
    scatter is the first-order covariance."""
    corr = _corr((0, 1))
    blocks = [_block(0.01, 0.3)] * 2
    cov = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], blocks)
    rng = np.random.default_rng(3)
    xs = []
    for _ in range(60):
        cfw = []
        for T in REFS_CFW:
            w = T.inverse()
            d = rng.normal(0, np.radians(0.3), 3)
            cfw.append(Rigid3(rotvec_to_matrix(d) @ w.R, w.t + rng.normal(0, 0.01, 3)).inverse())
        xs.append(_least_squares_alignment(corr, cfw))
    emp = np.cov(np.array(xs).T)
    for sl in (slice(0, 3), slice(3, 6)):
        ratio = np.trace(emp[sl, sl]) / np.trace(cov[sl, sl])
        assert 0.7 < ratio < 1.4, ratio


def test_one_capture_is_not_averaged_down() -> None:
    corr = _corr((0, 1))
    blocks = [_block(0.5, 0.0)] * 2
    indep = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], blocks, ["a", "b"])
    same = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], blocks, ["a", "a"], 1.0)
    half = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], blocks, ["a", "a"], 0.5)
    unknown = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], blocks, [None, None])
    # at a camera between the two references (the device frame's origin is 47 m away)
    device_from_cam = WORLD_FROM_DEVICE.inverse() @ Rigid3(np.eye(3), np.array([-1.5, 0.0, 0.0]))
    tr = [np.trace(cam_covariance_from_device(c, device_from_cam)[3:, 3:]) for c in (indep, half, same, unknown)]
    # one capture, fully correlated: one common shift, the whole 0.5 m per axis
    assert tr[2] == pytest.approx(3 * 0.25, rel=1e-4)
    # independent (or unknown captures): averaged over the two references
    assert tr[0] < 0.7 * tr[2] and tr[3] == pytest.approx(tr[0])
    assert tr[0] < tr[1] < tr[2]
    # correlation unknown (the default): a covariance that bounds both the common and the independent case
    bound = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], blocks, ["a", "a"])
    indep_same = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], blocks, ["a", "a"], 0.0)
    assert np.allclose(indep_same, indep)
    for c in (indep, same, half):
        assert np.linalg.eigvalsh(bound - c).min() > -1e-9 * np.abs(bound).max()
    # independent shifts of two references 3 m apart tilt the alignment; a common shift does not
    assert np.trace(indep[:3, :3]) > 100 * np.trace(same[:3, :3])


def test_psd_upper_bound_is_tight_and_bounds_both() -> None:
    rng = np.random.default_rng(5)
    X, Y = rng.normal(size=(6, 6)), rng.normal(size=(6, 3))
    a, b = X @ X.T, Y @ Y.T + 1e-3 * np.eye(6)
    m = psd_upper_bound(a, b)
    for c in (a, b, 0.3 * a + 0.7 * b):
        assert np.linalg.eigvalsh(m - c).min() > -1e-9
    assert np.allclose(psd_upper_bound(a, a), a)
    assert np.trace(m) < np.trace(a + b)


def test_reference_pose_block_prefers_refined_then_stated_then_default() -> None:
    cfg = UncertaintyConfig(default_reference_position_sigma_m=0.003, default_reference_rotation_deg=0.04)
    ref = ReferenceView("r", CAM, REFS_CFW[0])
    assert np.allclose(np.diag(reference_pose_block(ref, cfg)), [np.radians(0.04) ** 2] * 3 + [0.003**2] * 3)
    ref.position_sigma_m = np.array([0.5, 0.5, 1.0])
    ref.orientation_sigma_deg = np.array([1.0, 1.0, 2.0])
    assert np.allclose(np.diag(reference_pose_block(ref, cfg)),
                       np.concatenate([np.radians([1.0, 1.0, 2.0]) ** 2, [0.25, 0.25, 1.0]]))
    refined = np.diag([1e-6] * 3 + [1e-4] * 3)
    ref.pose_covariance = refined  # type: ignore[attr-defined]
    assert np.allclose(reference_pose_block(ref, cfg), refined)


def test_joint_reference_covariance_is_psd_and_correlates_one_capture() -> None:
    b = [_block(0.5, 1.0), _block(2.0, 3.0), _block(0.1, 0.1)]
    J = joint_reference_covariance(b, ["x", "x", None], 0.7)
    assert np.linalg.eigvalsh(J).min() > -1e-12
    assert J[3, 9] == pytest.approx(0.7 * 0.5 * 2.0)
    assert np.all(J[:12, 12:] == 0)


def test_stated_covariance_scales_the_estimate_not_the_references() -> None:
    cfg = UncertaintyConfig(position_scale=2.0, rotation_scale=3.0)
    cov = np.diag([1e-6] * 3 + [1e-4] * 3)
    ref = np.diag([4e-6] * 3 + [9e-4] * 3)
    s = stated_covariance(cov, cfg, ref)
    assert np.allclose(np.diag(s), [9e-6 + 4e-6] * 3 + [4e-4 + 9e-4] * 3)
    one = UncertaintyConfig(position_scale=1.0, rotation_scale=1.0)
    assert accuracy_radii(cov, cfg, ref_cov6=ref) == accuracy_radii(s, one)
    assert stated_covariance(cov, cfg, np.full((6, 6), np.nan)) is None


def test_carried_covariance_of_one_reference_has_its_lever_arm() -> None:
    cfg = UncertaintyConfig()
    ref = ReferenceView("r", CAM, REFS_CFW[0], position_sigma_m=np.zeros(3), orientation_sigma_deg=np.full(3, 1.0))
    # a query 10 m along x from the reference: a 1 deg rotation error of the reference moves it 0.175 m in y / z
    q = Rigid3(rotvec_to_matrix([0.3, 0.1, -0.2]), np.array([10.0, 0.0, 0.0]))
    C = carried_reference_covariance(q, [ref], np.ones(1), cfg)
    assert C is not None
    Rw = q.R
    pos_world = Rw @ C[3:, 3:] @ Rw.T
    s = np.radians(1.0) * 10.0
    assert np.allclose(np.diag(pos_world), [0.0, s**2, s**2], atol=1e-9)
    assert np.allclose(Rw @ C[:3, :3] @ Rw.T, np.radians(1.0) ** 2 * np.eye(3))
    # two references of one capture: the same as one; of two captures: averaged down
    ref2 = ReferenceView("r2", CAM, REFS_CFW[0], position_sigma_m=np.zeros(3), orientation_sigma_deg=np.full(3, 1.0))
    ref.capture_id = ref2.capture_id = "drive"
    C2 = carried_reference_covariance(q, [ref, ref2], np.ones(2), cfg)
    assert np.allclose(C2, C)
    ref2.capture_id = "other"
    C3 = carried_reference_covariance(q, [ref, ref2], np.ones(2), cfg)
    assert np.allclose(C3, C / 2)


def test_claim_gate_one_decision_with_cause_checks() -> None:
    g = GateConfig()
    unc = UncertaintyConfig()
    tight = np.diag([1e-8] * 3 + [1e-6] * 3)
    d = claim_gate(tight, unc, g)
    assert d.claimed and d.reason == "" and d.position_m68 < 0.01
    # a cause check runs on an accepted pose and refuses it with its reason
    d3 = claim_gate(tight, unc, g, checks=[lambda dec: "texture-poor view" if dec.position_m68 < 1 else None])
    assert not d3.claimed and d3.cause == "texture-poor view" and d3.reason == "texture-poor view"
    assert not claim_gate(None, unc, g).claimed


def test_claim_gate_tests_the_estimate_share_for_a_wrong_pose() -> None:
    """The wrong-pose test is on the estimate's own (calibrated) share: exact references do not rescue an
    ill-determined pose, and a ~0.5 m / 1 deg reference share does not refuse a well-determined one."""
    g, unc = GateConfig(), UncertaintyConfig()
    # estimate alone 0.2 m per axis (x 2.0 calibration: 0.4 m): its 99 % radius is ~1.4 m > 0.5 m
    loose_est = np.diag([1e-8] * 3 + [0.04] * 3)
    d = claim_gate(loose_est, unc, g, np.zeros((6, 6)), "frame")
    assert not d.claimed and d.reason.startswith("frame too uncertain: P(error > 0.5 m / 5.0 deg relative to")
    assert d.position_m_limit == pytest.approx(accuracy_radii(loose_est, unc, 0.99)[0])
    # the same estimate share with the references' 0.5 m / 1 deg per axis: claimed, stating the total
    tight = np.diag([1e-8] * 3 + [1e-6] * 3)
    sfm = np.diag([np.radians(1.0) ** 2] * 3 + [0.25] * 3)
    d2 = claim_gate(tight, unc, g, sfm, "frame")
    assert d2.claimed, d2.reason
    assert d2.position_m68 == pytest.approx(accuracy_radii(tight, unc, ref_cov6=sfm)[0])
    assert 0.9 < d2.position_m68 < 1.0  # 68 % of a 3D Gaussian of 0.5 m per axis: 1.88 sigma
    assert d2.reference_position_m68 == pytest.approx(d2.position_m68, rel=0.01)
    assert d2.estimate_position_m68 < 0.01 and d2.position_m_limit < 0.01


def test_claim_gate_ceiling_refuses_what_a_phone_knows_and_names_the_references() -> None:
    g, unc = GateConfig(), UncertaintyConfig()
    tight = np.diag([1e-8] * 3 + [1e-6] * 3)
    # references off by 4 m per axis (68 % radius 7.5 m > 5 m): not a visual fix any more
    far = np.diag([np.radians(1.0) ** 2] * 3 + [16.0] * 3)
    d = claim_gate(tight, unc, g, far, "alignment", shares=False)
    assert not d.claimed and "too uncertain to be useful" in d.reason and "references' own pose errors" in d.reason
    assert d.position_m68 > g.max_stated_position_m
    assert d.reference_position_m68 == pytest.approx(d.position_m68, rel=0.01)
    # 12 deg per axis heading error: refused on rotation
    spin = np.diag([np.radians(12.0) ** 2] * 3 + [0.01] * 3)
    d2 = claim_gate(tight, unc, g, spin, "frame")
    assert not d2.claimed and d2.rotation_deg68 > g.max_stated_rotation_deg and "useful" in d2.reason
    # a ceiling raised past them claims both
    wide = g.merged({"max_stated_position_m": 10.0, "max_stated_rotation_deg": 30.0})
    assert claim_gate(tight, unc, wide, far).claimed and claim_gate(tight, unc, wide, spin).claimed


def test_anchor_repeatability_sees_only_relative_errors() -> None:
    from evaluation.bench.reference_variants import anchor_repeatability

    rng = np.random.default_rng(1)
    truth = [Rigid3(rotvec_to_matrix(rng.normal(0, 0.5, 3)), rng.normal(0, 5, 3)) for _ in range(4)]
    common = Rigid3(rotvec_to_matrix([0.0, 0.0, 0.05]), np.array([1.0, -2.0, 0.5]))
    # every frame off by the same rigid error: content placed by one is drawn at the same place by the other
    frames = [{"query_id": f"q{k % 2}", "W_est": common @ W, "W_gt": W} for k, W in enumerate(truth)]
    moves = anchor_repeatability(frames)
    assert len(moves) == 4 and np.allclose(moves, 0.0, atol=1e-9)
    # one sequence shifted by 0.3 m: every cross pair moves by 0.3 m; pairs farther than the radius are left out
    shift = Rigid3(np.eye(3), np.array([0.3, 0.0, 0.0]))
    frames[0]["W_est"] = shift @ truth[0]
    frames[2]["W_est"] = shift @ truth[2]
    for f in (1, 3):
        frames[f]["W_est"] = truth[f]
    moves = anchor_repeatability(frames)
    assert np.allclose(moves, 0.3)
    assert len(anchor_repeatability(frames, radius_m=1e-3)) == 0


def test_one_reference_moves_the_alignment_rigidly_and_a_planar_patch_amplifies_two() -> None:
    """An alignment on one reference moves exactly as that reference's error carries it (nothing amplified);
    one on a small planar patch seen by two references 3 m apart trades their independent centimetres into
    degrees (bas-relief), which the claim gate's wrong-pose test counts (``excess_over`` the rigid bound)."""
    block = _block(0.01, 0.2)
    corr = _corr((0,))
    cov = reference_pose_covariance(WORLD_FROM_DEVICE, corr, REFS_CFW, [CAM, CAM], [block] * 2)
    M = rigid_carry_jacobian(WORLD_FROM_DEVICE, REFS_CFW[0].inverse().t)
    assert np.allclose(cov, M @ block @ M.T, rtol=1e-4, atol=1e-12)
    bound = rigid_reference_bound(WORLD_FROM_DEVICE, [REFS_CFW[0].inverse().t], [block])
    assert np.abs(excess_over(cov, bound)).max() < 1e-6 * np.abs(cov).max()
    # a 0.4 m patch 8 m ahead, nearly planar (1 cm relief), seen by both references
    rng = np.random.default_rng(2)
    parts = []
    for r in (0, 1):
        Xw = np.column_stack([rng.uniform(-1.7, -1.3, 60), rng.uniform(-0.2, 0.2, 60), 8 + rng.uniform(0, 0.01, 60)])
        uv, _ = project(CAM, REFS_CFW[r].transform(Xw))
        parts.append(Correspondences(WORLD_FROM_DEVICE.inverse().transform(Xw), uv, np.full(60, r),
                                     np.zeros(60, np.int64), np.arange(60)))
    planar = Correspondences.concat(parts)
    cov2 = reference_pose_covariance(WORLD_FROM_DEVICE, planar, REFS_CFW, [CAM, CAM], [block] * 2, ["a", "b"])
    bound2 = rigid_reference_bound(WORLD_FROM_DEVICE, [T.inverse().t for T in REFS_CFW], [block] * 2)
    amp = excess_over(cov2, bound2)
    cam = WORLD_FROM_DEVICE.inverse() @ Rigid3(np.eye(3), np.array([-1.5, 0.0, 0.0]))
    rot_amp = np.degrees(np.sqrt(np.trace(cam_covariance_from_device(amp, cam)[:3, :3])))
    rot_bound = np.degrees(np.sqrt(np.trace(cam_covariance_from_device(bound2, cam)[:3, :3])))
    assert rot_amp > 5 * rot_bound, (rot_amp, rot_bound)
    # the excess is within the whole share and zero below the bound
    assert np.linalg.eigvalsh(cov2 - amp).min() > -1e-9 * np.abs(cov2).max()
    assert np.allclose(excess_over(0.5 * bound2, bound2), 0.0, atol=1e-12)
