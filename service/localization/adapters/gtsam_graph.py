"""The only module that imports gtsam (pinned 4.3.0): a small pose-graph solver and a pose-and-point bundle
adjustment (:func:`bundle_adjust_poses`, reference registration) over numpy/Rigid3 inputs.

Nodes are poses ``world_from_cam_i``. Tangent order is gtsam's Pose3: [rotation (rad), translation (m)], with
perturbations on the right (in the node's own frame). Covered by ``tests/test_adapter_gtsam.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from ...geometry import Rigid3

GTSAM_VERSION = getattr(gtsam, "__version__", "4.3.0")


@dataclass
class UnaryFactor:
    """A prior on node ``node``: ``world_from_cam`` measured with (6, 6) covariance (right perturbation)."""

    node: int
    measured: Rigid3
    covariance: np.ndarray


@dataclass
class BetweenFactor:
    """A relative measurement ``i_from_j`` = world_from_cam_i⁻¹ ∘ world_from_cam_j with (6, 6) covariance."""

    i: int
    j: int
    measured_i_from_j: Rigid3
    covariance: np.ndarray


def _pose(T: Rigid3) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(np.ascontiguousarray(T.R)), np.ascontiguousarray(T.t))


def _rigid(p: gtsam.Pose3) -> Rigid3:
    M = p.matrix()
    return Rigid3(M[:3, :3], M[:3, 3])


def _robust(base: gtsam.noiseModel.Base, loss: str, k: float) -> gtsam.noiseModel.Base:
    if loss == "none":
        return base
    est = {
        "huber": gtsam.noiseModel.mEstimator.Huber,
        "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
        "tukey": gtsam.noiseModel.mEstimator.Tukey,
    }[loss].Create(k)
    return gtsam.noiseModel.Robust.Create(est, base)


def optimize_pose_graph(
    initial: Sequence[Rigid3],
    unary: Sequence[UnaryFactor],
    between: Sequence[BetweenFactor],
    fixed: Sequence[tuple[int, Rigid3]] = (),
    unary_loss: str = "cauchy",
    unary_loss_k: float = 2.0,
    between_loss: str = "none",
    between_loss_k: float = 1.345,
    max_iterations: int = 100,
    compute_marginals: bool = True,
) -> tuple[list[Rigid3], list[np.ndarray | None], float]:
    """Levenberg-Marquardt over a pose graph.

    Args:
        initial: per node, the initial ``world_from_cam``.
        unary: prior factors (robustified with ``unary_loss``).
        between: relative factors (robustified with ``between_loss``).
        fixed: nodes held exactly at a pose (gtsam ``NonlinearEqualityPose3``).
        unary_loss, between_loss: ``none``, ``huber``, ``cauchy`` or ``tukey`` with parameter ``*_k`` (in sigmas).
        compute_marginals: also return each node's (6, 6) marginal covariance.

    Returns:
        optimised poses, marginal covariances (None where unavailable), final error.
    """
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, T in enumerate(initial):
        values.insert(k, _pose(T))
    for f in unary:
        noise = gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(f.covariance))
        graph.add(gtsam.PriorFactorPose3(f.node, _pose(f.measured), _robust(noise, unary_loss, unary_loss_k)))
    for f in between:
        noise = gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(f.covariance))
        graph.add(
            gtsam.BetweenFactorPose3(
                f.i, f.j, _pose(f.measured_i_from_j), _robust(noise, between_loss, between_loss_k)
            )
        )
    for node, T in fixed:
        graph.add(gtsam.NonlinearEqualityPose3(node, _pose(T)))
        values.update(node, _pose(T))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    poses = [_rigid(result.atPose3(k)) for k in range(len(initial))]
    covs: list[np.ndarray | None] = [None] * len(initial)
    if compute_marginals:
        fixed_nodes = {n for n, _ in fixed}
        try:
            marg = gtsam.Marginals(graph, result)
            for k in range(len(initial)):
                covs[k] = np.zeros((6, 6)) if k in fixed_nodes else np.asarray(marg.marginalCovariance(k))
        except RuntimeError:
            pass
    return poses, covs, float(graph.error(result))


@dataclass
class ProjectionTracks:
    """Multi-view points observed by pose nodes (a small bundle adjustment's data; points are transient).

    Attributes:
        points_world: (P, 3) initial point positions in the world (m).
        obs_node: (M,) int node index of each observation.
        obs_point: (M,) int point index of each observation.
        obs_xy: (M, 2) undistorted *normalised* image coordinates (x/z, y/z, OpenCV camera axes).
        sigma: 1-sigma of an observation in normalised units (pixel sigma / focal length).
    """

    points_world: np.ndarray
    obs_node: np.ndarray
    obs_point: np.ndarray
    obs_xy: np.ndarray
    sigma: float


@dataclass
class BundleResult:
    """Output of :func:`bundle_adjust_poses`.

    Attributes:
        poses: per node, the optimised ``world_from_cam``.
        covariances: per node, the (6, 6) marginal covariance (gtsam tangent, right perturbation), or None.
        points_world: (P, 3) optimised points.
        residuals: (M,) reprojection residual norm of each observation (normalised units).
        error: final graph error.
        iterations: LM iterations run.
    """

    poses: list[Rigid3]
    covariances: list[np.ndarray | None]
    points_world: np.ndarray
    residuals: np.ndarray
    error: float
    iterations: int


def bundle_adjust_poses(
    initial: Sequence[Rigid3],
    unary: Sequence[UnaryFactor],
    tracks: ProjectionTracks,
    between: Sequence[BetweenFactor] = (),
    projection_loss: str = "huber",
    projection_loss_k: float = 2.0,
    unary_loss: str = "none",
    unary_loss_k: float = 3.0,
    between_loss: str = "huber",
    between_loss_k: float = 2.0,
    max_iterations: int = 50,
    compute_marginals: bool = True,
) -> BundleResult:
    """Levenberg-Marquardt over pose nodes (``world_from_cam``) and points observed by them.

    Projections use gtsam's pinhole model (camera z forward, as OpenCV) on normalised coordinates (identity
    calibration), so any lens model is handled by the caller's undistortion. Pose priors and relative-pose
    factors are as in :func:`optimize_pose_graph`.

    Returns:
        :class:`BundleResult`; marginal covariances are over the poses with the points marginalised out.
    """
    X = gtsam.symbol_shorthand.X
    L = gtsam.symbol_shorthand.L
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, T in enumerate(initial):
        values.insert(X(k), _pose(T))
    pts = np.asarray(tracks.points_world, dtype=np.float64)
    for p in range(len(pts)):
        values.insert(L(p), gtsam.Point3(*pts[p]))
    for f in unary:
        noise = gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(f.covariance))
        graph.add(gtsam.PriorFactorPose3(X(f.node), _pose(f.measured), _robust(noise, unary_loss, unary_loss_k)))
    for f in between:
        noise = gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(f.covariance))
        graph.add(
            gtsam.BetweenFactorPose3(
                X(f.i), X(f.j), _pose(f.measured_i_from_j), _robust(noise, between_loss, between_loss_k)
            )
        )
    K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
    proj_noise = _robust(gtsam.noiseModel.Isotropic.Sigma(2, float(tracks.sigma)), projection_loss, projection_loss_k)
    obs_node = np.asarray(tracks.obs_node, dtype=np.int64)
    obs_point = np.asarray(tracks.obs_point, dtype=np.int64)
    obs_xy = np.asarray(tracks.obs_xy, dtype=np.float64)
    for n, p, xy in zip(obs_node, obs_point, obs_xy, strict=True):
        graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(*xy), proj_noise, X(int(n)), L(int(p)), K))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    poses = [_rigid(result.atPose3(X(k))) for k in range(len(initial))]
    points = np.array([result.atPoint3(L(p)) for p in range(len(pts))]).reshape(-1, 3)
    residuals = np.zeros(len(obs_node))
    if len(obs_node):
        Rcw = np.stack([poses[int(n)].R.T for n in range(len(poses))])
        tcw = np.stack([-poses[int(n)].R.T @ poses[int(n)].t for n in range(len(poses))])
        Xc = np.einsum("mij,mj->mi", Rcw[obs_node], points[obs_point]) + tcw[obs_node]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = Xc[:, :2] / Xc[:, 2:3]
        residuals = np.where(Xc[:, 2] > 0, np.linalg.norm(proj - obs_xy, axis=1), np.inf)
    covs: list[np.ndarray | None] = [None] * len(initial)
    if compute_marginals:
        try:
            marg = gtsam.Marginals(graph, result)
            for k in range(len(initial)):
                covs[k] = np.asarray(marg.marginalCovariance(X(k)))
        except RuntimeError:
            pass
    return BundleResult(poses, covs, points, residuals, float(graph.error(result)), int(opt.iterations()))
