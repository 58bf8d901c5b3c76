"""WGS84 geodesy: round trips, known values, and agreement with pyproj (EPSG:4979 <-> EPSG:4978)."""

from __future__ import annotations

import numpy as np
import pytest
from _infra import module

from service import geodesy as G
from service.geometry import Rigid3, matrix_to_quat_wxyz, matrix_to_rotvec, quat_wxyz_to_matrix


def rot_err_rad(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle (rad) of R1 R2ᵀ, precise near zero (arccos of the trace is not)."""
    return float(np.linalg.norm(matrix_to_rotvec(R1 @ R2.T)))


def _random_geodetic(rng: np.random.Generator, n: int, h_range=(-500.0, 9000.0)) -> np.ndarray:
    lat = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))
    lon = rng.uniform(-180, 180, n)
    h = rng.uniform(*h_range, n)
    return np.stack([lat, lon, h], axis=1)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_wxyz_to_matrix(q / np.linalg.norm(q))


def test_known_values():
    np.testing.assert_allclose(G.ecef_from_geodetic(0, 0, 0), [G.WGS84_A, 0, 0], atol=1e-9)
    np.testing.assert_allclose(G.ecef_from_geodetic(0, 90, 0), [0, G.WGS84_A, 0], atol=1e-8)
    np.testing.assert_allclose(G.ecef_from_geodetic(0, 180, 0), [-G.WGS84_A, 0, 0], atol=1e-8)
    np.testing.assert_allclose(G.ecef_from_geodetic(90, 0, 0), [0, 0, 6356752.314245], atol=1e-6)
    np.testing.assert_allclose(G.ecef_from_geodetic(-90, 0, 0), [0, 0, -6356752.314245], atol=1e-6)
    np.testing.assert_allclose(G.ecef_from_geodetic(0, 0, 100_000), [G.WGS84_A + 100_000, 0, 0], atol=1e-9)
    np.testing.assert_allclose(G.ecef_from_geodetic(90, 0, 1e5), [0, 0, 6356752.314245 + 1e5], atol=1e-6)
    # inverse at the same points
    np.testing.assert_allclose(G.geodetic_from_ecef([G.WGS84_A, 0, 0]), [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(G.geodetic_from_ecef([0, 0, G.WGS84_B + 100_000]), [90, 0, 100_000], atol=1e-7)
    np.testing.assert_allclose(G.geodetic_from_ecef([0, 0, -G.WGS84_B]), [-90, 0, 0], atol=1e-7)
    g = G.geodetic_from_ecef([G.WGS84_A + 100_000, 0, 0])
    np.testing.assert_allclose(g, [0, 0, 100_000], atol=1e-9)
    assert G.WGS84_B == pytest.approx(6356752.314245, abs=1e-6)


def test_enu_axes_at_equator_prime_meridian():
    R = G.R_ecef_from_enu(0.0, 0.0)
    # east = +Y, north = +Z, up = +X
    np.testing.assert_allclose(R, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    # at the north pole, lon 0: east = +Y, north = -X, up = +Z
    np.testing.assert_allclose(G.R_ecef_from_enu(90.0, 0.0), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_point_round_trips_sub_millimetre():
    rng = np.random.default_rng(0)
    g = _random_geodetic(rng, 20000, h_range=(-1e4, 1e5))
    g = np.concatenate([g, [[90, 0, 0], [-90, 10, 50], [0, 180, 0], [0, -180, 0], [89.9999999, 45, 1]]])
    x = G.ecef_from_geodetic(g[:, 0], g[:, 1], g[:, 2])
    g2 = G.geodetic_from_ecef(x)
    x2 = G.ecef_from_geodetic(g2[:, 0], g2[:, 1], g2[:, 2])
    assert np.max(np.linalg.norm(x2 - x, axis=1)) < 1e-6  # < 1 µm
    assert np.max(np.abs(g2[:, 2] - g[:, 2])) < 1e-6
    assert np.max(np.abs(np.radians(g2[:, 0] - g[:, 0]))) < 1e-12
    # longitude difference only matters away from the poles
    away = np.abs(g[:, 0]) < 89.9
    dlon = (g2[away, 1] - g[away, 1] + 180) % 360 - 180
    assert np.max(np.abs(np.radians(dlon))) < 1e-12


def test_enu_round_trip_and_local_values():
    origin = [47.3769, 8.5417, 408.0]
    rng = np.random.default_rng(1)
    enu = rng.uniform(-5000, 5000, (1000, 3))
    g = G.geodetic_from_enu(enu, origin)
    enu2 = G.enu_from_geodetic(g, origin)
    assert np.max(np.abs(enu2 - enu)) < 1e-6
    np.testing.assert_allclose(G.enu_from_geodetic(np.array(origin), origin), 0, atol=1e-8)
    # 100 m up from the origin is +100 m along ENU z
    up = G.enu_from_geodetic(np.array([origin[0], origin[1], origin[2] + 100]), origin)
    np.testing.assert_allclose(up, [0, 0, 100], atol=1e-8)
    # a small step north: ~111 km per degree of latitude at mid latitudes
    north = G.enu_from_geodetic(np.array([origin[0] + 0.001, origin[1], origin[2]]), origin)
    assert north[1] == pytest.approx(111.2, abs=0.5) and abs(north[0]) < 1e-6


def test_pose_round_trips():
    rng = np.random.default_rng(2)
    for g in _random_geodetic(rng, 200):
        R = _random_rotation(rng)
        T = G.ecef_from_cam(g[0], g[1], g[2], R)
        g2, R2 = G.geodetic_pose_from_ecef(T)
        np.testing.assert_allclose(G.ecef_from_geodetic(*g2), T.t, atol=1e-6)
        assert rot_err_rad(R2, R) < 1e-9
        # camera viewing direction in ECEF equals the ENU direction rotated by R_ecef_from_enu
        d_enu = R @ [0, 0, 1.0]
        np.testing.assert_allclose(T.R @ [0, 0, 1.0], G.R_ecef_from_enu(g[0], g[1]) @ d_enu, atol=1e-12)
        # ENU at some origin and back
        origin = g + [0.01, -0.01, 10]
        E = G.enu_from_cam(T, origin)
        T2 = G.ecef_from_cam_of_enu_pose(E, origin)
        assert np.linalg.norm(T2.t - T.t) < 1e-6
        assert rot_err_rad(T2.R, T.R) < 1e-9


def test_pose_batch_matches_scalar():
    rng = np.random.default_rng(3)
    g = _random_geodetic(rng, 50)
    Rs = np.stack([_random_rotation(rng) for _ in range(50)])
    R, t = G.ecef_from_cam_batch(g, Rs)
    origin = [10.0, 20.0, 30.0]
    Re, te = G.enu_from_cam_batch(R, t, origin)
    for i in range(50):
        T = G.ecef_from_cam(*g[i], Rs[i])
        np.testing.assert_allclose(R[i], T.R, atol=1e-14)
        np.testing.assert_allclose(t[i], T.t, atol=1e-8)
        E = G.enu_from_cam(T, origin)
        np.testing.assert_allclose(Re[i], E.R, atol=1e-14)
        np.testing.assert_allclose(te[i], E.t, atol=1e-7)


def test_quaternion_helpers():
    rng = np.random.default_rng(4)
    for _ in range(50):
        lat, lon = rng.uniform(-89, 89), rng.uniform(-180, 180)
        q = matrix_to_quat_wxyz(_random_rotation(rng))
        qe = G.q_ecef_from_cam(lat, lon, q)
        q2 = G.q_enu_from_cam(lat, lon, qe)
        assert min(np.linalg.norm(q2 - q), np.linalg.norm(q2 + q)) < 1e-12
        qg = G.q_eus_from_glcam(q)
        q3 = G.q_enu_from_cam_of_eus_glcam(qg)
        assert min(np.linalg.norm(q3 - q), np.linalg.norm(q3 + q)) < 1e-12


def test_eus_and_heading():
    # A camera looking north, level, upright (OpenCV: z fwd = north, x right = east, y down = -up).
    R_enu_from_cam = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    assert G.heading_deg(R_enu_from_cam) == pytest.approx(0.0)
    # In EUS with OpenGL camera axes: x right = east, y up = up, -z fwd = north => z = south: identity.
    q = G.q_eus_from_glcam(matrix_to_quat_wxyz(R_enu_from_cam))
    np.testing.assert_allclose(np.abs(q), [1, 0, 0, 0], atol=1e-12)
    # looking east: heading 90
    R_east = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    assert G.heading_deg(R_east) == pytest.approx(90.0)
    assert G.angle_diff_deg(359, 1) == pytest.approx(2.0)


def test_validation():
    with pytest.raises(G.GeodeticError, match="lat"):
        G.ecef_from_cam(91.0, 0, 0, np.eye(3))
    with pytest.raises(G.GeodeticError, match="finite"):
        G.ecef_from_cam(float("nan"), 0, 0, np.eye(3))
    with pytest.raises(G.GeodeticError, match="lon"):
        G.enu_from_ecef_transform([0, 181, 0])


def test_great_circle_distance():
    assert G.great_circle_distance_m(0, 0, 0, 1) == pytest.approx(111195, rel=1e-3)
    assert G.great_circle_distance_m(10, 10, 10, 10) == 0.0


def test_agrees_with_pyproj():
    pyproj = module("pyproj", "pyproj is the independent oracle")
    to_ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    to_geo = pyproj.Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
    rng = np.random.default_rng(5)
    g = _random_geodetic(rng, 5000, h_range=(-1000, 100_000))
    x_ref = np.stack(to_ecef.transform(g[:, 1], g[:, 0], g[:, 2]), axis=1)
    x = G.ecef_from_geodetic(g[:, 0], g[:, 1], g[:, 2])
    assert np.max(np.linalg.norm(x - x_ref, axis=1)) < 1e-3
    lon_ref, lat_ref, h_ref = to_geo.transform(x[:, 0], x[:, 1], x[:, 2])
    g2 = G.geodetic_from_ecef(x)
    assert np.max(np.abs(g2[:, 0] - lat_ref)) < 1e-9  # degrees, ~0.1 mm
    dlon = (g2[:, 1] - lon_ref + 180) % 360 - 180
    assert np.max(np.abs(dlon)) < 1e-9
    assert np.max(np.abs(g2[:, 2] - h_ref)) < 1e-3


def test_rigid_consistency_with_enu_points():
    origin = [-33.9, 151.2, 20.0]
    T = G.ecef_from_enu_transform(origin)
    pts = np.random.default_rng(6).normal(size=(10, 3)) * 100
    np.testing.assert_allclose(T.transform(pts), G.ecef_from_enu_points(pts, origin), atol=1e-9)
    assert isinstance(G.enu_from_ecef_transform(origin), Rigid3)
