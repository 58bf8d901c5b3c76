"""Track merging before the joint bundle adjustment, and the pair rotation refined from matches before
triangulation (issue 13, "finer poses where references are far")."""

from __future__ import annotations

import numpy as np

from service.geometry import Rigid3, rotation_angle_deg, rotvec_to_matrix
from service.localization.batch.structure import Observations, merge_tracks, refine_pair_rotation
from service.localization.camera import Camera, image_to_normalized, project

CAM = Camera("PINHOLE", 1241, 376, (718.856, 718.856, 607.19, 185.22))


def _obs(point, view, uv) -> Observations:
    return Observations(np.asarray(point, np.int64), np.asarray(view, np.int64), np.asarray(uv, np.float64))


def test_merge_tracks_joins_points_sharing_a_keypoint_and_keeps_conflicts_apart() -> None:
    # Points 0 and 1: triangulated from pairs (0, 1) and (1, 2) through the same keypoint of frame 1 and matched
    # to the same reference keypoint -> one track seen by frames 0, 1, 2 and once by reference 0.
    # Points 2 and 3: share frame 0's keypoint (10, 10) but see two different keypoints of frame 1 -> a wrong
    # match somewhere: not merged.
    q = _obs(
        [0, 0, 1, 1, 2, 2, 3, 3],
        [0, 1, 1, 2, 0, 1, 0, 1],
        [[1, 1], [2, 2], [2, 2], [3, 3], [10, 10], [20, 20], [10, 10], [30, 30]],
    )
    r = _obs([0, 1, 2, 3], [0, 0, 0, 0], [[5, 5], [5, 5], [6, 6], [7, 7]])
    src = _obs([0, 1, 2, 3], [0, 1, 0, 0], r.uv)  # correspondence m -> ref obs m, from frame view[m]
    X = np.array([[0.0, 0, 10], [0.0, 0, 12], [1.0, 0, 8], [1.0, 0, 9]])
    q2, r2, src2, X2 = merge_tracks(q, r, src, X)
    assert len(X2) == 3
    # the merged track: 3 query observations (frames 0, 1, 2; frame 1's keypoint once), 1 reference observation
    merged = int(r2.point[np.flatnonzero((r2.uv == [5, 5]).all(axis=1))[0]])
    assert sorted(q2.view[q2.point == merged].tolist()) == [0, 1, 2]
    assert np.sum(r2.point == merged) == 1
    assert np.allclose(X2[merged], [0, 0, 11])  # median of its points
    # the conflicting pair stays two points with two query observations each
    others = [p for p in range(3) if p != merged]
    assert all(np.sum(q2.point == p) == 2 for p in others)
    assert len(r2.point) == 3 and len(q2.point) == 7
    # every source correspondence points at a reference observation of the same pixel; the merged one is shared
    assert np.allclose(r2.uv[src2.point], src.uv)
    assert src2.point[0] == src2.point[1] and src2.view.tolist() == [0, 1, 0, 0]


def test_merge_tracks_without_shared_keypoints_changes_nothing() -> None:
    q = _obs([0, 0, 1, 1], [0, 1, 0, 1], [[1, 1], [2, 2], [3, 3], [4, 4]])
    r = _obs([0, 1], [0, 0], [[5, 5], [6, 6]])
    X = np.array([[0.0, 0, 10], [1.0, 0, 9]])
    q2, r2, src2, X2 = merge_tracks(q, r, _obs([0, 1], [0, 1], r.uv), X)
    assert len(X2) == 2 and len(q2.point) == 4 and len(r2.point) == 2
    assert np.allclose(X2[r2.point], X[r.point])


def _pair(rng: np.random.Generator, n: int, noise_px: float, outliers: int):
    """Forward motion of 0.9 m with a small turn; matches of points 5-40 m ahead, pixel noise, outliers."""
    cam1_from_cam0 = Rigid3(rotvec_to_matrix([0.002, 0.01, -0.001]), np.zeros(3))
    centre1 = np.array([0.05, -0.01, 0.9])  # camera 1's centre in camera 0
    cam1_from_cam0 = Rigid3(cam1_from_cam0.R, -cam1_from_cam0.R @ centre1)
    z = rng.uniform(5, 40, n)
    X0 = np.stack([rng.uniform(-0.8, 0.8, n) * z, rng.uniform(-0.25, 0.25, n) * z, z], axis=1)
    uv0, f0 = project(CAM, X0)
    uv1, f1 = project(CAM, cam1_from_cam0.transform(X0))
    uv0 = uv0 + rng.normal(0, noise_px, uv0.shape)
    uv1 = uv1 + rng.normal(0, noise_px, uv1.shape)
    uv1[:outliers] = rng.uniform([0, 0], [1241, 376], (outliers, 2))
    return image_to_normalized(CAM, uv0), image_to_normalized(CAM, uv1), cam1_from_cam0


def test_refine_pair_rotation_recovers_the_rotation_the_vio_got_wrong() -> None:
    rng = np.random.default_rng(13)
    xy0, xy1, truth = _pair(rng, 400, noise_px=0.7, outliers=60)
    # VIO: the right baseline, the rotation 0.3 deg off (a few VIO steps of 0.1 deg per axis)
    R_vio = rotvec_to_matrix(np.radians([0.2, -0.15, 0.15])) @ truth.R
    centre1 = -truth.R.T @ truth.t
    vio = Rigid3(R_vio, -R_vio @ centre1)
    assert rotation_angle_deg(vio.R @ truth.R.T) > 0.25
    R, inliers = refine_pair_rotation(xy0, xy1, vio, CAM.focal_xy[0], huber_px=1.0)
    err = rotation_angle_deg(R @ truth.R.T)
    print(f"rotation error: VIO {rotation_angle_deg(vio.R @ truth.R.T):.3f} deg -> refined {err:.4f} deg")
    assert err < 0.02, err
    assert 300 <= inliers <= 340  # the 60 outliers are not inliers, most of the 340 good matches are


def test_refine_pair_rotation_keeps_an_exact_rotation() -> None:
    rng = np.random.default_rng(14)
    xy0, xy1, truth = _pair(rng, 200, noise_px=0.0, outliers=0)
    R, inliers = refine_pair_rotation(xy0, xy1, truth, CAM.focal_xy[0])
    assert rotation_angle_deg(R @ truth.R.T) < 1e-6 and inliers == 200
