"""A GPP request (``schemas.oscp.GeoPoseRequest``) -> our one-frame query: image, camera, rig pose, prior.

Every check is decided early and cheaply, with a precise RFC 9457 problem (the same slugs as ``/v1``):

- not JSON: 400 ``malformed-body``; schema errors: 422 ``invalid-request``;
- no camera reading / more than one: 422 ``invalid-request``; no usable intrinsics: 422 ``invalid-camera``;
- bad base64, undecodable bytes, an orientation we cannot honour: 422 ``invalid-image``; raw pixels whose
  length is neither w·h·4 (RGBA32) nor w·h (GRAY8), or a decoded file whose size differs from ``size``: 422
  ``image-size-mismatch``; DEPTH or unknown formats: 415 ``unsupported-media-type``; too many bytes / pixels:
  413 ``payload-too-large`` (before any pixel is decoded);
- a rig pose that is not rigid: 422 ``invalid-pose``.

Image bytes are decoded **by content**: PNG / JPEG magic wins over the label (the Python reference client labels a
file's own PNG / JPEG bytes ``RGBA32``); raw RGBA32 / GRAY8 pixels are read row-major, top row first.
"""

from __future__ import annotations

import base64
import binascii
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError

from reference_cache.errors import ImageRejectedError
from reference_cache.images import sniff_format
from service.geometry import Rigid3
from service.localization.camera import Camera, CameraError

from .decode import (
    DECODING_SLOTS,
    check_batch_pixels,
    decode_all,
    image_limits,
    image_problem,
    problem_from_validation,
    rigid_from_request,
)
from .problems import Problem
from .schemas.oscp import (
    MAX_READINGS,
    MAX_SENSORS,
    GeoPoseRequest,
    GppCameraParams,
    GppCameraReading,
    GppGeolocationReading,
    GppSensor,
)
from .settings import Settings

DEFAULT_PRIOR_RADIUS_M = 50.0
"""Search radius around a geolocation reading whose ``accuracy`` is unknown (absent or <= 0), metres."""


@dataclass
class GppQuery:
    """What a GPP request asks, in our types.

    Attributes:
        request_id: the request's ``id`` (echoed).
        image: (H, W) uint8 grey or (H, W, 3) uint8 RGB.
        camera: its intrinsics (COLMAP model, pixel (0, 0) = top-left pixel centre).
        rig_from_cam: the camera's pose in its rig (identity without a rig); the answer is the rig's GeoPose.
        prior: (lat, lon, h or None, radius_m) or None: the geolocation reading (else the tightest prior pose).
        prior_source: ``geolocation``, ``prior_pose`` or ``none``.
        image_format: the format the bytes were read as (``jpeg``, ``png``, ``rgba32``, ``gray8``).
    """

    request_id: str
    image: np.ndarray
    camera: Camera
    rig_from_cam: Rigid3
    prior: tuple[float, float, float | None, float] | None
    prior_source: str
    image_format: str


MAX_GPP_JSON_VALUES = 2_000
"""Most values (bounded by the commas) a GPP body may hold: one camera reading, a few sensors, fixes and prior
poses need a few hundred (base64 has no comma). Counted before parsing (``bytes.count``), as ``/v1`` does
(:data:`service.api.decode.MAX_JSON_VALUES`): a body of many tiny values (1 MB of ``{}, {}, ...``: 330 000 of
them) is refused before ``json.loads`` turns it into Python objects and pydantic into one error each."""


def parse_gpp_json(body: bytes) -> GeoPoseRequest:
    """Validate a GPP body (413 for too many JSON values, 400 for unparsable JSON, 422 for schema errors, at most
    the first few errors listed). CPU-bound: call it off the event loop."""
    if body.count(b",") > MAX_GPP_JSON_VALUES:
        raise Problem(
            "payload-too-large",
            f"the JSON body holds more than {MAX_GPP_JSON_VALUES} values; a GeoPose request carries one image, "
            f"at most {MAX_SENSORS} sensors and {MAX_READINGS} readings of each kind",
        )
    try:
        raw = json.loads(body)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise Problem("malformed-body", f"the body is not JSON: {type(exc).__name__}") from None
    if not isinstance(raw, dict):
        raise Problem("invalid-request", "a GeoPose request is a JSON object",
                      errors=[{"loc": ["body"], "msg": "object expected"}])
    try:
        return GeoPoseRequest.model_validate(raw)
    except ValidationError as exc:
        raise problem_from_validation(exc) from None


def _readings(req: GeoPoseRequest) -> tuple[list[tuple[GppCameraReading, list[Any]]], list[GppGeolocationReading]]:
    """Camera readings (with their field location) and geolocation readings, from either form."""
    sr = req.sensorReadings
    if not isinstance(sr, list):
        cams = [(c, ["body", "sensorReadings", "cameraReadings", i]) for i, c in enumerate(sr.cameraReadings)]
        return cams, [*sr.geolocationReadings, *sr.geoLocationReadings]
    types = {s.id: s.type.lower() for s in req.sensors}
    cams, geos = [], []
    for i, entry in enumerate(sr):
        kind = types.get(entry.sensorId or "")
        data = {"sensorId": entry.sensorId, "timestamp": entry.timestamp, **entry.reading}
        loc: list[Any] = ["body", "sensorReadings", i, "reading"]
        try:
            if kind == "camera" or (kind is None and "imageBytes" in entry.reading):
                cams.append((GppCameraReading.model_validate(data), loc))
            elif kind == "geolocation" or (kind is None and "latitude" in entry.reading):
                geos.append(GppGeolocationReading.model_validate(data))
        except ValidationError as exc:
            raise problem_from_validation(exc, tuple(loc)) from None
    return cams, geos


def _camera(reading: GppCameraReading, sensor: GppSensor | None, loc: list[Any]) -> Camera:
    params: GppCameraParams | None = reading.params
    if params is None or not params.model:
        params = sensor.params if sensor is not None and sensor.params is not None else params
    if params is None or not params.model or params.model.upper() in ("UNKNOWN", "UNKNOWN_CAMERA"):
        raise Problem(
            "invalid-camera",
            "the camera reading has no intrinsics: send params {model (COLMAP name), modelParams} in the reading "
            "or its sensor",
            errors=[{"loc": [*loc, "params"], "msg": "camera intrinsics required"}],
        )
    w, h = reading.size
    try:
        return Camera(params.model.upper(), int(w), int(h), tuple(float(v) for v in params.modelParams))
    except CameraError as exc:
        raise Problem("invalid-camera", f"camera params: {exc}",
                      errors=[{"loc": [*loc, "params"], "msg": str(exc)}]) from None


def _rig_from_cam(sensor: GppSensor | None, loc: list[Any]) -> Rigid3:
    """The camera's pose in its rig (``x_rig = R x_cam + t``); identity when the sensor gives none."""
    if sensor is None:
        return Rigid3.identity()
    q = sensor.rigRotation
    qv = [1.0, 0.0, 0.0, 0.0] if q is None or (q.x, q.y, q.z, q.w) == (0, 0, 0, 0) else [q.w, q.x, q.y, q.z]
    t = sensor.rigTranslation
    tv = [0.0, 0.0, 0.0] if t is None else (list(t) if isinstance(t, list) else [t.x, t.y, t.z])
    if len(tv) != 3:
        raise Problem("invalid-pose", "rigTranslation needs 3 values",
                      errors=[{"loc": [*loc, "rigTranslation"], "msg": "3 values expected"}])
    T = rigid_from_request(qv, tv, loc)
    return T


def _image(reading: GppCameraReading, loc: list[Any], settings: Settings) -> tuple[np.ndarray, str]:
    """Decode the reading's image (by content, see the module docstring)."""
    w, h = (int(v) for v in reading.size)
    img_loc = [*loc, "imageBytes"]
    if w <= 0 or h <= 0:
        raise Problem("invalid-request", f"size {w}x{h} is not an image size",
                      errors=[{"loc": [*loc, "size"], "msg": "positive width and height expected"}])
    max_px = min(settings.max_image_pixels, settings.max_batch_pixels)
    if w * h > max_px:
        raise Problem("payload-too-large", f"size {w}x{h} exceeds {max_px} pixels (max_image_pixels / "
                      "max_batch_pixels)", errors=[{"loc": [*loc, "size"], "msg": "too many pixels"}])
    if len(reading.imageBytes) > settings.max_image_bytes * 4 // 3 + 4:
        raise Problem("payload-too-large", f"imageBytes exceeds {settings.max_image_bytes} bytes",
                      errors=[{"loc": img_loc, "msg": "too large"}])
    o = reading.imageOrientation
    if o is not None and (o.mirrored or float(o.rotation) % 360.0 != 0.0):
        raise Problem(
            "invalid-image",
            f"imageOrientation mirrored={o.mirrored} rotation={o.rotation}: send the image as captured by the "
            "camera whose params are given (mirrored false, rotation 0)",
            errors=[{"loc": [*loc, "imageOrientation"], "msg": "only mirrored=false, rotation=0 are supported"}],
        )
    try:
        data = base64.b64decode(reading.imageBytes, validate=True)
    except (binascii.Error, ValueError):
        raise Problem("invalid-image", "imageBytes is not valid base64",
                      errors=[{"loc": img_loc, "msg": "invalid base64"}]) from None
    fmt = reading.imageFormat.upper()
    kind = sniff_format(data)
    if kind is not None:
        limits = image_limits(settings)
        check_batch_pixels([data], limits, settings.max_batch_pixels)  # from the header, before decoding
        with DECODING_SLOTS:  # the /v1 decoding budget and processes: a few batches decode at once
            image = decode_all([data], limits, settings.decode_timeout_s)[0]
        if isinstance(image, ImageRejectedError):
            raise image_problem(image, img_loc)
        assert image is not None
        ih, iw = image.shape[:2]
        if (iw, ih) != (w, h):
            raise Problem("image-size-mismatch", f"the {kind} image is {iw}x{ih} but size says {w}x{h}",
                          errors=[{"loc": [*loc, "size"], "msg": f"image is {iw}x{ih}"}])
        return image, kind
    if fmt in ("RGBA32", "GRAY8"):
        if len(data) == w * h * 4:
            rgba = np.frombuffer(data, np.uint8).reshape(h, w, 4)
            return np.ascontiguousarray(rgba[:, :, :3]), "rgba32"
        if len(data) == w * h:
            return np.frombuffer(data, np.uint8).reshape(h, w).copy(), "gray8"
        raise Problem(
            "image-size-mismatch",
            f"{fmt} bytes are neither PNG/JPEG nor raw pixels of {w}x{h}: {len(data)} bytes, expected "
            f"{w * h * 4} (RGBA32) or {w * h} (GRAY8)",
            errors=[{"loc": img_loc, "msg": "byte count does not match size"}],
        )
    if fmt in ("JPG", "JPEG", "PNG"):
        raise Problem("invalid-image", f"imageFormat {fmt} but the bytes are not a {fmt} file",
                      errors=[{"loc": img_loc, "msg": "not a JPEG/PNG file"}])
    raise Problem("unsupported-media-type", f"imageFormat {reading.imageFormat!r}: use JPG, RGBA32 or GRAY8",
                  errors=[{"loc": [*loc, "imageFormat"], "msg": "unsupported image format"}])


def _prior(req: GeoPoseRequest, geos: list[GppGeolocationReading]) -> tuple[tuple[float, float, float | None,
                                                                                  float] | None, str]:
    """The position prior: the first geolocation reading (``accuracy`` <= 0 or absent = unknown: the default
    radius; its ``altitude`` only with an ``altitudeAccuracy`` > 0), else the prior pose with the smallest
    accuracy radius."""
    for g in geos:
        acc = g.accuracy if g.accuracy is not None and g.accuracy > 0 else DEFAULT_PRIOR_RADIUS_M
        # The clients send altitude 0 / altitudeAccuracy 0 when they do not know it: only a stated accuracy
        # makes the altitude usable (else the references' median height is used).
        known_h = g.altitude is not None and g.altitudeAccuracy is not None and g.altitudeAccuracy > 0
        return (float(g.latitude), float(g.longitude), g.altitude if known_h else None, float(acc)), "geolocation"
    best = None
    for p in req.priorPoses:
        a = p.accuracy.position if p.accuracy is not None else 0.0
        r = float(a) if 0 < a < 1e6 else DEFAULT_PRIOR_RADIUS_M
        if best is None or r < best[3]:
            pos = p.geopose.position
            best = (float(pos.lat), float(pos.lon), float(pos.h), r)
    return (best, "prior_pose") if best is not None else (None, "none")


def decode_gpp(req: GeoPoseRequest, settings: Settings) -> GppQuery:
    """The query of a validated GPP request, or a 4xx :class:`Problem` (see the module docstring)."""
    cams, geos = _readings(req)
    if len(cams) != 1:
        raise Problem(
            "invalid-request",
            f"{len(cams)} camera readings; a GeoPose request carries exactly one image",
            errors=[{"loc": ["body", "sensorReadings"], "msg": "exactly one camera reading expected"}],
        )
    reading, loc = cams[0]
    sensors = {s.id: s for s in req.sensors}
    sensor = sensors.get(reading.sensorId or "")
    if sensor is None:
        cam_sensors = [s for s in req.sensors if s.type.lower() == "camera"]
        sensor = cam_sensors[0] if len(cam_sensors) == 1 else None
    camera = _camera(reading, sensor, loc)
    rig_from_cam = _rig_from_cam(sensor, ["body", "sensors", req.sensors.index(sensor)] if sensor else loc)
    image, kind = _image(reading, loc, settings)
    prior, source = _prior(req, geos)
    return GppQuery(str(req.id), image, camera, rig_from_cam, prior, source, kind)
