"""Issue 18 §2: the batch alignment fused over every reference it sees (``service/localization/batch/fusion.py``).

Synthetic geometry (no data): references along a street (5 m apart, looking +z at façades 10-20 m away), each
seeing its own points, observed with 0.5 px noise through the TRUE reference poses; the localizer is handed the
references with known pose errors. Independent errors must average down (the fused error falls like 1/√n) with
an honest stated covariance; one capture's common offset must not be averaged down (kept whole, and stated so).
"""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry import Rigid3, matrix_to_rotvec, rotvec_to_matrix
from service.localization.batch.fusion import (
    _chi2_quantile,
    fuse_references,
    independent_fraction,
    measured_correlation,
)
from service.localization.camera import Camera, project
from service.localization.pipeline_config import PipelineConfig
from service.localization.pnp import Correspondences, estimate_alignment
from service.localization.refinement import cam_covariance_from_device
from service.localization.types import ReferenceView
from service.localization.uncertainty import stated_covariance

CAM = Camera("PINHOLE", 1241, 376, (718.0, 718.0, 620.0, 188.0))
WORLD_FROM_DEVICE = Rigid3(rotvec_to_matrix([0.3, -1.1, 0.4]), np.array([30.0, -12.0, 5.0]))
SIGMA_M, SIGMA_DEG = 0.5, 1.0
CFG = PipelineConfig()


def _street(n_refs: int, rng: np.random.Generator, n_pts: int = 120):
    """True reference poses (cam_from_world) and each one's exact-geometry correspondences (0.5 px noise)."""
    truth, parts = [], []
    for k in range(n_refs):
        c = np.array([5.0 * k, 0.0, 0.0])
        cfw = Rigid3(rotvec_to_matrix([0.0, rng.normal(0, 0.05), 0.0]), np.zeros(3))
        cfw = Rigid3(cfw.R, -cfw.R @ c)
        Xw = c + np.column_stack([rng.uniform(-6, 6, n_pts), rng.uniform(-2, 2, n_pts), rng.uniform(10, 20, n_pts)])
        uv, front = project(CAM, cfw.transform(Xw))
        assert front.all()
        uv = uv + rng.normal(0, 0.5, uv.shape)
        Xd = WORLD_FROM_DEVICE.inverse().transform(Xw)
        parts.append(Correspondences(Xd, uv, np.full(n_pts, k), np.full(n_pts, k % 5), np.arange(n_pts)))
        truth.append(cfw)
    return truth, Correspondences.concat(parts)


def _perturb(cfw: Rigid3, d: np.ndarray, dc: np.ndarray) -> Rigid3:
    w = cfw.inverse()
    return Rigid3(rotvec_to_matrix(d) @ w.R, w.t + dc).inverse()


def _views(cfws: list[Rigid3], captures: list[str]) -> list[ReferenceView]:
    return [ReferenceView(f"r{k}", CAM, T, position_sigma_m=np.full(3, SIGMA_M),
                          orientation_sigma_deg=np.full(3, SIGMA_DEG), capture_id=captures[k])
            for k, T in enumerate(cfws)]


def _run(n_refs: int, seed: int, common: bool, captures: str):
    """One street with ``n_refs`` references whose errors are independent draws or one common draw; returns the
    pooled and fused errors at the middle camera and the fused stated covariance there."""
    rng = np.random.default_rng(seed)
    truth, corr = _street(n_refs, rng)
    draws = [(rng.normal(0, np.radians(SIGMA_DEG), 3), rng.normal(0, SIGMA_M, 3)) for _ in range(n_refs)]
    if common:
        draws = [draws[0]] * n_refs
    given = [_perturb(T, d, dc) for T, (d, dc) in zip(truth, draws, strict=True)]
    caps = [f"c{k}" for k in range(n_refs)] if captures == "own" else ["drive"] * n_refs
    refs = _views(given, caps)
    cams = [CAM] * n_refs
    pooled = estimate_alignment(corr, given, cams, CFG.pnp, CFG.gates.min_batch_inliers)
    assert pooled is not None
    mid = WORLD_FROM_DEVICE.inverse() @ Rigid3(np.eye(3), np.array([2.5 * (n_refs - 1), 0.0, 0.0]))
    fused, info = fuse_references(CFG, pooled, given, cams, refs, mid)
    true_cam = WORLD_FROM_DEVICE @ mid

    def err(T: Rigid3) -> np.ndarray:
        X = true_cam.inverse() @ T @ mid
        return np.concatenate([matrix_to_rotvec(X.R), X.t])

    out = {"pooled": err(pooled.world_from_device), "info": info, "fused": None}
    if fused is not None:
        out["fused"] = err(fused.world_from_device)
        out["stated"] = stated_covariance(cam_covariance_from_device(fused.estimate_covariance, mid), CFG.uncertainty,
                                          cam_covariance_from_device(fused.reference_covariance, mid))
    return out


@pytest.mark.parametrize("captures", ["own", "drive"])
def test_independent_reference_errors_average_down_with_an_honest_covariance(captures: str) -> None:
    """8 references with independent errors: the fused position error is ~1/√8 of one reference's, and its stated
    covariance covers it (NEES ≈ 6); in one capture the independence is measured from their disagreement."""
    pooled, fused, nees, fracs = [], [], [], []
    for seed in range(8):
        r = _run(8, seed, common=False, captures=captures)
        assert r["fused"] is not None, r["info"]
        pooled.append(np.linalg.norm(r["pooled"][3:]))
        fused.append(np.linalg.norm(r["fused"][3:]))
        nees.append(float(r["fused"] @ np.linalg.solve(r["stated"], r["fused"])))
        fracs.append(r["info"]["independent_fraction"])
    rms_p, rms_f = np.sqrt(np.mean(np.square(pooled))), np.sqrt(np.mean(np.square(fused)))
    assert rms_f < 0.55 * rms_p, (rms_f, rms_p)  # 1/sqrt(8) = 0.35 of one reference's (with estimate noise)
    assert 3.0 < np.mean(nees) < 9.0, nees  # 6 dof: the stated covariance is the fused error's
    if captures == "drive":
        assert np.median(fracs) > 0.6, fracs  # measured: mostly independent


def test_errors_fall_with_the_number_of_references() -> None:
    rms = {}
    for n in (2, 8):
        errs = []
        for seed in range(10):
            r = _run(n, 100 + seed, common=False, captures="own")
            errs.append(np.linalg.norm((r["fused"] if r["fused"] is not None else r["pooled"])[3:]))
        rms[n] = float(np.sqrt(np.mean(np.square(errs))))
    assert rms[8] < 0.8 * rms[2], rms  # sqrt(2/8) = 0.5


def test_one_captures_common_offset_is_not_averaged_down() -> None:
    """Every reference of one capture off by the same error (the same shift and the same rotation about its own
    centre, as one receiver's offset and one compass's bias): their disagreement (only what the common rotation
    does over their lever arms) shows almost no independent part, the fused error stays the common error's, and
    the stated covariance keeps it whole (0.5 m per axis: sqrt(3) x 0.5 m) and covers it."""
    nees, ratio = [], []
    for seed in range(6):
        r = _run(8, 200 + seed, common=True, captures="drive")
        assert r["fused"] is not None, r["info"]
        assert r["info"]["independent_fraction"] < 0.2, r["info"]
        stated_sd = np.sqrt(np.trace(r["stated"][3:, 3:]))
        assert stated_sd > 0.9 * np.sqrt(3) * SIGMA_M, stated_sd
        ratio.append(np.linalg.norm(r["fused"][3:]) / np.linalg.norm(r["pooled"][3:]))
        nees.append(float(r["fused"] @ np.linalg.solve(r["stated"], r["fused"])))
    assert 0.8 < np.median(ratio) < 1.2, ratio  # not averaged down
    assert 3.0 < np.mean(nees) < 10.0, nees


def test_independent_fraction_separates_common_from_independent() -> None:
    rng = np.random.default_rng(7)
    E = [np.eye(6) * 1e-4 for _ in range(6)]
    R = [np.eye(6) * 0.25 for _ in range(6)]
    shared = np.ones(6, bool)
    common = rng.normal(0, 0.5, 6)
    same = [common + rng.normal(0, 1e-2, 6) for _ in range(6)]
    f, q0 = independent_fraction(same, E, R, shared)
    assert f == 0.0 and q0 < _chi2_quantile(30)
    indep = [rng.normal(0, 0.5, 6) for _ in range(6)]
    f2, q2 = independent_fraction(indep, E, R, shared)
    assert f2 > 0.5 and q2 > _chi2_quantile(30)
    assert _chi2_quantile(30) == pytest.approx(50.89, rel=0.01)


def test_measured_correlation_of_references_that_agree() -> None:
    """References of one capture off by one common error are all inliers of the pooled alignment; their own
    alignments agree, so the correlation the claim gate re-tests the amplified share with is near 1."""
    rng = np.random.default_rng(11)
    truth, corr = _street(4, rng)
    d, dc = rng.normal(0, np.radians(0.3), 3), rng.normal(0, 0.3, 3)
    given = [_perturb(T, d, dc) for T in truth]
    refs = _views(given, ["drive"] * 4)
    pooled = estimate_alignment(corr, given, [CAM] * 4, CFG.pnp, CFG.gates.min_batch_inliers)
    assert pooled is not None and len(np.unique(corr.ref_idx[pooled.inlier_mask])) >= 2
    mid = WORLD_FROM_DEVICE.inverse() @ Rigid3(np.eye(3), np.array([7.5, 0.0, 0.0]))
    rho, info = measured_correlation(CFG, pooled, given, [CAM] * 4, refs, mid)
    assert rho is not None and rho > 0.8, info
