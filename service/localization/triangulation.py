"""Intra-batch triangulation of a frame's keypoints with its neighbours, using the known device poses.

For frame i and neighbour j with matches between their keypoints, each match is triangulated (linear DLT on
undistorted normalised coordinates, so distorted cameras are handled) in the *device* frame and kept only if

- it lies in front of both cameras (positive depth),
- its reprojection error, through the real (distorted) camera models, is at most ``max_reproj_px`` in both views,
- its triangulation angle is at least ``min_angle_deg``.

With several neighbours the widest-angle valid triangulation of each keypoint of frame i is kept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from .camera import Camera, image_to_normalized, project
from .config import StageConfig
from .geometry import Rigid3


class TriangulationConfig(StageConfig):
    """Triangulation gates.

    Attributes:
        max_reproj_px: maximum reprojection error in both views (pixels).
        min_angle_deg: minimum triangulation angle (degrees).
        min_points: a frame with fewer valid points is reported ``too_few_triangulated``.
        max_depth_m: discard points farther than this from the camera (0 = no limit).
    """

    max_reproj_px: float = Field(3.0, gt=0)
    min_angle_deg: float = Field(1.5, ge=0)
    min_points: int = Field(25, ge=0)
    max_depth_m: float = Field(0.0, ge=0)


@dataclass
class TriangulatedPoints:
    """Triangulated keypoints of one frame.

    Attributes:
        kp_idx: (P,) indices into the frame's keypoints.
        points_device: (P, 3) points in the device frame (metres).
        angle_deg: (P,) triangulation angle.
        neighbour: (P,) index (in the batch) of the frame each point was triangulated with.
        neighbour_kp_idx: (P,) keypoint index of the point in that neighbour frame.
    """

    kp_idx: np.ndarray
    points_device: np.ndarray
    angle_deg: np.ndarray
    neighbour: np.ndarray
    neighbour_kp_idx: np.ndarray

    def __len__(self) -> int:
        return int(len(self.kp_idx))

    @staticmethod
    def empty() -> TriangulatedPoints:
        return TriangulatedPoints(
            np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64)
        )


def triangulate_dlt(
    xy0: np.ndarray, xy1: np.ndarray, cam0_from_dev: Rigid3, cam1_from_dev: Rigid3
) -> np.ndarray:
    """Linear (DLT) triangulation of normalised correspondences.

    Args:
        xy0: (M, 2) undistorted normalised coordinates in camera 0.
        xy1: (M, 2) undistorted normalised coordinates in camera 1.
        cam0_from_dev: device-to-camera-0 pose.
        cam1_from_dev: device-to-camera-1 pose.

    Returns:
        (M, 3) points in the device frame (NaN where degenerate).
    """
    P0 = np.hstack([cam0_from_dev.R, cam0_from_dev.t[:, None]])
    P1 = np.hstack([cam1_from_dev.R, cam1_from_dev.t[:, None]])
    A = np.empty((len(xy0), 4, 4))
    A[:, 0] = xy0[:, :1] * P0[2] - P0[0]
    A[:, 1] = xy0[:, 1:2] * P0[2] - P0[1]
    A[:, 2] = xy1[:, :1] * P1[2] - P1[0]
    A[:, 3] = xy1[:, 1:2] * P1[2] - P1[1]
    A /= np.linalg.norm(A, axis=2, keepdims=True) + 1e-15
    _, _, vt = np.linalg.svd(A)
    X = vt[:, 3]
    w = X[:, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = X[:, :3] / w
    pts[np.abs(w[:, 0]) < 1e-12] = np.nan
    return pts


def triangulate_pair(
    kps0: np.ndarray,
    kps1: np.ndarray,
    cam0: Camera,
    cam1: Camera,
    device_from_cam0: Rigid3,
    device_from_cam1: Rigid3,
    config: TriangulationConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate matched keypoints of two posed cameras and gate them.

    Args:
        kps0: (M, 2) pixels in camera 0 (distorted, as observed).
        kps1: (M, 2) matching pixels in camera 1.
        cam0, cam1: intrinsics.
        device_from_cam0, device_from_cam1: VIO poses.
        config: gates.

    Returns:
        points_device (M, 3), angle_deg (M,), valid (M,) bool.
    """
    m = len(kps0)
    if m == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool)
    c0_from_d = device_from_cam0.inverse()
    c1_from_d = device_from_cam1.inverse()
    xy0 = image_to_normalized(cam0, kps0)
    xy1 = image_to_normalized(cam1, kps1)
    X = triangulate_dlt(xy0, xy1, c0_from_d, c1_from_d)
    finite = np.all(np.isfinite(X), axis=1)
    X = np.where(finite[:, None], X, 0.0)
    X0 = c0_from_d.transform(X)
    X1 = c1_from_d.transform(X)
    uv0, front0 = project(cam0, X0)
    uv1, front1 = project(cam1, X1)
    err0 = np.linalg.norm(uv0 - kps0, axis=1)
    err1 = np.linalg.norm(uv1 - kps1, axis=1)
    r0 = X - device_from_cam0.t
    r1 = X - device_from_cam1.t
    cosang = np.sum(r0 * r1, axis=1) / (np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1) + 1e-15)
    angle = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    valid = (
        finite
        & front0
        & front1
        & (err0 <= config.max_reproj_px)
        & (err1 <= config.max_reproj_px)
        & (angle >= config.min_angle_deg)
    )
    if config.max_depth_m > 0:
        valid &= (X0[:, 2] <= config.max_depth_m) & (X1[:, 2] <= config.max_depth_m)
    return X, angle, valid


def triangulate_frame(
    frame_idx: int,
    keypoints: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    device_from_cams: Sequence[Rigid3],
    neighbour_matches: dict[int, np.ndarray],
    config: TriangulationConfig,
) -> TriangulatedPoints:
    """Triangulate frame ``frame_idx``'s keypoints against each neighbour, keeping the widest valid angle.

    Args:
        frame_idx: index of the frame in the batch.
        keypoints: per frame, (N_f, 2) pixels.
        cameras: per frame, intrinsics.
        device_from_cams: per frame, VIO pose.
        neighbour_matches: {neighbour index: (M, 2) int matches (kp in frame_idx, kp in neighbour)}.
        config: gates.

    Returns:
        The frame's triangulated keypoints.
    """
    i = frame_idx
    best_angle = np.full(len(keypoints[i]), -1.0)
    best_point = np.zeros((len(keypoints[i]), 3))
    best_nb = np.full(len(keypoints[i]), -1, np.int64)
    best_nbkp = np.full(len(keypoints[i]), -1, np.int64)
    for j, matches in neighbour_matches.items():
        if len(matches) == 0:
            continue
        ki, kj = matches[:, 0], matches[:, 1]
        X, angle, valid = triangulate_pair(
            keypoints[i][ki], keypoints[j][kj], cameras[i], cameras[j], device_from_cams[i], device_from_cams[j], config
        )
        better = valid & (angle > best_angle[ki])
        best_angle[ki[better]] = angle[better]
        best_point[ki[better]] = X[better]
        best_nb[ki[better]] = j
        best_nbkp[ki[better]] = kj[better]
    sel = np.flatnonzero(best_nb >= 0)
    return TriangulatedPoints(sel.astype(np.int64), best_point[sel], best_angle[sel], best_nb[sel], best_nbkp[sel])
