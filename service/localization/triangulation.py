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

from ..geometry import Rigid3
from .camera import Camera, image_to_normalized, project
from .config import StageConfig


class TriangulationConfig(StageConfig):
    """Triangulation gates.

    Attributes:
        max_reproj_px: maximum reprojection error in both views (pixels).
        min_angle_deg: minimum triangulation angle (degrees).
        min_points: a frame with fewer valid points is reported ``too_few_triangulated``.
        max_depth_m: discard points farther than this from the camera (0 = no limit).
    """

    max_reproj_px: float = Field(4.0, gt=0)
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


def _adjugate4(a: np.ndarray) -> np.ndarray:
    """Adjugate (``det(A) · A⁻¹``, defined for singular A too) of a batch of 4x4 matrices.

    Laplace expansion on the 2x2 minors of rows (0, 1) and rows (2, 3).

    Args:
        a: (4, 4, N) matrices, entry-major (``a[i, j]`` is the (N,) entry (i, j)), so every term below is one
            contiguous elementwise operation.

    Returns:
        (4, 4, N) adjugates, entry-major.
    """
    s0 = a[0, 0] * a[1, 1] - a[1, 0] * a[0, 1]
    s1 = a[0, 0] * a[1, 2] - a[1, 0] * a[0, 2]
    s2 = a[0, 0] * a[1, 3] - a[1, 0] * a[0, 3]
    s3 = a[0, 1] * a[1, 2] - a[1, 1] * a[0, 2]
    s4 = a[0, 1] * a[1, 3] - a[1, 1] * a[0, 3]
    s5 = a[0, 2] * a[1, 3] - a[1, 2] * a[0, 3]
    c5 = a[2, 2] * a[3, 3] - a[3, 2] * a[2, 3]
    c4 = a[2, 1] * a[3, 3] - a[3, 1] * a[2, 3]
    c3 = a[2, 1] * a[3, 2] - a[3, 1] * a[2, 2]
    c2 = a[2, 0] * a[3, 3] - a[3, 0] * a[2, 3]
    c1 = a[2, 0] * a[3, 2] - a[3, 0] * a[2, 2]
    c0 = a[2, 0] * a[3, 1] - a[3, 0] * a[2, 1]
    b = np.empty_like(a)
    b[0, 0] = a[1, 1] * c5 - a[1, 2] * c4 + a[1, 3] * c3
    b[0, 1] = -a[0, 1] * c5 + a[0, 2] * c4 - a[0, 3] * c3
    b[0, 2] = a[3, 1] * s5 - a[3, 2] * s4 + a[3, 3] * s3
    b[0, 3] = -a[2, 1] * s5 + a[2, 2] * s4 - a[2, 3] * s3
    b[1, 0] = -a[1, 0] * c5 + a[1, 2] * c2 - a[1, 3] * c1
    b[1, 1] = a[0, 0] * c5 - a[0, 2] * c2 + a[0, 3] * c1
    b[1, 2] = -a[3, 0] * s5 + a[3, 2] * s2 - a[3, 3] * s1
    b[1, 3] = a[2, 0] * s5 - a[2, 2] * s2 + a[2, 3] * s1
    b[2, 0] = a[1, 0] * c4 - a[1, 1] * c2 + a[1, 3] * c0
    b[2, 1] = -a[0, 0] * c4 + a[0, 1] * c2 - a[0, 3] * c0
    b[2, 2] = a[3, 0] * s4 - a[3, 1] * s2 + a[3, 3] * s0
    b[2, 3] = -a[2, 0] * s4 + a[2, 1] * s2 - a[2, 3] * s0
    b[3, 0] = -a[1, 0] * c3 + a[1, 1] * c1 - a[1, 2] * c0
    b[3, 1] = a[0, 0] * c3 - a[0, 1] * c1 + a[0, 2] * c0
    b[3, 2] = -a[3, 0] * s3 + a[3, 1] * s1 - a[3, 2] * s0
    b[3, 3] = a[2, 0] * s3 - a[2, 1] * s1 + a[2, 2] * s0
    return b


_POWER_ITERATIONS = 6
_POWER_TOL = 1e-12
# Rows of the DLT matrices have unit norm, so the adjugate's entries carry a rounding error of ~1e-15 whatever
# the point: below this size (σ₁σ₂σ₃, i.e. σ₃ ≲ 1e-6: no parallax, rank < 3) its direction is not trusted.
_MIN_ADJUGATE = 1e-6


def _smallest_right_singular_vectors(a: np.ndarray) -> np.ndarray:
    """Unit right singular vector of the smallest singular value of each 4x4 matrix (sign arbitrary).

    Power iteration on ``adj(A) adj(A)ᵀ = det(A)² (AᵀA)⁻¹``, whose dominant eigenvector is the wanted one; it
    converges by ``(σ₄/σ₃)²`` per step, i.e. in a few steps for every point with some parallax (σ₄ ≈ 0 on exact
    data: the matrix is then rank-deficient, which the adjugate handles, unlike an inverse). Matrices whose
    iterate still moves by more than ``_POWER_TOL`` after ``_POWER_ITERATIONS`` steps, or whose adjugate is
    too small to be more than rounding (``_MIN_ADJUGATE``: tiny parallax, rank < 3), or non-finite ones, are
    solved by ``np.linalg.svd``, so every result is the SVD's up to rounding.

    Args:
        a: (4, 4, N) matrices, entry-major, with rows of unit norm (or zero).

    Returns:
        (N, 4) unit vectors.
    """
    n = a.shape[2]
    b = _adjugate4(a)
    c = np.einsum("ikn,jkn->ijn", b, b)  # (4, 4, N), symmetric positive semi-definite
    # start from the column of c with the largest diagonal entry (it has the largest overlap with the answer)
    k = np.argmax(np.einsum("iin->in", c), axis=0)
    v = c[:, k, np.arange(n)]
    prev = v
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        v = v / np.sqrt(np.einsum("in,in->n", v, v))
        for _ in range(_POWER_ITERATIONS):
            prev = v
            v = np.einsum("ijn,jn->in", c, v)
            v = v / np.sqrt(np.einsum("in,in->n", v, v))
        d = v - prev
        converged = np.einsum("in,in->n", d, d) < _POWER_TOL**2  # False for NaN
        converged &= np.abs(b).max(axis=(0, 1)) >= _MIN_ADJUGATE
    out = np.ascontiguousarray(v.T)
    if not converged.all():
        rest = ~converged
        _, _, vt = np.linalg.svd(a[:, :, rest].transpose(2, 0, 1))
        out[rest] = vt[:, 3]
    return out


def triangulate_dlt(
    xy0: np.ndarray, xy1: np.ndarray, cam0_from_dev: Rigid3, cam1_from_dev: Rigid3
) -> np.ndarray:
    """Linear (DLT) triangulation of normalised correspondences.

    Homogeneous DLT: each point is the unit 4-vector ``X̃`` minimising ``‖A X̃‖`` with the four rows of ``A``
    (``x·P[2] − P[0]``, ``y·P[2] − P[1]`` of both cameras) normalised, i.e. the right singular vector of the
    smallest singular value of ``A``; it is found by power iteration for the whole batch at once (see
    :func:`_smallest_right_singular_vectors`), with ``np.linalg.svd`` for the few ill-conditioned points.

    Args:
        xy0: (M, 2) undistorted normalised coordinates in camera 0.
        xy1: (M, 2) undistorted normalised coordinates in camera 1.
        cam0_from_dev: device-to-camera-0 pose.
        cam1_from_dev: device-to-camera-1 pose.

    Returns:
        (M, 3) points in the device frame (NaN where degenerate: at infinity, ``|X̃₄| < 1e-12``).
    """
    xy0 = np.asarray(xy0, dtype=np.float64).reshape(-1, 2)
    xy1 = np.asarray(xy1, dtype=np.float64).reshape(-1, 2)
    if len(xy0) == 0:
        return np.zeros((0, 3))
    P0 = np.hstack([cam0_from_dev.R, cam0_from_dev.t[:, None]])
    P1 = np.hstack([cam1_from_dev.R, cam1_from_dev.t[:, None]])
    a = np.empty((4, 4, len(xy0)))  # entry-major: a[row, col] is (M,)
    a[0] = P0[2][:, None] * xy0[:, 0] - P0[0][:, None]
    a[1] = P0[2][:, None] * xy0[:, 1] - P0[1][:, None]
    a[2] = P1[2][:, None] * xy1[:, 0] - P1[0][:, None]
    a[3] = P1[2][:, None] * xy1[:, 1] - P1[1][:, None]
    a /= np.sqrt(np.einsum("ijn,ijn->in", a, a))[:, None, :] + 1e-15
    X = _smallest_right_singular_vectors(a)
    w = X[:, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = X[:, :3] / w
    pts[~(np.abs(w[:, 0]) >= 1e-12)] = np.nan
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
    if len(kps0) == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool)
    xy0 = image_to_normalized(cam0, kps0)
    xy1 = image_to_normalized(cam1, kps1)
    return _triangulate_and_gate(kps0, kps1, xy0, xy1, cam0, cam1, device_from_cam0, device_from_cam1, config)


def _triangulate_and_gate(
    kps0: np.ndarray,
    kps1: np.ndarray,
    xy0: np.ndarray,
    xy1: np.ndarray,
    cam0: Camera,
    cam1: Camera,
    device_from_cam0: Rigid3,
    device_from_cam1: Rigid3,
    config: TriangulationConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`triangulate_pair` given the (M, 2) undistorted normalised coordinates ``xy0``, ``xy1`` of the pixels."""
    c0_from_d = device_from_cam0.inverse()
    c1_from_d = device_from_cam1.inverse()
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
    pair_matches = {(min(i, j), max(i, j)): (m if i < j else m[:, ::-1]) for j, m in neighbour_matches.items()}
    pairs = triangulate_pairs(pair_matches, keypoints, cameras, device_from_cams, config)
    return frame_points_from_pairs(i, len(keypoints[i]), list(neighbour_matches), pairs)


PairTriangulation = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def triangulate_pairs(
    pair_matches: dict[tuple[int, int], np.ndarray],
    keypoints: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    device_from_cams: Sequence[Rigid3],
    config: TriangulationConfig,
) -> dict[tuple[int, int], PairTriangulation]:
    """Triangulate every matched frame pair once (the DLT and all gates are symmetric in the two views).

    Args:
        pair_matches: {(a, b) with a < b: (M, 2) int matches (kp in a, kp in b)}.
        keypoints, cameras, device_from_cams: per frame, as in :func:`triangulate_frame`.
        config: gates.

    Returns:
        {(a, b): (kp_a (M,), kp_b (M,), points_device (M, 3), angle_deg (M,), valid (M,))}.
    """
    xy: dict[int, np.ndarray] = {}
    out: dict[tuple[int, int], PairTriangulation] = {}
    for (a, b), m in pair_matches.items():
        if len(m) == 0:
            continue
        for f in (a, b):
            if f not in xy:  # each frame's keypoints are undistorted once, for all its pairs
                xy[f] = image_to_normalized(cameras[f], keypoints[f])
        ka, kb = m[:, 0], m[:, 1]
        X, angle, valid = _triangulate_and_gate(
            keypoints[a][ka], keypoints[b][kb], xy[a][ka], xy[b][kb], cameras[a], cameras[b],
            device_from_cams[a], device_from_cams[b], config,
        )
        out[(a, b)] = (ka, kb, X, angle, valid)
    return out


def frame_points_from_pairs(
    frame_idx: int, num_keypoints: int, neighbours: Sequence[int], pairs: dict[tuple[int, int], PairTriangulation]
) -> TriangulatedPoints:
    """A frame's triangulated keypoints (the widest valid angle per keypoint) from pairs triangulated once by
    :func:`triangulate_pairs` (the DLT and all gates are symmetric in the two views, so a pair serves both frames).

    Args:
        frame_idx: the frame.
        num_keypoints: its number of keypoints.
        neighbours: its neighbours, in visiting order (ties in angle go to the first).
        pairs: the batch's triangulated pairs.
    """
    i = frame_idx
    best_angle = np.full(num_keypoints, -1.0)
    best_point = np.zeros((num_keypoints, 3))
    best_nb = np.full(num_keypoints, -1, np.int64)
    best_nbkp = np.full(num_keypoints, -1, np.int64)
    for j in neighbours:
        res = pairs.get((min(i, j), max(i, j)))
        if res is None:
            continue
        ka, kb, X, angle, valid = res
        ki, kj = (ka, kb) if i < j else (kb, ka)
        better = valid & (angle > best_angle[ki])
        best_angle[ki[better]] = angle[better]
        best_point[ki[better]] = X[better]
        best_nb[ki[better]] = j
        best_nbkp[ki[better]] = kj[better]
    sel = np.flatnonzero(best_nb >= 0)
    return TriangulatedPoints(sel.astype(np.int64), best_point[sel], best_angle[sel], best_nb[sel], best_nbkp[sel])
