"""A Graph API image entity read as a reference: its pose and intrinsics (:func:`parse_entity_pose`), the pose
uncertainty it states (:func:`pose_sigma`) and the camera of its downloaded thumbnail
(:func:`camera_for_thumbnail`). Conventions: see :mod:`reference_cache.mapillary`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from service import geodesy
from service.geometry import matrix_to_quat_wxyz, rotvec_to_matrix
from service.localization.camera import Camera

from ..errors import ReferenceValidationError
from ..records import validate_position
from .config import EntityError, short_repr


@dataclass(frozen=True)
class MapillaryPose:
    """Parsed pose and intrinsics of an image entity (camera in units of the original image)."""

    lat: float
    lon: float
    alt: float
    q_enu_from_cam: tuple[float, float, float, float]
    f_norm: float
    k1: float
    k2: float
    compass_diff_deg: float | None
    heading_deg: float


def _num(entity: dict, key: str, required: bool = True) -> float | None:
    v = entity.get(key)
    if v is None:
        if required:
            raise EntityError("missing_field", f"missing {key}")
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise EntityError("malformed_field", f"{key} is not a number: {short_repr(v)}")
    if not math.isfinite(float(v)):
        raise EntityError("malformed_field", f"{key} is not finite: {short_repr(v)}")
    return float(v)


def parse_entity_pose(entity: dict[str, Any], max_compass_diff_deg: float | None = 30.0) -> MapillaryPose:
    """Pose + intrinsics of a Graph API image entity; raises ``EntityError(code, reason)`` when unusable."""
    ctype = entity.get("camera_type", "perspective")
    if ctype is None:
        ctype = "perspective"
    if not isinstance(ctype, str):
        raise EntityError("malformed_field", f"camera_type is not a string: {short_repr(ctype)}")
    if ctype.lower() != "perspective":
        raise EntityError(
            "unsupported_camera", f"camera_type {short_repr(ctype)}: only perspective images are supported"
        )
    geom = entity.get("computed_geometry")
    if geom is None:
        raise EntityError(
            "missing_field", "missing computed_geometry (image not reconstructed by Mapillary)"
        )
    coords = geom.get("coordinates") if isinstance(geom, dict) else None
    if (
        not isinstance(geom, dict)
        or geom.get("type") != "Point"
        or not isinstance(coords, list)
        or len(coords) < 2
        or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in coords[:2])
    ):
        raise EntityError("malformed_field", f"computed_geometry is not a GeoJSON Point: {short_repr(geom)}")
    lon, lat = float(coords[0]), float(coords[1])
    alt = _num(entity, "computed_altitude")
    try:
        lat, lon, alt = validate_position(lat, lon, alt, "computed_geometry")
    except ReferenceValidationError as exc:
        raise EntityError("malformed_field", exc.message + f" ({exc.field})") from exc
    rot = entity.get("computed_rotation")
    if rot is None:
        raise EntityError("missing_field", "missing computed_rotation")
    if (
        not isinstance(rot, list)
        or len(rot) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in rot)
    ):
        raise EntityError("malformed_field", f"computed_rotation is not 3 finite numbers: {short_repr(rot)}")
    R_cam_from_enu = rotvec_to_matrix(np.array(rot, dtype=np.float64))
    R_enu_from_cam = R_cam_from_enu.T
    heading = geodesy.heading_deg(R_enu_from_cam)
    compass = _num(entity, "computed_compass_angle", required=False)
    diff = None if compass is None else geodesy.angle_diff_deg(heading, compass)
    if diff is not None and max_compass_diff_deg is not None and diff > max_compass_diff_deg:
        raise EntityError(
            "compass_mismatch",
            f"pose heading {heading:.1f}° differs from computed_compass_angle {compass:.1f}° by {diff:.1f}°",
        )
    params = entity.get("camera_parameters")
    if (
        not isinstance(params, list)
        or len(params) not in (1, 3)
        or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in params
        )
    ):
        raise EntityError("malformed_field", f"camera_parameters is not [f, k1, k2]: {short_repr(params)}")
    f, k1, k2 = (list(map(float, params)) + [0.0, 0.0])[:3]
    if not 0.05 < f < 20.0:
        raise EntityError("malformed_field", f"normalised focal length {short_repr(f)} is not plausible (0.05..20)")
    q = matrix_to_quat_wxyz(R_enu_from_cam)
    return MapillaryPose(lat, lon, alt, tuple(float(v) for v in q), f, k1, k2, diff, heading)  # type: ignore[arg-type]


COMPUTED_POSITION_SIGMA_M = (0.5, 0.5, 0.5)  # east, north, up
COMPUTED_ORIENTATION_SIGMA_DEG = (1.0, 1.0, 1.0)  # rotation vector about east, north, up
GPS_POSITION_SIGMA_M = (3.0, 3.0, 5.0)
GPS_ORIENTATION_SIGMA_DEG = (3.0, 3.0, 5.0)
_SAME_POSITION_DEG = 1e-9


def pose_sigma(entity: dict[str, Any]) -> tuple[tuple[float, ...], tuple[float, ...], str]:
    """(position (3,) m, orientation (3,) degrees, basis) the stored reference states: ``basis`` is ``computed``
    (the SfM-registered pose) or ``original_gps`` (a computed position identical to the original GPS
    ``geometry``: not moved by any registration). See the module docstring for the numbers."""
    c = (entity.get("computed_geometry") or {}).get("coordinates") if isinstance(entity, dict) else None
    g = entity.get("geometry") if isinstance(entity, dict) else None
    g = g.get("coordinates") if isinstance(g, dict) else None
    try:
        same = (
            isinstance(c, list)
            and isinstance(g, list)
            and len(c) >= 2
            and len(g) >= 2
            and all(abs(float(a) - float(b)) <= _SAME_POSITION_DEG for a, b in zip(c[:2], g[:2], strict=False))
        )
    except (TypeError, ValueError):
        same = False
    if same:
        return GPS_POSITION_SIGMA_M, GPS_ORIENTATION_SIGMA_DEG, "original_gps"
    return COMPUTED_POSITION_SIGMA_M, COMPUTED_ORIENTATION_SIGMA_DEG, "computed"


def camera_for_thumbnail(pose: MapillaryPose, width: int, height: int) -> Camera:
    """RADIAL camera of a ``width`` x ``height`` thumbnail: f_px = f * max(W, H), principal point centred."""
    s = float(max(width, height))
    return Camera(
        "RADIAL", width, height, (pose.f_norm * s, width / 2.0 - 0.5, height / 2.0 - 0.5, pose.k1, pose.k2)
    )
