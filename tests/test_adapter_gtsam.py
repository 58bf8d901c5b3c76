"""Contract test of the gtsam adapter (pinned gtsam 4.3.0): pose graphs, fixed nodes, robust priors, marginals."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry import Rigid3, pose_errors, rotvec_to_matrix
from service.localization.adapters.gtsam_graph import BetweenFactor, UnaryFactor, optimize_pose_graph


def chain(n: int, seed: int = 0) -> list[Rigid3]:
    """n world_from_cam poses along a curved path with varied orientations."""
    rng = np.random.default_rng(seed)
    poses = [Rigid3(rotvec_to_matrix(rng.normal(0, 0.8, 3)), rng.normal(0, 3, 3))]
    for _ in range(n - 1):
        step = Rigid3(rotvec_to_matrix(rng.normal(0, 0.2, 3)), rng.normal(0, 1.0, 3))
        poses.append(poses[-1] @ step)
    return poses


def perturb(T: Rigid3, rng: np.random.Generator, t_sigma: float = 0.3, r_sigma: float = 0.1) -> Rigid3:
    return T @ Rigid3(rotvec_to_matrix(rng.normal(0, r_sigma, 3)), rng.normal(0, t_sigma, 3))


def between(truth: list[Rigid3], sigma_r: float = 0.01, sigma_t: float = 0.01) -> list[BetweenFactor]:
    cov = np.diag([sigma_r**2] * 3 + [sigma_t**2] * 3)
    return [BetweenFactor(i, i + 1, truth[i].inverse() @ truth[i + 1], cov) for i in range(len(truth) - 1)]


def max_error(a: list[Rigid3], b: list[Rigid3]) -> tuple[float, float]:
    errs = [pose_errors(x.inverse(), y.inverse()) for x, y in zip(a, b, strict=True)]
    return max(e[0] for e in errs), max(e[1] for e in errs)


def test_priors_and_between_factors_converge_to_the_truth() -> None:
    truth = chain(5)
    rng = np.random.default_rng(1)
    initial = [perturb(T, rng) for T in truth]
    cov = np.diag([0.05**2] * 3 + [0.1**2] * 3)
    unary = [UnaryFactor(k, truth[k], cov) for k in range(5)]
    poses, covs, err = optimize_pose_graph(initial, unary, between(truth))
    dt, dr = max_error(poses, truth)
    assert dt < 1e-6 and dr < 1e-5, (dt, dr)
    assert err < 1e-9
    assert len(covs) == 5 and all(c is not None and c.shape == (6, 6) for c in covs)
    # the initial guess was really off
    assert max_error(initial, truth)[0] > 0.1


def test_one_prior_and_exact_between_factors_fix_the_chain() -> None:
    truth = chain(4, seed=2)
    rng = np.random.default_rng(3)
    initial = [perturb(T, rng, 0.2, 0.05) for T in truth]
    # a prior on node 2 only; the between factors carry it to every node (direction i_from_j matters)
    unary = [UnaryFactor(2, truth[2], np.diag([1e-4] * 3 + [1e-4] * 3))]
    poses, _, _ = optimize_pose_graph(initial, unary, between(truth))
    dt, dr = max_error(poses, truth)
    assert dt < 1e-6 and dr < 1e-5, (dt, dr)


def test_nonlinear_equality_fixes_a_node() -> None:
    truth = chain(3, seed=4)
    rng = np.random.default_rng(5)
    initial = [perturb(T, rng) for T in truth]
    elsewhere = perturb(truth[0], rng, 1.0, 0.2)
    # a tight prior pulls node 0 elsewhere, but the equality constraint holds it at the truth
    unary = [UnaryFactor(0, elsewhere, np.diag([1e-6] * 6))]
    poses, covs, _ = optimize_pose_graph(
        initial, unary, between(truth), fixed=[(0, truth[0])], unary_loss="none"
    )
    assert np.allclose(poses[0].matrix(), truth[0].matrix(), atol=1e-9)
    dt, dr = max_error(poses, truth)
    assert dt < 1e-6 and dr < 1e-5
    assert covs[0] is not None and np.allclose(covs[0], 0)  # a fixed node has no uncertainty
    assert covs[1] is not None and np.all(np.diag(covs[1]) > 0)


@pytest.mark.parametrize("loss", ["cauchy", "huber", "tukey"])
def test_robust_loss_down_weights_an_outlier_prior(loss: str) -> None:
    truth = Rigid3(rotvec_to_matrix([0.4, -0.2, 1.0]), [2.0, 1.0, -3.0])
    outlier = truth @ Rigid3(rotvec_to_matrix([0.0, 0.0, 0.3]), [5.0, 0.0, 0.0])
    cov = np.diag([0.01**2] * 3 + [0.1**2] * 3)
    unary = [UnaryFactor(0, truth, cov), UnaryFactor(0, truth, cov), UnaryFactor(0, outlier, cov)]
    # start within k sigmas of the inliers (Tukey gives zero weight to everything farther)
    initial = [truth @ Rigid3(np.eye(3), [0.05, 0.03, 0.0])]
    plain, _, _ = optimize_pose_graph(initial, unary, [], unary_loss="none")
    robust, _, _ = optimize_pose_graph(initial, unary, [], unary_loss=loss, unary_loss_k=2.0)
    dt_plain, dr_plain = pose_errors(plain[0].inverse(), truth.inverse())
    dt_rob, dr_rob = pose_errors(robust[0].inverse(), truth.inverse())
    assert dt_plain > 1.0 and dr_plain > 5.0  # least squares: pulled a third of the way (5 m / 3, 17 deg / 3)
    if loss == "huber":  # bounded influence: pulled by about k sigmas, not rejected
        assert dt_rob < 0.1 * dt_plain and dr_rob < 0.1 * dr_plain, (dt_rob, dr_rob)
    else:  # redescending: the outlier is (almost) ignored
        assert dt_rob < 0.02 and dr_rob < 0.1, (dt_rob, dr_rob)


def test_robust_between_loss() -> None:
    truth = chain(3, seed=6)
    cov = np.diag([1e-4] * 6)
    bf = between(truth, 0.01, 0.01)
    bad = bf[1].measured_i_from_j @ Rigid3(np.eye(3), [3.0, 0.0, 0.0])
    bf.append(BetweenFactor(1, 2, bad, bf[1].covariance))  # a second, wrong measurement of the same step
    unary = [UnaryFactor(k, truth[k], cov) for k in (0, 2)]
    initial = list(truth)
    plain, _, _ = optimize_pose_graph(initial, unary, bf, unary_loss="none", between_loss="none")
    robust, _, _ = optimize_pose_graph(initial, unary, bf, unary_loss="none", between_loss="cauchy", between_loss_k=2)
    assert pose_errors(plain[1].inverse(), truth[1].inverse())[0] > 0.3
    assert pose_errors(robust[1].inverse(), truth[1].inverse())[0] < 0.05


def test_marginal_tangent_order_is_rotation_then_translation() -> None:
    T = Rigid3(rotvec_to_matrix([0.3, 0.1, -0.2]), [1.0, 2.0, 3.0])
    sr, st = 1e-3, 2.0
    cov = np.diag([sr**2] * 3 + [st**2] * 3)
    _, covs, _ = optimize_pose_graph([T], [UnaryFactor(0, T, cov)], [], unary_loss="none")
    C = covs[0]
    assert C is not None and C.shape == (6, 6)
    assert np.allclose(np.diag(C)[:3], sr**2, rtol=1e-6)  # small rotation block first
    assert np.allclose(np.diag(C)[3:], st**2, rtol=1e-6)
    assert np.allclose(C, C.T)


def test_marginal_is_in_the_node_frame() -> None:
    # perturbations on the right (node frame): a prior whose translation sigmas differ per body axis gives the
    # same per-axis marginal however the node is rotated in the world
    R = rotvec_to_matrix([0.0, 0.0, np.pi / 2])  # body x = world y
    T = Rigid3(R, [0.0, 0.0, 0.0])
    cov = np.diag([1e-4] * 3 + [1.0, 4.0, 9.0])
    _, covs, _ = optimize_pose_graph([T], [UnaryFactor(0, T, cov)], [], unary_loss="none")
    assert np.allclose(np.diag(covs[0])[3:], [1.0, 4.0, 9.0], rtol=1e-6)
    # a between factor adds its covariance in node i's frame: C_1 = Ad(M^-1) C_0 Ad(M^-1)^T + C_between
    M = Rigid3(rotvec_to_matrix([0.0, 0.0, np.pi / 2]), [2.0, 0.0, 0.0])
    tiny = np.diag([1e-12] * 6)
    cb = np.diag([1e-6] * 3 + [0.01, 0.04, 0.09])
    _, covs2, _ = optimize_pose_graph(
        [T, T @ M], [UnaryFactor(0, T, tiny)], [BetweenFactor(0, 1, M, cb)], unary_loss="none"
    )
    assert np.allclose(np.diag(covs2[1])[3:], [0.01, 0.04, 0.09], rtol=1e-3)


def test_marginals_can_be_skipped() -> None:
    truth = chain(2)
    poses, covs, _ = optimize_pose_graph(
        truth, [UnaryFactor(0, truth[0], np.eye(6) * 1e-4)], between(truth), compute_marginals=False
    )
    assert covs == [None, None]
    assert max_error(poses, truth)[0] < 1e-9


def test_bundle_adjust_poses_recovers_poses_and_points_from_projections() -> None:
    """Poses with loose priors and exact projections of shared points converge to the truth; the marginals are
    (6, 6), and tighter than the priors; residuals are reported per observation."""
    from service.localization.adapters.gtsam_graph import ProjectionTracks, bundle_adjust_poses

    rng = np.random.default_rng(7)
    truth = [Rigid3(np.eye(3), np.array([1.0 * k, 0.0, 0.0])) for k in range(4)]  # world_from_cam, z forward
    pts = np.stack([rng.uniform(-3, 6, 120), rng.uniform(-2, 2, 120), rng.uniform(6, 12, 120)], 1)
    obs_n, obs_p, obs_xy = [], [], []
    for k, T in enumerate(truth):
        Xc = T.inverse().transform(pts)
        for p in range(len(pts)):
            obs_n.append(k)
            obs_p.append(p)
            obs_xy.append(Xc[p, :2] / Xc[p, 2])
    prior_cov = np.diag([0.02**2] * 3 + [0.2**2] * 3)
    initial = [perturb(T, rng, 0.1, 0.01) for T in truth]
    unary = [UnaryFactor(k, truth[k], prior_cov) for k in range(4)]
    tracks = ProjectionTracks(pts + rng.normal(0, 0.05, pts.shape), np.array(obs_n), np.array(obs_p),
                              np.array(obs_xy), 1.0 / 500)
    res = bundle_adjust_poses(initial, unary, tracks)
    dt, dr = max_error(res.poses, truth)
    assert dt < 1e-4 and dr < 1e-3, (dt, dr)
    assert np.abs(res.points_world - pts).max() < 1e-3
    assert res.residuals.shape == (len(obs_n),) and res.residuals.max() < 1e-6
    for c in res.covariances:
        assert c is not None and c.shape == (6, 6)
        assert np.all(np.diag(c) < np.diag(prior_cov))
    # the initial guess was off
    assert max_error(initial, truth)[0] > 0.05
