"""The only module that imports gtsam (pinned 4.3.0): a small pose-graph solver over numpy/Rigid3 inputs.

Nodes are poses ``world_from_cam_i``. Tangent order is gtsam's Pose3: [rotation (rad), translation (m)], with
perturbations on the right (in the node's own frame). Covered by ``tests/test_adapter_gtsam.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from ..geometry import Rigid3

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
