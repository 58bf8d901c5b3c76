"""Joint refinement of the query poses and the triangulated structure against the posed references.

Intra-batch triangulation from VIO poses is noisy in depth (forward motion, small angles, VIO drift), and a
RANSAC alignment treats the triangulated points as exact: their depth errors become a bias of the answer. Here
the batch is refined as a small bundle adjustment in the reference world:

- unknowns: every query frame's ``world_from_cam_f`` and every point ``X_p`` (world frame);
- query observations pin points to the query cameras; reference observations pin them to the posed references
  (fixed); VIO between-factors tie consecutive query frames with the VIO noise model.

    min  Σ_query ρ(‖π_f(cam_f_from_world · X_p) − u_fp‖²) + Σ_ref ρ(‖π_r(cam_r_from_world · X_p) − u_rp‖²)
         + Σ_f ‖Log(M_f,f+1⁻¹ · world_from_cam_f⁻¹ · world_from_cam_f+1)‖²_Σvio

ρ is Huber (pixels). Poses are perturbed on the right (``T ∘ Exp([ω, v])``, gtsam order). Levenberg-Marquardt with
the points eliminated (Schur complement): cost linear in the number of points, cubic only in 6·frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .camera import Camera, project
from .geometry import Rigid3, matrix_to_rotvec, rotvec_to_matrix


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


@dataclass
class JointResult:
    """Result of :func:`bundle_adjust_batch`.

    Attributes:
        world_from_cams: per query frame, refined pose.
        points_world: (P, 3) refined points.
        covariances: per query frame, (6, 6) marginal covariance of its pose (right perturbation), or None.
        ref_residual_px: (R,) final error of each reference observation.
        query_residual_px: (Q,) final error of each query observation.
        iterations: LM iterations run.
        final_cost: robust cost at the solution.
    """

    world_from_cams: list[Rigid3]
    points_world: np.ndarray
    covariances: list[np.ndarray | None]
    ref_residual_px: np.ndarray
    query_residual_px: np.ndarray
    iterations: int
    final_cost: float


def _exp(xi: np.ndarray) -> Rigid3:
    return Rigid3(rotvec_to_matrix(xi[:3]), xi[3:])


def _proj_residuals(
    cam_from_world: Sequence[Rigid3], cams: Sequence[Camera], X: np.ndarray, obs: Observations
) -> np.ndarray:
    res = np.empty((len(obs.point), 2))
    for v in np.unique(obs.view):
        sel = obs.view == v
        uv, front = project(cams[v], cam_from_world[v].transform(X[obs.point[sel]]))
        r = uv - obs.uv[sel]
        r[~front] = 1e3
        res[sel] = r
    return res


def _vio_residuals(poses: Sequence[Rigid3], meas: Sequence[Rigid3], sqrt_info: np.ndarray) -> np.ndarray:
    out = np.zeros((len(meas), 6))
    for k, M in enumerate(meas):
        E = M.inverse() @ poses[k].inverse() @ poses[k + 1]
        out[k, :3] = matrix_to_rotvec(E.R)
        out[k, 3:] = E.t
    return out * sqrt_info


def bundle_adjust_batch(
    world_from_cams: Sequence[Rigid3],
    points_world: np.ndarray,
    query_obs: Observations,
    query_cameras: Sequence[Camera],
    ref_obs: Observations,
    ref_cam_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    vio_cam_from_next: Sequence[Rigid3],
    vio_sigmas: np.ndarray,
    huber_px: float = 1.0,
    max_iterations: int = 15,
    compute_covariance: bool = True,
) -> JointResult:
    """Levenberg-Marquardt over query poses and points (see module docstring).

    Args:
        world_from_cams: per query frame (time order), the initial pose.
        points_world: (P, 3) initial points in the world.
        query_obs: observations in query frames (``view`` indexes the frames).
        query_cameras: per query frame, intrinsics.
        ref_obs: observations in references (``view`` indexes ``ref_cam_from_world``).
        ref_cam_from_world: per reference, its (fixed) pose.
        ref_cameras: per reference, intrinsics.
        vio_cam_from_next: per consecutive pair (f, f+1), the VIO relative pose ``cam_f_from_cam_f+1``.
        vio_sigmas: (F-1, 6) 1-sigma of each VIO factor, [rotation (rad) ×3, translation (m) ×3].
        huber_px: Huber threshold (pixels).
        max_iterations: LM iteration cap.

    Returns:
        Refined poses, points, per-frame covariances and residuals.
    """
    F = len(world_from_cams)
    P = len(points_world)
    T = list(world_from_cams)
    X = np.array(points_world, dtype=np.float64, copy=True)
    sqrt_info = 1.0 / np.asarray(vio_sigmas, dtype=np.float64).reshape(-1, 6) if F > 1 else np.zeros((0, 6))
    fixed_ref_res = ref_cam_from_world, ref_cameras
    eps = 1e-6

    def residuals(T_: Sequence[Rigid3], X_: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfw = [t.inverse() for t in T_]
        rq = _proj_residuals(cfw, query_cameras, X_, query_obs)
        rr = _proj_residuals(*fixed_ref_res, X_, ref_obs)
        rv = _vio_residuals(T_, vio_cam_from_next, sqrt_info) if F > 1 else np.zeros((0, 6))
        return rq, rr, rv

    def huber_cost(r: np.ndarray) -> float:
        e = np.linalg.norm(r, axis=1)
        return float(np.sum(np.where(e <= huber_px, 0.5 * e**2, huber_px * (e - 0.5 * huber_px))))

    def total_cost(rq: np.ndarray, rr: np.ndarray, rv: np.ndarray) -> float:
        return huber_cost(rq) + huber_cost(rr) + 0.5 * float(np.sum(rv**2))

    rq, rr, rv = residuals(T, X)
    cost = total_cost(rq, rr, rv)
    lam = 1e-3
    it = 0
    H_cc = S = None
    Hpp = Hcp = None
    qf, qp = query_obs.view, query_obs.point
    for it in range(1, max_iterations + 1):  # noqa: B007 (reported below)
        # Point Jacobians (blocks independent: perturb coordinate k of all points at once).
        Jq_x = np.empty((len(rq), 2, 3))
        Jr_x = np.empty((len(rr), 2, 3))
        for k in range(3):
            Xp = X.copy()
            Xp[:, k] += 1e-5
            rq2, rr2, _ = residuals(T, Xp)
            Jq_x[:, :, k] = (rq2 - rq) / 1e-5
            Jr_x[:, :, k] = (rr2 - rr) / 1e-5
        # Pose Jacobians of query observations (each observation depends on one frame).
        Jq_c = np.empty((len(rq), 2, 6))
        for k in range(6):
            xi = np.zeros(6)
            xi[k] = eps
            Tp = [t @ _exp(xi) for t in T]
            rq2 = _proj_residuals([t.inverse() for t in Tp], query_cameras, X, query_obs)
            Jq_c[:, :, k] = (rq2 - rq) / eps
        # VIO factor Jacobians (each depends on two frames).
        Jv = np.zeros((len(rv), 6, 2, 6))
        for f in range(F - 1):
            for side in (0, 1):
                for k in range(6):
                    xi = np.zeros(6)
                    xi[k] = eps
                    Tp = list(T)
                    Tp[f + side] = T[f + side] @ _exp(xi)
                    e = _vio_residuals(Tp[f : f + 2], [vio_cam_from_next[f]], sqrt_info[f : f + 1])[0]
                    Jv[f, :, side, k] = (e - rv[f]) / eps
        eq = np.linalg.norm(rq, axis=1)
        er = np.linalg.norm(rr, axis=1)
        wq = np.where(eq <= huber_px, 1.0, huber_px / np.maximum(eq, 1e-12))
        wr = np.where(er <= huber_px, 1.0, huber_px / np.maximum(er, 1e-12))
        # Blocks of the normal equations.
        Hpp = np.zeros((P, 3, 3))
        gp = np.zeros((P, 3))
        np.add.at(Hpp, qp, wq[:, None, None] * np.einsum("oik,oil->okl", Jq_x, Jq_x))
        np.add.at(Hpp, ref_obs.point, wr[:, None, None] * np.einsum("oik,oil->okl", Jr_x, Jr_x))
        np.add.at(gp, qp, wq[:, None] * np.einsum("oik,oi->ok", Jq_x, rq))
        np.add.at(gp, ref_obs.point, wr[:, None] * np.einsum("oik,oi->ok", Jr_x, rr))
        H_cc = np.zeros((F, 6, F, 6))
        g_c = np.zeros((F, 6))
        blk = wq[:, None, None] * np.einsum("oik,oil->okl", Jq_c, Jq_c)
        Hdiag = np.zeros((F, 6, 6))
        np.add.at(Hdiag, qf, blk)
        for f in range(F):
            H_cc[f, :, f, :] += Hdiag[f]
        np.add.at(g_c, qf, wq[:, None] * np.einsum("oik,oi->ok", Jq_c, rq))
        for f in range(F - 1):
            J = Jv[f].reshape(6, 12)
            Hf = J.T @ J
            gf = J.T @ rv[f]
            for a in (0, 1):
                g_c[f + a] += gf[6 * a : 6 * a + 6]
                for b in (0, 1):
                    H_cc[f + a, :, f + b, :] += Hf[6 * a : 6 * a + 6, 6 * b : 6 * b + 6]
        H_cc = H_cc.reshape(6 * F, 6 * F)
        g_c = g_c.reshape(6 * F)
        Hcp = np.zeros((P, F, 6, 3))
        np.add.at(Hcp, (qp, qf), wq[:, None, None] * np.einsum("oik,oil->okl", Jq_c, Jq_x))
        Hcp = Hcp.reshape(P, 6 * F, 3)
        improved = False
        dc = np.zeros(6 * F)
        for _ in range(8):
            Hpp_d = Hpp + lam * np.eye(3)[None] * np.maximum(np.diagonal(Hpp, axis1=1, axis2=2), 1e-9)[:, None, :]
            Hpp_inv = np.linalg.inv(Hpp_d + 1e-12 * np.eye(3)[None])
            HcpHinv = np.einsum("pcl,plm->pcm", Hcp, Hpp_inv)
            S = H_cc + lam * np.diag(np.maximum(np.diag(H_cc), 1e-9)) - np.einsum("pcm,pdm->cd", HcpHinv, Hcp)
            b = g_c - np.einsum("pcm,pm->c", HcpHinv, gp)
            try:
                dc = -np.linalg.solve(S, b)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            dx = -np.einsum("plm,pm->pl", Hpp_inv, gp + np.einsum("pcl,c->pl", Hcp, dc))
            T_new = [T[f] @ _exp(dc[6 * f : 6 * f + 6]) for f in range(F)]
            X_new = X + dx
            rq_n, rr_n, rv_n = residuals(T_new, X_new)
            c1 = total_cost(rq_n, rr_n, rv_n)
            if c1 < cost:
                rel = (cost - c1) / max(cost, 1e-12)
                T, X, rq, rr, rv, cost = T_new, X_new, rq_n, rr_n, rv_n, c1
                lam = max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-6 or np.linalg.norm(dc) < 1e-9:
            break
    covs: list[np.ndarray | None] = [None] * F
    if compute_covariance and H_cc is not None and Hpp is not None and Hcp is not None:
        try:
            Hpp_inv = np.linalg.inv(Hpp + 1e-12 * np.eye(3)[None])
            S0 = H_cc - np.einsum("pcm,pdm->cd", np.einsum("pcl,plm->pcm", Hcp, Hpp_inv), Hcp)
            e_px = np.concatenate([np.linalg.norm(rq, axis=1), np.linalg.norm(rr, axis=1)])
            inl = e_px < 3 * huber_px
            n_res = 2 * int(inl.sum())
            dof = max(n_res - 6 * F - 3 * P, 1)
            sigma2 = max(float(np.sum(e_px[inl] ** 2)) / dof, 0.25)
            C = np.linalg.inv(S0) * sigma2
            for f in range(F):
                c = C[6 * f : 6 * f + 6, 6 * f : 6 * f + 6]
                covs[f] = 0.5 * (c + c.T) if np.all(np.isfinite(c)) else None
        except np.linalg.LinAlgError:
            pass
    return JointResult(T, X, covs, np.linalg.norm(rr, axis=1), np.linalg.norm(rq, axis=1), it, cost)
