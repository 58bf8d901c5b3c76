"""The reference store: an interface (:class:`ReferenceStore`) and its embedded default, SQLite.

Layout of an SQLite store directory::

    <root>/cache.sqlite                metadata (WAL mode): refs, features, global_descriptors, meta
    <root>/blobs/objects/ab/<sha256>   images and serialised features, content-addressed
    <root>/blobs/tmp/                  partial writes (never served, removed by gc)

Atomicity: :meth:`SQLiteReferenceStore.put_many` takes the database write lock (``BEGIN IMMEDIATE``), writes
the blobs (temporary file + rename, so a blob file is always complete), inserts the rows and commits. A
process killed at any point leaves either the committed rows with all their files, or no rows and possibly
unreferenced blob files. Unreferenced files are never served (reads go through rows) and are removed by
:meth:`~ReferenceStore.gc`, which also holds the write lock, so it can never race a concurrent ingest.
Deletion removes rows first (one transaction), then unlinks the files no row references any more (a second
transaction).

Spatial index: an SQLite R*Tree over (lat, lon). It stores 32-bit floats (rounded outwards, ~0.4 m at mid
latitudes), so it only yields candidates; exact coordinates live in ordinary REAL columns and every query
filters candidates on them (haversine distance on the mean sphere, < 0.5 % error).

A PostgreSQL/PostGIS implementation only has to implement :class:`ReferenceStore`; callers use nothing else.
"""

from __future__ import annotations

import abc
import json
import logging
import math
import re
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service import geodesy
from service.localization.camera import Camera
from service.localization.features.base import Features
from service.localization.geometry import Rigid3, matrix_to_rotvec

from .blobs import LocalBlobStore, sha256_hex
from .errors import ReferenceNotFoundError, ReferenceValidationError, StoreCorruptError
from .images import decode_image
from .records import (
    HEIGHT_DATUMS,
    FeatureEntry,
    ReferenceRecord,
    pose_from_enu_quaternion,
    reference_id,
    validate_camera_dict,
    validate_position,
    validate_source,
    validate_unit_quaternion,
)

log = logging.getLogger("marloc.reference_cache.store")

SCHEMA_VERSION = 1
_HEX64 = re.compile(r"\b[0-9a-f]{64}\b")
_DEG_LAT_M_MIN = 110_574.0  # shortest metres per degree of latitude on WGS84 (at the equator)
_HAVERSINE_DEG_M = math.pi / 180.0 * geodesy.MEAN_EARTH_RADIUS_M  # metres per degree on the mean sphere


@dataclass
class NewReference:
    """What a write takes: a validated reference with its image bytes and features (see :mod:`.records`).

    ``features`` maps ``FeatureBackend.key`` to the features of exactly this image.
    """

    source: str
    source_id: str
    camera: Camera
    lat: float
    lon: float
    h: float
    q_enu_from_cam: Sequence[float]
    image_bytes: bytes
    image_format: str
    height_datum: str = "ellipsoid"
    captured_at_ms: int | None = None
    features: dict[str, Features] = field(default_factory=dict)
    attribution: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class QueryHit:
    """A query result: the record and its horizontal distance (m) to the query point (0 for plain lists)."""

    record: ReferenceRecord
    distance_m: float


@dataclass
class QueryPage:
    """One page of results, nearest first: ``hits``, ``total`` matches overall, and the paging used."""

    hits: list[QueryHit]
    total: int
    offset: int
    limit: int

    @property
    def records(self) -> list[ReferenceRecord]:
        return [h.record for h in self.hits]


@dataclass
class VerifyReport:
    """Result of an integrity check.

    ``ok`` is True only when ``errors`` is empty. ``garbage`` counts files no row references (left by an
    interrupted ingest or a deletion; never served; removed by gc) and is not an error.
    """

    ok: bool
    errors: list[str]
    warnings: list[str]
    checked: dict[str, int]
    garbage: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "errors": self.errors,
            "warnings": self.warnings,
            "checked": self.checked,
            "garbage": self.garbage,
        }


class ReferenceStore(abc.ABC):
    """Where references live. All methods are safe to call from several threads and processes."""

    # writes
    @abc.abstractmethod
    def put_many(self, refs: Sequence[NewReference]) -> list[ReferenceRecord]:
        """Insert or update (by ``(source, source_id)``) all of ``refs`` in one atomic transaction.

        Updating keeps the id; features of other backend keys survive only if the image is unchanged.
        """

    def put(self, ref: NewReference) -> ReferenceRecord:
        """Atomic insert-or-update of one reference (see :meth:`put_many`)."""
        return self.put_many([ref])[0]

    @abc.abstractmethod
    def put_features(
        self, ref_id: str, features: Features, image_sha256: str | None = None
    ) -> ReferenceRecord:
        """Atomically store (or replace) the features of backend ``features.backend`` for ``ref_id``.

        ``image_sha256``: the image the features were computed from; refused (ReferenceValidationError with
        code ``stale_features``) when the reference's image changed meanwhile.
        """

    @abc.abstractmethod
    def put_global_descriptor(self, ref_id: str, key: str, descriptor: np.ndarray) -> None:
        """Store a (D,) float32 global descriptor under a retrieval ``key``."""

    @abc.abstractmethod
    def delete(self, ref_id: str) -> bool:
        """Delete a reference and the files only it used; False when it did not exist."""

    @abc.abstractmethod
    def delete_features(self, backend_key: str | None = None, keep: Sequence[str] = ()) -> int:
        """Drop stored features of ``backend_key`` (or of every key not in ``keep``); returns rows removed."""

    # reads
    @abc.abstractmethod
    def get(self, ref_id: str) -> ReferenceRecord | None: ...

    @abc.abstractmethod
    def get_by_source(self, source: str, source_id: str) -> ReferenceRecord | None: ...

    @abc.abstractmethod
    def existing_source_ids(self, source: str, source_ids: Sequence[str]) -> set[str]:
        """The subset of ``source_ids`` already stored for ``source``."""

    @abc.abstractmethod
    def count(self, source: str | None = None) -> int: ...

    @abc.abstractmethod
    def list(self, *, source: str | None = None, limit: int = 100, offset: int = 0) -> QueryPage:
        """All references in insertion order."""

    @abc.abstractmethod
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
        """References inside a lat/lon box (``min_lon > max_lon`` crosses the antimeridian), nearest first to
        ``near`` = (lat, lon), default the box centre."""

    @abc.abstractmethod
    def query_radius(
        self, lat: float, lon: float, radius_m: float, *, limit: int = 100, offset: int = 0
    ) -> QueryPage:
        """References whose horizontal distance to (lat, lon) is <= ``radius_m``, nearest first."""

    @abc.abstractmethod
    def load_image_bytes(self, record: ReferenceRecord) -> bytes: ...

    def load_image(self, record: ReferenceRecord) -> np.ndarray:
        """(H, W) uint8 grey or (H, W, 3) uint8 RGB pixels of the stored image."""
        return decode_image(self.load_image_bytes(record))

    @abc.abstractmethod
    def load_features(self, record: ReferenceRecord, backend_key: str) -> Features | None:
        """Stored features of exactly ``backend_key`` (never another model's), or None."""

    @abc.abstractmethod
    def load_global_descriptor(self, record: ReferenceRecord, key: str) -> np.ndarray | None: ...

    # maintenance
    @abc.abstractmethod
    def stats(self) -> dict[str, Any]:
        """JSON-compatible summary; key ``references`` is the number of references."""

    @abc.abstractmethod
    def verify(self, deep: bool = True) -> VerifyReport:
        """Check every row, file and index entry (``deep``: re-hash files and decode features)."""

    @abc.abstractmethod
    def gc(self) -> dict[str, int]:
        """Remove files no row references and leftovers of interrupted writes."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""

    def __enter__(self) -> ReferenceStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_store(location: str | Path, **kwargs: Any) -> ReferenceStore:
    """Open (creating if needed) the store at ``location``: a directory path for the SQLite store.

    ``postgresql://`` URLs are reserved for a future implementation of :class:`ReferenceStore`.
    """
    loc = str(location)
    if loc.startswith(("postgres://", "postgresql://")):
        raise NotImplementedError("a PostgreSQL reference store is not implemented yet; use a directory path")
    return SQLiteReferenceStore(Path(loc), **kwargs)


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS refs (
    rid INTEGER PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    source TEXT NOT NULL CHECK (source IN ('upload', 'mapillary')),
    source_id TEXT NOT NULL,
    captured_at_ms INTEGER,
    camera_model TEXT NOT NULL,
    width INTEGER NOT NULL CHECK (width > 0),
    height INTEGER NOT NULL CHECK (height > 0),
    camera_params TEXT NOT NULL,
    lat REAL NOT NULL CHECK (lat BETWEEN -90 AND 90),
    lon REAL NOT NULL CHECK (lon BETWEEN -180 AND 180),
    h REAL NOT NULL,
    height_datum TEXT NOT NULL,
    qw REAL NOT NULL, qx REAL NOT NULL, qy REAL NOT NULL, qz REAL NOT NULL,
    ecef_qw REAL NOT NULL, ecef_qx REAL NOT NULL, ecef_qy REAL NOT NULL, ecef_qz REAL NOT NULL,
    ecef_tx REAL NOT NULL, ecef_ty REAL NOT NULL, ecef_tz REAL NOT NULL,
    image_sha256 TEXT NOT NULL,
    image_format TEXT NOT NULL,
    image_bytes INTEGER NOT NULL,
    attribution TEXT NOT NULL,
    extra TEXT NOT NULL,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    UNIQUE (source, source_id)
);
CREATE INDEX IF NOT EXISTS refs_image ON refs (image_sha256);
CREATE VIRTUAL TABLE IF NOT EXISTS refs_rtree USING rtree (rid, min_lat, max_lat, min_lon, max_lon);
CREATE TABLE IF NOT EXISTS features (
    rid INTEGER NOT NULL REFERENCES refs (rid) ON DELETE CASCADE,
    backend_key TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    num_keypoints INTEGER NOT NULL,
    created_at REAL NOT NULL,
    PRIMARY KEY (rid, backend_key)
);
CREATE INDEX IF NOT EXISTS features_sha ON features (sha256);
CREATE TABLE IF NOT EXISTS global_descriptors (
    rid INTEGER NOT NULL REFERENCES refs (rid) ON DELETE CASCADE,
    key TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    dim INTEGER NOT NULL,
    PRIMARY KEY (rid, key)
);
CREATE INDEX IF NOT EXISTS gdesc_sha ON global_descriptors (sha256);
"""

_REF_COLS = (
    "rid, id, source, source_id, captured_at_ms, camera_model, width, height, camera_params, lat, lon, h, "
    "height_datum, qw, qx, qy, qz, ecef_qw, ecef_qx, ecef_qy, ecef_qz, ecef_tx, ecef_ty, ecef_tz, "
    "image_sha256, image_format, image_bytes, attribution, extra, created_at, updated_at"
)


def _json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _lon_ranges(min_lon: float, max_lon: float) -> list[tuple[float, float]]:
    if min_lon <= max_lon:
        return [(min_lon, max_lon)]
    return [(min_lon, 180.0), (-180.0, max_lon)]


def _radius_box(lat: float, lon: float, radius_m: float) -> tuple[float, float, list[tuple[float, float]]]:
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


class SQLiteReferenceStore(ReferenceStore):
    """Embedded store: SQLite (WAL) metadata + R*Tree index + local content-addressed files.

    Args:
        root: store directory (created when missing).
        fsync: fsync blob files before they are renamed into place.
        busy_timeout_s: how long a writer waits for another writer's lock.
    """

    def __init__(self, root: str | Path, *, fsync: bool = True, busy_timeout_s: float = 60.0) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.db_path = self.root / "cache.sqlite"
        self.blobs = LocalBlobStore(self.root / "blobs", fsync=fsync)
        self.busy_timeout_s = float(busy_timeout_s)
        self._local = threading.local()
        self._all_conns: list[sqlite3.Connection] = []
        self._conns_lock = threading.Lock()
        with self._write() as c:
            for stmt in _SCHEMA.split(";"):
                if stmt.strip():
                    c.execute(stmt)
            row = c.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if row is None:
                c.execute(
                    "INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
                )
            elif int(row[0]) != SCHEMA_VERSION:
                raise StoreCorruptError(
                    f"{self.db_path}: schema version {row[0]}, this code reads {SCHEMA_VERSION}"
                )

    # ------------------------------------------------------------------------------------------ connections

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(
                self.db_path, timeout=self.busy_timeout_s, isolation_level=None, check_same_thread=False
            )
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute(f"PRAGMA busy_timeout={int(self.busy_timeout_s * 1000)}")
            self._local.conn = conn
            with self._conns_lock:
                self._all_conns.append(conn)
        return conn

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        c = self._conn()
        c.execute("BEGIN IMMEDIATE")
        try:
            yield c
        except BaseException:
            c.execute("ROLLBACK")
            raise
        c.execute("COMMIT")

    def close(self) -> None:
        with self._conns_lock:
            for c in self._all_conns:
                try:
                    c.close()
                except sqlite3.Error:  # pragma: no cover
                    pass
            self._all_conns.clear()
        self._local = threading.local()

    # ------------------------------------------------------------------------------------------ writes

    def put_many(self, refs: Sequence[NewReference]) -> list[ReferenceRecord]:
        prepared = [self._prepare(r) for r in refs]  # validation + serialisation outside the lock
        seen: set[tuple[str, str]] = set()
        for p in prepared:
            key = (p["source"], p["source_id"])
            if key in seen:
                raise ReferenceValidationError("source_id", f"duplicate source id {key[1]!r} in one batch")
            seen.add(key)
        ids: list[str] = []
        t0 = time.monotonic()
        with self._write() as c:
            now = time.time()
            for p in prepared:
                image_hash = self.blobs.put(p["image_bytes"])
                feat_hashes = {k: self.blobs.put(blob) for k, (blob, _) in p["features"].items()}
                row = c.execute(
                    "SELECT rid, image_sha256 FROM refs WHERE source = ? AND source_id = ?",
                    (p["source"], p["source_id"]),
                ).fetchone()
                values = (
                    p["captured_at_ms"],
                    p["camera"].model,
                    p["camera"].width,
                    p["camera"].height,
                    _json(list(p["camera"].params)),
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
                    _json(p["attribution"]),
                    _json(p["extra"]),
                )
                if row is None:
                    cur = c.execute(
                        f"INSERT INTO refs ({_REF_COLS}) VALUES ({', '.join(['?'] * 31)})",
                        (None, p["id"], p["source"], p["source_id"], *values, now, now),
                    )
                    rid = int(cur.lastrowid)
                    c.execute(
                        "INSERT INTO refs_rtree (rid, min_lat, max_lat, min_lon, max_lon) "
                        "VALUES (?, ?, ?, ?, ?)",
                        (rid, p["lat"], p["lat"], p["lon"], p["lon"]),
                    )
                else:
                    rid, old_hash = int(row[0]), row[1]
                    c.execute(
                        "UPDATE refs SET captured_at_ms=?, camera_model=?, width=?, height=?, "
                        "camera_params=?, "
                        "lat=?, lon=?, h=?, height_datum=?, qw=?, qx=?, qy=?, qz=?, ecef_qw=?, ecef_qx=?, "
                        "ecef_qy=?, ecef_qz=?, ecef_tx=?, ecef_ty=?, ecef_tz=?, image_sha256=?, "
                        "image_format=?, "
                        "image_bytes=?, attribution=?, extra=?, updated_at=? WHERE rid=?",
                        (*values, now, rid),
                    )
                    c.execute(
                        "UPDATE refs_rtree SET min_lat=?, max_lat=?, min_lon=?, max_lon=? WHERE rid=?",
                        (p["lat"], p["lat"], p["lon"], p["lon"], rid),
                    )
                    if old_hash != image_hash:  # features of the old image must not survive
                        c.execute("DELETE FROM features WHERE rid = ?", (rid,))
                        c.execute("DELETE FROM global_descriptors WHERE rid = ?", (rid,))
                for k, (_, n) in p["features"].items():
                    c.execute(
                        "INSERT OR REPLACE INTO features "
                        "(rid, backend_key, sha256, num_keypoints, created_at) VALUES (?, ?, ?, ?, ?)",
                        (rid, k, feat_hashes[k], n, now),
                    )
                ids.append(p["id"])
        log.info(
            "stored references",
            extra={"event": "cache.put", "count": len(ids), "seconds": round(time.monotonic() - t0, 4)},
        )
        out = []
        for ref_id in ids:
            rec = self.get(ref_id)
            assert rec is not None
            out.append(rec)
        return out

    def _prepare(self, r: NewReference) -> dict[str, Any]:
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
        feats: dict[str, tuple[bytes, int]] = {}
        for k, f in r.features.items():
            if f.backend != k:
                raise ReferenceValidationError(
                    "features", f"features keyed {k!r} come from backend {f.backend!r}"
                )
            if tuple(f.image_size) != (camera.width, camera.height):
                raise ReferenceValidationError(
                    "features",
                    f"features of a {f.image_size} image for a {camera.width}x{camera.height} camera",
                )
            feats[k] = (f.to_bytes(), len(f))
        try:
            attribution, extra = json.loads(_json(r.attribution)), json.loads(_json(r.extra))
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
        }

    def put_features(
        self, ref_id: str, features: Features, image_sha256: str | None = None
    ) -> ReferenceRecord:
        blob = features.to_bytes()
        with self._write() as c:
            row = c.execute(
                "SELECT rid, width, height, image_sha256 FROM refs WHERE id = ?", (ref_id,)
            ).fetchone()
            if row is None:
                raise ReferenceNotFoundError(f"no reference {ref_id!r}")
            if image_sha256 is not None and row[3] != image_sha256:
                raise ReferenceValidationError(
                    "features",
                    "the reference's image changed since these features were computed",
                    "stale_features",
                )
            if tuple(features.image_size) != (row[1], row[2]):
                raise ReferenceValidationError(
                    "features", f"features of a {features.image_size} image for a {row[1]}x{row[2]} reference"
                )
            digest = self.blobs.put(blob)
            c.execute(
                "INSERT OR REPLACE INTO features (rid, backend_key, sha256, num_keypoints, created_at) "
                "VALUES (?, ?, ?, ?, ?)",
                (row[0], features.backend, digest, len(features), time.time()),
            )
        rec = self.get(ref_id)
        assert rec is not None
        return rec

    def put_global_descriptor(self, ref_id: str, key: str, descriptor: np.ndarray) -> None:
        d = np.asarray(descriptor, dtype=np.float32).reshape(-1)
        if not np.all(np.isfinite(d)):
            raise ReferenceValidationError("global_descriptor", "must be finite")
        blob = d.tobytes()
        with self._write() as c:
            row = c.execute("SELECT rid FROM refs WHERE id = ?", (ref_id,)).fetchone()
            if row is None:
                raise ReferenceNotFoundError(f"no reference {ref_id!r}")
            digest = self.blobs.put(blob)
            c.execute(
                "INSERT OR REPLACE INTO global_descriptors (rid, key, sha256, dim) VALUES (?, ?, ?, ?)",
                (row[0], key, digest, int(d.size)),
            )

    def delete(self, ref_id: str) -> bool:
        with self._write() as c:
            row = c.execute("SELECT rid, image_sha256 FROM refs WHERE id = ?", (ref_id,)).fetchone()
            if row is None:
                return False
            rid = int(row[0])
            hashes = {row[1]}
            hashes |= {r[0] for r in c.execute("SELECT sha256 FROM features WHERE rid = ?", (rid,))}
            hashes |= {r[0] for r in c.execute("SELECT sha256 FROM global_descriptors WHERE rid = ?", (rid,))}
            c.execute("DELETE FROM features WHERE rid = ?", (rid,))
            c.execute("DELETE FROM global_descriptors WHERE rid = ?", (rid,))
            c.execute("DELETE FROM refs_rtree WHERE rid = ?", (rid,))
            c.execute("DELETE FROM refs WHERE rid = ?", (rid,))
        self._unlink_if_unreferenced(hashes)
        log.info("deleted reference", extra={"event": "cache.delete", "ref_id": ref_id})
        return True

    def delete_features(self, backend_key: str | None = None, keep: Sequence[str] = ()) -> int:
        with self._write() as c:
            if backend_key is not None:
                rows = c.execute(
                    "SELECT sha256 FROM features WHERE backend_key = ?", (backend_key,)
                ).fetchall()
                c.execute("DELETE FROM features WHERE backend_key = ?", (backend_key,))
            else:
                marks = ", ".join("?" * len(keep)) or "''"
                rows = c.execute(
                    f"SELECT sha256 FROM features WHERE backend_key NOT IN ({marks})", tuple(keep)
                )
                rows = rows.fetchall()
                c.execute(f"DELETE FROM features WHERE backend_key NOT IN ({marks})", tuple(keep))
        self._unlink_if_unreferenced({r[0] for r in rows})
        return len(rows)

    def _referenced(self, c: sqlite3.Connection, digest: str) -> bool:
        return (
            c.execute("SELECT 1 FROM refs WHERE image_sha256 = ? LIMIT 1", (digest,)).fetchone() is not None
            or c.execute("SELECT 1 FROM features WHERE sha256 = ? LIMIT 1", (digest,)).fetchone() is not None
            or c.execute("SELECT 1 FROM global_descriptors WHERE sha256 = ? LIMIT 1", (digest,)).fetchone()
            is not None
        )

    def _unlink_if_unreferenced(self, hashes: set[str]) -> int:
        n = 0
        with self._write() as c:  # holding the write lock: no ingest can re-reference a hash meanwhile
            for d in hashes:
                if not self._referenced(c, d) and self.blobs.delete(d):
                    n += 1
        return n

    # ------------------------------------------------------------------------------------------ reads

    def _records(self, c: sqlite3.Connection, rows: list[tuple]) -> list[ReferenceRecord]:
        if not rows:
            return []
        rids = [int(r[0]) for r in rows]
        feats: dict[int, dict[str, FeatureEntry]] = {rid: {} for rid in rids}
        for i in range(0, len(rids), 900):
            chunk = rids[i : i + 900]
            marks = ",".join("?" * len(chunk))
            q = f"SELECT rid, backend_key, sha256, num_keypoints FROM features WHERE rid IN ({marks})"
            for rid, k, sha, n in c.execute(q, chunk):
                feats[rid][k] = FeatureEntry(k, sha, int(n))
        out = []
        for r in rows:
            (
                rid,
                ref_id,
                source,
                source_id,
                cap,
                model,
                w,
                h_px,
                params,
                lat,
                lon,
                h,
                datum,
                qw,
                qx,
                qy,
                qz,
                eqw,
                eqx,
                eqy,
                eqz,
                etx,
                ety,
                etz,
                img,
                fmt,
                nbytes,
                attr,
                extra,
                created,
                updated,
            ) = r
            out.append(
                ReferenceRecord(
                    id=ref_id,
                    source=source,
                    source_id=source_id,
                    captured_at_ms=cap,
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
                    features=feats[int(rid)],
                    attribution=json.loads(attr),
                    extra=json.loads(extra),
                    created_at=created,
                    updated_at=updated,
                )
            )
        return out

    def _by_rids(self, c: sqlite3.Connection, rids: Sequence[int]) -> list[ReferenceRecord]:
        if not rids:
            return []
        rows: dict[int, tuple] = {}
        for i in range(0, len(rids), 900):
            chunk = list(rids[i : i + 900])
            q = f"SELECT {_REF_COLS} FROM refs WHERE rid IN ({','.join('?' * len(chunk))})"
            for r in c.execute(q, chunk):
                rows[int(r[0])] = r
        return self._records(c, [rows[r] for r in rids if r in rows])

    def get(self, ref_id: str) -> ReferenceRecord | None:
        c = self._conn()
        rows = c.execute(f"SELECT {_REF_COLS} FROM refs WHERE id = ?", (ref_id,)).fetchall()
        recs = self._records(c, rows)
        return recs[0] if recs else None

    def get_by_source(self, source: str, source_id: str) -> ReferenceRecord | None:
        c = self._conn()
        rows = c.execute(
            f"SELECT {_REF_COLS} FROM refs WHERE source = ? AND source_id = ?", (source, source_id)
        ).fetchall()
        recs = self._records(c, rows)
        return recs[0] if recs else None

    def existing_source_ids(self, source: str, source_ids: Sequence[str]) -> set[str]:
        c = self._conn()
        out: set[str] = set()
        ids = list(source_ids)
        for i in range(0, len(ids), 900):
            chunk = ids[i : i + 900]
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
        c = self._conn()
        where, args = ("WHERE source = ?", (source,)) if source else ("", ())
        rows = c.execute(
            f"SELECT {_REF_COLS} FROM refs {where} ORDER BY rid LIMIT ? OFFSET ?", (*args, limit, offset)
        ).fetchall()
        total = self.count(source)
        return QueryPage([QueryHit(r, 0.0) for r in self._records(c, rows)], total, offset, limit)

    def _candidates(
        self, lat0: float, lat1: float, lon_ranges: list[tuple[float, float]]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rid, lat, lon) of rows whose index box intersects the query box (exact coordinates)."""
        c = self._conn()
        rids: list[int] = []
        lats: list[float] = []
        lons: list[float] = []
        for lo0, lo1 in lon_ranges:
            for rid, la, lo in c.execute(
                "SELECT r.rid, r.lat, r.lon FROM refs_rtree t JOIN refs r ON r.rid = t.rid "
                "WHERE t.max_lat >= ? AND t.min_lat <= ? AND t.max_lon >= ? AND t.min_lon <= ?",
                (lat0, lat1, lo0, lo1),
            ):
                rids.append(rid)
                lats.append(la)
                lons.append(lo)
        return np.array(rids, np.int64), np.array(lats), np.array(lons)

    def _page(self, rids: np.ndarray, dist: np.ndarray, limit: int, offset: int) -> QueryPage:
        order = np.lexsort((rids, dist))
        sel = order[offset : offset + limit]
        recs = self._by_rids(self._conn(), [int(r) for r in rids[sel]])
        return QueryPage(
            [QueryHit(r, float(d)) for r, d in zip(recs, dist[sel], strict=True)], len(rids), offset, limit
        )

    def query_radius(
        self, lat: float, lon: float, radius_m: float, *, limit: int = 100, offset: int = 0
    ) -> QueryPage:
        self._check_paging(limit, offset)
        lat, lon, _ = validate_position(lat, lon, 0.0, "query")
        if not (math.isfinite(radius_m) and radius_m >= 0):
            raise ReferenceValidationError(
                "radius_m", f"must be a finite non-negative number, got {radius_m!r}"
            )
        lat0, lat1, lon_ranges = _radius_box(lat, lon, float(radius_m))
        rids, lats, lons = self._candidates(lat0, lat1, lon_ranges)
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
        ranges = _lon_ranges(min_lon, max_lon)
        rids, lats, lons = self._candidates(min_lat, max_lat, ranges)
        inside = (lats >= min_lat) & (lats <= max_lat)
        inside &= np.any([(lons >= a) & (lons <= b) for a, b in ranges], axis=0) if len(rids) else inside
        rids, lats, lons = rids[inside], lats[inside], lons[inside]
        if near is None:
            span = (max_lon - min_lon) % 360.0 if min_lon > max_lon else max_lon - min_lon
            c_lon = (min_lon + span / 2 + 180.0) % 360.0 - 180.0
            near = ((min_lat + max_lat) / 2, c_lon)
        dist = geodesy.great_circle_distance_m(near[0], near[1], lats, lons) if len(rids) else np.zeros(0)
        return self._page(rids, dist, limit, offset)

    def load_image_bytes(self, record: ReferenceRecord) -> bytes:
        return self.blobs.get(record.image_sha256)

    def load_features(self, record: ReferenceRecord, backend_key: str) -> Features | None:
        entry = record.features.get(backend_key)
        if entry is None:
            return None
        f = Features.from_bytes(self.blobs.get(entry.sha256))
        if f.backend != backend_key:
            raise StoreCorruptError(
                f"{record.id}: features stored under {backend_key!r} are from {f.backend!r}"
            )
        return f

    def load_global_descriptor(self, record: ReferenceRecord, key: str) -> np.ndarray | None:
        c = self._conn()
        row = c.execute(
            "SELECT g.sha256, g.dim FROM global_descriptors g JOIN refs r ON r.rid = g.rid "
            "WHERE r.id = ? AND g.key = ?",
            (record.id, key),
        ).fetchone()
        if row is None:
            return None
        d = np.frombuffer(self.blobs.get(row[0]), dtype=np.float32)
        if d.size != row[1]:
            raise StoreCorruptError(
                f"{record.id}: global descriptor {key!r} has {d.size} values, expected {row[1]}"
            )
        return d.copy()

    # ------------------------------------------------------------------------------------------ maintenance

    def _referenced_set(self, c: sqlite3.Connection) -> set[str]:
        refs = {r[0] for r in c.execute("SELECT image_sha256 FROM refs")}
        refs |= {r[0] for r in c.execute("SELECT sha256 FROM features")}
        refs |= {r[0] for r in c.execute("SELECT sha256 FROM global_descriptors")}
        return refs

    def stats(self) -> dict[str, Any]:
        c = self._conn()
        by_source = dict(c.execute("SELECT source, COUNT(*) FROM refs GROUP BY source").fetchall())
        feats = {
            k: {"references": n, "keypoints_mean": round(float(m or 0), 1)}
            for k, n, m in c.execute(
                "SELECT backend_key, COUNT(*), AVG(num_keypoints) FROM features GROUP BY backend_key"
            )
        }
        ext = c.execute(
            "SELECT MIN(lat), MIN(lon), MAX(lat), MAX(lon), MIN(captured_at_ms), MAX(captured_at_ms), "
            "SUM(image_bytes) FROM refs"
        ).fetchone()
        datums = dict(c.execute("SELECT height_datum, COUNT(*) FROM refs GROUP BY height_datum").fetchall())
        licences = dict(
            c.execute(
                "SELECT COALESCE(json_extract(attribution, '$.license'), 'unknown'), COUNT(*) "
                "FROM refs GROUP BY 1"
            ).fetchall()
        )
        db_bytes = sum(p.stat().st_size for p in self.root.glob("cache.sqlite*") if p.is_file())
        return {
            "references": int(sum(by_source.values())),
            "by_source": by_source,
            "features": feats,
            "height_datum": datums,
            "licenses": licences,
            "bbox": None
            if ext[0] is None
            else {"min_lat": ext[0], "min_lon": ext[1], "max_lat": ext[2], "max_lon": ext[3]},
            "captured_at_ms": None if ext[4] is None else {"min": ext[4], "max": ext[5]},
            "image_bytes": int(ext[6] or 0),
            "database_bytes": db_bytes,
            "root": str(self.root),
            "schema_version": SCHEMA_VERSION,
        }

    def verify(self, deep: bool = True) -> VerifyReport:
        errors: list[str] = []
        warnings: list[str] = []
        checked = {"references": 0, "features": 0, "global_descriptors": 0, "files": 0, "index_entries": 0}
        c = self._conn()
        c.execute("BEGIN")  # one consistent read snapshot
        try:
            ic = [r[0] for r in c.execute("PRAGMA integrity_check")]
            if ic != ["ok"]:
                errors += [f"sqlite integrity_check: {m}" for m in ic]
            fk = c.execute("PRAGMA foreign_key_check").fetchall()
            if fk:
                errors.append(f"sqlite foreign_key_check: {len(fk)} rows violate foreign keys")
            rc = c.execute("SELECT rtreecheck('refs_rtree')").fetchone()[0]
            if rc != "ok":
                errors.append(f"rtreecheck: {rc}")
            rows = c.execute(f"SELECT {_REF_COLS} FROM refs").fetchall()
            index = {
                int(r[0]): r[1:]
                for r in c.execute("SELECT rid, min_lat, max_lat, min_lon, max_lon FROM refs_rtree")
            }
            checked["index_entries"] = len(index)
            feature_rows = c.execute(
                "SELECT r.id, f.backend_key, f.sha256, f.num_keypoints, r.width, r.height "
                "FROM features f JOIN refs r ON r.rid = f.rid"
            ).fetchall()
            gd_rows = c.execute(
                "SELECT r.id, g.key, g.sha256, g.dim FROM global_descriptors g JOIN refs r ON r.rid = g.rid"
            ).fetchall()
            referenced = self._referenced_set(c)
        finally:
            c.execute("COMMIT")
        seen_ids: set[str] = set()
        for r in rows:
            checked["references"] += 1
            rid, ref_id = int(r[0]), r[1]
            if ref_id in seen_ids:
                errors.append(f"{ref_id}: duplicate id")
            seen_ids.add(ref_id)
            try:
                rec = self._records(c, [r])[0]
            except Exception as exc:  # noqa: BLE001 - every problem becomes a report line
                errors.append(f"{ref_id}: unreadable row: {exc}")
                index.pop(rid, None)
                continue
            try:
                self._verify_record(rec, r[2], r[3])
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
                    f = Features.from_bytes(self.blobs.get(sha))
                    if f.backend != key or len(f) != n or tuple(f.image_size) != (w, h):
                        errors.append(
                            f"{ref_id}: features {key} content mismatch (backend {f.backend}, {len(f)} kp)"
                        )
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
            gone = {e for e in missing if not any(self._referenced(c2, d) for d in _HEX64.findall(e))}
            if gone:
                warnings.append(f"{len(gone)} files of rows deleted during the check were not verified")
                errors = [e for e in errors if e not in gone]
        unreferenced = [d for d in self.blobs.iter_digests() if d not in referenced]
        temporaries = list(self.blobs.iter_temporaries())
        stray = self.blobs.stray_paths()
        if stray:
            warnings.append(f"{len(stray)} stray files under {self.blobs.objects} (not blobs)")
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

    @staticmethod
    def _verify_record(rec: ReferenceRecord, source: str, source_id: str) -> None:
        validate_source(source, source_id)
        if rec.id != reference_id(source, source_id):
            raise StoreCorruptError(f"id does not derive from source {source}:{source_id}")
        validate_position(rec.lat, rec.lon, rec.h)
        q = validate_unit_quaternion(list(rec.q_enu_from_cam), "orientation.q_enu_from_cam")
        validate_camera_dict(rec.camera.to_dict())
        _, ecef = pose_from_enu_quaternion(rec.lat, rec.lon, rec.h, q)
        dt = float(np.linalg.norm(ecef.t - rec.ecef_from_cam.t))
        dr = float(np.linalg.norm(matrix_to_rotvec(ecef.R @ rec.ecef_from_cam.R.T)))
        if dt > 1e-6 or dr > 1e-9:
            raise StoreCorruptError(
                f"ecef_from_cam disagrees with the geodetic pose by {dt:.3g} m, {dr:.3g} rad"
            )

    def _verify_file(self, digest: str, what: str, deep: bool, size: int | None = None) -> list[str]:
        try:
            if not self.blobs.exists(digest):
                return [f"{what} file {digest} is missing"]
            if size is not None and self.blobs.size(digest) != size:
                return [f"{what} file {digest} has {self.blobs.size(digest)} bytes, expected {size}"]
            if deep and sha256_hex(self.blobs.get(digest)) != digest:
                return [f"{what} file {digest} does not match its sha256"]
        except (OSError, ValueError) as exc:
            return [f"{what} file {digest}: {exc}"]
        return []

    def gc(self) -> dict[str, int]:
        removed = partial = 0
        with (
            self._write() as c
        ):  # holding the write lock: no concurrent ingest is between blob write and commit
            referenced = self._referenced_set(c)
            for d in list(self.blobs.iter_digests()):
                if d not in referenced and self.blobs.delete(d):
                    removed += 1
            for p in list(self.blobs.iter_temporaries()):
                try:
                    p.unlink()
                    partial += 1
                except FileNotFoundError:
                    pass
        log.info("gc", extra={"event": "cache.gc", "removed_files": removed, "removed_partial": partial})
        return {"removed_files": removed, "removed_partial_writes": partial}

    # ------------------------------------------------------------------------------------------ benchmarks

    def _bulk_insert_index_only(self, rows: Sequence[tuple[str, float, float, float]]) -> None:
        """Benchmark helper: insert (source_id, lat, lon, h) rows with placeholder image hashes and no files.

        Such a store does not pass :meth:`verify`; never use outside benchmarks.
        """
        now = time.time()
        cam = _json([500.0, 500.0, 320.0, 240.0])
        with self._write() as c:
            for sid, lat, lon, h in rows:
                ref_id = reference_id("upload", sid)
                cur = c.execute(
                    f"INSERT INTO refs ({_REF_COLS}) VALUES ({', '.join(['?'] * 31)})",
                    (
                        None,
                        ref_id,
                        "upload",
                        sid,
                        None,
                        "PINHOLE",
                        640,
                        480,
                        cam,
                        lat,
                        lon,
                        h,
                        "ellipsoid",
                        1.0,
                        0.0,
                        0.0,
                        0.0,
                        1.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        "0" * 64,
                        "jpeg",
                        0,
                        "{}",
                        "{}",
                        now,
                        now,
                    ),
                )
                c.execute(
                    "INSERT INTO refs_rtree (rid, min_lat, max_lat, min_lon, max_lon) VALUES (?, ?, ?, ?, ?)",
                    (cur.lastrowid, lat, lat, lon, lon),
                )
