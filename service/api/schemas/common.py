"""Request and response models of the ``/v1`` API (pydantic; they generate ``openapi.yaml``).

Frames and axes, everywhere in this API:

- A pose named ``b_from_a`` maps points from frame ``a`` to frame ``b``: ``x_b = R x_a + t``;
``rotation_wxyz`` is
  R as a unit quaternion **[qw, qx, qy, qz]** and ``translation`` is t in metres. So
  ``ecef_from_cam.translation``
  is the camera centre in ECEF.
- Camera axes are OpenCV's (x right, y down, z forward) unless a field says otherwise (GeoPose uses the body
frame
  x forward / y left / z up; the ARCore-style quaternion uses OpenGL camera axes x right / y up / -z forward).
- ``device`` is the client's own VIO tracking frame (whatever it is; gravity-aligned on real devices).
- ECEF is WGS84 earth-centred earth-fixed (EPSG:4978). ENU is east/north/up at a stated geodetic origin.
- Geodetic positions are WGS84 latitude/longitude in degrees and ``h`` in metres **above the ellipsoid**.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

MAX_FRAMES = 32
"""Frames of one localize batch, enforced by the schema (a server's ``max_frames`` may only lower it)."""

Quat = list[FiniteFloat]
Vec3 = list[FiniteFloat]


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------------------------- common parts


class Pose(StrictModel):
    """A rigid transform ``b_from_a`` (``x_b = R x_a + t``); the field holding it names ``b`` and ``a``."""

    rotation_wxyz: Quat = Field(
        min_length=4, max_length=4, description="R as a unit quaternion [qw, qx, qy, qz] (Hamilton)."
    )
    translation: Vec3 = Field(min_length=3, max_length=3, description="t in metres (x_b = R x_a + t).")


class Geodetic(StrictModel):
    """A WGS84 geodetic position."""

    lat: FiniteFloat = Field(ge=-90, le=90, description="Latitude, degrees (WGS84).")
    lon: FiniteFloat = Field(ge=-180, le=180, description="Longitude, degrees (WGS84).")
    h: FiniteFloat = Field(ge=-1e5, le=1e6, description="Height above the WGS84 ellipsoid, metres (not sea level).")
