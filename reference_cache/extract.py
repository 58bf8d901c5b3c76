"""Feature extraction for references: which backends (:func:`resolve_backends`, named ones built once), the
features of a new image (:func:`features_for`, reusing what is stored for the same image) and of a stored record
(:func:`ensure_features`, extracted and persisted when missing)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable, Sequence

import numpy as np

from service.localization.features.base import FeatureBackend, Features
from service.localization.features.registry import get_backend

from .errors import ReferenceCacheError
from .images import ImageLimits, decode_image
from .records import (
    ReferenceRecord,
    sha256_hex,
)
from .store import ReferenceStore

log = logging.getLogger("marloc.reference_cache.ingest")

DEFAULT_BACKENDS: tuple[str, ...] = ("sift",)
BackendLike = FeatureBackend | str

_backend_cache: dict[str, FeatureBackend] = {}
_backend_lock = threading.Lock()


def resolve_backends(backends: Iterable[BackendLike] | None) -> list[FeatureBackend]:
    """Feature backends from instances or registry names (named ones are built once and reused)."""
    out = []
    for b in DEFAULT_BACKENDS if backends is None else backends:
        if isinstance(b, FeatureBackend):
            out.append(b)
            continue
        with _backend_lock:
            if b not in _backend_cache:
                _backend_cache[b] = get_backend(b)
            out.append(_backend_cache[b])
    return out


def features_for(
    store: ReferenceStore | None,
    source: str,
    source_id: str,
    image_bytes: bytes,
    image: np.ndarray | None,
    backends: Sequence[FeatureBackend],
    limits: ImageLimits | None,
) -> dict[str, Features]:
    """Features of every backend, reusing the ones stored for the same source id and the same image bytes."""
    out: dict[str, Features] = {}
    existing = store.get_by_source(source, source_id) if store is not None else None
    if existing is not None and existing.image_sha256 == sha256_hex(image_bytes):
        for b in backends:
            if b.key in existing.features:
                try:
                    f = store.load_features(existing, b.key)  # type: ignore[union-attr]
                except ReferenceCacheError:
                    f = None
                if f is not None:
                    out[b.key] = f
    for b in backends:
        if b.key not in out:
            if image is None:
                image = decode_image(image_bytes, limits)
            t0 = time.monotonic()
            out[b.key] = b.extract(image)
            log.debug(
                "extracted features",
                extra={
                    "event": "cache.extract",
                    "backend": b.key,
                    "source_id": source_id,
                    "keypoints": len(out[b.key]),
                    "seconds": round(time.monotonic() - t0, 3),
                },
            )
    return out


def ensure_features(store: ReferenceStore, record: ReferenceRecord, backend: BackendLike) -> Features:
    """Features of ``record`` for exactly ``backend.key``: loaded when stored, else extracted and persisted.

    A backend whose model changed has a new key, so this re-extracts instead of mixing models.
    Raises :class:`ReferenceNotFoundError` when the reference was deleted meanwhile.
    """
    b = resolve_backends([backend])[0]
    if b.key in record.features:
        f = store.load_features(record, b.key)
        if f is not None:
            return f
    f = b.extract(store.load_image(record))
    store.put_features(record.id, f, image_sha256=record.image_sha256)
    log.info(
        "features computed", extra={"event": "cache.ensure_features", "ref_id": record.id, "backend": b.key}
    )
    return f
