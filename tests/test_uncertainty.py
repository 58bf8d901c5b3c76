"""The stated-accuracy model: covariance -> 68 % radii, and the bundle adjustment's pixel-sigma knobs behind it.

The calibration itself (``UncertaintyConfig`` defaults vs the true errors of the dev scenes) is checked by
``tests/test_real_scenes.py::test_stated_accuracy_is_a_calibrated_68_percent_radius``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2
from test_pnp_structure import _initial_alignment, batch_problem

from service.localization.geometry import rotvec_to_matrix
from service.localization.structure import Observations, bundle_adjust_batch
from service.localization.uncertainty import UncertaintyConfig, accuracy_radii, radius


@pytest.mark.parametrize("p", [0.5, 0.68, 0.95, 0.99])
def test_radius_of_an_isotropic_gaussian_is_the_chi_quantile(p: float) -> None:
    sigma = 0.03
    r = radius(np.eye(3) * sigma**2, p)
    exact = sigma * np.sqrt(chi2.ppf(p, 3))
    assert r == pytest.approx(exact, rel=0.02), (r, exact)


def test_radius_of_an_anisotropic_gaussian_matches_sampling() -> None:
    R = rotvec_to_matrix([0.3, -0.5, 0.8])
    cov = R @ np.diag([0.05**2, 0.01**2, 0.002**2]) @ R.T
    x = np.random.default_rng(5).multivariate_normal(np.zeros(3), cov, 200_000)
    r = radius(cov)
    assert np.mean(np.linalg.norm(x, axis=1) <= r) == pytest.approx(0.68, abs=0.01)
    # a degenerate direction is fine, a non-finite covariance is not
    assert radius(np.diag([1e-4, 0.0, 0.0])) == pytest.approx(0.01 * np.sqrt(chi2.ppf(0.68, 1)), rel=0.02)
    assert np.isnan(radius(np.full((3, 3), np.nan)))


def test_accuracy_radii_apply_the_calibration_factors() -> None:
    cov = np.diag([np.radians(0.1) ** 2] * 3 + [0.02**2] * 3)
    one = UncertaintyConfig(position_scale=1.0, rotation_scale=1.0)
    pos1, rot1 = accuracy_radii(cov, one)
    assert pos1 == pytest.approx(0.02 * np.sqrt(chi2.ppf(0.68, 3)), rel=0.02)
    assert rot1 == pytest.approx(0.1 * np.sqrt(chi2.ppf(0.68, 3)), rel=0.02)
    pos, rot = accuracy_radii(cov, UncertaintyConfig(position_scale=2.2, rotation_scale=3.0))
    assert pos == pytest.approx(2.2 * pos1) and rot == pytest.approx(3.0 * rot1)
    # the gates' radius (99 %) is wider than the stated one
    pos99, rot99 = accuracy_radii(cov, one, 0.99)
    assert pos99 > 1.5 * pos1 and rot99 > 1.5 * rot1
    assert accuracy_radii(None, one) == (None, None)
    assert accuracy_radii(np.full((6, 6), np.inf), one) == (None, None)
    assert accuracy_radii(np.eye(3), one) == (None, None)


def _noisy_single_frame(rng: np.random.Generator, noise: np.ndarray) -> dict:
    """Frame 0 of the synthetic batch with pixel noise ``noise`` (Q, 2) added to its query observations."""
    pb = batch_problem(rng, depth_noise=0.01, depth_bias=0.0)
    q = pb["q_obs"]
    sel = q.view == 0
    q0 = q.subset(sel)
    q0 = Observations(q0.point, q0.view, q0.uv + noise[: len(q0.point)])
    W0 = _initial_alignment(pb)
    return {"args": ([W0 @ pb["dfc"][0]], W0.transform(pb["X_dev_noisy"]), q0, pb["cams"][:1], pb["r_obs"],
                     pb["ref_cfw"], pb["ref_cams"], [], np.zeros((0, 6)))}


def test_a_posteriori_pixel_sigma_rms_and_robust() -> None:
    rng = np.random.default_rng(11)
    gauss = rng.normal(0, 0.8, (150, 2))
    pb = _noisy_single_frame(rng, gauss)
    rms = bundle_adjust_batch(*pb["args"], huber_px=3.0, pixel_sigma_floor_px=1e-6)
    rob = bundle_adjust_batch(*pb["args"], huber_px=3.0, pixel_sigma_floor_px=1e-6, robust_pixel_sigma=True)
    # Gaussian pixels: both estimates find the noise (only the query observations are noisy: ~half of it)
    assert 0.3 < rms.pixel_sigma_px < 1.0 and rob.pixel_sigma_px == pytest.approx(rms.pixel_sigma_px, rel=0.2)
    # the floor and the scale act on the sigma, the covariance follows it squared (no VIO factor here)
    big = bundle_adjust_batch(*pb["args"], huber_px=3.0, pixel_sigma_floor_px=5.0)
    assert big.pixel_sigma_px == pytest.approx(5.0)
    scaled = bundle_adjust_batch(*pb["args"], huber_px=3.0, pixel_sigma_floor_px=1e-6, pixel_sigma_scale=2.0)
    assert scaled.pixel_sigma_px == pytest.approx(2.0 * rms.pixel_sigma_px)
    assert np.allclose(scaled.covariances[0], 4.0 * rms.covariances[0], rtol=1e-6, atol=0)
    # a heavy tail (a tenth of the matches 2.5 px off) inflates the RMS, not the median-based sigma
    tail = gauss.copy()
    tail[::10] += 2.5
    pt = _noisy_single_frame(np.random.default_rng(11), tail)
    rms_t = bundle_adjust_batch(*pt["args"], huber_px=3.0, pixel_sigma_floor_px=1e-6)
    rob_t = bundle_adjust_batch(*pt["args"], huber_px=3.0, pixel_sigma_floor_px=1e-6, robust_pixel_sigma=True)
    assert rms_t.pixel_sigma_px > 1.2 * rob_t.pixel_sigma_px, (rms_t.pixel_sigma_px, rob_t.pixel_sigma_px)
