"""Batch refinement: from per-frame / per-batch alignment estimates to every frame's pose.

Variants (``RefinementConfig.method``), all evaluated in ``bench/README.md``:

- ``paper``: the MARLoc paper's pose graph as written — VIO between-factors only (robust Huber), the frame with
  the most PnP inliers held fixed. Its minimum is exactly that frame's alignment propagated by VIO.
- ``unary``: robust (Cauchy) unary factors from every frame's own PnP estimate, weighted by its covariance, plus
  VIO between-factors weighted by the VIO noise.
- ``rigid``: one rigid ``world_from_device`` from all frames' correspondences at once (generalized PnP over all
  candidates), gated; each frame's own estimate is then refined from its inliers to that consensus, and the
  ``unary`` graph runs on those.
- ``joint`` (default): the ``rigid`` consensus, then a bundle adjustment of all query poses and the triangulated
  points against the fixed references with VIO between-factors (:mod:`service.localization.batch.structure`), which
  removes the depth bias of the triangulated points and the VIO drift inside the batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from ..geometry import Rigid3, skew
from .adapters.gtsam_graph import BetweenFactor, UnaryFactor, optimize_pose_graph
from .config import StageConfig


class RefinementConfig(StageConfig):
    """Refinement variant and its robust losses.

    Attributes:
        method: ``paper``, ``unary`` or ``rigid`` (see module docstring).
        unary_loss: robust loss of unary factors (``cauchy``, ``huber``, ``tukey``, ``none``).
        unary_loss_k: its parameter in sigmas.
        between_loss: robust loss of VIO factors (the paper: ``huber``).
        vio_trans_frac: default VIO translation noise per step (fraction of the step) when a batch gives none.
        vio_rot_deg: default VIO rotation noise per step (degrees, per axis).
        min_vio_trans_sigma_m: floor of the per-step translation sigma.
        max_frame_disagreement_m: a frame whose own estimate is farther than this from the refined pose loses
            its ``localized`` status (becomes ``propagated``).
        max_frame_disagreement_deg: same for rotation.
        ba_huber_px: ``joint``: Huber threshold of the bundle adjustment (pixels).
        ba_iterations: ``joint``: Levenberg-Marquardt iteration cap.
        ba_tracks: ``joint``: merge the points triangulated from different frame pairs that share a keypoint
            (of a query frame or a reference) into one point per track before the bundle adjustment
            (:func:`service.localization.batch.structure.merge_tracks`).
        ba_sigma_inlier_px: ``joint``: residuals below this (pixels) enter the a-posteriori pixel sigma that
            scales the reprojection terms of the covariances (independent of ``ba_huber_px``: a smaller Huber
            threshold must not shrink the residuals counted while every parameter still costs a degree of freedom).
    """

    method: Literal["paper", "unary", "rigid", "joint"] = "joint"
    unary_loss: Literal["cauchy", "huber", "tukey", "none"] = "cauchy"
    unary_loss_k: float = Field(2.0, gt=0)
    between_loss: Literal["cauchy", "huber", "tukey", "none"] = "none"
    vio_trans_frac: float = Field(0.01, gt=0)
    vio_rot_deg: float = Field(0.1, gt=0)
    min_vio_trans_sigma_m: float = Field(0.002, gt=0)
    max_frame_disagreement_m: float = Field(0.5, gt=0)
    max_frame_disagreement_deg: float = Field(5.0, gt=0)
    ba_huber_px: float = Field(0.7, gt=0)
    ba_iterations: int = Field(15, ge=1)
    ba_tracks: bool = True
    ba_sigma_inlier_px: float = Field(3.0, gt=0)


def adjoint(T: Rigid3) -> np.ndarray:
    """(6, 6) adjoint of T in gtsam's [rotation, translation] tangent order."""
    A = np.zeros((6, 6))
    A[:3, :3] = T.R
    A[3:, 3:] = T.R
    A[3:, :3] = skew(T.t) @ T.R
    return A


def cam_covariance_from_device(cov_device: np.ndarray, device_from_cam: Rigid3) -> np.ndarray:
    """Covariance of ``world_from_cam = world_from_device ∘ device_from_cam`` (both right perturbations)."""
    A = adjoint(device_from_cam.inverse())
    return A @ cov_device @ A.T


@dataclass
class FrameEstimate:
    """A frame's own alignment estimate (from its own correspondences)."""

    world_from_device: Rigid3
    covariance: np.ndarray | None  # (6, 6), right perturbation of world_from_device
    num_inliers: int


def vio_between_factors(
    device_from_cams: Sequence[Rigid3], trans_frac: float, rot_deg: float, min_trans_sigma: float
) -> list[BetweenFactor]:
    """Between-factors of consecutive frames from their VIO poses, with the VIO noise model per step."""
    out = []
    for i in range(len(device_from_cams) - 1):
        rel = device_from_cams[i].inverse() @ device_from_cams[i + 1]
        st = max(trans_frac * float(np.linalg.norm(rel.t)), min_trans_sigma)
        sr = np.radians(rot_deg)
        cov = np.diag([sr**2] * 3 + [st**2] * 3)
        out.append(BetweenFactor(i, i + 1, rel, cov))
    return out


def refine_batch(
    device_from_cams: Sequence[Rigid3],
    estimates: dict[int, FrameEstimate],
    config: RefinementConfig,
    initial_world_from_device: Rigid3 | None = None,
    vio_sigma: dict[str, float] | None = None,
) -> tuple[list[Rigid3], list[np.ndarray | None]]:
    """Refine every frame's ``world_from_cam`` from frame estimates and VIO.

    Args:
        device_from_cams: per frame, its VIO pose (batch order = time order).
        estimates: {frame index: its own estimate}; must not be empty unless ``initial_world_from_device`` is given.
        config: variant and losses (``rigid`` and ``unary`` build the same graph; ``rigid`` starts from the
            batch consensus ``initial_world_from_device``).
        initial_world_from_device: the initial alignment (default: the estimate with most inliers).
        vio_sigma: per-batch VIO noise {"trans_frac", "rot_deg"} overriding the config defaults.

    Returns:
        per frame, ``world_from_cam`` and its (6, 6) marginal covariance (None where unknown).
    """
    n = len(device_from_cams)
    tf = (vio_sigma or {}).get("trans_frac", config.vio_trans_frac)
    rd = (vio_sigma or {}).get("rot_deg", config.vio_rot_deg)
    between = vio_between_factors(device_from_cams, tf, rd, config.min_vio_trans_sigma_m)
    if not estimates:
        if initial_world_from_device is None:
            raise ValueError("no frame estimate and no initial alignment")
        return [initial_world_from_device @ D for D in device_from_cams], [None] * n
    best = max(estimates, key=lambda k: estimates[k].num_inliers)
    W0 = initial_world_from_device or estimates[best].world_from_device
    initial = [W0 @ D for D in device_from_cams]
    if config.method == "paper":
        fixed = [(best, estimates[best].world_from_device @ device_from_cams[best])]
        initial = [estimates[best].world_from_device @ D for D in device_from_cams]
        poses, covs, _ = optimize_pose_graph(
            initial, [], between, fixed=fixed, between_loss="huber", between_loss_k=1.345
        )
        # The graph holds the fixed frame exact, so its marginals are the VIO chain's only; the answer is that
        # frame's alignment carried by VIO, so its alignment uncertainty adds (independent errors).
        cov_fixed = estimates[best].covariance
        if cov_fixed is None:
            return poses, [None] * n
        out = []
        for i, c in enumerate(covs):
            a = cam_covariance_from_device(cov_fixed, device_from_cams[i])
            out.append(None if c is None else 0.5 * (a + a.T) + c)
        return poses, out
    unary = []
    for k, est in estimates.items():
        if est.covariance is None:
            continue
        cov = cam_covariance_from_device(est.covariance, device_from_cams[k])
        cov = 0.5 * (cov + cov.T) + 1e-12 * np.eye(6)
        unary.append(UnaryFactor(k, est.world_from_device @ device_from_cams[k], cov))
    if not unary:
        return initial, [None] * n
    poses, covs, _ = optimize_pose_graph(
        initial,
        unary,
        between,
        unary_loss=config.unary_loss,
        unary_loss_k=config.unary_loss_k,
        between_loss=config.between_loss,
    )
    return poses, covs
