"""The batch's joint refinement: every query pose and the consensus points against the fixed references.

After the batch alignment passed the gates, its inlier points (one per frame keypoint, observed in the keypoint's
frame and its neighbour, and in the references) and every frame's pose are refined together, with the VIO
relative poses as factors (:func:`service.localization.batch.structure.bundle_adjust_batch`, two passes: the second on
the inliers of the first). Frames: ``world_from_cam`` in the references' world, OpenCV camera axes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from ...geometry import Rigid3
from ..features.base import FeatureBackend
from ..pnp import AlignmentEstimate, Correspondences
from ..triangulation import TriangulatedPoints
from ..types import QueryBatch
from .structure import JointResult, Observations, bundle_adjust_batch, merge_tracks

if TYPE_CHECKING:
    from ..pipeline_config import PipelineConfig


def joint_refine(
    cfg: PipelineConfig,
    backend: FeatureBackend,
    batch: QueryBatch,
    est: AlignmentEstimate,
    tris: list[TriangulatedPoints],
    kps: list[np.ndarray],
    ref_cfw: list[Rigid3],
    ref_cams: list,
    diag: dict[str, Any],
) -> tuple[list[Rigid3], list[np.ndarray | None], dict[int, tuple[int, list[int]]]] | None:
    """Bundle adjustment of all query poses + the consensus points against the fixed references.

    Args:
        cfg: the pipeline's config (``refinement``, ``pnp``, ``uncertainty``).
        backend: the feature backend (its ``processing_scale`` puts the pixel floor in original pixels).
        batch: the query batch (``device_from_cam`` of each frame, VIO sigmas).
        est: the accepted batch alignment (``world_from_device`` and its inlier correspondences).
        tris: per frame, its triangulated keypoints (device frame) and their neighbour observations.
        kps: per frame, (N_f, 2) keypoints in image pixels.
        ref_cfw: per used reference, its fixed ``cam_from_world``.
        ref_cams: per used reference, its intrinsics.
        diag: filled with the refinement's numbers under ``"joint"``.

    Returns:
        Per-frame ``world_from_cam`` poses, (6, 6) covariances (right perturbation, [rotation (rad), translation
        (m)]) and own support {frame: (inlier reference observations, reference indices)}; None without inliers.
    """
    dfc = [f.device_from_cam for f in batch.frames]
    corr = est.correspondences.subset(est.inlier_mask)
    if len(corr) == 0:
        return None
    obs = _observations(corr, tris, kps, est.world_from_device)
    if cfg.refinement.ba_tracks:
        obs = _Obs(*merge_tracks(obs.q, obs.r, obs.src, obs.X_w))
    meas, sig = _vio_factors(cfg, batch, dfc)
    cams = [f.camera for f in batch.frames]
    # Keypoint noise floor in original pixels: constant in the pixels the detector saw, never below the
    # backend's measured keypoint noise (features/: ``keypoint_sigma_px``).
    px_floor = backend.keypoint_noise_px(cfg.uncertainty.pixel_sigma_floor_px,
                                         [(int(c.width), int(c.height)) for c in cams])
    init = [est.world_from_device @ D for D in dfc]
    res = None
    for _pass in range(2):
        res = _adjust(cfg, init, obs, cams, ref_cfw, ref_cams, meas, sig, px_floor)
        q_ok, r_ok = _inliers(cfg, res, obs)
        if (r_ok.all() and q_ok.all()) or _pass == 1:
            break
        # Second pass on the inliers only (points keep at least one reference observation).
        obs = _keep_inliers(obs, res, q_ok, r_ok)
        init = res.world_from_cams
        if obs.n_points < cfg.gates.min_batch_inliers:
            return None
    assert res is not None
    support, diag["joint"] = _support(cfg, res, obs, len(dfc))
    return res.world_from_cams, res.covariances, support


class _Obs(NamedTuple):
    """The adjustment's observations: query (point, frame, uv), reference (point, reference, uv), the frame each
    reference observation's correspondence came from (``src``: point = correspondence row), and the (P, 3) points
    in world coordinates."""

    q: Observations
    r: Observations
    src: Observations
    X_w: np.ndarray

    @property
    def n_points(self) -> int:
        return len(self.X_w)


def _observations(corr: Correspondences, tris: list[TriangulatedPoints], kps: list[np.ndarray],
                  world_from_device: Rigid3) -> _Obs:
    """One point per (frame, keypoint) of the inlier correspondences; its query observations are the keypoint
    and its neighbour's, its reference observations the correspondences'. Points (P, 3) in world coordinates."""
    keys = corr.frame_idx * 1_000_000 + corr.kp_idx
    uniq, point_of_corr = np.unique(keys, return_inverse=True)
    P = len(uniq)
    p_frame = uniq // 1_000_000
    p_kp = uniq % 1_000_000
    X_dev = np.zeros((P, 3))
    X_dev[point_of_corr] = corr.points_device
    q_point, q_view, q_uv = [], [], []
    for f in np.unique(p_frame):
        sel = np.flatnonzero(p_frame == f)
        t = tris[int(f)]
        pos = {int(k): m for m, k in enumerate(t.kp_idx)}
        rows = np.array([pos[int(k)] for k in p_kp[sel]])
        nb = t.neighbour[rows]
        nbkp = t.neighbour_kp_idx[rows]
        q_point += [sel, sel]
        q_view += [np.full(len(sel), f), nb]
        q_uv += [kps[int(f)][p_kp[sel]], np.stack([kps[int(j)][k] for j, k in zip(nb, nbkp, strict=True)])]
    q_obs = Observations(np.concatenate(q_point), np.concatenate(q_view).astype(np.int64), np.concatenate(q_uv))
    r_obs = Observations(point_of_corr.astype(np.int64), corr.ref_idx.astype(np.int64), corr.points2D)
    # Which frame's correspondence each reference observation came from (a frame's own support).
    r_src = Observations(np.arange(len(corr), dtype=np.int64), corr.frame_idx.astype(np.int64), corr.points2D)
    return _Obs(q_obs, r_obs, r_src, world_from_device.transform(X_dev))


def _vio_factors(cfg: PipelineConfig, batch: QueryBatch, dfc: list[Rigid3]) -> tuple[list[Rigid3], np.ndarray]:
    """The VIO's relative poses between consecutive frames and their (n-1, 6) sigmas [rotation (rad), translation
    (m)]: the batch's stated VIO sigmas, else the refinement's defaults."""
    rc = cfg.refinement
    tf = (batch.vio_sigma or {}).get("trans_frac", rc.vio_trans_frac)
    rd = (batch.vio_sigma or {}).get("rot_deg", rc.vio_rot_deg)
    meas = [dfc[f].inverse() @ dfc[f + 1] for f in range(len(dfc) - 1)]
    sig = np.array(
        [[np.radians(rd)] * 3 + [max(tf * float(np.linalg.norm(m.t)), rc.min_vio_trans_sigma_m)] * 3 for m in meas]
    ).reshape(-1, 6)
    return meas, sig


def _adjust(cfg: PipelineConfig, init: list[Rigid3], obs: _Obs, cams: list, ref_cfw: list[Rigid3],
            ref_cams: list, meas: list[Rigid3], sig: np.ndarray, px_floor: float) -> JointResult:
    """One pass of the batch bundle adjustment with the pipeline's refinement and uncertainty settings."""
    rc = cfg.refinement
    return bundle_adjust_batch(
        init, obs.X_w, obs.q, cams, obs.r, ref_cfw, ref_cams, meas, sig, rc.ba_huber_px, rc.ba_iterations,
        pixel_sigma_floor_px=px_floor, sigma_inlier_px=rc.ba_sigma_inlier_px,
        robust_pixel_sigma=cfg.uncertainty.robust_pixel_sigma,
        vio_aware_redundancy=cfg.uncertainty.vio_aware_redundancy,
        vio_variance_factor=cfg.uncertainty.vio_variance_factor,
        pixel_sigma_scale=cfg.uncertainty.reprojection_scale,
    )


def _inliers(cfg: PipelineConfig, res: JointResult, obs: _Obs) -> tuple[np.ndarray, np.ndarray]:
    """Query and reference observations within ``pnp.max_error_px`` after a pass (bool masks)."""
    thr = cfg.pnp.max_error_px
    P = obs.n_points
    q_ok = res.query_residual_px <= thr
    if cfg.refinement.ba_tracks:
        # A track loses its outlying observations; it stays while two query views and one reference
        # view are left.
        n_q = np.bincount(obs.q.point[q_ok], minlength=P)
        r_ok = (res.ref_residual_px <= thr) & (n_q[obs.r.point] >= 2)
    else:
        q_bad = np.zeros(P, bool)
        np.logical_or.at(q_bad, obs.q.point, ~q_ok)
        r_ok = (res.ref_residual_px <= thr) & ~q_bad[obs.r.point]
    return q_ok, r_ok


def _keep_inliers(obs: _Obs, res: JointResult, q_ok: np.ndarray, r_ok: np.ndarray) -> _Obs:
    """The observations of the inliers only, points renumbered (those keeping a reference observation), at the
    pass's refined positions."""
    P = obs.n_points
    keep_pts = np.zeros(P, bool)
    keep_pts[obs.r.point[r_ok]] = True
    remap = -np.ones(P, np.int64)
    remap[keep_pts] = np.arange(int(keep_pts.sum()))
    qm = keep_pts[obs.q.point] & q_ok
    q_obs = Observations(remap[obs.q.point[qm]], obs.q.view[qm], obs.q.uv[qm])
    r_src = obs.src.subset(r_ok[obs.src.point])
    r_src = Observations(np.cumsum(r_ok)[r_src.point] - 1, r_src.view, r_src.uv)
    r_obs = Observations(remap[obs.r.point[r_ok]], obs.r.view[r_ok], obs.r.uv[r_ok])
    return _Obs(q_obs, r_obs, r_src, res.points_world[keep_pts])


def _support(cfg: PipelineConfig, res: JointResult, obs: _Obs,
             n: int) -> tuple[dict[int, tuple[int, list[int]]], dict[str, Any]]:
    """Each frame's own support {frame: (inlier reference observations, reference indices)} and the
    refinement's numbers for the diagnostics."""
    thr = cfg.pnp.max_error_px
    r_ok = res.ref_residual_px <= thr
    support: dict[int, tuple[int, list[int]]] = {}
    src_ok = r_ok[obs.src.point]
    for f in range(n):
        m = src_ok & (obs.src.view == f)
        support[f] = (int(m.sum()), [int(r) for r in obs.r.view[obs.src.point[m]]])
    numbers = {
        "points": int(obs.n_points),
        "ref_inliers": int(r_ok.sum()),
        "iterations": res.iterations,
        "pixel_sigma_px": round(res.pixel_sigma_px, 3),
        "ref_rms_px": round(float(np.sqrt(np.mean(res.ref_residual_px[r_ok] ** 2))) if r_ok.any() else -1, 3),
    }
    return support, numbers
