"""Guided matching between frames of one batch: their relative pose is known (VIO), so a keypoint's match lies
near its epipolar line. The band replaces a learned matcher's context: nearest neighbours searched only inside
it are both cheaper to trust (far fewer distractors for the ratio test) and more numerous.

Distances are measured on undistorted normalised coordinates and scaled to pixels by the mean focal length, so
distorted cameras are handled.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from ..geometry import Rigid3, skew
from .camera import Camera, image_to_normalized
from .config import StageConfig


class NeighbourMatchingConfig(StageConfig):
    """How frames of a batch are matched to their neighbours.

    Attributes:
        guided: restrict candidate pairs to an epipolar band from the VIO relative pose (``False``: the
            backend's free matcher, as for references). Off by default: measured on kitti00 it loses recall
            (a ratio test inside the band admits wrong matches along the line, which triangulate consistently)
            and the band costs more than the free MNN at ~1500 keypoints (bench/README.md, "Speed").
        epipolar_px: half-width of the band (pixels, both images); VIO relative poses over a short batch are
            good to about a pixel, the rest is keypoint noise.
        min_depth_m: candidates must triangulate in front of both cameras at least this deep (0 = only the
            sign is checked); cuts the half of the line behind the camera.
    """

    guided: bool = False
    epipolar_px: float = Field(4.0, gt=0)
    min_depth_m: float = Field(0.0, ge=0)


def essential_matrix(cam1_from_cam0: Rigid3) -> np.ndarray:
    """(3, 3) essential matrix ``E = [t]x R`` with ``x1ᵀ E x0 = 0`` for normalised homogeneous points."""
    return skew(cam1_from_cam0.t) @ cam1_from_cam0.R


def epipolar_band(
    kps0: np.ndarray,
    kps1: np.ndarray,
    cam0: Camera,
    cam1: Camera,
    cam1_from_cam0: Rigid3,
    max_px: float,
    min_depth_m: float = 0.0,
) -> np.ndarray | None:
    """Which keypoint pairs of two posed views are epipolar-consistent.

    Args:
        kps0: (N0, 2) pixels in view 0 (distorted, as observed).
        kps1: (N1, 2) pixels in view 1.
        cam0, cam1: intrinsics.
        cam1_from_cam0: relative pose (metres; OpenCV camera axes).
        max_px: maximum distance to the epipolar line in each image (pixels).
        min_depth_m: additionally require the pair's rays to meet in front of both cameras (at least this deep).

    Returns:
        (N0, N1) bool mask, or ``None`` when the baseline is too short for epipolar geometry (no constraint).
    """
    t = cam1_from_cam0.t
    if np.linalg.norm(t) < 1e-6 or len(kps0) == 0 or len(kps1) == 0:
        return None
    x0 = image_to_normalized(cam0, kps0)
    x1 = image_to_normalized(cam1, kps1)
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], axis=1)  # (N0, 3)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)  # (N1, 3)
    E = essential_matrix(cam1_from_cam0)
    l1 = h0 @ E.T  # (N0, 3): epipolar lines in view 1 of view-0 points
    l0 = h1 @ E  # (N1, 3): epipolar lines in view 0 of view-1 points
    num = np.abs(l1 @ h1.T).astype(np.float32)  # (N0, N1): |x1ᵀ E x0|
    s1 = (cam1.mean_focal / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-12)).astype(np.float32)
    s0 = (cam0.mean_focal / np.maximum(np.hypot(l0[:, 0], l0[:, 1]), 1e-12)).astype(np.float32)
    ok = (num * s1[:, None] <= max_px) & (num * s0[None, :] <= max_px)
    # Cheirality on the candidates only: depth of the point along ray 0, z0 * (R x0) + t = z1 x1, solved for z0
    # by least squares per pair: z0 = ((x1 × t) · (x1 × R x0)) / |x1 × R x0|², same sign test for z1.
    i0, i1 = np.nonzero(ok)
    if len(i0):
        Rx0 = h0[i0] @ cam1_from_cam0.R.T
        a = np.cross(h1[i1], Rx0)
        b = np.cross(h1[i1], -t[None, :])
        z0 = np.sum(a * b, axis=1) / np.maximum(np.sum(a * a, axis=1), 1e-18)
        # view 1 depth: z1 x1 - z0 R x0 = t  ->  z1 = ((Rx0 × t) · (Rx0 × x1)) / |Rx0 × x1|²
        c = np.cross(Rx0, h1[i1])
        d = np.cross(Rx0, t[None, :])
        z1 = np.sum(c * d, axis=1) / np.maximum(np.sum(c * c, axis=1), 1e-18)
        bad = (z0 <= min_depth_m) | (z1 <= min_depth_m)
        ok[i0[bad], i1[bad]] = False
    return ok
