"""Pose answers in every frame a client may want, from the pipeline's work frame.

The pipeline runs in a local ENU frame ``work`` at a geodetic origin near the data (never in ECEF: large
coordinates hurt PnP). From each claimed ``work_from_cam`` this module derives:

- ``ecef_from_cam`` = ``ecef_from_work @ work_from_cam`` (OpenCV camera axes);
- ``enu_from_cam`` at the response's ENU origin (OpenCV camera axes);
- the OSCP GeoPose: position (lat, lon, h above the ellipsoid) + orientation of the camera body frame
  (x forward, y left, z up) in the local ENU at the camera position, quaternion order x, y, z, w;
- the ARCore Geospatial style EUS quaternion of the camera with OpenGL axes (x right, y up, -z forward).

Quaternions of :class:`~service.api.schemas.Pose` are [qw, qx, qy, qz].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service import geodesy
from service.geometry import Rigid3, matrix_to_quat_wxyz

from . import schemas

R_CAM_FROM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
"""(3, 3) rotation from the GeoPose body frame (x forward, y left, z up) to OpenCV camera axes
(x right, y down, z forward): body x -> cam z, body y -> cam -x, body z -> cam -y."""


def pose_out(T: Rigid3) -> schemas.Pose:
    """A :class:`Rigid3` as an API pose ([qw, qx, qy, qz], metres)."""
    return schemas.Pose(rotation_wxyz=[float(v) for v in T.q_wxyz], translation=[float(v) for v in T.t])


def pose_in(p: schemas.Pose) -> Rigid3:
    """An API pose as a :class:`Rigid3` (the quaternion is normalised)."""
    return Rigid3.from_qt(p.rotation_wxyz, p.translation)


def geopose_of(ecef_from_cam: Rigid3) -> tuple[schemas.GeoPose, schemas.ArCoreGeospatialPose]:
    """GeoPose (body frame in local ENU) and ARCore-style pose (OpenGL camera in local EUS) of a camera."""
    g, R_enu_from_cam = geodesy.geodetic_pose_from_ecef(ecef_from_cam)
    q_body = matrix_to_quat_wxyz(R_enu_from_cam @ R_CAM_FROM_BODY)
    q_eus = geodesy.q_eus_from_glcam(matrix_to_quat_wxyz(R_enu_from_cam))
    pos = schemas.Geodetic(lat=float(g[0]), lon=float(g[1]), h=float(g[2]))
    geopose = schemas.GeoPose(
        position=pos,
        quaternion=schemas.GeoPoseQuaternion(
            x=float(q_body[1]), y=float(q_body[2]), z=float(q_body[3]), w=float(q_body[0])
        ),
    )
    arcore = schemas.ArCoreGeospatialPose(
        latitude=pos.lat,
        longitude=pos.lon,
        altitude=pos.h,
        eus_quaternion_xyzw=[float(q_eus[1]), float(q_eus[2]), float(q_eus[3]), float(q_eus[0])],
    )
    return geopose, arcore


class FrameConverter:
    """Converts poses of the work ENU frame to ECEF and to the response's ENU frame.

    Args:
        work_origin: [lat_deg, lon_deg, h_m] of the work ENU frame the references were given in.
        response_origin: [lat_deg, lon_deg, h_m] of the ENU frame of the ``enu_from_*`` answers.
    """

    def __init__(self, work_origin: Sequence[float], response_origin: Sequence[float]) -> None:
        self.ecef_from_work = geodesy.ecef_from_enu_transform(work_origin)
        self.enu_from_ecef = geodesy.enu_from_ecef_transform(response_origin)

    def ecef(self, work_from_x: Rigid3) -> Rigid3:
        return self.ecef_from_work @ work_from_x

    def enu(self, ecef_from_x: Rigid3) -> Rigid3:
        return self.enu_from_ecef @ ecef_from_x
