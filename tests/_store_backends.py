"""The store backends every contract test runs against: ``sqlite`` (embedded default), ``postgres`` (PostGIS,
blobs in the database) and ``postgres-files`` (PostGIS, blobs in a shared folder).

PostgreSQL: ``$MARLOC_TEST_PG_URL`` (default ``postgresql://postgres@127.0.0.1:5432/postgres``, the admin
database); each test gets its own ``marloc_test_<host>_<pid>_<random>`` database, dropped afterwards; databases
whose creating process (``<pid>`` on this ``<host>``) is gone -- a killed run's -- are dropped when the next run
starts. Without a reachable server with the postgis extension the PostgreSQL params skip with the reason -- and
fail when ``CI=true``.

Use in a test module::

    from _store_backends import store_spec  # noqa: F401  (the parametrized fixture)

    def test_x(store_spec):
        store = store_spec.open()
"""

from __future__ import annotations

import hashlib
import os
import socket
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from _infra import absent

PG_ADMIN_URL = os.environ.get("MARLOC_TEST_PG_URL", "postgresql://postgres@127.0.0.1:5432/postgres")


def pg_reason() -> str | None:
    """None when PostgreSQL + PostGIS are usable for tests, else why not."""
    try:
        from reference_cache.backends import pg
    except ImportError as exc:  # psycopg not installed
        return f"psycopg is not installed: {exc}"
    return pg.server_reason(PG_ADMIN_URL)


def require_pg() -> None:
    """Skip (laptop) or fail (CI=true) when PostgreSQL/PostGIS is absent."""
    reason = pg_reason()
    if reason is not None:
        absent(reason)


@dataclass
class StoreSpec:
    """How to open one test's store: ``url`` (folder or postgresql://) and ``blobs`` (folder or None)."""

    kind: str
    url: str
    blobs: str | None
    opened: list[Any] = field(default_factory=list)

    def open(self, **kw: Any) -> Any:
        from reference_cache.stores import open_store

        s = open_store(self.url, blobs=self.blobs, **kw)
        self.opened.append(s)
        return s

    @property
    def cli_args(self) -> list[str]:
        """``marloc cache`` global options selecting this store."""
        return ["--store", self.url] + (["--blobs", self.blobs] if self.blobs else [])


_TEMPLATE: dict[str, str] = {}
_SWEPT: list[bool] = []
_PREFIX = "marloc_test_"
_TPL_PREFIX = _PREFIX + "tpl_"


_HOST = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:6]


def _db_name(prefix: str) -> str:
    """``<prefix><host>_<pid>_<random>``: whose it is, so a later run can tell a killed run's leftovers."""
    return f"{prefix}{_HOST}_{os.getpid()}_{uuid.uuid4().hex[:12]}"


def _owner_alive(name: str) -> bool:
    """Whether the process that created test database ``name`` still runs (True when unknown or another host's)."""
    rest = name[len(_TPL_PREFIX) :] if name.startswith(_TPL_PREFIX) else name[len(_PREFIX) :]
    parts = rest.split("_")
    if len(parts) != 3 or parts[0] != _HOST or not parts[1].isdigit():
        return True  # another host's, or not named by this module: leave it
    pid = parts[1]
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale_databases() -> list[str]:
    """Drop the test databases (and templates) of runs that were killed before their clean-up; the names dropped."""
    import psycopg

    from reference_cache.backends import pg

    with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=5) as c:
        names = [r[0] for r in c.execute("SELECT datname FROM pg_database WHERE datname LIKE 'marloc\\_test\\_%'")]
    stale = [n for n in names if not _owner_alive(n)]
    for n in sorted(stale, key=lambda n: n.startswith(_TPL_PREFIX)):  # copies before their template
        pg.drop_database(PG_ADMIN_URL, n)
    return stale


def _template() -> str:
    """A database with postgis and the store's schema, created once per test process (by the store itself, on an
    empty database) and dropped at exit; each test's database is a copy (CREATE DATABASE ... TEMPLATE), which
    takes ~0.1 s instead of ~1 s for CREATE EXTENSION postgis. Tests of schema creation use empty databases."""
    if "name" not in _TEMPLATE:
        import atexit

        from reference_cache.backends import pg
        from reference_cache.stores import open_store

        name = _db_name(_TPL_PREFIX)
        open_store(pg.create_database(PG_ADMIN_URL, name)).close()
        _TEMPLATE["name"] = name
        atexit.register(pg.drop_database, PG_ADMIN_URL, name)
    return _TEMPLATE["name"]


def new_database(empty: bool = False) -> tuple[str, Any]:
    """(URL, drop callable) of a fresh ``marloc_test_<random>`` database: a copy of the schema template, or
    ``empty`` (no extension, no tables)."""
    require_pg()
    from reference_cache.backends import pg

    if not _SWEPT:
        _SWEPT.append(True)
        sweep_stale_databases()
    name = _db_name(_PREFIX)
    url = pg.create_database(PG_ADMIN_URL, name, template=None if empty else _template())
    return url, lambda: pg.drop_database(PG_ADMIN_URL, name)


Location = tuple[str, str | None, Callable[[], None]]  # (store location, blobs folder or None, clean-up)


def _folder(tmp_path: Path) -> Location:
    return str(tmp_path / "cache"), None, lambda: None


def _database(tmp_path: Path) -> Location:
    url, drop = new_database()
    return url, None, drop


def _database_and_folder(tmp_path: Path) -> Location:
    url, drop = new_database()
    return url, str(tmp_path / "shared-blobs"), drop


# Every backend the contract suite runs against: a new store backend (reference_cache/backends/<name>.py) is one
# entry here: its name and how a test gets a fresh, empty location of it.
BACKENDS: dict[str, Callable[[Path], Location]] = {
    "sqlite": _folder,
    "postgres": _database,
    "postgres-files": _database_and_folder,
}


def make_spec(kind: str, tmp_path: Path) -> tuple[StoreSpec, Any]:
    """A fresh store location of ``kind`` (a key of :data:`BACKENDS`) and its clean-up callable."""
    url, blobs, cleanup = BACKENDS[kind](tmp_path)
    return StoreSpec(kind, url, blobs), cleanup


@pytest.fixture(params=list(BACKENDS))
def store_spec(request: pytest.FixtureRequest, tmp_path: Path):
    spec, cleanup = make_spec(request.param, tmp_path)
    try:
        yield spec
    finally:
        for s in spec.opened:
            s.close()
        cleanup()


# ------------------------------------------------------------------------------ tampering behind the store's back


def corrupt_blob(store: Any, digest: str) -> None:
    """Flip one byte of a stored blob (same size)."""
    data = bytearray(store.blobs.get(digest))
    data[len(data) // 2] ^= 0xFF
    if hasattr(store.blobs, "path"):
        store.blobs.path(digest).write_bytes(bytes(data))
    else:
        store._conn().execute("UPDATE blobs SET data = ? WHERE sha256 = ?", (bytes(data), digest))


def remove_blob(store: Any, digest: str) -> None:
    if hasattr(store.blobs, "path"):
        store.blobs.path(digest).unlink()
    else:
        store._conn().execute("DELETE FROM blobs WHERE sha256 = ?", (digest,))


def break_spatial_index(store: Any, source_id: str) -> None:
    """SQLite: remove the R*Tree entry of ``source_id``. PostgreSQL: drop the GiST index (entries follow rows)."""
    if store.__class__.__name__ == "SQLiteReferenceStore":
        store._conn().execute(
            "DELETE FROM refs_rtree WHERE rid = (SELECT rid FROM refs WHERE source_id = ?)", (source_id,)
        )
    else:
        store._conn().execute("DROP INDEX refs_geog")


def shift_ecef(store: Any, source_id: str) -> None:
    store._conn().execute("UPDATE refs SET ecef_tx = ecef_tx + 0.01 WHERE source_id = ?", (source_id,))


def downgrade_to_schema_v1(store: Any) -> None:
    """Turn ``store``'s tables into schema version 1 (the layout before stated pose sigmas): drop the columns
    version 2 added and the tables versions 3 and 4 added, and record version 1, as a store written by that code
    looks. Close and re-open to upgrade."""
    from reference_cache.backends.rows import SIGMA_COLUMNS

    c = store._conn()
    meta = "meta" if store.__class__.__name__ == "SQLiteReferenceStore" else "marloc_meta"
    c.execute("DROP TABLE batch_constraints")
    c.execute("DROP TABLE refined_poses")
    for name, _ in SIGMA_COLUMNS:
        c.execute(f"ALTER TABLE refs DROP COLUMN {name}")
    c.execute(f"UPDATE {meta} SET value = '1' WHERE key = 'schema_version'")
