"""The single-image pose refined: jointly with its inlier points against the fixed references, or the RANSAC pose
with a covariance that treats the points as exact.

The joint refinement removes the bias of treating triangulated points as exact and gives the pose's marginal
covariance with the structure's uncertainty included (:func:`~service.localization.batch.structure.
bundle_adjust_batch` on one frame, no VIO); two-view pair points (:mod:`.pairs`) and more reference views
(:func:`.structure.more_reference_views`) join it when enabled. Frames: the references' world frame;
covariances (6, 6), right perturbation of ``world_from_cam`` ([rotation (rad), translation (m)]).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ...geometry import Rigid3
from ..batch.structure import Observations, bundle_adjust_batch
from ..features.base import Features
from ..pnp import Correspondences, alignment_covariance
from ..refinement import adjoint
from ..types import QueryFrame, ReferenceView
from .pairs import pair_points, point_sources, pose_covariance_and_agreement, reference_clusters, with_pair_points
from .structure import more_reference_views

if TYPE_CHECKING:
    from .localizer import SingleImageConfig

# (query features, candidates, their features, query-candidate matches), for the pair points and extra views.
Pairs = tuple[Features, Sequence[int], Sequence[Features], Sequence[Any]]


def joint_refinement(
    cfg: SingleImageConfig,
    frame: QueryFrame,
    world_from_cam: Rigid3,
    sub: np.ndarray,
    q_uv_inl: np.ndarray,
    tr: np.ndarray,
    references: Sequence[ReferenceView],
    pairs: Pairs | None,
    gates: dict[str, Any],
) -> tuple[Rigid3, np.ndarray | None, int]:
    """Refine the RANSAC pose and its inlier points together against the fixed references.

    Args:
        cfg: the stage config.
        frame: the query.
        world_from_cam: the RANSAC pose.
        sub: (P, 11) the inlier rows of ``tr`` (each point is seen by the query and two references).
        q_uv_inl: (P, 2) their query pixels.
        tr: every 2D-3D row (query keypoint, point, two reference observations), inliers or not.
        references: the posed references.
        pairs: the query-candidate matches for the pair points and more views, or None.
        gates: the gate values, filled in here (pair points, pixel sigmas, agreement, residual RMS).

    Returns:
        The refined pose, its covariance (None when degenerate) and the 2D-3D points still inliers after it.
    """
    thr = cfg.pnp.max_error_px
    P = len(sub)
    pts3, q_obs, r_obs, pp = _points_and_observations(
        cfg, frame, world_from_cam, sub, q_uv_inl, tr, references, pairs, gates
    )
    ref_cfw, ref_cams = [r.cam_from_world for r in references], [r.camera for r in references]
    ba = bundle_adjust_batch(
        [world_from_cam],
        pts3,
        q_obs,
        [frame.camera],
        r_obs,
        ref_cfw,
        ref_cams,
        [],
        np.zeros((0, 6)),
        cfg.huber_px,
        cfg.ba_iterations,
    )
    q_ok = ba.query_residual_px[:P] <= thr
    r_ok = (ba.ref_residual_px[:P] <= thr) & (ba.ref_residual_px[P : 2 * P] <= thr)
    n_in = int((q_ok & r_ok).sum())
    if len(pp):
        p_ok = (ba.query_residual_px[P:] <= thr) & (ba.ref_residual_px[2 * P : 2 * P + len(pp)] <= thr)
        gates["pair_inliers"] = int(p_ok.sum())
    gates["pixel_sigma_px"] = round(float(ba.pixel_sigma_px), 3)
    world_from_cam, cov = ba.world_from_cams[0], ba.covariances[0]
    group = (np.arange(len(pts3)) >= P).astype(np.int64)
    cov_g, sigmas, agreement = pose_covariance_and_agreement(
        world_from_cam,
        frame.camera,
        ba.points_world,
        q_obs.uv,
        r_obs.point,
        r_obs.view,
        r_obs.uv,
        ref_cfw,
        ref_cams,
        group,
        point_sources(sub, pp, len(references)),
        cfg.huber_px,
        min_ratio_to_first=cfg.pair_sigma_min_ratio,
        min_points=cfg.agreement_min_points,
    )
    if len(pp):
        cov = cov_g
        gates["pixel_sigma_px_by_group"] = [round(x, 3) for x in sigmas]
    if agreement is not None:
        gates["agreement_sources"] = agreement.groups
        gates["agreement_variance_factor"] = round(agreement.variance_factor, 3) if agreement.groups >= 2 else None
    _cluster_agreement(cfg, frame, world_from_cam, ba.points_world, q_obs, r_obs, sub, pp, references, group, gates)
    gates["refined_ref_rms_px"] = round(float(np.sqrt(np.mean(ba.ref_residual_px**2))), 3)
    return world_from_cam, cov, n_in


def _cluster_agreement(
    cfg: SingleImageConfig,
    frame: QueryFrame,
    world_from_cam: Rigid3,
    points_world: np.ndarray,
    q_obs: Observations,
    r_obs: Observations,
    sub: np.ndarray,
    pp: np.ndarray,
    references: Sequence[ReferenceView],
    group: np.ndarray,
    gates: dict[str, Any],
) -> None:
    """When ``cfg.cluster_gap_ratio`` is set: the sources' agreement with the references of one cluster as one
    source (:func:`.pairs.reference_clusters`, link distance ``cluster_gap_ratio`` times the used references'
    median spacing), recorded in ``gates["cluster_sources"]``, ``gates["cluster_variance_factor"]`` (None with
    fewer than two) and used by the gate in place of the per-pair factor (``gates["agreement_variance_factor"]``;
    the per-pair one kept as ``gates["pair_variance_factor"]``). Measured, not taken: bench/README.md, "Session 9
    — si2" (the wrong gap frames' clusters agree on their pose). None: nothing computed."""
    if cfg.cluster_gap_ratio is None:
        return
    ratio = cfg.cluster_gap_ratio
    centres = np.array([r.cam_from_world.inverse().t for r in references], np.float64).reshape(-1, 3)
    used = np.concatenate([sub[:, 5], sub[:, 8], pp[:, 4] if len(pp) else np.zeros(0)]).astype(np.int64)
    cluster = reference_clusters(centres, used, ratio)
    _, _, ag = pose_covariance_and_agreement(
        world_from_cam, frame.camera, points_world, q_obs.uv, r_obs.point, r_obs.view, r_obs.uv,
        [r.cam_from_world for r in references], [r.camera for r in references], group,
        point_sources(sub, pp, len(references), cluster), cfg.huber_px,
        min_ratio_to_first=cfg.pair_sigma_min_ratio, min_points=cfg.agreement_min_points,
    )
    gates["clusters"] = int(cluster.max(initial=-1)) + 1
    lam = None if ag is None or ag.groups < 2 else round(ag.variance_factor, 3)
    gates["cluster_sources"] = 0 if ag is None else ag.groups
    gates["cluster_variance_factor"] = lam
    gates["pair_variance_factor"] = gates.get("agreement_variance_factor")
    gates["agreement_variance_factor"] = lam


def _points_and_observations(
    cfg: SingleImageConfig,
    frame: QueryFrame,
    world_from_cam: Rigid3,
    sub: np.ndarray,
    q_uv_inl: np.ndarray,
    tr: np.ndarray,
    references: Sequence[ReferenceView],
    pairs: Pairs | None,
    gates: dict[str, Any],
) -> tuple[np.ndarray, Observations, Observations, np.ndarray]:
    """The refinement's points and observations: the P inlier 2D-3D points (query + two references each), then
    the pair points (``pair_constraints``) and the other candidates that also see a point (``more_views``).

    Returns:
        (P', 3) points (world), query and reference observations, and the (M, 7) pair points' rows.
    """
    thr = cfg.pnp.max_error_px
    P = len(sub)
    pts = np.arange(P)
    q_obs = Observations(pts, np.zeros(P, np.int64), q_uv_inl)
    r_obs = Observations(
        np.concatenate([pts, pts]),
        np.concatenate([sub[:, 5], sub[:, 8]]).astype(np.int64),
        np.concatenate([sub[:, 6:8], sub[:, 9:11]]),
    )
    pts3 = sub[:, 1:4]
    pp = np.zeros((0, 7))
    if pairs is not None and cfg.max_pair_points > 0:
        qf, cands, rfeats, matches = pairs
        pp = pair_points(
            qf.keypoints,
            frame.camera,
            world_from_cam,
            cands,
            rfeats,
            matches,
            references,
            tr[:, 0].astype(np.int64),
            cfg.pair_triangulation,
        )[: cfg.max_pair_points]
        pts3, q_obs, r_obs = with_pair_points(pts3, q_obs, r_obs, qf.keypoints, pp)
    gates["pair_points"] = int(len(pp))
    if pairs is not None and cfg.more_views:
        qf, cands, rfeats, matches = pairs
        q_kp = np.concatenate([sub[:, 0], pp[:, 0]]).astype(np.int64)
        extra = more_reference_views(pts3, q_kp, r_obs, cands, rfeats, matches, references, thr)
        gates["more_views"] = int(len(extra.point))
        r_obs = Observations(
            np.concatenate([r_obs.point, extra.point]),
            np.concatenate([r_obs.view, extra.view]),
            np.concatenate([r_obs.uv, extra.uv]),
        )
    return pts3, q_obs, r_obs, pp


def claim_sigma_scale(cfg: SingleImageConfig, gates: dict[str, Any]) -> float:
    """The factor on the refined pose's covariance (standard deviations) before the claim gate, recorded in
    ``gates["sigma_scale"]``: ``cfg.verified_sigma_scale`` when at least ``cfg.verified_min_views`` observations of
    the pose's points by a third reference (``gates["more_views"]``) check its structure, else ``cfg.sigma_scale``
    (a chance reference-reference match consistent along one pair's epipolar line is not so in a third view).
    """
    checked = cfg.verified_sigma_scale is not None and gates.get("more_views", 0) >= cfg.verified_min_views
    scale = float(cfg.verified_sigma_scale if checked and cfg.verified_sigma_scale is not None else cfg.sigma_scale)
    gates["sigma_scale"] = scale
    return scale


def pnp_covariance(frame: QueryFrame, cam_from_world: Rigid3, inliers: Correspondences) -> np.ndarray | None:
    """(6, 6) covariance of the RANSAC pose (right perturbation of ``world_from_cam``) from its inliers, the points
    held exact; None when degenerate."""
    cov_xi, _ = alignment_covariance(cam_from_world, inliers, [Rigid3.identity()], [frame.camera])
    if cov_xi is None:
        return None
    # Right perturbation of cam_from_world (ξ) -> of world_from_cam: η = -Ad(cam_from_world) ξ.
    A = adjoint(cam_from_world)
    return A @ cov_xi @ A.T
