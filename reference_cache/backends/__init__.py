"""The store backends: each one module here that the factory (:mod:`reference_cache.stores`) asks.

A backend module declares

- ``URL_SCHEMES``: the URL schemes it opens (``("postgresql", "postgres")``), or ``()`` for the folder backend
  (:mod:`.sqlite`, which opens every location that is not a URL);
- ``open_store(location, *, blobs=None, **kwargs) -> ReferenceStore``;
- ``safe_location(location) -> str``: the location as it may be logged (no password).

Backends: :mod:`.sqlite` (embedded default: SQLite + R*Tree + content-addressed files in one folder) and
:mod:`.postgres` (PostgreSQL + PostGIS through the psycopg door :mod:`.pg`). What they share: the
dialect-neutral SQL store (:mod:`.relational` its writes, :mod:`.sql_reads`, :mod:`.sql_upkeep`, :mod:`.rows`,
:mod:`.spatial`) and :mod:`.blobs` (content-addressed files | PostgreSQL rows). Nothing outside this package but
the factory imports it (an import-linter contract, pyproject.toml); the contract suite runs every
backend (``tests/_store_backends.py``). Adding a backend: one module here and one entry in that test file.
"""
