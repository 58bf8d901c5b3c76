"""One uncertainty model for the claim gates and the stated accuracy: covariance -> calibrated 68 % radii.

``accuracy.position_m`` of an answer is the radius that holds the true position error with 68 % probability
(as ARCore's horizontal accuracy, but in 3D), ``accuracy.orientation_deg`` the same for the rotation angle. From
a pose covariance ``Σ`` (6×6, tangent order [rotation (rad), translation (m)]) the radius is

    r68 = scale · q68(‖x‖),  x ~ N(0, Σ_block)

where ``q68`` is the 68th percentile of the norm of a zero-mean Gaussian with that 3×3 block (computed from its
eigenvalues on a fixed set of standard normal samples: deterministic, exact up to ~1 %), and ``scale`` is one
calibration factor per quantity (:class:`UncertaintyConfig`) for what the covariance does not model: keypoint
noise that is correlated across a batch (the same references and triangulated points serve every frame),
reference-pose and intrinsics error. The factors were fitted on the pooled claimed frames of the dev scenes
(``bench/accuracy.py``; see ``bench/README.md``) and are the same for every scene and backend.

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

    pixel_sigma_floor_px: float = Field(0.5, gt=0)
    position_scale: float = Field(1.8, gt=0)
    rotation_scale: float = Field(1.8, gt=0)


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
