"""The shared store: PostgreSQL + PostGIS, for any number of stateless replicas.

Tables (created by the first replica on an empty database, under a session advisory lock so several replicas
starting at once do not race; ``CREATE EXTENSION IF NOT EXISTS postgis`` included)::

    marloc_meta (key, value)                  schema_version
    refs (rid bigserial, ... the SQLite columns ..., geog geography(Point, 4326) GENERATED from lon/lat)
        GiST index refs_geog on geog          radius / bbox candidates (ST_DWithin)
    features, global_descriptors, refined_poses, batch_constraints   as in SQLite (ON DELETE CASCADE)
    blobs (sha256, size, data bytea)          when the blobs live in the database (the default)

``geog`` is a generated column, so the spatial index can never disagree with ``lat``/``lon``. Queries ask the
GiST index for a slightly larger disc (sphere distance, +0.1 % + 1 m) and the exact haversine filter and order
are applied to the float64 columns, as for SQLite (:mod:`.sql_reads`): both backends return the same pages.

Atomicity and concurrency: a write is one transaction holding a *shared* transaction advisory lock
(``LOCK_BLOBS``); writers run in parallel, rows they both touch are locked ``FOR UPDATE`` in one order (source
key), and a deadlock or serialization failure re-runs the transaction. gc and the unlinking of blobs no row names
any more take the lock *exclusively*, so they never race an ingest between its blob writes and its commit. Blobs in
the database are written in the ingest's transaction (a killed process leaves nothing); blobs in a shared folder
(``blobs_dir``) are written before the commit, as in SQLite (a killed process leaves unreferenced files for gc).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from .blobs import BlobStore, LocalBlobStore, PostgresBlobStore
from .pg import LOCK_BLOBS, LOCK_SCHEMA, PgConnection, PgDatabase, safe_url
from .relational import SQLReferenceStore
from .rows import REF_DATA_COLS, SCHEMA_VERSION, upgrade_statements
from .spatial import bbox_enclosing_radius_m, box_centre, lon_ranges

_SCHEMA = [
    "CREATE EXTENSION IF NOT EXISTS postgis",
    "CREATE TABLE IF NOT EXISTS marloc_meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE IF NOT EXISTS refs (
    rid BIGSERIAL PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    source TEXT NOT NULL CHECK (source IN ('upload', 'mapillary')),
    source_id TEXT NOT NULL,
    captured_at_ms BIGINT,
    camera_model TEXT NOT NULL,
    width INTEGER NOT NULL CHECK (width > 0),
    height INTEGER NOT NULL CHECK (height > 0),
    camera_params TEXT NOT NULL,
    lat DOUBLE PRECISION NOT NULL CHECK (lat BETWEEN -90 AND 90),
    lon DOUBLE PRECISION NOT NULL CHECK (lon BETWEEN -180 AND 180),
    h DOUBLE PRECISION NOT NULL,
    height_datum TEXT NOT NULL,
    qw DOUBLE PRECISION NOT NULL, qx DOUBLE PRECISION NOT NULL, qy DOUBLE PRECISION NOT NULL,
    qz DOUBLE PRECISION NOT NULL,
    ecef_qw DOUBLE PRECISION NOT NULL, ecef_qx DOUBLE PRECISION NOT NULL, ecef_qy DOUBLE PRECISION NOT NULL,
    ecef_qz DOUBLE PRECISION NOT NULL,
    ecef_tx DOUBLE PRECISION NOT NULL, ecef_ty DOUBLE PRECISION NOT NULL, ecef_tz DOUBLE PRECISION NOT NULL,
    image_sha256 TEXT NOT NULL,
    image_format TEXT NOT NULL,
    image_bytes BIGINT NOT NULL,
    attribution TEXT NOT NULL,
    extra TEXT NOT NULL,
    created_at DOUBLE PRECISION NOT NULL,
    updated_at DOUBLE PRECISION NOT NULL,
    pos_sigma_e DOUBLE PRECISION, pos_sigma_n DOUBLE PRECISION, pos_sigma_u DOUBLE PRECISION,
    rot_sigma_e DOUBLE PRECISION, rot_sigma_n DOUBLE PRECISION, rot_sigma_u DOUBLE PRECISION,
    capture_id TEXT,
    geog geography(Point, 4326) GENERATED ALWAYS AS
        (geography(ST_SetSRID(ST_MakePoint(lon, lat), 4326))) STORED,
    UNIQUE (source, source_id)
)""",
    "CREATE INDEX IF NOT EXISTS refs_image ON refs (image_sha256)",
    "CREATE INDEX IF NOT EXISTS refs_geog ON refs USING gist (geog)",
    """CREATE TABLE IF NOT EXISTS features (
    rid BIGINT NOT NULL REFERENCES refs (rid) ON DELETE CASCADE,
    backend_key TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    num_keypoints INTEGER NOT NULL,
    created_at DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (rid, backend_key)
)""",
    "CREATE INDEX IF NOT EXISTS features_sha ON features (sha256)",
    """CREATE TABLE IF NOT EXISTS global_descriptors (
    rid BIGINT NOT NULL REFERENCES refs (rid) ON DELETE CASCADE,
    key TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    dim INTEGER NOT NULL,
    PRIMARY KEY (rid, key)
)""",
    "CREATE INDEX IF NOT EXISTS gdesc_sha ON global_descriptors (sha256)",
    """CREATE TABLE IF NOT EXISTS refined_poses (
    rid BIGINT PRIMARY KEY REFERENCES refs (rid) ON DELETE CASCADE,
    ecef_qw DOUBLE PRECISION NOT NULL, ecef_qx DOUBLE PRECISION NOT NULL, ecef_qy DOUBLE PRECISION NOT NULL,
    ecef_qz DOUBLE PRECISION NOT NULL,
    ecef_tx DOUBLE PRECISION NOT NULL, ecef_ty DOUBLE PRECISION NOT NULL, ecef_tz DOUBLE PRECISION NOT NULL,
    covariance TEXT NOT NULL,
    common_covariance TEXT,
    provenance TEXT NOT NULL,
    version TEXT NOT NULL,
    registered_at DOUBLE PRECISION NOT NULL
)""",
    """CREATE TABLE IF NOT EXISTS batch_constraints (
    cid BIGSERIAL PRIMARY KEY,
    rid_a BIGINT NOT NULL REFERENCES refs (rid) ON DELETE CASCADE,
    rid_b BIGINT NOT NULL REFERENCES refs (rid) ON DELETE CASCADE,
    qw DOUBLE PRECISION NOT NULL, qx DOUBLE PRECISION NOT NULL, qy DOUBLE PRECISION NOT NULL,
    qz DOUBLE PRECISION NOT NULL,
    tx DOUBLE PRECISION NOT NULL, ty DOUBLE PRECISION NOT NULL, tz DOUBLE PRECISION NOT NULL,
    covariance TEXT NOT NULL,
    source TEXT NOT NULL,
    version TEXT NOT NULL,
    created_at DOUBLE PRECISION NOT NULL
)""",
    "CREATE INDEX IF NOT EXISTS constraints_a ON batch_constraints (rid_a)",
    "CREATE INDEX IF NOT EXISTS constraints_b ON batch_constraints (rid_b)",
    """CREATE TABLE IF NOT EXISTS blobs (
    sha256 TEXT PRIMARY KEY,
    size BIGINT NOT NULL,
    data BYTEA NOT NULL
)""",
]
_TABLES = ("refs", "features", "global_descriptors", "refined_poses", "batch_constraints", "blobs", "marloc_meta")
_SPHERE_MARGIN = 1.001  # PostGIS's sphere (R = 6370986 m) vs our mean sphere (6371008.8 m): 3.6e-6 apart


class PostgresReferenceStore(SQLReferenceStore):
    """PostgreSQL/PostGIS store (see module docstring).

    Args:
        url: ``postgresql://[user[:password]@][host][:port]/dbname`` (libpq defaults for the rest).
        blobs_dir: a folder shared by every replica for blob files; default: blobs in the database.
        fsync: fsync blob files (``blobs_dir`` only).
    """

    _FOR_UPDATE = " FOR UPDATE"
    _LICENSE_SQL = "(attribution::jsonb ->> 'license')"

    def __init__(self, url: str, *, blobs_dir: str | Path | None = None, fsync: bool = True) -> None:
        self.db = PgDatabase(url)
        self.blobs: BlobStore = (
            LocalBlobStore(Path(blobs_dir), fsync=fsync) if blobs_dir else PostgresBlobStore(self.db)
        )
        self._create_schema()

    @property
    def location(self) -> str:
        return self.db.safe_url

    def _create_schema(self) -> None:
        c = self.db.conn()
        with c.advisory_session_lock(LOCK_SCHEMA):  # several replicas may start on one empty database at once
            with c.transaction():
                for stmt in _SCHEMA:
                    c.execute(stmt)
                row = c.execute("SELECT value FROM marloc_meta WHERE key = 'schema_version'").fetchone()
                if row is None:
                    c.execute(
                        "INSERT INTO marloc_meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
                    )
                elif int(row[0]) != SCHEMA_VERSION:  # an older store: upgraded in this transaction (or refused)
                    columns = {
                        r[0]
                        for r in c.execute(
                            "SELECT column_name FROM information_schema.columns "
                            "WHERE table_schema = current_schema() AND table_name = 'refs'"
                        )
                    }
                    for stmt in upgrade_statements(int(row[0]), columns, "DOUBLE PRECISION", self.location):
                        c.execute(stmt)
                    c.execute(
                        "UPDATE marloc_meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),)
                    )

    # ------------------------------------------------------------------------------------------ connections

    def _conn(self) -> PgConnection:
        return self.db.conn()

    @contextmanager
    def _locked(self, shared: bool) -> Iterator[PgConnection]:
        c = self.db.conn()
        with c.transaction():
            c.advisory_xact_lock(LOCK_BLOBS, shared=shared)
            yield c

    def _write(self) -> AbstractContextManager[PgConnection]:
        return self._locked(shared=True)  # writers run in parallel

    def _exclusive(self) -> AbstractContextManager[PgConnection]:
        return self._locked(shared=False)  # gc: no writer between its blob writes and its commit

    @contextmanager
    def _snapshot(self) -> Iterator[PgConnection]:
        c = self.db.conn()
        with c.transaction(isolation="REPEATABLE READ", read_only=True):
            yield c

    def close(self) -> None:
        self.db.close()

    # ------------------------------------------------------------------------------------------ spatial index

    def _index_put(self, c: Any, rid: int, lat: float, lon: float, new: bool) -> None:
        """Nothing to do: ``geog`` is generated from ``lon``/``lat``."""

    def _index_delete(self, c: Any, rid: int) -> None:
        """Nothing to do: the index entry goes with the row."""

    def _within(self, lat: float, lon: float, radius_m: float, extra_sql: str = "", extra: tuple = ()) -> tuple:
        rows = (
            self._conn()
            .execute(
                "SELECT rid, lat, lon FROM refs "
                "WHERE ST_DWithin(geog, geography(ST_SetSRID(ST_MakePoint(?, ?), 4326)), ?, false)" + extra_sql,
                (lon, lat, radius_m * _SPHERE_MARGIN + 1.0, *extra),
            )
            .fetchall()
        )
        if not rows:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        a = np.array(rows, dtype=np.float64)
        return a[:, 0].astype(np.int64), a[:, 1], a[:, 2]

    def _radius_candidates(self, lat: float, lon: float, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._within(lat, lon, radius_m)

    def _bbox_candidates(
        self, min_lat: float, min_lon: float, max_lat: float, max_lon: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c_lat, c_lon = box_centre(min_lat, min_lon, max_lat, max_lon)
        ranges = lon_ranges(min_lon, max_lon)
        lon_sql = " OR ".join(["lon BETWEEN ? AND ?"] * len(ranges))
        return self._within(
            c_lat,
            c_lon,
            bbox_enclosing_radius_m(min_lat, min_lon, max_lat, max_lon),
            f" AND lat BETWEEN ? AND ? AND ({lon_sql})",
            (min_lat, max_lat, *[v for r in ranges for v in r]),
        )

    def _index_entries(self, c: Any) -> dict[int, tuple[float, float, float, float]]:
        out = {}
        for rid, y, x in c.execute(
            "SELECT rid, ST_Y(geog::geometry), ST_X(geog::geometry) FROM refs WHERE geog IS NOT NULL"
        ):
            out[int(rid)] = (y, y, x, x)
        return out

    def _database_errors(self, c: Any) -> list[str]:
        errors = []
        idx = c.execute(
            "SELECT indexdef FROM pg_indexes WHERE schemaname = current_schema() AND indexname = 'refs_geog'"
        ).fetchone()
        if idx is None or "gist" not in idx[0].lower():
            errors.append("the spatial index (GiST refs_geog on refs.geog) does not exist")
        inv = c.execute(
            "SELECT COUNT(*) FROM pg_index i JOIN pg_class k ON k.oid = i.indexrelid "
            "WHERE k.relname IN ('refs_geog', 'refs_pkey', 'refs_id_key') AND NOT i.indisvalid"
        ).fetchone()
        if inv[0]:
            errors.append(f"{inv[0]} invalid indexes on refs")
        orphans = c.execute(
            "SELECT (SELECT COUNT(*) FROM features f LEFT JOIN refs r ON r.rid = f.rid WHERE r.rid IS NULL) + "
            "(SELECT COUNT(*) FROM global_descriptors g LEFT JOIN refs r ON r.rid = g.rid WHERE r.rid IS NULL)"
        ).fetchone()[0]
        if orphans:
            errors.append(f"{orphans} feature/descriptor rows without a reference")
        return errors

    def _database_bytes(self) -> int:
        c = self._conn()
        total = 0
        for t in _TABLES:
            row = c.execute("SELECT pg_total_relation_size(to_regclass(?))", (t,)).fetchone()
            total += int(row[0] or 0)
        return total

    # ------------------------------------------------------------------------------------------ benchmarks

    def _bulk_insert_index_only(self, rows: Iterable[tuple[str, float, float, float]]) -> None:
        """One transaction: COPY the rows, with the GiST index dropped before and built after (a bulk load)."""
        now = time.time()
        c = self._conn()
        with c.transaction():
            c.execute("DROP INDEX IF EXISTS refs_geog")
            c.copy_rows(
                "refs",
                [s.strip() for s in REF_DATA_COLS.split(",")],
                (self._index_only_row(sid, lat, lon, h, now) for sid, lat, lon, h in rows),
            )
            c.execute("CREATE INDEX refs_geog ON refs USING gist (geog)")


# ------------------------------------------------------------------------------------------ what the factory asks

URL_SCHEMES: tuple[str, ...] = ("postgresql", "postgres")  # libpq's two spellings


def open_store(location: str, *, blobs: str | Path | None = None, **kwargs: Any) -> PostgresReferenceStore:
    """The store in the database of URL ``location`` (schema and postgis created on an empty database); ``blobs``:
    a folder shared by every replica, default the database itself; ``kwargs``: ``fsync``."""
    return PostgresReferenceStore(location, blobs_dir=blobs, **kwargs)


def safe_location(location: str) -> str:
    """The URL without its password, as it may be logged."""
    return safe_url(location)
