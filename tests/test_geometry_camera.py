"""Rotations, rigid transforms, pose errors and camera models of the localization core."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.geometry import (
    Rigid3,
    is_rotation,
    matrix_to_quat_wxyz,
    matrix_to_rotvec,
    pose_errors,
    quat_wxyz_to_matrix,
    rotation_angle_deg,
    rotvec_to_matrix,
)
from service.localization.camera import (
    CAMERA_MODELS,
    UNSUPPORTED_MODELS,
    Camera,
    CameraError,
    image_to_normalized,
    image_to_rays,
    project,
)


def random_rotations(n: int, seed: int = 0) -> list[np.ndarray]:
    return list(Rotation.random(n, random_state=seed).as_matrix())


def random_rigid(rng: np.random.Generator) -> Rigid3:
    return Rigid3(Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix(), rng.normal(0, 5, 3))


# ------------------------------------------------------------------------------------------------ quaternions


def test_quaternion_is_wxyz_hamilton() -> None:
    # 90 degrees about +z: [cos 45, 0, 0, sin 45] rotates x onto y (right-handed, scalar first)
    s = math.sqrt(0.5)
    R = quat_wxyz_to_matrix([s, 0, 0, s])
    assert np.allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # 90 degrees about +x: y onto z
    assert np.allclose(quat_wxyz_to_matrix([s, s, 0, 0]) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    assert np.allclose(quat_wxyz_to_matrix([1, 0, 0, 0]), np.eye(3))
    # agrees with scipy (which is xyzw)
    for q_xyzw in Rotation.random(20, random_state=1).as_quat():
        q_wxyz = np.roll(q_xyzw, 1)
        assert np.allclose(quat_wxyz_to_matrix(q_wxyz), Rotation.from_quat(q_xyzw).as_matrix(), atol=1e-12)


def test_quaternion_sign_and_normalisation() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        q = rng.normal(size=4)
        R = quat_wxyz_to_matrix(q)
        assert is_rotation(R, 1e-12)
        assert np.allclose(quat_wxyz_to_matrix(-q), R, atol=1e-12)  # q and -q: the same rotation
        assert np.allclose(quat_wxyz_to_matrix(3.7 * q), R, atol=1e-12)  # normalised first
        back = matrix_to_quat_wxyz(R)
        assert back[0] >= 0 and abs(np.linalg.norm(back) - 1) < 1e-12
        qn = q / np.linalg.norm(q)
        assert np.allclose(back, qn if qn[0] >= 0 else -qn, atol=1e-9)


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 0]])
def test_invalid_quaternion_raises(bad) -> None:
    with pytest.raises(ValueError):
        quat_wxyz_to_matrix(bad)


def test_matrix_quaternion_round_trip_all_branches() -> None:
    Rs = random_rotations(200, seed=3)
    # trace <= 0 branches: rotations by (nearly) 180 degrees about each axis and a diagonal
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 1, 1]):
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        Rs += [rotvec_to_matrix(a * np.pi), rotvec_to_matrix(a * (np.pi - 1e-6)), rotvec_to_matrix(a * 2.5)]
    for R in Rs:
        q = matrix_to_quat_wxyz(R)
        assert q[0] >= 0
        assert np.allclose(quat_wxyz_to_matrix(q), R, atol=1e-9)


def test_rotvec_round_trip_and_angle() -> None:
    rng = np.random.default_rng(4)
    for _ in range(100):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, np.pi - 1e-3)
        rv = axis * angle
        R = rotvec_to_matrix(rv)
        assert np.allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
        assert np.allclose(matrix_to_rotvec(R), rv, atol=1e-9)
        assert abs(rotation_angle_deg(R) - np.degrees(angle)) < 1e-6
    assert np.allclose(rotvec_to_matrix(np.zeros(3)), np.eye(3))
    assert np.allclose(matrix_to_rotvec(np.eye(3)), 0)
    tiny = np.array([1e-9, -2e-9, 3e-9])
    assert np.allclose(matrix_to_rotvec(rotvec_to_matrix(tiny)), tiny, atol=1e-15)


# ------------------------------------------------------------------------------------------------ Rigid3


def test_rigid_compose_inverse_transform() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        c_from_b, b_from_a = random_rigid(rng), random_rigid(rng)
        X = rng.normal(0, 3, (10, 3))
        c_from_a = c_from_b @ b_from_a
        assert np.allclose(c_from_a.transform(X), c_from_b.transform(b_from_a.transform(X)), atol=1e-10)
        assert np.allclose(c_from_a.matrix(), c_from_b.matrix() @ b_from_a.matrix(), atol=1e-10)
        inv = b_from_a.inverse()
        assert np.allclose((inv @ b_from_a).matrix(), np.eye(4), atol=1e-10)
        assert np.allclose(inv.transform(b_from_a.transform(X)), X, atol=1e-10)
        assert np.allclose(inv.matrix(), np.linalg.inv(b_from_a.matrix()), atol=1e-10)
        # x_b = R x_a + t
        assert np.allclose(b_from_a.transform(X), X @ b_from_a.R.T + b_from_a.t)
        assert b_from_a.is_valid()


def test_rigid_qt7_and_matrix_constructors() -> None:
    rng = np.random.default_rng(6)
    T = random_rigid(rng)
    qt = T.to_qt7()
    assert qt.shape == (7,) and qt[0] >= 0 and np.allclose(qt[4:], T.t)
    T2 = Rigid3.from_qt7(qt)
    assert np.allclose(T2.matrix(), T.matrix(), atol=1e-12)
    assert np.allclose(Rigid3.from_qt(-qt[:4], qt[4:]).R, T.R, atol=1e-12)
    assert np.allclose(Rigid3.from_matrix(T.matrix()).matrix(), T.matrix())
    assert np.allclose(Rigid3.from_matrix(T.matrix()[:3]).matrix(), T.matrix())
    assert np.allclose(Rigid3.identity().matrix(), np.eye(4))
    # world_from_cam.t is the camera centre: cam_from_world maps it to the origin
    cam_from_world = T
    centre = cam_from_world.inverse().t
    assert np.allclose(cam_from_world.transform(centre[None])[0], 0, atol=1e-10)


def test_rigid_validity() -> None:
    assert not Rigid3(np.diag([1.0, 1.0, -1.0]), np.zeros(3)).is_valid()  # reflection
    assert not Rigid3(2 * np.eye(3), np.zeros(3)).is_valid()
    assert not Rigid3(np.eye(3), [np.nan, 0, 0]).is_valid()
    assert not is_rotation(np.full((3, 3), np.nan))


def test_pose_errors_known_offsets() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        gt = random_rigid(rng)
        d = rng.normal(size=3)
        d *= 0.37 / np.linalg.norm(d)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        wfc = gt.inverse()
        est = Rigid3(wfc.R @ rotvec_to_matrix(axis * np.radians(2.5)), wfc.t + d).inverse()
        dt, dr = pose_errors(est, gt)
        assert abs(dt - 0.37) < 1e-9
        assert abs(dr - 2.5) < 1e-6
        # symmetric, zero on itself
        assert np.allclose(pose_errors(gt, est), (dt, dr), atol=1e-6)
        # arccos((trace - 1) / 2), as score.py computes it, resolves ~1e-5 deg near zero
        assert np.allclose(pose_errors(gt, gt), (0.0, 0.0), atol=1e-5)
    # translation error is the camera-centre distance, not the difference of cam_from_world.t
    gt = Rigid3(rotvec_to_matrix([0, 0, np.pi / 2]), [1.0, 0, 0])
    est = Rigid3(gt.R, [1.0, 0.5, 0])
    assert abs(pose_errors(est, gt)[0] - 0.5) < 1e-12


# ------------------------------------------------------------------------------------------------ cameras

W, H = 640, 480
CAMS = {
    "SIMPLE_PINHOLE": Camera("SIMPLE_PINHOLE", W, H, (500.0, 319.5, 239.5)),
    "PINHOLE": Camera("PINHOLE", W, H, (510.0, 495.0, 322.0, 236.0)),
    "SIMPLE_RADIAL": Camera("SIMPLE_RADIAL", W, H, (500.0, 319.5, 239.5, -0.08)),
    "RADIAL": Camera("RADIAL", W, H, (500.0, 319.5, 239.5, -0.08, 0.01)),
    "OPENCV": Camera("OPENCV", W, H, (505.0, 498.0, 321.0, 241.0, -0.1, 0.02, 0.0008, -0.0005)),
}


def points_in_view(cam: Camera, n: int, rng: np.random.Generator, margin: float = 0.9) -> np.ndarray:
    """(n, 3) camera-frame points whose undistorted normalised coordinates lie within the image (roughly)."""
    fx, fy = cam.focal_xy
    x = rng.uniform(-margin, margin, n) * (W / 2) / fx
    y = rng.uniform(-margin, margin, n) * (H / 2) / fy
    z = rng.uniform(1.0, 30.0, n)
    return np.stack([x * z, y * z, z], axis=1)


@pytest.mark.parametrize("model", sorted(CAMS))
def test_project_then_normalize_round_trip(model: str) -> None:
    cam = CAMS[model]
    rng = np.random.default_rng(8)
    X = points_in_view(cam, 300, rng)
    uv, front = project(cam, X)
    assert front.all()
    xy = image_to_normalized(cam, uv)
    assert np.allclose(xy, X[:, :2] / X[:, 2:], atol=1e-9), np.abs(xy - X[:, :2] / X[:, 2:]).max()
    rays = image_to_rays(cam, uv)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1)
    assert np.allclose(rays, X / np.linalg.norm(X, axis=1, keepdims=True), atol=1e-9)


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "RADIAL", "OPENCV"])
def test_distorted_projection_matches_opencv_and_differs_from_pinhole(model: str) -> None:
    cam = CAMS[model]
    assert cam.is_distorted
    rng = np.random.default_rng(9)
    X = points_in_view(cam, 100, rng)
    uv, _ = project(cam, X)
    ref, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    assert np.allclose(uv, ref.reshape(-1, 2), atol=1e-8)
    fx, fy = cam.focal_xy
    cx, cy = cam.principal_point
    pin, _ = project(Camera("PINHOLE", W, H, (fx, fy, cx, cy)), X)
    d = np.linalg.norm(uv - pin, axis=1)
    assert d.max() > 5.0  # the distortion is really applied (corners move by pixels)


def test_camera_parameter_orders() -> None:
    c = CAMS["OPENCV"]
    assert c.focal_xy == (505.0, 498.0) and c.principal_point == (321.0, 241.0)
    assert np.allclose(c.dist_coeffs, [-0.1, 0.02, 0.0008, -0.0005])
    assert np.allclose(c.K, [[505, 0, 321], [0, 498, 241], [0, 0, 1]])
    r = CAMS["RADIAL"]
    assert r.focal_xy == (500.0, 500.0) and r.principal_point == (319.5, 239.5)
    assert np.allclose(r.dist_coeffs, [-0.08, 0.01, 0, 0])
    assert np.allclose(CAMS["SIMPLE_RADIAL"].dist_coeffs, [-0.08, 0, 0, 0])
    assert not CAMS["PINHOLE"].is_distorted and not CAMS["SIMPLE_PINHOLE"].is_distorted
    assert Camera("simple_radial", W, H, (500.0, 319.5, 239.5, 0.0)).model == "SIMPLE_RADIAL"
    for cam in CAMS.values():
        assert Camera.from_dict(cam.to_dict()) == cam


def test_points_behind_are_flagged() -> None:
    cam = CAMS["PINHOLE"]
    _, front = project(cam, np.array([[0, 0, 5.0], [0, 0, -5.0], [1, 1, 0.0]]))
    assert front.tolist() == [True, False, False]
    assert image_to_normalized(cam, np.zeros((0, 2))).shape == (0, 2)


def test_scaled_camera_keeps_pixel_centre_convention() -> None:
    cam = CAMS["PINHOLE"]
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    X = points_in_view(cam, 20, np.random.default_rng(10))
    uv, _ = project(cam, X)
    uv2, _ = project(half, X)
    assert np.allclose(uv2, (uv + 0.5) * 0.5 - 0.5, atol=1e-9)


@pytest.mark.parametrize(
    "model, params, match",
    [
        ("FOO", (500.0, 320.0, 240.0), "unknown camera model"),
        ("OPENCV_FISHEYE", (500.0, 500.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0), "fisheye"),
        ("SIMPLE_RADIAL_FISHEYE", (500.0, 320.0, 240.0, 0.0), "fisheye"),
        ("EQUIRECTANGULAR", (500.0, 320.0, 240.0), "spherical"),
        ("SPHERICAL", (500.0, 320.0, 240.0), "spherical"),
        ("PINHOLE", (0.0, 500.0, 320.0, 240.0), "focal length must be positive"),
        ("SIMPLE_RADIAL", (-1.0, 320.0, 240.0, 0.0), "focal length must be positive"),
        ("PINHOLE", (500.0, 500.0, 320.0), "takes 4 params, got 3"),
        ("OPENCV", (500.0, 500.0, 320.0, 240.0, 0.0), "takes 8 params, got 5"),
        ("PINHOLE", (500.0, np.nan, 320.0, 240.0), "finite"),
        ("RADIAL", (500.0, 320.0, 240.0, np.inf, 0.0), "finite"),
    ],
)
def test_camera_validation_errors(model: str, params: tuple, match: str) -> None:
    with pytest.raises(CameraError, match=match):
        Camera(model, W, H, params)


def test_camera_validation_size_and_error_type() -> None:
    with pytest.raises(CameraError, match="image size"):
        Camera("PINHOLE", 0, H, (500.0, 500.0, 320.0, 240.0))
    assert issubclass(CameraError, ValueError)
    # every unsupported model is rejected with its own reason, never as "unknown"
    for model, reason in UNSUPPORTED_MODELS.items():
        with pytest.raises(CameraError) as exc:
            Camera(model, W, H, (500.0, 320.0, 240.0))
        assert reason in str(exc.value) and "unknown" not in str(exc.value)
    assert set(CAMERA_MODELS).isdisjoint(UNSUPPORTED_MODELS)
