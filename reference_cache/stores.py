"""The one factory that picks a reference store backend from a location: :func:`open_store`.

It lives outside the interface module (:mod:`.store`), which every backend imports, so the interface builds no
backend and no import goes in a circle. A new backend is one module beside :mod:`.sqlite_store` plus one branch
here (docs/architecture.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .sqlite_store import SQLiteReferenceStore
from .store import ReferenceStore, is_postgres_url

__all__ = ["open_store"]


def open_store(location: str | Path, *, blobs: str | Path | None = None, **kwargs: Any) -> ReferenceStore:
    """Open (creating if needed) the store at ``location``.

    Args:
        location: a folder path -> SQLite store there (default ``./marloc-cache``); ``postgresql://...`` (or
            ``postgres://``) -> PostgreSQL/PostGIS store (libpq defaults for what the URL leaves out: host,
            port, user, password from ``PG*`` variables / ``~/.pgpass``); its schema and the ``postgis``
            extension are created on an empty database.
        blobs: a folder for image/feature blobs; default: ``<folder>/blobs`` for SQLite, the database itself
            for PostgreSQL. Give the same shared folder to every replica.
        kwargs: backend options (``fsync``, ``busy_timeout_s`` for SQLite).
    """
    loc = str(location)
    if is_postgres_url(loc):
        from .postgres_store import PostgresReferenceStore  # lazy: psycopg only where a postgresql:// store opens

        return PostgresReferenceStore(loc, blobs_dir=blobs, **kwargs)
    return SQLiteReferenceStore(Path(loc), blobs_dir=blobs, **kwargs)

