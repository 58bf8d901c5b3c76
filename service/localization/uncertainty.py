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
``refinement.ba_sigma_inlier_px``; floored at ``pixel_sigma_floor_px`` in the pixels the detector saw (0.1 px;
images are resized before extraction, so the floor in original pixels is this over the backend's
``processing_scale``) — and its VIO factors by their own stated sigmas. The floor hardly binds on the dev scenes
(Strecha's matches are at ~0.2 detector px); the old 0.5 px floor made Strecha's radii 2.6× its errors.

``scale`` (``position_scale`` 3.0, ``rotation_scale`` 2.4) is one factor per quantity for what the covariance does
not model, the same for every scene and backend, fitted on the pooled claimed frames of the dev scenes by
``bench/calib_fit.py`` (on ``bench/calib_dump.py``'s per-frame covariances and true errors; leave-one-scene-out in
``bench/README.md``, "Redundancy of the reprojection terms"), for the default with ``refinement.ba_tracks``. What
it stands for, measured there: an error shared by all frames of a batch, 5-10x its covariance on KITTI (batches
off by 4-13 cm and 0.2-0.34° of yaw as a whole, with 1-2 cm of scatter inside the batch) whose yaw flips sign
between the batches on either side of one reference (consistent with the ground truth's heading varying along
the drive, not with an error of the reference's own pose) and which does not shrink with the number of
observations. It is not exact per scene: tum-notexture, whose queries are ~10 cm from their references and whose
errors follow the covariance (needed factor 1.3 / 1.6 against 2.0-3.5 elsewhere), is over-covered (1.00) with
radii 1.5x / 1.35x the 68th percentile of its errors; kitti00 is covered 0.72 / 0.62, kitti02-street 0.63 /
0.67. No additive term tried (the references' own pose errors through the alignment, an additive keypoint noise,
a lower VIO floor) separates the two: ``calib_fit.py --additive``; a reference-pose term would, with sigmas that are
each dataset's truth quality (``calib_fit.py --reference-sigma``: kitti 0.07-0.1 deg and 3-5 cm, Strecha
0.01-0.02 deg and 1-5 mm, tum-notexture 0), which no batch can observe.

The a-posteriori pixel sigma divides the residuals' sum of squares by their redundancy, which counts only the share
of the pose parameters that the reprojections determine (``vio_aware_redundancy``): charging them every pose
parameter, as before, inflated the sigma of batches carried by their VIO (few matches): tum-notexture's was
1.9-3.1x its uncorrected median-based sigma (1.3-1.5x elsewhere), its radii 1.8x / 1.4x its errors.

The VIO factors enter with their stated sigmas times a-posteriori variance factors (``vio_variance_factor``,
rotation and translation; never below 1, kept at 1 where the reprojections do not check the VIO): kitti00 q00,
whose VIO contradicts its matches (translation factor 19.5), states 2x wider radii, and the frames 33-35 cm off
that had stated 7-11 cm are refused as too uncertain.

The same model serves the gates: a batch alignment or a frame is claimed only when, under this calibrated
model, the probability that its error exceeds what counts as a wrong pose (``GateConfig.wrong_position_m`` /
``wrong_rotation_deg``, the precision definition: 0.5 m / 5°) is below ``GateConfig.max_wrong_probability`` —
i.e. its ``1 − max_wrong_probability`` radius is within those limits. What the gate rejects and what the answer
states come from one covariance and one calibration.
"""

from __future__ import annotations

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
            ``processing_scale``). The bundle adjustment's a-posteriori sigma is used when larger.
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
        position_scale: calibration factor of the 68 % position radius.
        rotation_scale: calibration factor of the 68 % rotation radius.
    """

    pixel_sigma_floor_px: float = Field(0.1, gt=0)
    robust_pixel_sigma: bool = True
    vio_aware_redundancy: bool = True
    vio_variance_factor: bool = True
    position_scale: float = Field(3.0, gt=0)
    rotation_scale: float = Field(2.4, gt=0)


def radius(cov3: np.ndarray, p: float = 0.68) -> float:
    """``p``-quantile of ‖x‖ for x ~ N(0, cov3), cov3 (3, 3) symmetric PSD (NaN if not finite)."""
    c = np.asarray(cov3, dtype=np.float64)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        return float("nan")
    lam = np.clip(np.linalg.eigvalsh(0.5 * (c + c.T)), 0.0, None)
    return float(np.sqrt(np.quantile(_Z2 @ lam, p)))


def accuracy_radii(
    cov6: np.ndarray | None, cfg: UncertaintyConfig, p: float = 0.68
) -> tuple[float | None, float | None]:
    """(position radius in metres, orientation radius in degrees) holding the error with probability ``p``
    (0.68: the stated accuracy) of a (6, 6) pose covariance [rotation (rad), translation (m)], calibrated;
    (None, None) when unknown or not finite."""
    if cov6 is None:
        return None, None
    c = np.asarray(cov6, dtype=np.float64)
    if c.shape != (6, 6) or not np.all(np.isfinite(c)):
        return None, None
    pos = cfg.position_scale * radius(c[3:, 3:], p)
    rot = cfg.rotation_scale * float(np.degrees(radius(c[:3, :3], p)))
    if not (np.isfinite(pos) and np.isfinite(rot)):
        return None, None
    return pos, rot
