"""3D-2D correspondences to the candidates and absolute pose estimation (LO-RANSAC + refinement via pycolmap).

A correspondence links a point triangulated in the *device* frame (from a query frame and its neighbours) to a
keypoint of a *reference* image. Because the references are posed in the world, a generalized absolute pose with
the reference cameras as the "rig" (``cams_from_rig`` = each reference's ``cam_from_world``) returns
``world_from_device`` directly; every frame's pose follows as ``world_from_device @ device_from_cam``.

Estimates come per frame (that frame's correspondences, pooled over all its candidates) and per batch (all
frames' correspondences at once). The covariance of an estimate is computed here from the reprojection Jacobian
and the residuals of its inliers (pycolmap's returned covariance was found mis-scaled, see conventions.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from ..geometry import Rigid3, central_jacobian, matrix_to_rotvec, pose_errors, rotvec_to_matrix
from .adapters import colmap
from .camera import Camera, project
from .config import StageConfig
from .uncertainty import psd_upper_bound, reference_error_covariance


class PnPConfig(StageConfig):
    """Absolute pose estimation.

    Attributes:
        max_error_px: RANSAC / inlier threshold in pixels (paper: 3; 4 by default: the default SIFT runs on
            images downscaled to <= 640 px, whose keypoints are ~2x noisier in original pixels).
        min_inliers: a per-frame estimate needs at least this many inliers.
        max_trials: RANSAC iterations cap.
        seed: RANSAC random seed (reproducible runs).
        refine: non-linear refinement on the inliers after RANSAC.
    """

    max_error_px: float = Field(4.0, gt=0)
    min_inliers: int = Field(25, ge=4)
    max_trials: int = Field(10000, ge=1)
    seed: int = 0
    refine: bool = True


@dataclass
class Correspondences:
    """3D (device frame) - 2D (reference image) correspondences.

    Attributes:
        points_device: (M, 3) triangulated points in the device frame.
        points2D: (M, 2) pixels in the reference image ``ref_idx[m]``.
        ref_idx: (M,) index into the batch's candidate reference list.
        frame_idx: (M,) query frame each correspondence comes from.
        kp_idx: (M,) keypoint index in that query frame.
    """

    points_device: np.ndarray
    points2D: np.ndarray
    ref_idx: np.ndarray
    frame_idx: np.ndarray
    kp_idx: np.ndarray

    def __len__(self) -> int:
        return int(len(self.ref_idx))

    def subset(self, mask: np.ndarray) -> Correspondences:
        return Correspondences(
            self.points_device[mask], self.points2D[mask], self.ref_idx[mask], self.frame_idx[mask], self.kp_idx[mask]
        )

    @staticmethod
    def concat(items: Sequence[Correspondences]) -> Correspondences:
        if not items:
            return Correspondences(np.zeros((0, 3)), np.zeros((0, 2)), *(np.zeros(0, np.int64) for _ in range(3)))
        return Correspondences(
            np.concatenate([c.points_device for c in items]),
            np.concatenate([c.points2D for c in items]),
            np.concatenate([c.ref_idx for c in items]),
            np.concatenate([c.frame_idx for c in items]),
            np.concatenate([c.kp_idx for c in items]),
        )


@dataclass
class AlignmentEstimate:
    """An estimate of ``world_from_device`` from a set of correspondences.

    Attributes:
        world_from_device: the alignment.
        inlier_mask: (M,) bool over the correspondences used.
        num_inliers: inlier count.
        covariance: (6, 6) covariance of a right perturbation ``world_from_device ∘ Exp(ξ)``, ξ = [ω (rad), v (m)]
            in the device frame (gtsam's Pose3 tangent order); None if it could not be computed.
        residual_rms_px: RMS reprojection error of the inliers.
        correspondences: the correspondences the estimate used.
    """

    world_from_device: Rigid3
    inlier_mask: np.ndarray
    num_inliers: int
    covariance: np.ndarray | None
    residual_rms_px: float
    correspondences: Correspondences
    info: dict = field(default_factory=dict)


def build_correspondences(
    frame_idx: int,
    tri_kp_idx: np.ndarray,
    tri_points_device: np.ndarray,
    ref_matches: Sequence[tuple[int, np.ndarray, np.ndarray]],
) -> Correspondences:
    """Correspondences of one frame: its triangulated keypoints that also match a candidate.

    Args:
        frame_idx: the frame's index in the batch.
        tri_kp_idx: (P,) triangulated keypoint indices of the frame.
        tri_points_device: (P, 3) their device-frame points.
        ref_matches: per candidate, (ref index, (M, 2) matches (query kp, ref kp), (N_ref, 2) ref keypoints).

    Returns:
        The correspondences (possibly empty).
    """
    lookup = {int(k): p for p, k in enumerate(tri_kp_idx)}
    items = []
    for ref_index, matches, ref_kps in ref_matches:
        rows = [(lookup[int(q)], int(r), int(q)) for q, r in matches if int(q) in lookup]
        if not rows:
            continue
        arr = np.array(rows, dtype=np.int64)
        items.append(
            Correspondences(
                tri_points_device[arr[:, 0]],
                np.asarray(ref_kps, np.float64)[arr[:, 1]],
                np.full(len(arr), ref_index, np.int64),
                np.full(len(arr), frame_idx, np.int64),
                arr[:, 2],
            )
        )
    return Correspondences.concat(items)


def reprojection_residuals(
    world_from_device: Rigid3,
    corr: Correspondences,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
) -> np.ndarray:
    """(M, 2) reprojection residuals (pixels) of correspondences under an alignment (inf behind the camera)."""
    res = np.full((len(corr), 2), np.inf)
    pts_world = world_from_device.transform(corr.points_device)
    for r in np.unique(corr.ref_idx):
        sel = corr.ref_idx == r
        Xc = ref_cams_from_world[r].transform(pts_world[sel])
        uv, front = project(ref_cameras[r], Xc)
        d = uv - corr.points2D[sel]
        d[~front] = np.inf
        res[sel] = d
    return res


def _alignment_jacobian(
    world_from_device: Rigid3,
    corr: Correspondences,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    eps: float,
) -> np.ndarray:
    """(2M, 6) central-difference Jacobian of the reprojection residuals (:func:`reprojection_residuals`,
    flattened) with respect to the right perturbation ``world_from_device ∘ Exp([ω, v])`` (device frame)."""
    def at(xi: np.ndarray) -> np.ndarray:
        d = Rigid3(rotvec_to_matrix(xi[:3]), xi[3:])
        return reprojection_residuals(world_from_device @ d, corr, ref_cams_from_world, ref_cameras)

    return central_jacobian(at, 6, eps)


def alignment_covariance(
    world_from_device: Rigid3,
    corr: Correspondences,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    eps: float = 1e-6,
) -> tuple[np.ndarray | None, float]:
    """Covariance of ``world_from_device`` from the inliers' reprojection Jacobian: σ² (JᵀJ)⁻¹.

    The perturbation is on the right, ``world_from_device ∘ Exp([ω, v])`` (device frame, gtsam order), and σ² is
    the residual variance (so triangulation noise seen in the residuals inflates it).

    Returns:
        (6, 6) covariance (None if singular) and the RMS residual in pixels.
    """
    if len(corr) < 4:
        return None, float("nan")
    r0 = reprojection_residuals(world_from_device, corr, ref_cams_from_world, ref_cameras).reshape(-1)
    if not np.all(np.isfinite(r0)):
        keep = np.all(np.isfinite(r0.reshape(-1, 2)), axis=1)
        corr = corr.subset(keep)
        if len(corr) < 4:
            return None, float("nan")
        r0 = reprojection_residuals(world_from_device, corr, ref_cams_from_world, ref_cameras).reshape(-1)
    J = _alignment_jacobian(world_from_device, corr, ref_cams_from_world, ref_cameras, eps)
    dof = max(len(r0) - 6, 1)
    sigma2 = float(r0 @ r0) / dof
    rms = float(np.sqrt(np.mean(r0**2)) * np.sqrt(2))
    JtJ = J.T @ J
    if np.linalg.cond(JtJ) > 1e14:
        return None, rms
    return sigma2 * np.linalg.inv(JtJ), rms


def estimate_alignment(
    corr: Correspondences,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    config: PnPConfig,
    min_inliers: int | None = None,
) -> AlignmentEstimate | None:
    """Robust ``world_from_device`` from correspondences to one or many references.

    Args:
        corr: correspondences (device-frame points to reference pixels).
        ref_cams_from_world: per candidate reference, its cam_from_world.
        ref_cameras: per candidate reference, its intrinsics.
        config: PnP settings.
        min_inliers: override of ``config.min_inliers``.

    Returns:
        The estimate, or None with fewer than the minimum inliers.
    """
    need = config.min_inliers if min_inliers is None else min_inliers
    if len(corr) < max(need, 6):
        return None
    used = np.unique(corr.ref_idx)
    remap = {int(r): k for k, r in enumerate(used)}
    local_idx = np.array([remap[int(r)] for r in corr.ref_idx])
    res = colmap.estimate_generalized_absolute_pose(
        corr.points2D,
        corr.points_device,
        local_idx,
        [ref_cams_from_world[r] for r in used],
        [ref_cameras[r] for r in used],
        max_error_px=config.max_error_px,
        seed=config.seed,
        max_trials=config.max_trials,
        refine=config.refine,
    )
    if res is None or res.num_inliers < need:
        return None
    world_from_device = res.target_from_source
    # Inliers re-derived from our own residuals so that every path uses one definition.
    err = np.linalg.norm(reprojection_residuals(world_from_device, corr, ref_cams_from_world, ref_cameras), axis=1)
    mask = err <= config.max_error_px
    if mask.sum() < need:
        return None
    cov, rms = alignment_covariance(world_from_device, corr.subset(mask), ref_cams_from_world, ref_cameras)
    return AlignmentEstimate(world_from_device, mask, int(mask.sum()), cov, rms, corr)


def refine_alignment(
    initial_world_from_device: Rigid3,
    corr: Correspondences,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    config: PnPConfig,
    iterations: int = 10,
) -> AlignmentEstimate | None:
    """Gauss-Newton (Huber-weighted) refinement of an alignment on the correspondences within the threshold.

    Used to get a frame's own estimate from its inliers to the batch consensus (no RANSAC, so no chance
    consensus on a handful of points).
    """
    T = initial_world_from_device
    for _ in range(iterations):
        r = reprojection_residuals(T, corr, ref_cams_from_world, ref_cameras)
        err = np.linalg.norm(r, axis=1)
        mask = err <= 2 * config.max_error_px
        if mask.sum() < 6:
            return None
        sub = corr.subset(mask)
        r0 = r[mask].reshape(-1)
        J = np.empty((len(r0), 6))
        eps = 1e-6
        for k in range(6):
            xi = np.zeros(6)
            xi[k] = eps
            d = Rigid3(rotvec_to_matrix(xi[:3]), xi[3:])
            rp = reprojection_residuals(T @ d, sub, ref_cams_from_world, ref_cameras).reshape(-1)
            J[:, k] = (rp - r0) / eps
        e = np.repeat(err[mask], 2)
        w = np.where(e <= 1.0, 1.0, 1.0 / np.maximum(e, 1e-9))  # Huber, k = 1 px
        H = J.T @ (w[:, None] * J)
        g = J.T @ (w * r0)
        try:
            step = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            return None
        T = T @ Rigid3(rotvec_to_matrix(step[:3]), step[3:])
        if np.linalg.norm(step) < 1e-10:
            break
    err = np.linalg.norm(reprojection_residuals(T, corr, ref_cams_from_world, ref_cameras), axis=1)
    mask = err <= config.max_error_px
    if mask.sum() < 6:
        return None
    cov, rms = alignment_covariance(T, corr.subset(mask), ref_cams_from_world, ref_cameras)
    return AlignmentEstimate(T, mask, int(mask.sum()), cov, rms, corr)


def _point_jacobian(
    world_from_device: Rigid3,
    corr: Correspondences,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    eps: float,
) -> np.ndarray:
    """(M, 2, 3) central-difference Jacobian of each correspondence's reprojection residual (pixels) in its own
    point ``points_device`` (device frame; a residual depends on its point only, so all move at once)."""
    K = np.zeros((len(corr), 2, 3))
    for a in range(3):
        d = np.zeros(3)
        d[a] = eps
        r = []
        for sgn in (1.0, -1.0):
            c = Correspondences(corr.points_device + sgn * d, corr.points2D, corr.ref_idx, corr.frame_idx, corr.kp_idx)
            r.append(reprojection_residuals(world_from_device, c, ref_cams_from_world, ref_cameras))
        K[:, :, a] = (r[0] - r[1]) / (2 * eps)
    return K


def _rigid_point_jacobian(X: np.ndarray) -> np.ndarray:
    """(M, 3, 6) derivative of ``Exp(ξ) X`` at ξ = 0, ξ = [ω, v]: ``[−[X]×, I]`` per point ``X`` (M, 3)."""
    out = np.zeros((len(X), 3, 6))
    out[:, 0, 1], out[:, 0, 2] = X[:, 2], -X[:, 1]
    out[:, 1, 0], out[:, 1, 2] = -X[:, 2], X[:, 0]
    out[:, 2, 0], out[:, 2, 1] = X[:, 1], -X[:, 0]
    out[:, :, 3:] = np.eye(3)
    return out


def vio_drift_covariance(
    world_from_device: Rigid3,
    corr: Correspondences,
    device_from_cams: Sequence[Rigid3],
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    vio_rot_deg: float,
    vio_trans_frac: float,
    eps: float = 1e-6,
) -> np.ndarray | None:
    """Covariance that the VIO's drift *between* the batch's frames induces in ``world_from_device`` (first
    order), with the batch's middle frame as the gauge.

    A correspondence's point (device frame) was triangulated where the VIO placed its frame ``f``
    (``device_from_cams[f]``); the batch's pooled structure is rigid only as far as those poses are. An error
    ``ξ`` of the VIO step ``k → k+1`` (right perturbation of the relative pose, as the VIO factors state it) moves
    every frame beyond the step (seen from the middle frame) rigidly, ``X → T Exp(±ξ) T⁻¹ X`` with
    ``T = device_from_cams[k+1]``. The alignment holds the pooled points exact, so it moves by
    ``A_k ξ``, ``A_k = (JᵀJ)⁻¹ Jᵀ B_k`` (``J``: reprojection Jacobian in the alignment, ``B_k``: in ``ξ``), and
    this returns ``Σ_k A_k Σ_k A_kᵀ`` with ``Σ_k`` the VIO's stated noise per step (rotation ``vio_rot_deg`` per
    axis, translation ``vio_trans_frac`` × the step's length per axis). Where the points constrain the alignment
    well (several references, a view spread in depth) this is about the drift itself (a few tenths of a degree);
    where one reference sees a near-planar patch, whose rotation trades against a shift (bas-relief), the
    frames' slightly different placements of the patch are fitted by a rotation of degrees (the synthetic
    cabinet, ``tests/test_planar_gate.py``), and neither the residuals nor the keypoint noise reveal it.

    Args:
        world_from_device: the alignment.
        corr: its inliers (``frame_idx``: the frame each point was triangulated in).
        device_from_cams: (n,) per batch frame, its VIO pose.
        ref_cams_from_world, ref_cameras: per candidate reference.
        vio_rot_deg, vio_trans_frac: the VIO's stated noise per step.

    Returns:
        (6, 6) covariance [ω (rad), v (m)] of the right perturbation of ``world_from_device`` (device frame), or
        None (fewer than 6 usable correspondences, singular normal matrix).
    """
    res0 = reprojection_residuals(world_from_device, corr, ref_cams_from_world, ref_cameras)
    corr = corr.subset(np.all(np.isfinite(res0), axis=1))
    if len(corr) < 6:
        return None
    K = _point_jacobian(world_from_device, corr, ref_cams_from_world, ref_cameras, eps)
    X = corr.points_device
    J = np.einsum("mij,mjk->mik", K, _rigid_point_jacobian(X))  # (M, 2, 6): X -> Exp(ξ) X
    JtJ = np.einsum("mik,mil->kl", J, J)
    if np.linalg.cond(JtJ) > 1e14:
        return None
    n = len(device_from_cams)
    mid = n // 2
    cov = np.zeros((6, 6))
    for k in range(n - 1):
        rows = np.flatnonzero(corr.frame_idx > k) if k >= mid else np.flatnonzero(corr.frame_idx <= k)
        if len(rows) == 0:
            continue
        T = device_from_cams[k + 1]
        # X = T Exp(ξ) T⁻¹ X: dX/dξ = R_T [−[Y]×, I] with Y = T⁻¹ X
        dX = np.einsum("ij,mjk->mik", T.R, _rigid_point_jacobian(T.inverse().transform(X[rows])))
        B = np.einsum("mij,mjk->mik", K[rows], dX)
        A = np.linalg.solve(JtJ, np.einsum("mik,mil->kl", J[rows], B))
        step_m = float(np.linalg.norm((device_from_cams[k].inverse() @ T).t))
        sigma = np.diag([np.radians(vio_rot_deg) ** 2] * 3 + [(vio_trans_frac * step_m) ** 2] * 3)
        cov += A @ sigma @ A.T
    return 0.5 * (cov + cov.T)


def _perturbed_reference(cam_from_world: Rigid3, delta: np.ndarray) -> Rigid3:
    """``cam_from_world`` of a reference whose pose error is ``delta`` = [d (rad), dc (m)], world axes:
    ``R_world_from_cam' = Exp(d) · R_world_from_cam`` (about its own centre), centre ``c' = c + dc``."""
    w = cam_from_world.inverse()
    R = rotvec_to_matrix(delta[:3]) @ w.R
    return Rigid3(R, w.t + delta[3:]).inverse()


def reference_pose_covariance(
    world_from_device: Rigid3,
    corr: Correspondences,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    ref_pose_cov: Sequence[np.ndarray] | Mapping[int, np.ndarray],
    captures: Sequence[str | None] | Mapping[int, str | None] | None = None,
    capture_correlation: float | None = None,
    eps: float = 1e-6,
) -> np.ndarray | None:
    """Covariance that errors of the *reference poses* induce in ``world_from_device`` (first order).

    :func:`alignment_covariance` treats the references as exact; their poses are measurements with errors of
    their own: ``ref_pose_cov[r]`` (6, 6) [d (rad), dc (m)] in world axes (indexed by reference, at least the
    ones in ``corr``) (``R_wc' = Exp(d) R_wc``,
    ``c' = c + dc``; :func:`service.localization.uncertainty.reference_pose_block`), errors of references of one
    capture (``captures[r]`` equal, not None) correlated with ``capture_correlation`` (None: the bound over
    fully correlated and independent, :func:`~service.localization.uncertainty.reference_error_covariance`).
    The least-squares alignment moves by ``dξ = −(JᵀJ)⁻¹ Jᵀ B δ`` (``J``: reprojection Jacobian in the
    alignment, ``B``: in the reference poses), so this is ``A Σ_δ Aᵀ`` with ``A = (JᵀJ)⁻¹ Jᵀ B``. Where the
    pose is well conditioned (points spread over the image and in depth) this is about the references' own
    error carried over the lever arm to the device;
    where it is not — a small, near-planar patch, whose rotation about its own centroid trades against a
    sideways shift (bas-relief) — ``(JᵀJ)⁻¹`` amplifies a centimetre of reference error into degrees, which no
    inlier count or residual reveals.

    Returns:
        (6, 6) covariance [ω (rad), v (m)] of the right perturbation of ``world_from_device`` (device frame), or
        None when the alignment's normal matrix is singular.
    """
    if len(corr) < 4:
        return None
    res0 = reprojection_residuals(world_from_device, corr, ref_cams_from_world, ref_cameras)
    keep = np.all(np.isfinite(res0), axis=1)
    corr = corr.subset(keep)
    if len(corr) < 4:
        return None
    m = 2 * len(corr)
    J = _alignment_jacobian(world_from_device, corr, ref_cams_from_world, ref_cameras, eps)
    JtJ = J.T @ J
    if np.linalg.cond(JtJ) > 1e14:
        return None
    refs = [int(r) for r in np.unique(corr.ref_idx)]
    B = np.zeros((m, 6 * len(refs)))
    for j, r in enumerate(refs):

        def at(xi: np.ndarray, r: int = r) -> np.ndarray:
            cfw = list(ref_cams_from_world)
            cfw[r] = _perturbed_reference(ref_cams_from_world[r], xi)
            return reprojection_residuals(world_from_device, corr, cfw, ref_cameras)

        B[:, 6 * j : 6 * j + 6] = central_jacobian(at, 6, eps)
    A = np.linalg.solve(JtJ, J.T @ B)
    caps = [None if captures is None else captures[r] for r in refs]
    return reference_error_covariance(A, [np.asarray(ref_pose_cov[r], float) for r in refs], caps,
                                      capture_correlation)


def rigid_carry_jacobian(world_from_device: Rigid3, ref_centre: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(6, 6) map from one reference's pose error ``[d (rad), dc (m)]`` (world axes, about its own centre ``c``,
    :func:`_perturbed_reference`) to the right perturbation ``[ω, v]`` (device frame) of an alignment that rests
    on that reference alone: the world it sees moves rigidly, ``x -> Exp(d)(x − c) + c + dc``, so
    ``world_from_device' = G(δ) ∘ world_from_device``, whatever the geometry of its points (first order)."""
    c = np.asarray(ref_centre, dtype=np.float64)
    T, Ti = world_from_device, world_from_device.inverse()

    def at(delta: np.ndarray) -> np.ndarray:
        Rd = rotvec_to_matrix(delta[:3])
        X = Ti @ Rigid3(Rd, c + delta[3:] - Rd @ c) @ T
        return np.concatenate([matrix_to_rotvec(X.R), X.t])

    return central_jacobian(at, 6, eps)


def rigid_reference_bound(
    world_from_device: Rigid3, ref_centres: Sequence[np.ndarray], ref_pose_cov: Sequence[np.ndarray]
) -> np.ndarray | None:
    """(6, 6) covariance [ω (rad), v (m)] (device frame) that bounds what any one of the references (camera
    centres ``ref_centres``, world; pose covariances ``ref_pose_cov`` (6, 6) [d, dc]) carries to an alignment
    resting on it alone (:func:`rigid_carry_jacobian`, :func:`~service.localization.uncertainty.psd_upper_bound`
    over them): what the references' share of a well-posed alignment is at most. An alignment over several
    references whose share exceeds it amplifies their mutual disagreement (a near-planar patch seen by two
    references trades their centimetres into degrees: bas-relief). None without references."""
    out = None
    for c, cov in zip(ref_centres, ref_pose_cov, strict=True):
        M = rigid_carry_jacobian(world_from_device, c)
        C = M @ np.asarray(cov, dtype=np.float64) @ M.T
        out = C if out is None else psd_upper_bound(out, C)
    return out


def own_frame_disagreement(
    est: AlignmentEstimate,
    device_from_cams: Sequence[Rigid3],
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    config: PnPConfig,
) -> list[tuple[int, float, float, np.ndarray | None]]:
    """How far each frame's *own* points put the batch from the pooled alignment ``est``.

    Per frame with enough correspondences of its own (``est.correspondences``, ``frame_idx``), a robust estimate
    from those alone (:func:`estimate_alignment`: one frame's points, one pair's structure, nothing pooled), and
    its offset from ``est`` at that frame's camera (``world_from_device @ device_from_cams[i]``).

    Returns:
        Per frame that has an own estimate: (frame, position offset (m), rotation offset (deg), the own
        estimate's (6, 6) covariance (right perturbation of its ``world_from_device``, device frame) or None).
    """
    out = []
    corr = est.correspondences
    for i in np.unique(corr.frame_idx):
        own = estimate_alignment(corr.subset(corr.frame_idx == i), ref_cams_from_world, ref_cameras, config)
        if own is None:
            continue
        dfc = device_from_cams[int(i)]
        dt, dr = pose_errors((own.world_from_device @ dfc).inverse(), (est.world_from_device @ dfc).inverse())
        out.append((int(i), dt, dr, own.covariance))
    return out
