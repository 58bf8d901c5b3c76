"""The stated-accuracy model: covariance -> 68 % radii, and the bundle adjustment's pixel-sigma knobs behind it.

The calibration itself (``UncertaintyConfig`` defaults vs the true errors of the dev scenes) is checked by
``tests/test_real_scenes.py::test_stated_accuracy_is_a_calibrated_68_percent_radius``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2
from test_pnp_structure import PINHOLE, REFS, _initial_alignment, batch_problem

from service.localization.camera import project
from service.localization.geometry import Rigid3, rotvec_to_matrix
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


def _few_matches_strong_vio(rng: np.random.Generator, sigma_px: float) -> tuple:
    """10 query frames with exact VIO (tight stated sigmas) and few matches, as in a texture-poor room: each of
    30 points seen by two consecutive query frames and one reference, every observation with Gaussian pixel
    noise ``sigma_px`` per axis. Returns ``bundle_adjust_batch``'s positional arguments."""
    F, P = 10, 30
    cam = PINHOLE
    wfc = [Rigid3(rotvec_to_matrix([0.0, np.radians(1.0 * f - 5.0), 0.0]), [0.05 * f - 0.25, 0.0, 0.0])
           for f in range(F)]
    ref = REFS[0]
    z = rng.uniform(1.5, 3.0, P)
    Xw = np.stack([rng.uniform(-0.3, 0.3, P) * z, rng.uniform(-0.3, 0.3, P) * z, z], axis=1)
    q_point, q_view, q_uv = [], [], []
    for p in range(P):
        for f in (p % (F - 1), p % (F - 1) + 1):
            uv, front = project(cam, wfc[f].inverse().transform(Xw[p : p + 1]))
            assert front.all()
            q_point.append(p)
            q_view.append(f)
            q_uv.append(uv[0] + rng.normal(0, sigma_px, 2))
    r_uv, front = project(cam, ref.transform(Xw))
    assert front.all()
    q_obs = Observations(np.array(q_point), np.array(q_view), np.array(q_uv))
    r_obs = Observations(np.arange(P), np.zeros(P, dtype=np.int64), r_uv + rng.normal(0, sigma_px, (P, 2)))
    meas = [wfc[f].inverse() @ wfc[f + 1] for f in range(F - 1)]
    sig = np.array([[np.radians(0.01)] * 3 + [1e-4] * 3] * (F - 1))
    return (wfc, Xw, q_obs, [cam] * F, r_obs, [ref], [cam], meas, sig)


def test_pixel_sigma_counts_only_the_pose_share_the_reprojections_determine() -> None:
    # With the VIO carrying the poses, the reprojections determine the points and hardly any pose parameter:
    # charging them all 6 F pose parameters (the old rule) over-states the pixel sigma of a batch with few
    # matches (there: tum-notexture's sigma 1.9-3.1x its median residual); the redundancy that counts only the
    # reprojections' share of the poses finds the noise that is there.
    true_px = 0.8
    ests, olds = [], []
    for seed in range(6):
        args = _few_matches_strong_vio(np.random.default_rng(100 + seed), true_px)
        new = bundle_adjust_batch(*args, huber_px=5.0, pixel_sigma_floor_px=1e-6)
        old = bundle_adjust_batch(*args, huber_px=5.0, pixel_sigma_floor_px=1e-6, vio_aware_redundancy=False)
        ests.append(new.pixel_sigma_px)
        olds.append(old.pixel_sigma_px)
    assert np.median(ests) == pytest.approx(true_px, rel=0.15), ests
    assert np.median(olds) > 1.3 * true_px, olds
    # without VIO factors (one frame) the two rules are the same
    pb = _noisy_single_frame(np.random.default_rng(11), np.random.default_rng(12).normal(0, 0.8, (150, 2)))
    a = bundle_adjust_batch(*pb["args"], huber_px=3.0, pixel_sigma_floor_px=1e-6)
    b = bundle_adjust_batch(*pb["args"], huber_px=3.0, pixel_sigma_floor_px=1e-6, vio_aware_redundancy=False)
    assert a.pixel_sigma_px == pytest.approx(b.pixel_sigma_px)
