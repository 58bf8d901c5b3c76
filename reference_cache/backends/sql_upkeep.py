"""Upkeep both SQL backends share (:class:`SQLMaintenance`): stats, the integrity walk (:meth:`verify`: every
row, file and index entry) and gc, plus the benchmarks' bulk insert hook."""

from __future__ import annotations

import abc
import logging
from collections.abc import Iterable
from typing import Any

from service.localization.features.base import Features

from ..errors import ReferenceNotFoundError, StoreCorruptError
from ..records import ReferenceRecord, reference_id, sha256_hex
from ..store import VerifyReport
from .rows import HEX64, REF_COLS, SCHEMA_VERSION, canonical_json, verify_record
from .sql_reads import SQLReads

log = logging.getLogger("marloc.reference_cache.store")


class SQLMaintenance(SQLReads):
    """Stats, verify and gc over the hooks of :class:`SQLReads`."""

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
            if r[1] in seen_ids:
                errors.append(f"{r[1]}: duplicate id")
            seen_ids.add(r[1])
            self._verify_reference(r, rec, index, deep, errors)
            checked["files"] += 0 if isinstance(rec, Exception) else 1
        for rid in index:
            errors.append(f"spatial index entry {rid} has no reference row")
        for ref_id, key, sha, n, w, h in feature_rows:
            checked["features"] += 1
            checked["files"] += 1
            errors += self._verify_features(ref_id, key, sha, n, (w, h), deep)
        for ref_id, key, sha, dim in gd_rows:
            checked["global_descriptors"] += 1
            checked["files"] += 1
            errors += self._verify_file(sha, f"{ref_id}: global descriptor {key}", deep, 4 * int(dim))
        errors = self._without_deleted_since(errors, warnings)
        garbage = self._garbage(referenced, warnings)
        return VerifyReport(ok=not errors, errors=errors, warnings=warnings, checked=checked, garbage=garbage)

    def _verify_reference(
        self,
        r: tuple,
        rec: ReferenceRecord | Exception,
        index: dict[int, tuple[float, float, float, float]],
        deep: bool,
        errors: list[str],
    ) -> None:
        """Append to ``errors`` what is wrong with one ``refs`` row ``r`` (REF_COLS) read as ``rec``: the row, its
        spatial index entry (popped from ``index``), its image file (``deep``: decoded, against the camera)."""
        rid, ref_id = int(r[0]), r[1]
        if isinstance(rec, Exception):
            errors.append(f"{ref_id}: unreadable row: {rec}")
            index.pop(rid, None)
            return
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
        if not deep or any(e.startswith(f"{ref_id}: image") for e in errors):
            return
        try:
            img = self.load_image(rec)
        except ReferenceNotFoundError:  # deleted since the snapshot: re-checked later like any missing file
            errors.append(f"{ref_id}: image file {rec.image_sha256} is missing")
            return
        try:
            if img.shape[1] != rec.camera.width or img.shape[0] != rec.camera.height:
                errors.append(
                    f"{ref_id}: image is {img.shape[1]}x{img.shape[0]}, camera says "
                    f"{rec.camera.width}x{rec.camera.height}"
                )
        except Exception as exc:  # noqa: BLE001
            errors.append(f"{ref_id}: image does not decode: {exc}")

    def _verify_features(
        self, ref_id: str, key: str, sha: str, n: int, size: tuple[int, int], deep: bool
    ) -> list[str]:
        """What is wrong with the features file ``sha`` of ``ref_id``'s backend ``key`` (``n`` keypoints of an
        image of ``size`` = (W, H)); ``deep``: decoded and compared."""
        errs = self._verify_file(sha, f"{ref_id}: features {key}", deep)
        if not deep or errs:
            return errs
        try:
            blob = self.blobs.get(sha)
        except StoreCorruptError:  # deleted since the snapshot: re-checked later like any missing file
            return [f"{ref_id}: features {key} file {sha} is missing"]
        try:
            f = Features.from_bytes(blob)
            if f.backend != key or len(f) != n or tuple(f.image_size) != tuple(size):
                return [f"{ref_id}: features {key} content mismatch (backend {f.backend}, {len(f)} kp)"]
        except Exception as exc:  # noqa: BLE001
            return [f"{ref_id}: features {key} do not decode: {exc}"]
        return []

    def _without_deleted_since(self, errors: list[str], warnings: list[str]) -> list[str]:
        """``errors`` less the missing files that nothing references any more: a row deleted (and its files
        collected) after the snapshot is not corruption (re-checked against the current state; a warning)."""
        missing = [e for e in errors if e.endswith(" is missing")]
        if not missing:
            return errors
        c = self._conn()
        gone = {e for e in missing if not any(self._referenced(c, d) for d in HEX64.findall(e))}
        if not gone:
            return errors
        warnings.append(f"{len(gone)} files of rows deleted during the check were not verified")
        return [e for e in errors if e not in gone]

    def _garbage(self, referenced: set[str], warnings: list[str]) -> dict[str, int]:
        """Counts of files no row in ``referenced`` names and of partial writes (never served; gc removes them);
        their warnings, and one for stray files, appended to ``warnings``."""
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
        return {"unreferenced_files": len(unreferenced), "partial_writes": len(temporaries)}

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
