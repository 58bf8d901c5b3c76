"""Batch alignment (generalized PnP), its covariance (validated by Monte Carlo) and the joint bundle adjustment."""

from __future__ import annotations

import numpy as np
import pytest

from service.localization.camera import Camera, project
from service.localization.geometry import Rigid3, matrix_to_rotvec, pose_errors, rotvec_to_matrix
from service.localization.pnp import (
    Correspondences,
    PnPConfig,
    alignment_covariance,
    build_correspondences,
    estimate_alignment,
    refine_alignment,
    reprojection_residuals,
)
from service.localization.refinement import cam_covariance_from_device
from service.localization.structure import Observations, bundle_adjust_batch

W, H = 640, 480
PINHOLE = Camera("PINHOLE", W, H, (500.0, 500.0, 319.5, 239.5))
OPENCV = Camera("OPENCV", W, H, (505.0, 498.0, 321.0, 241.0, -0.1, 0.02, 0.0008, -0.0005))

# world_from_device: a large rotation and a device origin far from the scene, so that a covariance expressed
# in the wrong frame (left instead of right perturbation) or with mixed-up blocks cannot pass for the right one
W_TRUE = Rigid3(rotvec_to_matrix([0.9, -1.4, 0.6]), [40.0, -25.0, 8.0])
REFS = [  # cam_from_world of three references (the middle one unused by some tests)
    Rigid3(rotvec_to_matrix([0.05, 0.2, 0.0]), [0.5, 0.1, 0.0]),
    Rigid3(rotvec_to_matrix([0.0, -0.6, 0.1]), [3.0, 0.0, 2.0]),
    Rigid3(rotvec_to_matrix([-0.05, -0.15, 0.02]), [-1.2, 0.0, 0.4]),
]
REF_CAMS = [PINHOLE, PINHOLE, OPENCV]


def world_points_in_view(cfw: Rigid3, n: int, rng: np.random.Generator) -> np.ndarray:
    z = rng.uniform(5.0, 14.0, n)
    Xc = np.stack([rng.uniform(-0.5, 0.5, n) * z, rng.uniform(-0.38, 0.38, n) * z, z], axis=1)
    return cfw.inverse().transform(Xc)


def make_correspondences(
    rng: np.random.Generator,
    refs=(0, 2),
    n_per_ref: int = 60,
    noise_px: float = 1.0,
    outlier_frac: float = 0.0,
    frames: int = 3,
) -> tuple[Correspondences, np.ndarray]:
    """Correspondences of device-frame points (exact) to reference pixels (noisy), and the true inlier mask."""
    pts, uvs, ridx = [], [], []
    for r in refs:
        Xw = world_points_in_view(REFS[r], n_per_ref, rng)
        uv, front = project(REF_CAMS[r], REFS[r].transform(Xw))
        assert front.all()
        pts.append(W_TRUE.inverse().transform(Xw))
        uvs.append(uv)
        ridx.append(np.full(n_per_ref, r))
    uv = np.concatenate(uvs)
    clean = uv.copy()
    uv = uv + rng.normal(0, noise_px, uv.shape)
    m = len(uv)
    inlier = np.ones(m, bool)
    for k in rng.choice(m, int(round(outlier_frac * m)), replace=False):
        while np.linalg.norm(uv[k] - clean[k]) < 20:
            uv[k] = rng.uniform([0, 0], [W, H])
        inlier[k] = False
    corr = Correspondences(
        np.concatenate(pts), uv, np.concatenate(ridx), rng.integers(0, frames, m), np.arange(m, dtype=np.int64)
    )
    return corr, inlier


def right_error(est: Rigid3, truth: Rigid3) -> np.ndarray:
    """ξ = [ω, v] with est = truth ∘ (R(ω), v): the perturbation ``alignment_covariance`` describes."""
    d = truth.inverse() @ est
    return np.concatenate([matrix_to_rotvec(d.R), d.t])


def left_error(est: Rigid3, truth: Rigid3) -> np.ndarray:
    d = est @ truth.inverse()
    return np.concatenate([matrix_to_rotvec(d.R), d.t])


# ------------------------------------------------------------------------------------------ estimate_alignment


def test_estimate_alignment_with_outliers() -> None:
    rng = np.random.default_rng(0)
    corr, inlier = make_correspondences(rng, n_per_ref=80, outlier_frac=0.3)
    est = estimate_alignment(corr, REFS, REF_CAMS, PnPConfig())
    assert est is not None
    # the device origin is ~50 m from the scene: judge the alignment by where it puts the scene points
    dr = pose_errors(est.world_from_device.inverse(), W_TRUE.inverse())[1]
    shift = np.linalg.norm(
        est.world_from_device.transform(corr.points_device) - W_TRUE.transform(corr.points_device), axis=1
    )
    assert shift.max() < 0.03 and dr < 0.2, (shift.max(), dr)
    assert not est.inlier_mask[~inlier].any()
    assert est.inlier_mask[inlier].mean() > 0.95  # 1 px noise, 3 px threshold
    assert est.num_inliers == int(est.inlier_mask.sum())
    # inliers are defined by our own pixel residuals under the returned alignment
    e = np.linalg.norm(reprojection_residuals(est.world_from_device, corr, REFS, REF_CAMS), axis=1)
    assert np.array_equal(est.inlier_mask, e <= 3.0)
    assert 1.2 < est.residual_rms_px < 1.6  # ~ sqrt(2) px for 1 px per axis
    C = est.covariance
    assert C is not None and C.shape == (6, 6)
    assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert est.correspondences is corr


def test_estimate_alignment_too_few() -> None:
    rng = np.random.default_rng(1)
    corr, _ = make_correspondences(rng, n_per_ref=10)
    assert estimate_alignment(corr, REFS, REF_CAMS, PnPConfig(min_inliers=25)) is None  # 20 correspondences
    assert estimate_alignment(corr, REFS, REF_CAMS, PnPConfig(min_inliers=8)) is not None
    assert estimate_alignment(corr.subset(np.arange(5)), REFS, REF_CAMS, PnPConfig(min_inliers=4)) is None
    # garbage: no alignment passes min_inliers
    bad, _ = make_correspondences(rng, n_per_ref=40, outlier_frac=1.0)
    assert estimate_alignment(bad, REFS, REF_CAMS, PnPConfig()) is None


def test_estimate_alignment_reproducible() -> None:
    rng = np.random.default_rng(2)
    corr, _ = make_correspondences(rng, outlier_frac=0.4)
    a = estimate_alignment(corr, REFS, REF_CAMS, PnPConfig(seed=5))
    b = estimate_alignment(corr, REFS, REF_CAMS, PnPConfig(seed=5))
    assert a is not None and b is not None
    assert np.array_equal(a.world_from_device.matrix(), b.world_from_device.matrix())
    assert np.array_equal(a.inlier_mask, b.inlier_mask)


def test_refine_alignment_from_a_perturbed_start() -> None:
    rng = np.random.default_rng(3)
    corr, inlier = make_correspondences(rng, outlier_frac=0.2, noise_px=0.5)
    start = W_TRUE @ Rigid3(rotvec_to_matrix([0.001, -0.001, 0.0005]), [0.02, -0.01, 0.01])
    est = refine_alignment(start, corr, REFS, REF_CAMS, PnPConfig())
    assert est is not None
    dt, dr = pose_errors(est.world_from_device.inverse(), W_TRUE.inverse())
    assert dt < 0.02 and dr < 0.05, (dt, dr)
    assert not est.inlier_mask[~inlier].any() and est.inlier_mask[inlier].all()


def test_build_correspondences_links_triangulated_keypoints_to_reference_pixels() -> None:
    tri_kp = np.array([4, 7, 9])
    tri_pts = np.array([[0.0, 0, 1], [0, 0, 2], [0, 0, 3]])
    ref_kps0 = np.array([[10.0, 10], [20, 20], [30, 30]])
    ref_kps1 = np.array([[1.0, 1], [2, 2]])
    m0 = np.array([[7, 2], [5, 0], [4, 1]])  # query kp 5 is not triangulated
    m1 = np.array([[9, 0]])
    c = build_correspondences(2, tri_kp, tri_pts, [(0, m0, ref_kps0), (3, m1, ref_kps1)])
    assert len(c) == 3
    assert c.kp_idx.tolist() == [7, 4, 9]
    assert c.ref_idx.tolist() == [0, 0, 3] and c.frame_idx.tolist() == [2, 2, 2]
    assert np.allclose(c.points_device[:, 2], [2, 1, 3])
    assert np.allclose(c.points2D, [[30, 30], [20, 20], [1, 1]])
    empty = build_correspondences(0, tri_kp, tri_pts, [(0, np.array([[1, 0]]), ref_kps0)])
    assert len(empty) == 0 and empty.points_device.shape == (0, 3)


# ------------------------------------------------------------------------------------------ covariance


def test_alignment_covariance_scales_with_noise() -> None:
    rng = np.random.default_rng(4)
    corr, _ = make_correspondences(rng, noise_px=0.0)
    assert alignment_covariance(W_TRUE, corr, REFS, REF_CAMS)[0] is not None
    c1, _ = make_correspondences(np.random.default_rng(5), noise_px=1.0)
    c2, _ = make_correspondences(np.random.default_rng(5), noise_px=2.0)
    C1, rms1 = alignment_covariance(W_TRUE, c1, REFS, REF_CAMS)
    C2, rms2 = alignment_covariance(W_TRUE, c2, REFS, REF_CAMS)
    assert abs(rms2 / rms1 - 2.0) < 1e-6  # same points, noise doubled
    assert np.allclose(C2, 4.0 * C1, rtol=1e-4)
    assert alignment_covariance(W_TRUE, corr.subset(np.arange(3)), REFS, REF_CAMS)[0] is None


TRIALS = 200


@pytest.fixture(scope="module")
def monte_carlo() -> dict:
    """200 noisy trials (1 px per axis on the references' pixels, fixed geometry) of both estimators.

    ``estimate_alignment``: pycolmap's LO-RANSAC + its (Cauchy, 1 px) refinement, then our covariance;
    ``refine_alignment``: our Huber (1 px) Gauss-Newton from the truth, then our covariance.
    """
    rng = np.random.default_rng(42)
    base, _ = make_correspondences(rng, n_per_ref=50, noise_px=0.0)
    clean = base.points2D.copy()
    out: dict = {k: {"right": [], "left": [], "covs": []} for k in ("estimate", "refine")}
    cfg = PnPConfig(max_error_px=4.0)  # no point within 4 sigma is ever an outlier
    for _ in range(TRIALS):
        noisy = clean + rng.normal(0, 1.0, clean.shape)
        corr = Correspondences(base.points_device, noisy, base.ref_idx, base.frame_idx, base.kp_idx)
        for key, est in (
            ("estimate", estimate_alignment(corr, REFS, REF_CAMS, cfg)),
            ("refine", refine_alignment(W_TRUE, corr, REFS, REF_CAMS, cfg, iterations=5)),
        ):
            assert est is not None and est.covariance is not None
            out[key]["right"].append(right_error(est.world_from_device, W_TRUE))
            out[key]["left"].append(left_error(est.world_from_device, W_TRUE))
            out[key]["covs"].append(est.covariance)
    return {
        k: {"right": np.array(v["right"]), "left": np.array(v["left"]), "pred": np.mean(v["covs"], axis=0)}
        for k, v in out.items()
    }


# measured (seed 42): estimate [1.13 1.18 1.41 1.44 1.48 1.17], Mahalanobis 7.8 (pycolmap's Cauchy refinement
# is less efficient than least squares, so the LS covariance is ~1.3x optimistic); refine ~[1.0 .. 1.25], 6.6
MAHA_BOUNDS = {"estimate": (4.0, 10.5), "refine": (4.0, 8.5)}


@pytest.mark.parametrize("estimator", ["estimate", "refine"])
def test_alignment_covariance_matches_monte_carlo(monte_carlo, estimator: str) -> None:
    E = monte_carlo[estimator]["right"]
    pred = monte_carlo[estimator]["pred"]
    # unbiased
    assert np.all(np.abs(E.mean(axis=0)) < 4 * np.sqrt(np.diag(pred) / len(E)))
    emp = np.cov(E, rowvar=False)
    ratios = np.diag(emp) / np.diag(pred)
    print(f"{estimator}: empirical / predicted variance [rx ry rz tx ty tz]:", np.round(ratios, 3))
    assert np.all((ratios > 0.5) & (ratios < 2.0)), ratios
    # the whole matrix, not only its diagonal: mean Mahalanobis distance ~ 6 (chi-square with 6 dof)
    maha = np.einsum("ni,ij,nj->n", E, np.linalg.inv(pred), E)
    print(f"{estimator}: mean Mahalanobis distance (6 expected):", round(float(maha.mean()), 3))
    lo, hi = MAHA_BOUNDS[estimator]
    assert lo < maha.mean() < hi
    # correlations have the predicted signs and sizes (strong rotation-translation coupling here)
    corr_emp = emp / np.sqrt(np.outer(np.diag(emp), np.diag(emp)))
    corr_pred = pred / np.sqrt(np.outer(np.diag(pred), np.diag(pred)))
    assert np.abs(corr_emp - corr_pred).max() < 0.25


def test_monte_carlo_rejects_a_covariance_in_the_wrong_frame(monte_carlo) -> None:
    # the same estimates read as left (world-frame) perturbations do not fit the predicted covariance: the
    # check above can tell the frames apart
    for key in ("estimate", "refine"):
        E = monte_carlo[key]["left"]
        pred = monte_carlo[key]["pred"]
        maha = np.einsum("ni,ij,nj->n", E, np.linalg.inv(pred), E)
        ratios = np.diag(np.cov(E, rowvar=False)) / np.diag(pred)
        assert maha.mean() > 20 or np.any((ratios < 0.5) | (ratios > 2.0)), (maha.mean(), ratios)


# ------------------------------------------------------------------------------------------ bundle adjustment


def batch_problem(rng: np.random.Generator, depth_noise: float, depth_bias: float, vio_noise: float = 0.0):
    """4 query frames stepping sideways past a scene, 2 fixed references, exact pixel observations.

    Returns everything ``bundle_adjust_batch`` takes, the true world_from_cams and the points' world positions.
    """
    F, P = 4, 150
    cam = PINHOLE
    # query frames: camera centres along world x, looking along +z with small yaw changes
    wfc_true = [
        Rigid3(rotvec_to_matrix([0.0, np.radians(2.0 * f - 3.0), 0.0]), [0.7 * f - 1.0, 0.05 * f, 0.0])
        for f in range(F)
    ]
    ref_cfw = [REFS[0], REFS[2]]
    ref_cams = [PINHOLE, OPENCV]
    z = rng.uniform(6.0, 12.0, P)
    Xw = np.stack([rng.uniform(-0.25, 0.25, P) * z + 0.5, rng.uniform(-0.25, 0.25, P) * z, z], axis=1)
    q_point, q_view, q_uv = [], [], []
    for f in range(F):
        uv, front = project(cam, wfc_true[f].inverse().transform(Xw))
        assert front.all()
        q_point.append(np.arange(P))
        q_view.append(np.full(P, f))
        q_uv.append(uv)
    r_point, r_view, r_uv = [], [], []
    for r in range(2):
        uv, front = project(ref_cams[r], ref_cfw[r].transform(Xw))
        assert front.all()
        r_point.append(np.arange(P))
        r_view.append(np.full(P, r))
        r_uv.append(uv)
    q_obs = Observations(np.concatenate(q_point), np.concatenate(q_view), np.concatenate(q_uv))
    r_obs = Observations(np.concatenate(r_point), np.concatenate(r_view), np.concatenate(r_uv))
    # VIO: device_from_cam in a device frame, optionally with a random-walk drift
    device_from_world = W_TRUE.inverse()
    dfc = [device_from_world @ wfc_true[0]]
    for f in range(1, F):
        rel = wfc_true[f - 1].inverse() @ wfc_true[f]
        if vio_noise > 0:
            dR = rotvec_to_matrix(rng.normal(0, np.radians(0.3), 3))
            rel = Rigid3(rel.R @ dR, rel.t + rng.normal(0, vio_noise, 3))
        dfc.append(dfc[-1] @ rel)
    # triangulated points (device frame) with depth errors along frame 0's rays
    c0 = dfc[0].t
    X_dev = device_from_world.transform(Xw)
    scale = 1.0 + depth_bias + rng.normal(0, depth_noise, P)
    X_dev_noisy = c0 + (X_dev - c0) * scale[:, None]
    meas = [dfc[f].inverse() @ dfc[f + 1] for f in range(F - 1)]
    sig = np.array([[np.radians(0.3)] * 3 + [max(vio_noise, 0.002)] * 3] * (F - 1))
    return {
        "wfc_true": wfc_true,
        "Xw": Xw,
        "dfc": dfc,
        "X_dev_noisy": X_dev_noisy,
        "q_obs": q_obs,
        "r_obs": r_obs,
        "ref_cfw": ref_cfw,
        "ref_cams": ref_cams,
        "cams": [cam] * F,
        "meas": meas,
        "sig": sig,
    }


def _initial_alignment(pb: dict) -> Rigid3:
    """RANSAC alignment that treats the noisy triangulated points as exact (what the pipeline starts from)."""
    r = pb["r_obs"]
    corr = Correspondences(pb["X_dev_noisy"][r.point], r.uv, r.view, np.zeros(len(r.point), np.int64), r.point)
    est = estimate_alignment(corr, pb["ref_cfw"], pb["ref_cams"], PnPConfig(max_error_px=8.0))
    assert est is not None
    return est.world_from_device


def _max_pose_error(poses: list[Rigid3], truth: list[Rigid3]) -> tuple[float, float]:
    errs = [pose_errors(p.inverse(), t.inverse()) for p, t in zip(poses, truth, strict=True)]
    return max(e[0] for e in errs), max(e[1] for e in errs)


def test_bundle_adjustment_removes_the_depth_bias() -> None:
    rng = np.random.default_rng(7)
    pb = batch_problem(rng, depth_noise=0.02, depth_bias=0.04)
    W0 = _initial_alignment(pb)
    init = [W0 @ d for d in pb["dfc"]]
    dt0, dr0 = _max_pose_error(init, pb["wfc_true"])
    res = bundle_adjust_batch(
        init, W0.transform(pb["X_dev_noisy"]), pb["q_obs"], pb["cams"], pb["r_obs"], pb["ref_cfw"],
        pb["ref_cams"], pb["meas"], pb["sig"],
    )
    dt, dr = _max_pose_error(res.world_from_cams, pb["wfc_true"])
    print(f"initial {dt0 * 100:.1f} cm / {dr0:.3f} deg -> BA {dt * 1000:.3f} mm / {dr:.4f} deg")
    assert dt0 > 0.03  # the RANSAC alignment on biased depths is centimetres off ...
    assert dt < 1e-3 and dr < 0.01, (dt, dr)  # ... the joint refinement recovers the poses to a millimetre
    assert np.abs(res.points_world - pb["Xw"]).max() < 0.01
    assert np.median(res.ref_residual_px) < 0.01 and np.median(res.query_residual_px) < 0.01
    assert res.final_cost < 1e-3 and res.iterations >= 1
    for C in res.covariances:
        assert C is not None and C.shape == (6, 6)
        assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)


def test_bundle_adjustment_removes_vio_drift() -> None:
    rng = np.random.default_rng(8)
    pb = batch_problem(rng, depth_noise=0.01, depth_bias=0.0, vio_noise=0.02)
    W0 = _initial_alignment(pb)
    init = [W0 @ d for d in pb["dfc"]]
    dt0, _ = _max_pose_error(init, pb["wfc_true"])
    res = bundle_adjust_batch(
        init, W0.transform(pb["X_dev_noisy"]), pb["q_obs"], pb["cams"], pb["r_obs"], pb["ref_cfw"],
        pb["ref_cams"], pb["meas"], pb["sig"],
    )
    dt, dr = _max_pose_error(res.world_from_cams, pb["wfc_true"])
    print(f"VIO drift: initial {dt0 * 100:.1f} cm -> BA {dt * 1000:.2f} mm / {dr:.4f} deg")
    assert dt0 > 0.04
    # the optimum balances the (noisy) VIO factors against exact pixels: millimetres, not zero
    assert dt < 0.01 and dt < dt0 / 5 and dr < 0.05, (dt, dr)


def test_bundle_adjustment_single_frame() -> None:
    rng = np.random.default_rng(9)
    pb = batch_problem(rng, depth_noise=0.02, depth_bias=0.03)
    q = pb["q_obs"]
    sel = q.view == 0
    W0 = _initial_alignment(pb)
    res = bundle_adjust_batch(
        [W0 @ pb["dfc"][0]], W0.transform(pb["X_dev_noisy"]), q.subset(sel), pb["cams"][:1], pb["r_obs"],
        pb["ref_cfw"], pb["ref_cams"], [], np.zeros((0, 6)),
    )
    dt, dr = pose_errors(res.world_from_cams[0].inverse(), pb["wfc_true"][0].inverse())
    assert dt < 1e-3 and dr < 0.01, (dt, dr)


# ------------------------------------------------------------------------------------------ frame covariances


def test_cam_covariance_from_device_by_sampling() -> None:
    """world_from_cam = world_from_device ∘ device_from_cam: right perturbations map through Ad(cam_from_device)."""
    rng = np.random.default_rng(11)
    A = rng.normal(size=(6, 6)) * np.array([1e-3] * 3 + [2e-2] * 3)
    C_dev = A @ A.T + np.diag([1e-7] * 3 + [1e-5] * 3)
    D = Rigid3(rotvec_to_matrix([0.4, -1.0, 0.3]), [3.0, -2.0, 5.0])  # device_from_cam, far from the origin
    C_cam = cam_covariance_from_device(C_dev, D)
    L = np.linalg.cholesky(C_dev)
    xis = []
    for _ in range(4000):
        xi = L @ rng.normal(size=6)
        W = W_TRUE @ Rigid3(rotvec_to_matrix(xi[:3]), xi[3:])
        xis.append(right_error(W @ D, W_TRUE @ D))
    emp = np.cov(np.array(xis), rowvar=False)
    ratios = np.diag(emp) / np.diag(C_cam)
    assert np.all(np.abs(ratios - 1) < 0.1), ratios
    assert np.abs(emp - C_cam).max() < 0.1 * np.abs(C_cam).max()
    # and the position accuracy the pipeline reports (sqrt of the translation trace) is the camera centre's
    samples = (L @ rng.normal(size=(6, 2000))).T
    centres = np.array([(W_TRUE @ Rigid3(rotvec_to_matrix(x[:3]), x[3:]) @ D).t for x in samples])
    spread = np.sqrt(np.trace(np.cov(centres, rowvar=False)))
    assert spread == pytest.approx(np.sqrt(np.trace(C_cam[3:, 3:])), rel=0.1)
