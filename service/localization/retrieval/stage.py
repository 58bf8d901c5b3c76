"""The pipeline's retrieval stage: the K best references (candidates) per query frame.

A thin stage around :class:`service.localization.retrieval.retriever.Retriever`: with a position prior the
spatial filter comes first; then a global visual similarity (VLAD / BoW over the backend's own local
descriptors, vocabulary learned from the references); then optional re-ranking by verified match counts, whose
matches are handed back so the matching stage does not compute them twice.

The vocabulary and the reference global descriptors are built once per reference set (keyed by the feature
backend, the reference ids and their poses, never by their features) and kept warm; a service can also pass
references whose ``global_descriptor[retriever.key]`` is already filled (the reference cache stores them).

Reference features may be handed over lazily (:class:`LazyFeatures`, what the pipeline passes): building the
index of a new set reads every reference's features once (vocabulary fit, descriptors of the references without a
stored one); a batch on a set whose index is warm reads none (re-ranking: only the shortlisted ones), so the
matching stage reads only its candidates'.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import overload

import numpy as np

from ..features.base import FeatureBackend, Features, Matches
from ..types import PositionPrior, ReferenceView
from .config import RetrievalConfig
from .index import ReferenceIndex
from .retriever import Retriever
from .vocabulary import Vocabulary


class LazyFeatures(Sequence[Features]):
    """The features of a reference set, in the references' order, each read on first access and kept.

    Args:
        references: the R references.
        load: one reference's features (``Localizer.reference_features``: the view's own, else
            ``view.load_features``, else extracted from its image).

    Thread-safe: a reference is loaded once even when several threads (the pipeline's matching pool) ask for it
    together. :attr:`loaded` lists the indices read so far.
    """

    def __init__(self, references: Sequence[ReferenceView], load: Callable[[ReferenceView], Features]) -> None:
        self.references = references
        self._load = load
        self._items: list[Features | None] = [None] * len(references)
        self._locks: dict[int, threading.Lock] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    @overload
    def __getitem__(self, i: int) -> Features: ...

    @overload
    def __getitem__(self, i: slice) -> list[Features]: ...

    def __getitem__(self, i: int | slice) -> Features | list[Features]:
        if isinstance(i, slice):
            return [self[j] for j in range(len(self))[i]]
        i = range(len(self))[i]  # IndexError out of range, negative indices as for a list
        f = self._items[i]
        if f is not None:
            return f
        with self._lock:
            lock = self._locks.setdefault(i, threading.Lock())
        with lock:
            f = self._items[i]
            if f is None:
                f = self._items[i] = self._load(self.references[i])
        return f

    @property
    def loaded(self) -> list[int]:
        """Indices of the references whose features were read."""
        return [i for i, f in enumerate(self._items) if f is not None]


class FeaturesById(Mapping[str, Features]):
    """``{ref_id: features}`` view of per-reference features in the references' order; a lazy ``ref_feats``
    (:class:`LazyFeatures`) is only read for the ids looked up."""

    def __init__(self, references: Sequence[ReferenceView], ref_feats: Sequence[Features]) -> None:
        if len(references) != len(ref_feats):
            raise ValueError(f"{len(references)} references but {len(ref_feats)} feature sets")
        self._pos = {r.ref_id: i for i, r in enumerate(references)}
        self._feats = ref_feats

    def __getitem__(self, ref_id: str) -> Features:
        return self._feats[self._pos[ref_id]]

    def __iter__(self) -> Iterator[str]:
        return iter(self._pos)

    def __len__(self) -> int:
        return len(self._pos)


class RetrievalStage:
    """Holds a fitted :class:`Retriever` and its index per reference set (LRU of a few), selects candidates per
    batch. Thread-safe: calls that overlap build a set's index once."""

    def __init__(self, config: RetrievalConfig, backend: FeatureBackend, max_cached: int = 4) -> None:
        self.config = config
        self.backend = backend
        self.max_cached = max_cached
        self._cache: dict[str, tuple[Retriever, ReferenceIndex]] = {}
        self._lock = threading.Lock()

    @staticmethod
    def lazy_features(
        references: Sequence[ReferenceView], load: Callable[[ReferenceView], Features]
    ) -> LazyFeatures:
        """``ref_feats`` for :meth:`prepare` / :meth:`select` that reads each reference's features only when
        used (see :class:`LazyFeatures`)."""
        return LazyFeatures(references, load)

    def _set_key(self, references: Sequence[ReferenceView]) -> str:
        """Identity of a reference set: the backend, the ids and the poses (the world frame may differ between
        callers); not the features (reading them would defeat lazy loading).

        A reference whose image changes must therefore get a new ``ref_id`` (the service versions its ids with
        the record's ``updated_at``; a scene's image names name fixed images).
        """
        h = hashlib.sha256(self.backend.key.encode())
        for r in references:
            h.update(r.ref_id.encode() + b"\0")
            h.update(np.round(r.cam_from_world.matrix(), 9).tobytes())
        return h.hexdigest()[:16]

    def prepare(
        self, references: Sequence[ReferenceView], ref_feats: Sequence[Features], vocabulary: Vocabulary | None = None
    ) -> tuple[Retriever, ReferenceIndex]:
        """Fit (or reuse) the vocabulary and the stacked index for this reference set.

        ``ref_feats`` (R feature sets in the references' order, e.g. :class:`LazyFeatures`) are only read when the
        index of this set is built: every one to fit the vocabulary (unless ``vocabulary`` is given), and those of
        the references without ``global_descriptor[retriever.key]`` to describe them.
        """
        with self._lock:  # one build per set however many calls ask at once
            return self._prepare(references, ref_feats, vocabulary)

    def _prepare(
        self, references: Sequence[ReferenceView], ref_feats: Sequence[Features], vocabulary: Vocabulary | None
    ) -> tuple[Retriever, ReferenceIndex]:
        key = self._set_key(references)
        if key in self._cache:
            return self._cache[key]
        if len(ref_feats) != len(references):
            raise ValueError(f"{len(references)} references but {len(ref_feats)} feature sets")
        retriever = Retriever(self.config, vocabulary)
        if self.config.method != "prior" or len(references) > self.config.k:
            if retriever.vocabulary is None:
                # Fit on keys that are positions in the caller's order, not the ids: the vocabulary (k-means
                # sampling) must not depend on how a caller names its references (scene names vs cache ids).
                retriever.fit({f"{i:09d}": ref_feats[i] for i in range(len(references))})
            glob = {}
            for i, r in enumerate(references):
                g = r.global_descriptor.get(retriever.key) if retriever.key else None
                glob[r.ref_id] = g if g is not None else retriever.describe(ref_feats[i])
            index = ReferenceIndex.build(references, glob, retriever.key)
        else:
            index = ReferenceIndex.build(references)
        # The stage reads features through ``ref_feats`` (select passes them for re-ranking): the index keeps no
        # views, so a cached set does not pin the first batch's views and every feature loaded on them.
        index.views = None
        if len(self._cache) >= self.max_cached:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = (retriever, index)
        return retriever, index

    def select(
        self,
        query_feats: Sequence[Features],
        references: Sequence[ReferenceView],
        ref_feats: Sequence[Features],
        prior: PositionPrior | None,
        k: int | None = None,
    ) -> tuple[list[list[int]], dict[tuple[int, int], Matches], list[dict]]:
        """Per query frame, indices into ``references`` of its candidates, best first (``k`` of them: default
        ``config.k``).

        ``ref_feats``: R feature sets in the references' order (:class:`LazyFeatures`: read only to build the index
        of a new set, see :meth:`prepare`, and for the re-ranked shortlist).

        Returns:
            candidates per frame, re-ranking matches {(frame, ref index): Matches} for reuse, and per-frame
            diagnostics (how the candidates were chosen, scores).
        """
        if not references:
            return [[] for _ in query_feats], {}, [{"reason": "no references"} for _ in query_feats]
        retriever, index = self.prepare(references, ref_feats)
        pos = {r.ref_id: i for i, r in enumerate(references)}
        feats_by_id = FeaturesById(references, ref_feats)
        selections = retriever.select(
            query_feats, index, prior=prior, matcher=self.backend.match, ref_features=feats_by_id, k=k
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
