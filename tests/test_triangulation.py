"""Intra-batch triangulation: exact recovery (pinhole and distorted), the three gates, widest-angle choice."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.camera import Camera, project
from service.localization.triangulation import (
    TriangulationConfig,
    triangulate_dlt,
    triangulate_frame,
    triangulate_pair,
)

W, H = 640, 480
CAMS = {
    "PINHOLE": Camera("PINHOLE", W, H, (500.0, 500.0, 319.5, 239.5)),
    "SIMPLE_RADIAL": Camera("SIMPLE_RADIAL", W, H, (500.0, 319.5, 239.5, -0.08)),
    "OPENCV": Camera("OPENCV", W, H, (505.0, 498.0, 321.0, 241.0, -0.1, 0.02, 0.0008, -0.0005)),
}
CFG = TriangulationConfig()

# A device frame unrelated to the cameras' axes, so no formula can get away with mixing frames up.
DEV = Rigid3(rotvec_to_matrix([0.3, -1.2, 0.7]), [4.0, -2.0, 1.5])  # device_from_world


def device_from_cam(centre_world: np.ndarray, yaw_deg: float = 0.0) -> Rigid3:
    """device_from_cam of a camera at ``centre_world`` looking along world +z (rotated by yaw about y)."""
    world_from_cam = Rigid3(rotvec_to_matrix([0.0, np.radians(yaw_deg), 0.0]), centre_world)
    return DEV @ world_from_cam


def scene_points(rng: np.random.Generator, n: int, zmin: float = 4.0, zmax: float = 12.0) -> np.ndarray:
    """(n, 3) world points in front of cameras near the origin looking along +z."""
    z = rng.uniform(zmin, zmax, n)
    return np.stack([rng.uniform(-0.35, 0.35, n) * z, rng.uniform(-0.25, 0.25, n) * z, z], axis=1)


def observe(cam: Camera, d_from_c: Rigid3, X_world: np.ndarray) -> np.ndarray:
    """Pixels of world points in the camera with VIO pose ``d_from_c`` (device = DEV of the world)."""
    uv, front = project(cam, d_from_c.inverse().transform(DEV.transform(X_world)))
    assert front.all()
    return uv


def angle_deg(X: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    r0, r1 = X - c0, X - c1
    c = np.sum(r0 * r1, axis=1) / (np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


@pytest.mark.parametrize("model", sorted(CAMS))
def test_exact_points_from_two_posed_cameras(model: str) -> None:
    cam = CAMS[model]
    rng = np.random.default_rng(0)
    Xw = scene_points(rng, 200)
    d0 = device_from_cam(np.zeros(3))
    d1 = device_from_cam(np.array([1.0, 0.1, 0.2]), yaw_deg=-4.0)
    uv0, uv1 = observe(cam, d0, Xw), observe(cam, d1, Xw)
    X, ang, valid = triangulate_pair(uv0, uv1, cam, cam, d0, d1, CFG)
    X_dev = DEV.transform(Xw)
    assert valid.all()
    assert np.abs(X - X_dev).max() < 1e-6  # in the device frame
    assert np.allclose(ang, angle_deg(X_dev, d0.t, d1.t), atol=1e-6)


def test_different_cameras_in_a_pair() -> None:
    rng = np.random.default_rng(1)
    Xw = scene_points(rng, 100)
    d0, d1 = device_from_cam(np.zeros(3)), device_from_cam(np.array([-0.8, 0.0, 0.3]), 5.0)
    uv0 = observe(CAMS["OPENCV"], d0, Xw)
    uv1 = observe(CAMS["SIMPLE_RADIAL"], d1, Xw)
    X, _, valid = triangulate_pair(uv0, uv1, CAMS["OPENCV"], CAMS["SIMPLE_RADIAL"], d0, d1, CFG)
    assert valid.all() and np.abs(X - DEV.transform(Xw)).max() < 1e-6
    # treating the distorted pixels as pinhole ones is measurably wrong (the models are really used)
    pin = CAMS["PINHOLE"]
    _, _, valid_pin = triangulate_pair(uv0, uv1, pin, pin, d0, d1, TriangulationConfig(max_reproj_px=0.5))
    assert not valid_pin.all()


def test_dlt_matches_known_point() -> None:
    c0 = Rigid3.identity()
    c1 = Rigid3(np.eye(3), [-1.0, 0.0, 0.0])  # cam1_from_dev: centre at x = +1
    X = np.array([[0.5, 0.2, 5.0], [-1.0, 1.0, 20.0]])
    xy0 = X[:, :2] / X[:, 2:]
    X1 = c1.transform(X)
    xy1 = X1[:, :2] / X1[:, 2:]
    assert np.allclose(triangulate_dlt(xy0, xy1, c0, c1), X, atol=1e-9)


def _two_views(rng, n=50, baseline=1.0):
    cam = CAMS["PINHOLE"]
    Xw = scene_points(rng, n)
    d0, d1 = device_from_cam(np.zeros(3)), device_from_cam(np.array([baseline, 0.0, 0.0]))
    return cam, Xw, d0, d1, observe(cam, d0, Xw), observe(cam, d1, Xw)


def test_gate_behind_the_cameras() -> None:
    cam = CAMS["PINHOLE"]
    d0, d1 = device_from_cam(np.zeros(3)), device_from_cam(np.array([1.0, 0.0, 0.0]))
    # points *behind* both cameras, "observed" through the pinhole formula (the rays' mirror images)
    Xw = np.array([[0.5, 0.3, -6.0], [-1.0, 0.2, -8.0], [0.2, -0.4, -5.0]])

    def mirror(d: Rigid3) -> np.ndarray:
        Xc = d.inverse().transform(DEV.transform(Xw))
        assert (Xc[:, 2] < 0).all()
        fx, fy = cam.focal_xy
        cx, cy = cam.principal_point
        return np.stack([fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy], axis=1)

    X, ang, valid = triangulate_pair(mirror(d0), mirror(d1), cam, cam, d0, d1, CFG)
    assert np.abs(X - DEV.transform(Xw)).max() < 1e-6  # the DLT finds the point ...
    assert (ang > CFG.min_angle_deg).all()  # ... with a fine angle ...
    assert not valid.any()  # ... but it is behind the cameras


def test_gate_reprojection_error() -> None:
    rng = np.random.default_rng(2)
    cam, Xw, d0, d1, uv0, uv1 = _two_views(rng)
    bad = uv1.copy()
    bad[7, 1] += 10.0  # across the (horizontal) epipolar line: cannot be absorbed by the depth
    bad[11, 1] += 1.0  # a small error passes
    _, _, valid = triangulate_pair(uv0, bad, cam, cam, d0, d1, CFG)
    assert not valid[7]
    assert valid[11]
    assert valid.sum() == len(valid) - 1
    # the threshold is the config's
    _, _, loose = triangulate_pair(uv0, bad, cam, cam, d0, d1, TriangulationConfig(max_reproj_px=20.0))
    assert loose.all()


def test_gate_triangulation_angle() -> None:
    cam = CAMS["PINHOLE"]
    d0, d1 = device_from_cam(np.zeros(3)), device_from_cam(np.array([0.5, 0.0, 0.0]))
    Xw = np.array([[0.0, 0.0, 5.0], [1.0, 0.5, 200.0]])  # 5.7 deg, 0.14 deg
    X, ang, valid = triangulate_pair(observe(cam, d0, Xw), observe(cam, d1, Xw), cam, cam, d0, d1, CFG)
    assert ang[0] > 5 and ang[1] < 0.2
    assert valid.tolist() == [True, False]
    _, _, v2 = triangulate_pair(
        observe(cam, d0, Xw), observe(cam, d1, Xw), cam, cam, d0, d1, TriangulationConfig(min_angle_deg=0.1)
    )
    assert v2.tolist() == [True, True]
    # depth cap
    _, _, v3 = triangulate_pair(
        observe(cam, d0, Xw), observe(cam, d1, Xw), cam, cam, d0, d1,
        TriangulationConfig(min_angle_deg=0.0, max_depth_m=50.0),
    )
    assert v3.tolist() == [True, False]


def test_empty_input() -> None:
    cam = CAMS["PINHOLE"]
    X, ang, valid = triangulate_pair(np.zeros((0, 2)), np.zeros((0, 2)), cam, cam, DEV, DEV, CFG)
    assert X.shape == (0, 3) and ang.shape == (0,) and valid.shape == (0,)
    kps = [np.zeros((5, 2)), np.zeros((5, 2))]
    t = triangulate_frame(0, kps, [cam, cam], [DEV, DEV], {1: np.zeros((0, 2), int)}, CFG)
    assert len(t) == 0


def test_widest_angle_among_several_neighbours() -> None:
    rng = np.random.default_rng(3)
    cam = CAMS["OPENCV"]
    n = 120
    Xw = scene_points(rng, n, 5.0, 10.0)
    centres = [np.zeros(3), np.array([0.3, 0, 0]), np.array([1.2, 0, 0.1]), np.array([-0.6, 0.05, 0])]
    dfc = [device_from_cam(c, yaw) for c, yaw in zip(centres, [0.0, 1.0, -3.0, 2.0], strict=True)]
    # each frame has its own keypoint order (and a few extra keypoints) so index bookkeeping is tested
    kps, index_of = [], []
    for d in dfc:
        uv = observe(cam, d, Xw)
        perm = rng.permutation(n + 10)
        pts = np.zeros((n + 10, 2))
        pts[perm[:n]] = uv
        pts[perm[n:]] = rng.uniform([0, 0], [W, H], (10, 2))
        kps.append(pts)
        index_of.append(perm[:n])  # keypoint index of world point p in frame f
    # frame 0's matches: all points with frames 1 and 3, only the first 80 with frame 2 (the widest)
    matches = {
        1: np.stack([index_of[0], index_of[1]], axis=1),
        2: np.stack([index_of[0][:80], index_of[2][:80]], axis=1),
        3: np.stack([index_of[0], index_of[3]], axis=1),
    }
    # corrupt 10 of frame 2's matches: those points must fall back to the next widest neighbour (frame 3)
    bad = matches[2].copy()
    bad[70:80, 1] = index_of[2][(np.arange(70, 80) + 5) % n]
    matches[2] = bad
    t = triangulate_frame(0, kps, [cam] * 4, dfc, matches, CFG)
    assert len(t) == n
    order = np.argsort(t.kp_idx)
    assert np.array_equal(t.kp_idx[order], np.sort(index_of[0]))
    p_of_kp = {int(k): p for p, k in enumerate(index_of[0])}
    pidx = np.array([p_of_kp[int(k)] for k in t.kp_idx])
    assert np.abs(t.points_device - DEV.transform(Xw[pidx])).max() < 1e-6
    expected_nb = np.where(pidx < 70, 2, 3)
    assert np.array_equal(t.neighbour, expected_nb)
    # the neighbour keypoint is the one of the same world point in that neighbour frame
    nb_kp = np.array([index_of[j][p] for j, p in zip(expected_nb, pidx, strict=True)])
    assert np.array_equal(t.neighbour_kp_idx, nb_kp)
    # and its angle is the widest valid one
    X_dev = DEV.transform(Xw[pidx])
    widest = np.maximum(angle_deg(X_dev, dfc[0].t, dfc[1].t), angle_deg(X_dev, dfc[0].t, dfc[3].t))
    widest = np.where(pidx < 70, np.maximum(widest, angle_deg(X_dev, dfc[0].t, dfc[2].t)), widest)
    assert np.allclose(t.angle_deg, widest, atol=1e-6)
    # frame 2 alone: only its 70 good matches survive
    t2 = triangulate_frame(0, kps, [cam] * 4, dfc, {2: matches[2]}, CFG)
    assert len(t2) == 70 and (t2.neighbour == 2).all()


# ------------------------------------------------------------------------------ DLT solver vs the SVD reference


def _dlt_svd_reference(xy0: np.ndarray, xy1: np.ndarray, c0: Rigid3, c1: Rigid3) -> np.ndarray:
    """The previous ``triangulate_dlt``: batched ``np.linalg.svd`` of the (M, 4, 4) DLT matrices."""
    P0 = np.hstack([c0.R, c0.t[:, None]])
    P1 = np.hstack([c1.R, c1.t[:, None]])
    A = np.empty((len(xy0), 4, 4))
    A[:, 0] = xy0[:, :1] * P0[2] - P0[0]
    A[:, 1] = xy0[:, 1:2] * P0[2] - P0[1]
    A[:, 2] = xy1[:, :1] * P1[2] - P1[0]
    A[:, 3] = xy1[:, 1:2] * P1[2] - P1[1]
    A /= np.linalg.norm(A, axis=2, keepdims=True) + 1e-15
    _, _, vt = np.linalg.svd(A)
    X = vt[:, 3]
    w = X[:, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = X[:, :3] / w
    pts[np.abs(w[:, 0]) < 1e-12] = np.nan
    return pts


def test_dlt_matches_the_svd_reference_on_noisy_forward_motion() -> None:
    """Noisy pixels, forward motion (parallax from ~0 near the epipole to large), near and far points."""
    rng = np.random.default_rng(12)
    n = 3000
    z = rng.uniform(2.0, 300.0, n)
    X = np.stack([rng.uniform(-0.8, 0.8, n) * z, rng.uniform(-0.3, 0.3, n) * z, z], axis=1)
    c0 = DEV.inverse()  # cam0_from_dev, an arbitrary device frame
    c1 = Rigid3(rotvec_to_matrix([0.002, 0.01, -0.003]), [0.03, -0.01, -1.0]) @ c0
    noise = 0.7 / 500.0  # ~0.7 px
    Xd = c0.inverse().transform(X)
    X1 = c1.transform(Xd)
    xy0 = X[:, :2] / X[:, 2:] + rng.normal(0, noise, (n, 2))
    xy1 = X1[:, :2] / X1[:, 2:] + rng.normal(0, noise, (n, 2))
    got = triangulate_dlt(xy0, xy1, c0, c1)
    ref = _dlt_svd_reference(xy0, xy1, c0, c1)
    finite = np.isfinite(ref).all(axis=1)
    assert np.array_equal(finite, np.isfinite(got).all(axis=1))
    rel = np.abs(got - ref).max(axis=1) / np.linalg.norm(ref - c0.inverse().t, axis=1)
    # the gate's population (angle >= 1.5 deg) to rounding, the rest (down to no parallax) very closely too
    ang = angle_deg(ref, c0.inverse().t, c1.inverse().t)
    assert rel[finite & (ang >= CFG.min_angle_deg)].max() < 1e-10
    assert rel[finite].max() < 1e-6
    # exact data: the DLT matrix is singular, handled without the fallback
    exact = triangulate_dlt(X[:, :2] / X[:, 2:], X1[:, :2] / X1[:, 2:], c0, c1)
    assert np.abs(exact - Xd).max() / np.abs(Xd).max() < 1e-9


def test_dlt_degenerate_inputs_match_the_svd_reference() -> None:
    rng = np.random.default_rng(13)
    c0 = Rigid3.identity()
    xy = rng.uniform(-0.5, 0.5, (20, 2))
    # zero baseline (rank-2 DLT matrices): whatever the SVD returns, so does the solver (it falls back to it)
    same = triangulate_dlt(xy, xy, c0, c0)
    ref = _dlt_svd_reference(xy, xy, c0, c0)
    assert np.array_equal(np.isnan(same), np.isnan(ref))
    assert np.allclose(same[~np.isnan(same)], ref[~np.isnan(ref)])
    # points at infinity (same ray in both cameras of a pure translation): NaN, as before
    c1 = Rigid3(np.eye(3), [-1.0, 0.0, 0.0])
    inf = triangulate_dlt(xy, xy, c0, c1)
    assert np.isnan(inf).all()
    assert np.isnan(_dlt_svd_reference(xy, xy, c0, c1)).all()
    # empty
    assert triangulate_dlt(np.zeros((0, 2)), np.zeros((0, 2)), c0, c1).shape == (0, 3)


def test_smallest_right_singular_vectors_against_svd() -> None:
    from service.localization.triangulation import _smallest_right_singular_vectors

    rng = np.random.default_rng(14)
    n = 400
    U = np.linalg.qr(rng.normal(size=(n, 4, 4)))[0]
    V = np.linalg.qr(rng.normal(size=(n, 4, 4)))[0]
    s = np.sort(rng.uniform(0.1, 1.0, (n, 4)), axis=1)[:, ::-1].copy()
    s[:100, 3] = 0.0  # rank 3
    s[100:200, 3] *= 1e-4  # well separated
    s[200:300, 3] = s[200:300, 2] * 0.999  # nearly equal smallest two: the fallback
    s[300:, 2:] = 0.0  # rank 2: the fallback
    A = U * s[:, None, :] @ V.transpose(0, 2, 1)
    v = _smallest_right_singular_vectors(np.ascontiguousarray(A.transpose(1, 2, 0)))
    vt = np.linalg.svd(A)[2][:, 3]
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
    assert np.allclose(np.abs(np.sum(v * vt, axis=1)), 1.0, atol=1e-12)


def test_triangulate_frame_equals_pairwise_triangulation() -> None:
    """Undistorting frame i once for all its neighbours changes nothing (distorted camera, shared keypoints)."""
    rng = np.random.default_rng(15)
    cam = CAMS["OPENCV"]
    Xw = scene_points(rng, 80, 5.0, 10.0)
    dfc = [device_from_cam(c, yaw) for c, yaw in [(np.zeros(3), 0.0), (np.array([0.4, 0, 0]), 1.0),
                                                  (np.array([-0.7, 0.05, 0.1]), -2.0)]]
    kps = [observe(cam, d, Xw) + rng.normal(0, 0.3, (80, 2)) for d in dfc]
    matches = {1: np.stack([np.arange(80), np.arange(80)], axis=1), 2: np.stack([np.arange(60), np.arange(60)], axis=1)}
    t = triangulate_frame(0, kps, [cam] * 3, dfc, matches, CFG)
    best = {}
    for j, m in matches.items():
        X, ang, valid = triangulate_pair(kps[0][m[:, 0]], kps[j][m[:, 1]], cam, cam, dfc[0], dfc[j], CFG)
        for r in np.flatnonzero(valid):
            k = int(m[r, 0])
            if k not in best or ang[r] > best[k][1]:
                best[k] = (X[r], ang[r], j)
    assert sorted(best) == t.kp_idx.tolist()
    for row, k in enumerate(t.kp_idx):
        assert np.array_equal(t.points_device[row], best[int(k)][0])
        assert t.angle_deg[row] == best[int(k)][1] and t.neighbour[row] == best[int(k)][2]


def test_pair_triangulation_is_symmetric_so_one_serves_both_frames():
    """The pipeline triangulates each neighbour pair once for both frames: that is only right if triangulating
    (a, b) and (b, a) gives the same points, angles and gate decisions, distortion and different intrinsics
    included."""
    rng = np.random.default_rng(7)
    cam_a = Camera("OPENCV", 640, 480, [500.0, 505.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.001])
    cam_b = Camera.pinhole(480.0, 470.0, 330.0, 235.0, 640, 480)
    dfc_a = Rigid3(np.eye(3), np.zeros(3))
    dfc_b = Rigid3(rotvec_to_matrix([0.01, -0.04, 0.02]), np.array([0.5, 0.03, 0.2]))
    X = np.column_stack([rng.uniform(-3, 3, 400), rng.uniform(-2, 2, 400), rng.uniform(3, 40, 400)])
    uv_a, _ = project(cam_a, dfc_a.inverse().transform(X))
    uv_b, _ = project(cam_b, dfc_b.inverse().transform(X))
    uv_a += rng.normal(0, 1.5, uv_a.shape)  # some matches fail the 4 px gate, some the angle gate
    uv_b += rng.normal(0, 1.5, uv_b.shape)
    Xab, ang_ab, ok_ab = triangulate_pair(uv_a, uv_b, cam_a, cam_b, dfc_a, dfc_b, CFG)
    Xba, ang_ba, ok_ba = triangulate_pair(uv_b, uv_a, cam_b, cam_a, dfc_b, dfc_a, CFG)
    assert 0 < ok_ab.sum() < len(ok_ab)  # both outcomes occur
    np.testing.assert_array_equal(ok_ab, ok_ba)
    np.testing.assert_allclose(Xab[ok_ab], Xba[ok_ab], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ang_ab, ang_ba, rtol=1e-9, atol=1e-9)
