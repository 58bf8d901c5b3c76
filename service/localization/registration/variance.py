"""Variance factors and components: what the registration's own residuals say its covariance is worth.

The pairs' factor (each accepted pair's two-view fit against the registered relative pose, ≥ 1) divides the
images' information; the batch constraints' factor scales their covariance; per capture, the priors' variance
components and the capture-common share of the stated variance that the scatter cannot show. Poses are
``world_from_cam`` / ``cam_from_world`` as named; covariances (6, 6) or (5, 5) as each function states.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from ...geometry import Rigid3, matrix_to_rotvec, rotvec_to_matrix, skew
from ..camera import image_to_normalized
from ..features.base import Features
from ..types import ReferenceView
from .model import BatchConstraint, PairGeometry, RegistrationConfig


def _sampson(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(N,) signed Sampson distances (normalised units) of matches x1 (view i) ↔ x2 (view j), (N, 2) normalised
    coordinates, under ``cam_j_from_cam_i`` = (R, t) (t up to scale): first-order geometric distance in both
    images jointly, so its variance under isotropic keypoint noise σ in both images is σ²."""
    E = skew(t) @ R
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    return np.sum(h2 * Ex1, axis=1) / np.maximum(den, 1e-15)


def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to the unit vector ``t``."""
    a = np.eye(3)[int(np.argmin(np.abs(t)))]
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(t, b1)], axis=1)


def _two_view_fit(
    R0: np.ndarray, t0: np.ndarray, x1: np.ndarray, x2: np.ndarray, sigma_floor: float, iterations: int = 6,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Least-squares relative pose of one pair from its inlier matches alone (Gauss-Newton on the Sampson
    distances, starting at the essential matrix's R0, t0).

    Args:
        R0, t0: ``cam_j_from_cam_i`` rotation (3, 3) and unit translation (3,) (camera j axes).
        x1, x2: (N, 2) normalised coordinates of the matches in views i and j.
        sigma_floor: the least keypoint sigma (normalised units) used for the covariance.

    Returns:
        R (3, 3), unit t (3,), (5, 5) covariance over [ω (rad; ``R_true = Exp(ω) R``, camera j axes), β (the
        direction's perturbation in :func:`_tangent_basis` of t)], and the a-posteriori keypoint sigma
        (normalised units, its redundancy N − 5; never below ``sigma_floor``).
    """
    R, t = R0.copy(), t0 / np.linalg.norm(t0)
    h = 1e-6

    def jac(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        B = _tangent_basis(t)
        r0 = _sampson(R, t, x1, x2)
        J = np.zeros((len(x1), 5))
        for k in range(5):
            d = np.zeros(5)
            d[k] = h
            up = _sampson(rotvec_to_matrix(d[:3]) @ R, _unit(t + B @ d[3:]), x1, x2)
            d[k] = -h
            dn = _sampson(rotvec_to_matrix(d[:3]) @ R, _unit(t + B @ d[3:]), x1, x2)
            J[:, k] = (up - dn) / (2 * h)
        return r0, J

    for _ in range(iterations):
        r0, J = jac(R, t)
        try:
            step = -np.linalg.lstsq(J, r0, rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        B = _tangent_basis(t)
        R = rotvec_to_matrix(step[:3]) @ R
        t = _unit(t + B @ step[3:])
        if np.linalg.norm(step) < 1e-10:
            break
    r0, J = jac(R, t)
    n = len(r0)
    sigma = max(sigma_floor, math.sqrt(float(np.sum(r0**2)) / max(n - 5, 1)))
    try:
        cov = sigma**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((5, 5), np.nan)
    return R, t, cov, sigma


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-15)


def _pair_residuals(
    pairs: Sequence[PairGeometry], views: Sequence[ReferenceView], feats: Sequence[Features],
    wfc: Sequence[Rigid3], sigma_floor_px: float,
) -> None:
    """Per accepted pair: its two-view least-squares relative pose (:func:`_two_view_fit`, its inliers alone),
    the keypoint-noise covariance of it, and its residual against the registered poses ``wfc``
    (``world_from_cam``): ``residual`` (5,) = [ω: R_registered = Exp(ω) R_two_view (camera j axes, rad),
    β: the registered direction in the two-view direction's tangent basis], ``chi2`` = residualᵀ cov⁻¹ residual
    (5 dof when the registration did not follow the pair)."""
    for p in pairs:
        if p.status != "accepted" or p.cam_j_from_cam_i_R is None or len(p.inliers) < 8:
            continue
        vi, vj = views[p.i], views[p.j]
        x1 = image_to_normalized(vi.camera, feats[p.i].keypoints[p.inliers[:, 0]].astype(np.float64))
        x2 = image_to_normalized(vj.camera, feats[p.j].keypoints[p.inliers[:, 1]].astype(np.float64))
        f = 0.5 * (vi.camera.mean_focal + vj.camera.mean_focal)
        R, t, cov, sig = _two_view_fit(p.cam_j_from_cam_i_R, p.direction_j, x1, x2, sigma_floor_px / f)
        cj, ci = wfc[p.j].inverse(), wfc[p.i]
        rel = cj @ ci  # cam_j_from_cam_i registered
        w = matrix_to_rotvec(rel.R @ R.T)
        b = _tangent_basis(t).T @ (_unit(rel.t) - t)
        p.two_view_cov = cov
        p.residual = np.concatenate([w, b])
        p.two_view_sigma_px = sig * f
        try:
            p.chi2 = float(p.residual @ np.linalg.solve(cov, p.residual))
        except np.linalg.LinAlgError:
            p.chi2 = None


def _pair_variance_factor(pairs: Sequence[PairGeometry], max_factor: float) -> float:
    """A-posteriori variance factor (≥ 1) of the images' relative-pose information, from the accepted pairs'
    two-view residuals against the registration (:func:`_pair_residuals`).

    Under the keypoint model each pair's χ² (5 dof) has expectation 5 r, r the pairs' redundancy share: the
    registration has 6 unknowns per linked view less the 7 (frame and scale) per connected group that pairs
    cannot fix, against 5 per pair: r = 1 − (6 V − 7 G) / (5 P). The factor is robust (the median χ² against
    the median of χ²₅ scaled by r, so one wrong pair that the robust solve kept does not inflate every
    reference) and never below 1; a tree of pairs (r ≤ 0.1) checks nothing and keeps 1. A factor above 1 says
    the pairs disagree with each other more than their keypoints explain (camera-model error, rolling shutter,
    a scene that moved): the images then carry less information on the poses than the keypoint sigma says."""
    acc = [p for p in pairs if p.status == "accepted" and p.chi2 is not None and math.isfinite(p.chi2)]
    if len(acc) < 3:
        return 1.0
    nodes = sorted({p.i for p in acc} | {p.j for p in acc})
    parent = {n: n for n in nodes}

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for p in acc:
        parent[find(p.i)] = find(p.j)
    groups = len({find(n) for n in nodes})
    r = 1.0 - (6 * len(nodes) - 7 * groups) / (5 * len(acc))
    if r <= 0.1:
        return 1.0
    chi_median_5 = 4.3515  # median of χ² with 5 degrees of freedom
    k = float(np.median([p.chi2 for p in acc])) / (r * chi_median_5)
    return float(min(max(k, 1.0), max_factor))


def _pairs_check(
    pairs: Sequence[PairGeometry], views: Sequence[ReferenceView], feats: Sequence[Features],
    wfc: Sequence[Rigid3], conf: RegistrationConfig, timings: dict[str, float],
) -> float:
    """The pairs' own a-posteriori variance factor (:func:`_pair_variance_factor`): each pair's two-view
    relative pose against the registered one (:func:`_pair_residuals`)."""
    t0 = time.perf_counter()
    _pair_residuals(pairs, views, feats, wfc, conf.pixel_sigma)
    k = _pair_variance_factor(pairs, conf.max_pair_variance_factor)
    timings["pair_residuals"] = timings.get("pair_residuals", 0.0) + time.perf_counter() - t0
    timings["pair_variance_factor"] = k
    return k


def _constraint_variance_factor(
    constraints: Sequence[tuple[int, int, BatchConstraint]], wfc: Sequence[Rigid3], max_factor: float,
) -> float:
    """A-posteriori variance factor (≥ 1) of the batch constraints: the median of their χ² (6 dof) against the
    registered relative poses (``wfc``: ``world_from_cam``) over the median of χ²₆. The registration's relative
    poses come mostly from the images and priors, so the χ² is nearly against an independent estimate
    (redundancy ~1; where the constraints alone carry a pair, less, and the factor is a lower bound). A factor
    above 1 says the constraints' stated covariance (resection + VIO) under-states what they disagree by (the
    device-frame structure's own errors); the final solve and covariance use it."""
    chi = []
    for i, j, c in constraints:
        d = c.cam_a_from_cam_b.inverse() @ (wfc[i].inverse() @ wfc[j])
        e = np.concatenate([matrix_to_rotvec(d.R), d.t])
        try:
            chi.append(float(e @ np.linalg.solve(np.asarray(c.covariance, float), e)))
        except np.linalg.LinAlgError:
            continue
    if not chi:
        return 1.0
    chi_median_6 = 5.3481  # median of χ² with 6 degrees of freedom
    return float(min(max(float(np.median(chi)) / chi_median_6, 1.0), max_factor))


def common_share(lam: float, dof: float) -> float:
    """Posterior mean of a capture's common share ρ ∈ [0, 1] of its stated variance, given its variance component
    ``lam`` (λ̂ ≈ 1 − ρ, standard error √(2 / dof)) and a flat prior on ρ: the mean of N(1 − λ̂, 2 / dof)
    truncated to [0, 1]. No degrees of freedom (nothing checks the priors): 0.5, the prior mean."""
    if not (dof > 1e-9 and math.isfinite(lam)):
        return 0.5
    s = math.sqrt(2.0 / dof)
    mu = 1.0 - lam
    a, b = (0.0 - mu) / s, (1.0 - mu) / s

    def phi(x: float) -> float:
        return math.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi)

    def Phi(x: float) -> float:
        return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))

    z = Phi(b) - Phi(a)
    if z < 1e-12:  # far outside [0, 1]: the nearer end
        return 0.0 if mu < 0.5 else 1.0
    return float(min(max(mu + s * (phi(a) - phi(b)) / z, 0.0), 1.0))


def _variance_components(
    idx: Sequence[int], stated: Sequence[Rigid3], refined: Sequence[Rigid3], prior_cov: Sequence[np.ndarray],
    post_cov: Sequence[np.ndarray],
) -> dict[str, float]:
    """Share λ of the stated variance that the scatter of the stated poses about the refined ones shows
    (redundancy-weighted: E[e²] = σ²_prior − σ²_post per axis under the stated model)."""
    out: dict[str, float] = {}
    for name, sl in (("orientation", slice(0, 3)), ("position", slice(3, 6))):
        num = den = 0.0
        for k in idx:
            if name == "position":
                e = stated[k].inverse().t - refined[k].inverse().t
            else:
                e = matrix_to_rotvec(stated[k].R.T @ refined[k].R)  # R_wc_stated · R_wc_refinedᵀ, world axes
            pv = np.diag(prior_cov[k])[sl]
            qv = np.diag(post_cov[k])[sl]
            red = np.clip(1.0 - qv / pv, 0.0, 1.0)
            num += float(np.sum(e**2 / pv))
            den += float(np.sum(red))
        out[name] = num / den if den > 1e-9 else 1.0
        out[f"dof_{name}"] = den
    return out
