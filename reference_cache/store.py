"""The reference store interface (:class:`ReferenceStore`) and the records it takes and returns; the factory that
picks a backend from a URL is :func:`reference_cache.stores.open_store` (outside this module, which every backend
imports: the interface builds no backend). No SQL here: the backends, in :mod:`.backends`, are

- :mod:`.backends.sqlite` -- the embedded default: SQLite (WAL) + R*Tree + content-addressed files in one folder;
- :mod:`.backends.postgres` -- PostgreSQL + PostGIS (geography column + GiST index), shared by any number of
  replicas; blobs in PostgreSQL by default, or in a shared folder (``blobs=DIR``).

Both share their SQL-dialect-neutral logic in :mod:`.backends.relational`, blobs are :mod:`.backends.blobs`. Code
above the store (ingest, the API, the workers) only ever sees :class:`ReferenceStore`.

Guarantees every backend gives (one parametrized contract suite checks them, tests/test_cache_store.py):
atomic writes (a process killed at any point leaves either the committed rows with all their blobs, or no rows and
at most unreferenced blobs, never served, removed by :meth:`ReferenceStore.gc`); idempotent re-ingest by
``(source, source_id)``; safe concurrent writers from several processes; nearest-first radius/bbox queries with the
same results (haversine on the mean sphere, exact float64 coordinates); :meth:`ReferenceStore.verify`.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.localization.camera import Camera
from service.localization.features.base import Features

from .images import decode_image
from .records import ReferenceRecord, RefinedPose, StoredBatchConstraint

DEFAULT_STORE_URL = "./marloc-cache"
MAX_CONSTRAINTS_PER_PAIR = 20  # batch constraints kept per reference pair (the newest): bounds what a busy pair adds


@dataclass
class NewReference:
    """What a write takes: a validated reference with its image bytes and features (see :mod:`.records`).

    ``features`` maps ``FeatureBackend.key`` to the features of exactly this image: :class:`Features`, or their
    serialised bytes (``Features.to_bytes()``; stored byte for byte, so a migration keeps content hashes).
    ``created_at`` / ``updated_at`` (Unix seconds): kept as given (a migration); None = now.
    ``position_sigma_m`` / ``orientation_sigma_deg`` / ``capture_id``: the stated pose uncertainty and capture
    (see :mod:`.records`); None = not stated.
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
    features: dict[str, Features | bytes] = field(default_factory=dict)
    attribution: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    created_at: float | None = None
    updated_at: float | None = None
    position_sigma_m: Sequence[float] | float | None = None  # (3,) local ENU at the camera (m), or one number
    orientation_sigma_deg: Sequence[float] | float | None = None  # (3,) rotation vector in local ENU (deg)
    capture_id: str | None = None
    refined: RefinedPose | None = None  # a migration copies a registration; otherwise None (see put_many)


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

        Updating keeps the id; features of other backend keys survive only if the image is unchanged; a refined
        pose (:meth:`put_refined`) survives only if the stated pose and sigmas are unchanged (it refined those).
        ``NewReference.refined`` (a migration) is stored as the record's refined pose.
        """

    def put(self, ref: NewReference) -> ReferenceRecord:
        """Atomic insert-or-update of one reference (see :meth:`put_many`)."""
        return self.put_many([ref])[0]

    @abc.abstractmethod
    def put_features(self, ref_id: str, features: Features, image_sha256: str | None = None) -> ReferenceRecord:
        """Atomically store (or replace) the features of backend ``features.backend`` for ``ref_id``.

        ``image_sha256``: the image the features were computed from; refused (ReferenceValidationError with
        code ``stale_features``) when the reference's image changed meanwhile.
        """

    @abc.abstractmethod
    def put_refined(self, ref_id: str, refined: RefinedPose, updated_at: float | None = None) -> ReferenceRecord:
        """Store (or replace) the registration's refined pose of ``ref_id`` beside its stated pose (which is never
        changed). ``updated_at``: the record version the registration read; refused (ReferenceValidationError,
        code ``stale_registration``) when the record was updated since. Bumps the record's ``updated_at`` (the
        pose the localizer gets changed)."""

    @abc.abstractmethod
    def clear_refined(self, ref_ids: Sequence[str] | None = None) -> int:
        """Drop the refined poses of ``ref_ids`` (None: every one); returns how many were dropped."""

    @abc.abstractmethod
    def put_constraints(self, constraints: Sequence[StoredBatchConstraint]) -> int:
        """Store batch constraints (metric relative poses of reference pairs measured by served batches) in one
        atomic transaction; returns how many were stored. Per pair of references at most
        ``MAX_CONSTRAINTS_PER_PAIR`` are kept (the newest). Refused (ReferenceNotFoundError) when a reference is
        missing, ReferenceValidationError when one is malformed. A reference's constraints go when it is deleted
        or its image changes."""

    @abc.abstractmethod
    def constraints_among(self, ref_ids: Sequence[str]) -> list[StoredBatchConstraint]:
        """Every stored constraint whose two references are both in ``ref_ids``, oldest first."""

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
    def query_radius(self, lat: float, lon: float, radius_m: float, *, limit: int = 100, offset: int = 0) -> QueryPage:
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

    @abc.abstractmethod
    def global_descriptor_keys(self, ref_id: str) -> list[str]:
        """Retrieval keys of the global descriptors stored for ``ref_id`` (sorted)."""

    @abc.abstractmethod
    def load_feature_bytes(self, record: ReferenceRecord, backend_key: str) -> bytes | None:
        """The stored serialisation of ``backend_key``'s features (what a migration copies), or None."""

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

    @property
    @abc.abstractmethod
    def location(self) -> str:
        """Where the store lives, safe to log (a folder, or a postgresql:// URL without its password)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""

    def __enter__(self) -> ReferenceStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
