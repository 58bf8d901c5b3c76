"""The one door to PostgreSQL (psycopg 3, pinned in pyproject.toml). Nothing else in marloc imports psycopg.

What it gives the store:

- :class:`PgDatabase` -- one connection per thread from a ``postgresql://`` URL (libpq fills in what the URL
  leaves out: host, port, user, password from ``PG*`` variables / ``~/.pgpass``), re-opened after the server
  dropped it (a restart, ``pg_terminate_backend``);
- :class:`PgConnection` -- ``execute(sql, params)`` in the ``?`` placeholder style SQLite speaks (translated to
  psycopg's ``%s``), explicit transactions, ``copy_rows`` for bulk loads, and advisory locks;
- error translation: a full disk -> :class:`StorageFullError`, a lost / refused connection ->
  :class:`StoreUnavailableError`, a deadlock / serialization failure -> :class:`TransactionConflict` (the store
  retries the whole transaction). The contract test is tests/test_pg_adapter.py.
- helpers for tests and benchmarks: :func:`server_reason`, :func:`create_database`, :func:`drop_database`.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterable, Iterator, Sequence
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import psycopg
from psycopg import errors as pg_errors
from psycopg import sql as pg_sql

from ..errors import ReferenceCacheError, StorageFullError, StoreUnavailableError, TransactionConflict

# Advisory lock keys (two-int form: namespace, object) of this store's database.
LOCK_NAMESPACE = 0x6D6C6F63  # "mloc"
LOCK_SCHEMA = 1  # session lock: schema creation by the first replica on an empty database
LOCK_BLOBS = 2  # transaction lock: shared by writers, exclusive for gc / unlinking blobs

_connect_timeout_s = 10


def translate(sql: str) -> str:
    """``?`` placeholders -> ``%s`` (literal ``%`` doubled). Our SQL has no ``?`` inside string literals."""
    return sql.replace("%", "%%").replace("?", "%s")


def safe_url(url: str) -> str:
    """``url`` without its password (for logs, stats and errors)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    if parts.port:
        host = f"{host}:{parts.port}"
    user = f"{parts.username}:***@" if parts.username else ":***@"
    return urlunsplit((parts.scheme, user + host, parts.path, parts.query, parts.fragment))


def _translate_error(exc: psycopg.Error, what: str) -> ReferenceCacheError | TransactionConflict | None:
    if isinstance(exc, pg_errors.DiskFull | pg_errors.OutOfMemory):
        return StorageFullError(f"PostgreSQL has no space left ({what}): {exc.diag.message_primary or exc}")
    if isinstance(exc, pg_errors.DeadlockDetected | pg_errors.SerializationFailure):
        return TransactionConflict(str(exc))
    if isinstance(exc, psycopg.OperationalError | psycopg.InterfaceError):
        # connection refused / dropped / admin shutdown: the next call reconnects
        return StoreUnavailableError(f"PostgreSQL is unavailable ({what}): {type(exc).__name__}")
    return None


class PgConnection:
    """One psycopg connection in autocommit mode; :meth:`transaction` opens an explicit one."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.raw = self._connect()
        self.in_transaction = False

    def _connect(self) -> psycopg.Connection:
        try:
            return psycopg.connect(self.url, autocommit=True, connect_timeout=_connect_timeout_s)
        except psycopg.Error as exc:
            err = _translate_error(exc, safe_url(self.url))
            raise (err or StoreUnavailableError(f"cannot connect to {safe_url(self.url)}")) from exc

    @property
    def broken(self) -> bool:
        return self.raw.closed or self.raw.broken

    def execute(self, sql: str, params: Sequence[Any] | None = None) -> psycopg.Cursor:
        """Run one statement. Outside a transaction, a connection the server dropped since the last call (a
        restart, ``pg_terminate_backend``) is replaced and the statement re-sent once: it cannot have run, and our
        statements outside transactions are reads or ``BEGIN``. Inside a transaction the error is raised."""
        args = tuple(params) if params is not None else None
        try:
            return self.raw.execute(translate(sql), args)
        except psycopg.Error as exc:
            err = _translate_error(exc, sql.split(None, 1)[0])
            if err is None:
                raise
            if isinstance(err, StoreUnavailableError) and not self.in_transaction and self.broken:
                with contextlib.suppress(psycopg.Error):
                    self.raw.close()
                self.raw = self._connect()  # raises StoreUnavailableError while the server is gone
                try:
                    return self.raw.execute(translate(sql), args)
                except psycopg.Error as exc2:
                    err2 = _translate_error(exc2, sql.split(None, 1)[0])
                    raise (err2 or exc2) from exc2
            raise err from exc

    def execute_raw(self, query: pg_sql.Composable | str, params: Sequence[Any] | None = None) -> psycopg.Cursor:
        """Run psycopg SQL as is (``%s`` placeholders, :mod:`psycopg.sql` composition)."""
        try:
            return self.raw.execute(query, params)  # type: ignore[arg-type]
        except psycopg.Error as exc:
            err = _translate_error(exc, "query")
            if err is None:
                raise
            raise err from exc

    @contextlib.contextmanager
    def transaction(self, isolation: str = "READ COMMITTED", read_only: bool = False) -> Iterator[PgConnection]:
        """BEGIN ... COMMIT; ROLLBACK on any exception (errors translated as in :meth:`execute`)."""
        mode = f"ISOLATION LEVEL {isolation}" + (" READ ONLY" if read_only else "")
        self.execute(f"BEGIN {mode}")
        self.in_transaction = True
        try:
            yield self
        except BaseException:
            self.in_transaction = False
            if not self.broken:
                with contextlib.suppress(psycopg.Error):
                    self.raw.execute("ROLLBACK")
            raise
        self.in_transaction = False
        try:
            self.execute("COMMIT")
        except BaseException:
            if not self.broken:
                with contextlib.suppress(psycopg.Error):
                    self.raw.execute("ROLLBACK")
            raise

    def advisory_xact_lock(self, key: int, shared: bool = False) -> None:
        """Transaction-level advisory lock (released at COMMIT/ROLLBACK)."""
        fn = "pg_advisory_xact_lock_shared" if shared else "pg_advisory_xact_lock"
        self.execute(f"SELECT {fn}(?, ?)", (LOCK_NAMESPACE, key))

    @contextlib.contextmanager
    def advisory_session_lock(self, key: int) -> Iterator[None]:
        self.execute("SELECT pg_advisory_lock(?, ?)", (LOCK_NAMESPACE, key))
        try:
            yield
        finally:
            if not self.broken:
                self.execute("SELECT pg_advisory_unlock(?, ?)", (LOCK_NAMESPACE, key))

    def copy_rows(self, table: str, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
        """Bulk load with COPY (benchmarks)."""
        q = pg_sql.SQL("COPY {} ({}) FROM STDIN").format(
            pg_sql.Identifier(table), pg_sql.SQL(", ").join(pg_sql.Identifier(c) for c in columns)
        )
        try:
            with self.raw.cursor() as cur, cur.copy(q) as cp:
                for r in rows:
                    cp.write_row(r)
        except psycopg.Error as exc:
            err = _translate_error(exc, "COPY")
            if err is None:
                raise
            raise err from exc

    def close(self) -> None:
        with contextlib.suppress(psycopg.Error):
            self.raw.close()


class PgDatabase:
    """Connections to one database, one per thread, re-opened when the server dropped them."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.safe_url = safe_url(url)
        self._local = threading.local()
        self._all: list[PgConnection] = []
        self._lock = threading.Lock()

    def conn(self) -> PgConnection:
        c: PgConnection | None = getattr(self._local, "conn", None)
        if c is not None and c.broken and not c.in_transaction:
            c.close()
            c = None
        if c is None:
            c = PgConnection(self.url)
            self._local.conn = c
            with self._lock:
                self._all = [x for x in self._all if not x.broken]
                self._all.append(c)
        return c

    def close(self) -> None:
        with self._lock:
            for c in self._all:
                c.close()
            self._all.clear()
        self._local = threading.local()


# ------------------------------------------------------------------------------------------ tests / benchmarks


def server_reason(url: str) -> str | None:
    """None when ``url`` answers and offers the postgis extension, else why not (for skip messages)."""
    try:
        with psycopg.connect(url, autocommit=True, connect_timeout=3) as c:
            row = c.execute("SELECT 1 FROM pg_available_extensions WHERE name = 'postgis'").fetchone()
    except psycopg.Error as exc:
        return f"PostgreSQL not reachable at {safe_url(url)}: {type(exc).__name__}: {str(exc).strip()[:120]}"
    if row is None:
        return (
            f"PostgreSQL at {safe_url(url)} has no postgis extension "
            "(apt-get install postgresql-<major>-postgis-3 matching the server)"
        )
    return None


def with_database(url: str, name: str) -> str:
    """``url`` pointing at database ``name`` instead."""
    p = urlsplit(url)
    return urlunsplit((p.scheme, p.netloc, "/" + name, p.query, p.fragment))


def create_database(admin_url: str, name: str, template: str | None = None) -> str:
    """CREATE DATABASE ``name`` (through ``admin_url``), a copy of ``template`` if given; returns its URL."""
    q = pg_sql.SQL("CREATE DATABASE {}").format(pg_sql.Identifier(name))
    if template:
        q = q + pg_sql.SQL(" TEMPLATE {}").format(pg_sql.Identifier(template))
    with psycopg.connect(admin_url, autocommit=True, connect_timeout=5) as c:
        c.execute(q)
    return with_database(admin_url, name)


def drop_database(admin_url: str, name: str) -> None:
    """DROP DATABASE ``name`` even while clients are connected (WITH (FORCE))."""
    with psycopg.connect(admin_url, autocommit=True, connect_timeout=5) as c:
        c.execute(pg_sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(pg_sql.Identifier(name)))
