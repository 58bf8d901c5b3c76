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

Implementation: analytic Jacobians (chain rule through the camera-frame point, see :func:`_query_jacobians`,
:func:`_project_jacobian` and :func:`_vio_factors`), all evaluated for every observation / factor at once, and a
sparse Schur complement over the (point, frame) blocks that have observations (:class:`_SchurStructure`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..camera import Camera, project
from ..geometry import Rigid3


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


def _node_ids(obs: Observations) -> np.ndarray:
    """(O,) id of each observation's image point: equal for observations of the same pixel in the same view."""
    keys = np.concatenate([obs.view.reshape(-1, 1).astype(np.float64), obs.uv.reshape(-1, 2)], axis=1)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)


def merge_tracks(
    query_obs: Observations, ref_obs: Observations, ref_sources: Observations, points_world: np.ndarray
) -> tuple[Observations, Observations, Observations, np.ndarray]:
    """One point per physical track instead of one per (frame, keypoint) triangulation.

    Points triangulated separately from different frame pairs that share an image point (the same keypoint of a
    query frame, or the same keypoint of a reference) are one scene point: they are merged (connected components
    of the point-observation graph), so each keypoint measurement enters the bundle adjustment once and a track
    seen by several frames gets their whole baseline. A component that would see two different keypoints in
    the same view (a wrong match somewhere in it) is not merged: its points stay as they were.

    Args:
        query_obs: query observations (``view`` = frame) of the P points.
        ref_obs: reference observations (``view`` = reference) of the P points.
        ref_sources: per source correspondence, ``point`` = its row in ``ref_obs`` and ``view`` = the query
            frame it came from (kept through the merge, for each frame's own support).
        points_world: (P, 3) initial points in the world.

    Returns:
        The merged query observations, reference observations, ``ref_sources`` re-indexed to the merged
        reference observations, and (P', 3) initial points (per track, the median of its points).
    """
    P = len(points_world)
    qn = _node_ids(query_obs)
    rn = _node_ids(ref_obs)
    nq = int(qn.max()) + 1 if len(qn) else 0
    nr = int(rn.max()) + 1 if len(rn) else 0
    if P == 0:
        return query_obs, ref_obs, ref_sources, points_world
    from scipy.sparse import coo_matrix  # lazy: scipy.sparse (~0.4 s to import with csgraph) only when tracks merge
    from scipy.sparse.csgraph import connected_components  # lazy: scipy.sparse.csgraph, with the line above

    rows = np.concatenate([query_obs.point, ref_obs.point]).astype(np.int64)
    cols = np.concatenate([P + qn, P + nq + rn]).astype(np.int64)
    n = P + nq + nr
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    # Conflicts: two different image points of one view in one component.
    conflict = np.zeros(int(label.max()) + 1, bool)
    for nodes, view_of, offset in ((qn, query_obs.view, P), (rn, ref_obs.view, P + nq)):
        node_view = np.zeros(int(nodes.max()) + 1 if len(nodes) else 0, np.int64)
        node_view[nodes] = view_of
        comp = label[offset + np.arange(len(node_view))]
        pairs = np.stack([comp, node_view], axis=1)
        u, counts = np.unique(pairs, axis=0, return_counts=True)
        conflict[u[counts > 1, 0]] = True
    comp_p = label[:P]
    # New point ids: a merged component is one id, each point of a conflicting component keeps its own.
    key = np.where(conflict[comp_p], -1 - np.arange(P), comp_p)
    _, new_id = np.unique(key, return_inverse=True)
    new_id = new_id.reshape(-1)
    P2 = int(new_id.max()) + 1
    X = np.zeros((P2, 3))
    order = np.argsort(new_id, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(new_id[order]) != 0])
    for grp in np.split(order, starts[1:]):
        X[new_id[grp[0]]] = np.median(points_world[grp], axis=0)
    qk, qi = np.unique(np.stack([new_id[query_obs.point], qn], axis=1), axis=0, return_index=True)
    q2 = Observations(qk[:, 0], query_obs.view[qi], query_obs.uv[qi])
    rk, ri, rinv = np.unique(
        np.stack([new_id[ref_obs.point], rn], axis=1), axis=0, return_index=True, return_inverse=True
    )
    r2 = Observations(rk[:, 0], ref_obs.view[ri], ref_obs.uv[ri])
    src = Observations(rinv.reshape(-1)[ref_sources.point], ref_sources.view, ref_sources.uv)
    return q2, r2, src, X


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
        pixel_sigma_px: the a-posteriori pixel sigma that scaled the reprojection terms of the covariances
            (NaN when no covariance was computed).
        vio_variance_factors: a-posteriori variance factors (rotation, translation) of the VIO factors in the
            covariances (1 unless ``vio_variance_factor`` estimated them).
    """

    world_from_cams: list[Rigid3]
    points_world: np.ndarray
    covariances: list[np.ndarray | None]
    ref_residual_px: np.ndarray
    query_residual_px: np.ndarray
    iterations: int
    final_cost: float
    pixel_sigma_px: float = float("nan")
    vio_variance_factors: tuple[float, float] = (1.0, 1.0)


# --------------------------------------------------------------------------------------------- batched SO(3)


def _skew_batch(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices ``[v]ₓ`` of (N, 3) vectors."""
    K = np.zeros((len(v), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return K


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of (N, 3) axis-angle vectors (radians), Rodrigues (as ``rotvec_to_matrix``)."""
    theta = np.linalg.norm(w, axis=1)
    small = theta < 1e-15
    K = _skew_batch(w / np.where(small, 1.0, theta)[:, None])
    s = np.where(small, 1.0, np.sin(theta))[:, None, None]
    c = np.where(small, 0.0, 1.0 - np.cos(theta))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


def _log_so3(R: np.ndarray) -> np.ndarray:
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


def _right_jacobian_inv_so3(phi: np.ndarray) -> np.ndarray:
    """(N, 3, 3) inverse right Jacobians of SO(3): ``Log(Exp(φ) Exp(δ)) ≈ φ + Jr⁻¹(φ) δ``, for (N, 3) ``φ``."""
    theta = np.linalg.norm(phi, axis=1)
    K = _skew_batch(phi)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    coef = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, 1.0 / ts**2 - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)))
    return np.eye(3) + 0.5 * K + coef[:, None, None] * (K @ K)


# ------------------------------------------------------------------------------------------------ projection

# Models whose ``camera.project`` is the pinhole + OpenCV (k1, k2, p1, p2) polynomial with ``Camera.dist_coeffs``;
# any other model gets a numeric Jacobian of ``project`` itself.
_POLYNOMIAL_MODELS = frozenset({"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"})


def _project_jacobian(cam: Camera, points_cam: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`camera.project` (pixels) with respect to the camera-frame point.

    Args:
        cam: the camera.
        points_cam: (N, 3) points in the camera frame (OpenCV axes).

    Returns:
        (N, 2, 3) ``d uv / d X_cam``; zero for points not in front of the camera (their residual is a constant).
    """
    if cam.model not in _POLYNOMIAL_MODELS:
        return _project_jacobian_numeric(cam, points_cam)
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


def _project_jacobian_numeric(cam: Camera, points_cam: np.ndarray, h: float = 1e-6) -> np.ndarray:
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


class _CameraGroups:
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
            J[sel] = _project_jacobian(cam, points_cam[sel])
        return J


class _Scatter:
    """Sums of rows into bins by an index fixed for the whole solve (``np.add.at``, sorted once, then reduceat).

    Args:
        index: (O,) bin of each row.
        n: number of bins.
    """

    def __init__(self, index: np.ndarray, n: int) -> None:
        self.order = np.argsort(index, kind="stable")
        sorted_index = index[self.order]
        self.starts = np.flatnonzero(np.r_[True, sorted_index[1:] != sorted_index[:-1]]) if len(index) else self.order
        self.bins = sorted_index[self.starts]
        self.n = n

    def __call__(self, values: np.ndarray) -> np.ndarray:
        """(n, ...) sums of the (O, ...) ``values`` per bin (zero for empty bins)."""
        out = np.zeros((self.n, *values.shape[1:]))
        if len(self.order):
            out[self.bins] = np.add.reduceat(values[self.order], self.starts, axis=0)
        return out


def _inv3(M: np.ndarray) -> np.ndarray:
    """(N, 3, 3) inverses of (N, 3, 3) matrices by cofactors (``np.linalg.inv`` up to rounding, much faster)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    g, h, i = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    out = np.empty_like(M)
    out[:, 0, 0] = e * i - f * h
    out[:, 1, 0] = f * g - d * i
    out[:, 2, 0] = d * h - e * g
    out[:, 0, 1] = c * h - b * i
    out[:, 1, 1] = a * i - c * g
    out[:, 2, 1] = b * g - a * h
    out[:, 0, 2] = b * f - c * e
    out[:, 1, 2] = c * d - a * f
    out[:, 2, 2] = a * e - b * d
    det = a * out[:, 0, 0] + b * out[:, 1, 0] + c * out[:, 2, 0]
    if not np.all(np.isfinite(det)) or np.any(det == 0):
        return np.linalg.inv(M)  # raises LinAlgError on an exactly singular matrix, like before
    return out / det[:, None, None]


class _SchurStructure:
    """Sparsity of the pose-point coupling, fixed for one problem.

    A *block* is a (point, frame) pair with at least one query observation: the coupling ``H_cp`` of the normal
    equations is nonzero only there. The Schur complement ``Σ_p H_cp,p H_pp,p⁻¹ H_pc,p`` sums, for every point,
    the products of all pairs of its blocks, so it is computed from the list of block pairs sharing a point,
    sorted by their (frame, frame) cell of ``S``.

    Args:
        qp: (Q,) point of each query observation.
        qf: (Q,) frame of each query observation.
        P: number of points.
        F: number of frames.

    Attributes:
        block_of_obs: (Q,) block of each query observation.
        bp: (B,) point of each block.
        bf: (B,) frame of each block.
        b1, b2: (K,) the two blocks of each pair (same point), sorted by ``cell``.
        seg: (C,) start of each run of pairs with the same cell in ``b1``/``b2``.
        cell: (C,) index ``f1 · F + f2`` of each run's cell.
    """

    def __init__(self, qp: np.ndarray, qf: np.ndarray, P: int, F: int) -> None:
        keys, self.block_of_obs = np.unique(qp * F + qf, return_inverse=True)  # sorted by point, then frame
        self.block_of_obs = self.block_of_obs.reshape(-1)
        self.bp, self.bf = keys // F, keys % F
        nb = len(keys)
        count = np.bincount(self.bp, minlength=P)
        start = np.cumsum(count) - count
        rep = count[self.bp]
        b1 = np.repeat(np.arange(nb), rep)
        within = np.arange(len(b1)) - np.repeat(np.cumsum(rep) - rep, rep)
        b2 = start[self.bp[b1]] + within
        cell = self.bf[b1] * F + self.bf[b2]
        order = np.argsort(cell, kind="stable")
        self.b1, self.b2, cell = b1[order], b2[order], cell[order]
        self.seg = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]]) if len(cell) else np.zeros(0, np.int64)
        self.cell = cell[self.seg]
        self.P, self.F = P, F

    def reduce(self, Hb: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Schur term ``Σ_p H_cp,p H_pp,p⁻¹ H_pc,p``: (6F, 6F).

        Args:
            Hb: (B, 6, 3) coupling blocks ``H_cp`` of each block.
            Y: (B, 6, 3) the blocks times their point's ``H_pp⁻¹``.
        """
        F = self.F
        out = np.zeros((F * F, 36))
        if len(self.b1):
            prod = Y[self.b1] @ Hb[self.b2].transpose(0, 2, 1)  # (K, 6, 6)
            out[self.cell] = np.add.reduceat(prod.reshape(-1, 36), self.seg, axis=0)
        return out.reshape(F, F, 6, 6).transpose(0, 2, 1, 3).reshape(6 * F, 6 * F)


def _vio_factors(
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
    phi = _log_so3(ER)
    Et = np.einsum("fij,fj->fi", MRt, tA - Mt)
    res = np.concatenate([phi, Et], axis=1) * sqrt_info
    if not jacobians:
        return res, None
    Jri = _right_jacobian_inv_so3(phi)
    J = np.zeros((len(ER), 6, 12))
    J[:, :3, 0:3] = -Jri @ ER.transpose(0, 2, 1) @ MRt
    J[:, :3, 6:9] = Jri
    J[:, 3:, 0:3] = MRt @ _skew_batch(tA)
    J[:, 3:, 3:6] = -MRt
    J[:, 3:, 9:12] = ER
    return res, J * sqrt_info[:, :, None]


def _vio_information(Jv: np.ndarray, F: int) -> np.ndarray:
    """(6F, 6F) information ``Jᵀ J`` of the VIO factors between consecutive frames, from their whitened
    Jacobians ``Jv`` (F-1, k, 12) with respect to [frame f, frame f+1] (6 each)."""
    Hf = Jv.transpose(0, 2, 1) @ Jv  # (F-1, 12, 12)
    H4 = np.zeros((F, 6, F, 6))
    f0 = np.arange(F - 1)
    for a in (0, 1):
        for b in (0, 1):
            H4[f0 + a, :, f0 + b, :] += Hf[:, 6 * a : 6 * a + 6, 6 * b : 6 * b + 6]
    return H4.reshape(6 * F, 6 * F)


def _query_jacobians(Jpi: np.ndarray, R_obs: np.ndarray, Xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
class _State:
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
    pixel_sigma_floor_px: float = 0.5,
    robust_pixel_sigma: bool = False,
    pixel_sigma_scale: float = 1.0,
    sigma_inlier_px: float | None = None,
    vio_aware_redundancy: bool = True,
    vio_variance_factor: bool = False,
    max_vio_variance_factor: float = 25.0,
    min_vio_redundancy: float = 2.0,
) -> JointResult:
    """Levenberg-Marquardt over query poses and points (see module docstring).

    Jacobians are analytic (chain rule through the camera-frame point; :func:`_project_jacobian` for the
    intrinsics) and every term is evaluated for all observations / factors at once.

    For a query observation with ``world_from_cam = (R, t)`` perturbed as ``(R, t) ∘ Exp([ω, v]) =
    (R Exp(ω), t + R v)``, the camera-frame point ``Xc = Rᵀ (X − t)`` moves by ``[Xc]ₓ ω − v + Rᵀ dX``. For the
    VIO factor ``E = M⁻¹ T_f⁻¹ T_f+1`` (``t_A``: translation of ``T_f⁻¹ T_f+1``, ``φ = Log(E.R)``):
    ``dφ = Jr⁻¹(φ) (ω_f+1 − E.Rᵀ R_Mᵀ ω_f)`` and ``dE.t = R_Mᵀ [t_A]ₓ ω_f − R_Mᵀ v_f + E.R v_f+1``.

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
        compute_covariance: compute the per-frame pose covariances.
        pixel_sigma_floor_px: lower bound of the a-posteriori pixel sigma that scales the reprojection terms.
        robust_pixel_sigma: estimate the a-posteriori pixel sigma from the median residual (``median ‖e‖ /
            sqrt(2 ln 2)``, the Rayleigh median of a 2D Gaussian, with the same degrees-of-freedom correction)
            instead of the RMS (``bench/calib_fit.py`` compares both; the pipeline uses the RMS).
        pixel_sigma_scale: factor on that sigma after the floor (reprojection terms only; the VIO factors keep
            their stated sigmas): the covariance at any other pixel sigma, for ``bench/calib_dump.py``.
        sigma_inlier_px: residuals below this enter the a-posteriori pixel sigma (None: ``3 · huber_px``).
        vio_aware_redundancy: the a-posteriori pixel variance divides by the redundancy of the reprojection
            terms, counting only the share of the pose parameters they determine (the VIO factors determine the
            rest); else by ``n_res − 6 F − 3 P`` as if the reprojections alone determined every pose.
        vio_variance_factor: estimate a-posteriori variance factors of the VIO factors too (rotation and
            translation separately: unbiased estimates from their whitened residuals at the solution, given
            the pixel variance; a variance component estimation), never below 1 (the stated VIO sigmas are a
            lower bound) nor above ``max_vio_variance_factor``; they scale the VIO terms of the covariance.
        max_vio_variance_factor: upper bound of those variance factors.
        min_vio_redundancy: a VIO group whose redundancy (how many of its residual degrees of freedom the
            reprojections check) is below this keeps factor 1 (few matches: the VIO carries the poses alone).

    Returns:
        Refined poses, points, per-frame covariances and residuals.
    """
    F = len(world_from_cams)
    P = len(points_world)
    sqrt_info = 1.0 / np.asarray(vio_sigmas, dtype=np.float64).reshape(-1, 6) if F > 1 else np.zeros((0, 6))
    qf = np.asarray(query_obs.view, dtype=np.int64).reshape(-1)
    qp = np.asarray(query_obs.point, dtype=np.int64).reshape(-1)
    rview = np.asarray(ref_obs.view, dtype=np.int64).reshape(-1)
    rp = np.asarray(ref_obs.point, dtype=np.int64).reshape(-1)
    q_uv = np.asarray(query_obs.uv, dtype=np.float64).reshape(-1, 2)
    r_uv = np.asarray(ref_obs.uv, dtype=np.float64).reshape(-1, 2)
    q_groups = _CameraGroups(query_cameras, qf)
    r_groups = _CameraGroups(ref_cameras, rview)
    schur = _SchurStructure(qp, qf, P, F)
    to_points = _Scatter(np.concatenate([qp, rp]), P)
    to_frames = _Scatter(qf, F)
    to_blocks = _Scatter(schur.block_of_obs, len(schur.bp))
    blocks_to_frames = _Scatter(schur.bf, F)
    blocks_to_points = _Scatter(schur.bp, P)
    # reference poses (fixed), per reference observation
    used_refs = np.unique(rview)
    ref_R = np.zeros((len(ref_cam_from_world), 3, 3))
    ref_t = np.zeros((len(ref_cam_from_world), 3))
    for v in used_refs:
        ref_R[v], ref_t[v] = ref_cam_from_world[int(v)].R, ref_cam_from_world[int(v)].t
    ref_R, ref_t = ref_R[rview], ref_t[rview]
    # VIO measurements cam_f_from_cam_f+1
    MRt = np.stack([m.R.T for m in vio_cam_from_next]).reshape(-1, 3, 3) if F > 1 else np.zeros((0, 3, 3))  # R_Mᵀ
    Mt = np.stack([m.t for m in vio_cam_from_next]).reshape(-1, 3) if F > 1 else np.zeros((0, 3))

    def evaluate(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> _State:
        Xc_q = np.einsum("oji,oj->oi", R[qf], X[qp] - t[qf])  # Rᵀ (X − t)
        uv, front = q_groups.project(Xc_q)
        rq = uv - q_uv
        rq[~front] = 1e3
        Xc_r = np.einsum("oij,oj->oi", ref_R, X[rp]) + ref_t
        uv, front = r_groups.project(Xc_r)
        rr = uv - r_uv
        rr[~front] = 1e3
        rv = _vio_factors(R, t, MRt, Mt, sqrt_info, jacobians=False)[0] if F > 1 else np.zeros((0, 6))
        return _State(R, t, X, Xc_q, Xc_r, rq, rr, rv)

    def huber_cost(r: np.ndarray) -> float:
        e = np.linalg.norm(r, axis=1)
        return float(np.sum(np.where(e <= huber_px, 0.5 * e**2, huber_px * (e - 0.5 * huber_px))))

    def total_cost(st: _State) -> float:
        return huber_cost(st.rq) + huber_cost(st.rr) + 0.5 * float(np.sum(st.rv**2))

    st = evaluate(
        np.stack([T.R for T in world_from_cams]).reshape(F, 3, 3),
        np.stack([T.t for T in world_from_cams]).reshape(F, 3),
        np.array(points_world, dtype=np.float64, copy=True).reshape(P, 3),
    )
    cost = total_cost(st)
    lam = 1e-3
    it = 0
    H_cc = S = H_vio = None
    Hpp = Hb = None
    eye3 = np.eye(3)
    for it in range(1, max_iterations + 1):  # noqa: B007 (reported below)
        # Query observations: d r / d X = Jπ Rᵀ, d r / d [ω, v] = Jπ [[Xc]ₓ, −I].
        Jq_x, Jq_c = _query_jacobians(q_groups.jacobian(st.Xc_q), st.R[qf], st.Xc_q)
        # Reference observations (fixed poses): d r / d X = Jπ R_ref.
        Jr_x = r_groups.jacobian(st.Xc_r) @ ref_R
        rq, rr, rv = st.rq, st.rr, st.rv
        eq = np.linalg.norm(rq, axis=1)
        er = np.linalg.norm(rr, axis=1)
        wq = np.where(eq <= huber_px, 1.0, huber_px / np.maximum(eq, 1e-12))
        wr = np.where(er <= huber_px, 1.0, huber_px / np.maximum(er, 1e-12))
        # Blocks of the normal equations: points (P, 3, 3), poses (6F, 6F), coupling per block (B, 6, 3).
        wJq_x = wq[:, None, None] * Jq_x
        wJr_x = wr[:, None, None] * Jr_x
        wJq_c = wq[:, None, None] * Jq_c
        Hpp = to_points(np.concatenate([wJq_x.transpose(0, 2, 1) @ Jq_x, wJr_x.transpose(0, 2, 1) @ Jr_x]))
        gp = to_points(np.concatenate([np.einsum("oik,oi->ok", wJq_x, rq), np.einsum("oik,oi->ok", wJr_x, rr)]))
        H4 = np.zeros((F, 6, F, 6))
        H4[np.arange(F), :, np.arange(F), :] = to_frames(wJq_c.transpose(0, 2, 1) @ Jq_c)
        g_c = to_frames(np.einsum("oik,oi->ok", wJq_c, rq))
        H_vio = np.zeros((6 * F, 6 * F))
        if F > 1:
            Jv = _vio_factors(st.R, st.t, MRt, Mt, sqrt_info)[1]
            assert Jv is not None
            H_vio = _vio_information(Jv, F)
            gf = np.einsum("fik,fi->fk", Jv, rv)  # (F-1, 12)
            f0 = np.arange(F - 1)
            for a in (0, 1):
                g_c[f0 + a] += gf[:, 6 * a : 6 * a + 6]
        H_cc = H4.reshape(6 * F, 6 * F) + H_vio
        g_c = g_c.reshape(6 * F)
        Hb = to_blocks(wJq_c.transpose(0, 2, 1) @ Jq_x)  # (B, 6, 3)
        Hpp_diag = np.maximum(np.diagonal(Hpp, axis1=1, axis2=2), 1e-9)[:, None, :]
        H_cc_diag = np.diag(np.maximum(np.diag(H_cc), 1e-9))
        improved = False
        dc = np.zeros(6 * F)
        for _ in range(8):
            Hpp_inv = _inv3(Hpp + lam * eye3[None] * Hpp_diag + 1e-12 * eye3[None])
            Y = Hb @ Hpp_inv[schur.bp]  # (B, 6, 3)
            S = H_cc + lam * H_cc_diag - schur.reduce(Hb, Y)
            b = g_c - blocks_to_frames(np.einsum("bij,bj->bi", Y, gp[schur.bp])).reshape(6 * F)
            try:
                dc = -np.linalg.solve(S, b)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            d = dc.reshape(F, 6)
            Hpc_dc = blocks_to_points(np.einsum("bji,bj->bi", Hb, d[schur.bf]))  # (P, 3)
            dx = -np.einsum("plm,pm->pl", Hpp_inv, gp + Hpc_dc)
            R_new = st.R @ _exp_so3(d[:, :3])
            t_new = st.t + np.einsum("fij,fj->fi", st.R, d[:, 3:])
            st_new = evaluate(R_new, t_new, st.X + dx)
            c1 = total_cost(st_new)
            if c1 < cost:
                rel = (cost - c1) / max(cost, 1e-12)
                st, cost = st_new, c1
                lam = max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-6 or np.linalg.norm(dc) < 1e-9:
            break
    covs: list[np.ndarray | None] = [None] * F
    sigma2 = float("nan")
    kv = np.ones(2)
    if compute_covariance and H_cc is not None and Hpp is not None and Hb is not None and H_vio is not None:
        try:
            # Reprojection information (Schur complement of the points), in units of the pixel variance.
            S_rep = H_cc - H_vio - schur.reduce(Hb, Hb @ _inv3(Hpp + 1e-12 * eye3[None])[schur.bp])
            e_px = np.concatenate([np.linalg.norm(st.rq, axis=1), np.linalg.norm(st.rr, axis=1)])
            inl = e_px < (3 * huber_px if sigma_inlier_px is None else sigma_inlier_px)
            n_res = 2 * int(inl.sum())
            # The a-posteriori pixel variance scales the reprojection terms only: the VIO factors keep their
            # own stated sigmas (scaling them too made the VIO look up to 4x more certain than it is).
            if robust_pixel_sigma and inl.any():
                ms = float(np.median(e_px[inl])) ** 2 / (2.0 * np.log(2.0)) * n_res  # sum of squares, robustly
            else:
                ms = float(np.sum(e_px[inl] ** 2))
            # Redundancy of the reprojection terms: their count minus the parameters they determine. The
            # points (3 P) are theirs alone; of the 6 F pose parameters they determine the share
            # tr(S_rep / σ² · C) and the VIO factors the rest, so charging them all 6 F (the old rule) inflated
            # σ where the VIO carries the poses (few, noisy matches: tum-notexture's σ ×1.9-3.1 the median's).
            # σ² and the share depend on each other: a few fixed-point steps (variance component estimation).
            dof = max(n_res - 6 * F - 3 * P, 1)
            sigma2 = ms / dof
            def pixel_fixed_point(sigma2: float, Hv: np.ndarray) -> float:
                for _ in range(4):
                    s2 = max(sigma2, pixel_sigma_floor_px**2)
                    share = float(np.sum(np.linalg.inv(S_rep / s2 + Hv) * (S_rep / s2)))  # tr(C S_rep / σ²)
                    sigma2 = ms / max(n_res - 3 * P - share, 1.0)
                return sigma2

            if vio_aware_redundancy and F > 1:
                sigma2 = pixel_fixed_point(sigma2, H_vio)
            Hv = H_vio  # the VIO terms of the covariance: their stated sigmas, or times their variance factors
            if vio_variance_factor and F > 1:
                # H_vio splits into its rotation and translation residual groups (whitened by the stated sigmas)
                Jv = _vio_factors(st.R, st.t, MRt, Mt, sqrt_info)[1]
                assert Jv is not None
                groups = (slice(0, 3), slice(3, 6))
                Hv_g = [_vio_information(Jv[:, sl], F) for sl in groups]
                ss_v = np.array([float(np.sum(st.rv[:, sl] ** 2)) for sl in groups])
                # Unbiased at the weights the solution was found with (pixels 1 px⁻², VIO its stated sigmas;
                # the solution is not recomputed): with M_g = C₀ H_g, C₀ = (S_rep + H_vio)⁻¹,
                # E[ss_g] = k_p (tr M_g − Σ_h tr M_h M_g) + k_g (n_g − 2 tr M_g + tr M_g²) + k_h' tr M_g M_h'
                # for the rotation and translation groups g (n_g = 3 (F − 1)), k_p the pixel variance.
                C0 = np.linalg.inv(S_rep + H_vio)
                Mg = [C0 @ Hv_g[0], C0 @ Hv_g[1]]
                tr_m = np.array([np.trace(m) for m in Mg])
                tr_mm = np.array([[float(np.sum(Mg[g] * Mg[h].T)) for h in (0, 1)] for g in (0, 1)])
                k_p = max(sigma2, pixel_sigma_floor_px**2)
                T = tr_mm + np.diag(3 * (F - 1) - 2 * tr_m)
                rhs = ss_v - k_p * (tr_m - tr_mm.sum(axis=1))
                # a group the reprojections hardly check (its redundancy n_g - 2 tr M_g + tr M_g^2 below
                # min_vio_redundancy: the VIO carries those poses alone) keeps its stated sigma; the others are
                # solved for with it held at 1 (a singular system leaves them at 1 too)
                ok = np.diag(T) >= min_vio_redundancy
                if ok.any():
                    try:
                        est = np.linalg.solve(T[np.ix_(ok, ok)], rhs[ok] - T[np.ix_(ok, ~ok)] @ kv[~ok])
                        kv[ok] = np.clip(est, 1.0, max_vio_variance_factor)
                    except np.linalg.LinAlgError:
                        pass
                Hv = Hv_g[0] / kv[0] + Hv_g[1] / kv[1]
                if vio_aware_redundancy:
                    sigma2 = pixel_fixed_point(sigma2, Hv)
            sigma2 = max(sigma2, pixel_sigma_floor_px**2) * pixel_sigma_scale**2
            C = np.linalg.inv(S_rep / sigma2 + Hv)
            for f in range(F):
                c = C[6 * f : 6 * f + 6, 6 * f : 6 * f + 6]
                covs[f] = 0.5 * (c + c.T) if np.all(np.isfinite(c)) else None
        except np.linalg.LinAlgError:
            pass
    poses = [Rigid3(st.R[f], st.t[f]) for f in range(F)]
    return JointResult(
        poses, st.X, covs, np.linalg.norm(st.rr, axis=1), np.linalg.norm(st.rq, axis=1), it, cost,
        float(np.sqrt(sigma2)), (float(kv[0]), float(kv[1])),
    )


def refine_pair_rotation(
    xy0: np.ndarray,
    xy1: np.ndarray,
    cam1_from_cam0: Rigid3,
    focal_px: float,
    huber_px: float = 1.0,
    iterations: int = 6,
    pixel_sigma_px: float = 1.0,
    prior_sigma_rad: float | None = None,
) -> tuple[np.ndarray, int]:
    """Relative rotation of a frame pair from its matches, with the VIO baseline kept.

    The VIO relative rotation of two frames a few steps apart is off by a few tenths of a degree, i.e. a few
    pixels at a long focal length: enough to push correct matches past the triangulation gates and to bias the
    depths of the rest. With the baseline ``b`` (camera 1's centre in camera 0, from the VIO) held, the epipolar
    constraint ``x1ᵀ R [b]ₓ x0 = 0`` is linear in a small left correction ``R = Exp(ω) R_vio``; ``ω`` is found
    by Gauss-Newton on the Sampson errors (Huber, pixels at ``focal_px``), with the VIO rotation as a prior.

    Args:
        xy0: (M, 2) undistorted normalised coordinates in camera 0.
        xy1: (M, 2) matching coordinates in camera 1.
        cam1_from_cam0: the VIO relative pose.
        focal_px: focal length that turns normalised Sampson errors into pixels.
        huber_px: Huber threshold (pixels).
        iterations: Gauss-Newton iterations.
        pixel_sigma_px: keypoint noise (pixels) that weighs the matches against the prior.
        prior_sigma_rad: 1-sigma per axis of the VIO relative rotation (radians): the correction is the MAP
            estimate under that prior, so a pair with few or poor matches keeps (about) its VIO rotation;
            None: no prior.

    Returns:
        (3, 3) refined rotation ``R`` of cam1_from_cam0 (the translation is ``−R b``), and the number of matches
        within ``huber_px`` at it.
    """
    x0 = np.c_[np.asarray(xy0, np.float64).reshape(-1, 2), np.ones(len(xy0))]
    x1 = np.c_[np.asarray(xy1, np.float64).reshape(-1, 2), np.ones(len(xy1))]
    b = -cam1_from_cam0.R.T @ cam1_from_cam0.t  # camera 1's centre in camera 0
    bx0 = np.cross(b, x0)  # [b]ₓ x0
    R = cam1_from_cam0.R.copy()
    thr = huber_px / focal_px
    info_px = (focal_px / pixel_sigma_px) ** 2  # normalised Sampson errors -> whitened
    info_prior = 0.0 if prior_sigma_rad is None else 1.0 / prior_sigma_rad**2
    correction = np.zeros(3)  # accumulated left correction (small angles add)
    inl = 0
    for _ in range(iterations):
        y = bx0 @ R.T  # R [b]ₓ x0, (M, 3)
        r = np.einsum("mi,mi->m", x1, y)
        # Sampson normalisation: ‖(E x0)_xy‖² + ‖(Eᵀ x1)_xy‖² with E = R [b]ₓ
        ex0 = y[:, :2]
        etx1 = (x1 @ R) @ np.array([[0, -b[2], b[1]], [b[2], 0, -b[0]], [-b[1], b[0], 0]])
        den = np.sqrt(np.sum(ex0**2, axis=1) + np.sum(etx1[:, :2] ** 2, axis=1)) + 1e-15
        e = r / den
        J = np.cross(y, x1) / den[:, None]  # d e / d ω (denominator held)
        w = np.where(np.abs(e) <= thr, 1.0, thr / np.maximum(np.abs(e), 1e-15))
        inl = int(np.sum(np.abs(e) <= thr))
        H = info_px * (J * w[:, None]).T @ J + info_prior * np.eye(3)
        g = info_px * (J * w[:, None]).T @ e + info_prior * correction
        try:
            dw = -np.linalg.solve(H + 1e-12 * np.eye(3), g)
        except np.linalg.LinAlgError:
            break
        R = _exp_so3(dw[None])[0] @ R
        correction += dw
        if np.linalg.norm(dw) < 1e-9:
            break
    return R, inl
