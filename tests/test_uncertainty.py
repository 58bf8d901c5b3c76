"""The stated-accuracy model: covariance -> 68 % radii, and the bundle adjustment's pixel-sigma knobs behind it.

The calibration itself (``UncertaintyConfig`` defaults vs the true errors of the dev scenes) is checked by
``tests/test_real_scenes.py::test_stated_accuracy_is_a_calibrated_68_percent_radius``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2
from test_pnp_structure import PINHOLE, REFS, _initial_alignment, batch_problem

from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.batch.structure import Observations, bundle_adjust_batch
from service.localization.camera import project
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


def _observe(
    rng: np.random.Generator, wfc: list[Rigid3], Xw: np.ndarray, point: np.ndarray, view: np.ndarray, sigma_px: float
) -> tuple[Observations, Observations]:
    """Query observations of ``Xw[point[i]]`` in frame ``view[i]`` (``wfc``: world_from_cam per frame) and one
    reference (``REFS[0]``) seeing every point, all through ``PINHOLE`` with Gaussian noise ``sigma_px`` per axis."""
    q_uv = np.zeros((len(point), 2))
    for f in np.unique(view):
        sel = view == f
        uv, front = project(PINHOLE, wfc[int(f)].inverse().transform(Xw[point[sel]]))
        assert front.all()
        q_uv[sel] = uv
    r_uv, front = project(PINHOLE, REFS[0].transform(Xw))
    assert front.all()
    P = len(Xw)
    return (Observations(point, view, q_uv + rng.normal(0, sigma_px, q_uv.shape)),
            Observations(np.arange(P), np.zeros(P, dtype=np.int64), r_uv + rng.normal(0, sigma_px, (P, 2))))


def _few_matches_strong_vio(rng: np.random.Generator, sigma_px: float) -> tuple:
    """10 query frames with exact VIO (tight stated sigmas) and few matches, as in a texture-poor room: each of
    30 points seen by two consecutive query frames and one reference, every observation with Gaussian pixel
    noise ``sigma_px`` per axis. Returns ``bundle_adjust_batch``'s positional arguments."""
    F, P = 10, 30
    wfc = [Rigid3(rotvec_to_matrix([0.0, np.radians(1.0 * f - 5.0), 0.0]), [0.05 * f - 0.25, 0.0, 0.0])
           for f in range(F)]
    z = rng.uniform(1.5, 3.0, P)
    Xw = np.stack([rng.uniform(-0.3, 0.3, P) * z, rng.uniform(-0.3, 0.3, P) * z, z], axis=1)
    first = np.arange(P) % (F - 1)
    q_obs, r_obs = _observe(rng, wfc, Xw, np.repeat(np.arange(P), 2), np.stack([first, first + 1], 1).ravel(),
                            sigma_px)
    meas = [wfc[f].inverse() @ wfc[f + 1] for f in range(F - 1)]
    sig = np.array([[np.radians(0.01)] * 3 + [1e-4] * 3] * (F - 1))
    return (wfc, Xw, q_obs, [PINHOLE] * F, r_obs, [REFS[0]], [PINHOLE], meas, sig)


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


def _rich_matches_noisy_vio(rng: np.random.Generator, vio_noise_factor: float) -> tuple[tuple, list[Rigid3]]:
    """10 query frames driving 0.4 m per step past 120 points 3-6 m away (each seen by every frame and one
    reference, 0.5 px noise): the reprojections determine every pose far better than the VIO. The VIO relative
    poses carry ``vio_noise_factor`` times the noise their stated sigmas (0.1° / 1 % of the step per axis) say.
    Returns ``bundle_adjust_batch``'s positional arguments (initialised at the truth) and the true poses."""
    F, P = 10, 120
    wfc = [Rigid3(rotvec_to_matrix([0.0, np.radians(0.5 * f - 2.5), 0.0]), [0.4 * f - 1.8, 0.0, 0.0])
           for f in range(F)]
    z = rng.uniform(3.0, 6.0, P)
    Xw = np.stack([rng.uniform(-0.35, 0.35, P) * z, rng.uniform(-0.3, 0.3, P) * z, z], axis=1)
    q_obs, r_obs = _observe(rng, wfc, Xw, np.tile(np.arange(P), F), np.repeat(np.arange(F), P), 0.5)
    sig = np.array([[np.radians(0.1)] * 3 + [0.01 * 0.4] * 3] * (F - 1))
    meas = []
    for f in range(F - 1):
        rel = wfc[f].inverse() @ wfc[f + 1]
        noise = rng.normal(0, 1, 6) * sig[f] * vio_noise_factor
        meas.append(Rigid3(rel.R @ rotvec_to_matrix(noise[:3]), rel.t + noise[3:]))
    return (wfc, Xw, q_obs, [PINHOLE] * F, r_obs, [REFS[0]], [PINHOLE], meas, sig), wfc


def test_vio_variance_factors_find_vio_noisier_than_stated() -> None:
    # A client's VIO may be noisier than the sigmas it states (on KITTI the simulated VIO rides on a ground truth
    # with ~0.1° of jitter per frame): where the reprojections determine the poses, the VIO residuals show it,
    # and their variance factors (variance component estimation, never below 1) widen the VIO terms.
    found: dict[float, list[tuple[float, float]]] = {1.0: [], 3.0: []}
    for factor in found:
        for seed in range(4):
            args, _ = _rich_matches_noisy_vio(np.random.default_rng(300 + seed), factor)
            res = bundle_adjust_batch(*args, huber_px=3.0, pixel_sigma_floor_px=1e-6, vio_variance_factor=True)
            found[factor].append(res.vio_variance_factors)
            off = bundle_adjust_batch(*args, huber_px=3.0, pixel_sigma_floor_px=1e-6)
            assert off.vio_variance_factors == (1.0, 1.0)
            # same solution, the covariance differs only through the VIO terms
            assert np.allclose(res.world_from_cams[3].t, off.world_from_cams[3].t)
    honest = np.array(found[1.0])
    noisy = np.array(found[3.0])
    assert np.all(honest >= 1.0) and np.median(honest, axis=0).max() < 2.0, honest
    # variance factors of a VIO 3x noisier than stated: ~9 (rotation and translation each)
    assert np.all(np.median(noisy, axis=0) > 4.0) and np.all(np.median(noisy, axis=0) < 16.0), noisy


def test_vio_variance_factors_make_the_covariance_cover_errors_of_a_noisy_vio() -> None:
    # Position NEES (e' C⁻¹ e, 3 for a covariance that tells the truth) of every frame over seeds: a VIO 3x
    # noisier than stated pulls the poses off by more than the covariance says; its variance factors widen
    # the VIO terms of the covariance and bring the NEES most of the way back. An honest VIO is left alone.
    def nees(factor: float, estimate: bool) -> float:
        vals = []
        for seed in range(4):
            args, wfc = _rich_matches_noisy_vio(np.random.default_rng(300 + seed), factor)
            res = bundle_adjust_batch(*args, huber_px=3.0, pixel_sigma_floor_px=1e-6, vio_variance_factor=estimate)
            for f, T in enumerate(wfc):
                e = res.world_from_cams[f].t - T.t
                vals.append(float(e @ np.linalg.solve(res.covariances[f][3:, 3:], e)))
        return float(np.mean(vals))

    on, off = nees(3.0, True), nees(3.0, False)
    assert off > 10.0 and on < 0.65 * off, (on, off)
    assert nees(1.0, True) == pytest.approx(nees(1.0, False), rel=0.1)


def test_vio_variance_factors_stay_1_where_the_reprojections_do_not_check_the_vio() -> None:
    # Few matches, tight VIO (a texture-poor room): the VIO residuals have (almost) no redundancy, so no
    # estimate of their variance exists; however far off the VIO is, its stated sigmas are kept.
    rng = np.random.default_rng(21)
    args = list(_few_matches_strong_vio(rng, 0.5))
    args[7] = [Rigid3(m.R @ rotvec_to_matrix(rng.normal(0, np.radians(0.05), 3)), m.t + rng.normal(0, 1e-3, 3))
               for m in args[7]]
    on = bundle_adjust_batch(*args, huber_px=5.0, pixel_sigma_floor_px=1e-6, vio_variance_factor=True)
    off = bundle_adjust_batch(*args, huber_px=5.0, pixel_sigma_floor_px=1e-6)
    assert on.vio_variance_factors == (1.0, 1.0)
    assert all(np.allclose(a, b) for a, b in zip(on.covariances, off.covariances, strict=True))
    # the cap bounds them where they are estimated
    rich, _ = _rich_matches_noisy_vio(np.random.default_rng(300), 3.0)
    capped = bundle_adjust_batch(*rich, huber_px=3.0, pixel_sigma_floor_px=1e-6, vio_variance_factor=True,
                                 max_vio_variance_factor=2.0)
    assert capped.vio_variance_factors == (2.0, 2.0)


def test_vio_variance_factors_on_a_two_frame_batch_keep_every_covariance() -> None:
    # One VIO factor (3 residuals per group): whatever its redundancy, the estimate must not cost the frames
    # their covariances (a singular or unchecked group keeps factor 1).
    args, _ = _rich_matches_noisy_vio(np.random.default_rng(7), 3.0)
    wfc, Xw, q_obs, cams, r_obs, refs, ref_cams, meas, sig = args
    keep = q_obs.view < 2
    q2 = Observations(q_obs.point[keep], q_obs.view[keep], q_obs.uv[keep])
    res = bundle_adjust_batch(wfc[:2], Xw, q2, cams[:2], r_obs, refs, ref_cams, meas[:1], sig[:1], huber_px=3.0,
                              pixel_sigma_floor_px=1e-6, vio_variance_factor=True)
    assert all(c is not None and np.all(np.isfinite(c)) for c in res.covariances)
    assert all(1.0 <= k <= 25.0 for k in res.vio_variance_factors)
