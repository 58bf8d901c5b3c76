"""Ingestion paths (upload, batch upload, marloc-queries/1 scenes). Feature extraction is :mod:`.extract`, the
converter to the localization core's :class:`~service.localization.types.ReferenceView` :mod:`.views`; their
functions are importable from here too (``__all__``: one import for a caller that ingests and reads back).

Upload metadata (JSON object; unknown keys are refused)::

    {
      "source_id": "optional, default: sha256 of the image bytes",
      "captured_at": "2024-05-01T12:00:00Z" | 1714564800000,        # ISO 8601 or Unix milliseconds
      "position": {"lat": 47.37, "lon": 8.54, "h": 430.2, "height_datum": "ellipsoid"},
      "orientation": {"q_enu_from_cam": [qw, qx, qy, qz]}            # one of:
                   | {"q_cam_from_enu": [qw, qx, qy, qz]}
                   | {"rotvec_cam_from_enu": [rx, ry, rz]}           # Mapillary computed_rotation style
                   | {"q_eus_from_glcam": [qw, qx, qy, qz]},         # ARCore Geospatial style
      "camera": {"model": "PINHOLE", "width": 640, "height": 480, "params": [fx, fy, cx, cy]},
      "attribution": {"creator": "...", "license": "CC-BY-4.0", "url": "..."},
      "extra": {...},                                                  # free JSON, kept verbatim
      "position_sigma_m": 0.5 | [e, n, u],          # optional stated 1-sigma of the camera centre (m)
      "orientation_sigma_deg": 1.0 | [e, n, u],     # optional stated 1-sigma of the orientation (degrees)
      "capture_id": "drive-2024-05-01"              # optional capture session (correlated errors)
    }

Frames: ENU is the local east-north-up frame **at the camera centre**; camera axes are OpenCV's (x right,
y down, z forward); ``q_eus_from_glcam`` uses EUS (x east, y up, z south) and OpenGL camera axes (x right,
y up, z backward). ``h`` is above the WGS84 ellipsoid unless ``height_datum`` is ``"unknown"``.
The image's pixel size must equal the camera's ``width``/``height``. Stated sigmas are per axis of the local ENU
frame at the camera centre (east, north, up); the orientation's is a small rotation vector ``d`` in those axes with
``enu_from_cam_true = Exp(d) * enu_from_cam`` (about *up*: the heading error); one number = the same on every axis.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from service import geodesy
from service.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, rotvec_to_matrix
from service.localization.io.scene import read_intrinsics, read_pose_file, read_sigma_file, reference_files

from .errors import ReferenceCacheError, ReferenceNotFoundError, ReferenceValidationError
from .extract import DEFAULT_BACKENDS, BackendLike, ensure_features, features_for, resolve_backends
from .images import ImageLimits, decode_image, inspect_image
from .records import (
    HEIGHT_DATUMS,
    ReferenceRecord,
    sha256_hex,
    validate_camera_dict,
    validate_capture_id,
    validate_pose_sigmas,
    validate_position,
    validate_rotvec,
    validate_unit_quaternion,
)
from .store import NewReference, ReferenceStore
from .views import nearest_references, source_kind, to_reference_views, world_sigmas

log = logging.getLogger("marloc.reference_cache.ingest")

ATTRIBUTION_KEYS = ("creator", "creator_id", "license", "url", "title", "notes")
_METADATA_KEYS = {
    "source_id", "captured_at", "position", "orientation", "camera", "attribution", "extra",
    "position_sigma_m", "orientation_sigma_deg", "capture_id",
}  # fmt: skip
_ORIENTATION_KEYS = ("q_enu_from_cam", "q_cam_from_enu", "rotvec_cam_from_enu", "q_eus_from_glcam")

ProgressCallback = Callable[[dict[str, Any]], None]


# ----------------------------------------------------------------------------------------------- metadata


@dataclass(frozen=True)
class UploadMetadata:
    """Validated upload metadata (see module docstring); ``q_enu_from_cam`` is [qw, qx, qy, qz]."""

    source_id: str | None
    captured_at_ms: int | None
    lat: float
    lon: float
    h: float
    height_datum: str
    q_enu_from_cam: tuple[float, float, float, float]
    camera_dict: dict[str, Any]
    attribution: dict[str, Any]
    extra: dict[str, Any]
    position_sigma_m: tuple[float, float, float] | None = None
    orientation_sigma_deg: tuple[float, float, float] | None = None
    capture_id: str | None = None


def parse_captured_at(value: Any, field_name: str = "captured_at") -> int | None:
    """Unix milliseconds from an int (ms) or an ISO 8601 string (timezone required); None stays None."""
    if value is None:
        return None
    if isinstance(value, bool):
        raise ReferenceValidationError(field_name, "must be Unix milliseconds or an ISO 8601 string")
    if isinstance(value, int):
        if not 0 <= value < 10**14:
            raise ReferenceValidationError(field_name, f"Unix milliseconds {value} out of range")
        return value
    if isinstance(value, str):
        try:
            dt = datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError as exc:
            raise ReferenceValidationError(field_name, f"not an ISO 8601 time: {value!r}") from exc
        if dt.tzinfo is None:
            raise ReferenceValidationError(field_name, f"ISO 8601 time {value!r} needs a timezone (e.g. Z)")
        return int(round(dt.astimezone(timezone.utc).timestamp() * 1000))
    raise ReferenceValidationError(field_name, "must be Unix milliseconds or an ISO 8601 string")


def _orientation_to_q_enu_from_cam(o: Any) -> tuple[float, float, float, float]:
    if not isinstance(o, dict):
        raise ReferenceValidationError(
            "orientation", f"must be an object with one of {', '.join(_ORIENTATION_KEYS)}"
        )
    present = [k for k in o if k in _ORIENTATION_KEYS]
    unknown = [k for k in o if k not in _ORIENTATION_KEYS]
    if unknown:
        raise ReferenceValidationError(
            f"orientation.{unknown[0]}", f"unknown field; use one of {', '.join(_ORIENTATION_KEYS)}"
        )
    if len(present) != 1:
        raise ReferenceValidationError("orientation", f"give exactly one of {', '.join(_ORIENTATION_KEYS)}")
    key = present[0]
    f = f"orientation.{key}"
    if key == "q_enu_from_cam":
        q = validate_unit_quaternion(o[key], f)
    elif key == "q_cam_from_enu":
        q = matrix_to_quat_wxyz(quat_wxyz_to_matrix(validate_unit_quaternion(o[key], f)).T)
    elif key == "rotvec_cam_from_enu":
        q = matrix_to_quat_wxyz(rotvec_to_matrix(validate_rotvec(o[key], f)).T)
    else:
        q = geodesy.q_enu_from_cam_of_eus_glcam(validate_unit_quaternion(o[key], f))
    if q[0] < 0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def _attribution(a: Any, field_name: str = "attribution") -> dict[str, Any]:
    if a is None:
        return {}
    if not isinstance(a, dict):
        raise ReferenceValidationError(field_name, "must be an object")
    for k, v in a.items():
        if k not in ATTRIBUTION_KEYS:
            raise ReferenceValidationError(
                f"{field_name}.{k}", f"unknown field; allowed: {', '.join(ATTRIBUTION_KEYS)}"
            )
        if not isinstance(v, str) or len(v) > 2000:
            raise ReferenceValidationError(f"{field_name}.{k}", "must be a string of <= 2000 characters")
    return dict(a)


def parse_upload_metadata(meta: Any) -> UploadMetadata:
    """Validate upload metadata; raises :class:`ReferenceValidationError` naming the first bad field."""
    if not isinstance(meta, dict):
        raise ReferenceValidationError("", "metadata must be a JSON object")
    unknown = sorted(set(meta) - _METADATA_KEYS)
    if unknown:
        raise ReferenceValidationError(
            unknown[0], f"unknown field; allowed: {', '.join(sorted(_METADATA_KEYS))}"
        )
    for k in ("position", "orientation", "camera"):
        if k not in meta:
            raise ReferenceValidationError(k, "is required")
    sid = meta.get("source_id")
    if sid is not None and (not isinstance(sid, str) or not sid):
        raise ReferenceValidationError("source_id", "must be a non-empty string")
    pos = meta["position"]
    if not isinstance(pos, dict):
        raise ReferenceValidationError("position", "must be an object {lat, lon, h, height_datum}")
    extra_pos = sorted(set(pos) - {"lat", "lon", "h", "height_datum"})
    if extra_pos:
        raise ReferenceValidationError(f"position.{extra_pos[0]}", "unknown field")
    for k in ("lat", "lon", "h"):
        if k not in pos:
            raise ReferenceValidationError(f"position.{k}", "is required")
    lat, lon, h = validate_position(pos["lat"], pos["lon"], pos["h"])
    datum = pos.get("height_datum", "ellipsoid")
    if datum not in HEIGHT_DATUMS:
        raise ReferenceValidationError(
            "position.height_datum",
            f"must be one of {', '.join(HEIGHT_DATUMS)} (h above the WGS84 ellipsoid, or of unknown datum)",
        )
    q = _orientation_to_q_enu_from_cam(meta["orientation"])
    cam = validate_camera_dict(meta["camera"])
    extra = meta.get("extra") or {}
    if not isinstance(extra, dict):
        raise ReferenceValidationError("extra", "must be an object")
    pos_sigma, rot_sigma = validate_pose_sigmas(meta.get("position_sigma_m"), meta.get("orientation_sigma_deg"))
    return UploadMetadata(
        source_id=sid,
        captured_at_ms=parse_captured_at(meta.get("captured_at")),
        lat=lat,
        lon=lon,
        h=h,
        height_datum=datum,
        q_enu_from_cam=q,
        camera_dict=cam.to_dict(),
        attribution=_attribution(meta.get("attribution")),
        extra=extra,
        position_sigma_m=pos_sigma,
        orientation_sigma_deg=rot_sigma,
        capture_id=validate_capture_id(meta.get("capture_id")),
    )


# ----------------------------------------------------------------------------------------------- uploads


def prepare_upload(
    image_bytes: bytes,
    metadata: dict[str, Any] | UploadMetadata,
    *,
    store: ReferenceStore | None = None,
    backends: Iterable[BackendLike] | None = None,
    limits: ImageLimits | None = None,
    source: str = "upload",
) -> NewReference:
    """Validate an upload and compute its features; nothing is written. Raises ReferenceValidationError."""
    meta = metadata if isinstance(metadata, UploadMetadata) else parse_upload_metadata(metadata)
    info = inspect_image(image_bytes, limits)
    cam = meta.camera_dict
    if (info.width, info.height) != (cam["width"], cam["height"]):
        raise ReferenceValidationError(
            "camera.width",
            f"image is {info.width}x{info.height} px but the camera says {cam['width']}x{cam['height']}",
        )
    image = decode_image(image_bytes, limits)
    source_id = meta.source_id or sha256_hex(image_bytes)
    feats = features_for(store, source, source_id, image_bytes, image, resolve_backends(backends), limits)
    return NewReference(
        source=source,
        source_id=source_id,
        camera=validate_camera_dict(cam),
        lat=meta.lat,
        lon=meta.lon,
        h=meta.h,
        q_enu_from_cam=meta.q_enu_from_cam,
        image_bytes=bytes(image_bytes),
        image_format=info.format,
        height_datum=meta.height_datum,
        captured_at_ms=meta.captured_at_ms,
        features=feats,
        attribution=meta.attribution,
        extra=meta.extra,
        position_sigma_m=meta.position_sigma_m,
        orientation_sigma_deg=meta.orientation_sigma_deg,
        capture_id=meta.capture_id,
    )


def ingest_upload(
    store: ReferenceStore,
    image_bytes: bytes,
    metadata: dict[str, Any] | UploadMetadata,
    *,
    backends: Iterable[BackendLike] | None = None,
    limits: ImageLimits | None = None,
) -> ReferenceRecord:
    """Validate, extract features (``backends``, default ``["sift"]``) and store one uploaded reference.

    Re-ingesting the same ``source_id`` updates the same record. Raises :class:`ReferenceValidationError`.
    """
    new = prepare_upload(image_bytes, metadata, store=store, backends=backends, limits=limits)
    rec = store.put(new)
    log.info("ingested upload", extra={"event": "cache.ingest", "ref_id": rec.id, "source_id": rec.source_id})
    return rec


@dataclass
class BatchItemError:
    """A refused batch item: its ``index`` in the input and the error (``field``, ``code``, message)."""

    index: int
    error: ReferenceCacheError

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, **self.error.to_dict()}


@dataclass
class BatchIngestResult:
    """Outcome of :func:`ingest_batch`: stored records (input order) and refused items."""

    records: list[ReferenceRecord] = field(default_factory=list)
    errors: list[BatchItemError] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "stored": [r.id for r in self.records],
            "errors": [e.to_dict() for e in self.errors],
        }


def ingest_batch(
    store: ReferenceStore,
    items: Iterable[tuple[bytes, dict[str, Any]]],
    *,
    backends: Iterable[BackendLike] | None = None,
    limits: ImageLimits | None = None,
    atomic: bool = False,
    on_progress: ProgressCallback | None = None,
) -> BatchIngestResult:
    """Ingest many ``(image_bytes, metadata)`` references.

    Args:
        atomic: True: all or nothing (one transaction; any invalid item stores nothing and is reported).
            False: each item is atomic on its own; invalid items are reported, the others stored.
        on_progress: called after each item with ``{"done", "failed", "total"}`` (total None if unknown).
    """
    bks = resolve_backends(backends)
    items = list(items)
    res = BatchIngestResult()
    prepared: list[NewReference] = []
    for i, (img, meta) in enumerate(items):
        try:
            new = prepare_upload(img, meta, store=store, backends=bks, limits=limits)
            if atomic:
                prepared.append(new)
            else:
                res.records.append(store.put(new))
        except ReferenceCacheError as exc:
            res.errors.append(BatchItemError(i, exc))
        if on_progress:
            on_progress(
                {"done": len(res.records) + len(prepared), "failed": len(res.errors), "total": len(items)}
            )
    if atomic:
        if res.errors:
            return res
        try:
            res.records = store.put_many(prepared)
        except ReferenceValidationError as exc:
            res.errors.append(BatchItemError(-1, exc))
    return res


# ----------------------------------------------------------------------------------------------- scenes


def parse_anchor(text: str) -> tuple[float, float, float]:
    """``"lat,lon,h"`` (degrees, degrees, metres above the WGS84 ellipsoid) -> validated tuple."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3:
        raise ReferenceValidationError("anchor", f"expected 'lat,lon,h', got {text!r}")
    try:
        lat, lon, h = (float(p) for p in parts)
    except ValueError as exc:
        raise ReferenceValidationError("anchor", f"expected three numbers 'lat,lon,h', got {text!r}") from exc
    return validate_position(lat, lon, h, "anchor")


def scene_name_of(scene_dir: Path) -> str:
    """The scene's name: ``queries.json``'s ``scene`` when present, else the folder name."""
    q = scene_dir / "queries.json"
    if q.exists():
        try:
            name = json.loads(q.read_text()).get("scene")
            if isinstance(name, str) and name:
                return name
        except ValueError:
            pass
    return scene_dir.resolve().name


def geo_register_pose(
    cam_from_world, anchor: Sequence[float]
) -> tuple[tuple[float, float, float], np.ndarray]:
    """A scene pose with world = ENU at ``anchor`` -> camera geodetic position and ``q_enu_from_cam``.

    Args:
        cam_from_world: :class:`Rigid3` world-to-camera, world x/y/z declared east/north/up at the anchor.
        anchor: [lat_deg, lon_deg, h_m] (h above the ellipsoid).

    Returns:
        ``((lat, lon, h), q)`` with q = (4,) [qw, qx, qy, qz] camera -> local ENU at the camera centre.
    """
    ecef_from_cam = geodesy.ecef_from_cam_of_enu_pose(cam_from_world.inverse(), anchor)
    g, R = geodesy.geodetic_pose_from_ecef(ecef_from_cam)
    return (float(g[0]), float(g[1]), float(g[2])), matrix_to_quat_wxyz(R)


def ingest_scene(
    store: ReferenceStore,
    scene_dir: str | Path,
    anchor: Sequence[float],
    *,
    backends: Iterable[BackendLike] | None = None,
    limits: ImageLimits | None = None,
    attribution: dict[str, str] | None = None,
    on_progress: ProgressCallback | None = None,
    references: str | None = None,
) -> list[ReferenceRecord]:
    """Ingest the references of a marloc-queries/1 scene, geo-registered at ``anchor``.

    The scene world frame is taken as ENU at ``anchor`` = [lat_deg, lon_deg, h_m] (x east, y north, z up,
    h above the WGS84 ellipsoid). Source ids are ``<scene name>/<image name>`` (source ``upload``), so two
    scenes never collide and re-running is an idempotent update (features are reused when the image is
    unchanged). Each reference is stored atomically on its own.

    ``references`` names a noisy-reference variant: its poses (``references.VARIANT.txt``) and stated sigmas
    (``reference_sigmas.VARIANT.txt``) are ingested, under the same source ids (re-ingesting another variant
    updates the same records). Default: ``references.txt`` and, if present, ``reference_sigmas.txt``. The scene's
    stated sigmas (world axes = ENU at the anchor, isotropic per axis) are stored as the references' own.
    """
    root = Path(scene_dir)
    if not (root / "references.txt").exists():
        raise ReferenceValidationError(
            "scene", f"{root} has no references.txt (not a marloc-queries/1 scene)"
        )
    try:
        ref_path, sigma_path = reference_files(root, references)
        sigmas = read_sigma_file(sigma_path) if sigma_path is not None else {}
    except (OSError, ValueError) as exc:
        raise ReferenceValidationError("references", str(exc)) from exc
    lat0, lon0, h0 = validate_position(*[float(v) for v in anchor], "anchor")
    name = scene_name_of(root)
    cams = read_intrinsics(root / "intrinsics.txt")
    refs = read_pose_file(ref_path)
    bks = resolve_backends(backends)
    out = []
    for i, (img_name, cam_from_world) in enumerate(refs.items()):
        if img_name not in cams:
            raise ReferenceValidationError("scene", f"{img_name} has no line in intrinsics.txt")
        data = (root / img_name).read_bytes()
        (lat, lon, h), q = geo_register_pose(cam_from_world, (lat0, lon0, h0))
        meta = {
            "source_id": f"{name}/{img_name}",
            "position": {"lat": lat, "lon": lon, "h": h, "height_datum": "ellipsoid"},
            "orientation": {"q_enu_from_cam": [float(v) for v in q]},
            "camera": cams[img_name].to_dict(),
            "attribution": attribution or {"creator": f"{name} dataset", "notes": "see the scene's licence"},
            "extra": {
                "scene": name,
                "image_name": img_name,
                "anchor": [lat0, lon0, h0],
                "geo_registration": "scene world frame declared ENU at the anchor (x east, y north, z up)",
                **({"references_variant": references} if references not in (None, "", "default") else {}),
            },
        }
        sig = sigmas.get(img_name)
        if sig is not None:
            meta["position_sigma_m"] = sig.position_sigma_m
            meta["orientation_sigma_deg"] = sig.orientation_sigma_deg
            if sig.capture_id is not None:
                meta["capture_id"] = sig.capture_id
        rec = ingest_upload(store, data, meta, backends=bks, limits=limits)
        out.append(rec)
        if on_progress:
            on_progress({"done": i + 1, "failed": 0, "total": len(refs), "ref_id": rec.id})
    log.info("ingested scene", extra={"event": "cache.ingest_scene", "scene": name, "count": len(out)})
    return out


__all__ = [
    "BatchIngestResult",
    "BatchItemError",
    "DEFAULT_BACKENDS",
    "ReferenceNotFoundError",
    "UploadMetadata",
    "ensure_features",
    "geo_register_pose",
    "ingest_batch",
    "ingest_scene",
    "ingest_upload",
    "nearest_references",
    "parse_anchor",
    "parse_captured_at",
    "parse_upload_metadata",
    "prepare_upload",
    "resolve_backends",
    "source_kind",
    "to_reference_views",
    "world_sigmas",
]
