"""One uncertainty model for the claim gates and the stated accuracy: covariance -> calibrated 68 % radii.

``accuracy.position_m`` of an answer is the radius that holds the true position error with 68 % probability
(as ARCore's horizontal accuracy, but in 3D), ``accuracy.orientation_deg`` the same for the rotation angle. From
a pose covariance ``Σ`` (6×6, tangent order [rotation (rad), translation (m)]) the radius is

    r68 = scale · q68(‖x‖),  x ~ N(0, Σ_block)

where ``q68`` is the 68th percentile of the norm of a zero-mean Gaussian with that 3×3 block (computed from its
eigenvalues on a fixed set of standard normal samples: deterministic, exact up to ~1 %).

Where ``Σ`` comes from (the batch path): the joint bundle adjustment's marginal of the frame, its reprojection
terms scaled by the a-posteriori pixel variance — with ``robust_pixel_sigma`` (default) the median residual norm
over ``sqrt(2 ln 2)`` (the Rayleigh median of a 2D Gaussian), else the RMS residual, of the residuals below
``refinement.ba_sigma_inlier_px``; floored at ``pixel_sigma_floor_px`` in the pixels the detector saw (images
are resized before extraction, so the floor in original pixels is this over the backend's
``processing_scale``) — and its VIO factors by their own stated sigmas. The a-posteriori pixel variance divides
the residuals' sum of squares by their redundancy, which counts only the share of the pose parameters that the
reprojections determine (``vio_aware_redundancy``: the VIO factors determine the rest, so a batch carried by its
VIO is not charged for parameters its few matches never fixed). The VIO factors enter with their stated sigmas
times a-posteriori variance factors (``vio_variance_factor``, rotation and translation; never below 1, kept at 1
where the reprojections do not check the VIO), so a batch whose VIO contradicts its matches states wider radii.

``scale`` (``position_scale``, ``rotation_scale``) is one factor per quantity for what the estimate's covariance
does not model, the same for every scene and backend; it scales the estimate's covariance only (the references'
own pose errors are added after it as data, below). What it absorbs, measured per scene: matches' errors that are
not independent per observation (frames with their own reprojection support are under-stated more than frames
placed through the VIO) and, on KITTI, an error common to a batch's frames that the bundle adjustment cannot see;
how it was fitted and the per-scene numbers: docs/reference-uncertainty.md ("What the stated accuracy includes"),
bench/README.md ("References' uncertainty", "Session 9 — cov", "Session 9 — hist: notes moved from the code").

**The references' own pose errors**: the estimate's covariance treats the reference poses as exact.
Each reference's pose is a measurement — its stated 1-sigma per axis (``ReferenceView.position_sigma_m`` /
``orientation_sigma_deg``), a refined covariance where registration gave one (``ReferenceView.pose_covariance``,
(6, 6) [rotation (rad), camera centre (m)], world axes), or for a reference whose provider stated nothing
``default_reference_position_sigma_m`` / ``default_reference_rotation_deg``. They are propagated to first order
through the alignment (:func:`reference_pose_block` here, ``pnp.reference_pose_covariance`` for the batch path,
``single_image`` for one image), with the errors of references of one capture (``capture_id``: one receiver, one
drive) correlated with ``capture_correlation`` (1: fully, as a common offset — never averaged down as if
independent). This term is data, not calibration: the stated covariance is

    Σ_stated = S · Σ_estimate · S + Σ_references,   S = diag(rotation_scale · I₃, position_scale · I₃)

and the 68 % radii of ``Σ_stated`` are the answer's stated accuracy (``accuracy_radii(cov, cfg, ref_cov=...)``).

The same model serves the gates: a batch alignment or a frame is claimed only when, under this calibrated
model, the probability that its error exceeds what counts as a wrong pose (``GateConfig.wrong_position_m`` /
``wrong_rotation_deg``, the precision definition: 0.5 m / 5°) is below ``GateConfig.max_wrong_probability`` —
i.e. its ``1 − max_wrong_probability`` radius is within those limits (one function for the batch, per-frame and
single-image paths: :func:`service.localization.gates.claim.claim_gate`). What the gate rejects and what the answer
states come from one covariance and one calibration.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from .config import StageConfig

# Squared standard normals, (S, 3), fixed seed: ‖x‖² = Z2 @ eigenvalues for x ~ N(0, Σ).
_Z2 = np.random.default_rng(68).standard_normal((20000, 3)) ** 2


class UncertaintyConfig(StageConfig):
    """Calibration of the stated accuracy (68 % radii) and of what the gates compare.

    Attributes:
        pixel_sigma_floor_px: lower bound of the keypoint noise (1 sigma per axis) in the pixels the detector
            saw (images are resized before extraction; the floor in original pixels is this over the backend's
            ``processing_scale``), or the backend's measured keypoint noise where that is larger (its
            ``keypoint_sigma_px``: XFeat's, SIFT's is below this). The bundle adjustment's a-posteriori sigma is
            used when larger.
        robust_pixel_sigma: the bundle adjustment's a-posteriori pixel sigma from the median residual norm
            (``median ‖e‖ / sqrt(2 ln 2)``, the Rayleigh median, over the residuals below
            ``refinement.ba_sigma_inlier_px``) instead of their RMS.
        vio_aware_redundancy: the a-posteriori pixel variance is the reprojection residuals' sum of squares over
            their redundancy, which counts only the share of the pose parameters that the reprojections
            determine (the VIO factors determine the rest: ``bundle_adjust_batch``); off: as if they
            determined every pose (over-states the sigma of batches with few matches).
        vio_variance_factor: the bundle adjustment also estimates a-posteriori variance factors of the VIO
            factors (rotation and translation; never below 1: the stated VIO sigmas are a lower bound) and
            scales the VIO terms of the covariance by them.
        reprojection_scale: factor on the bundle adjustment's a-posteriori pixel sigma, its reprojection terms only
            (the VIO factors keep their stated sigmas times their variance factors): what the residuals cannot show
            of the matches' errors (correlated within a track and a structure, not independent per observation);
            1: none (bench/calib_batch.py measures per scene what frames with own support and frames placed
            through the VIO miss).
        position_scale: calibration factor of the estimate's position covariance (what it does not model; the
            references' own errors are added after it, unscaled).
        rotation_scale: same for the rotation.
        default_reference_position_sigma_m: 1-sigma per axis of the camera centre of a reference whose provider
            stated none (dev scenes without ``reference_sigmas.txt``: Strecha's laser-scan calibration, TUM's
            motion capture, both millimetre-grade; a store fills provider-specific defaults before this applies).
        default_reference_rotation_deg: same for its orientation (degrees per axis).
        capture_correlation: correlation of the pose errors of two references of one capture (same
            ``capture_id``; None is a capture of its own): 1 treats them as one common error, 0 as independent;
            None (default): unknown — the smallest covariance that bounds both (:func:`psd_upper_bound`), since
            neither is the cautious one everywhere (a common error is not averaged down over references;
            independent errors tilt an alignment over references a few metres apart, which a common one does not);
            where a batch's alignment is fused over its references (``fuse_references``), None means measured
            from their disagreement (:mod:`service.localization.batch.fusion`).
        fuse_references: fuse the batch alignment over every reference with its own alignment, where their
            disagreement shows their errors (:mod:`service.localization.batch.fusion`); off: the pooled
            RANSAC alignment alone.
        batch_common: the batch-common error measured from the scatter of the batch's sub-solutions beyond
            their own covariances (:mod:`service.localization.batch.common`): ``off`` (default: not computed),
            ``measure`` (recorded in the diagnostics, answers unchanged), ``frames`` / ``references`` (that
            source's term added to every frame's estimate covariance, so calibrated with it), ``frames/K`` /
            ``references/K`` (the same over the number of sub-solutions: their errors read as independent).
    """

    pixel_sigma_floor_px: float = Field(0.1, gt=0)
    robust_pixel_sigma: bool = True
    vio_aware_redundancy: bool = True
    vio_variance_factor: bool = True
    reprojection_scale: float = Field(1.0, gt=0)
    position_scale: float = Field(2.0, gt=0)
    rotation_scale: float = Field(1.8, gt=0)
    default_reference_position_sigma_m: float = Field(0.001, ge=0)
    default_reference_rotation_deg: float = Field(0.01, ge=0)
    capture_correlation: float | None = Field(None, ge=0, le=1)
    fuse_references: bool = True
    batch_common: Literal["off", "measure", "frames", "references", "frames/K", "references/K"] = "off"


def radius(cov3: np.ndarray, p: float = 0.68) -> float:
    """``p``-quantile of ‖x‖ for x ~ N(0, cov3), cov3 (3, 3) symmetric PSD (NaN if not finite)."""
    c = np.asarray(cov3, dtype=np.float64)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        return float("nan")
    lam = np.clip(np.linalg.eigvalsh(0.5 * (c + c.T)), 0.0, None)
    return float(np.sqrt(np.quantile(_Z2 @ lam, p)))


def stated_covariance(
    cov6: np.ndarray | None, cfg: UncertaintyConfig, ref_cov6: np.ndarray | None = None
) -> np.ndarray | None:
    """``S · cov6 · S + ref_cov6`` (module docstring): the estimate's (6, 6) covariance [rotation (rad),
    translation (m)] calibrated, plus the references' contribution in the same tangent space (not scaled);
    None when ``cov6`` is unknown or not a finite (6, 6)."""
    if cov6 is None:
        return None
    c = np.asarray(cov6, dtype=np.float64)
    if c.shape != (6, 6) or not np.all(np.isfinite(c)):
        return None
    s = np.array([cfg.rotation_scale] * 3 + [cfg.position_scale] * 3)
    out = c * np.outer(s, s)
    if ref_cov6 is not None:
        r = np.asarray(ref_cov6, dtype=np.float64)
        if r.shape != (6, 6) or not np.all(np.isfinite(r)):
            return None
        out = out + r
    return 0.5 * (out + out.T)


def accuracy_radii(
    cov6: np.ndarray | None, cfg: UncertaintyConfig, p: float = 0.68, ref_cov6: np.ndarray | None = None
) -> tuple[float | None, float | None]:
    """(position radius in metres, orientation radius in degrees) holding the error with probability ``p``
    (0.68: the stated accuracy) of a (6, 6) pose covariance [rotation (rad), translation (m)], calibrated, plus
    ``ref_cov6`` (the references' own pose errors, same tangent space, see :func:`stated_covariance`);
    (None, None) when unknown or not finite."""
    c = stated_covariance(cov6, cfg, ref_cov6)
    if c is None:
        return None, None
    pos = radius(c[3:, 3:], p)
    rot = float(np.degrees(radius(c[:3, :3], p)))
    if not (np.isfinite(pos) and np.isfinite(rot)):
        return None, None
    return pos, rot


def reference_pose_block(ref: object, cfg: UncertaintyConfig) -> np.ndarray:
    """(6, 6) covariance of one reference's pose error [d (rad), dc (m)], world axes: the true pose is
    ``R_true = Exp(d) · R_world_from_cam``, ``c_true = c + dc``. From, in this order: the view's refined
    ``pose_covariance`` (registration), its stated ``orientation_sigma_deg`` / ``position_sigma_m`` (3,) per axis,
    the config's defaults (a missing or non-finite part takes its default)."""
    cov = getattr(ref, "pose_covariance", None)
    if cov is not None:
        c = np.asarray(cov, dtype=np.float64)
        if c.shape == (6, 6) and np.all(np.isfinite(c)):
            return 0.5 * (c + c.T)
    rot = getattr(ref, "orientation_sigma_deg", None)
    pos = getattr(ref, "position_sigma_m", None)
    rot3 = np.broadcast_to(np.asarray(rot, dtype=np.float64), (3,)) if rot is not None else None
    pos3 = np.broadcast_to(np.asarray(pos, dtype=np.float64), (3,)) if pos is not None else None
    if rot3 is None or not np.all(np.isfinite(rot3)):
        rot3 = np.full(3, cfg.default_reference_rotation_deg)
    if pos3 is None or not np.all(np.isfinite(pos3)):
        pos3 = np.full(3, cfg.default_reference_position_sigma_m)
    return np.diag(np.concatenate([np.radians(rot3) ** 2, pos3**2]))


def psd_upper_bound(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest-volume-in-its-class PSD matrix ``M`` with ``M ⪰ a`` and ``M ⪰ b`` (both symmetric PSD, same
    shape) sharing their joint eigenbasis: with ``a = L Lᵀ`` and ``L⁻¹ b L⁻ᵀ = V Λ Vᵀ``, ``M = L V max(Λ, 1) Vᵀ Lᵀ``
    (``a`` regularised by 1e-9 of the diagonals). ``M = a`` when ``a = b``; it bounds every convex combination."""
    a = 0.5 * (a + a.T)
    b = 0.5 * (b + b.T)
    reg = 1e-9 * (np.diag(a) + np.diag(b)) + 1e-300
    try:
        L = np.linalg.cholesky(a + np.diag(reg))
    except np.linalg.LinAlgError:
        return a + b
    Li = np.linalg.inv(L)
    lam, V = np.linalg.eigh(0.5 * ((Li @ b @ Li.T) + (Li @ b @ Li.T).T))
    W = L @ V
    out = (W * np.maximum(lam, 1.0)) @ W.T
    return 0.5 * (out + out.T)


def excess_over(cov: np.ndarray, bound: np.ndarray | None) -> np.ndarray:
    """The part of ``cov`` (symmetric PSD) beyond ``bound`` (symmetric PSD, same shape; None: zero): with
    ``bound = L Lᵀ`` and ``L⁻¹ cov L⁻ᵀ = V Λ Vᵀ``, ``L V max(Λ − 1, 0) Vᵀ Lᵀ`` (``bound`` regularised by 1e-9 of
    the diagonals). Zero where ``cov ⪯ bound``, ``cov`` where ``bound`` is zero; ``excess ⪯ cov``, and it follows
    any change of coordinates applied to both (congruence)."""
    c = 0.5 * (cov + cov.T)
    if bound is None:
        return c
    b = 0.5 * (bound + bound.T)
    reg = 1e-9 * (np.diag(b) + np.diag(c)) + 1e-300
    try:
        L = np.linalg.cholesky(b + np.diag(reg))
    except np.linalg.LinAlgError:
        return c
    Li = np.linalg.inv(L)
    X = Li @ c @ Li.T
    lam, V = np.linalg.eigh(0.5 * (X + X.T))
    W = L @ V
    out = (W * np.maximum(lam - 1.0, 0.0)) @ W.T
    return 0.5 * (out + out.T)


def reference_error_covariance(
    A: np.ndarray, blocks: list[np.ndarray], captures: list[str | None], correlation: float | None
) -> np.ndarray:
    """``A Σ Aᵀ`` for the references' joint covariance ``Σ`` (:func:`joint_reference_covariance`), ``A`` (k, 6N)
    the first-order map from their pose errors; ``correlation`` None: the bound over fully correlated and
    independent errors within a capture (:func:`psd_upper_bound`)."""
    if correlation is not None:
        cov = A @ joint_reference_covariance(blocks, captures, correlation) @ A.T
        return 0.5 * (cov + cov.T)
    shared = any(c is not None and captures.count(c) > 1 for c in captures)
    c0 = A @ joint_reference_covariance(blocks, captures, 0.0) @ A.T
    if not shared:
        return 0.5 * (c0 + c0.T)
    c1 = A @ joint_reference_covariance(blocks, captures, 1.0) @ A.T
    return psd_upper_bound(c0, c1)


def joint_reference_covariance(
    blocks: list[np.ndarray], captures: list[str | None], correlation: float
) -> np.ndarray:
    """(6N, 6N) joint covariance of N references' pose errors: ``blocks`` on the diagonal; two references of one
    capture (equal, not None) share ``correlation · L_a L_bᵀ`` (``L``: symmetric square roots), i.e. with
    correlation 1 their errors are one common error scaled by each one's sigma."""
    n = len(blocks)
    out = np.zeros((6 * n, 6 * n))
    roots = []
    for b in blocks:
        lam, V = np.linalg.eigh(0.5 * (b + b.T))
        roots.append((V * np.sqrt(np.clip(lam, 0.0, None))) @ V.T)
    for i in range(n):
        out[6 * i:6 * i + 6, 6 * i:6 * i + 6] = blocks[i]
        for j in range(i + 1, n):
            if correlation > 0 and captures[i] is not None and captures[i] == captures[j]:
                c = correlation * roots[i] @ roots[j].T
                out[6 * i:6 * i + 6, 6 * j:6 * j + 6] = c
                out[6 * j:6 * j + 6, 6 * i:6 * i + 6] = c.T
    return out


def carried_reference_covariance(
    world_from_cam: object, references: list, weights: np.ndarray, cfg: UncertaintyConfig
) -> np.ndarray | None:
    """(6, 6) covariance [ω (rad), v (m)] of the right perturbation of ``world_from_cam`` that the pose errors of
    ``references`` (each with weight ``weights[k]``, its share of the pose's support) carry to a pose estimated
    from structure they fixed (the single-image path): each reference's error ``[d, dc]`` (world axes, about its
    own centre) moves what it sees rigidly, so it moves the query by ``dc + d × (c_query − c_ref)`` and rotates
    it by ``d``; the pose takes the weighted mean, one capture's errors correlated
    (:func:`joint_reference_covariance`). It leaves out the deformation of structure triangulated from two
    references whose relative pose is off (first order, rigid part only). None when no reference is given."""
    w = np.asarray(weights, dtype=np.float64)
    if not len(references) or w.sum() <= 0:
        return None
    w = w / w.sum()
    R = np.asarray(world_from_cam.R)  # type: ignore[attr-defined]
    c_q = np.asarray(world_from_cam.t)  # type: ignore[attr-defined]
    blocks = [reference_pose_block(r, cfg) for r in references]
    M = np.zeros((6, 6 * len(references)))
    for k, ref in enumerate(references):
        c_r = np.asarray(ref.world_from_cam.t)
        lever = c_q - c_r
        Mk = np.eye(6)
        Mk[3:, :3] = -np.array([[0, -lever[2], lever[1]], [lever[2], 0, -lever[0]], [-lever[1], lever[0], 0]])
        T = np.zeros((6, 6))
        T[:3, :3] = R.T
        T[3:, 3:] = R.T
        M[:, 6 * k:6 * k + 6] = w[k] * (T @ Mk)
    return reference_error_covariance(M, blocks, [getattr(r, "capture_id", None) for r in references],
                                      cfg.capture_correlation)
