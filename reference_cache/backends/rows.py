"""The table layout both SQL backends share and the conversion between a write, a row and a record: column
lists, the schema version and its upgrades, validation + serialisation of a :class:`NewReference`
(:func:`prepare`), refined-pose and batch-constraint rows, and the check of a read record (:func:`verify_record`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from service.geometry import matrix_to_rotvec
from service.localization.camera import Camera
from service.localization.features.base import Features

from ..errors import ReferenceValidationError, StoreCorruptError
from ..records import (
    HEIGHT_DATUMS,
    ReferenceRecord,
    RefinedPose,
    StoredBatchConstraint,
    pose_from_enu_quaternion,
    reference_id,
    validate_camera_dict,
    validate_capture_id,
    validate_pose_sigmas,
    validate_position,
    validate_refined,
    validate_source,
    validate_unit_quaternion,
)
from ..store import NewReference

# 2: stated pose sigmas + capture id per reference (nullable columns); 3: refined poses beside the stated ones
# (table `refined_poses`, created on open); 4: batch constraints (table `batch_constraints`, created on open).
# Older stores are upgraded on open (:func:`upgrade_statements`).
SCHEMA_VERSION = 4
HEX64 = re.compile(r"\b[0-9a-f]{64}\b")
CHUNK = 900  # ids per IN (...) list (SQLite's parameter limit is 999)

# Columns of `refs` after `rid`, in the order rows are read and written.
REF_DATA_COLS = (
    "id, source, source_id, captured_at_ms, camera_model, width, height, camera_params, lat, lon, h, "
    "height_datum, qw, qx, qy, qz, ecef_qw, ecef_qx, ecef_qy, ecef_qz, ecef_tx, ecef_ty, ecef_tz, "
    "image_sha256, image_format, image_bytes, attribution, extra, created_at, updated_at, "
    "pos_sigma_e, pos_sigma_n, pos_sigma_u, rot_sigma_e, rot_sigma_n, rot_sigma_u, capture_id"
)
# Columns schema version 2 added to `refs` (name, "float" | "text"), all nullable: a version-1 store gains them
# on open (:func:`upgrade_statements`); NULL = not stated, which is exactly what every version-1 reference was.
SIGMA_COLUMNS = (
    ("pos_sigma_e", "float"), ("pos_sigma_n", "float"), ("pos_sigma_u", "float"),
    ("rot_sigma_e", "float"), ("rot_sigma_n", "float"), ("rot_sigma_u", "float"),
    ("capture_id", "text"),
)  # fmt: skip
REF_COLS = "rid, " + REF_DATA_COLS
REF_COLS_R = ", ".join("r." + c.strip() for c in REF_COLS.split(","))
N_DATA = len(REF_DATA_COLS.split(","))
N_REF = N_DATA + 1  # with rid
# Columns of `refined_poses` after `rid` (read after the refs columns and before the feature columns).
REFINED_COLS = (
    "ecef_qw, ecef_qx, ecef_qy, ecef_qz, ecef_tx, ecef_ty, ecef_tz, covariance, common_covariance, provenance, "
    "version, registered_at"
)
REFINED_COLS_P = ", ".join("p." + c.strip() for c in REFINED_COLS.split(","))
N_REFINED = len(REFINED_COLS.split(","))


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def upgrade_statements(version: int, columns: set[str], float_type: str, where: str) -> list[str]:
    """The SQL that brings a store of schema ``version`` (its ``refs`` table has ``columns``) to
    :data:`SCHEMA_VERSION`, run by the backend in its schema transaction before it records the new version.

    1 -> 2: the stated pose sigma and capture columns (nullable; existing references state nothing).
    2 -> 3: the ``refined_poses`` table, which the backend's schema statements create when missing (no reference
    of an older store is registered).
    3 -> 4: the ``batch_constraints`` table, created the same way (an older store has none).
    A store written by a newer version raises :class:`StoreCorruptError` (this code cannot read it).
    """
    if version > SCHEMA_VERSION or version < 1:
        raise StoreCorruptError(f"{where}: schema version {version}, this code reads {SCHEMA_VERSION}")
    out: list[str] = []
    if version < 2:
        out += [
            f"ALTER TABLE refs ADD COLUMN {name} {float_type if kind == 'float' else 'TEXT'}"
            for name, kind in SIGMA_COLUMNS
            if name not in columns
        ]
    return out


def prepare(r: NewReference) -> dict[str, Any]:
    """Validate and serialise one write (outside any lock). Raises :class:`ReferenceValidationError`."""
    source, source_id = validate_source(r.source, r.source_id)
    lat, lon, h = validate_position(r.lat, r.lon, r.h)
    if r.height_datum not in HEIGHT_DATUMS:
        raise ReferenceValidationError(
            "position.height_datum", f"must be one of {', '.join(HEIGHT_DATUMS)}, got {r.height_datum!r}"
        )
    q = validate_unit_quaternion(list(r.q_enu_from_cam), "orientation.q_enu_from_cam")
    camera = validate_camera_dict(r.camera.to_dict() if isinstance(r.camera, Camera) else r.camera)
    if r.image_format not in ("jpeg", "png"):
        raise ReferenceValidationError("image", f"format {r.image_format!r} is not jpeg or png")
    if r.captured_at_ms is not None and (
        isinstance(r.captured_at_ms, bool) or not isinstance(r.captured_at_ms, int | np.integer)
    ):
        raise ReferenceValidationError("captured_at", "must be an integer (Unix milliseconds)")
    qc, ecef = pose_from_enu_quaternion(lat, lon, h, q)
    pos_sigma, rot_sigma = validate_pose_sigmas(r.position_sigma_m, r.orientation_sigma_deg)
    capture_id = validate_capture_id(r.capture_id)
    if r.refined is not None:
        validate_refined(r.refined)
    feats: dict[str, tuple[bytes, int]] = {}
    for k, f in r.features.items():
        blob = None
        if isinstance(f, bytes | bytearray | memoryview):
            blob = bytes(f)
            try:
                f = Features.from_bytes(blob)
            except Exception as exc:  # noqa: BLE001 - any decoding problem is a refused write
                raise ReferenceValidationError("features", f"features keyed {k!r} do not decode: {exc}") from exc
        if f.backend != k:
            raise ReferenceValidationError("features", f"features keyed {k!r} come from backend {f.backend!r}")
        if tuple(f.image_size) != (camera.width, camera.height):
            raise ReferenceValidationError(
                "features",
                f"features of a {f.image_size} image for a {camera.width}x{camera.height} camera",
            )
        feats[k] = (blob if blob is not None else f.to_bytes(), len(f))
    try:
        attribution, extra = json.loads(canonical_json(r.attribution)), json.loads(canonical_json(r.extra))
    except (TypeError, ValueError) as exc:
        raise ReferenceValidationError("attribution", f"attribution/extra must be JSON: {exc}") from exc
    return {
        "id": reference_id(source, source_id),
        "source": source,
        "source_id": source_id,
        "captured_at_ms": None if r.captured_at_ms is None else int(r.captured_at_ms),
        "camera": camera,
        "lat": lat,
        "lon": lon,
        "h": h,
        "height_datum": r.height_datum,
        "q": qc,
        "ecef_q": tuple(float(v) for v in ecef.q_wxyz),
        "ecef_t": tuple(float(v) for v in ecef.t),
        "image_bytes": bytes(r.image_bytes),
        "image_format": r.image_format,
        "features": feats,
        "attribution": attribution,
        "extra": extra,
        "created_at": r.created_at,
        "updated_at": r.updated_at,
        "sigmas": (*(pos_sigma or (None,) * 3), *(rot_sigma or (None,) * 3), capture_id),
        "refined": None if r.refined is None else refined_row(r.refined),
    }


def refined_row(r: RefinedPose) -> tuple:
    """The REFINED_COLS values of a refined pose."""
    return (
        *(float(v) for v in r.ecef_q_wxyz),
        *(float(v) for v in r.ecef_t),
        canonical_json(np.asarray(r.covariance, dtype=np.float64).tolist()),
        None if r.common_covariance is None else canonical_json(np.asarray(r.common_covariance).tolist()),
        canonical_json(r.provenance),
        r.version,
        float(r.registered_at),
    )


CONSTRAINT_COLS = "qw, qx, qy, qz, tx, ty, tz, covariance, source, version, created_at"


def constraint_row(k: StoredBatchConstraint) -> tuple:
    """The CONSTRAINT_COLS values of a batch constraint."""
    return (
        *(float(v) for v in k.q_wxyz),
        *(float(v) for v in k.t),
        canonical_json(np.asarray(k.covariance, dtype=np.float64).tolist()),
        k.source,
        k.version,
        float(k.created_at),
    )


def constraint_of_row(ref_a: str, ref_b: str, cid: int, p: Sequence[Any]) -> StoredBatchConstraint:
    """A :class:`StoredBatchConstraint` from CONSTRAINT_COLS values."""
    return StoredBatchConstraint(
        ref_a, ref_b, tuple(float(v) for v in p[0:4]), tuple(float(v) for v in p[4:7]),  # type: ignore[arg-type]
        np.array(json.loads(p[7]), dtype=np.float64), p[8], p[9], float(p[10]), cid,
    )


def refined_of_row(p: Sequence[Any]) -> RefinedPose | None:
    """A :class:`RefinedPose` from REFINED_COLS values (None when the LEFT JOIN found none)."""
    if p[0] is None:
        return None
    return RefinedPose(
        ecef_q_wxyz=tuple(float(v) for v in p[0:4]),  # type: ignore[arg-type]
        ecef_t=tuple(float(v) for v in p[4:7]),  # type: ignore[arg-type]
        covariance=np.array(json.loads(p[7]), dtype=np.float64),
        common_covariance=None if p[8] is None else np.array(json.loads(p[8]), dtype=np.float64),
        provenance=json.loads(p[9]),
        version=p[10],
        registered_at=float(p[11]),
    )


def verify_record(rec: ReferenceRecord, source: str, source_id: str) -> None:
    """Raise when a stored record is not what a write of it would have produced."""
    validate_source(source, source_id)
    if rec.id != reference_id(source, source_id):
        raise StoreCorruptError(f"id does not derive from source {source}:{source_id}")
    validate_position(rec.lat, rec.lon, rec.h)
    q = validate_unit_quaternion(list(rec.q_enu_from_cam), "orientation.q_enu_from_cam")
    validate_camera_dict(rec.camera.to_dict())
    validate_pose_sigmas(rec.position_sigma_m, rec.orientation_sigma_deg)
    validate_capture_id(rec.capture_id)
    if rec.refined is not None:
        validate_refined(rec.refined)
    _, ecef = pose_from_enu_quaternion(rec.lat, rec.lon, rec.h, q)
    dt = float(np.linalg.norm(ecef.t - rec.ecef_from_cam.t))
    dr = float(np.linalg.norm(matrix_to_rotvec(ecef.R @ rec.ecef_from_cam.R.T)))
    if dt > 1e-6 or dr > 1e-9:
        raise StoreCorruptError(f"ecef_from_cam disagrees with the geodetic pose by {dt:.3g} m, {dr:.3g} rad")
