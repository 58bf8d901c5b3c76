"""Errors of the reference cache. Every error carries a machine-readable ``code`` and, where it applies, the
``field`` (dotted path into the metadata, e.g. ``"position.lat"``) so the API can answer with a precise
4xx body.
"""

from __future__ import annotations

from typing import Any


class ReferenceCacheError(Exception):
    """Base class: ``code`` is a stable machine-readable string, ``str(err)`` is for humans."""

    code = "reference_cache_error"

    def to_dict(self) -> dict[str, Any]:
        return {"code": self.code, "message": str(self)}


class ReferenceValidationError(ReferenceCacheError, ValueError):
    """A reference (image or metadata) was refused.

    Attributes:
        field: dotted path of the offending field (``"image"`` for the image itself, ``""`` when global).
        message: what is wrong, precisely (value and allowed range).
        code: ``invalid_reference`` unless a subclass says otherwise.
    """

    code = "invalid_reference"

    def __init__(self, field: str, message: str, code: str | None = None) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.message = message
        if code is not None:
            self.code = code

    def to_dict(self) -> dict[str, Any]:
        return {"code": self.code, "field": self.field, "message": self.message}


class ImageRejectedError(ReferenceValidationError):
    """The image bytes are not acceptable (format, size, pixels, undecodable)."""

    code = "invalid_image"

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__("image", message, code)


class ReferenceNotFoundError(ReferenceCacheError, KeyError):
    code = "reference_not_found"

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else "reference not found"


class StoreCorruptError(ReferenceCacheError):
    """A stored file does not match its hash or a row references a missing file."""

    code = "store_corrupt"


class StorageFullError(ReferenceCacheError):
    """The filesystem or database ran out of space while writing. Nothing was stored: the transaction rolled
    back and no partial file was left behind. The API answers 507 ``insufficient-storage``."""

    code = "insufficient_storage"


class StoreUnavailableError(ReferenceCacheError):
    """The store's server (PostgreSQL) cannot be reached or dropped the connection; the next call reconnects.
    The API answers 503 with ``Retry-After``."""

    code = "store_unavailable"


class TransactionConflict(Exception):
    """A backend's transaction lost a deadlock or serialization race; the caller retries it whole (never reaches
    the API: :mod:`.relational` retries)."""
