"""Turning a validated :class:`~service.api.schemas.LocalizeRequest` into a :class:`QueryBatch`, with a
precise
problem (type + offending field) for every kind of bad input. Image bytes are never logged."""

from __future__ import annotations

import base64
import binascii
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from pydantic import ValidationError

from reference_cache.errors import ImageRejectedError
from reference_cache.images import ImageLimits, decode_image
from service.localization.camera import Camera, CameraError
from service.localization.geometry import Rigid3
from service.localization.types import QueryBatch, QueryFrame

from .problems import Problem
from .schemas import LocalizeRequest
from .settings import Settings

QUAT_NORM_TOL = 1e-3
"""Largest accepted | |q| - 1 | of a request quaternion (values are renormalised): beyond it the pose is
not rigid."""


def problem_from_validation(exc: ValidationError, prefix: tuple[Any, ...] = ("body",)) -> Problem:
    """A 422 problem from pydantic errors; pose / camera errors get their own stable types."""
    errors = [{"loc": [*prefix, *e["loc"]], "msg": e["msg"], "type": e["type"]} for e in exc.errors()]
    locs = [e["loc"] for e in errors]
    if any("device_from_cam" in loc or "enu_origin" in loc for loc in locs):
        slug = "invalid-pose"
    elif any("camera" in loc for loc in locs):
        slug = "invalid-camera"
    else:
        slug = "invalid-request"
    first = errors[0] if errors else {"loc": [], "msg": "invalid"}
    detail = f"{'.'.join(str(p) for p in first['loc'])}: {first['msg']}"
    if len(errors) > 1:
        detail += f" (and {len(errors) - 1} more)"
    return Problem(slug, detail, errors=errors)


def _image_problem(exc: ImageRejectedError, loc: list[Any]) -> Problem:
    err = [{"loc": loc, "msg": exc.message}]
    if exc.code == "image_too_large":
        return Problem("payload-too-large", f"{'.'.join(map(str, loc))}: {exc.message}", errors=err)
    if exc.code == "unsupported_image_format":
        return Problem("unsupported-media-type", f"{'.'.join(map(str, loc))}: {exc.message}", errors=err)
    return Problem("invalid-image", f"{'.'.join(map(str, loc))}: {exc.message}", errors=err)


def rigid_from_request(q_wxyz: list[float], t: list[float], loc: list[Any]) -> Rigid3:
    """A rigid pose from a request quaternion + translation, or 422 ``invalid-pose``."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or abs(n - 1.0) > QUAT_NORM_TOL:
        raise Problem(
            "invalid-pose",
            f"{'.'.join(map(str, loc))}: rotation_wxyz has norm {n:.6g}; a rigid pose needs a unit "
            "quaternion "
            f"(tolerance {QUAT_NORM_TOL:g})",
            errors=[{"loc": [*loc, "rotation_wxyz"], "msg": "not a unit quaternion"}],
        )
    return Rigid3.from_qt(q / n, t)


def decode_batch(req: LocalizeRequest, parts: dict[str, bytes] | None, settings: Settings) -> QueryBatch:
    """Decode and check every frame of ``req``.

    Args:
        req: the validated request.
        parts: multipart image parts by name (None for a JSON request).
        settings: limits.

    Raises:
        Problem: 413 / 415 / 422 with the offending field.
    """
    if len(req.frames) > settings.max_frames:
        raise Problem(
            "too-many-frames",
            f"{len(req.frames)} frames in one batch; the limit is {settings.max_frames}",
            errors=[{"loc": ["body", "frames"], "msg": f"at most {settings.max_frames} frames"}],
        )
    ids = [f.image_id for f in req.frames]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})[0]
        raise Problem(
            "invalid-request",
            f"image_id {dup!r} appears twice in the batch",
            errors=[{"loc": ["body", "frames"], "msg": "image_id must be unique"}],
        )
    limits = ImageLimits(max_bytes=settings.max_image_bytes, max_pixels=settings.max_image_pixels)
    # Pass 1: each frame's image bytes (or why there are none). Pass 2: all images decoded concurrently (OpenCV
    # releases the GIL). Pass 3, in frame order, the same checks in the same order as one frame at a time, so the
    # problem reported for a bad request is the one of its first bad frame.
    sources: list[tuple[bytes | None, Problem | None, list[Any]]] = []
    for i, f in enumerate(req.frames):
        loc: list[Any] = ["body", "frames", i]
        sources.append(_image_source(f, i, loc, parts, settings))
    decoded = _decode_all([data for data, _, _ in sources], limits)
    frames: list[QueryFrame] = []
    for i, f in enumerate(req.frames):
        loc = ["body", "frames", i]
        _, source_problem, img_loc = sources[i]
        if source_problem is not None:
            raise source_problem
        try:
            camera = Camera(f.camera.model, f.camera.width, f.camera.height, tuple(f.camera.params))
        except CameraError as exc:
            raise Problem(
                "invalid-camera",
                f"frames[{i}].camera: {exc}",
                errors=[{"loc": [*loc, "camera"], "msg": str(exc)}],
            ) from None
        device_from_cam = rigid_from_request(
            f.device_from_cam.rotation_wxyz, f.device_from_cam.translation, [*loc, "device_from_cam"]
        )
        image = decoded[i]
        if isinstance(image, ImageRejectedError):
            raise _image_problem(image, img_loc) from None
        assert image is not None
        h, w = image.shape[:2]
        if (w, h) != (camera.width, camera.height):
            raise Problem(
                "image-size-mismatch",
                f"frames[{i}]: the image is {w}x{h} but camera says {camera.width}x{camera.height}",
                errors=[{"loc": [*loc, "camera"], "msg": f"image is {w}x{h}"}],
            )
        frames.append(
            QueryFrame(
                image_id=f.image_id,
                image=image,
                camera=camera,
                device_from_cam=device_from_cam,
                timestamp=f.timestamp if f.timestamp is not None else float(i),
                sensor_id=f.sensor_id,
            )
        )
    sigma = None
    if req.vio_noise is not None:
        sigma = {"trans_frac": req.vio_noise.trans_frac_per_step, "rot_deg": req.vio_noise.rot_deg_per_step}
    return QueryBatch(frames=frames, prior=None, vio_sigma=sigma, query_id=req.query_id)


def parse_localize_json(body: bytes) -> LocalizeRequest:
    """Validate a JSON body (400 for unparsable JSON, 422 for schema errors)."""
    import json

    try:
        raw = json.loads(body)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise Problem("malformed-body", f"the body is not JSON: {type(exc).__name__}") from None
    try:
        return LocalizeRequest.model_validate(raw)
    except ValidationError as exc:
        raise problem_from_validation(exc) from None


def _image_source(
    f: Any, i: int, loc: list[Any], parts: dict[str, bytes] | None, settings: Settings
) -> tuple[bytes | None, Problem | None, list[Any]]:
    """A frame's encoded image bytes, or the problem with them; and the field they came from."""
    if (f.image_base64 is None) == (f.image_part is None):
        return None, Problem(
            "invalid-request",
            f"frames[{i}]: give exactly one of image_base64 and image_part",
            errors=[{"loc": loc, "msg": "exactly one of image_base64 / image_part"}],
        ), loc
    if f.image_base64 is not None:
        img_loc = [*loc, "image_base64"]
        if len(f.image_base64) > settings.max_image_bytes * 4 // 3 + 4:
            return None, Problem(
                "payload-too-large", f"frames[{i}].image_base64 exceeds {settings.max_image_bytes} bytes"
            ), img_loc
        try:
            return base64.b64decode(f.image_base64, validate=True), None, img_loc
        except (binascii.Error, ValueError):
            return None, Problem(
                "invalid-image",
                f"frames[{i}].image_base64 is not valid base64",
                errors=[{"loc": img_loc, "msg": "invalid base64"}],
            ), img_loc
    img_loc = [*loc, "image_part"]
    if parts is None or f.image_part not in parts:
        return None, Problem(
            "missing-image-part",
            f"frames[{i}].image_part {f.image_part!r} was not sent",
            errors=[{"loc": img_loc, "msg": "no such multipart part"}],
        ), img_loc
    return parts[f.image_part], None, img_loc


_DECODE_THREADS = 2


def _decode_all(
    datas: list[bytes | None], limits: ImageLimits
) -> list[np.ndarray | ImageRejectedError | None]:
    """Decode every image (None where there are no bytes), a few at a time; rejections are returned, not raised."""

    def one(data: bytes | None) -> np.ndarray | ImageRejectedError | None:
        if data is None:
            return None
        try:
            return decode_image(data, limits)
        except ImageRejectedError as exc:
            return exc

    if len(datas) <= 1:
        return [one(d) for d in datas]
    with ThreadPoolExecutor(max_workers=_DECODE_THREADS, thread_name_prefix="marloc-decode") as pool:
        return list(pool.map(one, datas))
