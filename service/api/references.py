"""The API's narrow view of the reference cache (:mod:`reference_cache`): opening the store and the JSON
shape of a record. Ingest and the conversion to ENU :class:`ReferenceView` s are the cache's own
(:mod:`reference_cache.ingest`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from reference_cache.records import ReferenceRecord
from reference_cache.store import ReferenceStore
from reference_cache.stores import open_store as _open_store


def open_store(location: str | Path, blobs: str | Path | None = None) -> ReferenceStore:
    """The store at ``location``: a folder (SQLite, created when missing) or a ``postgresql://`` URL; ``blobs``: a
    shared blob folder (default: the store's own place)."""
    return _open_store(location, blobs=blobs)


def record_out(rec: ReferenceRecord) -> dict[str, Any]:
    """A record as the API returns it (see :class:`~service.api.schemas.ReferenceOut`)."""
    return rec.to_dict()
