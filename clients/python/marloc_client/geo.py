"""Pure-Python WGS84 geodesy and rigid transforms (no numpy: the client installs with requests only).

Rotations are 3x3 nested lists; a pose is ``(R, t)`` named ``b_from_a`` (x_b = R x_a + t); quaternions are
[qw, qx, qy, qz]. ENU at (lat0, lon0, h0): x east, y north, z up; heights above the WGS84 ellipsoid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

A = 6378137.0
F = 1.0 / 298.257223563
B = A * (1.0 - F)
E2 = F * (2.0 - F)
EP2 = E2 / (1.0 - E2)

Mat = list[list[float]]
Vec = list[float]
Pose = tuple[Mat, Vec]


def matmul(a: Mat, b: Mat) -> Mat:
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def matvec(a: Mat, v: Sequence[float]) -> Vec:
    return [sum(a[i][k] * v[k] for k in range(3)) for i in range(3)]


def transpose(a: Mat) -> Mat:
    return [[a[j][i] for j in range(3)] for i in range(3)]


def compose(ab: Pose, bc: Pose) -> Pose:
    """``a_from_b @ b_from_c`` = ``a_from_c``."""
    R = matmul(ab[0], bc[0])
    t = [x + y for x, y in zip(matvec(ab[0], bc[1]), ab[1], strict=True)]
    return R, t


def inverse(ab: Pose) -> Pose:
    Rt = transpose(ab[0])
    return Rt, [-x for x in matvec(Rt, ab[1])]


def quat_to_matrix(q: Sequence[float]) -> Mat:
    """[qw, qx, qy, qz] (normalised first) -> 3x3 rotation."""
    n = math.sqrt(sum(v * v for v in q))
    w, x, y, z = (v / n for v in q)
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def matrix_to_quat(R: Mat) -> Vec:
    """3x3 rotation -> [qw, qx, qy, qz] with qw >= 0."""
    tr = R[0][0] + R[1][1] + R[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2][1] - R[1][2]) / s, (R[0][2] - R[2][0]) / s, (R[1][0] - R[0][1]) / s]
    elif R[0][0] > R[1][1] and R[0][0] > R[2][2]:
        s = math.sqrt(1.0 + R[0][0] - R[1][1] - R[2][2]) * 2
        q = [(R[2][1] - R[1][2]) / s, 0.25 * s, (R[0][1] + R[1][0]) / s, (R[0][2] + R[2][0]) / s]
    elif R[1][1] > R[2][2]:
        s = math.sqrt(1.0 + R[1][1] - R[0][0] - R[2][2]) * 2
        q = [(R[0][2] - R[2][0]) / s, (R[0][1] + R[1][0]) / s, 0.25 * s, (R[1][2] + R[2][1]) / s]
    else:
        s = math.sqrt(1.0 + R[2][2] - R[0][0] - R[1][1]) * 2
        q = [(R[1][0] - R[0][1]) / s, (R[0][2] + R[2][0]) / s, (R[1][2] + R[2][1]) / s, 0.25 * s]
    n = math.sqrt(sum(v * v for v in q))
    q = [v / n for v in q]
    return q if q[0] >= 0 else [-v for v in q]


def ecef_from_geodetic(lat: float, lon: float, h: float) -> Vec:
    la, lo = math.radians(lat), math.radians(lon)
    n = A / math.sqrt(1 - E2 * math.sin(la) ** 2)
    return [
        (n + h) * math.cos(la) * math.cos(lo),
        (n + h) * math.cos(la) * math.sin(lo),
        (n * (1 - E2) + h) * math.sin(la),
    ]


def geodetic_from_ecef(p: Sequence[float]) -> Vec:
    """[lat_deg, lon_deg, h_m] of an ECEF point (Bowring start + fixed-point iterations)."""
    x, y, z = p
    r = math.hypot(x, y)
    lon = math.atan2(y, x)
    beta = math.atan2(z * A, r * B)
    lat = math.atan2(z + EP2 * B * math.sin(beta) ** 3, r - E2 * A * math.cos(beta) ** 3)
    for _ in range(5):
        sl = math.sin(lat)
        n = A / math.sqrt(1 - E2 * sl * sl)
        lat = math.atan2(z + E2 * n * sl, r)
    sl, cl = math.sin(lat), math.cos(lat)
    n = A / math.sqrt(1 - E2 * sl * sl)
    h = r * cl + z * sl - n * (1 - E2 * sl * sl)
    return [math.degrees(lat), math.degrees(lon), h]


def R_ecef_from_enu(lat: float, lon: float) -> Mat:
    la, lo = math.radians(lat), math.radians(lon)
    sl, cl, so, co = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
    east, north, up = [-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]
    return [[east[i], north[i], up[i]] for i in range(3)]


def ecef_from_enu(origin: Sequence[float]) -> Pose:
    """``ecef_from_enu`` of the ENU frame at origin [lat_deg, lon_deg, h_m]."""
    return R_ecef_from_enu(origin[0], origin[1]), ecef_from_geodetic(*origin)


def pose_from_api(p: dict) -> Pose:
    """An API pose ``{"rotation_wxyz", "translation"}`` as (R, t)."""
    return quat_to_matrix(p["rotation_wxyz"]), [float(v) for v in p["translation"]]


def geo_register(world_from_cam: Pose, anchor: Sequence[float]) -> tuple[Vec, Vec]:
    """A scene pose with world = ENU at ``anchor`` -> (camera [lat, lon, h], q_enu_from_cam at the camera).

    The same convention as the cache's scene ingest: the scene's x/y/z are declared east/north/up at the
    anchor.
    """
    ecef_from_cam = compose(ecef_from_enu(anchor), world_from_cam)
    g = geodetic_from_ecef(ecef_from_cam[1])
    R = matmul(transpose(R_ecef_from_enu(g[0], g[1])), ecef_from_cam[0])
    return g, matrix_to_quat(R)


def scene_cam_from_world(ecef_from_cam: Pose, anchor: Sequence[float]) -> Pose:
    """``cam_from_world`` in a scene frame declared ENU at ``anchor``, from an ``ecef_from_cam`` answer."""
    world_from_cam = compose(inverse(ecef_from_enu(anchor)), ecef_from_cam)
    return inverse(world_from_cam)
