"""The reads both SQL backends share (:class:`SQLReads`): the hooks a backend implements (connections, locks,
its spatial index) and every query, page and load of the :class:`ReferenceStore` interface, in the SQL both
dialects speak (``?`` placeholders; the PostgreSQL adapter, :mod:`.pg`, translates them). Spatial queries take a
conservative candidate set from the backend's index (``_radius_candidates``, ``_bbox_candidates``) and filter
and order it here, exactly, on the float64 columns (haversine on the mean sphere)."""

from __future__ import annotations

import abc
import json
import math
import time
from collections.abc import Sequence
from contextlib import AbstractContextManager
from typing import Any

import numpy as np

from service import geodesy
from service.geometry import Rigid3
from service.localization.camera import Camera
from service.localization.features.base import Features

from ..errors import ReferenceNotFoundError, ReferenceValidationError, StoreCorruptError, TransactionConflict
from ..records import FeatureEntry, ReferenceRecord, RefinedPose, validate_position
from ..store import QueryHit, QueryPage, ReferenceStore
from .blobs import BlobStore
from .rows import CHUNK, N_REF, N_REFINED, REF_COLS_R, REFINED_COLS, REFINED_COLS_P, refined_of_row
from .spatial import box_centre, lon_ranges


class SQLReads(ReferenceStore):
    """The dialect-neutral reads. Subclasses provide connections, locks, the spatial index and ``blobs``."""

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

    # ------------------------------------------------------------------------------------------ reads

    def _records(self, c: Any, rows: list[tuple]) -> list[ReferenceRecord]:
        """Records of ``refs`` rows (REF_COLS), their features read with a second statement (callers that need
        one snapshot run both in a transaction; :meth:`_fetch` does it in one statement)."""
        if not rows:
            return []
        rids = [int(r[0]) for r in rows]
        feats: dict[int, dict[str, FeatureEntry]] = {rid: {} for rid in rids}
        for i in range(0, len(rids), CHUNK):
            chunk = rids[i : i + CHUNK]
            marks = ",".join("?" * len(chunk))
            q = f"SELECT rid, backend_key, sha256, num_keypoints FROM features WHERE rid IN ({marks})"
            for rid, k, sha, n in c.execute(q, chunk):
                feats[int(rid)][k] = FeatureEntry(k, sha, int(n))
        refined: dict[int, RefinedPose | None] = {}
        for i in range(0, len(rids), CHUNK):
            chunk = rids[i : i + CHUNK]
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
            f"SELECT {REF_COLS_R}, {REFINED_COLS_P}, f.backend_key, f.sha256, f.num_keypoints FROM refs r "
            f"LEFT JOIN refined_poses p ON p.rid = r.rid LEFT JOIN features f ON f.rid = r.rid WHERE {where} {order}",
            params,
        )
        by_rid: dict[int, tuple[tuple, tuple, dict[str, FeatureEntry]]] = {}
        n_head = N_REF + N_REFINED
        for row in rows:
            ref_row, refined_row_, (k, sha, n) = row[:N_REF], row[N_REF:n_head], row[n_head:]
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
        for i in range(0, len(ids), CHUNK):
            chunk = ids[i : i + CHUNK]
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
        for i in range(0, len(page), CHUNK):
            chunk = page[i : i + CHUNK]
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

    @staticmethod
    def _referenced(c: Any, digest: str) -> bool:
        return (
            c.execute("SELECT 1 FROM refs WHERE image_sha256 = ? LIMIT 1", (digest,)).fetchone() is not None
            or c.execute("SELECT 1 FROM features WHERE sha256 = ? LIMIT 1", (digest,)).fetchone() is not None
            or c.execute("SELECT 1 FROM global_descriptors WHERE sha256 = ? LIMIT 1", (digest,)).fetchone() is not None
        )
