"""Contract of the PostgreSQL adapter (reference_cache/pg.py, psycopg 3), against the real server on loopback: what
the store relies on -- placeholders, bytes, transactions, advisory locks, COPY, libpq defaults, and the translation
of a dropped connection / a refused connection / a deadlock into the store's errors, with reconnection after.
(A full disk inside PostgreSQL cannot be produced here; its translation is the DiskFull branch of the same
function, the blob-folder full disk is tested for real in tests/test_cache_full_disk.py.)"""

from __future__ import annotations

import threading

import pytest
from _store_backends import PG_ADMIN_URL, new_database

from reference_cache.errors import StoreUnavailableError, TransactionConflict


@pytest.fixture()
def db():
    url, drop = new_database(empty=True)
    from reference_cache.backends.pg import PgDatabase

    d = PgDatabase(url)
    try:
        yield d
    finally:
        d.close()
        drop()


def test_translate_and_safe_url():
    from reference_cache.backends.pg import safe_url, translate

    assert translate("SELECT ? WHERE a LIKE '5%'") == "SELECT %s WHERE a LIKE '5%%'"
    assert safe_url("postgresql://u:secret@h:5433/db") == "postgresql://u:***@h:5433/db"
    assert "secret" not in safe_url("postgresql://u:secret@h/db")
    assert safe_url("postgresql:///db") == "postgresql:///db"


def test_bytes_params_transactions_and_copy(db):
    c = db.conn()
    c.execute("CREATE TABLE t (k TEXT PRIMARY KEY, v BYTEA, n DOUBLE PRECISION)")
    blob = bytes(range(256)) * 3 + b"\0?%s"
    c.execute("INSERT INTO t VALUES (?, ?, ?)", ("a", blob, 0.1 + 0.2))
    k, v, n = c.execute("SELECT k, v, n FROM t WHERE k = ?", ("a",)).fetchone()
    assert (k, bytes(v), n) == ("a", blob, 0.1 + 0.2)  # bytes and float64 exactly
    with pytest.raises(RuntimeError), c.transaction():
        c.execute("INSERT INTO t VALUES (?, ?, ?)", ("b", b"", 0.0))
        raise RuntimeError("abort")
    assert c.execute("SELECT COUNT(*) FROM t").fetchone()[0] == 1  # rolled back
    with c.transaction():
        c.copy_rows("t", ["k", "v", "n"], [(f"c{i}", b"x", float(i)) for i in range(100)])
    assert c.execute("SELECT COUNT(*), SUM(n) FROM t WHERE k LIKE 'c%'").fetchone() == (100, 4950.0)


def test_advisory_locks_shared_vs_exclusive(db):
    from reference_cache.backends.pg import LOCK_BLOBS, LOCK_NAMESPACE, PgConnection

    a, b = db.conn(), PgConnection(db.url)
    try:
        try_shared = "SELECT pg_try_advisory_xact_lock_shared(?, ?)"
        with a.transaction():
            a.advisory_xact_lock(LOCK_BLOBS, shared=True)
            with b.transaction():  # another writer: shared + shared is fine
                assert b.execute(try_shared, (LOCK_NAMESPACE, LOCK_BLOBS)).fetchone()[0] is True
        with a.transaction():
            a.advisory_xact_lock(LOCK_BLOBS, shared=False)  # gc
            with b.transaction():
                assert b.execute(try_shared, (LOCK_NAMESPACE, LOCK_BLOBS)).fetchone()[0] is False
        with b.transaction():  # released at COMMIT
            assert b.execute(try_shared, (LOCK_NAMESPACE, LOCK_BLOBS)).fetchone()[0] is True
    finally:
        b.close()


def _terminate(db, pid: int) -> None:
    from reference_cache.backends.pg import PgConnection

    killer = PgConnection(db.url)
    try:
        assert killer.execute("SELECT pg_terminate_backend(?)", (pid,)).fetchone()[0] is True
    finally:
        killer.close()


def test_dropped_connection_reconnects_outside_and_fails_inside_a_transaction(db):
    c = db.conn()
    pid = c.execute("SELECT pg_backend_pid()").fetchone()[0]
    _terminate(db, pid)
    # outside a transaction: the statement cannot have run, so it is re-sent once on a new connection
    assert c.execute("SELECT pg_backend_pid()").fetchone()[0] != pid
    # inside one: the transaction is lost, the caller is told (503 in the API) and the next call works
    with pytest.raises(StoreUnavailableError) as ei, c.transaction():
        c.execute("SELECT 1")
        _terminate(db, c.execute("SELECT pg_backend_pid()").fetchone()[0])
        c.execute("SELECT 1")
    assert ei.value.code == "store_unavailable"
    assert db.conn().execute("SELECT 1").fetchone()[0] == 1


def test_database_refusing_connections_is_unavailable(db):
    from urllib.parse import urlsplit

    import psycopg

    c = db.conn()
    name = urlsplit(db.url).path.lstrip("/")
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as admin:
        admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
        admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))
        try:
            with pytest.raises(StoreUnavailableError):
                c.execute("SELECT 1")
        finally:
            admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
    assert db.conn().execute("SELECT 1").fetchone()[0] == 1


def test_refused_connection_is_unavailable():
    from _api_server import free_port

    from reference_cache.backends.pg import PgDatabase

    d = PgDatabase(f"postgresql://postgres:pw@127.0.0.1:{free_port()}/none")
    with pytest.raises(StoreUnavailableError) as ei:
        d.conn()
    assert "pw" not in str(ei.value)  # the password never reaches an error text


def test_libpq_defaults_fill_what_the_url_leaves_out(db, monkeypatch):
    """A URL with only host and database: user and port come from libpq's defaults (PGUSER, PGPORT)."""
    from urllib.parse import urlsplit

    from reference_cache.backends.pg import PgDatabase

    p = urlsplit(PG_ADMIN_URL)
    monkeypatch.setenv("PGUSER", p.username or "postgres")
    monkeypatch.setenv("PGPORT", str(p.port or 5432))
    dbname = urlsplit(db.url).path.lstrip("/")
    d = PgDatabase(f"postgresql://{p.hostname}/{dbname}")
    try:
        assert d.conn().execute("SELECT current_database(), current_user").fetchone() == (
            dbname,
            p.username or "postgres",
        )
    finally:
        d.close()


def test_deadlock_is_a_transaction_conflict(db):
    from reference_cache.backends.pg import PgConnection

    a, b = db.conn(), PgConnection(db.url)
    barrier = threading.Barrier(2)
    outcome: dict[str, BaseException | None] = {}

    def run(c, first: int, second: int, name: str) -> None:
        try:
            with c.transaction():
                c.execute("SELECT pg_advisory_xact_lock(?)", (first,))
                barrier.wait(10)
                c.execute("SELECT pg_advisory_xact_lock(?)", (second,))
            outcome[name] = None
        except BaseException as exc:  # noqa: BLE001 - recorded for the assertion
            outcome[name] = exc

    try:
        ts = [threading.Thread(target=run, args=(a, 11, 12, "a")), threading.Thread(target=run, args=(b, 12, 11, "b"))]
        for t in ts:
            t.start()
        for t in ts:
            t.join(30)
        kinds = sorted(type(e).__name__ for e in outcome.values())
        assert kinds == ["NoneType", TransactionConflict.__name__], outcome
    finally:
        b.close()
