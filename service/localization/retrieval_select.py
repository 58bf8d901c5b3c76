"""The pipeline's candidate-selection stage: the K best references per query frame.

A thin stage around :class:`service.localization.retrieval.CandidateSelector`: with a position prior the
spatial filter comes first; then a global visual similarity (VLAD / BoW over the backend's own local
descriptors, vocabulary learned from the references); then optional re-ranking by verified match counts, whose
matches are handed back so the matching stage does not compute them twice.

The vocabulary and the reference global descriptors are built once per reference set (keyed by the reference
ids and the feature backend) and kept warm; a service can also pass references whose
``global_descriptor[selector.key]`` is already filled (the reference cache stores them).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np

from .features.base import FeatureBackend, Features, Matches
from .retrieval import CandidateSelector, ReferenceIndex, RetrievalConfig, Vocabulary
from .types import PositionPrior, ReferenceView

CandidateConfig = RetrievalConfig


class CandidateStage:
    """Holds fitted vocabularies / indices per reference set (LRU of a few), selects candidates per batch."""

    def __init__(self, config: RetrievalConfig, backend: FeatureBackend, max_cached: int = 4) -> None:
        self.config = config
        self.backend = backend
        self.max_cached = max_cached
        self._cache: dict[str, tuple[CandidateSelector, ReferenceIndex]] = {}

    def _set_key(self, references: Sequence[ReferenceView], ref_feats: Sequence[Features]) -> str:
        """Identity of a reference set: ids, poses (the world frame may differ between callers) and features."""
        h = hashlib.sha256(self.backend.key.encode())
        for r, f in zip(references, ref_feats, strict=True):
            h.update(r.ref_id.encode() + b"\0")
            h.update(np.round(r.cam_from_world.matrix(), 9).tobytes())
            h.update(np.int64(len(f)).tobytes() + np.ascontiguousarray(f.keypoints[:16]).tobytes())
        return h.hexdigest()[:16]

    def prepare(
        self, references: Sequence[ReferenceView], ref_feats: Sequence[Features], vocabulary: Vocabulary | None = None
    ) -> tuple[CandidateSelector, ReferenceIndex]:
        """Fit (or reuse) the vocabulary and the stacked index for this reference set."""
        key = self._set_key(references, ref_feats)
        if key in self._cache:
            return self._cache[key]
        feats = {r.ref_id: f for r, f in zip(references, ref_feats, strict=True)}
        selector = CandidateSelector(self.config, vocabulary)
        if self.config.method != "prior" or len(references) > self.config.k:
            if selector.vocabulary is None:
                # Fit on keys that are positions in the caller's order, not the ids: the vocabulary (k-means
                # sampling) must not depend on how a caller names its references (scene names vs cache ids).
                selector.fit({f"{i:09d}": f for i, f in enumerate(ref_feats)})
            glob = {}
            for r in references:
                g = r.global_descriptor.get(selector.key) if selector.key else None
                glob[r.ref_id] = g if g is not None else selector.describe(feats[r.ref_id])
            index = ReferenceIndex.build(references, glob, selector.key)
        else:
            index = ReferenceIndex.build(references)
        if len(self._cache) >= self.max_cached:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = (selector, index)
        return selector, index

    def select(
        self,
        query_feats: Sequence[Features],
        references: Sequence[ReferenceView],
        ref_feats: Sequence[Features],
        prior: PositionPrior | None,
    ) -> tuple[list[list[int]], dict[tuple[int, int], Matches], list[dict]]:
        """Per query frame, indices into ``references`` of its candidates, best first.

        Returns:
            candidates per frame, re-ranking matches {(frame, ref index): Matches} for reuse, and per-frame
            diagnostics (how the candidates were chosen, scores).
        """
        if not references:
            return [[] for _ in query_feats], {}, [{"reason": "no references"} for _ in query_feats]
        selector, index = self.prepare(references, ref_feats)
        pos = {r.ref_id: i for i, r in enumerate(references)}
        feats_by_id = {r.ref_id: f for r, f in zip(references, ref_feats, strict=True)}
        selections = selector.select(
            query_feats, index, prior=prior, matcher=self.backend.match, ref_features=feats_by_id
        )
        cands: list[list[int]] = []
        cache: dict[tuple[int, int], Matches] = {}
        diags: list[dict] = []
        for i, sel in enumerate(selections):
            cands.append([pos[c.ref_id] for c in sel.candidates])
            for rid, m in sel.matches.items():
                cache[(i, pos[rid])] = m
            diags.append(sel.to_dict())
        return cands, cache, diags
