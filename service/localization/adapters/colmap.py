"""The only module that imports pycolmap (pinned 4.2.1). Everything else passes numpy and marloc types.

pycolmap renamed its pose functions and result keys across releases; this adapter pins the 4.2.1 names
(``estimate_and_refine_absolute_pose``, ``estimate_and_refine_generalized_absolute_pose``, result keys
``cam_from_world`` / ``rig_from_world``, ``num_inliers``, ``inlier_mask``) and is covered by
``tests/test_adapter_colmap.py``.

pycolmap's own pixel convention puts the top-left pixel centre at (0.5, 0.5); marloc's is (0, 0). The PnP solvers
only see keypoints and principal points given in the *same* convention, so nothing needs shifting here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pycolmap

from ...geometry import Rigid3
from ..camera import Camera

PYCOLMAP_VERSION = pycolmap.__version__


@dataclass
class AbsolutePoseResult:
    """A robust absolute pose.

    Attributes:
        target_from_source: the estimated pose mapping the 3-D points' frame to the camera (or rig) frame,
            e.g. ``cam_from_world`` for a single camera, ``rig_from_world`` for a generalized camera.
        inlier_mask: (M,) bool over the input correspondences.
        num_inliers: number of inliers.
    """

    target_from_source: Rigid3
    inlier_mask: np.ndarray
    num_inliers: int


def to_colmap_camera(cam: Camera) -> pycolmap.Camera:
    """pycolmap camera with the same model name and parameter order."""
    return pycolmap.Camera(model=cam.model, width=int(cam.width), height=int(cam.height), params=list(cam.params))


def to_colmap_rigid(T: Rigid3) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.ascontiguousarray(T.R)), np.ascontiguousarray(T.t))


def from_colmap_rigid(T: pycolmap.Rigid3d) -> Rigid3:
    M = np.asarray(T.matrix())
    return Rigid3(M[:3, :3], M[:3, 3])


def _ransac_options(
    options: pycolmap.RANSACOptions, max_error_px: float, seed: int | None, max_trials: int, min_trials: int
) -> None:
    options.max_error = float(max_error_px)
    options.max_num_trials = int(max_trials)
    options.min_num_trials = int(min_trials)
    if seed is not None:
        options.random_seed = int(seed)


def _refinement_options(refine: bool) -> pycolmap.AbsolutePoseRefinementOptions:
    opts = pycolmap.AbsolutePoseRefinementOptions()
    opts.refine_focal_length = False
    opts.refine_extra_params = False
    if not refine:
        opts.max_num_iterations = 0
    return opts


def estimate_absolute_pose(
    points2D: np.ndarray,
    points3D: np.ndarray,
    camera: Camera,
    max_error_px: float = 3.0,
    seed: int | None = 0,
    max_trials: int = 10000,
    min_trials: int = 100,
    refine: bool = True,
) -> AbsolutePoseResult | None:
    """LO-RANSAC P3P + non-linear refinement (COLMAP).

    Args:
        points2D: (M, 2) observed (distorted) pixels in ``camera``.
        points3D: (M, 3) points in a source frame (e.g. world or device).
        camera: the observing camera (its distortion is handled by COLMAP).
        max_error_px: RANSAC reprojection threshold in pixels.
        seed: RANSAC random seed (reproducible runs).

    Returns:
        ``cam_from_source`` with inliers, or None when COLMAP finds nothing (fewer than 4 points included).
    """
    p2 = np.ascontiguousarray(points2D, dtype=np.float64).reshape(-1, 2)
    p3 = np.ascontiguousarray(points3D, dtype=np.float64).reshape(-1, 3)
    if len(p2) != len(p3):
        raise ValueError(f"points2D ({len(p2)}) and points3D ({len(p3)}) differ in length")
    if len(p2) < 4:
        return None
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = False
    _ransac_options(est.ransac, max_error_px, seed, max_trials, min_trials)
    out = pycolmap.estimate_and_refine_absolute_pose(p2, p3, to_colmap_camera(camera), est, _refinement_options(refine))
    if out is None:
        return None
    mask = np.asarray(out["inlier_mask"], dtype=bool).reshape(-1)
    return AbsolutePoseResult(from_colmap_rigid(out["cam_from_world"]), mask, int(mask.sum()))


def estimate_generalized_absolute_pose(
    points2D: np.ndarray,
    points3D: np.ndarray,
    camera_idxs: Sequence[int] | np.ndarray,
    cams_from_rig: Sequence[Rigid3],
    cameras: Sequence[Camera],
    max_error_px: float = 3.0,
    seed: int | None = 0,
    max_trials: int = 10000,
    min_trials: int = 100,
    refine: bool = True,
) -> AbsolutePoseResult | None:
    """Generalized (multi-camera) absolute pose: GP3P LO-RANSAC + refinement (COLMAP).

    With the *reference* cameras as the rig (``cams_from_rig[i]`` = reference i's ``cam_from_world``) and
    device-frame triangulated points as the 3-D points, the result's ``target_from_source`` is
    ``world_from_device`` directly (rig = reference world, source = device frame).

    Args:
        points2D: (M, 2) pixels, each in camera ``camera_idxs[m]``.
        points3D: (M, 3) points in the source frame.
        camera_idxs: (M,) index of the observing camera of each correspondence.
        cams_from_rig: per camera, the transform from the rig frame to that camera.
        cameras: per camera, its intrinsics.
        max_error_px: RANSAC threshold in pixels.

    Returns:
        ``rig_from_source`` with inliers, or None.
    """
    p2 = np.ascontiguousarray(points2D, dtype=np.float64).reshape(-1, 2)
    p3 = np.ascontiguousarray(points3D, dtype=np.float64).reshape(-1, 3)
    idx = [int(i) for i in np.asarray(camera_idxs).reshape(-1)]
    if not (len(p2) == len(p3) == len(idx)):
        raise ValueError("points2D, points3D and camera_idxs must have the same length")
    if len(cams_from_rig) != len(cameras):
        raise ValueError("cams_from_rig and cameras must have the same length")
    if len(p2) < 6:
        return None
    ransac = pycolmap.RANSACOptions()
    _ransac_options(ransac, max_error_px, seed, max_trials, min_trials)
    out = pycolmap.estimate_and_refine_generalized_absolute_pose(
        p2,
        p3,
        idx,
        [to_colmap_rigid(T) for T in cams_from_rig],
        [to_colmap_camera(c) for c in cameras],
        ransac,
        _refinement_options(refine),
    )
    if out is None:
        return None
    mask = np.asarray(out["inlier_mask"], dtype=bool).reshape(-1)
    # pycolmap 4.2.1 reports num_inliers inconsistently for the generalized solver: count the mask.
    return AbsolutePoseResult(from_colmap_rigid(out["rig_from_world"]), mask, int(mask.sum()))
