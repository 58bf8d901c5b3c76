"""Turning a validated :class:`~service.api.schemas.LocalizeRequest` into a :class:`QueryBatch`, with a
precise problem (type + offending field) for every kind of bad input. Image bytes are never logged.

Where decoding happens, and why: in the API process, after every header-level check and before the batch
takes a place in the worker queue, so that a bad image is answered with its 4xx early and cheaply and the
workers (which hold the models) only ever receive arrays of known size. What bounds it:

- the batch's decoded pixels (sum of width x height read from the PNG ``IHDR`` / JPEG ``SOFn`` headers) must
  fit ``Settings.max_batch_pixels`` (default 20 MP: about 10 frames of a 1920x1080 headset camera, or 65 VGA
  frames; 60 MB as RGB) -- checked before any pixel is decoded, 413 otherwise;
- a JPEG's scans (``SOS`` markers) are at most ``Settings.max_jpeg_scans`` (100), counted from the file's
  marker segments before decoding (413 otherwise): a progressive JPEG's decode time grows with pixels x scans;
- at most :data:`DECODING_BATCHES` batches decode at once in the process (others wait their turn), on one
  process-wide pool of :data:`DECODE_THREADS` threads, each handing its image to one of the decoder child
  processes (:mod:`service.api.decoder`), so decoding holds at most ``DECODING_BATCHES x max_batch_pixels x 3``
  bytes (120 MB by default) however many requests arrive;
- each image must be decoded within ``Settings.decode_timeout_s`` (5 s): past it its decoder process is killed
  and the image refused (413), so a file that costs more than it looks holds a decoding slot for seconds, never
  for as long as it likes, and other clients' batches get their turn.

A memory-safety bug in libpng / libjpeg takes down one decoder child (the image is refused 422), not the API
process.
"""

from __future__ import annotations

import base64
import binascii
import json
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from pydantic import ValidationError

from reference_cache.errors import ImageRejectedError
from reference_cache.images import ImageLimits, inspect_image
from service.geometry import Rigid3
from service.localization.camera import Camera, CameraError
from service.localization.types import QueryBatch, QueryFrame

from .decoder import DECODERS
from .problems import MAX_PROBLEM_ERRORS, Problem
from .schemas import MAX_FRAMES, LocalizeRequest
from .settings import Settings

QUAT_NORM_TOL = 1e-3
"""Largest accepted | |q| - 1 | of a request quaternion (values are renormalised): beyond it the pose is
not rigid."""


def problem_from_validation(exc: ValidationError, prefix: tuple[Any, ...] = ("body",)) -> Problem:
    """A 422 problem from pydantic errors; pose / camera errors get their own stable types."""
    total = exc.error_count()
    raw = exc.errors(include_url=False, include_context=False, include_input=False)[:MAX_PROBLEM_ERRORS]
    errors: list[dict[str, Any]] = [{"loc": [*prefix, *e["loc"]], "msg": e["msg"], "type": e["type"]} for e in raw]
    locs = [e["loc"] for e in errors]
    if any("device_from_cam" in loc or "enu_origin" in loc for loc in locs):
        slug = "invalid-pose"
    elif any("camera" in loc for loc in locs):
        slug = "invalid-camera"
    elif any(e["type"] == "too_long" and list(e["loc"])[-1:] == ["frames"] for e in errors):
        slug = "too-many-frames"
    else:
        slug = "invalid-request"
    first = errors[0] if errors else {"loc": [], "msg": "invalid"}
    detail = f"{'.'.join(str(p) for p in first['loc'])}: {first['msg']}"
    if total > 1:
        detail += f" (and {total - 1} more)"
    p = Problem(slug, detail, errors=errors)
    p.errors_total = total  # errors lists the first MAX_PROBLEM_ERRORS of them
    return p


def image_problem(exc: ImageRejectedError, loc: list[Any]) -> Problem:
    """The 413 / 415 / 422 problem of an image the cache's decoder rejected, pointing at ``loc``."""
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
    limits = image_limits(settings)
    # Pass 1: each frame's image bytes (or why there are none), and the batch's pixels from the headers. Pass 2:
    # all images decoded, a bounded number at once. Pass 3, in frame order, the same checks in the same order as
    # one frame at a time, so the problem reported for a bad request is the one of its first bad frame.
    sources: list[tuple[bytes | None, Problem | None, list[Any]]] = []
    for i, f in enumerate(req.frames):
        loc: list[Any] = ["body", "frames", i]
        sources.append(_image_source(f, i, loc, parts, settings))
    check_batch_pixels([data for data, _, _ in sources], limits, settings.max_batch_pixels)
    with DECODING_SLOTS:
        decoded = decode_all([data for data, _, _ in sources], limits, settings.decode_timeout_s)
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
            raise image_problem(image, img_loc) from None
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


MAX_JSON_VALUES = 50_000
"""Most values (bounded by the commas) a localize JSON body may hold: a batch of at most 32 frames needs well
under 1 000 plus what its strings hold (image ids and other names, at most ~25 000 characters in all; base64
has no comma). Counted before parsing (``bytes.count``), so a body of many tiny values (e.g. 20 000 frames
without images: 400 000 values from 5 MB, which ``json.loads`` would turn into ~20 bytes of Python objects per
byte) is refused before it is parsed."""


def check_batch_pixels(datas: list[bytes | None], limits: ImageLimits, max_batch_pixels: int) -> None:
    """413 when the images' decoded pixels (from their headers; unreadable headers count 0, their own problem
    comes later) exceed ``max_batch_pixels``. Nothing is decoded."""
    total, sizes = 0, []
    for data in datas:
        if data is None:
            continue
        try:
            info = inspect_image(data, limits)
        except ImageRejectedError:
            continue
        total += info.width * info.height
        sizes.append(f"{info.width}x{info.height}")
    if total > max_batch_pixels:
        raise Problem(
            "payload-too-large",
            f"the batch's images hold {total} pixels once decoded (from their headers: {', '.join(sizes[:4])}"
            f"{', ...' if len(sizes) > 4 else ''}); the per-batch budget is {max_batch_pixels} (max_batch_pixels)",
            errors=[{"loc": ["body", "frames"], "msg": f"at most {max_batch_pixels} decoded pixels per batch"}],
        )


def parse_localize_json(body: bytes) -> LocalizeRequest:
    """Validate a JSON body (413 for too many JSON values, 400 for unparsable JSON, 422 for schema errors)."""
    if body.count(b",") > MAX_JSON_VALUES:
        raise Problem(
            "payload-too-large",
            f"the JSON body holds more than {MAX_JSON_VALUES} values; a batch has at most {MAX_FRAMES} frames",
        )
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


DECODE_THREADS = 2
"""Threads decoding images in the API process, all requests together."""
DECODING_BATCHES = 2
"""Batches decoding at once in the API process; further batches wait (in their request thread) for a turn."""
_DECODER = ThreadPoolExecutor(max_workers=DECODE_THREADS, thread_name_prefix="marloc-decode")
DECODING_SLOTS = threading.BoundedSemaphore(DECODING_BATCHES)
"""Held while a batch decodes (the /v1 and OSCP routes share it)."""


def image_limits(settings: Settings) -> ImageLimits:
    """What one query image may be (bytes, pixels, JPEG scans), from ``settings``."""
    return ImageLimits(
        max_bytes=settings.max_image_bytes, max_pixels=settings.max_image_pixels, max_scans=settings.max_jpeg_scans
    )


def decode_all(
    datas: list[bytes | None], limits: ImageLimits, timeout_s: float
) -> list[np.ndarray | ImageRejectedError | None]:
    """Decode every image (None where there are no bytes) on the process-wide decode threads, each in a decoder
    process within ``timeout_s`` seconds (:mod:`service.api.decoder`); rejections are returned, not raised.
    Hold :data:`DECODING_SLOTS` while calling it."""

    def one(data: bytes | None) -> np.ndarray | ImageRejectedError | None:
        if data is None:
            return None
        try:
            inspect_image(data, limits)  # header checks (size, scans) here: no process round trip for them
            return DECODERS.decode(data, limits, timeout_s)
        except ImageRejectedError as exc:
            return exc

    return list(_DECODER.map(one, datas))
