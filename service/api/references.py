"""The API's narrow view of the reference cache (:mod:`reference_cache`): opening the store and the JSON
shape of a record. Ingest and the conversion to ENU :class:`ReferenceView` s are the cache's own
(:mod:`reference_cache.ingest`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from reference_cache.records import ReferenceRecord
from reference_cache.store import ReferenceStore
from reference_cache.store import open_store as _open_store


def open_store(cache_dir: str | Path) -> ReferenceStore:
    """The SQLite store in ``cache_dir`` (created when missing)."""
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    return _open_store(Path(cache_dir))


def record_out(rec: ReferenceRecord) -> dict[str, Any]:
    """A record as the API returns it (see :class:`~service.api.schemas.ReferenceOut`)."""
    return rec.to_dict()
