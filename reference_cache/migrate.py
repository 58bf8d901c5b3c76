"""Copy every reference from one store to another (``marloc cache migrate --from URL --to URL``): SQLite ->
PostgreSQL and back, or between any two :class:`ReferenceStore` s.

What is copied, byte for byte: each record (same id, pose, camera, attribution, timestamps), its image, the stored
features of every backend key (their serialisation as stored, so content hashes are kept), its global
descriptors, and the batch constraints between references (those the target lacks). Written in batches
(``batch`` references per atomic ``put_many``), in the source's insertion order.

Resumable: a reference already in the target with the same content (image, features, descriptors, record fields) is
skipped, so a migration interrupted at any point (kill -9 included: each batch is atomic) is finished by running it
again. Verified: after the copy every source record is read back from the target and compared field by field, and
the target's :meth:`~ReferenceStore.verify` must pass (``deep`` re-hashes every blob).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .records import ReferenceRecord, StoredBatchConstraint
from .store import NewReference, ReferenceStore

log = logging.getLogger("marloc.reference_cache.migrate")


@dataclass
class MigrationReport:
    """``copied`` + ``skipped`` (already identical in the target) = ``source_references``; ``verified``: every
    source record reads back identical and the target verifies; ``mismatches``: what did not."""

    source: str
    target: str
    source_references: int = 0
    copied: int = 0
    skipped: int = 0
    target_references: int = 0
    verified: bool = False
    mismatches: list[str] = field(default_factory=list)
    target_verify: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    constraints: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _content(store: ReferenceStore, rec: ReferenceRecord) -> dict[str, Any]:
    """What must be equal for two stored references to be the same (record fields + descriptor keys)."""
    d = rec.to_dict()
    d["global_descriptor_keys"] = store.global_descriptor_keys(rec.id)
    return d


def _constraint_key(k: StoredBatchConstraint) -> tuple:
    return (k.ref_a, k.ref_b, tuple(k.q_wxyz), tuple(k.t), k.source, k.version, k.created_at,
            tuple(np.asarray(k.covariance, dtype=np.float64).ravel().tolist()))  # fmt: skip


def _copy_constraints(src: ReferenceStore, dst: ReferenceStore, rep: MigrationReport) -> None:
    """Copy the batch constraints (schema 4) the target lacks, identified by their content; verified."""
    ids: list[str] = []
    offset = 0
    while True:
        page = src.list(limit=500, offset=offset)
        if not page.hits:
            break
        offset += len(page.hits)
        ids += [r.id for r in page.records]
    src_cons = src.constraints_among(ids)
    have = {_constraint_key(k) for k in dst.constraints_among(ids)}
    todo = [dataclasses.replace(k, cid=None) for k in src_cons if _constraint_key(k) not in have]
    if todo:
        dst.put_constraints(todo)
    rep.constraints = len(src_cons)
    got = {_constraint_key(k) for k in dst.constraints_among(ids)}
    missing = [k for k in src_cons if _constraint_key(k) not in got]
    if missing:
        rep.mismatches.append(f"{len(missing)} batch constraints missing in the target")


def _as_new(src: ReferenceStore, rec: ReferenceRecord) -> NewReference:
    features = {}
    for key in rec.features:
        blob = src.load_feature_bytes(rec, key)
        if blob is not None:
            features[key] = blob
    return NewReference(
        source=rec.source,
        source_id=rec.source_id,
        camera=rec.camera,
        lat=rec.lat,
        lon=rec.lon,
        h=rec.h,
        q_enu_from_cam=list(rec.q_enu_from_cam),
        image_bytes=src.load_image_bytes(rec),
        image_format=rec.image_format,
        height_datum=rec.height_datum,
        captured_at_ms=rec.captured_at_ms,
        features=features,
        attribution=dict(rec.attribution),
        extra=dict(rec.extra),
        created_at=rec.created_at,
        updated_at=rec.updated_at,
        position_sigma_m=rec.position_sigma_m,
        orientation_sigma_deg=rec.orientation_sigma_deg,
        capture_id=rec.capture_id,
        refined=rec.refined,
    )


def migrate(
    src: ReferenceStore,
    dst: ReferenceStore,
    *,
    batch: int = 50,
    deep_verify: bool = True,
    on_progress: Callable[[dict[str, int]], None] | None = None,
) -> MigrationReport:
    """Copy ``src`` into ``dst`` (see module docstring); returns the report (``verified`` says whether it worked)."""
    t0 = time.monotonic()
    rep = MigrationReport(source=src.location, target=dst.location)
    offset = 0
    while True:
        page = src.list(limit=batch, offset=offset)
        if not page.hits:
            break
        offset += len(page.hits)
        todo = []
        for rec in page.records:
            have = dst.get(rec.id)
            if have is not None and _content(dst, have) == _content(src, rec):
                rep.skipped += 1
                continue
            todo.append(rec)
        if todo:
            dst.put_many([_as_new(src, r) for r in todo])
            for r in todo:
                for key in src.global_descriptor_keys(r.id):
                    d = src.load_global_descriptor(r, key)
                    if d is not None:
                        dst.put_global_descriptor(r.id, key, d)
            rep.copied += len(todo)
        rep.source_references = rep.copied + rep.skipped
        if on_progress is not None:
            on_progress({"done": rep.source_references, "total": page.total})
    # verification: every source record reads back identical from the target
    offset = 0
    while True:
        page = src.list(limit=500, offset=offset)
        if not page.hits:
            break
        offset += len(page.hits)
        for rec in page.records:
            got = dst.get(rec.id)
            if got is None:
                rep.mismatches.append(f"{rec.id}: missing in the target")
            elif _content(dst, got) != _content(src, rec):
                rep.mismatches.append(f"{rec.id}: differs in the target")
            else:
                for key in src.global_descriptor_keys(rec.id):
                    a, b = src.load_global_descriptor(rec, key), dst.load_global_descriptor(got, key)
                    if a is None or b is None or a.tobytes() != b.tobytes():
                        rep.mismatches.append(f"{rec.id}: global descriptor {key} differs")
    _copy_constraints(src, dst, rep)
    rep.source_references = src.count()
    rep.target_references = dst.count()
    v = dst.verify(deep=deep_verify)
    rep.target_verify = {"ok": v.ok, "errors": v.errors[:20], "checked": v.checked}
    rep.verified = v.ok and not rep.mismatches
    rep.seconds = round(time.monotonic() - t0, 3)
    log.info(
        "migrated",
        extra={"event": "cache.migrate", "copied": rep.copied, "skipped": rep.skipped, "verified": rep.verified},
    )
    return rep
