"""The SQL store both backends subclass (:class:`SQLReferenceStore`): its writes (references, features, global
descriptors, refined poses, batch constraints, deletions), written once in the SQL both dialects speak (``?``
placeholders; the PostgreSQL adapter, :mod:`.pg`, translates them), on top of the shared reads
(:mod:`.sql_reads`) and upkeep (:mod:`.sql_upkeep`: stats, verify, gc); the table layout and row <-> record are
:mod:`.rows`, the spatial query boxes :mod:`.spatial`. A backend adds only its connections, its locks and its
spatial index.

Locks (the same contract in both backends):

- :meth:`SQLReferenceStore._write` -- an ingest/update transaction. Blobs are written inside it (before the rows
  that name them commit).
- :meth:`SQLReferenceStore._exclusive` -- a transaction that no ``_write`` runs beside: gc and the unlinking of
  blobs no row names any more. Without it a concurrent ingest could re-reference a blob between our check and the
  unlink. SQLite: both are ``BEGIN IMMEDIATE`` (one writer at a time). PostgreSQL: a transaction advisory lock,
  shared for writes (writers run in parallel), exclusive for gc.

Spatial queries return a conservative candidate set from the backend's index (``_radius_candidates``,
``_bbox_candidates``); the exact filter and the nearest-first order are computed in :mod:`.sql_reads` from the
float64 columns (haversine on the mean sphere), so both backends give the same pages.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from service.localization.features.base import Features

from ..errors import ReferenceNotFoundError, ReferenceValidationError, TransactionConflict
from ..records import (
    ReferenceRecord,
    RefinedPose,
    StoredBatchConstraint,
    sha256_hex,
    validate_constraint,
    validate_refined,
)
from ..store import MAX_CONSTRAINTS_PER_PAIR, NewReference
from .rows import (
    CHUNK,
    CONSTRAINT_COLS,
    N_DATA,
    REF_DATA_COLS,
    REFINED_COLS,
    canonical_json,
    constraint_of_row,
    constraint_row,
    prepare,
    refined_row,
)
from .sql_upkeep import SQLMaintenance

log = logging.getLogger("marloc.reference_cache.store")


class SQLReferenceStore(SQLMaintenance):
    """The dialect-neutral store. Subclasses provide connections, locks, the spatial index and ``blobs``."""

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
                        f"INSERT INTO refs ({REF_DATA_COLS}) VALUES ({', '.join(['?'] * N_DATA)}) "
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
                    for i in range(0, len(ids), CHUNK):
                        chunk = ids[i : i + CHUNK]
                        q = (
                            "SELECT p.rid FROM refined_poses p JOIN refs r ON r.rid = p.rid "
                            f"WHERE r.id IN ({','.join('?' * len(chunk))})"
                        )
                        rids += [int(r[0]) for r in c.execute(q, chunk)]
                now = time.time()
                for i in range(0, len(rids), CHUNK):
                    chunk = rids[i : i + CHUNK]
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
                    for i in range(0, len(old), CHUNK):
                        chunk = old[i : i + CHUNK]
                        c.execute(f"DELETE FROM batch_constraints WHERE cid IN ({','.join('?' * len(chunk))})", chunk)
                return len(cons)

        return self._retrying(run)

    def constraints_among(self, ref_ids: Sequence[str]) -> list[StoredBatchConstraint]:
        ids = sorted(set(ref_ids))
        if not ids:
            return []
        c = self._conn()
        rid_of: dict[int, str] = {}
        for i in range(0, len(ids), CHUNK):
            chunk = ids[i : i + CHUNK]
            for r in c.execute(f"SELECT rid, id FROM refs WHERE id IN ({','.join('?' * len(chunk))})", chunk):
                rid_of[int(r[0])] = r[1]
        rids = sorted(rid_of)
        out: list[StoredBatchConstraint] = []
        for i in range(0, len(rids), CHUNK):
            chunk = rids[i : i + CHUNK]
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


    def _unlink_if_unreferenced(self, hashes: set[str]) -> int:
        def run() -> int:
            n = 0
            with self._exclusive() as c:  # no ingest can re-reference a hash meanwhile
                for d in sorted(hashes):
                    if not self._referenced(c, d) and self.blobs.delete(d):
                        n += 1
            return n

        return self._retrying(run)
