"""What the SQLite and the PostgreSQL stores share: the table layout, validation of a write, row <-> record,
queries, paging, verify and gc, written once in the SQL both dialects speak (``?`` placeholders; the PostgreSQL
adapter, :mod:`.pg`, translates them). A backend adds only its connections, its locks and its spatial index.

Locks (the same contract in both backends):

- :meth:`SQLReferenceStore._write` -- an ingest/update transaction. Blobs are written inside it (before the rows
  that name them commit).
- :meth:`SQLReferenceStore._exclusive` -- a transaction that no ``_write`` runs beside: gc and the unlinking of
  blobs no row names any more. Without it a concurrent ingest could re-reference a blob between our check and the
  unlink. SQLite: both are ``BEGIN IMMEDIATE`` (one writer at a time). PostgreSQL: a transaction advisory lock,
  shared for writes (writers run in parallel), exclusive for gc.

Spatial queries return a conservative candidate set from the backend's index (``_radius_candidates``,
``_bbox_candidates``); the exact filter and the nearest-first order are computed here from the float64 columns
(haversine on the mean sphere), so both backends give the same pages.
"""

from __future__ import annotations

import abc
import json
import logging
import math
import re
import time
from collections.abc import Iterable, Sequence
from contextlib import AbstractContextManager
from typing import Any

import numpy as np

from service import geodesy
from service.localization.camera import Camera
from service.localization.features.base import Features
from service.localization.geometry import Rigid3, matrix_to_rotvec

from .blobs import BlobStore, sha256_hex
from .errors import ReferenceNotFoundError, ReferenceValidationError, StoreCorruptError, TransactionConflict
from .records import (
    HEIGHT_DATUMS,
    FeatureEntry,
    ReferenceRecord,
    RefinedPose,
    StoredBatchConstraint,
    pose_from_enu_quaternion,
    reference_id,
    validate_camera_dict,
    validate_capture_id,
    validate_constraint,
    validate_pose_sigmas,
    validate_position,
    validate_refined,
    validate_source,
    validate_unit_quaternion,
)
from .store import MAX_CONSTRAINTS_PER_PAIR, NewReference, QueryHit, QueryPage, ReferenceStore, VerifyReport

log = logging.getLogger("marloc.reference_cache.store")

# 2: stated pose sigmas + capture id per reference (nullable columns); 3: refined poses beside the stated ones
# (table `refined_poses`, created on open); 4: batch constraints (table `batch_constraints`, created on open).
# Older stores are upgraded on open (:func:`upgrade_statements`).
SCHEMA_VERSION = 4
HEX64 = re.compile(r"\b[0-9a-f]{64}\b")
_DEG_LAT_M_MIN = 110_574.0  # shortest metres per degree of latitude on WGS84 (at the equator)
_HAVERSINE_DEG_M = math.pi / 180.0 * geodesy.MEAN_EARTH_RADIUS_M  # metres per degree on the mean sphere
_CHUNK = 900  # ids per IN (...) list (SQLite's parameter limit is 999)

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
_REF_COLS_R = ", ".join("r." + c.strip() for c in REF_COLS.split(","))
_N_DATA = len(REF_DATA_COLS.split(","))
_N_REF = _N_DATA + 1  # with rid
# Columns of `refined_poses` after `rid` (read after the refs columns and before the feature columns).
REFINED_COLS = (
    "ecef_qw, ecef_qx, ecef_qy, ecef_qz, ecef_tx, ecef_ty, ecef_tz, covariance, common_covariance, provenance, "
    "version, registered_at"
)
_REFINED_COLS_P = ", ".join("p." + c.strip() for c in REFINED_COLS.split(","))
_N_REFINED = len(REFINED_COLS.split(","))


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def lon_ranges(min_lon: float, max_lon: float) -> list[tuple[float, float]]:
    """Longitude intervals of a box; ``min_lon > max_lon`` crosses the antimeridian (two intervals)."""
    if min_lon <= max_lon:
        return [(min_lon, max_lon)]
    return [(min_lon, 180.0), (-180.0, max_lon)]


def radius_box(lat: float, lon: float, radius_m: float) -> tuple[float, float, list[tuple[float, float]]]:
    """Conservative (lat range, lon ranges) enclosing the haversine disc of ``radius_m`` around (lat, lon)."""
    dlat = radius_m / min(_DEG_LAT_M_MIN, _HAVERSINE_DEG_M) * 1.001 + 1e-9
    lat0, lat1 = lat - dlat, lat + dlat
    if lat0 <= -90.0 or lat1 >= 90.0:
        return max(lat0, -90.0), min(lat1, 90.0), [(-180.0, 180.0)]
    cos_min = math.cos(math.radians(max(abs(lat0), abs(lat1))))
    dlon = radius_m / (_HAVERSINE_DEG_M * cos_min) * 1.001 + 1e-9
    if dlon >= 180.0:
        return lat0, lat1, [(-180.0, 180.0)]
    lo0, lo1 = lon - dlon, lon + dlon
    if lo0 < -180.0:
        return lat0, lat1, [(lo0 + 360.0, 180.0), (-180.0, lo1)]
    if lo1 > 180.0:
        return lat0, lat1, [(lo0, 180.0), (-180.0, lo1 - 360.0)]
    return lat0, lat1, [(lo0, lo1)]


def box_centre(min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> tuple[float, float]:
    span = (max_lon - min_lon) % 360.0 if min_lon > max_lon else max_lon - min_lon
    return (min_lat + max_lat) / 2, (min_lon + span / 2 + 180.0) % 360.0 - 180.0


def bbox_enclosing_radius_m(min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> float:
    """Radius (m) of a disc around :func:`box_centre` that contains the whole lat/lon box (conservative)."""
    span = (max_lon - min_lon) % 360.0 if min_lon > max_lon else max_lon - min_lon
    if span >= 180.0:
        return math.pi * geodesy.MEAN_EARTH_RADIUS_M
    c_lat, c_lon = box_centre(min_lat, min_lon, max_lat, max_lon)
    t = np.linspace(0.0, 1.0, 129)
    lons = min_lon + span * t
    lats = min_lat + (max_lat - min_lat) * t
    b_lat = np.concatenate([np.full_like(t, min_lat), np.full_like(t, max_lat), lats, lats])
    b_lon = np.concatenate([lons, lons, np.full_like(t, min_lon), np.full_like(t, min_lon + span)])
    b_lon = (b_lon + 180.0) % 360.0 - 180.0
    d = float(np.max(geodesy.great_circle_distance_m(c_lat, c_lon, b_lat, b_lon)))
    return d * 1.01 + 1.0  # the distance between boundary samples varies by far less than 1 %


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


class SQLReferenceStore(ReferenceStore):
    """The dialect-neutral store. Subclasses provide connections, locks, the spatial index and ``blobs``."""

    blobs: BlobStore
    _retries = 8

    # ------------------------------------------------------------------------------------------ backend hooks

    @abc.abstractmethod
    def _conn(self) -> Any:
        """This thread's connection: ``execute(sql, params)`` -> cursor (``fetchone``/``fetchall``/iteration)."""

    @abc.abstractmethod
    def _write(self) -> AbstractContextManager[Any]:
        """An ingest/update transaction (see module docstring); yields the connection."""

    @abc.abstractmethod
    def _exclusive(self) -> AbstractContextManager[Any]:
        """A transaction no ``_write`` runs beside (gc, unlinking unreferenced blobs)."""

    @abc.abstractmethod
    def _snapshot(self) -> AbstractContextManager[Any]:
        """A read-only transaction with one consistent snapshot (verify)."""

    @abc.abstractmethod
    def _index_put(self, c: Any, rid: int, lat: float, lon: float, new: bool) -> None:
        """Insert or move ``rid``'s spatial index entry (no-op where the index follows the row by itself)."""

    @abc.abstractmethod
    def _index_delete(self, c: Any, rid: int) -> None: ...

    @abc.abstractmethod
    def _radius_candidates(self, lat: float, lon: float, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rid, lat, lon) arrays of a superset of the rows within ``radius_m`` (exact coordinates)."""

    @abc.abstractmethod
    def _bbox_candidates(
        self, min_lat: float, min_lon: float, max_lat: float, max_lon: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rid, lat, lon) arrays of a superset of the rows inside the box."""

    @abc.abstractmethod
    def _index_entries(self, c: Any) -> dict[int, tuple[float, float, float, float]]:
        """rid -> (min_lat, max_lat, min_lon, max_lon) of every spatial index entry (verify)."""

    @abc.abstractmethod
    def _database_errors(self, c: Any) -> list[str]:
        """The database's own integrity checks (verify), as report lines."""

    @abc.abstractmethod
    def _database_bytes(self) -> int: ...

    _LICENSE_SQL = "json_extract(attribution, '$.license')"

    # ------------------------------------------------------------------------------------------ helpers

    def _retrying(self, fn: Any) -> Any:
        for attempt in range(self._retries):
            try:
                return fn()
            except TransactionConflict:
                if attempt == self._retries - 1:
                    raise
                time.sleep(0.01 * (attempt + 1))
        raise AssertionError("unreachable")  # pragma: no cover

    @staticmethod
    def _as_bytes(v: Any) -> bytes:
        return bytes(v) if not isinstance(v, bytes) else v

    # ------------------------------------------------------------------------------------------ writes

    def put_many(self, refs: Sequence[NewReference]) -> list[ReferenceRecord]:
        prepared = [prepare(r) for r in refs]  # validation + serialisation outside the lock
        seen: set[tuple[str, str]] = set()
        for p in prepared:
            key = (p["source"], p["source_id"])
            if key in seen:
                raise ReferenceValidationError("source_id", f"duplicate source id {key[1]!r} in one batch")
            seen.add(key)
        t0 = time.monotonic()
        # Rows in the given order (it is the insertion order `list` reports); blobs in hash order. Two PostgreSQL
        # writers that lock shared rows in opposite orders lose a deadlock and re-run (`_retrying`).
        self._retrying(lambda: self._put_prepared(prepared))
        ids = [p["id"] for p in prepared]
        log.info(
            "stored references",
            extra={"event": "cache.put", "count": len(ids), "seconds": round(time.monotonic() - t0, 4)},
        )
        out = []
        for ref_id in ids:
            rec = self.get(ref_id)
            if rec is None:  # deleted by another writer right after our commit
                raise ReferenceNotFoundError(f"reference {ref_id!r} was deleted while it was stored")
            out.append(rec)
        return out

    def _put_prepared(self, prepared: list[dict[str, Any]]) -> None:
        blobs = sorted(
            {p["image_bytes"] for p in prepared} | {b for p in prepared for b, _ in p["features"].values()},
            key=sha256_hex,
        )
        with self._write() as c:
            now = time.time()
            by_bytes = {b: self.blobs.put(b) for b in blobs}
            for p in prepared:
                image_hash = by_bytes[p["image_bytes"]]
                values = (
                    p["captured_at_ms"],
                    p["camera"].model,
                    p["camera"].width,
                    p["camera"].height,
                    canonical_json(list(p["camera"].params)),
                    p["lat"],
                    p["lon"],
                    p["h"],
                    p["height_datum"],
                    *p["q"],
                    *p["ecef_q"],
                    *p["ecef_t"],
                    image_hash,
                    p["image_format"],
                    len(p["image_bytes"]),
                    canonical_json(p["attribution"]),
                    canonical_json(p["extra"]),
                )
                created = p["created_at"] if p["created_at"] is not None else now
                updated = p["updated_at"] if p["updated_at"] is not None else now
                rid, old_hash = self._lock_row(c, p["source"], p["source_id"])
                old_pose = None if rid is None else self._stated_pose(c, rid)
                if rid is None:
                    row = c.execute(
                        f"INSERT INTO refs ({REF_DATA_COLS}) VALUES ({', '.join(['?'] * _N_DATA)}) "
                        # no conflict target: `id` is derived from (source, source_id), so a concurrent writer's
                        # row violates both unique indexes, and PostgreSQL only absorbs a named target's violation
                        "ON CONFLICT DO NOTHING RETURNING rid",
                        (p["id"], p["source"], p["source_id"], *values, created, updated, *p["sigmas"]),
                    ).fetchone()
                    if row is not None:
                        rid = int(row[0])
                        self._index_put(c, rid, p["lat"], p["lon"], True)
                    else:  # another writer inserted it since our look-up (PostgreSQL): update theirs
                        rid, old_hash = self._lock_row(c, p["source"], p["source_id"])
                        if rid is None:
                            raise TransactionConflict("row vanished between insert and update")
                        old_pose = self._stated_pose(c, rid)
                if old_hash is not None:
                    c.execute(
                        "UPDATE refs SET captured_at_ms=?, camera_model=?, width=?, height=?, camera_params=?, "
                        "lat=?, lon=?, h=?, height_datum=?, qw=?, qx=?, qy=?, qz=?, ecef_qw=?, ecef_qx=?, "
                        "ecef_qy=?, ecef_qz=?, ecef_tx=?, ecef_ty=?, ecef_tz=?, image_sha256=?, image_format=?, "
                        "image_bytes=?, attribution=?, extra=?, updated_at=?, created_at=COALESCE(?, created_at), "
                        "pos_sigma_e=?, pos_sigma_n=?, pos_sigma_u=?, rot_sigma_e=?, rot_sigma_n=?, rot_sigma_u=?, "
                        "capture_id=? WHERE rid=?",
                        (*values, updated, p["created_at"], *p["sigmas"], rid),
                    )
                    self._index_put(c, rid, p["lat"], p["lon"], False)
                    if old_hash != image_hash:  # features of the old image must not survive
                        c.execute("DELETE FROM features WHERE rid = ?", (rid,))
                        c.execute("DELETE FROM global_descriptors WHERE rid = ?", (rid,))
                        # a batch measured the old image's camera: its constraints do not hold for another image
                        c.execute("DELETE FROM batch_constraints WHERE rid_a = ? OR rid_b = ?", (rid, rid))
                    new_pose = (*p["q"], *p["ecef_q"], *p["ecef_t"], *p["sigmas"])
                    if old_pose != new_pose:  # a registration refined the old stated pose: it no longer applies
                        c.execute("DELETE FROM refined_poses WHERE rid = ?", (rid,))
                if p["refined"] is not None:
                    self._upsert_refined(c, rid, p["refined"])
                for k, (blob, n) in p["features"].items():
                    self._upsert_features(c, rid, k, by_bytes[blob], n, now)

    @staticmethod
    def _stated_pose(c: Any, rid: int) -> tuple:
        """What a refined pose depends on: the stated orientation, ECEF pose, sigmas and capture of ``rid``."""
        return tuple(
            c.execute(
                "SELECT qw, qx, qy, qz, ecef_qw, ecef_qx, ecef_qy, ecef_qz, ecef_tx, ecef_ty, ecef_tz, pos_sigma_e, "
                "pos_sigma_n, pos_sigma_u, rot_sigma_e, rot_sigma_n, rot_sigma_u, capture_id FROM refs WHERE rid = ?",
                (rid,),
            ).fetchone()
        )

    @staticmethod
    def _upsert_refined(c: Any, rid: int, values: tuple) -> None:
        cols = [x.strip() for x in REFINED_COLS.split(",")]
        c.execute(
            f"INSERT INTO refined_poses (rid, {REFINED_COLS}) VALUES ({', '.join(['?'] * (len(cols) + 1))}) "
            "ON CONFLICT (rid) DO UPDATE SET " + ", ".join(f"{k} = excluded.{k}" for k in cols),
            (rid, *values),
        )

    def put_refined(self, ref_id: str, refined: RefinedPose, updated_at: float | None = None) -> ReferenceRecord:
        validate_refined(refined)
        values = refined_row(refined)

        def run() -> None:
            with self._write() as c:
                row = self._lock_ref(c, ref_id, "rid, updated_at")
                if row is None:
                    raise ReferenceNotFoundError(f"no reference {ref_id!r}")
                if updated_at is not None and float(row[1]) != float(updated_at):
                    raise ReferenceValidationError(
                        "refined_pose",
                        "the reference was updated since it was registered",
                        "stale_registration",
                    )
                self._upsert_refined(c, int(row[0]), values)
                # the pose the localizer gets changed: a new record version (worker state and LRU follow it)
                now = max(time.time(), float(row[1]) + 1e-6)
                c.execute("UPDATE refs SET updated_at = ? WHERE rid = ?", (now, row[0]))

        self._retrying(run)
        rec = self.get(ref_id)
        if rec is None:
            raise ReferenceNotFoundError(f"reference {ref_id!r} was deleted while its refined pose was stored")
        return rec

    def clear_refined(self, ref_ids: Sequence[str] | None = None) -> int:
        def run() -> int:
            with self._write() as c:
                if ref_ids is None:
                    rids = [int(r[0]) for r in c.execute("SELECT rid FROM refined_poses")]
                else:
                    rids = []
                    ids = list(ref_ids)
                    for i in range(0, len(ids), _CHUNK):
                        chunk = ids[i : i + _CHUNK]
                        q = (
                            "SELECT p.rid FROM refined_poses p JOIN refs r ON r.rid = p.rid "
                            f"WHERE r.id IN ({','.join('?' * len(chunk))})"
                        )
                        rids += [int(r[0]) for r in c.execute(q, chunk)]
                now = time.time()
                for i in range(0, len(rids), _CHUNK):
                    chunk = rids[i : i + _CHUNK]
                    marks = ",".join("?" * len(chunk))
                    c.execute(f"DELETE FROM refined_poses WHERE rid IN ({marks})", chunk)
                    c.execute(f"UPDATE refs SET updated_at = ? WHERE rid IN ({marks})", (now, *chunk))
                return len(rids)

        return self._retrying(run)

    def put_constraints(self, constraints: Sequence[StoredBatchConstraint]) -> int:
        cons = list(constraints)
        for k in cons:
            validate_constraint(k)
        if not cons:
            return 0

        def run() -> int:
            with self._write() as c:
                rid: dict[str, int] = {}
                for ref_id in sorted({x for k in cons for x in (k.ref_a, k.ref_b)}):
                    row = self._lock_ref(c, ref_id, "rid")
                    if row is None:
                        raise ReferenceNotFoundError(f"no reference {ref_id!r}")
                    rid[ref_id] = int(row[0])
                for k in cons:
                    c.execute(
                        f"INSERT INTO batch_constraints (rid_a, rid_b, {CONSTRAINT_COLS}) "
                        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (rid[k.ref_a], rid[k.ref_b], *constraint_row(k)),
                    )
                for a, b in {(rid[k.ref_a], rid[k.ref_b]) for k in cons}:  # the newest per pair, either order
                    old = [
                        int(r[0])
                        for r in c.execute(
                            "SELECT cid FROM batch_constraints WHERE (rid_a = ? AND rid_b = ?) OR (rid_a = ? AND "
                            "rid_b = ?) ORDER BY created_at DESC, cid DESC",
                            (a, b, b, a),
                        )
                    ][MAX_CONSTRAINTS_PER_PAIR:]
                    for i in range(0, len(old), _CHUNK):
                        chunk = old[i : i + _CHUNK]
                        c.execute(f"DELETE FROM batch_constraints WHERE cid IN ({','.join('?' * len(chunk))})", chunk)
                return len(cons)

        return self._retrying(run)

    def constraints_among(self, ref_ids: Sequence[str]) -> list[StoredBatchConstraint]:
        ids = sorted(set(ref_ids))
        if not ids:
            return []
        c = self._conn()
        rid_of: dict[int, str] = {}
        for i in range(0, len(ids), _CHUNK):
            chunk = ids[i : i + _CHUNK]
            for r in c.execute(f"SELECT rid, id FROM refs WHERE id IN ({','.join('?' * len(chunk))})", chunk):
                rid_of[int(r[0])] = r[1]
        rids = sorted(rid_of)
        out: list[StoredBatchConstraint] = []
        for i in range(0, len(rids), _CHUNK):
            chunk = rids[i : i + _CHUNK]
            q = (
                f"SELECT cid, rid_a, rid_b, {CONSTRAINT_COLS} FROM batch_constraints "
                f"WHERE rid_a IN ({','.join('?' * len(chunk))})"
            )
            for r in c.execute(q, chunk):
                if int(r[2]) in rid_of:
                    out.append(constraint_of_row(rid_of[int(r[1])], rid_of[int(r[2])], int(r[0]), r[3:]))
        out.sort(key=lambda k: (k.created_at, k.cid or 0))
        return out

    @staticmethod
    def _upsert_features(c: Any, rid: int, key: str, digest: str, n: int, now: float) -> None:
        c.execute(
            "INSERT INTO features (rid, backend_key, sha256, num_keypoints, created_at) VALUES (?, ?, ?, ?, ?) "
            "ON CONFLICT (rid, backend_key) DO UPDATE SET sha256 = excluded.sha256, "
            "num_keypoints = excluded.num_keypoints, created_at = excluded.created_at",
            (rid, key, digest, n, now),
        )

    _FOR_UPDATE = ""  # PostgreSQL: " FOR UPDATE" (SQLite's write lock already excludes other writers)

    def _lock_row(self, c: Any, source: str, source_id: str) -> tuple[int | None, str | None]:
        row = c.execute(
            f"SELECT rid, image_sha256 FROM refs WHERE source = ? AND source_id = ?{self._FOR_UPDATE}",
            (source, source_id),
        ).fetchone()
        return (None, None) if row is None else (int(row[0]), row[1])

    def _lock_ref(self, c: Any, ref_id: str, cols: str) -> tuple | None:
        return c.execute(f"SELECT {cols} FROM refs WHERE id = ?{self._FOR_UPDATE}", (ref_id,)).fetchone()

    def put_features(self, ref_id: str, features: Features, image_sha256: str | None = None) -> ReferenceRecord:
        blob = features.to_bytes()

        def run() -> None:
            with self._write() as c:
                row = self._lock_ref(c, ref_id, "rid, width, height, image_sha256")
                if row is None:
                    raise ReferenceNotFoundError(f"no reference {ref_id!r}")
                if image_sha256 is not None and row[3] != image_sha256:
                    raise ReferenceValidationError(
                        "features", "the reference's image changed since these features were computed", "stale_features"
                    )
                if tuple(features.image_size) != (row[1], row[2]):
                    raise ReferenceValidationError(
                        "features", f"features of a {features.image_size} image for a {row[1]}x{row[2]} reference"
                    )
                digest = self.blobs.put(blob)
                self._upsert_features(c, int(row[0]), features.backend, digest, len(features), time.time())

        self._retrying(run)
        rec = self.get(ref_id)
        if rec is None:
            raise ReferenceNotFoundError(f"reference {ref_id!r} was deleted while its features were stored")
        return rec

    def put_global_descriptor(self, ref_id: str, key: str, descriptor: np.ndarray) -> None:
        d = np.asarray(descriptor, dtype=np.float32).reshape(-1)
        if not np.all(np.isfinite(d)):
            raise ReferenceValidationError("global_descriptor", "must be finite")
        blob = d.tobytes()

        def run() -> None:
            with self._write() as c:
                row = self._lock_ref(c, ref_id, "rid")
                if row is None:
                    raise ReferenceNotFoundError(f"no reference {ref_id!r}")
                digest = self.blobs.put(blob)
                c.execute(
                    "INSERT INTO global_descriptors (rid, key, sha256, dim) VALUES (?, ?, ?, ?) "
                    "ON CONFLICT (rid, key) DO UPDATE SET sha256 = excluded.sha256, dim = excluded.dim",
                    (row[0], key, digest, int(d.size)),
                )

        self._retrying(run)

    def delete(self, ref_id: str) -> bool:
        def run() -> set[str] | None:
            with self._write() as c:
                row = self._lock_ref(c, ref_id, "rid, image_sha256")
                if row is None:
                    return None
                rid = int(row[0])
                hashes = {row[1]}
                hashes |= {r[0] for r in c.execute("SELECT sha256 FROM features WHERE rid = ?", (rid,))}
                hashes |= {r[0] for r in c.execute("SELECT sha256 FROM global_descriptors WHERE rid = ?", (rid,))}
                c.execute("DELETE FROM features WHERE rid = ?", (rid,))
                c.execute("DELETE FROM global_descriptors WHERE rid = ?", (rid,))
                c.execute("DELETE FROM refined_poses WHERE rid = ?", (rid,))
                c.execute("DELETE FROM batch_constraints WHERE rid_a = ? OR rid_b = ?", (rid, rid))
                self._index_delete(c, rid)
                c.execute("DELETE FROM refs WHERE rid = ?", (rid,))
                return hashes

        hashes = self._retrying(run)
        if hashes is None:
            return False
        self._unlink_if_unreferenced(hashes)
        log.info("deleted reference", extra={"event": "cache.delete", "ref_id": ref_id})
        return True

    def delete_features(self, backend_key: str | None = None, keep: Sequence[str] = ()) -> int:
        def run() -> list[tuple]:
            with self._write() as c:
                if backend_key is not None:
                    where, args = "backend_key = ?", (backend_key,)
                else:
                    where = f"backend_key NOT IN ({', '.join('?' * len(keep)) or chr(39) * 2})"
                    args = tuple(keep)
                rows = c.execute(f"SELECT sha256 FROM features WHERE {where}", args).fetchall()
                c.execute(f"DELETE FROM features WHERE {where}", args)
                return rows

        rows = self._retrying(run)
        self._unlink_if_unreferenced({r[0] for r in rows})
        return len(rows)

    @staticmethod
    def _referenced(c: Any, digest: str) -> bool:
        return (
            c.execute("SELECT 1 FROM refs WHERE image_sha256 = ? LIMIT 1", (digest,)).fetchone() is not None
            or c.execute("SELECT 1 FROM features WHERE sha256 = ? LIMIT 1", (digest,)).fetchone() is not None
            or c.execute("SELECT 1 FROM global_descriptors WHERE sha256 = ? LIMIT 1", (digest,)).fetchone() is not None
        )

    def _unlink_if_unreferenced(self, hashes: set[str]) -> int:
        def run() -> int:
            n = 0
            with self._exclusive() as c:  # no ingest can re-reference a hash meanwhile
                for d in sorted(hashes):
                    if not self._referenced(c, d) and self.blobs.delete(d):
                        n += 1
            return n

        return self._retrying(run)

    # ------------------------------------------------------------------------------------------ reads

    def _records(self, c: Any, rows: list[tuple]) -> list[ReferenceRecord]:
        """Records of ``refs`` rows (REF_COLS), their features read with a second statement (callers that need
        one snapshot run both in a transaction; :meth:`_fetch` does it in one statement)."""
        if not rows:
            return []
        rids = [int(r[0]) for r in rows]
        feats: dict[int, dict[str, FeatureEntry]] = {rid: {} for rid in rids}
        for i in range(0, len(rids), _CHUNK):
            chunk = rids[i : i + _CHUNK]
            marks = ",".join("?" * len(chunk))
            q = f"SELECT rid, backend_key, sha256, num_keypoints FROM features WHERE rid IN ({marks})"
            for rid, k, sha, n in c.execute(q, chunk):
                feats[int(rid)][k] = FeatureEntry(k, sha, int(n))
        refined: dict[int, RefinedPose | None] = {}
        for i in range(0, len(rids), _CHUNK):
            chunk = rids[i : i + _CHUNK]
            q = f"SELECT rid, {REFINED_COLS} FROM refined_poses WHERE rid IN ({','.join('?' * len(chunk))})"
            for row in c.execute(q, chunk):
                refined[int(row[0])] = refined_of_row(row[1:])
        return [self._record(r, feats[int(r[0])], refined.get(int(r[0]))) for r in rows]

    def _fetch(self, where: str, params: Sequence[Any], order: str = "") -> list[ReferenceRecord]:
        """Records matching ``where`` (on ``r.``-prefixed columns), in ``order``; see :meth:`_fetch_map`."""
        return list(self._fetch_map(where, params, order).values())

    def _fetch_map(self, where: str, params: Sequence[Any], order: str = "") -> dict[int, ReferenceRecord]:
        """rid -> record matching ``where``, each row with its features from ONE statement (a LEFT JOIN), so a
        record and its features always come from the same moment, without a transaction."""
        rows = self._conn().execute(
            f"SELECT {_REF_COLS_R}, {_REFINED_COLS_P}, f.backend_key, f.sha256, f.num_keypoints FROM refs r "
            f"LEFT JOIN refined_poses p ON p.rid = r.rid LEFT JOIN features f ON f.rid = r.rid WHERE {where} {order}",
            params,
        )
        by_rid: dict[int, tuple[tuple, tuple, dict[str, FeatureEntry]]] = {}
        n_head = _N_REF + _N_REFINED
        for row in rows:
            ref_row, refined_row_, (k, sha, n) = row[:_N_REF], row[_N_REF:n_head], row[n_head:]
            entry = by_rid.setdefault(int(ref_row[0]), (ref_row, refined_row_, {}))
            if k is not None:
                entry[2][k] = FeatureEntry(k, sha, int(n))
        return {rid: self._record(r, feats, refined_of_row(p)) for rid, (r, p, feats) in by_rid.items()}

    @staticmethod
    def _record(r: tuple, feats: dict[str, FeatureEntry], refined: RefinedPose | None = None) -> ReferenceRecord:
        (rid, ref_id, source, source_id, cap, model, w, h_px, params, lat, lon, h, datum) = r[:13]
        (qw, qx, qy, qz, eqw, eqx, eqy, eqz, etx, ety, etz) = r[13:24]
        (img, fmt, nbytes, attr, extra, created, updated) = r[24:31]
        (pe, pn, pu, re_, rn, ru, capture) = r[31:38]
        return ReferenceRecord(
            id=ref_id,
            source=source,
            source_id=source_id,
            captured_at_ms=None if cap is None else int(cap),
            camera=Camera(model, int(w), int(h_px), tuple(json.loads(params))),
            lat=lat,
            lon=lon,
            h=h,
            height_datum=datum,
            q_enu_from_cam=(qw, qx, qy, qz),
            ecef_from_cam=Rigid3.from_qt([eqw, eqx, eqy, eqz], [etx, ety, etz]),
            image_sha256=img,
            image_format=fmt,
            image_size_bytes=int(nbytes),
            features=feats,
            attribution=json.loads(attr),
            extra=json.loads(extra),
            created_at=created,
            updated_at=updated,
            position_sigma_m=None if pe is None else (float(pe), float(pn), float(pu)),
            orientation_sigma_deg=None if re_ is None else (float(re_), float(rn), float(ru)),
            capture_id=capture,
            refined=refined,
        )

    def get(self, ref_id: str) -> ReferenceRecord | None:
        recs = self._fetch("r.id = ?", (ref_id,))
        return recs[0] if recs else None

    def get_by_source(self, source: str, source_id: str) -> ReferenceRecord | None:
        recs = self._fetch("r.source = ? AND r.source_id = ?", (source, source_id))
        return recs[0] if recs else None

    def existing_source_ids(self, source: str, source_ids: Sequence[str]) -> set[str]:
        c = self._conn()
        out: set[str] = set()
        ids = list(source_ids)
        for i in range(0, len(ids), _CHUNK):
            chunk = ids[i : i + _CHUNK]
            q = f"SELECT source_id FROM refs WHERE source = ? AND source_id IN ({','.join('?' * len(chunk))})"
            out |= {r[0] for r in c.execute(q, (source, *chunk))}
        return out

    def count(self, source: str | None = None) -> int:
        c = self._conn()
        if source is None:
            return int(c.execute("SELECT COUNT(*) FROM refs").fetchone()[0])
        return int(c.execute("SELECT COUNT(*) FROM refs WHERE source = ?", (source,)).fetchone()[0])

    @staticmethod
    def _check_paging(limit: int, offset: int) -> None:
        if limit < 0 or offset < 0:
            raise ValueError(f"limit and offset must be >= 0, got limit={limit}, offset={offset}")

    def list(self, *, source: str | None = None, limit: int = 100, offset: int = 0) -> QueryPage:
        self._check_paging(limit, offset)
        where, args = ("source = ?", (source,)) if source else ("1 = 1", ())
        page = f"r.rid IN (SELECT rid FROM refs WHERE {where} ORDER BY rid LIMIT ? OFFSET ?)"
        recs = self._fetch(page, (*args, limit, offset), "ORDER BY r.rid")
        total = int(self._conn().execute(f"SELECT COUNT(*) FROM refs WHERE {where}", args).fetchone()[0])
        return QueryPage([QueryHit(r, 0.0) for r in recs], total, offset, limit)

    def _page(self, rids: np.ndarray, dist: np.ndarray, limit: int, offset: int) -> QueryPage:
        order = np.lexsort((rids, dist))
        sel = order[offset : offset + limit]
        page = [int(r) for r in rids[sel]]
        by_rid: dict[int, ReferenceRecord] = {}
        for i in range(0, len(page), _CHUNK):
            chunk = page[i : i + _CHUNK]
            by_rid.update(self._fetch_map(f"r.rid IN ({','.join('?' * len(chunk))})", chunk))
        # a row deleted between the candidate query and this read is left out of the page
        hits = [
            QueryHit(by_rid[int(r)], float(d)) for r, d in zip(rids[sel], dist[sel], strict=True) if int(r) in by_rid
        ]
        return QueryPage(hits, len(rids), offset, limit)

    def query_radius(self, lat: float, lon: float, radius_m: float, *, limit: int = 100, offset: int = 0) -> QueryPage:
        self._check_paging(limit, offset)
        lat, lon, _ = validate_position(lat, lon, 0.0, "query")
        if not (math.isfinite(radius_m) and radius_m >= 0):
            raise ReferenceValidationError("radius_m", f"must be a finite non-negative number, got {radius_m!r}")
        rids, lats, lons = self._radius_candidates(lat, lon, float(radius_m))
        dist = geodesy.great_circle_distance_m(lat, lon, lats, lons) if len(rids) else np.zeros(0)
        keep = dist <= radius_m
        return self._page(rids[keep], dist[keep], limit, offset)

    def query_bbox(
        self,
        min_lat: float,
        min_lon: float,
        max_lat: float,
        max_lon: float,
        *,
        limit: int = 100,
        offset: int = 0,
        near: tuple[float, float] | None = None,
    ) -> QueryPage:
        self._check_paging(limit, offset)
        min_lat, min_lon, _ = validate_position(min_lat, min_lon, 0.0, "bbox.min")
        max_lat, max_lon, _ = validate_position(max_lat, max_lon, 0.0, "bbox.max")
        if min_lat > max_lat:
            raise ReferenceValidationError("bbox", f"min_lat {min_lat} > max_lat {max_lat}")
        ranges = lon_ranges(min_lon, max_lon)
        rids, lats, lons = self._bbox_candidates(min_lat, min_lon, max_lat, max_lon)
        inside = (lats >= min_lat) & (lats <= max_lat)
        inside &= np.any([(lons >= a) & (lons <= b) for a, b in ranges], axis=0) if len(rids) else inside
        rids, lats, lons = rids[inside], lats[inside], lons[inside]
        if near is None:
            near = box_centre(min_lat, min_lon, max_lat, max_lon)
        dist = geodesy.great_circle_distance_m(near[0], near[1], lats, lons) if len(rids) else np.zeros(0)
        return self._page(rids, dist, limit, offset)

    def _blob_of(self, record: ReferenceRecord, digest: str) -> bytes:
        """Bytes of a blob ``record`` names. A blob that is missing because the record was deleted or re-ingested
        since it was read raises :class:`ReferenceNotFoundError` (callers skip it); one that is missing while a row
        still names it is corruption (:class:`StoreCorruptError`)."""
        try:
            return self.blobs.get(digest)
        except StoreCorruptError:
            if not self._referenced(self._conn(), digest):
                raise ReferenceNotFoundError(
                    f"reference {record.id!r} was deleted or re-ingested while it was read"
                ) from None
            raise

    def load_image_bytes(self, record: ReferenceRecord) -> bytes:
        return self._blob_of(record, record.image_sha256)

    def load_feature_bytes(self, record: ReferenceRecord, backend_key: str) -> bytes | None:
        entry = record.features.get(backend_key)
        return None if entry is None else self._blob_of(record, entry.sha256)

    def load_features(self, record: ReferenceRecord, backend_key: str) -> Features | None:
        blob = self.load_feature_bytes(record, backend_key)
        if blob is None:
            return None
        f = Features.from_bytes(blob)
        if f.backend != backend_key:
            raise StoreCorruptError(f"{record.id}: features stored under {backend_key!r} are from {f.backend!r}")
        return f

    def load_global_descriptor(self, record: ReferenceRecord, key: str) -> np.ndarray | None:
        row = (
            self._conn()
            .execute(
                "SELECT g.sha256, g.dim FROM global_descriptors g JOIN refs r ON r.rid = g.rid "
                "WHERE r.id = ? AND g.key = ?",
                (record.id, key),
            )
            .fetchone()
        )
        if row is None:
            return None
        d = np.frombuffer(self._blob_of(record, row[0]), dtype=np.float32)
        if d.size != row[1]:
            raise StoreCorruptError(f"{record.id}: global descriptor {key!r} has {d.size} values, expected {row[1]}")
        return d.copy()

    def global_descriptor_keys(self, ref_id: str) -> list[str]:
        rows = (
            self._conn()
            .execute(
                "SELECT g.key FROM global_descriptors g JOIN refs r ON r.rid = g.rid WHERE r.id = ? ORDER BY g.key",
                (ref_id,),
            )
            .fetchall()
        )
        return [r[0] for r in rows]

    # ------------------------------------------------------------------------------------------ maintenance

    @staticmethod
    def _referenced_set(c: Any) -> set[str]:
        refs = {r[0] for r in c.execute("SELECT image_sha256 FROM refs")}
        refs |= {r[0] for r in c.execute("SELECT sha256 FROM features")}
        refs |= {r[0] for r in c.execute("SELECT sha256 FROM global_descriptors")}
        return refs

    def stats(self) -> dict[str, Any]:
        c = self._conn()
        by_source = {k: int(n) for k, n in c.execute("SELECT source, COUNT(*) FROM refs GROUP BY source")}
        feats = {
            k: {"references": int(n), "keypoints_mean": round(float(m or 0), 1)}
            for k, n, m in c.execute(
                "SELECT backend_key, COUNT(*), AVG(num_keypoints) FROM features GROUP BY backend_key"
            )
        }
        ext = c.execute(
            "SELECT MIN(lat), MIN(lon), MAX(lat), MAX(lon), MIN(captured_at_ms), MAX(captured_at_ms), "
            "SUM(image_bytes) FROM refs"
        ).fetchone()
        datums = {k: int(n) for k, n in c.execute("SELECT height_datum, COUNT(*) FROM refs GROUP BY height_datum")}
        licences = {
            k: int(n)
            for k, n in c.execute(
                f"SELECT COALESCE({self._LICENSE_SQL}, 'unknown') AS lic, COUNT(*) FROM refs GROUP BY lic"
            )
        }
        registered = int(c.execute("SELECT COUNT(*) FROM refined_poses").fetchone()[0])
        return {
            "references": int(sum(by_source.values())),
            "by_source": by_source,
            "registered": registered,
            "features": feats,
            "height_datum": datums,
            "licenses": licences,
            "bbox": None
            if ext[0] is None
            else {"min_lat": ext[0], "min_lon": ext[1], "max_lat": ext[2], "max_lon": ext[3]},
            "captured_at_ms": None if ext[4] is None else {"min": int(ext[4]), "max": int(ext[5])},
            "image_bytes": int(ext[6] or 0),
            "database_bytes": self._database_bytes(),
            "root": self.location,
            "schema_version": SCHEMA_VERSION,
        }

    def verify(self, deep: bool = True) -> VerifyReport:
        errors: list[str] = []
        warnings: list[str] = []
        checked = {"references": 0, "features": 0, "global_descriptors": 0, "files": 0, "index_entries": 0}
        with self._snapshot() as c:  # one consistent read snapshot
            errors += self._database_errors(c)
            rows = c.execute(f"SELECT {REF_COLS} FROM refs").fetchall()
            index = self._index_entries(c)
            checked["index_entries"] = len(index)
            feature_rows = c.execute(
                "SELECT r.id, f.backend_key, f.sha256, f.num_keypoints, r.width, r.height "
                "FROM features f JOIN refs r ON r.rid = f.rid"
            ).fetchall()
            gd_rows = c.execute(
                "SELECT r.id, g.key, g.sha256, g.dim FROM global_descriptors g JOIN refs r ON r.rid = g.rid"
            ).fetchall()
            referenced = self._referenced_set(c)
            records: list[tuple[tuple, ReferenceRecord | Exception]] = []
            for r in rows:
                try:
                    records.append((r, self._records(c, [r])[0]))
                except Exception as exc:  # noqa: BLE001 - every problem becomes a report line
                    records.append((r, exc))
        seen_ids: set[str] = set()
        for r, rec in records:
            checked["references"] += 1
            rid, ref_id = int(r[0]), r[1]
            if ref_id in seen_ids:
                errors.append(f"{ref_id}: duplicate id")
            seen_ids.add(ref_id)
            if isinstance(rec, Exception):
                errors.append(f"{ref_id}: unreadable row: {rec}")
                index.pop(rid, None)
                continue
            try:
                verify_record(rec, r[2], r[3])
            except Exception as exc:  # noqa: BLE001
                errors.append(f"{ref_id}: invalid row: {exc}")
            box = index.pop(rid, None)
            if box is None:
                errors.append(f"{ref_id}: missing from the spatial index")
            elif not (box[0] <= rec.lat <= box[1] and box[2] <= rec.lon <= box[3]):
                errors.append(f"{ref_id}: index box {box} does not contain ({rec.lat}, {rec.lon})")
            elif max(box[1] - box[0], box[3] - box[2]) > 1e-4:
                errors.append(f"{ref_id}: index box {box} is not a point")
            errors += self._verify_file(rec.image_sha256, f"{ref_id}: image", deep, rec.image_size_bytes)
            checked["files"] += 1
            if deep and not any(e.startswith(f"{ref_id}: image") for e in errors):
                try:
                    img = self.load_image(rec)
                except ReferenceNotFoundError:  # deleted since the snapshot: re-checked below like any missing file
                    errors.append(f"{ref_id}: image file {rec.image_sha256} is missing")
                    continue
                try:
                    if img.shape[1] != rec.camera.width or img.shape[0] != rec.camera.height:
                        errors.append(
                            f"{ref_id}: image is {img.shape[1]}x{img.shape[0]}, camera says "
                            f"{rec.camera.width}x{rec.camera.height}"
                        )
                except Exception as exc:  # noqa: BLE001
                    errors.append(f"{ref_id}: image does not decode: {exc}")
        for rid in index:
            errors.append(f"spatial index entry {rid} has no reference row")
        for ref_id, key, sha, n, w, h in feature_rows:
            checked["features"] += 1
            checked["files"] += 1
            errs = self._verify_file(sha, f"{ref_id}: features {key}", deep)
            errors += errs
            if deep and not errs:
                try:
                    blob = self.blobs.get(sha)
                except StoreCorruptError:  # deleted since the snapshot: re-checked below like any missing file
                    errors.append(f"{ref_id}: features {key} file {sha} is missing")
                    continue
                try:
                    f = Features.from_bytes(blob)
                    if f.backend != key or len(f) != n or tuple(f.image_size) != (w, h):
                        errors.append(f"{ref_id}: features {key} content mismatch (backend {f.backend}, {len(f)} kp)")
                except Exception as exc:  # noqa: BLE001
                    errors.append(f"{ref_id}: features {key} do not decode: {exc}")
        for ref_id, key, sha, dim in gd_rows:
            checked["global_descriptors"] += 1
            checked["files"] += 1
            errors += self._verify_file(sha, f"{ref_id}: global descriptor {key}", deep, 4 * int(dim))
        # A row deleted (and its files collected) after our snapshot is not corruption: re-check missing files
        # against the current state and drop errors about files that nothing references any more.
        missing = [e for e in errors if e.endswith(" is missing")]
        if missing:
            c2 = self._conn()
            gone = {e for e in missing if not any(self._referenced(c2, d) for d in HEX64.findall(e))}
            if gone:
                warnings.append(f"{len(gone)} files of rows deleted during the check were not verified")
                errors = [e for e in errors if e not in gone]
        unreferenced = [d for d in self.blobs.iter_digests() if d not in referenced]
        temporaries = list(self.blobs.iter_temporaries())
        stray = self.blobs.stray_paths()
        if stray:
            warnings.append(f"{len(stray)} stray files in the blob store (not blobs)")
        if unreferenced or temporaries:
            warnings.append(
                f"{len(unreferenced)} unreferenced files and {len(temporaries)} partial writes "
                "(never served; `marloc cache gc` removes them)"
            )
        return VerifyReport(
            ok=not errors,
            errors=errors,
            warnings=warnings,
            checked=checked,
            garbage={"unreferenced_files": len(unreferenced), "partial_writes": len(temporaries)},
        )

    def _verify_file(self, digest: str, what: str, deep: bool, size: int | None = None) -> list[str]:
        missing = [f"{what} file {digest} is missing"]  # also when it vanishes between our calls (a deletion)
        try:
            if not self.blobs.exists(digest):
                return missing
            got = self.blobs.size(digest)
            if size is not None and got != size:
                return [f"{what} file {digest} has {got} bytes, expected {size}"]
            if deep and sha256_hex(self.blobs.get(digest)) != digest:
                return [f"{what} file {digest} does not match its sha256"]
        except FileNotFoundError:
            return missing
        except StoreCorruptError as exc:
            return missing if str(exc).endswith(" is missing") else [f"{what} file {digest}: {exc}"]
        except (OSError, ValueError) as exc:
            return [f"{what} file {digest}: {exc}"]
        return []

    def gc(self) -> dict[str, int]:
        def run() -> tuple[int, int]:
            removed = partial = 0
            with self._exclusive() as c:  # no concurrent ingest is between its blob writes and its commit
                referenced = self._referenced_set(c)
                for d in list(self.blobs.iter_digests()):
                    if d not in referenced and self.blobs.delete(d):
                        removed += 1
                partial = self.blobs.remove_temporaries()
            return removed, partial

        removed, partial = self._retrying(run)
        log.info("gc", extra={"event": "cache.gc", "removed_files": removed, "removed_partial": partial})
        return {"removed_files": removed, "removed_partial_writes": partial}

    # ------------------------------------------------------------------------------------------ benchmarks

    @staticmethod
    def _index_only_row(sid: str, lat: float, lon: float, h: float, now: float) -> tuple:
        """Benchmark rows: (REF_DATA_COLS values) of a reference with a placeholder image hash and no files."""
        cam = canonical_json([500.0, 500.0, 320.0, 240.0])
        return (
            reference_id("upload", sid), "upload", sid, None, "PINHOLE", 640, 480, cam, lat, lon, h, "ellipsoid",
            1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, "0" * 64, "jpeg", 0, "{}", "{}", now, now,
            None, None, None, None, None, None, None,
        )  # fmt: skip

    @abc.abstractmethod
    def _bulk_insert_index_only(self, rows: Iterable[tuple[str, float, float, float]]) -> None:
        """Benchmark helper: insert (source_id, lat, lon, h) rows with placeholder image hashes and no files.

        Such a store does not pass :meth:`verify`; never use outside benchmarks.
        """
