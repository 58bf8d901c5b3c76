"""Content-addressed files: ``objects/<2 hex>/<sha256>``; written to ``tmp/`` first, then renamed into place.

A file under ``objects/`` is therefore always complete and named by the sha256 of its bytes. Whether it is
*referenced* is the metadata store's business: the store only ever serves files that a committed row names,
and garbage-collects the rest (see :meth:`reference_cache.store.ReferenceStore.gc`).
"""

from __future__ import annotations

import abc
import hashlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path

from .errors import StoreCorruptError


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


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
    """Immutable content-addressed blobs (images, serialised features). Implementations: local files (here),
    object storage later."""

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
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.tmp / f"{digest}.{uuid.uuid4().hex}.part"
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

    def stray_paths(self) -> list[Path]:
        """Files under ``objects/`` that are not named like a blob (should never exist)."""
        out = []
        for sub in self.objects.iterdir():
            if not sub.is_dir():
                out.append(sub)
                continue
            out += [f for f in sub.iterdir() if not (len(f.name) == 64 and f.name[:2] == sub.name)]
        return out
