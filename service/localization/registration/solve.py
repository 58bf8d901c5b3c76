"""The pose-graph initialisation and the bundle adjustment(s) of the references' poses, through the gtsam adapter.

Poses are ``world_from_cam`` inside the solve (gtsam's convention); priors enter as unary factors with their
covariance in gtsam's right perturbation (body axes), pair rotations and directions and batch constraints as
between factors; the pairs' multi-view tracks are triangulated at the current poses and exist only in the solve.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from ...geometry import Rigid3
from ..adapters.gtsam_graph import (
    BetweenFactor,
    ProjectionTracks,
    UnaryFactor,
    bundle_adjust_poses,
    optimize_pose_graph,
)
from ..camera import image_to_normalized
from ..features.base import Features
from ..types import ReferenceView
from .model import BatchConstraint, PairGeometry, RegistrationConfig, _body_from_world_cov
from .variance import _constraint_variance_factor, _pairs_check


def _pose_graph_init(
    views: Sequence[ReferenceView], pairs: Sequence[PairGeometry], prior_cov_world: Sequence[np.ndarray],
    constraints: Sequence[tuple[int, int, BatchConstraint]],
) -> list[Rigid3]:
    """world_from_cam initial poses: stated priors + pair rotations and directions (baseline length from the
    stated poses, loosely), robust."""
    wfc = [v.cam_from_world.inverse() for v in views]
    unary = [UnaryFactor(k, wfc[k], _body_from_world_cov(prior_cov_world[k], wfc[k].R)) for k in range(len(views))]
    between: list[BetweenFactor] = []
    for p in pairs:
        if p.status != "accepted":
            continue
        i, j = p.i, p.j
        R_ij = p.cam_j_from_cam_i_R.T  # cam_i_from_cam_j
        d_i = -R_ij @ p.direction_j  # centre of j in camera i axes (unit)
        base = float(np.linalg.norm(wfc[i].t - wfc[j].t))
        s_along = math.sqrt(prior_cov_world[i][3:, 3:].trace() / 3 + prior_cov_world[j][3:, 3:].trace() / 3)
        d_j = R_ij.T @ d_i
        s_perp = max(base, 1e-3) * math.radians(0.5)
        cov_t = s_perp**2 * (np.eye(3) - np.outer(d_j, d_j)) + (s_along**2 + s_perp**2) * np.outer(d_j, d_j)
        cov = np.zeros((6, 6))
        cov[:3, :3] = np.eye(3) * math.radians(0.2) ** 2
        cov[3:, 3:] = cov_t
        between.append(BetweenFactor(i, j, Rigid3(R_ij, d_i * base), cov))
    for i, j, c in constraints:
        between.append(BetweenFactor(i, j, c.cam_a_from_cam_b, c.covariance))
    poses, _, _ = optimize_pose_graph(wfc, unary, between, unary_loss="none", between_loss="cauchy",
                                      between_loss_k=2.0, compute_marginals=False)
    return poses


def _tracks(pairs: Sequence[PairGeometry], n_kp: Sequence[int]) -> list[list[tuple[int, int]]]:
    """Union of the pairs' inlier matches into multi-view tracks [(view, keypoint), ...]; a track that holds two
    keypoints of one view is dropped."""
    offs = np.concatenate([[0], np.cumsum(n_kp)]).astype(np.int64)
    parent: dict[int, int] = {}

    def find(a: int) -> int:
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    for p in pairs:
        if p.status != "accepted":
            continue
        for ki, kj in p.inliers:
            a, b = int(offs[p.i] + ki), int(offs[p.j] + kj)
            parent.setdefault(a, a)
            parent.setdefault(b, b)
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for node in parent:
        groups.setdefault(find(node), []).append(node)
    out = []
    for nodes in groups.values():
        v = np.searchsorted(offs, np.asarray(nodes), side="right") - 1
        if len(nodes) < 2 or len(set(v.tolist())) != len(nodes):
            continue
        out.append([(int(a), int(nd - offs[a])) for a, nd in zip(v, nodes, strict=True)])
    return out


def _triangulate_tracks(
    tracks: list[list[tuple[int, int]]], xy: Sequence[np.ndarray], wfc: Sequence[Rigid3], conf: RegistrationConfig,
    focal: float,
) -> tuple[np.ndarray, list[int]]:
    """Multi-view DLT of each track at the given poses; (P, 3) points and the indices of the tracks kept
    (in front of every camera, wide enough, reprojecting within a loose gate)."""
    cfw = [T.inverse() for T in wfc]
    pts, kept = [], []
    min_sin = math.sin(math.radians(conf.min_track_angle_deg))
    gate = 4.0 * conf.outlier_px / focal
    for t, tr in enumerate(tracks):
        A = []
        for v, k in tr:
            P = np.hstack([cfw[v].R, cfw[v].t[:, None]])
            x, y = xy[v][k]
            A.append(x * P[2] - P[0])
            A.append(y * P[2] - P[1])
        _, _, vt = np.linalg.svd(np.asarray(A))
        Xh = vt[-1]
        if abs(Xh[3]) < 1e-12:
            continue
        X = Xh[:3] / Xh[3]
        rays, ok = [], True
        for v, k in tr:
            Xc = cfw[v].R @ X + cfw[v].t
            if Xc[2] <= 1e-6 or np.linalg.norm(Xc[:2] / Xc[2] - xy[v][k]) > gate:
                ok = False
                break
            rays.append((X - wfc[v].t) / np.linalg.norm(X - wfc[v].t))
        if not ok:
            continue
        R = np.asarray(rays)
        cross = np.linalg.norm(np.cross(R[:, None, :], R[None, :, :]), axis=2)
        if cross.max() < min_sin:
            continue
        pts.append(X)
        kept.append(t)
    return np.asarray(pts).reshape(-1, 3), kept


def _pair_fits(pairs: Sequence[PairGeometry], good_obs: set[tuple[int, int]], min_fit: float) -> bool:
    """Each accepted pair's fit: the share of its inliers whose both observations are kept and fit the solve; a
    pair below ``min_fit`` is rejected (``does_not_fit_registration``). True when one was."""
    changed = False
    for p in pairs:
        if p.status != "accepted":
            continue
        fit = [((p.i, int(a)) in good_obs) and ((p.j, int(b)) in good_obs) for a, b in p.inliers]
        p.fit = float(np.mean(fit)) if fit else 0.0
        if p.fit < min_fit:
            p.status = "does_not_fit_registration"
            changed = True
    return changed


def _observations(
    pairs: Sequence[PairGeometry], feats: Sequence[Features], dropped: set[tuple[int, int]],
    xy: Sequence[np.ndarray], wfc: Sequence[Rigid3], conf: RegistrationConfig, focal: float,
) -> tuple[np.ndarray, list[tuple[int, int, int]], np.ndarray, np.ndarray, np.ndarray]:
    """The pairs' tracks without the ``dropped`` (view, keypoint) observations, triangulated at ``wfc``
    (``world_from_cam``): (P, 3) points, the observations [(view, point, keypoint)], and as arrays their (M,)
    views, (M,) points and (M, 2) normalised coordinates."""
    tracks = _tracks(pairs, [len(f) for f in feats])
    tracks = [[o for o in tr if o not in dropped] for tr in tracks]
    tracks = [tr for tr in tracks if len(tr) >= 2]
    pts, kept = _triangulate_tracks(tracks, xy, wfc, conf, focal)
    tracks = [tracks[t] for t in kept]
    obs = [(v, p, k) for p, tr in enumerate(tracks) for v, k in tr]
    obs_v = np.array([o[0] for o in obs], np.int64)
    obs_p = np.array([o[1] for o in obs], np.int64)
    obs_xy = np.array([xy[v][k] for v, _, k in obs]).reshape(-1, 2)
    return pts, obs, obs_v, obs_p, obs_xy


def _solve(
    views: Sequence[ReferenceView], feats: Sequence[Features], pairs: list[PairGeometry],
    prior_cov: Sequence[np.ndarray], constraints: Sequence[tuple[int, int, BatchConstraint]],
    conf: RegistrationConfig, timings: dict[str, float],
) -> tuple[list[Rigid3], list[np.ndarray | None], int, list[int]]:
    """Pose graph initialisation + bundle adjustment(s); returns world_from_cam poses, their (6, 6) marginals
    (gtsam tangent), the number of points, and per view the number of observations."""
    t0 = time.perf_counter()
    init = _pose_graph_init(views, pairs, prior_cov, constraints)
    timings["pose_graph"] = timings.get("pose_graph", 0.0) + time.perf_counter() - t0
    wfc_stated = [v.cam_from_world.inverse() for v in views]
    unary = [UnaryFactor(k, wfc_stated[k], _body_from_world_cov(prior_cov[k], wfc_stated[k].R))
             for k in range(len(views))]
    between = [BetweenFactor(i, j, c.cam_a_from_cam_b, c.covariance) for i, j, c in constraints]
    xy = [image_to_normalized(v.camera, f.keypoints.astype(np.float64)) if len(f) else np.zeros((0, 2))
          for v, f in zip(views, feats, strict=True)]
    focal = float(np.mean([v.camera.mean_focal for v in views]))
    poses = init
    sigma_px = conf.pixel_sigma
    dropped: set[tuple[int, int]] = set()
    for solve in range(conf.solves):
        t0 = time.perf_counter()
        pts, obs, obs_v, obs_p, obs_xy = _observations(pairs, feats, dropped, xy, poses, conf, focal)
        timings["tracks"] = timings.get("tracks", 0.0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        last = solve == conf.solves - 1
        res = bundle_adjust_poses(
            poses, unary, ProjectionTracks(pts, obs_v, obs_p, obs_xy, sigma_px / focal), between,
            projection_loss_k=conf.projection_loss_k, max_iterations=conf.max_iterations, compute_marginals=False,
        )
        timings["bundle_adjustment"] = timings.get("bundle_adjustment", 0.0) + time.perf_counter() - t0
        poses = res.poses
        r_px = res.residuals * focal
        sigma_px = max(conf.pixel_sigma, _pixel_sigma(r_px, len(pts), len(views), 3.0 * conf.outlier_px))
        bad = r_px > max(conf.outlier_px, 3.5 * sigma_px)
        new_drop = {(int(obs_v[m]), int(obs[m][2])) for m in np.flatnonzero(bad)}
        # pair fit: share of a pair's inliers whose both observations are kept and fit
        good_obs = {(int(obs_v[m]), int(obs[m][2])) for m in np.flatnonzero(~bad)}
        changed = _pair_fits(pairs, good_obs, conf.min_pair_fit) or bool(new_drop - dropped)
        dropped |= new_drop
        if not changed or last:
            break
    k_pairs = _pairs_check(pairs, views, feats, poses, conf, timings)
    k_cons = _constraint_variance_factor(constraints, poses, conf.max_pair_variance_factor)
    timings["constraint_variance_factor"] = k_cons
    between = [BetweenFactor(i, j, c.cam_a_from_cam_b, c.covariance * k_cons) for i, j, c in constraints]
    t0 = time.perf_counter()
    # Final solve at the converged poses with the marginals (points re-triangulated, fitting observations only);
    # the images' information divided by the pairs' variance factor (keypoint sigma × √k).
    timings["pixel_sigma_estimated"] = sigma_px
    sigma_px *= math.sqrt(k_pairs)
    pts, _, obs_v, obs_p, obs_xy = _observations(pairs, feats, dropped, xy, poses, conf, focal)
    res = bundle_adjust_poses(
        poses, unary, ProjectionTracks(pts, obs_v, obs_p, obs_xy, sigma_px / focal), between,
        projection_loss_k=conf.projection_loss_k, max_iterations=conf.max_iterations, compute_marginals=True,
    )
    timings["bundle_adjustment"] = timings.get("bundle_adjustment", 0.0) + time.perf_counter() - t0
    obs_per_view = np.bincount(obs_v, minlength=len(views)).tolist() if len(obs_v) else [0] * len(views)
    return res.poses, res.covariances, len(pts), obs_per_view


def _pixel_sigma(r_px: np.ndarray, n_points: int, n_views: int, gate_px: float) -> float:
    """A-posteriori keypoint sigma (pixels) from a solve's reprojection residual norms: Σ r² over the
    observations within ``gate_px`` divided by their redundancy (2 per observation less 3 per point and 6 per
    view), so short tracks (few degrees of freedom left) are not mistaken for precise keypoints."""
    ok = np.isfinite(r_px) & (r_px <= gate_px)
    dof = 2 * int(ok.sum()) - 3 * n_points - 6 * n_views
    if dof < 20:
        return 0.0
    return float(math.sqrt(np.sum(r_px[ok] ** 2) / dof))
