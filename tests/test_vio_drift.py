"""Issue 20 §2: the VIO's drift between a batch's frames bends the pooled structure the batch alignment holds exact.

A batch's points are triangulated per frame, each where the VIO placed that frame; the VIO drifts (0.1° per step,
1 % of the step), so the pooled structure is rigid only up to that drift. Geometry only (exact projections, pixel
noise): a textured near-planar patch seen by one reference (the synthetic cabinet's shape) against the same
batch among points spread in depth seen by three references.
"""

from __future__ import annotations

import math

import numpy as np

from evaluation.synthetic import cam_from_world_look, vio_device_from_cam
from service.geometry import Rigid3, central_jacobian, rotvec_to_matrix
from service.localization.camera import Camera, project
from service.localization.pnp import (
    Correspondences,
    PnPConfig,
    estimate_alignment,
    own_frame_disagreement,
    reprojection_residuals,
    vio_drift_covariance,
)
from service.localization.refinement import cam_covariance_from_device
from service.localization.uncertainty import UncertaintyConfig, accuracy_radii

CAM = Camera.pinhole(535.0, 535.0, 319.5, 239.5, 640, 480)
TARGET = np.array([0.0, 0.0, 1.0])
FRAMES = 10
VIO_ROT_DEG, VIO_TRANS_FRAC = 0.1, 0.01


def _look(c: np.ndarray, target: np.ndarray = TARGET) -> Rigid3:
    d = target - c
    return cam_from_world_look(c, math.atan2(d[1], d[0]), math.atan2(d[2], math.hypot(d[0], d[1])), 0.0)


def _scene(rng: np.random.Generator, planar: bool) -> tuple[np.ndarray, list[Rigid3], list[Rigid3]]:
    """(P, 3) world points, the batch's true cam_from_world (a sideways pass 1.5 m away, 4 cm steps) and the
    references' (one beside the pass for the patch; three around it for the spread scene)."""
    if planar:  # a cabinet front facing -y: 0.5 × 0.7 m, two panels 2 cm apart
        pts = np.c_[rng.uniform(-0.25, 0.25, 400), -0.02 * (rng.uniform(size=400) > 0.5), rng.uniform(0.65, 1.35, 400)]
    else:  # a room's worth of structure: 2 m wide, 0.5–2.5 m behind the patch
        pts = np.c_[rng.uniform(-1.0, 1.0, 400), rng.uniform(0.0, 2.0, 400), rng.uniform(0.2, 1.8, 400)]
    batch = [_look(np.array([-0.18 + 0.04 * f, -1.5, 1.1 + 0.01 * f])) for f in range(FRAMES)]
    refs = [_look(np.array([0.3, -1.7, 1.2]))]
    if not planar:
        refs += [_look(np.array([-0.8, -1.2, 1.0])), _look(np.array([0.9, -1.0, 1.4]))]
    return pts, batch, refs


def _correspondences(
    rng: np.random.Generator,
    pts: np.ndarray,
    batch: list[Rigid3],
    refs: list[Rigid3],
    device_from_cams: list[Rigid3],
    pixel_sigma: float,
) -> Correspondences:
    """Each frame sees 60 of the points, placed in the device frame where the VIO put that frame
    (``device_from_cams[f] · cam_from_world_f · X``), each matched in one reference (pixels with noise)."""
    items = []
    for f, cfw in enumerate(batch):
        sel = rng.choice(len(pts), 60, replace=False)
        X_dev = device_from_cams[f].transform(cfw.transform(pts[sel]))
        r = rng.integers(len(refs), size=60)
        uv = np.zeros((60, 2))
        for k in range(len(refs)):
            uv[r == k] = project(CAM, refs[k].transform(pts[sel][r == k]))[0]
        uv += rng.normal(0, pixel_sigma, uv.shape)
        items.append(Correspondences(X_dev, uv, r.astype(np.int64), np.full(60, f, np.int64), sel.astype(np.int64)))
    return Correspondences.concat(items)


def _drift_numeric(W: Rigid3, corr: Correspondences, dfc: list[Rigid3], refs: list[Rigid3]) -> np.ndarray:
    """The same covariance by finite differences of whole sub-clouds moved rigidly (the definition)."""

    def residuals(c: Correspondences, T: Rigid3 = W) -> np.ndarray:
        return reprojection_residuals(T, c, refs, [CAM] * len(refs))

    J = central_jacobian(lambda xi: residuals(corr, W @ Rigid3(rotvec_to_matrix(xi[:3]), xi[3:])), 6, 1e-6)
    cov = np.zeros((6, 6))
    for k in range(FRAMES - 1):
        moved = corr.frame_idx > k if k >= FRAMES // 2 else corr.frame_idx <= k
        T = dfc[k + 1]

        def at(xi: np.ndarray, T: Rigid3 = T, moved: np.ndarray = moved) -> np.ndarray:
            X = corr.points_device.copy()
            X[moved] = (T @ Rigid3(rotvec_to_matrix(xi[:3]), xi[3:]) @ T.inverse()).transform(X[moved])
            return residuals(Correspondences(X, corr.points2D, corr.ref_idx, corr.frame_idx, corr.kp_idx))

        A = np.linalg.solve(J.T @ J, J.T @ central_jacobian(at, 6, 1e-6))
        step = float(np.linalg.norm((dfc[k].inverse() @ T).t))
        cov += A @ np.diag([math.radians(VIO_ROT_DEG) ** 2] * 3 + [(VIO_TRANS_FRAC * step) ** 2] * 3) @ A.T
    return cov


def _case(seed: int, planar: bool) -> tuple:
    """(batch alignment, VIO device_from_cams, true cam_from_world, references) of one drifted batch."""
    rng = np.random.default_rng([20, seed])
    pts, batch, refs = _scene(rng, planar)
    dfc = vio_device_from_cam(batch, Rigid3.identity(), rng, VIO_TRANS_FRAC, VIO_ROT_DEG)  # device = world
    corr = _correspondences(rng, pts, batch, refs, dfc, 0.5)
    est = estimate_alignment(corr, refs, [CAM] * len(refs), PnPConfig())
    assert est is not None
    return est, dfc, batch, refs


def test_drift_covariance_is_the_rigid_sub_cloud_derivative() -> None:
    """The analytic chain (point Jacobian × rigid motion of every frame beyond a step) equals finite differences
    of whole sub-clouds moved rigidly; no VIO noise, no covariance."""
    est, dfc, _, refs = _case(0, planar=True)
    inl = est.correspondences.subset(est.inlier_mask)
    cov = vio_drift_covariance(est.world_from_device, inl, dfc, refs, [CAM], VIO_ROT_DEG, VIO_TRANS_FRAC)
    num = _drift_numeric(est.world_from_device, inl, dfc, refs)
    assert cov is not None
    assert np.allclose(cov, num, rtol=1e-4, atol=1e-6 * np.abs(num).max())
    zero = vio_drift_covariance(est.world_from_device, inl, dfc, refs, [CAM], 0.0, 0.0)
    assert zero is not None and np.abs(zero).max() == 0.0


def _radii(cov: np.ndarray, mid_dfc: Rigid3) -> tuple[float, float]:
    m, d = accuracy_radii(cam_covariance_from_device(cov, mid_dfc), UncertaintyConfig(), 0.99)
    assert m is not None and d is not None
    return m, d


def test_single_reference_near_planar_view_amplifies_the_drift() -> None:
    """The same pass, the same VIO drift: where points spread in depth are seen by three references the drift
    term is about the drift itself (a few tenths of a degree at 99 %: the check costs nothing there); one
    reference on a near-planar patch turns it into a rotation radius about twice to four times as large
    (measured 2.0–4.4×, 1.1–2.4°: this geometry alone does not reach a wrong pose; the rendered cabinet's
    seed 3 does, ``tests/test_planar_gate.py``)."""
    amp = []
    for s in range(6):
        est, dfc, _, refs = _case(s, planar=True)
        inl = est.correspondences.subset(est.inlier_mask)
        mid = FRAMES // 2
        drift = vio_drift_covariance(est.world_from_device, inl, dfc, refs, [CAM], VIO_ROT_DEG, VIO_TRANS_FRAC)
        est3, dfc3, _, refs3 = _case(s, planar=False)
        inl3 = est3.correspondences.subset(est3.inlier_mask)
        drift3 = vio_drift_covariance(est3.world_from_device, inl3, dfc3, refs3, [CAM] * 3, VIO_ROT_DEG, VIO_TRANS_FRAC)
        assert drift is not None and drift3 is not None
        spread_deg = _radii(drift3, dfc3[mid])[1]
        assert spread_deg < 1.0
        amp.append(_radii(drift, dfc[mid])[1] / spread_deg)
    assert min(amp) > 1.8, amp


def test_own_frame_disagreement_sees_frames_inconsistent_with_their_pool() -> None:
    """Each frame's own points against the pooled alignment: a consistent batch (the spread scene, VIO drift only)
    agrees within a fraction of a degree in every frame; when the frames' sub-clouds carry depth errors of their
    own (each scaled about its camera by a different few per cent, as a pair's VIO baseline error does) the
    pooled alignment fits none of them, and the per-frame offsets grow."""
    est, dfc, _, refs = _case(0, planar=False)
    offs = own_frame_disagreement(est, dfc, refs, [CAM] * 3, PnPConfig())
    assert len(offs) == FRAMES
    assert max(o[2] for o in offs) < 0.5 and max(o[1] for o in offs) < 0.02
    c = est.correspondences
    X = c.points_device.copy()
    scale = 1.0 + 0.06 * np.where(np.arange(FRAMES) % 2 == 0, 1.0, -1.0)
    for f in range(FRAMES):
        centre = dfc[f].t
        X[c.frame_idx == f] = centre + scale[f] * (X[c.frame_idx == f] - centre)
    bent = Correspondences(X, c.points2D, c.ref_idx, c.frame_idx, c.kp_idx)
    est2 = estimate_alignment(bent, refs, [CAM] * 3, PnPConfig())
    assert est2 is not None
    offs2 = own_frame_disagreement(est2, dfc, refs, [CAM] * 3, PnPConfig())
    assert np.median([o[1] for o in offs2]) > 5 * max(np.median([o[1] for o in offs]), 1e-3)
