"""Residuals of the batch bundle adjustment (:func:`~service.localization.batch.structure.bundle_adjust_batch`).

Three kinds, all evaluated for every observation / factor at once: query reprojections (a query frame's pose and
a point), reference reprojections (a point against a fixed, posed reference) and the VIO between-factors of
consecutive query frames. Jacobians are analytic: the chain rule through the camera-frame point
(:func:`query_jacobians`, :func:`project_jacobian`) and :func:`vio_factors`. Poses are ``world_from_cam``,
perturbed on the right (``T ∘ Exp([ω, v])``, gtsam order); points are in the world frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ...geometry import Rigid3, log_so3, right_jacobian_inv_so3, skew_batch
from ..camera import Camera, project


@dataclass
class Observations:
    """Observations of points.

    Attributes:
        point: (O,) index of the observed point.
        view: (O,) index of the observing view (query frame or reference, depending on the set).
        uv: (O, 2) observed pixels.
    """

    point: np.ndarray
    view: np.ndarray
    uv: np.ndarray

    def subset(self, mask: np.ndarray) -> Observations:
        return Observations(self.point[mask], self.view[mask], self.uv[mask])


# Models whose ``camera.project`` is the pinhole + OpenCV (k1, k2, p1, p2) polynomial with ``Camera.dist_coeffs``;
# any other model gets a numeric Jacobian of ``project`` itself.
_POLYNOMIAL_MODELS = frozenset({"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"})


def project_jacobian(cam: Camera, points_cam: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`camera.project` (pixels) with respect to the camera-frame point.

    Args:
        cam: the camera.
        points_cam: (N, 3) points in the camera frame (OpenCV axes).

    Returns:
        (N, 2, 3) ``d uv / d X_cam``; zero for points not in front of the camera (their residual is a constant).
    """
    if cam.model not in _POLYNOMIAL_MODELS:
        return project_jacobian_numeric(cam, points_cam)
    Xc = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    front = Xc[:, 2] > 1e-9
    iz = np.where(front, 1.0 / np.where(front, Xc[:, 2], 1.0), 0.0)
    x, y = Xc[:, 0] * iz, Xc[:, 1] * iz
    fx, fy = cam.focal_xy
    # d(xd, yd) / d(x, y) of the distortion polynomial (identity when undistorted)
    if cam.is_distorted:
        k1, k2, p1, p2 = cam.dist_coeffs
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dradial = 2 * (k1 + 2 * k2 * r2)  # d radial / d(r²) · 2, so d radial / dx = dradial · x
        dxx = radial + dradial * x * x + 2 * p1 * y + 6 * p2 * x
        dxy = dradial * x * y + 2 * p1 * x + 2 * p2 * y
        dyx = dradial * x * y + 2 * p1 * x + 2 * p2 * y
        dyy = radial + dradial * y * y + 6 * p1 * y + 2 * p2 * x
    else:
        dxx = dyy = np.ones(len(Xc))
        dxy = dyx = np.zeros(len(Xc))
    # d(x, y) / d X_cam = [[1/z, 0, -x/z], [0, 1/z, -y/z]]
    J = np.empty((len(Xc), 2, 3))
    J[:, 0, 0] = fx * dxx * iz
    J[:, 0, 1] = fx * dxy * iz
    J[:, 0, 2] = -fx * (dxx * x + dxy * y) * iz
    J[:, 1, 0] = fy * dyx * iz
    J[:, 1, 1] = fy * dyy * iz
    J[:, 1, 2] = -fy * (dyx * x + dyy * y) * iz
    return J


def project_jacobian_numeric(cam: Camera, points_cam: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(N, 2, 3) central-difference Jacobian of :func:`camera.project` for (N, 3) camera-frame points."""
    Xc = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    J = np.empty((len(Xc), 2, 3))
    for k in range(3):
        step = h * np.maximum(np.abs(Xc[:, 2]), 1.0)
        Xp, Xm = Xc.copy(), Xc.copy()
        Xp[:, k] += step
        Xm[:, k] -= step
        up, _ = project(cam, Xp)
        um, _ = project(cam, Xm)
        J[:, :, k] = (up - um) / (2 * step[:, None])
    J[~(Xc[:, 2] > 1e-9)] = 0.0
    return J


class CameraGroups:
    """Observations grouped by (equal) intrinsics, so each distinct camera is projected once per evaluation.

    Args:
        cameras: per view, intrinsics.
        view: (O,) index of the observing view of each observation.
    """

    def __init__(self, cameras: Sequence[Camera], view: np.ndarray) -> None:
        by_camera: dict[Camera, list[int]] = {}
        for v in np.unique(view):
            by_camera.setdefault(cameras[int(v)], []).append(int(v))
        self.groups: list[tuple[Camera, np.ndarray]] = [
            (cam, np.flatnonzero(np.isin(view, views))) for cam, views in by_camera.items()
        ]
        self.n = len(view)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(O, 2) pixels and (O,) in-front mask of (O, 3) camera-frame points (one per observation)."""
        uv = np.empty((self.n, 2))
        front = np.empty(self.n, bool)
        for cam, sel in self.groups:
            uv[sel], front[sel] = project(cam, points_cam[sel])
        return uv, front

    def jacobian(self, points_cam: np.ndarray) -> np.ndarray:
        """(O, 2, 3) ``d uv / d X_cam`` of (O, 3) camera-frame points (zero behind the camera)."""
        J = np.empty((self.n, 2, 3))
        for cam, sel in self.groups:
            J[sel] = project_jacobian(cam, points_cam[sel])
        return J


def vio_factors(
    R: np.ndarray, t: np.ndarray, MRt: np.ndarray, Mt: np.ndarray, sqrt_info: np.ndarray, jacobians: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """Whitened VIO between-factor residuals of all consecutive frame pairs, and their Jacobians.

    The residual of pair (f, f+1) is ``[Log(E.R), E.t] · sqrt_info_f`` with ``E = M_f⁻¹ T_f⁻¹ T_f+1``. With
    ``A = T_f⁻¹ T_f+1 = (R_A, t_A)``, ``φ = Log(E.R)`` and right perturbations ``T ∘ Exp([ω, v])``:
    ``dφ = Jr⁻¹(φ) (ω_f+1 − E.Rᵀ R_Mᵀ ω_f)`` and ``dE.t = R_Mᵀ [t_A]ₓ ω_f − R_Mᵀ v_f + E.R v_f+1``.

    Args:
        R: (F, 3, 3) rotations of world_from_cam.
        t: (F, 3) camera centres in the world.
        MRt: (F-1, 3, 3) transposed rotations ``R_Mᵀ`` of the measurements ``M_f = cam_f_from_cam_f+1``.
        Mt: (F-1, 3) translations of the measurements.
        sqrt_info: (F-1, 6) inverse sigmas.
        jacobians: also return the Jacobians.

    Returns:
        (F-1, 6) residuals and (F-1, 6, 12) Jacobians w.r.t. ``[ω_f, v_f, ω_f+1, v_f+1]`` (or None).
    """
    RA = np.einsum("fji,fjk->fik", R[:-1], R[1:])
    tA = np.einsum("fji,fj->fi", R[:-1], t[1:] - t[:-1])
    ER = MRt @ RA
    phi = log_so3(ER)
    Et = np.einsum("fij,fj->fi", MRt, tA - Mt)
    res = np.concatenate([phi, Et], axis=1) * sqrt_info
    if not jacobians:
        return res, None
    Jri = right_jacobian_inv_so3(phi)
    J = np.zeros((len(ER), 6, 12))
    J[:, :3, 0:3] = -Jri @ ER.transpose(0, 2, 1) @ MRt
    J[:, :3, 6:9] = Jri
    J[:, 3:, 0:3] = MRt @ skew_batch(tA)
    J[:, 3:, 3:6] = -MRt
    J[:, 3:, 9:12] = ER
    return res, J * sqrt_info[:, :, None]


def vio_information(Jv: np.ndarray, F: int) -> np.ndarray:
    """(6F, 6F) information ``Jᵀ J`` of the VIO factors between consecutive frames, from their whitened
    Jacobians ``Jv`` (F-1, k, 12) with respect to [frame f, frame f+1] (6 each)."""
    Hf = Jv.transpose(0, 2, 1) @ Jv  # (F-1, 12, 12)
    H4 = np.zeros((F, 6, F, 6))
    f0 = np.arange(F - 1)
    for a in (0, 1):
        for b in (0, 1):
            H4[f0 + a, :, f0 + b, :] += Hf[:, 6 * a : 6 * a + 6, 6 * b : 6 * b + 6]
    return H4.reshape(6 * F, 6 * F)


def query_jacobians(Jpi: np.ndarray, R_obs: np.ndarray, Xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of query pixel residuals w.r.t. their world point and their camera's pose.

    With ``world_from_cam = (R, t)`` perturbed as ``(R Exp(ω), t + R v)`` and ``Xc = Rᵀ (X − t)``:
    ``dXc = [Xc]ₓ ω − v + Rᵀ dX``.

    Args:
        Jpi: (O, 2, 3) projection Jacobians ``d uv / d Xc``.
        R_obs: (O, 3, 3) world_from_cam rotation of each observation's camera.
        Xc: (O, 3) camera-frame points.

    Returns:
        (O, 2, 3) ``d r / d X`` and (O, 2, 6) ``d r / d [ω, v]``.
    """
    J_x = Jpi @ R_obs.transpose(0, 2, 1)
    J_c = np.empty((len(Jpi), 2, 6))
    a0, a1, a2 = Jpi[:, :, 0], Jpi[:, :, 1], Jpi[:, :, 2]
    x0, x1, x2 = Xc[:, 0:1], Xc[:, 1:2], Xc[:, 2:3]
    J_c[:, :, 0] = a1 * x2 - a2 * x1  # each row a of Jπ: a [Xc]ₓ = a × Xc
    J_c[:, :, 1] = a2 * x0 - a0 * x2
    J_c[:, :, 2] = a0 * x1 - a1 * x0
    J_c[:, :, 3:] = -Jpi
    return J_x, J_c


@dataclass
class State:
    """Poses, points and everything the Jacobians need at them.

    Attributes:
        R: (F, 3, 3) rotations of world_from_cam.
        t: (F, 3) camera centres in the world.
        X: (P, 3) points in the world.
        Xc_q: (Q, 3) query observations' points in their camera frames.
        Xc_r: (Rn, 3) reference observations' points in their camera frames.
        rq: (Q, 2) query pixel residuals (1e3 behind the camera).
        rr: (Rn, 2) reference pixel residuals.
        rv: (F-1, 6) whitened VIO residuals.
    """

    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    Xc_q: np.ndarray
    Xc_r: np.ndarray
    rq: np.ndarray
    rr: np.ndarray
    rv: np.ndarray


class BatchResiduals:
    """The fixed data of one bundle adjustment problem and its residuals at a state.

    Args:
        query_obs, query_cameras, ref_obs, ref_cam_from_world, ref_cameras, vio_cam_from_next, vio_sigmas: the
            problem, as :func:`~service.localization.batch.structure.bundle_adjust_batch` takes it.
        n_frames: F, the number of query frames.
        huber_px: Huber threshold (pixels) of the reprojection terms.

    Attributes:
        qf, qp: (Q,) frame and point of each query observation; ``rview``, ``rp``: (Rn,) reference and point of
            each reference observation.
        ref_R: (Rn, 3, 3) rotation of ``cam_from_world`` of each reference observation's reference.
        MRt, Mt: (F-1, 3, 3) transposed rotations and (F-1, 3) translations of the VIO measurements.
        sqrt_info: (F-1, 6) inverse VIO sigmas.
    """

    def __init__(
        self,
        query_obs: Observations,
        query_cameras: Sequence[Camera],
        ref_obs: Observations,
        ref_cam_from_world: Sequence[Rigid3],
        ref_cameras: Sequence[Camera],
        vio_cam_from_next: Sequence[Rigid3],
        vio_sigmas: np.ndarray,
        n_frames: int,
        huber_px: float,
    ) -> None:
        F = n_frames
        self.F, self.huber_px = F, huber_px
        self.sqrt_info = 1.0 / np.asarray(vio_sigmas, dtype=np.float64).reshape(-1, 6) if F > 1 else np.zeros((0, 6))
        self.qf = np.asarray(query_obs.view, dtype=np.int64).reshape(-1)
        self.qp = np.asarray(query_obs.point, dtype=np.int64).reshape(-1)
        self.rview = np.asarray(ref_obs.view, dtype=np.int64).reshape(-1)
        self.rp = np.asarray(ref_obs.point, dtype=np.int64).reshape(-1)
        self.q_uv = np.asarray(query_obs.uv, dtype=np.float64).reshape(-1, 2)
        self.r_uv = np.asarray(ref_obs.uv, dtype=np.float64).reshape(-1, 2)
        self.q_groups = CameraGroups(query_cameras, self.qf)
        self.r_groups = CameraGroups(ref_cameras, self.rview)
        # reference poses (fixed), per reference observation
        ref_R = np.zeros((len(ref_cam_from_world), 3, 3))
        ref_t = np.zeros((len(ref_cam_from_world), 3))
        for v in np.unique(self.rview):
            ref_R[v], ref_t[v] = ref_cam_from_world[int(v)].R, ref_cam_from_world[int(v)].t
        self.ref_R, self.ref_t = ref_R[self.rview], ref_t[self.rview]
        # VIO measurements cam_f_from_cam_f+1: R_Mᵀ and t_M
        self.MRt = np.stack([m.R.T for m in vio_cam_from_next]).reshape(-1, 3, 3) if F > 1 else np.zeros((0, 3, 3))
        self.Mt = np.stack([m.t for m in vio_cam_from_next]).reshape(-1, 3) if F > 1 else np.zeros((0, 3))

    def evaluate(self, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> State:
        """Every residual at poses (R (F, 3, 3), t (F, 3)) of ``world_from_cam`` and points X (P, 3) (world)."""
        qf, qp, rp = self.qf, self.qp, self.rp
        Xc_q = np.einsum("oji,oj->oi", R[qf], X[qp] - t[qf])  # Rᵀ (X − t)
        uv, front = self.q_groups.project(Xc_q)
        rq = uv - self.q_uv
        rq[~front] = 1e3
        Xc_r = np.einsum("oij,oj->oi", self.ref_R, X[rp]) + self.ref_t
        uv, front = self.r_groups.project(Xc_r)
        rr = uv - self.r_uv
        rr[~front] = 1e3
        rv = self.vio(R, t, jacobians=False)[0] if self.F > 1 else np.zeros((0, 6))
        return State(R, t, X, Xc_q, Xc_r, rq, rr, rv)

    def vio(self, R: np.ndarray, t: np.ndarray, jacobians: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """The whitened VIO residuals (F-1, 6) and Jacobians (F-1, 6, 12) at (R, t) (:func:`vio_factors`)."""
        return vio_factors(R, t, self.MRt, self.Mt, self.sqrt_info, jacobians)

    def huber_cost(self, r: np.ndarray) -> float:
        """Huber cost of (O, 2) pixel residuals."""
        h = self.huber_px
        e = np.linalg.norm(r, axis=1)
        return float(np.sum(np.where(e <= h, 0.5 * e**2, h * (e - 0.5 * h))))

    def total_cost(self, st: State) -> float:
        """The robust cost: Huber of the reprojections plus half the squared whitened VIO residuals."""
        return self.huber_cost(st.rq) + self.huber_cost(st.rr) + 0.5 * float(np.sum(st.rv**2))

    def weights(self, st: State) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) and (Rn,) Huber weights (IRLS) of the query and reference reprojections at ``st``."""
        h = self.huber_px
        eq = np.linalg.norm(st.rq, axis=1)
        er = np.linalg.norm(st.rr, axis=1)
        wq = np.where(eq <= h, 1.0, h / np.maximum(eq, 1e-12))
        wr = np.where(er <= h, 1.0, h / np.maximum(er, 1e-12))
        return wq, wr

    def reprojection_jacobians(self, st: State) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At ``st``: (Q, 2, 3) ``d rq / d X``, (Q, 2, 6) ``d rq / d [ω, v]`` and (Rn, 2, 3) ``d rr / d X``."""
        # Query observations: d r / d X = Jπ Rᵀ, d r / d [ω, v] = Jπ [[Xc]ₓ, −I].
        Jq_x, Jq_c = query_jacobians(self.q_groups.jacobian(st.Xc_q), st.R[self.qf], st.Xc_q)
        # Reference observations (fixed poses): d r / d X = Jπ R_ref.
        Jr_x = self.r_groups.jacobian(st.Xc_r) @ self.ref_R
        return Jq_x, Jq_c, Jr_x
