"""One uncertainty model for the claim gates and the stated accuracy: covariance -> calibrated 68 % radii.

``accuracy.position_m`` of an answer is the radius that holds the true position error with 68 % probability
(as ARCore's horizontal accuracy, but in 3D), ``accuracy.orientation_deg`` the same for the rotation angle. From
a pose covariance ``Σ`` (6×6, tangent order [rotation (rad), translation (m)]) the radius is

    r68 = scale · q68(‖x‖),  x ~ N(0, Σ_block)

where ``q68`` is the 68th percentile of the norm of a zero-mean Gaussian with that 3×3 block (computed from its
eigenvalues on a fixed set of standard normal samples: deterministic, exact up to ~1 %).

Where ``Σ`` comes from (the batch path): the joint bundle adjustment's marginal of the frame, its reprojection
terms scaled by the a-posteriori pixel variance — the RMS residual, floored at ``pixel_sigma_floor_px`` in the
pixels the detector saw (0.2 px; images are resized before extraction, so the floor in original pixels is this
over the backend's ``processing_scale``) — and its VIO factors by their own stated sigmas. The floor only binds
where the matches are better than ~0.2 detector px (Strecha's 0.30 original px against 0.31 px floor); the old
0.5 px floor made Strecha's radii 2.6× its errors.

``scale`` (``position_scale``, ``rotation_scale``, both 2.2) is one factor per quantity for what the covariance
does not model, the same for every scene and backend, fitted on the pooled claimed frames of the dev scenes by
``bench/calib_fit.py`` (on ``bench/calib_dump.py``'s per-frame covariances and true errors; leave-one-scene-out
in ``bench/README.md``). What it stands for, measured there: an error shared by all frames of a batch (the
alignment to the same one or two references: kitti00 batches are offset by 5–13 cm and 0.1–0.6° as a whole,
with 1–2 cm of scatter inside the batch and a marginal σ of 1–3 cm) and ground-truth / reference-pose noise,
neither of which shrinks with the number of observations. It is not exact per scene: a scene whose errors are
pure pixel noise (tum-notexture: ~100 observations with 1.3 px residuals) is over-covered (1.00), one with the
largest batch offsets (kitti00) covered 0.54 / 0.62. Alternatives that did not do better on all scenes at once
(``bench/README.md``): a robust (median) pixel sigma, a correlated-noise term growing with the number of
observations, an angular floor with a depth lever arm.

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
        position_scale: calibration factor of the 68 % position radius.
        rotation_scale: calibration factor of the 68 % rotation radius.
    """

    pixel_sigma_floor_px: float = Field(0.2, gt=0)
    position_scale: float = Field(2.2, gt=0)
    rotation_scale: float = Field(2.2, gt=0)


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
