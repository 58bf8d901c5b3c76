"""Rigid transforms and rotations in plain numpy.

Conventions used everywhere in marloc:

- A transform is named by its frames, ``b_from_a``: it maps a point expressed in frame ``a`` to frame ``b``,
  ``x_b = R @ x_a + t``. So ``world_from_cam.t`` is the camera centre in the world and ``cam_from_world`` is what
  COLMAP stores.
- Quaternions are **[qw, qx, qy, qz]** (scalar first, Hamilton, unit norm) unless a name says ``xyzw``.
- Camera axes are OpenCV's (x right, y down, z forward) unless a name says otherwise.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


def quat_wxyz_to_matrix(q_wxyz: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion.

    Args:
        q_wxyz: (4,) quaternion [qw, qx, qy, qz]; it is normalised first (must not be zero).

    Returns:
        (3, 3) rotation matrix.
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"invalid quaternion {q!r}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [qw, qx, qy, qz] with qw >= 0 of a (3, 3) rotation matrix."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rotvec_to_matrix(rotvec: Sequence[float] | np.ndarray) -> np.ndarray:
    """(3, 3) rotation of an axis-angle vector (radians), Rodrigues' formula."""
    r = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(r)
    K = skew(r / theta) if theta > 1e-15 else skew(r)
    if theta < 1e-15:
        return np.eye(3) + K
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(3,) axis-angle vector (radians) of a (3, 3) rotation matrix."""
    q = matrix_to_quat_wxyz(R)
    s = np.linalg.norm(q[1:])
    if s < 1e-15:
        return 2.0 * q[1:]
    angle = 2.0 * np.arctan2(s, q[0])
    return q[1:] / s * angle


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix of a (3,) vector."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=np.float64)


# Batched SO(3), (N, ...) arrays at once (the bundle adjustment's): ``exp_so3`` / ``log_so3`` are
# ``rotvec_to_matrix`` / ``matrix_to_rotvec`` applied row by row (same formulas, same branches).


def skew_batch(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices ``[v]ₓ`` of (N, 3) vectors."""
    K = np.zeros((len(v), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return K


def exp_so3(w: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of (N, 3) axis-angle vectors (radians), Rodrigues (as ``rotvec_to_matrix``)."""
    theta = np.linalg.norm(w, axis=1)
    small = theta < 1e-15
    K = skew_batch(w / np.where(small, 1.0, theta)[:, None])
    s = np.where(small, 1.0, np.sin(theta))[:, None, None]
    c = np.where(small, 0.0, 1.0 - np.cos(theta))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """(N, 3) axis-angle vectors (radians) of (N, 3, 3) rotations, through the quaternion as ``matrix_to_rotvec``."""
    n = len(R)
    tr = np.trace(R, axis1=1, axis2=2)
    d0, d1, d2 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    a21, a12 = R[:, 2, 1] - R[:, 1, 2], R[:, 1, 2] + R[:, 2, 1]
    a02, a20 = R[:, 0, 2] - R[:, 2, 0], R[:, 0, 2] + R[:, 2, 0]
    a10, a01 = R[:, 1, 0] - R[:, 0, 1], R[:, 0, 1] + R[:, 1, 0]
    q = np.empty((n, 4))
    # the four branches of matrix_to_quat_wxyz, each evaluated where it is the one taken
    b0 = tr > 0
    b1 = ~b0 & (d0 > d1) & (d0 > d2)
    b2 = ~b0 & ~b1 & (d1 > d2)
    b3 = ~(b0 | b1 | b2)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.sqrt(tr + 1.0) * 2
        q[b0] = np.stack([0.25 * s, a21 / s, a02 / s, a10 / s], axis=1)[b0]
        s = np.sqrt(1.0 + d0 - d1 - d2) * 2
        q[b1] = np.stack([a21 / s, 0.25 * s, a01 / s, a20 / s], axis=1)[b1]
        s = np.sqrt(1.0 + d1 - d0 - d2) * 2
        q[b2] = np.stack([a02 / s, a01 / s, 0.25 * s, a12 / s], axis=1)[b2]
        s = np.sqrt(1.0 + d2 - d0 - d1) * 2
        q[b3] = np.stack([a10 / s, a20 / s, a12 / s, 0.25 * s], axis=1)[b3]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] >= 0, 1.0, -1.0)
    sn = np.linalg.norm(q[:, 1:], axis=1)
    tiny = sn < 1e-15
    scale = np.where(tiny, 2.0, 2.0 * np.arctan2(sn, q[:, 0]) / np.where(tiny, 1.0, sn))
    return q[:, 1:] * scale[:, None]


def right_jacobian_inv_so3(phi: np.ndarray) -> np.ndarray:
    """(N, 3, 3) inverse right Jacobians of SO(3): ``Log(Exp(φ) Exp(δ)) ≈ φ + Jr⁻¹(φ) δ``, for (N, 3) ``φ``."""
    theta = np.linalg.norm(phi, axis=1)
    K = skew_batch(phi)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    coef = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, 1.0 / ts**2 - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)))
    return np.eye(3) + 0.5 * K + coef[:, None, None] * (K @ K)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Full rotation angle (degrees, in [0, 180]) of a (3, 3) rotation matrix."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> bool:
    """True when ``R`` is a finite (3, 3) proper rotation (orthonormal, det +1) within ``atol``."""
    R = np.asarray(R, dtype=np.float64)
    return (
        R.shape == (3, 3)
        and bool(np.all(np.isfinite(R)))
        and np.allclose(R @ R.T, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
    )


@dataclass(frozen=True)
class Rigid3:
    """A rigid transform ``b_from_a``: ``x_b = R @ x_a + t``.

    Attributes:
        R: (3, 3) rotation.
        t: (3,) translation (metres); for ``world_from_cam`` it is the camera centre in the world.
    """

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @staticmethod
    def identity() -> Rigid3:
        return Rigid3(np.eye(3), np.zeros(3))

    @staticmethod
    def from_qt(q_wxyz: Sequence[float] | np.ndarray, t: Sequence[float] | np.ndarray) -> Rigid3:
        """From a quaternion [qw, qx, qy, qz] and a (3,) translation."""
        return Rigid3(quat_wxyz_to_matrix(q_wxyz), np.asarray(t, dtype=np.float64))

    @staticmethod
    def from_qt7(qt: Sequence[float] | np.ndarray) -> Rigid3:
        """From the 7-vector ``[qw, qx, qy, qz, tx, ty, tz]`` used in marloc's files."""
        qt = np.asarray(qt, dtype=np.float64).reshape(7)
        return Rigid3.from_qt(qt[:4], qt[4:])

    @staticmethod
    def from_matrix(T: np.ndarray) -> Rigid3:
        """From a (4, 4) or (3, 4) homogeneous matrix."""
        T = np.asarray(T, dtype=np.float64)
        return Rigid3(T[:3, :3], T[:3, 3])

    @property
    def q_wxyz(self) -> np.ndarray:
        """(4,) quaternion [qw, qx, qy, qz], qw >= 0."""
        return matrix_to_quat_wxyz(self.R)

    def to_qt7(self) -> np.ndarray:
        """(7,) ``[qw, qx, qy, qz, tx, ty, tz]``."""
        return np.concatenate([self.q_wxyz, self.t])

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def inverse(self) -> Rigid3:
        """``a_from_b`` of this ``b_from_a``."""
        return Rigid3(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: Rigid3) -> Rigid3:
        """Composition: ``c_from_b @ b_from_a = c_from_a``."""
        return Rigid3(self.R @ other.R, self.R @ other.t + self.t)

    def transform(self, points_a: np.ndarray) -> np.ndarray:
        """Map (N, 3) points from frame a to frame b."""
        return np.asarray(points_a, dtype=np.float64) @ self.R.T + self.t

    def is_valid(self, atol: float = 1e-6) -> bool:
        """Finite translation and a proper rotation."""
        return is_rotation(self.R, atol) and bool(np.all(np.isfinite(self.t)))


def central_jacobian(residuals_at: Callable[[np.ndarray], np.ndarray], n: int, eps: float) -> np.ndarray:
    """(M, n) central-difference Jacobian of ``residuals_at`` (an (n,) step -> residuals of any shape, M values
    flattened) at the zero step: column k is ``(r(+eps e_k) - r(-eps e_k)) / (2 eps)``."""
    cols = []
    for k in range(n):
        xi = np.zeros(n)
        xi[k] = eps
        cols.append((np.reshape(residuals_at(xi), -1) - np.reshape(residuals_at(-xi), -1)) / (2 * eps))
    return np.stack(cols, axis=1)


def pose_errors(est_cam_from_world: Rigid3, gt_cam_from_world: Rigid3) -> tuple[float, float]:
    """Translation error (m, distance of camera centres) and rotation error (deg, angle of R_est R_gtᵀ)."""
    c_est = est_cam_from_world.inverse().t
    c_gt = gt_cam_from_world.inverse().t
    dt = float(np.linalg.norm(c_est - c_gt))
    dr = rotation_angle_deg(est_cam_from_world.R @ gt_cam_from_world.R.T)
    return dt, dr
