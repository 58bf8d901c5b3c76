"""OSCP GeoPose Protocol (GPP) request and response models for ``POST /scrs/geopose``.

Written from the public protocol text (OpenArCloud ``oscp-geopose-protocol``) and what its two reference clients
really send (the Python client ``oscp/geoposeprotocol.py`` and the JavaScript library ``@oarc/gpp-access``);
they differ, and every variant is accepted:

- ``sensorReadings`` is a **list** of readings ``{timestamp, sensorId, privacy, reading: {...}}`` in the protocol
  text, an **object** with ``cameraReadings`` / ``geolocationReadings`` lists in the libraries (the JavaScript
  one spells the second ``geoLocationReadings``);
- camera ``params`` ({``model`` in COLMAP names, ``modelParams``}) sit in the camera reading in both libraries and
  in ``sensors[].params`` in the text: the reading's win, else the matching sensor's;
- ``rigTranslation`` is an object ``{x, y, z}`` (text, Python) or an array ``[x, y, z]`` (JavaScript); the
  Python client sends an all-zero ``rigRotation`` when none is set (read as "no rig rotation");
- timestamps are milliseconds since the epoch as numbers (Python sends floats) or, in older JavaScript, an ISO
  string; they are echoed, never interpreted.

Request models ignore keys they do not use (privacy blocks, WiFi / Bluetooth / IMU readings, ...). The answer
model carries **exactly** the protocol's keys: the Python client builds its classes with ``**json`` and fails on
any extra key.

GeoPose convention (as the ``/v1`` ``geopose`` field): ``position`` = WGS84 latitude / longitude (degrees) and
``h`` above the ellipsoid (m); ``quaternion`` {x, y, z, w} = the rotation of the camera **body** frame (x forward,
y left, z up) into the local ENU frame (x east, y north, z up) **at that position**.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

MAX_SENSORS = 16
"""Most ``sensors`` of one request (one camera, a GNSS fix, a few IMU / WiFi / Bluetooth sensors)."""
MAX_READINGS = 64
"""Most entries of each list of readings (``sensorReadings``, ``cameraReadings``, ``geolocationReadings``) and of
``priorPoses``: a request localizes one image; the rest are a few fixes and prior answers."""
MAX_MODEL_PARAMS = 16
"""Most camera model parameters (COLMAP's largest model, FULL_OPENCV / THIN_PRISM_FISHEYE, has 12)."""
MAX_READING_KEYS = 32
"""Most keys of one protocol-text ``reading`` object."""
MAX_ID_CHARS = 256
"""Longest request ``id`` (echoed in the answer) and sensor id."""


class _Lenient(BaseModel):
    """Request parts: unknown keys are ignored (the clients send more than we use), known ones are validated."""

    model_config = ConfigDict(extra="ignore")


class _Exact(BaseModel):
    """Answer parts: exactly these keys."""

    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------------------------- request


class GppQuaternion(_Lenient):
    """A quaternion, order x, y, z, w."""

    x: FiniteFloat
    y: FiniteFloat
    z: FiniteFloat
    w: FiniteFloat


class GppVector3(_Lenient):
    x: FiniteFloat
    y: FiniteFloat
    z: FiniteFloat


class GppCameraParams(_Lenient):
    """Camera intrinsics: COLMAP model name and its parameters in COLMAP order (pixels)."""

    model: str | None = Field(default=None, description="COLMAP camera model, e.g. PINHOLE, SIMPLE_RADIAL, OPENCV.")
    modelParams: list[FiniteFloat] = Field(
        default_factory=list, max_length=MAX_MODEL_PARAMS, description="The model's parameters."
    )


class GppSensor(_Lenient):
    """A sensor of the request; camera sensors may sit on a rig."""

    id: str = Field(max_length=MAX_ID_CHARS)
    type: str = Field(max_length=64, description="camera, geolocation, wifi, bluetooth, accelerometer, ...")
    rigIdentifier: str | None = Field(default=None, max_length=256)
    rigRotation: GppQuaternion | None = Field(
        default=None,
        description="Orientation of this camera in the rig frame (rig_from_cam, x y z w); all zeros = none.",
    )
    rigTranslation: GppVector3 | Annotated[list[FiniteFloat], Field(max_length=3)] | None = Field(
        default=None, description="Position of this camera in the rig frame (metres), {x, y, z} or [x, y, z]."
    )
    params: GppCameraParams | None = None


class GppImageOrientation(_Lenient):
    mirrored: bool = False
    rotation: FiniteFloat = 0.0


class GppCameraReading(_Lenient):
    """One camera image."""

    sensorId: str | None = Field(default=None, max_length=256)
    timestamp: FiniteFloat | str | None = None
    sequenceNumber: FiniteFloat | None = None
    imageFormat: str = Field(max_length=32, description="JPG, RGBA32 or GRAY8 (bytes are also sniffed: PNG/JPEG).")
    size: list[int] = Field(min_length=2, max_length=2, description="[width, height] in pixels.")
    imageBytes: str = Field(description="base64 of the image file (JPG / PNG) or of the raw pixels.")
    imageOrientation: GppImageOrientation | None = None
    params: GppCameraParams | None = None


class GppGeolocationReading(_Lenient):
    """A GNSS fix (W3C geolocation sensor fields); ``accuracy`` <= 0 means unknown."""

    sensorId: str | None = Field(default=None, max_length=256)
    timestamp: FiniteFloat | str | None = None
    latitude: FiniteFloat = Field(ge=-90, le=90)
    longitude: FiniteFloat = Field(ge=-180, le=180)
    altitude: FiniteFloat | None = Field(default=None, ge=-1e5, le=1e6)
    accuracy: FiniteFloat | None = Field(default=None, description="Horizontal accuracy (m); <= 0 = unknown.")
    altitudeAccuracy: FiniteFloat | None = None
    heading: FiniteFloat | None = None
    speed: FiniteFloat | None = None


class GppSensorReadings(_Lenient):
    """The libraries' form of ``sensorReadings``."""

    cameraReadings: list[GppCameraReading] = Field(default_factory=list, max_length=MAX_READINGS)
    geolocationReadings: list[GppGeolocationReading] = Field(default_factory=list, max_length=MAX_READINGS)
    geoLocationReadings: list[GppGeolocationReading] = Field(
        default_factory=list, max_length=MAX_READINGS, description="The JavaScript library's spelling."
    )


class GppReadingV1(_Lenient):
    """The protocol text's form: one entry of the ``sensorReadings`` list (the reading under ``reading``)."""

    sensorId: str | None = Field(default=None, max_length=256)
    timestamp: FiniteFloat | str | None = None
    reading: dict[str, Any] = Field(default_factory=dict, max_length=MAX_READING_KEYS)


class GppPosition(_Exact):
    """WGS84 position; ``h`` above the ellipsoid (m)."""

    lat: FiniteFloat = Field(ge=-90, le=90)
    lon: FiniteFloat = Field(ge=-180, le=180)
    h: FiniteFloat = Field(ge=-1e5, le=1e6)


class GppGeoPoseQuaternion(_Exact):
    """Orientation of the body frame (x forward, y left, z up) in the local ENU at ``position``; x, y, z, w."""

    x: float
    y: float
    z: float
    w: float


class GppGeoPose(_Exact):
    position: GppPosition
    quaternion: GppGeoPoseQuaternion


class GppAccuracy(_Exact):
    """68 % radii: position (metres) and orientation (degrees)."""

    position: float
    orientation: float


class GppPriorPose(_Lenient):
    """A previous answer sent back as a prior (its ``geopose.position`` and ``accuracy.position`` are used)."""

    geopose: GppGeoPose
    accuracy: GppAccuracy | None = None


class GeoPoseRequest(_Lenient):
    """A GPP request (``GeoPoseReq``): one camera image, optional geolocation and prior poses."""

    id: Annotated[str, Field(max_length=MAX_ID_CHARS)] | Annotated[int, Field(ge=-(2**63), lt=2**63)] = Field(
        description=f"Request id (at most {MAX_ID_CHARS} characters, or a 64-bit integer), echoed in the answer."
    )
    timestamp: FiniteFloat | str | None = Field(default=None, description="Milliseconds since the Unix epoch.")
    type: str = Field(default="geopose", max_length=64)
    sensors: list[GppSensor] = Field(default_factory=list, max_length=MAX_SENSORS)
    sensorReadings: GppSensorReadings | Annotated[list[GppReadingV1], Field(max_length=MAX_READINGS)]
    priorPoses: list[GppPriorPose] = Field(default_factory=list, max_length=MAX_READINGS)


# ---------------------------------------------------------------------------------------- answer


class GeoPoseResponse(_Exact):
    """A GPP answer (``GeoPoseResp``): exactly the protocol's keys."""

    type: str = Field(default="geopose")
    id: str = Field(description="The request's id.")
    timestamp: float = Field(description="Milliseconds since the Unix epoch (when the answer was made).")
    accuracy: GppAccuracy
    geopose: GppGeoPose


OSCP_MEDIA_TYPES = ("application/json", "application/vnd.oscp+json")
"""Accepted request Content-Types (parameters such as ``;version=2.0;`` are ignored)."""
