"""WGS84 geodesy: geodetic (lat, lon, h) <-> ECEF <-> local ENU, for points and for full camera poses.

Conventions (see ``../shared/docs/conventions.md``):

- Geodetic coordinates are ``[lat_deg, lon_deg, h_m]``: latitude and longitude in **degrees** on WGS84
  (EPSG:4979), ``h`` in metres **above the WGS84 ellipsoid** (not above sea level; callers must say which
  datum they have).
- ECEF is WGS84 earth-centred earth-fixed (EPSG:4978), metres.
- ENU at an origin ``(lat0, lon0, h0)`` is the local tangent frame x = east, y = north, z = up (ellipsoid
  normal), with its origin at that geodetic point. ``R_ecef_from_enu`` has columns east, north, up.
- EUS (ARCore Geospatial) is x = east, y = up, z = south: ``R_eus_from_enu = [[1,0,0],[0,0,1],[0,-1,0]]``.
- Poses are :class:`~service.geometry.Rigid3` named ``b_from_a`` (``x_b = R x_a + t``);
  camera axes are OpenCV's (x right, y down, z forward). ``ecef_from_cam.t`` is the camera centre in ECEF.
- Quaternions are ``[qw, qx, qy, qz]`` unless a name says ``xyzw``.

All point functions are vectorised: they take ``(..., 3)`` arrays (or scalars for the separate-argument
forms) and return arrays of the same leading shape. Geodetic from ECEF uses Bowring's initial value refined by
fixed-point iterations on the latitude (< 1e-12 rad from below the surface up to GEO altitudes; well below
1 µm in position).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.geometry import Rigid3, matrix_to_quat_wxyz, quat_wxyz_to_matrix

WGS84_A = 6378137.0
"""Semi-major axis (m)."""
WGS84_F = 1.0 / 298.257223563
"""Flattening."""
WGS84_B = WGS84_A * (1.0 - WGS84_F)
"""Semi-minor axis (m), 6356752.314245..."""
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
"""First eccentricity squared."""
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)
"""Second eccentricity squared."""
MEAN_EARTH_RADIUS_M = 6371008.8
"""IUGG mean radius (m), used only for approximate great-circle distances."""

R_EUS_FROM_ENU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""(3, 3) rotation taking ENU coordinates to East-Up-South (ARCore Geospatial) coordinates."""
R_GL_FROM_CV = np.diag([1.0, -1.0, -1.0])
"""(3, 3) rotation from OpenCV camera axes (x right, y down, z fwd) to OpenGL (x right, y up, -z fwd)."""


class GeodeticError(ValueError):
    """Invalid geodetic input (NaN, latitude out of range, ...); the message says which value and why."""


def _as_float_array(x: np.ndarray | Sequence[float] | float) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def validate_geodetic(lat_deg: float, lon_deg: float, h_m: float) -> None:
    """Raise :class:`GeodeticError` unless lat in [-90, 90], lon in [-180, 180], all finite, |h| < 1e7 m."""
    for name, v in (("lat", lat_deg), ("lon", lon_deg), ("h", h_m)):
        if not np.isfinite(v):
            raise GeodeticError(f"{name} must be finite, got {v!r}")
    if not -90.0 <= lat_deg <= 90.0:
        raise GeodeticError(f"lat must be in [-90, 90] degrees, got {lat_deg!r}")
    if not -180.0 <= lon_deg <= 180.0:
        raise GeodeticError(f"lon must be in [-180, 180] degrees, got {lon_deg!r}")
    if not abs(h_m) < 1e7:
        raise GeodeticError(f"h must be within +-1e7 m of the ellipsoid, got {h_m!r}")


# ----------------------------------------------------------------------------------------------- points


def ecef_from_geodetic(lat_deg, lon_deg, h_m) -> np.ndarray:
    """ECEF coordinates of geodetic points.

    Args:
        lat_deg, lon_deg, h_m: broadcastable arrays or scalars: degrees, degrees, metres above the ellipsoid.

    Returns:
        (..., 3) ECEF metres.
    """
    lat = np.radians(_as_float_array(lat_deg))
    lon = np.radians(_as_float_array(lon_deg))
    h = _as_float_array(h_m)
    sl, cl = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    x = (n + h) * cl * np.cos(lon)
    y = (n + h) * cl * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * sl
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def geodetic_from_ecef(xyz: np.ndarray | Sequence[float]) -> np.ndarray:
    """Geodetic coordinates of ECEF points.

    Args:
        xyz: (..., 3) ECEF metres.

    Returns:
        (..., 3) ``[lat_deg, lon_deg, h_m]`` (h above the ellipsoid). On the polar axis lon = 0.
    """
    p3 = _as_float_array(xyz)
    if p3.shape[-1] != 3:
        raise ValueError(f"expected (..., 3) ECEF points, got shape {p3.shape}")
    x, y, z = p3[..., 0], p3[..., 1], p3[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    # Bowring's initial parametric latitude, then fixed-point refinement of the geodetic latitude.
    beta = np.arctan2(z * WGS84_A, p * WGS84_B)
    lat = np.arctan2(z + WGS84_EP2 * WGS84_B * np.sin(beta) ** 3, p - WGS84_E2 * WGS84_A * np.cos(beta) ** 3)
    for _ in range(4):
        sl = np.sin(lat)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
        lat = np.arctan2(z + WGS84_E2 * n * sl, p)
    sl, cl = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    # Height formula stable at all latitudes (no division by cos(lat) near the poles).
    h = p * cl + z * sl - n * (1.0 - WGS84_E2 * sl * sl)
    return np.stack([np.degrees(lat), np.degrees(lon), h], axis=-1)


def R_ecef_from_enu(lat_deg, lon_deg) -> np.ndarray:
    """Rotation(s) from ENU at (lat, lon) to ECEF.

    Args:
        lat_deg, lon_deg: broadcastable arrays or scalars, degrees.

    Returns:
        (..., 3, 3) rotations whose columns are east, north, up in ECEF.
    """
    lat = np.radians(_as_float_array(lat_deg))
    lon = np.radians(_as_float_array(lon_deg))
    lat, lon = np.broadcast_arrays(lat, lon)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    zero = np.zeros_like(lat)
    east = np.stack([-so, co, zero], axis=-1)
    north = np.stack([-sl * co, -sl * so, cl], axis=-1)
    up = np.stack([cl * co, cl * so, sl], axis=-1)
    return np.stack([east, north, up], axis=-1)


def ecef_from_enu_transform(origin_geodetic: Sequence[float] | np.ndarray) -> Rigid3:
    """``ecef_from_enu`` of the ENU frame at ``origin_geodetic`` = ``[lat_deg, lon_deg, h_m]``."""
    lat0, lon0, h0 = (float(v) for v in np.asarray(origin_geodetic, dtype=np.float64).reshape(3))
    validate_geodetic(lat0, lon0, h0)
    return Rigid3(R_ecef_from_enu(lat0, lon0), ecef_from_geodetic(lat0, lon0, h0))


def enu_from_ecef_transform(origin_geodetic: Sequence[float] | np.ndarray) -> Rigid3:
    """``enu_from_ecef`` of the ENU frame at ``origin_geodetic`` = ``[lat_deg, lon_deg, h_m]``."""
    return ecef_from_enu_transform(origin_geodetic).inverse()


def enu_from_ecef_points(xyz_ecef: np.ndarray, origin_geodetic: Sequence[float] | np.ndarray) -> np.ndarray:
    """(..., 3) ENU coordinates (m) at ``origin_geodetic`` of (..., 3) ECEF points."""
    T = enu_from_ecef_transform(origin_geodetic)
    return _as_float_array(xyz_ecef) @ T.R.T + T.t


def ecef_from_enu_points(xyz_enu: np.ndarray, origin_geodetic: Sequence[float] | np.ndarray) -> np.ndarray:
    """(..., 3) ECEF coordinates of (..., 3) ENU points (m) at ``origin_geodetic``."""
    T = ecef_from_enu_transform(origin_geodetic)
    return _as_float_array(xyz_enu) @ T.R.T + T.t


def enu_from_geodetic(geodetic: np.ndarray, origin_geodetic: Sequence[float] | np.ndarray) -> np.ndarray:
    """(..., 3) ENU coordinates at ``origin_geodetic`` of (..., 3) ``[lat_deg, lon_deg, h_m]`` points."""
    g = _as_float_array(geodetic)
    return enu_from_ecef_points(ecef_from_geodetic(g[..., 0], g[..., 1], g[..., 2]), origin_geodetic)


def geodetic_from_enu(xyz_enu: np.ndarray, origin_geodetic: Sequence[float] | np.ndarray) -> np.ndarray:
    """(..., 3) ``[lat_deg, lon_deg, h_m]`` of (..., 3) ENU points (m) at ``origin_geodetic``."""
    return geodetic_from_ecef(ecef_from_enu_points(xyz_enu, origin_geodetic))


def great_circle_distance_m(lat1_deg, lon1_deg, lat2_deg, lon2_deg) -> np.ndarray:
    """Approximate horizontal distance (m) by the haversine formula on the mean sphere (error < 0.5 %).

    Vectorised over broadcastable inputs (degrees).
    """
    p1, p2 = np.radians(_as_float_array(lat1_deg)), np.radians(_as_float_array(lat2_deg))
    dl = np.radians(_as_float_array(lon2_deg) - _as_float_array(lon1_deg))
    a = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * MEAN_EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


# ----------------------------------------------------------------------------------------------- poses


def ecef_from_cam(
    lat_deg: float, lon_deg: float, h_m: float, enu_from_cam_R: np.ndarray
) -> Rigid3:
    """Camera pose in ECEF from its geodetic position and its orientation in the local ENU at that position.

    Args:
        lat_deg, lon_deg, h_m: camera centre (degrees, degrees, metres above the ellipsoid).
        enu_from_cam_R: (3, 3) rotation from OpenCV camera axes to ENU at the camera centre.

    Returns:
        ``ecef_from_cam`` (t = camera centre in ECEF).
    """
    validate_geodetic(lat_deg, lon_deg, h_m)
    R = R_ecef_from_enu(lat_deg, lon_deg) @ np.asarray(enu_from_cam_R, dtype=np.float64)
    return Rigid3(R, ecef_from_geodetic(lat_deg, lon_deg, h_m))


def ecef_from_cam_batch(geodetic: np.ndarray, enu_from_cam_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`ecef_from_cam`.

    Args:
        geodetic: (N, 3) ``[lat_deg, lon_deg, h_m]`` camera centres.
        enu_from_cam_R: (N, 3, 3) rotations camera -> local ENU at each centre.

    Returns:
        ``(R, t)``: (N, 3, 3) ``ecef_from_cam`` rotations and (N, 3) camera centres in ECEF.
    """
    g = _as_float_array(geodetic).reshape(-1, 3)
    R = R_ecef_from_enu(g[:, 0], g[:, 1]) @ _as_float_array(enu_from_cam_R).reshape(-1, 3, 3)
    return R, ecef_from_geodetic(g[:, 0], g[:, 1], g[:, 2])


def enu_from_cam_batch(
    ecef_from_cam_R: np.ndarray, ecef_from_cam_t: np.ndarray, origin_geodetic: Sequence[float] | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`enu_from_cam`: (N, 3, 3) rotations and (N, 3) camera centres in ECEF -> the same in
    the ENU frame at ``origin_geodetic``."""
    T = enu_from_ecef_transform(origin_geodetic)
    R = _as_float_array(ecef_from_cam_R).reshape(-1, 3, 3)
    t = _as_float_array(ecef_from_cam_t).reshape(-1, 3)
    return T.R @ R, t @ T.R.T + T.t


def geodetic_pose_from_ecef(ecef_from_cam_pose: Rigid3) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`ecef_from_cam`.

    Returns:
        ``(geodetic, enu_from_cam_R)``: (3,) ``[lat_deg, lon_deg, h_m]`` of the camera centre and the (3, 3)
        rotation from camera axes to the local ENU at that centre.
    """
    g = geodetic_from_ecef(ecef_from_cam_pose.t)
    R = R_ecef_from_enu(g[0], g[1]).T @ ecef_from_cam_pose.R
    return g, R


def enu_from_cam(ecef_from_cam_pose: Rigid3, origin_geodetic: Sequence[float] | np.ndarray) -> Rigid3:
    """Camera pose in the ENU frame at ``origin_geodetic`` (world = that ENU), from its ``ecef_from_cam``."""
    return enu_from_ecef_transform(origin_geodetic) @ ecef_from_cam_pose


def ecef_from_cam_of_enu_pose(
    enu_from_cam_pose: Rigid3, origin_geodetic: Sequence[float] | np.ndarray
) -> Rigid3:
    """``ecef_from_cam`` of a camera pose given in the ENU frame at ``origin_geodetic``."""
    return ecef_from_enu_transform(origin_geodetic) @ enu_from_cam_pose


# ----------------------------------------------------------------------------------------------- orientations


def q_ecef_from_cam(lat_deg: float, lon_deg: float, q_enu_from_cam_wxyz: Sequence[float]) -> np.ndarray:
    """(4,) ``[qw,qx,qy,qz]`` of ``ecef_from_cam`` from the local-ENU orientation ``enu_from_cam``."""
    R = R_ecef_from_enu(lat_deg, lon_deg) @ quat_wxyz_to_matrix(q_enu_from_cam_wxyz)
    return matrix_to_quat_wxyz(R)


def q_enu_from_cam(lat_deg: float, lon_deg: float, q_ecef_from_cam_wxyz: Sequence[float]) -> np.ndarray:
    """(4,) ``[qw,qx,qy,qz]`` of ``enu_from_cam`` (local ENU at lat, lon) from the ECEF orientation."""
    R = R_ecef_from_enu(lat_deg, lon_deg).T @ quat_wxyz_to_matrix(q_ecef_from_cam_wxyz)
    return matrix_to_quat_wxyz(R)


def eus_from_enu_rotation(enu_from_x_R: np.ndarray) -> np.ndarray:
    """(3, 3) ``eus_from_x`` of an ``enu_from_x`` rotation (``R_EUS_FROM_ENU @ R``)."""
    return R_EUS_FROM_ENU @ np.asarray(enu_from_x_R, dtype=np.float64)


def enu_from_eus_rotation(eus_from_x_R: np.ndarray) -> np.ndarray:
    """(3, 3) ``enu_from_x`` of an ``eus_from_x`` rotation."""
    return R_EUS_FROM_ENU.T @ np.asarray(eus_from_x_R, dtype=np.float64)


def q_eus_from_glcam(q_enu_from_cam_wxyz: Sequence[float]) -> np.ndarray:
    """ARCore Geospatial style orientation: (4,) ``[qw,qx,qy,qz]`` of EUS-from-OpenGL-camera.

    Args:
        q_enu_from_cam_wxyz: ``enu_from_cam`` with OpenCV camera axes.
    """
    R = R_EUS_FROM_ENU @ quat_wxyz_to_matrix(q_enu_from_cam_wxyz) @ R_GL_FROM_CV.T
    return matrix_to_quat_wxyz(R)


def q_enu_from_cam_of_eus_glcam(q_eus_from_glcam_wxyz: Sequence[float]) -> np.ndarray:
    """Inverse of :func:`q_eus_from_glcam`: (4,) ``enu_from_cam`` (OpenCV camera axes)."""
    R = R_EUS_FROM_ENU.T @ quat_wxyz_to_matrix(q_eus_from_glcam_wxyz) @ R_GL_FROM_CV
    return matrix_to_quat_wxyz(R)


def heading_deg(enu_from_cam_R: np.ndarray) -> float:
    """Compass heading (degrees clockwise from north, [0, 360)) of the viewing direction (+z) in ENU."""
    d = np.asarray(enu_from_cam_R, dtype=np.float64) @ np.array([0.0, 0.0, 1.0])
    return float(np.degrees(np.arctan2(d[0], d[1])) % 360.0)


def angle_diff_deg(a_deg: float, b_deg: float) -> float:
    """Smallest absolute difference of two angles (degrees), in [0, 180]."""
    d = (float(a_deg) - float(b_deg)) % 360.0
    return min(d, 360.0 - d)
