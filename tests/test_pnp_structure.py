"""Batch alignment (generalized PnP), its covariance (validated by Monte Carlo) and the joint bundle adjustment."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry import (
    Rigid3,
    exp_so3,
    log_so3,
    matrix_to_rotvec,
    pose_errors,
    right_jacobian_inv_so3,
    rotvec_to_matrix,
)
from service.localization.batch.blocks import inv3
from service.localization.batch.residuals import (
    project_jacobian,
    project_jacobian_numeric,
    query_jacobians,
    vio_factors,
)
from service.localization.batch.structure import JointResult, Observations, bundle_adjust_batch
from service.localization.camera import CAMERA_MODELS, Camera, project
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
    assert np.array_equal(est.inlier_mask, e <= PnPConfig().max_error_px)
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


# ------------------------------------------------------------------------ bundle adjustment vs numeric reference


def _ref_exp(xi: np.ndarray) -> Rigid3:
    return Rigid3(rotvec_to_matrix(xi[:3]), xi[3:])


def _ref_proj_residuals(cam_from_world, cams, X: np.ndarray, obs: Observations) -> np.ndarray:
    res = np.empty((len(obs.point), 2))
    for v in np.unique(obs.view):
        sel = obs.view == v
        uv, front = project(cams[v], cam_from_world[v].transform(X[obs.point[sel]]))
        r = uv - obs.uv[sel]
        r[~front] = 1e3
        res[sel] = r
    return res


def _ref_vio_residuals(poses, meas, sqrt_info: np.ndarray) -> np.ndarray:
    out = np.zeros((len(meas), 6))
    for k, M in enumerate(meas):
        E = M.inverse() @ poses[k].inverse() @ poses[k + 1]
        out[k, :3] = matrix_to_rotvec(E.R)
        out[k, 3:] = E.t
    return out * sqrt_info


def _reference_bundle_adjust_batch(
    world_from_cams, points_world, query_obs, query_cameras, ref_obs, ref_cam_from_world, ref_cameras,
    vio_cam_from_next, vio_sigmas, huber_px=1.0, max_iterations=15, compute_covariance=True,
) -> JointResult:
    """The previous implementation of ``bundle_adjust_batch`` (numeric Jacobians, dense Schur), kept verbatim
    as the reference the analytic one must reproduce."""
    F = len(world_from_cams)
    P = len(points_world)
    T = list(world_from_cams)
    X = np.array(points_world, dtype=np.float64, copy=True)
    sqrt_info = 1.0 / np.asarray(vio_sigmas, dtype=np.float64).reshape(-1, 6) if F > 1 else np.zeros((0, 6))
    fixed_ref_res = ref_cam_from_world, ref_cameras
    eps = 1e-6

    def residuals(T_, X_):
        cfw = [t.inverse() for t in T_]
        rq = _ref_proj_residuals(cfw, query_cameras, X_, query_obs)
        rr = _ref_proj_residuals(*fixed_ref_res, X_, ref_obs)
        rv = _ref_vio_residuals(T_, vio_cam_from_next, sqrt_info) if F > 1 else np.zeros((0, 6))
        return rq, rr, rv

    def huber_cost(r):
        e = np.linalg.norm(r, axis=1)
        return float(np.sum(np.where(e <= huber_px, 0.5 * e**2, huber_px * (e - 0.5 * huber_px))))

    def total_cost(rq, rr, rv):
        return huber_cost(rq) + huber_cost(rr) + 0.5 * float(np.sum(rv**2))

    rq, rr, rv = residuals(T, X)
    cost = total_cost(rq, rr, rv)
    lam = 1e-3
    it = 0
    H_cc = S = H_vio = None
    Hpp = Hcp = None
    qf, qp = query_obs.view, query_obs.point
    for it in range(1, max_iterations + 1):  # noqa: B007
        Jq_x = np.empty((len(rq), 2, 3))
        Jr_x = np.empty((len(rr), 2, 3))
        for k in range(3):
            Xp = X.copy()
            Xp[:, k] += 1e-5
            rq2, rr2, _ = residuals(T, Xp)
            Jq_x[:, :, k] = (rq2 - rq) / 1e-5
            Jr_x[:, :, k] = (rr2 - rr) / 1e-5
        Jq_c = np.empty((len(rq), 2, 6))
        for k in range(6):
            xi = np.zeros(6)
            xi[k] = eps
            Tp = [t @ _ref_exp(xi) for t in T]
            rq2 = _ref_proj_residuals([t.inverse() for t in Tp], query_cameras, X, query_obs)
            Jq_c[:, :, k] = (rq2 - rq) / eps
        Jv = np.zeros((len(rv), 6, 2, 6))
        for f in range(F - 1):
            for side in (0, 1):
                for k in range(6):
                    xi = np.zeros(6)
                    xi[k] = eps
                    Tp = list(T)
                    Tp[f + side] = T[f + side] @ _ref_exp(xi)
                    e = _ref_vio_residuals(Tp[f : f + 2], [vio_cam_from_next[f]], sqrt_info[f : f + 1])[0]
                    Jv[f, :, side, k] = (e - rv[f]) / eps
        eq = np.linalg.norm(rq, axis=1)
        er = np.linalg.norm(rr, axis=1)
        wq = np.where(eq <= huber_px, 1.0, huber_px / np.maximum(eq, 1e-12))
        wr = np.where(er <= huber_px, 1.0, huber_px / np.maximum(er, 1e-12))
        Hpp = np.zeros((P, 3, 3))
        gp = np.zeros((P, 3))
        np.add.at(Hpp, qp, wq[:, None, None] * np.einsum("oik,oil->okl", Jq_x, Jq_x))
        np.add.at(Hpp, ref_obs.point, wr[:, None, None] * np.einsum("oik,oil->okl", Jr_x, Jr_x))
        np.add.at(gp, qp, wq[:, None] * np.einsum("oik,oi->ok", Jq_x, rq))
        np.add.at(gp, ref_obs.point, wr[:, None] * np.einsum("oik,oi->ok", Jr_x, rr))
        H_cc = np.zeros((F, 6, F, 6))
        g_c = np.zeros((F, 6))
        blk = wq[:, None, None] * np.einsum("oik,oil->okl", Jq_c, Jq_c)
        Hdiag = np.zeros((F, 6, 6))
        np.add.at(Hdiag, qf, blk)
        for f in range(F):
            H_cc[f, :, f, :] += Hdiag[f]
        np.add.at(g_c, qf, wq[:, None] * np.einsum("oik,oi->ok", Jq_c, rq))
        H_vio = np.zeros((F, 6, F, 6))
        for f in range(F - 1):
            J = Jv[f].reshape(6, 12)
            Hf = J.T @ J
            gf = J.T @ rv[f]
            for a in (0, 1):
                g_c[f + a] += gf[6 * a : 6 * a + 6]
                for b in (0, 1):
                    H_vio[f + a, :, f + b, :] += Hf[6 * a : 6 * a + 6, 6 * b : 6 * b + 6]
        H_vio = H_vio.reshape(6 * F, 6 * F)
        H_cc = H_cc.reshape(6 * F, 6 * F) + H_vio
        g_c = g_c.reshape(6 * F)
        Hcp = np.zeros((P, F, 6, 3))
        np.add.at(Hcp, (qp, qf), wq[:, None, None] * np.einsum("oik,oil->okl", Jq_c, Jq_x))
        Hcp = Hcp.reshape(P, 6 * F, 3)
        improved = False
        dc = np.zeros(6 * F)
        for _ in range(8):
            Hpp_d = Hpp + lam * np.eye(3)[None] * np.maximum(np.diagonal(Hpp, axis1=1, axis2=2), 1e-9)[:, None, :]
            Hpp_inv = np.linalg.inv(Hpp_d + 1e-12 * np.eye(3)[None])
            HcpHinv = np.einsum("pcl,plm->pcm", Hcp, Hpp_inv)
            S = H_cc + lam * np.diag(np.maximum(np.diag(H_cc), 1e-9)) - np.einsum("pcm,pdm->cd", HcpHinv, Hcp)
            b = g_c - np.einsum("pcm,pm->c", HcpHinv, gp)
            try:
                dc = -np.linalg.solve(S, b)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            dx = -np.einsum("plm,pm->pl", Hpp_inv, gp + np.einsum("pcl,c->pl", Hcp, dc))
            T_new = [T[f] @ _ref_exp(dc[6 * f : 6 * f + 6]) for f in range(F)]
            X_new = X + dx
            rq_n, rr_n, rv_n = residuals(T_new, X_new)
            c1 = total_cost(rq_n, rr_n, rv_n)
            if c1 < cost:
                rel = (cost - c1) / max(cost, 1e-12)
                T, X, rq, rr, rv, cost = T_new, X_new, rq_n, rr_n, rv_n, c1
                lam = max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-6 or np.linalg.norm(dc) < 1e-9:
            break
    covs = [None] * F
    if compute_covariance and H_cc is not None and Hpp is not None and Hcp is not None and H_vio is not None:
        try:
            Hpp_inv = np.linalg.inv(Hpp + 1e-12 * np.eye(3)[None])
            # reprojection information only (the VIO factors keep their own sigmas), scaled by the pixel variance
            S_rep = H_cc - H_vio - np.einsum("pcm,pdm->cd", np.einsum("pcl,plm->pcm", Hcp, Hpp_inv), Hcp)
            e_px = np.concatenate([np.linalg.norm(rq, axis=1), np.linalg.norm(rr, axis=1)])
            inl = e_px < 3 * huber_px
            n_res = 2 * int(inl.sum())
            dof = max(n_res - 6 * F - 3 * P, 1)
            sigma2 = max(float(np.sum(e_px[inl] ** 2)) / dof, 0.25)
            C = np.linalg.inv(S_rep / sigma2 + H_vio)
            for f in range(F):
                c = C[6 * f : 6 * f + 6, 6 * f : 6 * f + 6]
                covs[f] = 0.5 * (c + c.T) if np.all(np.isfinite(c)) else None
        except np.linalg.LinAlgError:
            pass
    return JointResult(T, X, covs, np.linalg.norm(rr, axis=1), np.linalg.norm(rq, axis=1), it, cost)


RADIAL = Camera("RADIAL", W, H, (510.0, 318.0, 242.0, -0.12, 0.03))


def distorted_batch_problem(rng: np.random.Generator, F: int = 5, P: int = 120) -> dict:
    """A noisy problem through distorted cameras: OPENCV query frames (sideways, with yaw), RADIAL and OPENCV
    references, 0.5 px noise and a few gross outliers (so the Huber weights matter), VIO with drift, noisy depths.

    Every point is seen by 2 or 3 query frames (one of them twice: a duplicated (point, frame) observation) and
    one or two references; a few points have reference observations only.
    """
    wfc_true = [
        Rigid3(rotvec_to_matrix([0.01 * f, np.radians(3.0 * f - 6.0), 0.0]), [0.6 * f - 1.2, 0.04 * f, 0.1 * f])
        for f in range(F)
    ]
    ref_cfw = [REFS[0], REFS[2], Rigid3(rotvec_to_matrix([0.0, 0.1, 0.0]), [-0.8, 0.05, 0.3])]
    ref_cams = [RADIAL, OPENCV, RADIAL]
    z = rng.uniform(6.0, 12.0, P)
    Xw = np.stack([rng.uniform(-0.2, 0.2, P) * z + 0.3, rng.uniform(-0.2, 0.2, P) * z, z], axis=1)
    q_point, q_view, r_point, r_view = [], [], [], []
    for p in range(P - 5):  # the last 5 points: references only
        frames = rng.choice(F, size=int(rng.integers(2, 4)), replace=False)
        q_point += [p] * len(frames)
        q_view += list(frames)
        if p % 17 == 0:
            q_point.append(p)
            q_view.append(frames[0])
    for p in range(P):
        refs = rng.choice(3, size=int(rng.integers(1, 3)), replace=False)
        r_point += [p] * len(refs)
        r_view += list(refs)

    def observe(point, view, cfw, cams):
        point, view = np.array(point), np.array(view)
        uv = np.empty((len(point), 2))
        for v in np.unique(view):
            sel = view == v
            uv[sel], front = project(cams[v], cfw[v].transform(Xw[point[sel]]))
            assert front.all()
        uv += rng.normal(0.0, 0.5, uv.shape)
        bad = rng.random(len(point)) < 0.04
        uv[bad] += rng.normal(0.0, 15.0, (int(bad.sum()), 2))
        return Observations(point, view, uv)

    q_obs = observe(q_point, q_view, [w.inverse() for w in wfc_true], [OPENCV] * F)
    r_obs = observe(r_point, r_view, ref_cfw, ref_cams)
    meas, init = [], [wfc_true[0] @ Rigid3(rotvec_to_matrix([0.004, -0.003, 0.002]), [0.05, -0.03, 0.04])]
    for f in range(F - 1):
        rel = wfc_true[f].inverse() @ wfc_true[f + 1]
        rel = Rigid3(rel.R @ rotvec_to_matrix(rng.normal(0, np.radians(0.2), 3)), rel.t + rng.normal(0, 0.01, 3))
        meas.append(rel)
        init.append(init[-1] @ rel)
    sig = np.array([[np.radians(0.3)] * 3 + [0.01] * 3] * (F - 1))
    X0 = Xw + rng.normal(0.0, 0.05, Xw.shape)
    args = (init, X0, q_obs, [OPENCV] * F, r_obs, ref_cfw, ref_cams, meas, sig)
    return {"args": args, "wfc_true": wfc_true, "Xw": Xw}


def test_bundle_adjustment_matches_the_numeric_reference() -> None:
    """The analytic-Jacobian solver reproduces the previous numeric one (same LM path and result)."""
    pb = distorted_batch_problem(np.random.default_rng(21))
    # the reference divides by n_res - 6F - 3P (test_uncertainty checks the VIO-aware redundancy on its own)
    new = bundle_adjust_batch(*pb["args"], vio_aware_redundancy=False)
    ref = _reference_bundle_adjust_batch(*pb["args"])
    assert new.iterations == ref.iterations and new.iterations >= 3
    assert new.final_cost == pytest.approx(ref.final_cost, rel=1e-6)  # the reference's Jacobians: ~1e-6
    for a, b in zip(new.world_from_cams, ref.world_from_cams, strict=True):
        assert np.abs(a.t - b.t).max() < 1e-6
        assert np.abs(matrix_to_rotvec(a.R @ b.R.T)).max() < 1e-6
    assert np.abs(new.points_world - ref.points_world).max() < 1e-5
    assert np.abs(new.query_residual_px - ref.query_residual_px).max() < 1e-4
    assert np.abs(new.ref_residual_px - ref.ref_residual_px).max() < 1e-4
    for Ca, Cb in zip(new.covariances, ref.covariances, strict=True):
        assert Ca is not None and Cb is not None
        assert np.abs(Ca - Cb).max() < 1e-4 * np.abs(Cb).max()
    # and it is a good answer: the poses are recovered well below the initial error
    dt, dr = _max_pose_error(new.world_from_cams, pb["wfc_true"])
    dt0, _ = _max_pose_error(pb["args"][0], pb["wfc_true"])
    assert dt < dt0 / 3, (dt, dt0)


@pytest.mark.parametrize("max_iterations", [0, 1, 2])
def test_bundle_adjustment_matches_the_reference_iteration_by_iteration(max_iterations: int) -> None:
    pb = distorted_batch_problem(np.random.default_rng(22), F=3, P=60)
    new = bundle_adjust_batch(*pb["args"], max_iterations=max_iterations)
    ref = _reference_bundle_adjust_batch(*pb["args"], max_iterations=max_iterations)
    assert new.iterations == ref.iterations == max_iterations
    assert new.final_cost == pytest.approx(ref.final_cost, rel=1e-6)  # the reference's Jacobians: ~1e-6
    assert np.abs(new.points_world - ref.points_world).max() < 1e-5
    for a, b in zip(new.world_from_cams, ref.world_from_cams, strict=True):
        assert np.abs(a.t - b.t).max() < 1e-6 and np.abs(a.R - b.R).max() < 1e-6
    assert all((C is None) == (max_iterations == 0) for C in new.covariances)


# ------------------------------------------------------------------------------ analytic Jacobians, SO(3) helpers


@pytest.mark.parametrize("model", sorted(CAMERA_MODELS))
def test_projection_jacobian_matches_finite_differences(model: str) -> None:
    params = {
        "SIMPLE_PINHOLE": (500.0, 319.5, 239.5),
        "PINHOLE": (500.0, 490.0, 319.5, 239.5),
        "SIMPLE_RADIAL": (500.0, 319.5, 239.5, -0.08),
        "RADIAL": RADIAL.params,
        "OPENCV": OPENCV.params,
    }[model]
    cam = Camera(model, W, H, params)
    rng = np.random.default_rng(3)
    Xc = np.stack([rng.uniform(-3, 3, 50), rng.uniform(-2, 2, 50), rng.uniform(2, 10, 50)], axis=1)
    Xc[0, 2] = -4.0  # behind the camera: residual is a constant, Jacobian zero
    J = project_jacobian(cam, Xc)
    Jn = np.empty_like(J)
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        Jn[:, :, k] = (project(cam, Xc + d)[0] - project(cam, Xc - d)[0]) / (2 * h)
    assert np.all(J[0] == 0)
    assert np.abs(J[1:] - Jn[1:]).max() < 1e-5 * np.abs(Jn[1:]).max()
    # the numeric fallback (for models without an analytic form) agrees
    assert np.abs(project_jacobian_numeric(cam, Xc) - J).max() < 1e-5 * np.abs(J).max()


def test_observation_and_vio_jacobians_match_finite_differences() -> None:
    """Signs and frames of the chain rule: perturb ``world_from_cam ∘ Exp([ω, v])`` and the point numerically."""
    rng = np.random.default_rng(4)
    F = 4
    T = [Rigid3(rotvec_to_matrix(rng.normal(0, 0.6, 3)), rng.normal(0, 3, 3)) for _ in range(F)]
    X = np.array([T[f].transform(np.array([[0.4, -0.3, 6.0]]))[0] for f in range(F)])  # one point per frame
    cam = OPENCV

    def residual(Tf: Rigid3, Xp: np.ndarray) -> np.ndarray:
        return project(cam, Tf.inverse().transform(Xp[None]))[0][0]

    R = np.stack([t.R for t in T])
    Xc = np.stack([T[f].inverse().transform(X[f : f + 1])[0] for f in range(F)])
    J_x, J_c = query_jacobians(project_jacobian(cam, Xc), R, Xc)
    h = 1e-6
    for f in range(F):
        for k in range(6):
            xi = np.zeros(6)
            xi[k] = h
            num = (residual(T[f] @ _ref_exp(xi), X[f]) - residual(T[f] @ _ref_exp(-xi), X[f])) / (2 * h)
            assert np.allclose(J_c[f, :, k], num, atol=1e-4 * np.abs(J_c).max()), (f, k)
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            num = (residual(T[f], X[f] + d) - residual(T[f], X[f] - d)) / (2 * h)
            assert np.allclose(J_x[f, :, k], num, atol=1e-4 * np.abs(J_x).max()), (f, k)
    # VIO factors between noisy relative poses (non-trivial E), whitened
    meas = [
        (T[f].inverse() @ T[f + 1]) @ Rigid3(rotvec_to_matrix(rng.normal(0, 0.2, 3)), rng.normal(0, 0.3, 3))
        for f in range(F - 1)
    ]
    sqrt_info = 1.0 / np.array([[0.01, 0.02, 0.03, 0.1, 0.2, 0.3]] * (F - 1))
    MRt, Mt = np.stack([m.R.T for m in meas]), np.stack([m.t for m in meas])
    res, Jv = vio_factors(R, np.stack([t.t for t in T]), MRt, Mt, sqrt_info)
    assert np.allclose(res, _ref_vio_residuals(T, meas, sqrt_info), atol=1e-9)
    for f in range(F - 1):
        for side in (0, 1):
            for k in range(6):
                xi = np.zeros(6)
                xi[k] = h
                Tp, Tm = list(T), list(T)
                Tp[f + side] = T[f + side] @ _ref_exp(xi)
                Tm[f + side] = T[f + side] @ _ref_exp(-xi)
                num = (_ref_vio_residuals(Tp, meas, sqrt_info) - _ref_vio_residuals(Tm, meas, sqrt_info))[f] / (2 * h)
                assert np.allclose(Jv[f, :, 6 * side + k], num, atol=1e-5 * np.abs(Jv).max()), (f, side, k)


def test_batched_so3_helpers_match_geometry() -> None:
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-17, 1e-9, 1e-5, np.pi - 1e-6, np.pi], rng.uniform(0, np.pi, 34)])
    w = axes * angles[:, None]
    R = exp_so3(w)
    for i in range(len(w)):
        assert np.allclose(R[i], rotvec_to_matrix(w[i]), atol=1e-15)
        assert np.allclose(log_so3(R[i : i + 1])[0], matrix_to_rotvec(R[i]), atol=1e-12)
    # every quaternion branch (trace > 0 and the three diagonal cases)
    for axis in np.eye(3):
        Ri = rotvec_to_matrix(axis * 3.0)
        assert np.allclose(log_so3(Ri[None])[0], matrix_to_rotvec(Ri), atol=1e-12)
    # inverse right Jacobian: Log(Exp(φ) Exp(δ)) ≈ φ + Jr⁻¹(φ) δ, also below the series threshold
    for phi in (np.array([0.3, -0.2, 0.5]), np.array([2e-5, 0.0, -1e-5])):
        Jri = right_jacobian_inv_so3(phi[None])[0]
        num = np.empty((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = 1e-7
            num[:, k] = (
                matrix_to_rotvec(rotvec_to_matrix(phi) @ rotvec_to_matrix(d))
                - matrix_to_rotvec(rotvec_to_matrix(phi) @ rotvec_to_matrix(-d))
            ) / 2e-7
        assert np.allclose(Jri, num, atol=1e-7)
    M = rng.normal(size=(20, 3, 3)) + 3 * np.eye(3)
    assert np.allclose(inv3(M), np.linalg.inv(M), rtol=1e-12, atol=1e-14)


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
