"""Joint refinement of the query poses and the triangulated structure against the posed references.

Intra-batch triangulation from VIO poses is noisy in depth (forward motion, small angles, VIO drift), and a
RANSAC alignment treats the triangulated points as exact: their depth errors become a bias of the answer. Here
the batch is refined as a small bundle adjustment in the reference world:

- unknowns: every query frame's ``world_from_cam_f`` and every point ``X_p`` (world frame);
- query observations pin points to the query cameras; reference observations pin them to the posed references
  (fixed); VIO between-factors tie consecutive query frames with the VIO noise model.

    min  Σ_query ρ(‖π_f(cam_f_from_world · X_p) − u_fp‖²) + Σ_ref ρ(‖π_r(cam_r_from_world · X_p) − u_rp‖²)
         + Σ_f ‖Log(M_f,f+1⁻¹ · world_from_cam_f⁻¹ · world_from_cam_f+1)‖²_Σvio

ρ is Huber (pixels). Poses are perturbed on the right (``T ∘ Exp([ω, v])``, gtsam order). Levenberg-Marquardt with
the points eliminated (Schur complement): cost linear in the number of points, cubic only in 6·frames.

Split by concern: the residuals and their analytic Jacobians (:mod:`.residuals`: chain rule through the
camera-frame point, all evaluated for every observation / factor at once), the parameter blocks and the sparse
Schur complement over the (point, frame) blocks that have observations (:mod:`.blocks`), the solve
(:mod:`.solve`) and the covariances (:mod:`.covariance`). This module is their entry point
(:func:`bundle_adjust_batch`), with the track merge before it and the pair rotation refinement of the pipeline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ...geometry import Rigid3, exp_so3
from ..camera import Camera
from .blocks import BlockLayout
from .covariance import CovarianceOptions, pose_covariances
from .residuals import BatchResiduals, Observations
from .solve import levenberg_marquardt


def _node_ids(obs: Observations) -> np.ndarray:
    """(O,) id of each observation's image point: equal for observations of the same pixel in the same view."""
    keys = np.concatenate([obs.view.reshape(-1, 1).astype(np.float64), obs.uv.reshape(-1, 2)], axis=1)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)


def merge_tracks(
    query_obs: Observations, ref_obs: Observations, ref_sources: Observations, points_world: np.ndarray
) -> tuple[Observations, Observations, Observations, np.ndarray]:
    """One point per physical track instead of one per (frame, keypoint) triangulation.

    Points triangulated separately from different frame pairs that share an image point (the same keypoint of a
    query frame, or the same keypoint of a reference) are one scene point: they are merged (connected components
    of the point-observation graph), so each keypoint measurement enters the bundle adjustment once and a track
    seen by several frames gets their whole baseline. A component that would see two different keypoints in
    the same view (a wrong match somewhere in it) is not merged: its points stay as they were.

    Args:
        query_obs: query observations (``view`` = frame) of the P points.
        ref_obs: reference observations (``view`` = reference) of the P points.
        ref_sources: per source correspondence, ``point`` = its row in ``ref_obs`` and ``view`` = the query
            frame it came from (kept through the merge, for each frame's own support).
        points_world: (P, 3) initial points in the world.

    Returns:
        The merged query observations, reference observations, ``ref_sources`` re-indexed to the merged
        reference observations, and (P', 3) initial points (per track, the median of its points).
    """
    P = len(points_world)
    qn = _node_ids(query_obs)
    rn = _node_ids(ref_obs)
    nq = int(qn.max()) + 1 if len(qn) else 0
    nr = int(rn.max()) + 1 if len(rn) else 0
    if P == 0:
        return query_obs, ref_obs, ref_sources, points_world
    from scipy.sparse import coo_matrix  # lazy: scipy.sparse (~0.4 s to import with csgraph) only when tracks merge
    from scipy.sparse.csgraph import connected_components  # lazy: scipy.sparse.csgraph, with the line above

    rows = np.concatenate([query_obs.point, ref_obs.point]).astype(np.int64)
    cols = np.concatenate([P + qn, P + nq + rn]).astype(np.int64)
    n = P + nq + nr
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    # Conflicts: two different image points of one view in one component.
    conflict = np.zeros(int(label.max()) + 1, bool)
    for nodes, view_of, offset in ((qn, query_obs.view, P), (rn, ref_obs.view, P + nq)):
        node_view = np.zeros(int(nodes.max()) + 1 if len(nodes) else 0, np.int64)
        node_view[nodes] = view_of
        comp = label[offset + np.arange(len(node_view))]
        pairs = np.stack([comp, node_view], axis=1)
        u, counts = np.unique(pairs, axis=0, return_counts=True)
        conflict[u[counts > 1, 0]] = True
    comp_p = label[:P]
    # New point ids: a merged component is one id, each point of a conflicting component keeps its own.
    key = np.where(conflict[comp_p], -1 - np.arange(P), comp_p)
    _, new_id = np.unique(key, return_inverse=True)
    new_id = new_id.reshape(-1)
    P2 = int(new_id.max()) + 1
    X = np.zeros((P2, 3))
    order = np.argsort(new_id, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(new_id[order]) != 0])
    for grp in np.split(order, starts[1:]):
        X[new_id[grp[0]]] = np.median(points_world[grp], axis=0)
    qk, qi = np.unique(np.stack([new_id[query_obs.point], qn], axis=1), axis=0, return_index=True)
    q2 = Observations(qk[:, 0], query_obs.view[qi], query_obs.uv[qi])
    rk, ri, rinv = np.unique(
        np.stack([new_id[ref_obs.point], rn], axis=1), axis=0, return_index=True, return_inverse=True
    )
    r2 = Observations(rk[:, 0], ref_obs.view[ri], ref_obs.uv[ri])
    src = Observations(rinv.reshape(-1)[ref_sources.point], ref_sources.view, ref_sources.uv)
    return q2, r2, src, X


@dataclass
class JointResult:
    """Result of :func:`bundle_adjust_batch`.

    Attributes:
        world_from_cams: per query frame, refined pose.
        points_world: (P, 3) refined points.
        covariances: per query frame, (6, 6) marginal covariance of its pose (right perturbation), or None.
        ref_residual_px: (R,) final error of each reference observation.
        query_residual_px: (Q,) final error of each query observation.
        iterations: LM iterations run.
        final_cost: robust cost at the solution.
        pixel_sigma_px: the a-posteriori pixel sigma that scaled the reprojection terms of the covariances
            (NaN when no covariance was computed).
        vio_variance_factors: a-posteriori variance factors (rotation, translation) of the VIO factors in the
            covariances (1 unless ``vio_variance_factor`` estimated them).
    """

    world_from_cams: list[Rigid3]
    points_world: np.ndarray
    covariances: list[np.ndarray | None]
    ref_residual_px: np.ndarray
    query_residual_px: np.ndarray
    iterations: int
    final_cost: float
    pixel_sigma_px: float = float("nan")
    vio_variance_factors: tuple[float, float] = (1.0, 1.0)


def bundle_adjust_batch(
    world_from_cams: Sequence[Rigid3],
    points_world: np.ndarray,
    query_obs: Observations,
    query_cameras: Sequence[Camera],
    ref_obs: Observations,
    ref_cam_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    vio_cam_from_next: Sequence[Rigid3],
    vio_sigmas: np.ndarray,
    huber_px: float = 1.0,
    max_iterations: int = 15,
    compute_covariance: bool = True,
    pixel_sigma_floor_px: float = 0.5,
    robust_pixel_sigma: bool = False,
    pixel_sigma_scale: float = 1.0,
    sigma_inlier_px: float | None = None,
    vio_aware_redundancy: bool = True,
    vio_variance_factor: bool = False,
    max_vio_variance_factor: float = 25.0,
    min_vio_redundancy: float = 2.0,
) -> JointResult:
    """Levenberg-Marquardt over query poses and points (see module docstring).

    Jacobians are analytic (:mod:`.residuals`: chain rule through the camera-frame point, with
    :func:`~.residuals.project_jacobian` for the intrinsics) and every term is evaluated for all observations /
    factors at once.

    Args:
        world_from_cams: per query frame (time order), the initial pose.
        points_world: (P, 3) initial points in the world.
        query_obs: observations in query frames (``view`` indexes the frames).
        query_cameras: per query frame, intrinsics.
        ref_obs: observations in references (``view`` indexes ``ref_cam_from_world``).
        ref_cam_from_world: per reference, its (fixed) pose.
        ref_cameras: per reference, intrinsics.
        vio_cam_from_next: per consecutive pair (f, f+1), the VIO relative pose ``cam_f_from_cam_f+1``.
        vio_sigmas: (F-1, 6) 1-sigma of each VIO factor, [rotation (rad) ×3, translation (m) ×3].
        huber_px: Huber threshold (pixels).
        max_iterations: LM iteration cap.
        compute_covariance: compute the per-frame pose covariances.
        pixel_sigma_floor_px, robust_pixel_sigma, pixel_sigma_scale, sigma_inlier_px, vio_aware_redundancy,
            vio_variance_factor, max_vio_variance_factor, min_vio_redundancy: how the covariances' a-posteriori
            variances are estimated, each as :class:`~.covariance.CovarianceOptions` documents it.

    Returns:
        Refined poses, points, per-frame covariances and residuals.
    """
    F = len(world_from_cams)
    P = len(points_world)
    res = BatchResiduals(
        query_obs, query_cameras, ref_obs, ref_cam_from_world, ref_cameras, vio_cam_from_next, vio_sigmas, F, huber_px
    )
    layout = BlockLayout(res, P)
    st = res.evaluate(
        np.stack([T.R for T in world_from_cams]).reshape(F, 3, 3),
        np.stack([T.t for T in world_from_cams]).reshape(F, 3),
        np.array(points_world, dtype=np.float64, copy=True).reshape(P, 3),
    )
    st, cost, it, ne = levenberg_marquardt(res, layout, st, max_iterations)
    covs: list[np.ndarray | None] = [None] * F
    sigma2, kv = float("nan"), (1.0, 1.0)
    if compute_covariance and ne is not None:
        opts = CovarianceOptions(
            huber_px=huber_px,
            pixel_sigma_floor_px=pixel_sigma_floor_px,
            robust_pixel_sigma=robust_pixel_sigma,
            pixel_sigma_scale=pixel_sigma_scale,
            sigma_inlier_px=sigma_inlier_px,
            vio_aware_redundancy=vio_aware_redundancy,
            vio_variance_factor=vio_variance_factor,
            max_vio_variance_factor=max_vio_variance_factor,
            min_vio_redundancy=min_vio_redundancy,
        )
        covs, sigma2, kv = pose_covariances(res, layout, ne, st, opts)
    poses = [Rigid3(st.R[f], st.t[f]) for f in range(F)]
    e_ref, e_query = np.linalg.norm(st.rr, axis=1), np.linalg.norm(st.rq, axis=1)
    return JointResult(poses, st.X, covs, e_ref, e_query, it, cost, float(np.sqrt(sigma2)), kv)


def refine_pair_rotation(
    xy0: np.ndarray,
    xy1: np.ndarray,
    cam1_from_cam0: Rigid3,
    focal_px: float,
    huber_px: float = 1.0,
    iterations: int = 6,
    pixel_sigma_px: float = 1.0,
    prior_sigma_rad: float | None = None,
) -> tuple[np.ndarray, int]:
    """Relative rotation of a frame pair from its matches, with the VIO baseline kept.

    The VIO relative rotation of two frames a few steps apart is off by a few tenths of a degree, i.e. a few
    pixels at a long focal length: enough to push correct matches past the triangulation gates and to bias the
    depths of the rest. With the baseline ``b`` (camera 1's centre in camera 0, from the VIO) held, the epipolar
    constraint ``x1ᵀ R [b]ₓ x0 = 0`` is linear in a small left correction ``R = Exp(ω) R_vio``; ``ω`` is found
    by Gauss-Newton on the Sampson errors (Huber, pixels at ``focal_px``), with the VIO rotation as a prior.

    Args:
        xy0: (M, 2) undistorted normalised coordinates in camera 0.
        xy1: (M, 2) matching coordinates in camera 1.
        cam1_from_cam0: the VIO relative pose.
        focal_px: focal length that turns normalised Sampson errors into pixels.
        huber_px: Huber threshold (pixels).
        iterations: Gauss-Newton iterations.
        pixel_sigma_px: keypoint noise (pixels) that weighs the matches against the prior.
        prior_sigma_rad: 1-sigma per axis of the VIO relative rotation (radians): the correction is the MAP
            estimate under that prior, so a pair with few or poor matches keeps (about) its VIO rotation;
            None: no prior.

    Returns:
        (3, 3) refined rotation ``R`` of cam1_from_cam0 (the translation is ``−R b``), and the number of matches
        within ``huber_px`` at it.
    """
    x0 = np.c_[np.asarray(xy0, np.float64).reshape(-1, 2), np.ones(len(xy0))]
    x1 = np.c_[np.asarray(xy1, np.float64).reshape(-1, 2), np.ones(len(xy1))]
    b = -cam1_from_cam0.R.T @ cam1_from_cam0.t  # camera 1's centre in camera 0
    bx0 = np.cross(b, x0)  # [b]ₓ x0
    R = cam1_from_cam0.R.copy()
    thr = huber_px / focal_px
    info_px = (focal_px / pixel_sigma_px) ** 2  # normalised Sampson errors -> whitened
    info_prior = 0.0 if prior_sigma_rad is None else 1.0 / prior_sigma_rad**2
    correction = np.zeros(3)  # accumulated left correction (small angles add)
    inl = 0
    for _ in range(iterations):
        y = bx0 @ R.T  # R [b]ₓ x0, (M, 3)
        r = np.einsum("mi,mi->m", x1, y)
        # Sampson normalisation: ‖(E x0)_xy‖² + ‖(Eᵀ x1)_xy‖² with E = R [b]ₓ
        ex0 = y[:, :2]
        etx1 = (x1 @ R) @ np.array([[0, -b[2], b[1]], [b[2], 0, -b[0]], [-b[1], b[0], 0]])
        den = np.sqrt(np.sum(ex0**2, axis=1) + np.sum(etx1[:, :2] ** 2, axis=1)) + 1e-15
        e = r / den
        J = np.cross(y, x1) / den[:, None]  # d e / d ω (denominator held)
        w = np.where(np.abs(e) <= thr, 1.0, thr / np.maximum(np.abs(e), 1e-15))
        inl = int(np.sum(np.abs(e) <= thr))
        H = info_px * (J * w[:, None]).T @ J + info_prior * np.eye(3)
        g = info_px * (J * w[:, None]).T @ e + info_prior * correction
        try:
            dw = -np.linalg.solve(H + 1e-12 * np.eye(3), g)
        except np.linalg.LinAlgError:
            break
        R = exp_so3(dw[None])[0] @ R
        correction += dw
        if np.linalg.norm(dw) < 1e-9:
            break
    return R, inl
