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

``scale`` (``position_scale`` 2.8, ``rotation_scale`` 2.4) is one factor per quantity for what the covariance does
not model, the same for every scene and backend, fitted on the pooled claimed frames of the dev scenes by
``bench/calib_fit.py`` (on ``bench/calib_dump.py``'s per-frame covariances and true errors; leave-one-scene-out in
``bench/README.md``, "Refit after the finer poses"), for the default with ``refinement.ba_tracks``. What it stands
for, measured there: an error shared by all frames of a batch (the alignment to the same one or two references:
kitti00 batches are offset by 5–13 cm and 0.1–0.6° as a whole, with 1–2 cm of scatter inside the batch) and
ground-truth / reference-pose noise, neither of which shrinks with the number of observations. It is not exact per
scene: a scene whose errors are pure pixel noise (tum-notexture: few observations with large residuals) is over-
covered (1.00) with radii 1.8× / 1.5× the 68th percentile of its errors, kitti00 is covered 0.56 / 0.57,
kitti02-street 0.60 / 0.69. The rotation factor sits below its middle (2.05–3.28) because at 2.8 a texture-poor
batch (tum-notexture q02, claimed at 2.6) fails the gates once the references' own pose errors are added. With the
RMS sigma no floor and factor met every per-scene target after the finer poses of ``85f574d`` (kitti00 needed ≥
2.28, strecha-herzjesus < 2.13); with the median-based sigma the feasible ranges overlap (position 2.60–3.10,
rotation 2.05–3.28). Alternatives that did not do better (``bench/README.md``): a correlated-noise term growing
with the number of observations, an angular floor with a depth lever arm.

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
        position_scale: calibration factor of the 68 % position radius.
        rotation_scale: calibration factor of the 68 % rotation radius.
    """

    pixel_sigma_floor_px: float = Field(0.1, gt=0)
    robust_pixel_sigma: bool = True
    position_scale: float = Field(2.8, gt=0)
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
