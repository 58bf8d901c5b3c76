"""The batch's honest-failure gates: is the batch alignment trusted, and why a frame or a batch is not claimed.

A batch alignment is claimed only with enough inliers, inlier ratio and supporting frames, and when the one claim
gate (:func:`service.localization.gates.claim.claim_gate`) accepts its covariance at the batch's middle camera
plus what the references' own pose errors add (:func:`reference_covariance`). Covariances: (6, 6), right
perturbation of ``world_from_device`` ([rotation (rad), translation (m)], device frame) unless a name says ``cam``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ...geometry import Rigid3
from ..pnp import AlignmentEstimate, Correspondences, reference_pose_covariance, rigid_reference_bound
from ..refinement import cam_covariance_from_device
from ..triangulation import TriangulatedPoints
from ..types import BatchResult, FrameResult, FrameStatus, QueryBatch, ReferenceView
from ..uncertainty import UncertaintyConfig, excess_over, reference_pose_block
from .claim import CauseCheck, ClaimDecision, claim_gate

if TYPE_CHECKING:
    from ..pipeline_config import PipelineConfig
    from .config import GateConfig


def reference_covariance(
    uncertainty: UncertaintyConfig, est: AlignmentEstimate | None, ref_cfw: list[Rigid3], ref_cams: list,
    references: list[ReferenceView],
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(6, 6) covariances of the batch alignment (device frame) due to the references' own pose errors (each
    reference's stated or refined covariance, else the config's default; one capture's errors correlated), from
    its inliers: the whole share, and its part beyond what any one of its references carries rigidly (what the
    geometry amplifies, :func:`~service.localization.pnp.rigid_reference_bound`; zero for one reference). (None,
    None) when not computed."""
    if est is None:
        return None, None
    inl = est.correspondences.subset(est.inlier_mask)
    used = [int(r) for r in np.unique(inl.ref_idx)]  # only the references the alignment rests on
    blocks = {r: reference_pose_block(references[r], uncertainty) for r in used}
    if not any(np.any(b) for b in blocks.values()):
        return None, None
    cov = reference_pose_covariance(
        est.world_from_device, inl, ref_cfw, ref_cams, blocks, {r: references[r].capture_id for r in used},
        uncertainty.capture_correlation,
    )
    if cov is None:
        return None, None
    if len(used) == 1:
        return cov, None  # one reference: its error moves the alignment rigidly, nothing is amplified
    bound = rigid_reference_bound(est.world_from_device, [ref_cfw[r].inverse().t for r in used],
                                  [blocks[r] for r in used])
    return cov, excess_over(cov, bound)


@dataclass
class AlignmentVerdict:
    """The batch gate's answer.

    Attributes:
        ok: the batch alignment is trusted.
        reason: why not ("" when trusted).
        info: the gate's numbers (JSON-compatible diagnostics).
        decision: the claim gate's decision on the alignment's covariance (None: no covariance).
        refused_on_wrong_pose: the verdict is the claim gate's wrong-pose test (determined by the data relative
            to the references), not a count, the ceiling or a degenerate covariance.
    """

    ok: bool
    reason: str
    info: dict[str, Any]
    decision: ClaimDecision | None = None
    refused_on_wrong_pose: bool = False


def gate_alignment(
    g: GateConfig, uncertainty: UncertaintyConfig, est: AlignmentEstimate | None, n_own: int, n: int,
    mid_device_from_cam: Rigid3, ref_cov: np.ndarray | None = None, checks: Sequence[CauseCheck] = (),
    ref_amplified: np.ndarray | None = None,
) -> tuple[bool, str, dict[str, Any]]:
    """Is the batch alignment trusted: ``(ok, reason, info)`` of :func:`alignment_verdict` (same arguments)."""
    v = alignment_verdict(g, uncertainty, est, n_own, n, mid_device_from_cam, ref_cov, checks, ref_amplified)
    return v.ok, v.reason, v.info


def alignment_verdict(
    g: GateConfig, uncertainty: UncertaintyConfig, est: AlignmentEstimate | None, n_own: int, n: int,
    mid_device_from_cam: Rigid3, ref_cov: np.ndarray | None = None, checks: Sequence[CauseCheck] = (),
    ref_amplified: np.ndarray | None = None,
) -> AlignmentVerdict:
    """Is the batch alignment trusted? ``n_own``: frames whose own support passes ``pnp.min_inliers``;
    ``mid_device_from_cam``: the batch's middle frame, where the alignment's uncertainty is evaluated;
    ``ref_cov``: the alignment's covariance due to reference pose errors (device frame); ``ref_amplified``: its
    part beyond a rigid carry (:func:`reference_covariance`); ``checks``: cause checks of the claim gate."""
    if est is None:
        return AlignmentVerdict(False, "no alignment with enough inliers", {})
    inl = est.correspondences.subset(est.inlier_mask)
    frames, counts = np.unique(inl.frame_idx, return_counts=True)
    supporting = int(np.sum(counts >= g.min_frame_support))
    ratio = est.num_inliers / max(len(est.correspondences), 1)
    info: dict[str, Any] = {
        "batch_inliers": est.num_inliers,
        "correspondences": len(est.correspondences),
        "inlier_ratio": round(ratio, 4),
        "supporting_frames": supporting,
        "frames_with_own_pnp": n_own,
        "residual_rms_px": round(est.residual_rms_px, 3),
    }
    decision = None
    if est.covariance is not None:
        info["device_origin_position_sigma_m"] = float(np.sqrt(max(np.trace(est.covariance[3:, 3:]), 0)))
        # At the batch's middle camera, not at the device frame's origin: that origin is arbitrary (VIO
        # frames start anywhere), and a rotation uncertainty moves it by its lever arm.
        cov_c = cam_covariance_from_device(est.covariance, mid_device_from_cam)
        cov_r = None if ref_cov is None else cam_covariance_from_device(ref_cov, mid_device_from_cam)
        cov_a = None if ref_amplified is None else cam_covariance_from_device(ref_amplified, mid_device_from_cam)
        decision = claim_gate(cov_c, uncertainty, g, cov_r, "alignment", checks, ref_amplified=cov_a)
        info.update(decision.info())
    if est.num_inliers < g.min_batch_inliers:
        return AlignmentVerdict(False, f"batch alignment has {est.num_inliers} inliers < {g.min_batch_inliers}",
                                info, decision)
    if ratio < g.min_inlier_ratio:
        return AlignmentVerdict(False, f"inlier ratio {ratio:.2f} < {g.min_inlier_ratio}", info, decision)
    if supporting < min(g.min_supporting_frames, n) and not n_own:
        return AlignmentVerdict(
            False, f"{supporting} frames support the alignment, need {g.min_supporting_frames}", info, decision
        )
    if decision is None:
        return AlignmentVerdict(False, "alignment covariance is degenerate", info)
    if not decision.claimed:
        return AlignmentVerdict(False, decision.reason, info, decision, decision.refused_on_wrong_pose)
    return AlignmentVerdict(True, "", info, decision)


Retest = Callable[[np.ndarray | None], "tuple[bool, str, dict[str, Any], np.ndarray | None] | None"]


def gate_batch(
    cfg: PipelineConfig, est: AlignmentEstimate | None, n_own: int, n: int, mid_device_from_cam: Rigid3,
    ref_cfw: list[Rigid3], ref_cams: list, references: list[ReferenceView], retest: Retest,
) -> tuple[bool, str, dict[str, Any], np.ndarray | None, np.ndarray | None]:
    """The batch alignment's claim, the one call of the driver: ``(ok, reason, info, ref_cov, ref_amp)``.

    The references' share of the alignment's uncertainty (:func:`reference_covariance`, device frame, (6, 6)
    each), then :func:`alignment_verdict` at the batch's middle camera. An alignment refused by the wrong-pose
    test on what the pooled geometry amplifies of its references' errors, taken a priori as independent within
    their capture (``uncertainty.capture_correlation`` None), is tested again with that correlation measured:
    ``retest(ref_cov)`` (the measurement, :func:`service.localization.batch.fusion.regate_with_measured_correlation`)
    returns ``(ok, reason, info, ref_amp)`` where it claims the alignment, else None (the first verdict stands)."""
    ref_cov, ref_amp = reference_covariance(cfg.uncertainty, est, ref_cfw, ref_cams, references)
    v = alignment_verdict(cfg.gates, cfg.uncertainty, est, n_own, n, mid_device_from_cam, ref_cov,
                          ref_amplified=ref_amp)
    ok, reason, info = v.ok, v.reason, v.info
    a_priori = cfg.uncertainty.capture_correlation is None
    if v.refused_on_wrong_pose and ref_amp is not None and est is not None and a_priori:
        regated = retest(ref_cov)
        if regated is not None:
            ok, reason, info, ref_amp = regated
    return ok, reason, info, ref_cov, ref_amp


def why_no_own(
    cfg: PipelineConfig, has_references: bool, processed: set[int], i: int, corrs: list[Correspondences],
    tris: list[TriangulatedPoints], neighbours: list[list[int]],
) -> str:
    """Why frame ``i`` has no support of its own (a :class:`FrameStatus` value, with detail)."""
    if not has_references:
        return FrameStatus.NO_CANDIDATES.value
    if i not in processed:
        return f"not processed (features.max_frames={cfg.features.max_frames})"
    if not neighbours[i]:
        return FrameStatus.NO_NEIGHBOUR.value
    if len(tris[i]) < cfg.triangulation.min_points:
        return f"{FrameStatus.TOO_FEW_TRIANGULATED.value} ({len(tris[i])})"
    if len(corrs[i]) < cfg.pnp.min_inliers:
        return f"{FrameStatus.TOO_FEW_MATCHES.value} ({len(corrs[i])} correspondences)"
    return FrameStatus.TOO_FEW_INLIERS.value


def batch_failure(
    cfg: PipelineConfig,
    has_references: bool,
    processed: set[int],
    batch: QueryBatch,
    corrs: list[Correspondences],
    tris: list[TriangulatedPoints],
    neighbours: list[list[int]],
    reason: str,
) -> BatchResult:
    """The answer for a batch that is not localized: every frame with its own reason and the batch's."""
    frames = []
    for i, fr in enumerate(batch.frames):
        why = why_no_own(cfg, has_references, processed, i, corrs, tris, neighbours)
        status = FrameStatus(why.split(" ")[0]) if why.split(" ")[0] in FrameStatus._value2member_map_ else None
        if status is None or status == FrameStatus.TOO_FEW_INLIERS:
            status = FrameStatus.BATCH_NOT_LOCALIZED
        frames.append(FrameResult(fr.image_id, status, f"{why}; batch: {reason}"))
    return BatchResult(frames=frames, world_from_device=None, status="not_localized", reason=reason)
