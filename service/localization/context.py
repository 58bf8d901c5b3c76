"""The per-call context of the localization driver: what one batch's stages read and write.

:class:`~service.localization.pipeline.Localizer` builds a :class:`BatchContext` at the start of each
``localize`` call and passes it down its stages; nothing of a batch is kept on the shared localizer, so calls on
one instance may overlap (threads).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ..geometry import Rigid3
from .camera import Camera
from .features.base import Features, Matches
from .pnp import AlignmentEstimate, Correspondences
from .triangulation import TriangulatedPoints
from .types import QueryBatch, ReferenceView

T = TypeVar("T")


class StageTimer:
    """Seconds per stage name (``t``), summed over the ``with timer(name):`` blocks of one call."""

    def __init__(self) -> None:
        self.t: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.t[name] = self.t.get(name, 0.0) + time.perf_counter() - t0


@dataclass
class BatchContext:
    """What one call of :meth:`~service.localization.pipeline.Localizer.localize` works on: built at its start,
    passed down its stages, dropped at its end (the localizer itself holds only its config and its long-lived
    stages, so calls may overlap).

    Attributes:
        batch: the N query frames (one device frame).
        references: the R posed references of the call (indices ``r`` of candidates and matches are into these).
        processed: indices of the processed frames (features, triangulation, matching), ascending.
        timer: seconds per stage.
        diag: the call's diagnostics (a retry pass writes its own, merged when it is kept).
        processed_feats: the processed frames' features, in ``processed`` order.
        qfeats: N frames' features (empty for a frame that is not processed), keypoints in image pixels.
        rfeats: R references' features (read on first use).
        kps: N (M_i, 2) float64 keypoints (image pixels).
        neighbours: per frame, the frames it is triangulated with.
        tris: per frame, its triangulated points (device frame of the batch).
        refined_pairs: neighbour pairs ``(a, b)`` whose relative rotation was refined from their matches.
        match_cache: re-ranking matches ``{(frame, r): Matches}`` for the matching stage to reuse.
        ref_matches: query-reference matches ``{(frame, r): Matches}`` computed so far (reused by a retry).
    """

    batch: QueryBatch
    references: list[ReferenceView]
    processed: list[int]
    timer: StageTimer = field(default_factory=StageTimer)
    diag: dict[str, Any] = field(default_factory=dict)
    processed_feats: list[Features] = field(default_factory=list)
    qfeats: list[Features] = field(default_factory=list)
    rfeats: Sequence[Features] = ()
    kps: list[np.ndarray] = field(default_factory=list)
    neighbours: list[list[int]] = field(default_factory=list)
    tris: list[TriangulatedPoints] = field(default_factory=list)
    refined_pairs: set[tuple[int, int]] = field(default_factory=set)
    match_cache: dict[tuple[int, int], Matches] = field(default_factory=dict)
    ref_matches: dict[tuple[int, int], Matches] = field(default_factory=dict)

    @property
    def n(self) -> int:
        """N, the frames of the batch."""
        return len(self.batch.frames)

    @property
    def processed_set(self) -> set[int]:
        """The processed frames, as a set (what the gates' reasons test membership in)."""
        return set(self.processed)

    @property
    def device_from_cams(self) -> list[Rigid3]:
        """N ``device_from_cam`` poses (VIO), in query order."""
        return [f.device_from_cam for f in self.batch.frames]

    @property
    def cameras(self) -> list[Camera]:
        """N frames' intrinsics, in query order."""
        return [f.camera for f in self.batch.frames]

    @property
    def ref_cam_from_worlds(self) -> list[Rigid3]:
        """R references' ``cam_from_world`` poses (reference world frame)."""
        return [r.cam_from_world for r in self.references]

    @property
    def ref_cameras(self) -> list[Camera]:
        """R references' intrinsics."""
        return [r.camera for r in self.references]

    def ref_id(self, r: int) -> str:
        """The id of reference index ``r``."""
        return self.references[r].ref_id

    def per_frame(self, values: Sequence[T], empty: Callable[[], T]) -> list[T]:
        """N values in query order from one per processed frame (in ``processed`` order); the frames that are not
        processed get ``empty()``."""
        out = [empty() for _ in range(self.n)]
        for k, i in enumerate(self.processed):
            out[i] = values[k]
        return out


@dataclass
class Support:
    """What one pass measured of each frame's own support: its N frames' correspondences, the frames' own
    estimates (rigid / paper) and, after a joint refinement, ``{frame: (inliers, reference indices)}``."""

    corrs: list[Correspondences]
    own: dict[int, AlignmentEstimate]
    joint: dict[int, tuple[int, list[int]]] | None
