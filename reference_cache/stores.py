"""The one factory that picks a reference store backend from a location: :func:`open_store`, and what the
configuration checks ask of a location (:func:`is_url`, :func:`backend_of`, :func:`safe_location`).

It lives outside the interface module (:mod:`.store`), which every backend imports, so the interface builds no
backend and no import goes in a circle. The factory knows no backend by its scheme: each module in
:mod:`.backends` declares its ``URL_SCHEMES``. A location without ``://`` is a folder, opened by the folder
backend (:mod:`.backends.sqlite`, the embedded default, imported with this module); the URL backends are imported
only when a URL is first asked for (so ``psycopg``, ~0.4 s to import, loads only for a ``postgresql://`` store).
"""

from __future__ import annotations

import functools
import importlib
import pkgutil
from pathlib import Path
from types import ModuleType
from typing import Any

from . import backends
from .backends import sqlite
from .store import ReferenceStore

__all__ = ["backend_of", "is_url", "open_store", "safe_location", "url_backends"]


def is_url(location: str | Path) -> bool:
    """True for ``<scheme>://...`` (a URL backend's location); anything else is a folder path."""
    return "://" in str(location)


@functools.cache
def url_backends() -> dict[str, ModuleType]:
    """Scheme -> backend module, over every module of :mod:`.backends` that declares ``URL_SCHEMES`` (each
    imported here, once). Raises RuntimeError when two backends declare one scheme."""
    out: dict[str, ModuleType] = {}
    for info in pkgutil.iter_modules(backends.__path__):
        module = importlib.import_module(f"{backends.__name__}.{info.name}")  # a URL backend's driver loads here
        for scheme in getattr(module, "URL_SCHEMES", ()):
            if scheme in out:
                raise RuntimeError(f"store URL scheme {scheme}:// declared by {out[scheme].__name__} and {info.name}")
            out[scheme] = module
    return out


def backend_of(location: str | Path) -> ModuleType:
    """The backend module that opens ``location``: the folder backend for a path, else the one declaring the URL's
    scheme. Raises ValueError for a URL whose scheme no backend declares (naming those that exist)."""
    if not is_url(location):
        return sqlite
    scheme = str(location).split("://", 1)[0].lower()
    known = url_backends()
    if scheme not in known:
        names = ", ".join(f"{s}://" for s in sorted(known))
        raise ValueError(f"no reference store backend opens {scheme}:// URLs (a folder path, or one of: {names})")
    return known[scheme]


def safe_location(location: str | Path) -> str:
    """``location`` as it may be logged: a URL without its password (the backend's rule), a folder as it is."""
    return backend_of(location).safe_location(str(location))


def open_store(location: str | Path, *, blobs: str | Path | None = None, **kwargs: Any) -> ReferenceStore:
    """Open (creating if needed) the store at ``location``.

    Args:
        location: a folder path -> SQLite store there (default ``./marloc-cache``); ``postgresql://...`` (or
            ``postgres://``) -> PostgreSQL/PostGIS store (libpq defaults for what the URL leaves out: host,
            port, user, password from ``PG*`` variables / ``~/.pgpass``); its schema and the ``postgis``
            extension are created on an empty database. Another scheme: the backend declaring it.
        blobs: a folder for image/feature blobs; default: ``<folder>/blobs`` for SQLite, the database itself
            for PostgreSQL. Give the same shared folder to every replica.
        kwargs: backend options (``fsync``, ``busy_timeout_s`` for SQLite).

    Raises:
        ValueError: a URL whose scheme no backend declares.
    """
    return backend_of(location).open_store(str(location), blobs=blobs, **kwargs)
