"""A byte-bounded, thread-safe LRU of reference features kept warm in a worker process.

The store keeps features on disk (computed once at ingest); a worker that answers many batches near the same
place would otherwise read and decode the same blobs on every request. Entries are keyed by the record id, the
record's version (``updated_at``: a re-ingested image or pose gets a new one) and the feature backend key, so a
stale or foreign entry can never be served.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

from service.localization.features.base import Features


def features_nbytes(f: Features) -> int:
    """Approximate resident size of a feature set (bytes)."""
    n = f.keypoints.nbytes + f.descriptors.nbytes + f.scores.nbytes
    return n + sum(a.nbytes for a in f.extra.values())


class FeatureLRU:
    """Least-recently-used features, bounded by total bytes.

    Args:
        max_bytes: capacity; 0 disables the cache (``get`` always misses, ``put`` keeps nothing).
    """

    def __init__(self, max_bytes: int = 256 * 2**20) -> None:
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple[str, float, str], tuple[Features, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def get(self, ref_id: str, version: float, backend_key: str) -> Features | None:
        key = (ref_id, float(version), backend_key)
        with self._lock:
            item = self._items.get(key)
            if item is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return item[0]

    def put(self, ref_id: str, version: float, backend_key: str, feats: Features) -> None:
        size = features_nbytes(feats)
        if self.max_bytes == 0 or size > self.max_bytes:
            return
        key = (ref_id, float(version), backend_key)
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old[1]
            self._items[key] = (feats, size)
            self._bytes += size
            while self._bytes > self.max_bytes and self._items:
                _, (_, s) = self._items.popitem(last=False)
                self._bytes -= s

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"entries": len(self._items), "bytes": self._bytes, "hits": self.hits, "misses": self.misses}
