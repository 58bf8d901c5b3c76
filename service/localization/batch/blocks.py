"""Parameter blocks of the batch bundle adjustment: the normal equations, assembled block-sparse, and the damped
Schur step.

Unknowns: per query frame a pose block (6: ``[ω, v]``, right perturbation of ``world_from_cam``), per point a
position block (3, world frame). The point blocks are eliminated (Schur complement): the cost is linear in the
number of points, cubic only in 6·frames. The pose-point coupling is nonzero only where a frame observes a point
(:class:`SchurStructure`); sums over observations go through :class:`Scatter`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry import exp_so3
from .residuals import BatchResiduals, State, vio_information


class Scatter:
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


def inv3(M: np.ndarray) -> np.ndarray:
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
        return np.linalg.inv(M)  # LinAlgError on an exactly singular matrix: the contract of np.linalg.inv
    return out / det[:, None, None]


class SchurStructure:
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


@dataclass
class NormalEquations:
    """Gauss-Newton normal equations (IRLS-weighted) at one state, in blocks.

    Attributes:
        Hpp: (P, 3, 3) point blocks.
        gp: (P, 3) point gradients.
        H_cc: (6F, 6F) pose block, VIO information included.
        g_c: (6F,) pose gradient.
        Hb: (B, 6, 3) pose-point coupling of each (point, frame) block.
        H_vio: (6F, 6F) the VIO factors' share of ``H_cc``.
    """

    Hpp: np.ndarray
    gp: np.ndarray
    H_cc: np.ndarray
    g_c: np.ndarray
    Hb: np.ndarray
    H_vio: np.ndarray


class BlockLayout:
    """Where each observation's terms go in the normal equations, fixed for one problem.

    Args:
        res: the problem's residuals.
        n_points: P.
    """

    def __init__(self, res: BatchResiduals, n_points: int) -> None:
        P, F = n_points, res.F
        self.res, self.P, self.F = res, P, F
        self.schur = SchurStructure(res.qp, res.qf, P, F)
        self.to_points = Scatter(np.concatenate([res.qp, res.rp]), P)
        self.to_frames = Scatter(res.qf, F)
        self.to_blocks = Scatter(self.schur.block_of_obs, len(self.schur.bp))
        self.blocks_to_frames = Scatter(self.schur.bf, F)
        self.blocks_to_points = Scatter(self.schur.bp, P)

    def assemble(self, st: State) -> NormalEquations:
        """The normal equations at ``st``: points (P, 3, 3), poses (6F, 6F), coupling per block (B, 6, 3)."""
        F = self.F
        Jq_x, Jq_c, Jr_x = self.res.reprojection_jacobians(st)
        rq, rr, rv = st.rq, st.rr, st.rv
        wq, wr = self.res.weights(st)
        wJq_x = wq[:, None, None] * Jq_x
        wJr_x = wr[:, None, None] * Jr_x
        wJq_c = wq[:, None, None] * Jq_c
        Hpp = self.to_points(np.concatenate([wJq_x.transpose(0, 2, 1) @ Jq_x, wJr_x.transpose(0, 2, 1) @ Jr_x]))
        gp = self.to_points(np.concatenate([np.einsum("oik,oi->ok", wJq_x, rq), np.einsum("oik,oi->ok", wJr_x, rr)]))
        H4 = np.zeros((F, 6, F, 6))
        H4[np.arange(F), :, np.arange(F), :] = self.to_frames(wJq_c.transpose(0, 2, 1) @ Jq_c)
        g_c = self.to_frames(np.einsum("oik,oi->ok", wJq_c, rq))
        H_vio = np.zeros((6 * F, 6 * F))
        if F > 1:
            Jv = self.res.vio(st.R, st.t)[1]
            assert Jv is not None
            H_vio = vio_information(Jv, F)
            gf = np.einsum("fik,fi->fk", Jv, rv)  # (F-1, 12)
            f0 = np.arange(F - 1)
            for a in (0, 1):
                g_c[f0 + a] += gf[:, 6 * a : 6 * a + 6]
        H_cc = H4.reshape(6 * F, 6 * F) + H_vio
        Hb = self.to_blocks(wJq_c.transpose(0, 2, 1) @ Jq_x)  # (B, 6, 3)
        return NormalEquations(Hpp, gp, H_cc, g_c.reshape(6 * F), Hb, H_vio)

    def damped_step(
        self, ne: NormalEquations, lam: float, Hpp_diag: np.ndarray, H_cc_diag: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The Levenberg-Marquardt step at damping ``lam`` (diagonal scaling), points eliminated.

        Args:
            ne: the normal equations.
            lam: the damping.
            Hpp_diag: (P, 1, 3) the point blocks' diagonals (floored); H_cc_diag: (6F, 6F) the pose block's.

        Returns:
            (6F,) pose step and (P, 3) point step, or None when the reduced system is singular. Raises
            ``LinAlgError`` when a damped point block is exactly singular.
        """
        schur, F, eye3 = self.schur, self.F, np.eye(3)
        Hpp_inv = inv3(ne.Hpp + lam * eye3[None] * Hpp_diag + 1e-12 * eye3[None])
        Y = ne.Hb @ Hpp_inv[schur.bp]  # (B, 6, 3)
        S = ne.H_cc + lam * H_cc_diag - schur.reduce(ne.Hb, Y)
        b = ne.g_c - self.blocks_to_frames(np.einsum("bij,bj->bi", Y, ne.gp[schur.bp])).reshape(6 * F)
        try:
            dc = -np.linalg.solve(S, b)
        except np.linalg.LinAlgError:
            return None
        d = dc.reshape(F, 6)
        Hpc_dc = self.blocks_to_points(np.einsum("bji,bj->bi", ne.Hb, d[schur.bf]))  # (P, 3)
        dx = -np.einsum("plm,pm->pl", Hpp_inv, ne.gp + Hpc_dc)
        return dc, dx

    def reprojection_information(self, ne: NormalEquations) -> np.ndarray:
        """(6F, 6F) information of the poses from the reprojections alone (points eliminated, no damping), in units
        of the pixel variance."""
        eye3 = np.eye(3)
        return ne.H_cc - ne.H_vio - self.schur.reduce(ne.Hb, ne.Hb @ inv3(ne.Hpp + 1e-12 * eye3[None])[self.schur.bp])


def apply_step(st: State, dc: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses and points after a step: ``(R, t) ∘ Exp([ω, v]) = (R Exp(ω), t + R v)`` per frame, ``X + dx``."""
    d = dc.reshape(-1, 6)
    R_new = st.R @ exp_so3(d[:, :3])
    t_new = st.t + np.einsum("fij,fj->fi", st.R, d[:, 3:])
    return R_new, t_new, st.X + dx
