"""Per-frame pose covariances of the batch bundle adjustment, with a-posteriori variances.

The reprojection information of the poses (points eliminated, :meth:`BlockLayout.reprojection_information`) is
in units of the pixel variance. That variance is estimated a posteriori from the residuals at the solution
(:func:`pixel_sum_of_squares`, divided by the redundancy of the reprojection terms, :func:`pixel_fixed_point`);
it scales the reprojection terms only: the VIO factors keep their own stated sigmas (scaling them too made the
VIO look up to 4x more certain than it is), or, when asked, a-posteriori variance factors of their own
(:func:`vio_variance_factors`). Covariances: (6, 6), right perturbation of ``world_from_cam`` ([ω, v]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .blocks import BlockLayout, NormalEquations
from .residuals import BatchResiduals, State, vio_information


@dataclass(frozen=True)
class CovarianceOptions:
    """How the covariance's variances are estimated.

    Attributes:
        huber_px: Huber threshold of the solve (pixels): ``3 · huber_px`` is the default inlier limit.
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
    """

    huber_px: float = 1.0
    pixel_sigma_floor_px: float = 0.5
    robust_pixel_sigma: bool = False
    pixel_sigma_scale: float = 1.0
    sigma_inlier_px: float | None = None
    vio_aware_redundancy: bool = True
    vio_variance_factor: bool = False
    max_vio_variance_factor: float = 25.0
    min_vio_redundancy: float = 2.0


def pixel_sum_of_squares(st: State, opts: CovarianceOptions) -> tuple[float, int]:
    """Sum of squared pixel residuals of the inliers at ``st`` (robustly, from their median, when asked) and the
    number of residual components it sums (2 per inlier observation, query and reference)."""
    e_px = np.concatenate([np.linalg.norm(st.rq, axis=1), np.linalg.norm(st.rr, axis=1)])
    inl = e_px < (3 * opts.huber_px if opts.sigma_inlier_px is None else opts.sigma_inlier_px)
    n_res = 2 * int(inl.sum())
    if opts.robust_pixel_sigma and inl.any():
        ms = float(np.median(e_px[inl])) ** 2 / (2.0 * np.log(2.0)) * n_res  # sum of squares, robustly
    else:
        ms = float(np.sum(e_px[inl] ** 2))
    return ms, n_res


def pixel_fixed_point(
    sigma2: float, S_rep: np.ndarray, Hv: np.ndarray, ms: float, n_res: int, n_points: int, floor_px: float
) -> float:
    """The pixel variance over the redundancy of the reprojection terms: their count minus the parameters they
    determine. The points (3 P) are theirs alone; of the 6 F pose parameters they determine the share
    tr(S_rep / σ² · C) and the VIO factors (information ``Hv``) the rest, so charging them all 6 F would
    inflate σ where the VIO carries the poses (few, noisy matches: tum-notexture's σ ×1.9-3.1 the median's).
    σ² and the share depend on each other: a few fixed-point steps (variance component estimation) from
    ``sigma2``."""
    for _ in range(4):
        s2 = max(sigma2, floor_px**2)
        share = float(np.sum(np.linalg.inv(S_rep / s2 + Hv) * (S_rep / s2)))  # tr(C S_rep / σ²)
        sigma2 = ms / max(n_res - 3 * n_points - share, 1.0)
    return sigma2


def vio_variance_factors(
    res: BatchResiduals, st: State, S_rep: np.ndarray, H_vio: np.ndarray, sigma2: float, opts: CovarianceOptions
) -> tuple[np.ndarray, np.ndarray]:
    """A-posteriori variance factors (rotation, translation) of the VIO factors and the VIO information they give.

    H_vio splits into its rotation and translation residual groups (whitened by the stated sigmas). Unbiased at
    the weights the solution was found with (pixels 1 px⁻², VIO its stated sigmas; the solution is not
    recomputed): with M_g = C₀ H_g, C₀ = (S_rep + H_vio)⁻¹,
    E[ss_g] = k_p (tr M_g − Σ_h tr M_h M_g) + k_g (n_g − 2 tr M_g + tr M_g²) + k_h' tr M_g M_h'
    for the rotation and translation groups g (n_g = 3 (F − 1)), k_p the pixel variance. A group the
    reprojections hardly check (its redundancy n_g - 2 tr M_g + tr M_g^2 below ``min_vio_redundancy``: the VIO
    carries those poses alone) keeps its stated sigma; the others are solved for with it held at 1 (a singular
    system leaves them at 1 too), clipped to [1, ``max_vio_variance_factor``].

    Returns:
        (2,) factors and the (6F, 6F) VIO information scaled by them.
    """
    F = res.F
    kv = np.ones(2)
    Jv = res.vio(st.R, st.t)[1]
    assert Jv is not None
    groups = (slice(0, 3), slice(3, 6))
    Hv_g = [vio_information(Jv[:, sl], F) for sl in groups]
    ss_v = np.array([float(np.sum(st.rv[:, sl] ** 2)) for sl in groups])
    C0 = np.linalg.inv(S_rep + H_vio)
    Mg = [C0 @ Hv_g[0], C0 @ Hv_g[1]]
    tr_m = np.array([np.trace(m) for m in Mg])
    tr_mm = np.array([[float(np.sum(Mg[g] * Mg[h].T)) for h in (0, 1)] for g in (0, 1)])
    k_p = max(sigma2, opts.pixel_sigma_floor_px**2)
    T = tr_mm + np.diag(3 * (F - 1) - 2 * tr_m)
    rhs = ss_v - k_p * (tr_m - tr_mm.sum(axis=1))
    ok = np.diag(T) >= opts.min_vio_redundancy
    if ok.any():
        try:
            est = np.linalg.solve(T[np.ix_(ok, ok)], rhs[ok] - T[np.ix_(ok, ~ok)] @ kv[~ok])
            kv[ok] = np.clip(est, 1.0, opts.max_vio_variance_factor)
        except np.linalg.LinAlgError:
            pass
    return kv, Hv_g[0] / kv[0] + Hv_g[1] / kv[1]


def pose_covariances(
    res: BatchResiduals, layout: BlockLayout, ne: NormalEquations, st: State, opts: CovarianceOptions
) -> tuple[list[np.ndarray | None], float, tuple[float, float]]:
    """Per query frame, the (6, 6) marginal covariance of its pose at the solution ``st``.

    Args:
        res, layout: the problem.
        ne: the normal equations of the last iteration.
        st: the solution.
        opts: the variance options.

    Returns:
        Per frame the covariance (None where not finite; all None when a system is singular), the pixel variance
        that scaled the reprojection terms (px², the last estimate reached), and the VIO variance factors (rotation,
        translation).
    """
    F, P = res.F, layout.P
    covs: list[np.ndarray | None] = [None] * F
    sigma2 = float("nan")
    kv = np.ones(2)
    try:
        S_rep = layout.reprojection_information(ne)
        ms, n_res = pixel_sum_of_squares(st, opts)
        sigma2 = ms / max(n_res - 6 * F - 3 * P, 1)
        floor = opts.pixel_sigma_floor_px
        if opts.vio_aware_redundancy and F > 1:
            sigma2 = pixel_fixed_point(sigma2, S_rep, ne.H_vio, ms, n_res, P, floor)
        Hv = ne.H_vio  # the VIO terms of the covariance: their stated sigmas, or times their variance factors
        if opts.vio_variance_factor and F > 1:
            kv, Hv = vio_variance_factors(res, st, S_rep, ne.H_vio, sigma2, opts)
            if opts.vio_aware_redundancy:
                sigma2 = pixel_fixed_point(sigma2, S_rep, Hv, ms, n_res, P, floor)
        sigma2 = max(sigma2, floor**2) * opts.pixel_sigma_scale**2
        C = np.linalg.inv(S_rep / sigma2 + Hv)
        for f in range(F):
            c = C[6 * f : 6 * f + 6, 6 * f : 6 * f + 6]
            covs[f] = 0.5 * (c + c.T) if np.all(np.isfinite(c)) else None
    except np.linalg.LinAlgError:
        pass
    return covs, sigma2, (float(kv[0]), float(kv[1]))
