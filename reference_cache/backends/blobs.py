"""Content-addressed blobs (images, serialised features, global descriptors): the :class:`BlobStore` interface
and its backends.

- :class:`LocalBlobStore` (default): files ``objects/<2 hex>/<sha256>`` in a folder (local, or shared by every
  replica, e.g. NFS); written to ``tmp/`` first, then renamed into place, so a file under ``objects/`` is always
  complete and named by the sha256 of its bytes. A write that fails (a full disk) removes its temporary file.
- :class:`PostgresBlobStore`: rows of a ``blobs`` table, written in the metadata store's own transaction
  (``transactional``), so a rolled-back or killed ingest leaves no blob at all.

Whether a blob is *referenced* is the metadata store's business: the store only ever serves blobs that a
committed row names, and garbage-collects the rest (see :meth:`reference_cache.store.ReferenceStore.gc`).
"""

from __future__ import annotations

import abc
import errno
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import StorageFullError, StoreCorruptError
from ..records import sha256_hex

if TYPE_CHECKING:  # pragma: no cover
    from .pg import PgDatabase

_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _check_hash(digest: str) -> str:
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        raise ValueError(f"not a sha256 hex digest: {digest!r}")
    return digest


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


class BlobStore(abc.ABC):
    """Immutable content-addressed blobs. ``transactional``: writes join the metadata store's transaction (on
    the same thread's connection) and vanish with its rollback; otherwise they are durable at once and an
    interrupted ingest leaves unreferenced blobs for gc."""

    transactional = False

    @abc.abstractmethod
    def put(self, data: bytes) -> str:
        """Store ``data`` (idempotent) and return its sha256 hex digest."""

    @abc.abstractmethod
    def get(self, digest: str, verify: bool = False) -> bytes:
        """Bytes of ``digest``; ``verify`` re-hashes them (raises :class:`StoreCorruptError` on mismatch)."""

    @abc.abstractmethod
    def exists(self, digest: str) -> bool: ...

    @abc.abstractmethod
    def delete(self, digest: str) -> bool: ...

    @abc.abstractmethod
    def iter_digests(self) -> Iterator[str]:
        """Every stored digest."""

    @abc.abstractmethod
    def iter_temporaries(self) -> Iterator[Path]:
        """Leftovers of interrupted writes (never served)."""

    @abc.abstractmethod
    def size(self, digest: str) -> int: ...

    def remove_temporaries(self) -> int:
        """Remove leftovers of interrupted writes; returns how many."""
        n = 0
        for p in list(self.iter_temporaries()):
            try:
                p.unlink()
                n += 1
            except FileNotFoundError:
                pass
        return n

    def stray_paths(self) -> list[Path]:
        """Things in the store that are not blobs (should never exist)."""
        return []

    @property
    @abc.abstractmethod
    def location(self) -> str: ...


class LocalBlobStore(BlobStore):
    """Blobs as files under ``root`` (``root/objects``, ``root/tmp``).

    Args:
        root: directory (created when missing).
        fsync: flush file contents to disk before the rename (durability against power loss; a killed
            process never leaves a partial file under ``objects/`` either way).
    """

    def __init__(self, root: str | Path, fsync: bool = True) -> None:
        self.root = Path(root)
        self.objects = self.root / "objects"
        self.tmp = self.root / "tmp"
        self.fsync = fsync
        self.objects.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir(parents=True, exist_ok=True)

    def path(self, digest: str) -> Path:
        _check_hash(digest)
        return self.objects / digest[:2] / digest

    def put(self, data: bytes) -> str:
        digest = sha256_hex(data)
        final = self.path(digest)
        if final.exists() and final.stat().st_size == len(data):
            return digest
        tmp = self.tmp / f"{digest}.{uuid.uuid4().hex}.part"
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            try:
                view = memoryview(data)
                while view:
                    n = os.write(fd, view)
                    view = view[n:]
                if self.fsync:
                    os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, final)
        except BaseException as exc:
            tmp.unlink(missing_ok=True)  # never leave a partial file behind, whatever stopped us
            if isinstance(exc, OSError) and exc.errno in _FULL_ERRNOS:
                raise StorageFullError(f"no space left for a {len(data)}-byte blob in {self.root}") from exc
            raise
        if self.fsync:  # make the rename itself durable before the row that names the file commits
            _fsync_dir(final.parent)
        return digest

    def get(self, digest: str, verify: bool = False) -> bytes:
        p = self.path(digest)
        try:
            data = p.read_bytes()
        except FileNotFoundError as exc:
            raise StoreCorruptError(f"blob {digest} is missing") from exc
        if verify and sha256_hex(data) != digest:
            raise StoreCorruptError(f"blob {digest} does not match its hash")
        return data

    def exists(self, digest: str) -> bool:
        return self.path(digest).is_file()

    def size(self, digest: str) -> int:
        return self.path(digest).stat().st_size

    def delete(self, digest: str) -> bool:
        try:
            self.path(digest).unlink()
            return True
        except FileNotFoundError:
            return False

    def iter_digests(self) -> Iterator[str]:
        for sub in sorted(self.objects.iterdir()):
            if not sub.is_dir():
                continue
            for f in sub.iterdir():
                if len(f.name) == 64 and f.name[:2] == sub.name:
                    yield f.name

    def iter_temporaries(self) -> Iterator[Path]:
        yield from self.tmp.iterdir()

    @property
    def location(self) -> str:
        return str(self.root)

    def stray_paths(self) -> list[Path]:
        """Files under ``objects/`` that are not named like a blob (should never exist)."""
        out = []
        for sub in self.objects.iterdir():
            if not sub.is_dir():
                out.append(sub)
                continue
            out += [f for f in sub.iterdir() if not (len(f.name) == 64 and f.name[:2] == sub.name)]
        return out


class PostgresBlobStore(BlobStore):
    """Blobs as rows of ``blobs (sha256 text PRIMARY KEY, size bigint, data bytea)`` in the store's database.

    Every call runs on this thread's connection of ``db``: inside the metadata store's transaction when one is
    open (writes are then atomic with the rows that name them), else on its own. No temporaries exist.
    """

    transactional = True

    def __init__(self, db: PgDatabase) -> None:
        self.db = db

    @property
    def location(self) -> str:
        return f"{self.db.safe_url} (table blobs)"

    def put(self, data: bytes) -> str:
        digest = sha256_hex(data)
        c = self.db.conn()
        if c.execute("SELECT 1 FROM blobs WHERE sha256 = ?", (digest,)).fetchone() is None:
            c.execute(
                "INSERT INTO blobs (sha256, size, data) VALUES (?, ?, ?) ON CONFLICT (sha256) DO NOTHING",
                (digest, len(data), bytes(data)),
            )
        return digest

    def get(self, digest: str, verify: bool = False) -> bytes:
        _check_hash(digest)
        row = self.db.conn().execute("SELECT data FROM blobs WHERE sha256 = ?", (digest,)).fetchone()
        if row is None:
            raise StoreCorruptError(f"blob {digest} is missing")
        data = bytes(row[0])
        if verify and sha256_hex(data) != digest:
            raise StoreCorruptError(f"blob {digest} does not match its hash")
        return data

    def exists(self, digest: str) -> bool:
        _check_hash(digest)
        return self.db.conn().execute("SELECT 1 FROM blobs WHERE sha256 = ?", (digest,)).fetchone() is not None

    def size(self, digest: str) -> int:
        row = self.db.conn().execute("SELECT size FROM blobs WHERE sha256 = ?", (digest,)).fetchone()
        if row is None:
            raise FileNotFoundError(digest)
        return int(row[0])

    def delete(self, digest: str) -> bool:
        cur = self.db.conn().execute("DELETE FROM blobs WHERE sha256 = ? RETURNING sha256", (digest,))
        return cur.fetchone() is not None

    def iter_digests(self) -> Iterator[str]:
        yield from (r[0] for r in self.db.conn().execute("SELECT sha256 FROM blobs").fetchall())

    def iter_temporaries(self) -> Iterator[Path]:
        return iter(())
