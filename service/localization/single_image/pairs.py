"""Query-reference 2D-2D constraints for single-image localization, and the pose covariance with them.

The 2D-3D correspondences of :mod:`service.localization.single_image.localizer` come from reference-reference structure,
which is sparse where the references are far apart (kitti00: 22 m along a drive), while the query matches its
candidates' keypoints plentifully. Each such 2D-2D match is a point seen by the query and one FIXED reference
(:func:`pair_points`): 3 unknowns, 4 observations, i.e. one epipolar constraint on the query's rotation and on
the direction of its baseline to the reference. They do not fix the query's distance to the reference (with
collinear views, the along-road position): that still comes from the 2D-3D points.

The two kinds of observation have different noise: a 2D-3D point carries its reference-reference triangulation
error (a wrong match along an epipolar line triangulates consistently), a pair point only keypoint noise. One
a-posteriori pixel sigma for both would let the many precise pair residuals shrink the 2D-3D terms' sigma and
with it the along-road covariance; :func:`pose_covariance_by_group` gives each group its own a-posteriori sigma.

Frames: the references' world frame (metres, OpenCV camera axes). Covariance: (6, 6), right perturbation of
``world_from_cam`` ([rotation (rad), translation (m)]), as in
:func:`service.localization.batch.structure.bundle_adjust_batch`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ...geometry import Rigid3, skew
from ..batch.residuals import project_jacobian
from ..batch.structure import Observations
from ..camera import Camera, image_to_normalized, project
from ..features.base import Features
from ..triangulation import TriangulationConfig, triangulate_pairs
from ..types import ReferenceView

#: Columns of a pair row: query keypoint index, initial world point (3), reference index (into the references),
#: reference pixel (2).
PAIR_COLUMNS = 7


def pair_points(
    query_kp: np.ndarray,
    query_camera: Camera,
    world_from_query: Rigid3,
    cands: Sequence[int],
    rfeats: Sequence[Features],
    matches: Sequence[Any],
    references: Sequence[ReferenceView],
    exclude_query_kp: np.ndarray,
    config: TriangulationConfig,
) -> np.ndarray:
    """Query-reference 2D-2D matches as two-view points (the query and one fixed reference).

    Each query keypoint matched to a candidate keypoint (first candidate wins; keypoints of ``exclude_query_kp``,
    the 2D-3D correspondences, are skipped) is triangulated from the query's current pose and the reference's
    known pose and kept if it passes ``config``'s gates (reprojection in both views, i.e. an epipolar test under
    the current pose; positive depth; angle). In a joint refinement each such point is 3 unknowns for 4
    observations: one epipolar constraint on the query's rotation and baseline direction (not its distance to
    the reference; that comes from the 2D-3D points).

    Args:
        query_kp: (N, 2) query keypoints (pixels).
        query_camera: its intrinsics.
        world_from_query: its current pose (world frame).
        cands: the candidates (indices into ``references``), best first.
        rfeats: their features, in ``cands`` order.
        matches: query-candidate matches (query keypoint, candidate keypoint), in ``cands`` order.
        references: the posed references.
        exclude_query_kp: (E,) query keypoint indices not to use.
        config: triangulation gates.

    Returns:
        (P, :data:`PAIR_COLUMNS`) rows: query keypoint index, initial world point (3), reference index (into
        ``references``), reference pixel (2).
    """
    used = np.zeros(len(query_kp), bool)
    used[np.asarray(exclude_query_kp, np.int64)] = True
    q_kp = np.asarray(query_kp, np.float64)
    out = []
    for c, f, m in zip(cands, rfeats, matches, strict=True):
        if len(m) == 0:
            continue
        idx = m.indices[~used[m.indices[:, 0]]]
        if len(idx) == 0:
            continue
        ref = references[c]
        kps = [q_kp, f.keypoints.astype(np.float64)]
        tri = triangulate_pairs({(0, 1): idx}, kps, [query_camera, ref.camera], [world_from_query, ref.world_from_cam],
                                config)
        if (0, 1) not in tri:
            continue
        ka, kb, Xw, _, valid = tri[(0, 1)]
        n = int(valid.sum())
        if n == 0:
            continue
        used[ka[valid]] = True
        out.append(np.column_stack([ka[valid], Xw[valid], np.full(n, c), kps[1][kb[valid]]]))
    return np.concatenate(out) if out else np.zeros((0, PAIR_COLUMNS))



def with_pair_points(
    points_world: np.ndarray,
    query_obs: Observations,
    ref_obs: Observations,
    query_kp: np.ndarray,
    pairs: np.ndarray,
) -> tuple[np.ndarray, Observations, Observations]:
    """The refinement's points and observations (one query frame, view 0) with the pair points appended.

    Args:
        points_world: (P, 3) the 2D-3D points.
        query_obs: their query observations.
        ref_obs: their reference observations.
        query_kp: (N, 2) query keypoints (pixels).
        pairs: (P2, :data:`PAIR_COLUMNS`) rows of :func:`pair_points`.

    Returns:
        (P + P2, 3) points (the pair points last, each seen once in the query and once in its reference), and
        the query and reference observations with theirs appended.
    """
    if len(pairs) == 0:
        return points_world, query_obs, ref_obs
    ids = len(points_world) + np.arange(len(pairs))
    q = Observations(np.concatenate([query_obs.point, ids]), np.concatenate([query_obs.view, np.zeros(len(ids),
                     np.int64)]), np.concatenate([query_obs.uv, query_kp[pairs[:, 0].astype(np.int64)]]))
    r = Observations(np.concatenate([ref_obs.point, ids]), np.concatenate([ref_obs.view, pairs[:, 4].astype(
                     np.int64)]), np.concatenate([ref_obs.uv, pairs[:, 5:7]]))
    return np.concatenate([points_world, pairs[:, 1:4]]), q, r


def pose_covariance_by_group(
    world_from_cam: Rigid3,
    camera: Camera,
    points_world: np.ndarray,
    query_uv: np.ndarray,
    ref_point: np.ndarray,
    ref_view: np.ndarray,
    ref_uv: np.ndarray,
    ref_cam_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    group: np.ndarray,
    huber_px: float = 1.0,
    sigma_inlier_px: float = 3.0,
    pixel_sigma_floor_px: float = 0.5,
    min_ratio_to_first: float = 0.0,
) -> tuple[np.ndarray | None, list[float]]:
    """Marginal covariance of the query pose with the points eliminated (Schur complement) and one
    a-posteriori pixel sigma per group of points (the Huber-weighted Gauss-Newton information of
    ``bundle_adjust_batch`` at the solution, the references fixed).

    Args:
        world_from_cam: the refined query pose.
        camera: the query's intrinsics.
        points_world: (P, 3) refined points, each observed once in the query.
        query_uv: (P, 2) their query pixels.
        ref_point: (O,) point of each reference observation.
        ref_view: (O,) its reference (index into ``ref_cam_from_world``).
        ref_uv: (O, 2) its pixel.
        ref_cam_from_world: fixed reference poses.
        ref_cameras: their intrinsics.
        group: (P,) int group of each point (0: 2D-3D points, which also carry the pose's 6 degrees of freedom
            in their sigma's denominator; 1: pair points).
        huber_px: Huber threshold (the refinement's).
        sigma_inlier_px: residuals below this enter a group's sigma.
        pixel_sigma_floor_px: lower bound of each group's sigma.
        min_ratio_to_first: a later group's sigma is at least this times group 0's (0: no such bound).

    Returns:
        (the (6, 6) covariance or None when singular, the per-group pixel sigmas (NaN for an empty group)).
    """
    C, sigmas, _ = pose_covariance_and_agreement(
        world_from_cam, camera, points_world, query_uv, ref_point, ref_view, ref_uv, ref_cam_from_world,
        ref_cameras, group, None, huber_px, sigma_inlier_px, pixel_sigma_floor_px, min_ratio_to_first,
    )
    return C, sigmas


def point_sources(
    tracks: np.ndarray, pairs: np.ndarray, n_references: int, cluster: np.ndarray | None = None
) -> np.ndarray:
    """Source label of each refinement point: a 2D-3D point's reference pair (its track row's references A and
    B, unordered), a pair point's reference (offset past every pair label); with ``cluster``, each reference is
    replaced by its cluster first (the references of one cluster count as one source).

    Args:
        tracks: (P, 11) track rows of the 2D-3D points (``single_image.structure.TRACK_COLUMNS``).
        pairs: (P2, :data:`PAIR_COLUMNS`) pair rows.
        n_references: number of references (label range).
        cluster: (n_references,) int cluster of each reference (:func:`reference_clusters`), or None.

    Returns:
        (P + P2,) int labels, in the refinement's point order (2D-3D points first).
    """
    lut = np.arange(n_references) if cluster is None else np.asarray(cluster, np.int64)
    a = lut[tracks[:, 5].astype(np.int64)]
    b = lut[tracks[:, 8].astype(np.int64)]
    lab = np.minimum(a, b) * n_references + np.maximum(a, b)
    return np.concatenate([lab, n_references * n_references + lut[pairs[:, 4].astype(np.int64)]])


def reference_clusters(world_centres: np.ndarray, used: np.ndarray, gap_ratio: float) -> np.ndarray:
    """Clusters of the used references by their camera centres: single linkage, two references linked when
    their centres lie within ``gap_ratio`` times the median nearest-neighbour distance of the used references
    (references a few metres apart seeing the same façade are one cluster; a gap several spacings wide
    separates two).

    Args:
        world_centres: (N, 3) every reference's camera centre in the world frame (m).
        used: (U,) indices of the references the query's points use (only these are linked).
        gap_ratio: link distance over the median nearest-neighbour distance.

    Returns:
        (N,) int cluster label per reference (-1 for an unused reference; used ones 0..).
    """
    lab = np.full(len(world_centres), -1, np.int64)
    u = np.unique(np.asarray(used, np.int64))
    if len(u) == 0:
        return lab
    C = np.asarray(world_centres, np.float64)[u]
    D = np.linalg.norm(C[:, None] - C[None], axis=2)
    if len(u) == 1:
        lab[u] = 0
        return lab
    nn = np.where(np.eye(len(u), dtype=bool), np.inf, D).min(axis=1)
    link = D <= gap_ratio * float(np.median(nn))
    comp = np.full(len(u), -1, np.int64)
    for i in range(len(u)):
        if comp[i] >= 0:
            continue
        stack, comp[i] = [i], int(comp.max()) + 1
        while stack:
            j = stack.pop()
            for k in np.flatnonzero(link[j] & (comp < 0)):
                comp[k] = comp[i]
                stack.append(int(k))
    lab[u] = comp
    return lab


@dataclass
class StructureAgreement:
    """How far the query pose moves when the points of one independent source are left out, against how far
    the covariance says it should (a leave-one-group-out test of the covariance on the measured data).

    Attributes:
        groups: sources left out in turn (those with at least ``min_points`` points).
        shifts: (G, 6) the pose's Gauss-Newton shift without each source ([rotation (rad), translation (m)],
            right perturbation of ``world_from_cam``).
        chi2: (G,) each shift's squared Mahalanobis norm under its own predicted covariance (the covariance
            without the source minus the covariance with it); chi-square with 6 degrees of freedom when the
            covariance is right.
        variance_factor: ``mean(chi2) / 6`` (NaN when ``groups`` < 2: nothing independent to compare).
    """

    groups: int
    shifts: np.ndarray
    chi2: np.ndarray
    variance_factor: float


def _agreement(
    S: np.ndarray, gr: np.ndarray, w_pt: np.ndarray, info: np.ndarray, C: np.ndarray, src: np.ndarray,
    min_points: int,
) -> StructureAgreement:
    """Leave each source out in turn: one Gauss-Newton step of the reduced system without it, against the
    covariance of that shift under the model (see :func:`pose_covariance_and_agreement`).

    Args:
        S: (P, 6, 6) Schur-reduced pose information per point (unit pixel variance).
        gr: (P, 6) Schur-reduced gradient per point.
        w_pt: (P,) each point's inverse pixel variance (its group's).
        info: (6, 6) the pose information of all points; C its inverse.
        src: (P,) source labels (< 0: never left out).
        min_points: smallest source left out on its own.
    """
    b_all = (gr * w_pt[:, None]).sum(axis=0)
    step_all = -C @ b_all  # ≈ 0 at the refined pose; subtracted so that each shift is against the same start
    labels, counts = np.unique(src[src >= 0], return_counts=True)
    labels = labels[counts >= min_points]
    shifts, chi2 = [], []
    if len(labels) >= 2:
        for lab in labels:
            out = src == lab
            info_g = (S[out] * w_pt[out, None, None]).sum(axis=0)
            b_g = (gr[out] * w_pt[out, None]).sum(axis=0)
            try:
                C_rest = np.linalg.inv(info - info_g)
            except np.linalg.LinAlgError:
                continue
            d = -C_rest @ (b_all - b_g) - step_all
            D = 0.5 * ((C_rest - C) + (C_rest - C).T)  # covariance of the shift under the model
            val, vec = np.linalg.eigh(D)
            keep = val > 1e-9 * max(float(val.max()), 1e-300)
            z = vec[:, keep].T @ d
            shifts.append(d)
            chi2.append(float(np.sum(z**2 / val[keep])) * 6.0 / max(int(keep.sum()), 1))
    G = len(chi2)
    agreement = StructureAgreement(
        G, np.asarray(shifts).reshape(G, 6), np.asarray(chi2), float(np.mean(chi2)) / 6.0 if G >= 2 else float("nan")
    )
    return agreement


def _point_information(
    world_from_cam: Rigid3,
    camera: Camera,
    points_world: np.ndarray,
    query_uv: np.ndarray,
    ref_point: np.ndarray,
    ref_view: np.ndarray,
    ref_uv: np.ndarray,
    ref_cam_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    huber_px: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Per point, the Huber-weighted Gauss-Newton information and gradient of the query pose with the point
    eliminated (Schur complement; unit pixel variance), the references fixed.

    Returns:
        (S (P, 6, 6) pose information per point, gr (P, 6) reduced gradient per point, (P,) query residual
        norms, (O,) reference residual norms, (O,) the point of each reference observation), or None when a
        point's block is singular. Arguments as :func:`pose_covariance_by_group`.
    """
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    P = len(X)
    R, t = world_from_cam.R, world_from_cam.t
    Xc = (X - t) @ R  # Rᵀ (X − t) per row
    uv, _ = project(camera, Xc)
    rq = uv - query_uv
    eq = np.linalg.norm(rq, axis=1)
    Jpi = project_jacobian(camera, Xc)
    # d Xc / d [ω, v] = [[Xc]ₓ, −I]; d Xc / d X = Rᵀ
    dXc = np.concatenate([np.stack([skew(x) for x in Xc]), np.broadcast_to(-np.eye(3), (P, 3, 3))], axis=2)
    Jq = Jpi @ dXc  # (P, 2, 6)
    JqX = Jpi @ R.T  # (P, 2, 3)
    wq = np.where(eq <= huber_px, 1.0, huber_px / np.maximum(eq, 1e-12))
    Hpp = np.einsum("p,pki,pkj->pij", wq, JqX, JqX)
    Hcp = np.einsum("p,pki,pkj->pij", wq, Jq, JqX)  # (P, 6, 3)
    Hcc = np.einsum("p,pki,pkj->pij", wq, Jq, Jq)  # (P, 6, 6)
    bc = np.einsum("p,pki,pk->pi", wq, Jq, rq)  # (P, 6) gradient of ½ Σ w ‖r‖² in the pose, per point
    bx = np.einsum("p,pki,pk->pi", wq, JqX, rq)  # (P, 3) ... in the point
    rp = np.asarray(ref_point, np.int64)
    rv = np.asarray(ref_view, np.int64)
    er = np.zeros(len(rp))
    for v in np.unique(rv):
        sel = rv == v
        T = ref_cam_from_world[int(v)]
        Xr = X[rp[sel]] @ T.R.T + T.t
        u, _ = project(ref_cameras[int(v)], Xr)
        r_uv = u - ref_uv[sel]
        er[sel] = np.linalg.norm(r_uv, axis=1)
        Jr = project_jacobian(ref_cameras[int(v)], Xr) @ T.R
        w = np.where(er[sel] <= huber_px, 1.0, huber_px / np.maximum(er[sel], 1e-12))
        np.add.at(Hpp, rp[sel], np.einsum("o,oki,okj->oij", w, Jr, Jr))
        np.add.at(bx, rp[sel], np.einsum("o,oki,ok->oi", w, Jr, r_uv))
    try:
        Hpp_inv = np.linalg.inv(Hpp + 1e-12 * np.eye(3)[None])
    except np.linalg.LinAlgError:
        return None
    K = Hcp @ Hpp_inv  # (P, 6, 3)
    S = Hcc - K @ Hcp.transpose(0, 2, 1)  # (P, 6, 6) pose information per point
    gr = bc - np.einsum("pij,pj->pi", K, bx)  # (P, 6) Schur-reduced gradient per point
    return S, gr, eq, er, rp


def pose_covariance_and_agreement(
    world_from_cam: Rigid3,
    camera: Camera,
    points_world: np.ndarray,
    query_uv: np.ndarray,
    ref_point: np.ndarray,
    ref_view: np.ndarray,
    ref_uv: np.ndarray,
    ref_cam_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    group: np.ndarray,
    source: np.ndarray | None,
    huber_px: float = 1.0,
    sigma_inlier_px: float = 3.0,
    pixel_sigma_floor_px: float = 0.5,
    min_ratio_to_first: float = 0.0,
    min_points: int = 5,
) -> tuple[np.ndarray | None, list[float], StructureAgreement | None]:
    """:func:`pose_covariance_by_group`, plus the agreement of independent sources of points.

    Each point's information is also kept with its Schur-reduced gradient; leaving the points of one ``source``
    out, one Gauss-Newton step gives the pose that the other sources alone support, and the covariance without
    them says how far that may be: a structure whose sources disagree beyond that (e.g. one reference pair's
    consistent wrong matches along its epipolar lines, which no residual of that pair shows) has a larger error
    than the independent-residual covariance states (:class:`StructureAgreement`).

    Args:
        (as :func:`pose_covariance_by_group`)
        source: (P,) int source label of each point (e.g. its reference pair; < 0: never left out), or None.
        min_points: a source with fewer points is not left out on its own.

    Returns:
        (covariance, per-group pixel sigmas, the agreement or None when ``source`` is None or the covariance is
        singular).
    """
    pi = _point_information(world_from_cam, camera, points_world, query_uv, ref_point, ref_view, ref_uv,
                            ref_cam_from_world, ref_cameras, huber_px)
    if pi is None:
        return None, [], None
    S, gr, eq, er, rp = pi
    P = len(S)
    g = np.asarray(group, np.int64)
    info = np.zeros((6, 6))
    w_pt = np.zeros(P)
    sigmas: list[float] = []
    for k in range(int(g.max(initial=0)) + 1):
        pts = g == k
        if not pts.any():
            sigmas.append(float("nan"))
            continue
        e = np.concatenate([eq[pts], er[pts[rp]]])
        inl = e < sigma_inlier_px
        dof = max(2 * int(inl.sum()) - 3 * int(pts.sum()) - (6 if k == 0 else 0), 1)
        s2 = max(float(np.sum(e[inl] ** 2)) / dof, pixel_sigma_floor_px**2)
        if k > 0 and sigmas and np.isfinite(sigmas[0]):
            s2 = max(s2, (min_ratio_to_first * sigmas[0]) ** 2)
        sigmas.append(float(np.sqrt(s2)))
        w_pt[pts] = 1.0 / s2
        info += S[pts].sum(axis=0) / s2
    try:
        C = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None, sigmas, None
    C = 0.5 * (C + C.T)
    if not np.all(np.isfinite(C)):
        return None, sigmas, None
    if source is None:
        return C, sigmas, None
    return C, sigmas, _agreement(S, gr, w_pt, info, C, np.asarray(source, np.int64), min_points)


def epipolar_rotation(
    camera: Camera,
    query_kp: np.ndarray,
    cands: Sequence[int],
    rfeats: Sequence[Features],
    matches: Sequence[Any],
    references: Sequence[ReferenceView],
    min_matches: int = 30,
    max_error_px: float = 1.0,
) -> tuple[np.ndarray | None, int]:
    """The query's rotation from the query-reference epipolar geometry alone (no structure): the essential
    matrix of its 2D-2D matches with the candidate that has the most RANSAC inliers, composed with that
    reference's known rotation.

    Args:
        camera: the query's intrinsics.
        query_kp: (N, 2) query keypoints (pixels).
        cands: the candidates (indices into ``references``).
        rfeats: their features, in ``cands`` order.
        matches: query-candidate matches (query keypoint, candidate keypoint), in ``cands`` order.
        references: the posed references.
        min_matches: a candidate with fewer matches is skipped.
        max_error_px: the essential matrix's RANSAC threshold (query pixels).

    Returns:
        ((3, 3) ``cam_from_world`` rotation of the query or None, the essential matrix's inlier count).
    """
    best: tuple[int, np.ndarray | None] = (0, None)
    for c, f, m in zip(cands, rfeats, matches, strict=True):
        if len(m) < min_matches:
            continue
        xq = image_to_normalized(camera, np.asarray(query_kp, np.float64)[m.indices[:, 0]])
        xr = image_to_normalized(references[c].camera, f.keypoints[m.indices[:, 1]].astype(np.float64))
        E, mask = cv2.findEssentialMat(xr, xq, np.eye(3), method=cv2.RANSAC, prob=0.9999,
                                       threshold=max_error_px / camera.mean_focal)
        if E is None or E.shape != (3, 3) or mask is None:
            continue
        n, R, _, _ = cv2.recoverPose(E, xr, xq, np.eye(3), mask=mask.copy())
        if int(n) > best[0]:
            best = (int(n), R @ references[c].cam_from_world.R)  # cam_q_from_cam_ref @ cam_ref_from_world
    return best[1], best[0]


__all__ = [
    "PAIR_COLUMNS",
    "StructureAgreement",
    "epipolar_rotation",
    "pair_points",
    "point_sources",
    "reference_clusters",
    "pose_covariance_and_agreement",
    "pose_covariance_by_group",
    "with_pair_points",
]
