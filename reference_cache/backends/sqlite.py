"""The embedded default store: SQLite (WAL) metadata + R*Tree index + local content-addressed files.

Layout of a store directory::

    <root>/cache.sqlite                metadata (WAL mode): refs, refs_rtree, features, global_descriptors,
                                       refined_poses, meta
    <root>/blobs/objects/ab/<sha256>   images and serialised features, content-addressed (or ``blobs_dir``)
    <root>/blobs/tmp/                  partial writes (never served; removed on failure and by gc)

Atomicity: a write takes the database write lock (``BEGIN IMMEDIATE``), writes the blobs (temporary file +
rename, so a blob file is always complete), inserts the rows and commits. A process killed at any point leaves
either the committed rows with all their files, or no rows and possibly unreferenced blob files. Unreferenced
files are never served (reads go through rows) and are removed by gc, which also holds the write lock, so it
can never race a concurrent ingest. A full disk (``SQLITE_FULL`` or ``ENOSPC`` on a blob) rolls the
transaction back and raises :class:`StorageFullError`.

Spatial index: an SQLite R*Tree over (lat, lon). It stores 32-bit floats (rounded outwards, ~0.4 m at mid
latitudes), so it only yields candidates; exact coordinates live in ordinary REAL columns and every query
filters candidates on them (see :mod:`.sql_reads`).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import StorageFullError
from .blobs import LocalBlobStore
from .relational import SQLReferenceStore
from .rows import REF_DATA_COLS, SCHEMA_VERSION, upgrade_statements
from .spatial import lon_ranges, radius_box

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
    pos_sigma_e REAL, pos_sigma_n REAL, pos_sigma_u REAL,
    rot_sigma_e REAL, rot_sigma_n REAL, rot_sigma_u REAL,
    capture_id TEXT,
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
CREATE TABLE IF NOT EXISTS refined_poses (
    rid INTEGER PRIMARY KEY REFERENCES refs (rid) ON DELETE CASCADE,
    ecef_qw REAL NOT NULL, ecef_qx REAL NOT NULL, ecef_qy REAL NOT NULL, ecef_qz REAL NOT NULL,
    ecef_tx REAL NOT NULL, ecef_ty REAL NOT NULL, ecef_tz REAL NOT NULL,
    covariance TEXT NOT NULL,
    common_covariance TEXT,
    provenance TEXT NOT NULL,
    version TEXT NOT NULL,
    registered_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS batch_constraints (
    cid INTEGER PRIMARY KEY AUTOINCREMENT,
    rid_a INTEGER NOT NULL REFERENCES refs (rid) ON DELETE CASCADE,
    rid_b INTEGER NOT NULL REFERENCES refs (rid) ON DELETE CASCADE,
    qw REAL NOT NULL, qx REAL NOT NULL, qy REAL NOT NULL, qz REAL NOT NULL,
    tx REAL NOT NULL, ty REAL NOT NULL, tz REAL NOT NULL,
    covariance TEXT NOT NULL,
    source TEXT NOT NULL,
    version TEXT NOT NULL,
    created_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS constraints_a ON batch_constraints (rid_a);
CREATE INDEX IF NOT EXISTS constraints_b ON batch_constraints (rid_b);
"""

_SQLITE_FULL = 13
log = logging.getLogger("marloc.reference_cache.store")


def _is_full(exc: BaseException) -> bool:
    if isinstance(exc, sqlite3.OperationalError):
        return getattr(exc, "sqlite_errorcode", None) == _SQLITE_FULL or "disk is full" in str(exc)
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


class SQLiteReferenceStore(SQLReferenceStore):
    """Embedded store: SQLite (WAL) metadata + R*Tree index + content-addressed files.

    Args:
        root: store directory (created when missing).
        blobs_dir: where blob files live (default ``root/blobs``).
        fsync: fsync blob files before they are renamed into place.
        busy_timeout_s: how long a writer waits for another writer's lock.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        blobs_dir: str | Path | None = None,
        fsync: bool = True,
        busy_timeout_s: float = 60.0,
    ) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.db_path = self.root / "cache.sqlite"
        self.blobs = LocalBlobStore(Path(blobs_dir) if blobs_dir else self.root / "blobs", fsync=fsync)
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
                c.execute("INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            elif int(row[0]) != SCHEMA_VERSION:  # an older store: upgraded in this transaction (or refused)
                columns = {r[1] for r in c.execute("PRAGMA table_info(refs)")}
                for stmt in upgrade_statements(int(row[0]), columns, "REAL", str(self.db_path)):
                    c.execute(stmt)
                c.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))
                log.info(
                    "store schema upgraded",
                    extra={"event": "cache.schema_upgrade", "from": int(row[0]), "to": SCHEMA_VERSION},
                )

    @property
    def location(self) -> str:
        return str(self.root)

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
        try:
            c.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            if _is_full(exc):
                raise StorageFullError(f"no space left for the cache database in {self.root}") from exc
            raise
        try:
            yield c
            c.execute("COMMIT")
        except BaseException as exc:
            if c.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    c.execute("ROLLBACK")
            if _is_full(exc):
                raise StorageFullError(f"no space left for the cache database in {self.root}") from exc
            raise

    _exclusive = _write  # BEGIN IMMEDIATE already excludes every other writer

    @contextmanager
    def _snapshot(self) -> Iterator[sqlite3.Connection]:
        c = self._conn()
        c.execute("BEGIN")
        try:
            yield c
        finally:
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

    # ------------------------------------------------------------------------------------------ spatial index

    def _index_put(self, c: sqlite3.Connection, rid: int, lat: float, lon: float, new: bool) -> None:
        if new:
            c.execute(
                "INSERT INTO refs_rtree (rid, min_lat, max_lat, min_lon, max_lon) VALUES (?, ?, ?, ?, ?)",
                (rid, lat, lat, lon, lon),
            )
        else:
            c.execute(
                "UPDATE refs_rtree SET min_lat=?, max_lat=?, min_lon=?, max_lon=? WHERE rid=?",
                (lat, lat, lon, lon, rid),
            )

    def _index_delete(self, c: sqlite3.Connection, rid: int) -> None:
        c.execute("DELETE FROM refs_rtree WHERE rid = ?", (rid,))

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

    def _radius_candidates(self, lat: float, lon: float, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lat0, lat1, ranges = radius_box(lat, lon, radius_m)
        return self._candidates(lat0, lat1, ranges)

    def _bbox_candidates(
        self, min_lat: float, min_lon: float, max_lat: float, max_lon: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._candidates(min_lat, max_lat, lon_ranges(min_lon, max_lon))

    def _index_entries(self, c: sqlite3.Connection) -> dict[int, tuple[float, float, float, float]]:
        return {
            int(r[0]): tuple(r[1:]) for r in c.execute("SELECT rid, min_lat, max_lat, min_lon, max_lon FROM refs_rtree")
        }

    def _database_errors(self, c: sqlite3.Connection) -> list[str]:
        errors = []
        ic = [r[0] for r in c.execute("PRAGMA integrity_check")]
        if ic != ["ok"]:
            errors += [f"sqlite integrity_check: {m}" for m in ic]
        fk = c.execute("PRAGMA foreign_key_check").fetchall()
        if fk:
            errors.append(f"sqlite foreign_key_check: {len(fk)} rows violate foreign keys")
        rc = c.execute("SELECT rtreecheck('refs_rtree')").fetchone()[0]
        if rc != "ok":
            errors.append(f"rtreecheck: {rc}")
        return errors

    def _database_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.glob("cache.sqlite*") if p.is_file())

    # ------------------------------------------------------------------------------------------ benchmarks

    def _bulk_insert_index_only(self, rows: Iterable[tuple[str, float, float, float]]) -> None:
        now = time.time()
        with self._write() as c:
            start = int(c.execute("SELECT COALESCE(MAX(rid), 0) FROM refs").fetchone()[0]) + 1
            c.executemany(
                f"INSERT INTO refs ({REF_DATA_COLS}) VALUES ({', '.join(['?'] * len(REF_DATA_COLS.split(',')))})",
                (self._index_only_row(sid, lat, lon, h, now) for sid, lat, lon, h in rows),
            )
            c.execute(
                "INSERT INTO refs_rtree (rid, min_lat, max_lat, min_lon, max_lon) "
                "SELECT rid, lat, lat, lon, lon FROM refs WHERE rid >= ?",
                (start,),
            )


# ------------------------------------------------------------------------------------------ what the factory asks

URL_SCHEMES: tuple[str, ...] = ()  # no URL: the factory (reference_cache.stores) opens every folder path here


def open_store(location: str, *, blobs: str | Path | None = None, **kwargs: Any) -> SQLiteReferenceStore:
    """The SQLite store in folder ``location`` (created if needed); ``kwargs``: ``fsync``, ``busy_timeout_s``."""
    return SQLiteReferenceStore(Path(location), blobs_dir=blobs, **kwargs)


def safe_location(location: str) -> str:
    """``location`` as it may be logged (a folder path holds no secret)."""
    return location
