"""The references of one set stacked for vectorised search: camera centres and global descriptors."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..types import ReferenceView


@dataclass
class ReferenceIndex:
    """References stacked for vectorised search (build once per cache state, reuse for every batch).

    Attributes:
        ref_ids: R reference ids, row order of the arrays.
        centres: (R, 3) float64 camera centres in the reference world.
        descriptors: (R, D_g) float32 global descriptors (zero rows where missing), or None.
        has_descriptor: (R,) bool, rows with a real descriptor.
        views: the R reference views (for their cached features when re-ranking), or None.
    """

    ref_ids: list[str]
    centres: np.ndarray
    descriptors: np.ndarray | None = None
    has_descriptor: np.ndarray | None = None
    views: list[ReferenceView] | None = None

    def __len__(self) -> int:
        return len(self.ref_ids)

    @staticmethod
    def build(
        references: Sequence[ReferenceView],
        ref_global: Mapping[str, np.ndarray] | None = None,
        key: str | None = None,
    ) -> ReferenceIndex:
        """Stack references; descriptors come from ``ref_global`` or else ``view.global_descriptor[key]``."""
        ids = [r.ref_id for r in references]
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate ref_id in references")
        centres = np.array([r.cam_from_world.inverse().t for r in references], np.float64).reshape(-1, 3)
        rows: list[np.ndarray | None] = []
        for r in references:
            g = ref_global.get(r.ref_id) if ref_global is not None else None
            if g is None and key is not None:
                g = r.global_descriptor.get(key)
            rows.append(g)
        dims = {np.asarray(g).shape[-1] for g in rows if g is not None}
        if len(dims) > 1:
            raise ValueError(f"global descriptors of different dimensions: {sorted(dims)}")
        desc = has = None
        if dims:
            d = dims.pop()
            desc = np.zeros((len(references), d), np.float32)
            has = np.zeros(len(references), bool)
            for i, g in enumerate(rows):
                if g is not None:
                    desc[i] = np.asarray(g, np.float32).reshape(d)
                    has[i] = True
        return ReferenceIndex(ids, centres, desc, has, list(references))

    def within(self, position: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Rows with camera centre within ``radius_m`` of (3,) ``position``: (M,) indices, (M,) distances."""
        dist = np.linalg.norm(self.centres - np.asarray(position, np.float64).reshape(1, 3), axis=1)
        idx = np.flatnonzero(dist <= radius_m)
        return idx, dist[idx]

    def nearest(self, position: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``n`` rows nearest to (3,) ``position``, nearest first: (n,) indices, (n,) distances."""
        dist = np.linalg.norm(self.centres - np.asarray(position, np.float64).reshape(1, 3), axis=1)
        n = min(n, len(dist))
        idx = np.argpartition(dist, n - 1)[:n] if 0 < n < len(dist) else np.arange(len(dist))
        idx = idx[np.argsort(dist[idx], kind="stable")]
        return idx, dist[idx]
