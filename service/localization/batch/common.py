"""The batch-common error, measured: the scatter of a batch's independent sub-solutions beyond their own noise.

Why: on KITTI the answer's error is mostly one offset shared by every frame of a batch (6–9 cm, bench/README.md
"Session 9 — cov"), which the bundle adjustment's covariance does not contain: it treats the triangulated
structure and the matches as exact up to independent pixel noise. A batch has sub-solutions that share the
pooled data's structure errors only partly — each frame's own alignment (one frame's points alone, one pair's
structure: ``pnp.own_frame_disagreement``), each reference's own alignment (its correspondences alone:
``batch.fusion``). Where they scatter about the pooled alignment by more than their own covariances explain, the
excess is an unmodelled error of the size a sub-solution carries (a method-of-moments between-groups variance,
as DerSimonian–Laird):

    ξ_k = Log(T_pooled⁻¹ · T_k)  (device frame, right perturbation of ``world_from_device``),
    S   = Σ (ξ_k − ξ̄)(ξ_k − ξ̄)ᵀ / (K − 1),   Ē = mean E_k,   B = excess of S over Ē  (``excess_over``),

with ``E_k`` the sub-solution's own (uncalibrated) covariance. ``B`` is a per-sub-solution covariance; the pooled
alignment's share of it is ``B / K`` where those errors are independent and ``B`` where they are common, which
the scatter cannot tell apart — ``divide`` chooses (measured both, bench/calib_batch.py). Every frame of the batch
gets ``B`` carried rigidly to its camera.

Off by default (``uncertainty.batch_common``): measured, not shown better on every scene (bench/README.md,
"Session 9 — cov2").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...geometry import Rigid3, matrix_to_rotvec
from ..pnp import AlignmentEstimate, PnPConfig, estimate_alignment
from ..refinement import cam_covariance_from_device
from ..uncertainty import excess_over


def _log(T: Rigid3) -> np.ndarray:
    return np.concatenate([matrix_to_rotvec(T.R), T.t])


def between_groups(xi: list[np.ndarray], E: list[np.ndarray]) -> np.ndarray | None:
    """(6, 6) method-of-moments between-groups covariance of sub-solution offsets ``xi`` (K of (6,)) with own
    covariances ``E`` (K of (6, 6)), one tangent space: the sample covariance about their mean beyond the mean
    own covariance (module docstring); None for fewer than two."""
    if len(xi) < 2:
        return None
    X = np.asarray(xi, dtype=np.float64)
    D = X - X.mean(axis=0)
    S = D.T @ D / (len(xi) - 1)
    return excess_over(S, np.mean(np.asarray(E, dtype=np.float64), axis=0))


def _sub_solutions(
    pooled: AlignmentEstimate, groups: np.ndarray, ref_cfw: list[Rigid3], ref_cams: list, pnp: PnPConfig
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Offsets (device frame) from ``pooled`` and own covariances of one robust alignment per value of
    ``groups`` (M,) over ``pooled.correspondences`` (those with ``pnp.min_inliers`` correspondences at least)."""
    corr = pooled.correspondences
    inv = pooled.world_from_device.inverse()
    xi, E = [], []
    for g in np.unique(groups):
        sel = groups == g
        if sel.sum() < pnp.min_inliers:
            continue
        est = estimate_alignment(corr.subset(sel), ref_cfw, ref_cams, pnp, pnp.min_inliers)
        if est is None or est.covariance is None or not np.all(np.isfinite(est.covariance)):
            continue
        xi.append(_log(inv @ est.world_from_device))
        E.append(0.5 * (est.covariance + est.covariance.T))
    return xi, E


def batch_common(
    pooled: AlignmentEstimate | None,
    ref_cfw: list[Rigid3],
    ref_cams: list,
    pnp: PnPConfig,
    device_from_cams: list[Rigid3],
) -> dict[str, Any]:
    """Both measurements of the module docstring on the batch's pooled alignment: per source (``frames``: each
    frame's own correspondences, ``references``: each reference's) the number of sub-solutions ``K``, ``B``
    (6, 6) device frame, and ``cam`` the N frames' (6, 6) camera-frame ``B`` (None where fewer than two)."""
    out: dict[str, Any] = {}
    if pooled is None:
        return out
    corr = pooled.correspondences
    for name, groups in (("frames", corr.frame_idx), ("references", corr.ref_idx)):
        xi, E = _sub_solutions(pooled, np.asarray(groups), ref_cfw, ref_cams, pnp)
        B = between_groups(xi, E)
        out[name] = {
            "K": len(xi),
            "B": None if B is None else B.tolist(),
            "cam": None if B is None else [cam_covariance_from_device(B, d).tolist() for d in device_from_cams],
        }
    return out


def add_common(
    covs: list[np.ndarray | None], measured: dict[str, Any], source: str, divide: bool
) -> list[np.ndarray | None]:
    """The frames' (6, 6) camera-frame covariances plus the measured batch-common term of ``source``
    (``frames`` / ``references``; ``divide``: over its K, the independent reading), unchanged where none."""
    m = measured.get(source) or {}
    if m.get("cam") is None:
        return covs
    k = float(m["K"]) if divide else 1.0
    return [None if c is None else c + np.asarray(m["cam"][i]) / k for i, c in enumerate(covs)]
