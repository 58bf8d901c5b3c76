"""Every reference a batch sees, not one: the batch alignment fused over per-reference alignments.

Why: the batch's RANSAC alignment keeps the largest consistent set of correspondences. When the references' own
poses disagree by more than the inlier threshold (0.5 m / 1° references at 15 m: tens of pixels), that set is one
reference's, and the answer carries that one reference's error whole. Independent reference errors average down
over the references a batch sees; one capture's common error does not — and the batch can tell them apart: each
reference alone gives an alignment that moves *rigidly* with that reference's error
(:func:`~service.localization.pnp.rigid_carry_jacobian`), so independent errors make the per-reference alignments
disagree by about their stated sigmas, a common error leaves them in agreement.

What (all covariances (6, 6) [rotation (rad), translation (m)], right perturbations; the fusion is done in the
tangent of the batch's middle camera, ``world_from_cam = world_from_device ∘ device_from_cam``, and handed back
in the device frame as the pipeline's other alignment covariances):

1. for every reference with at least ``pnp.min_inliers`` correspondences in the batch: its own alignment (LO-RANSAC
   on its correspondences alone, :func:`~service.localization.pnp.estimate_alignment`; kept only if it passes the
   claim gate's wrong-pose test on its own estimate share), ``ξ_k`` its offset from the
   pooled alignment, ``E_k`` its estimate covariance (floored with the refined middle frame's, then calibrated
   ``S · E_k · S`` as the claim gate does), ``R_k``
   the covariance its reference's stated pose error carries to it (``M_k Σ_k M_kᵀ``, rigid);
2. the fraction ``f`` of the stated reference variance that is independent between references of one capture,
   measured from their disagreement (random-effects meta-analysis, Paule-Mandel: ``f`` in [0, 1] such that
   ``Q(f) = Σ (ξ_k − ξ̄)ᵀ (E_k + f R_k)⁻¹ (ξ_k − ξ̄)`` equals its expectation ``6 (K − 1)``); the rest, ``1 − f``,
   is their common error (correlation ``1 − f``), never averaged down. References of different captures (or none)
   are independent. ``uncertainty.capture_correlation`` set: that correlation, not measured;
3. the fused offset ``ξ̂ = Σ w_k ξ_k``, ``w_k = F W_k``, ``W_k = (E_k + f_k R_k)⁻¹``, ``F = (Σ W_k)⁻¹``, after
   dropping references whose alignment is farther from it than their stated errors allow (chi-square 99.9 %,
   6 dof: wrong matches); its reference share ``A Σ_joint Aᵀ`` with ``A = [w_k M_k]`` and the references' joint
   covariance (one capture correlated ``1 − f``), its estimate share ``Σ w_k E_k w_kᵀ``.

Only where it matters and the data show it (else the pooled alignment is kept, and exact references' answers do
not change): the pipeline fuses only where the references' share of the refined middle frame's position radius
is at least ``MIN_SHARE_RATIO`` (2) times its estimate's share (:func:`reference_share_ratio`; not for exact
references — the dev scenes' truth, KITTI's RTK — whose per-reference alignments disagree by the estimates' own
unmodelled structure errors, not by their references'; nor a near-planar patch); and nothing is fused where
``Q(0)`` — the disagreement against the estimates' own noise alone
— is within its 99 % chi-square quantile (the pooled alignment already fits every reference within its noise), or
where ``Q(1)`` — against the estimates' noise plus every reference's stated error, independent — exceeds its
99.9 % quantile (the references' stated errors do not explain the disagreement: unmodelled estimate errors, or
references worse than they state; the pooled alignment's bound over common and independent errors stands).

The answer: the joint refinement still refines the batch against the pooled alignment's inliers (its shape, the
VIO, the points); the fusion moves the refined batch rigidly by ``C = T_fused · T_pooled⁻¹`` (world frame). The
frames' estimate covariance gains what that correction's own estimate noise adds, ``Σ_k c_k E_k c_kᵀ`` with
``c_k = w_k − [k ∈ pooled] E_P E_k⁻¹`` (the pooled alignment as the information-weighted mean of the references it
rests on; ``E_P`` its covariance), uncalibrated like the refinement's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ...geometry import Rigid3, matrix_to_rotvec, rotvec_to_matrix
from ..gates.batch import gate_alignment, reference_covariance
from ..pnp import AlignmentEstimate, estimate_alignment, rigid_carry_jacobian, rigid_reference_bound
from ..refinement import adjoint, cam_covariance_from_device
from ..types import ReferenceView
from ..uncertainty import (
    UncertaintyConfig,
    accuracy_radii,
    excess_over,
    joint_reference_covariance,
    reference_pose_block,
)

if TYPE_CHECKING:
    from ..pipeline_config import PipelineConfig

# chi-square quantiles: 6 dof at 99.9 % (one reference's alignment against the fused one), and the 99 % quantile
# of 6 (K - 1) dof by the Wilson-Hilferty approximation (the disagreement test)
_CHI2_6_999 = 22.458
_UNIT = UncertaintyConfig(position_scale=1.0, rotation_scale=1.0)
# Fuse (and match more candidates) only where the references' share of the refined middle frame's 68 % position
# radius is at least twice the estimate's: then a second reference, halving the references' variance, shrinks the
# stated radius by more than a quarter, and the per-reference alignments' own errors (which their covariances
# under-state where the geometry is weak: a near-planar patch, tests/test_planar_gate.py) are small against the
# references' errors the fusion averages.
MIN_SHARE_RATIO = 2.0


def _chi2_quantile(dof: int, z: float = 2.326) -> float:
    """Wilson-Hilferty approximation of the chi-square quantile (``z``: the standard normal quantile; 2.326:
    99 %); within 1 % of the exact value for ``dof`` >= 6."""
    a = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - a + z * np.sqrt(a)) ** 3)


def reference_share_ratio(est_cov: np.ndarray | None, ref_cov: np.ndarray | None, unc: UncertaintyConfig
                          ) -> float | None:
    """The references' share (``ref_cov``) of a frame's 68 % position radius over its estimate's share
    (``est_cov``, the refined frame's covariance, calibrated here; both (6, 6), one tangent space; a rotation
    error of the references moves the position over the lever arm); None when unknown. The pipeline fuses only
    from ``MIN_SHARE_RATIO`` on."""
    if est_cov is None or ref_cov is None:
        return None
    est_m, _ = accuracy_radii(est_cov, unc)
    ref_m, _ = accuracy_radii(ref_cov, _UNIT)
    if est_m is None or ref_m is None or est_m <= 0:
        return None
    return float(ref_m / est_m)


@dataclass
class FusedAlignment:
    """The batch alignment fused over its references.

    Attributes:
        world_from_device: the fused alignment.
        correction: ``world_from_device_fused · world_from_device_pooled⁻¹`` (world frame, left): what moves the
            batch refined against the pooled alignment onto the fused one.
        estimate_covariance: (6, 6) the fused alignment's estimate share (uncalibrated, device frame).
        correction_covariance: (6, 6) what the correction's estimate noise adds to a frame refined against the
            pooled alignment (uncalibrated, device frame).
        reference_covariance: (6, 6) the fused alignment's share of the references' pose errors (device frame).
        reference_amplified: (6, 6) its part beyond what one reference carries rigidly (device frame; ~0).
        info: diagnostics (references fused, the independent fraction, the disagreement statistics).
    """

    world_from_device: Rigid3
    correction: Rigid3
    estimate_covariance: np.ndarray
    correction_covariance: np.ndarray
    reference_covariance: np.ndarray
    reference_amplified: np.ndarray | None
    info: dict[str, Any] = field(default_factory=dict)


def _log(T: Rigid3) -> np.ndarray:
    return np.concatenate([matrix_to_rotvec(T.R), T.t])


def _exp(xi: np.ndarray) -> Rigid3:
    return Rigid3(rotvec_to_matrix(xi[:3]), xi[3:])


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + a.T)


def _disagreement(xi: list[np.ndarray], E: list[np.ndarray], R: list[np.ndarray], f: np.ndarray
                  ) -> tuple[float, np.ndarray, list[np.ndarray], np.ndarray]:
    """Q, the fused offset, the weights ``W_k = (E_k + f_k R_k)⁻¹`` and ``F = (Σ W_k)⁻¹``."""
    W = [np.linalg.inv(_sym(E[k] + f[k] * R[k])) for k in range(len(xi))]
    F = np.linalg.inv(_sym(sum(W)))
    mean = F @ sum(W[k] @ xi[k] for k in range(len(xi)))
    Q = float(sum((xi[k] - mean) @ W[k] @ (xi[k] - mean) for k in range(len(xi))))
    return Q, mean, W, F


def independent_fraction(xi: list[np.ndarray], E: list[np.ndarray], R: list[np.ndarray], shared: np.ndarray
                         ) -> tuple[float, float]:
    """(f, Q(0)): the fraction of the stated reference variance ``R_k`` that is independent between the
    references marked ``shared`` (one capture), from the disagreement of their alignments ``xi`` (module
    docstring, step 2; the others' ``f`` is 1); ``Q(0)`` the disagreement of all of them against the estimates'
    noise alone."""
    K = len(xi)
    dof = 6 * (K - 1)
    q0 = _disagreement(xi, E, R, np.zeros(K))[0]
    if not shared.any():
        return 1.0, q0
    q1 = _disagreement(xi, E, R, np.ones(K))[0]
    if _disagreement(xi, E, R, np.where(shared, 0.0, 1.0))[0] <= dof:
        return 0.0, q0
    if q1 >= dof:
        return 1.0, q0
    lo, hi = 0.0, 1.0
    for _ in range(40):  # Q decreases in f
        mid = 0.5 * (lo + hi)
        if _disagreement(xi, E, R, np.where(shared, mid, 1.0))[0] > dof:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi), q0


def _own_alignments(
    cfg: PipelineConfig, pooled: AlignmentEstimate, cand: list[int], ref_cfw: list[Rigid3], ref_cams: list,
    references: list[ReferenceView], mid_device_from_cam: Rigid3, floor_cov: np.ndarray | None,
    info: dict[str, Any],
) -> tuple[list[int], list[np.ndarray], list[np.ndarray], list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Each candidate reference's own alignment (module docstring, step 1), at the middle camera: (references,
    offsets ξ_k from the pooled alignment, estimate covariances (uncalibrated, floored), reference covariances
    R_k, rigid-carry maps M_k, pose blocks)."""
    unc = cfg.uncertainty
    corr = pooled.correspondences
    Ad_mid = adjoint(mid_device_from_cam.inverse())  # device-frame right perturbation -> middle camera's
    T0_inv = (pooled.world_from_device @ mid_device_from_cam).inverse()
    refs, xi, E_raw, R, M, blocks = [], [], [], [], [], []
    for r in cand:
        est = estimate_alignment(corr.subset(corr.ref_idx == r), ref_cfw, ref_cams, cfg.pnp, cfg.pnp.min_inliers)
        if est is None or est.covariance is None:
            continue
        # A reference's alignment votes only if its own data determine it as a claim needs (the claim gate's
        # wrong-pose test on its estimate share): one reference's view of a small near-planar patch does not.
        lim_m, lim_deg = accuracy_radii(cam_covariance_from_device(est.covariance, mid_device_from_cam), unc,
                                        1.0 - cfg.gates.max_wrong_probability)
        if lim_m is None or lim_deg is None or lim_m > cfg.gates.wrong_position_m or (
                lim_deg > cfg.gates.wrong_rotation_deg):
            info.setdefault("undetermined", []).append(references[r].ref_id)
            continue
        block = reference_pose_block(references[r], unc)
        Mk = Ad_mid @ rigid_carry_jacobian(est.world_from_device, ref_cfw[r].inverse().t)
        refs.append(r)
        xi.append(_log(T0_inv @ est.world_from_device @ mid_device_from_cam))
        E_k = cam_covariance_from_device(est.covariance, mid_device_from_cam)
        E_raw.append(_sym(E_k if floor_cov is None else E_k + floor_cov))
        M.append(Mk)
        blocks.append(block)
        R.append(_sym(Mk @ block @ Mk.T))
    return refs, xi, E_raw, R, M, blocks


def _fuse_robustly(
    xi: list[np.ndarray], E_raw: list[np.ndarray], R: list[np.ndarray], caps: list[str | None], S2: np.ndarray,
    unc: UncertaintyConfig, drop: list[str], info: dict[str, Any],
) -> tuple[list[int], float, float, list[float], np.ndarray, list[np.ndarray], np.ndarray]:
    """Steps 2-3 of the module docstring on the references' offsets ``xi`` (middle camera tangent), estimate
    covariances ``E_raw`` (uncalibrated; ``S2`` calibrates them), reference covariances ``R`` and captures
    ``caps``: the independent fraction ``f`` (or ``unc.capture_correlation``'s), the fused offset, and the
    reference farthest from it dropped while its chi-square exceeds 99.9 % (its id from ``drop`` listed in
    ``info["dropped"]``), down to two. Returns (kept indices, f, Q(0), their chi-squares, the fused offset (6,),
    the weights ``W_k``, ``F``)."""
    keep = list(range(len(xi)))
    f, q0 = 1.0, 0.0
    while True:
        xs = [xi[k] for k in keep]
        Es = [E_raw[k] * S2 for k in keep]
        Rs = [R[k] for k in keep]
        cs = [caps[k] for k in keep]
        shared = np.array([c is not None and cs.count(c) > 1 for c in cs])
        if unc.capture_correlation is not None:
            f = 1.0 - unc.capture_correlation
            q0 = _disagreement(xs, Es, Rs, np.zeros(len(xs)))[0]
        else:
            f, q0 = independent_fraction(xs, Es, Rs, shared)
        fk = np.where(shared, f, 1.0)
        _, mean, W, F = _disagreement(xs, Es, Rs, fk)
        # a reference whose alignment is farther from the fused one than its stated errors allow: wrong matches
        chi = [float((xs[j] - mean) @ np.linalg.solve(Es[j] + Rs[j], xs[j] - mean)) for j in range(len(keep))]
        worst = int(np.argmax(chi))
        if chi[worst] <= _CHI2_6_999 or len(keep) <= 2:
            return keep, f, q0, chi, mean, W, F
        info.setdefault("dropped", []).append(drop[keep[worst]])
        keep.pop(worst)


def _fused_shares(
    w: list[np.ndarray], keep: list[int], refs: list[int], E_raw: list[np.ndarray], M: list[np.ndarray],
    blocks: list[np.ndarray], caps: list[str | None], f: float, pooled: AlignmentEstimate,
    mid_device_from_cam: Rigid3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(6, 6) covariances at the middle camera of the fused alignment with weights ``w`` (one per kept reference
    ``keep``): its share of the references' errors ``A Σ_joint Aᵀ`` (one capture's correlated ``1 - f``), its
    estimate share ``Σ w_k E_k w_kᵀ``, and what the correction from ``pooled`` adds (module docstring)."""
    K = len(keep)
    # reference share: A Σ_joint Aᵀ, one capture's errors correlated 1 - f
    A = np.hstack([w[j] @ M[keep[j]] for j in range(K)])
    joint = joint_reference_covariance([blocks[k] for k in keep], [caps[k] for k in keep], 1.0 - f)
    ref_cam = _sym(A @ joint @ A.T)
    est_cam = _sym(sum(w[j] @ E_raw[keep[j]] @ w[j].T for j in range(K)))
    # the correction's estimate noise relative to the pooled alignment (which rests on its inlier references)
    corr = pooled.correspondences
    pooled_refs = {int(r) for r in np.unique(corr.ref_idx[pooled.inlier_mask])}
    E_P = cam_covariance_from_device(pooled.covariance, mid_device_from_cam)
    corr_cam = np.zeros((6, 6))
    for j in range(K):
        c = w[j] - (E_P @ np.linalg.inv(E_raw[keep[j]]) if refs[keep[j]] in pooled_refs else 0.0)
        corr_cam += c @ E_raw[keep[j]] @ c.T
    return ref_cam, est_cam, corr_cam


def fuse_references(
    cfg: PipelineConfig,
    pooled: AlignmentEstimate,
    ref_cfw: list[Rigid3],
    ref_cams: list,
    references: list[ReferenceView],
    mid_device_from_cam: Rigid3,
    floor_cov: np.ndarray | None = None,
) -> tuple[FusedAlignment | None, dict[str, Any]]:
    """Fuse the pooled batch alignment ``pooled`` over every reference with enough correspondences (module
    docstring). ``floor_cov``: (6, 6) uncalibrated covariance at the middle camera that every per-reference
    alignment's estimate covariance is floored with (added): the refined middle frame's, since an alignment on one
    reference's share of the batch's points is no more precise than the batch refined on all of them (a
    per-reference PnP covariance, σ² (JᵀJ)⁻¹, misses the triangulated structure's own errors: on KITTI's exact
    references their alignments disagree ~10x beyond it). Returns the fusion (None: kept pooled, with the reason
    in the diagnostics) and diagnostics."""
    unc = cfg.uncertainty
    info: dict[str, Any] = {}
    if pooled.covariance is None:
        return None, {"kept": "pooled alignment has no covariance"}
    corr = pooled.correspondences
    ids, counts = np.unique(corr.ref_idx, return_counts=True)
    cand = [int(r) for r, c in zip(ids, counts, strict=True) if c >= cfg.pnp.min_inliers]
    if len(cand) < 2:
        return None, {"kept": f"{len(cand)} reference(s) with >= {cfg.pnp.min_inliers} correspondences"}
    s = np.array([unc.rotation_scale] * 3 + [unc.position_scale] * 3)
    S2 = np.outer(s, s)
    Ad_mid = adjoint(mid_device_from_cam.inverse())  # device-frame right perturbation -> middle camera's
    Ad_back = np.linalg.inv(Ad_mid)
    T0 = pooled.world_from_device @ mid_device_from_cam
    refs, xi, E_raw, R, M, blocks = _own_alignments(cfg, pooled, cand, ref_cfw, ref_cams, references,
                                                    mid_device_from_cam, floor_cov, info)
    info["own_alignments"] = len(refs)
    if len(refs) < 2:
        return None, {**info, "kept": "fewer than two references with their own alignment"}
    caps = [references[r].capture_id for r in refs]
    keep, f, q0, chi, mean, W, F = _fuse_robustly(xi, E_raw, R, caps, S2, unc,
                                                  [references[r].ref_id for r in refs], info)
    K = len(keep)
    dof = 6 * (K - 1)
    info.update(references=[references[refs[k]].ref_id for k in keep], independent_fraction=round(f, 4),
                disagreement_q0=round(q0, 2), disagreement_dof=dof)
    if max(chi) > _CHI2_6_999:
        return None, {**info, "kept": "two references whose alignments contradict their stated errors"}
    q1 = _disagreement([xi[k] for k in keep], [E_raw[k] * S2 for k in keep], [R[k] for k in keep], np.ones(K))[0]
    info["disagreement_q1"] = round(q1, 2)
    if q0 <= _chi2_quantile(dof):
        return None, {**info, "kept": "the references agree within the estimates' own noise"}
    if q1 > _chi2_quantile(dof, 3.090):
        return None, {**info, "kept": "the references' stated errors do not explain their disagreement"}
    w = [F @ W[j] for j in range(K)]
    ref_cam, est_cam, corr_cam = _fused_shares(w, keep, refs, E_raw, M, blocks, caps, f, pooled,
                                               mid_device_from_cam)
    T_f = T0 @ _exp(mean)
    world_from_device = T_f @ mid_device_from_cam.inverse()
    correction = world_from_device @ pooled.world_from_device.inverse()
    back = lambda C: _sym(Ad_back @ C @ Ad_back.T)  # noqa: E731  (middle camera -> device frame)
    ref_dev = back(ref_cam)
    bound = rigid_reference_bound(world_from_device, [ref_cfw[refs[k]].inverse().t for k in keep],
                                  [blocks[k] for k in keep])
    info.update(offset_m=round(float(np.linalg.norm(mean[3:])), 4),
                offset_deg=round(float(np.degrees(np.linalg.norm(mean[:3]))), 4))
    return FusedAlignment(world_from_device, correction, back(est_cam), back(_sym(corr_cam)), ref_dev,
                          excess_over(ref_dev, bound), info), info


def measured_correlation(
    cfg: PipelineConfig,
    pooled: AlignmentEstimate,
    ref_cfw: list[Rigid3],
    ref_cams: list,
    references: list[ReferenceView],
    mid_device_from_cam: Rigid3,
) -> tuple[float | None, dict[str, Any]]:
    """The correlation ``1 − f`` of one capture's reference errors, measured (:func:`independent_fraction`) on
    the references the pooled alignment rests on (their own alignments, estimate covariances not floored: their
    disagreement is over-, the correlation under-stated — the cautious side); None where fewer than two of them
    have their own alignment or none share a capture. For the claim gate's wrong-pose test: how much of the
    references' mutual disagreement there is for the pooled alignment's geometry to amplify."""
    corr = pooled.correspondences
    ids, counts = np.unique(corr.ref_idx, return_counts=True)
    inl = set(int(r) for r in np.unique(corr.ref_idx[pooled.inlier_mask]))
    cand = [int(r) for r, c in zip(ids, counts, strict=True) if c >= cfg.pnp.min_inliers and int(r) in inl]
    info: dict[str, Any] = {}
    if len(cand) < 2:
        return None, info
    refs, xi, E_raw, R, _, _ = _own_alignments(cfg, pooled, cand, ref_cfw, ref_cams, references,
                                               mid_device_from_cam, None, info)
    caps = [references[r].capture_id for r in refs]
    shared = np.array([c is not None and caps.count(c) > 1 for c in caps])
    if len(refs) < 2 or not shared.any():
        return None, info
    s = np.array([cfg.uncertainty.rotation_scale] * 3 + [cfg.uncertainty.position_scale] * 3)
    f, q0 = independent_fraction(xi, [E * np.outer(s, s) for E in E_raw], R, shared)
    info.update(references=[references[r].ref_id for r in refs], independent_fraction=round(f, 4),
                disagreement_q0=round(q0, 2))
    return 1.0 - f, info


def regate_with_measured_correlation(
    cfg: PipelineConfig,
    pooled: AlignmentEstimate,
    ref_cfw: list[Rigid3],
    ref_cams: list,
    references: list[ReferenceView],
    mid_device_from_cam: Rigid3,
    n_own: int,
    n: int,
    ref_cov: np.ndarray | None,
    diag: dict[str, Any],
) -> tuple[bool, str, dict[str, Any], np.ndarray | None] | None:
    """The batch gate again, for an alignment it refused on the amplified part of its references' share, with
    one capture's correlation measured (:func:`measured_correlation`) instead of taken a priori as independent.

    Returns ``(ok, reason, gate_info, ref_amplified)`` of the re-test where it claims the alignment, else None
    (the first verdict stands). ``diag["amplification"]`` records the measurement and whether it claimed.
    ``ref_cov``: (6, 6) the alignment's share of the references' errors (device frame), unchanged by the re-test
    (the stated accuracy keeps the conservative bound)."""
    rho, diag["amplification"] = measured_correlation(cfg, pooled, ref_cfw, ref_cams, references,
                                                      mid_device_from_cam)
    if rho is None:
        return None
    unc_m = cfg.uncertainty.model_copy(update={"capture_correlation": rho})
    _, amp_m = reference_covariance(unc_m, pooled, ref_cfw, ref_cams, references)
    ok_m, reason_m, info_m = gate_alignment(cfg.gates, cfg.uncertainty, pooled, n_own, n, mid_device_from_cam,
                                            ref_cov, ref_amplified=amp_m)
    diag["amplification"]["claimed"] = ok_m
    return (ok_m, reason_m, info_m, amp_m) if ok_m else None


def apply_fusion(
    fusion: FusedAlignment, poses: list[Rigid3], covs: list[np.ndarray | None], device_from_cams: list[Rigid3],
) -> tuple[list[Rigid3], list[np.ndarray | None]]:
    """The batch refined against the pooled alignment, moved rigidly onto the fused one.

    Args:
        fusion: the fused alignment.
        poses: N world_from_cam of the refined frames.
        covs: N (6, 6) camera-frame covariances (None where a frame has none).
        device_from_cams: N device_from_cam of the frames.

    Returns:
        The N moved world_from_cam, and the covariances plus the correction's own estimate noise (the fused
        alignment's share of the references' errors is carried separately, ``fusion.reference_covariance``).
    """
    moved = [fusion.correction @ p for p in poses]
    grown = [None if c is None else c + cam_covariance_from_device(fusion.correction_covariance, device_from_cams[i])
             for i, c in enumerate(covs)]
    return moved, grown


def more_references_help(diag: dict[str, Any]) -> bool:
    """A localized first pass worth matching against more candidates because its stated accuracy is mostly its
    references' own errors, which more references average down (``batch.fusion``): its alignment was fused (the
    references' disagreement is theirs), or it could not be for want of a second reference while the references'
    share of the middle frame's 68 % position radius is at least ``MIN_SHARE_RATIO`` times the estimate's."""
    fu = diag.get("fusion") or {}
    if "references" in fu and "kept" not in fu:
        return True
    few = "reference(s) with" in fu.get("kept", "") or "fewer than two" in fu.get("kept", "")
    return few and (diag.get("reference_share_ratio") or 0.0) >= MIN_SHARE_RATIO
