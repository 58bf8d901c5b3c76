"""The answer for a localized batch: each frame's pose through the claim gate, its own support, the references
used and the constraints the batch measured between them.

The driver (:mod:`service.localization.pipeline`) calls :func:`localized_result` last, once the batch alignment
passed its gates and was refined (and fused); a refused batch's answer is
:func:`service.localization.gates.batch.batch_failure`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..geometry import Rigid3, pose_errors
from .context import BatchContext, Support
from .gates.batch import why_no_own
from .gates.claim import claim_batch_frame
from .pnp import AlignmentEstimate
from .refinement import cam_covariance_from_device
from .types import BatchResult, FrameResult, FrameStatus

if TYPE_CHECKING:  # annotations only: the config module imports the stages, not this one
    from .pipeline_config import PipelineConfig


def localized_result(
    cfg: PipelineConfig, ctx: BatchContext, batch_est: AlignmentEstimate, gate_est: AlignmentEstimate, support: Support,
    poses: list[Rigid3], covs: list[np.ndarray | None], ref_cov: np.ndarray | None, ref_amp: np.ndarray | None,
) -> BatchResult:
    """The localized batch: each frame's pose through the claim gate, the references used, the constraints
    the batch measured between its references (for later registrations)."""
    from .registration import constraints_of_alignment  # lazy: gtsam only once a batch is localized

    n, dfc = ctx.n, ctx.device_from_cams
    mid = n // 2
    frames: list[FrameResult] = []
    refs_used: dict[str, int] = {}
    for i, fr in enumerate(ctx.batch.frames):
        T_wc = poses[i]
        cov = covs[i]
        if cov is None and gate_est is not None and gate_est.covariance is not None:
            cov = cam_covariance_from_device(gate_est.covariance, dfc[i])
        # The references' own pose errors, through the batch alignment (shared by every frame of the batch).
        cov_ref = None if cov is None or ref_cov is None else cam_covariance_from_device(ref_cov, dfc[i])
        cov_amp = None if cov is None or ref_amp is None else cam_covariance_from_device(ref_amp, dfc[i])
        decision = claim_batch_frame(cov, cfg.uncertainty, cfg.gates, cov_ref, cov_amp)
        acc_m, acc_deg = decision.position_m68, decision.rotation_deg68
        status, reason_i, n_in, ref_ids = frame_support(cfg, ctx, i, T_wc, support, refs_used)
        if not decision.claimed:
            frames.append(FrameResult(image_id=fr.image_id, status=FrameStatus.TOO_UNCERTAIN,
                                      reason=f"{decision.reason}; {reason_i}", accuracy_m=acc_m,
                                      accuracy_deg=acc_deg))
            continue
        frames.append(FrameResult(image_id=fr.image_id, status=status, reason=reason_i,
                                  cam_from_world=T_wc.inverse(), num_inliers=n_in, covariance=cov,
                                  accuracy_m=acc_m, accuracy_deg=acc_deg, reference_ids=ref_ids,
                                  reference_covariance=cov_ref))
    if not refs_used:
        inl = batch_est.correspondences.subset(batch_est.inlier_mask)
        ids, counts = np.unique(inl.ref_idx, return_counts=True)
        refs_used = {ctx.ref_id(int(r)): int(c) for r, c in zip(ids, counts, strict=True)}
    return BatchResult(
        frames=frames,
        world_from_device=poses[mid] @ dfc[mid].inverse(),
        status="localized",
        reason=f"{sum(f.status == FrameStatus.LOCALIZED for f in frames)} of {n} frames with own PnP support",
        references_used=refs_used,
        reference_constraints=constraints_of_alignment(batch_est, ctx.batch, ctx.references,
                                                       cfg.refinement.vio_rot_deg, cfg.refinement.vio_trans_frac),
    )

def frame_support(
    cfg: PipelineConfig, ctx: BatchContext, i: int, world_from_cam: Rigid3, support: Support, refs_used: dict[str, int]
) -> tuple[FrameStatus, str, int, list[str]]:
    """Frame ``i``'s own support: ``(status, reason, inliers, reference ids)``, LOCALIZED with support of its
    own, else PROPAGATED with why not; counts its references' inliers into ``refs_used``."""
    status, reason_i, n_in, ref_ids = FrameStatus.PROPAGATED, "", 0, []
    if support.joint is not None:
        n_sup, sup_refs = support.joint.get(i, (0, []))
        if n_sup >= cfg.pnp.min_inliers:
            status, n_in = FrameStatus.LOCALIZED, n_sup
            ref_ids = [ctx.ref_id(r) for r in sup_refs]
            for r in sup_refs:
                refs_used[ctx.ref_id(r)] = refs_used.get(ctx.ref_id(r), 0) + 1
        else:
            reason_i = (
                f"{n_sup} own inliers after joint refinement (< {cfg.pnp.min_inliers}); "
                + _why_no_own(cfg, ctx, i, support)
                + "; placed via the batch alignment and VIO"
            )
    elif i in support.own:
        e = support.own[i]
        dt, dr = pose_errors((e.world_from_device @ ctx.batch.frames[i].device_from_cam).inverse(),
                             world_from_cam.inverse())
        if dt <= cfg.refinement.max_frame_disagreement_m and dr <= cfg.refinement.max_frame_disagreement_deg:
            status, n_in = FrameStatus.LOCALIZED, e.num_inliers
            inl = e.correspondences.subset(e.inlier_mask)
            ids, counts = np.unique(inl.ref_idx, return_counts=True)
            ref_ids = [ctx.ref_id(int(r)) for r in ids]
            for r, c in zip(ids, counts, strict=True):
                refs_used[ctx.ref_id(int(r))] = refs_used.get(ctx.ref_id(int(r)), 0) + int(c)
        else:
            reason_i = f"own PnP disagrees with the batch by {dt:.2f} m / {dr:.1f} deg; placed via VIO"
    else:
        reason_i = _why_no_own(cfg, ctx, i, support) + "; placed via the batch alignment and VIO"
    return status, reason_i, n_in, ref_ids

def _why_no_own(cfg: PipelineConfig, ctx: BatchContext, i: int, support: Support) -> str:
    return why_no_own(cfg, bool(ctx.references), ctx.processed_set, i, support.corrs, ctx.tris,
                      ctx.neighbours)
