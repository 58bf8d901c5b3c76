"""Retrieval: the K best reference images (candidates) for each query frame of a batch.

The paper retrieves with NetVLAD + AP-GeM; no such weights can be shipped, so marloc selects candidates from

1. a **position prior** (``PositionPrior``, reference world frame): the spatial filter comes first, so only
   the references whose camera centre lies within the search radius are scored at all;
2. a **global visual descriptor** aggregated from the local features we already extract (RootSIFT, XFeat,
   ALIKED): VLAD (residuals to a k-means vocabulary, intra-normalised, signed-power normalised, optional
   PCA-whitening) or a bag of words with tf-idf (:mod:`.vocabulary`, learned from the references' own
   descriptors by :meth:`Retriever.fit`; the reference cache stores it next to the per-reference global
   descriptors, ``ReferenceView.global_descriptor[retriever.key]``);
3. optionally **re-ranking** the top ``rerank_top`` by the number of local matches (the backend's own
   matcher), optionally verified by a fundamental-matrix RANSAC. The matches are handed back so that the
   pipeline does not compute them twice.

Scale. Global search is one matrix product of the stacked (R, D_g) reference descriptors with the (N, D_g)
query descriptors plus an ``argpartition``: O(R·D_g·N) flops and R·D_g·4 bytes of memory (the default 64-word
SIFT VLAD is 8192-D: 10^5 references take 3.3 GB and ~0.8 GFLOP per frame; use ``pca_dim`` to cut both for
large caches). The prior's spatial filter is an O(R) vectorised distance test on the stacked (R, 3) camera centres
and runs before any descriptor is touched. Nothing loops over references in Python except building the index
(once, at load).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from ..features.base import Features, Matches
from ..types import PositionPrior, ReferenceView
from .config import RetrievalConfig
from .index import ReferenceIndex
from .vocabulary import Vocabulary, fit_vocabulary

MatcherFn = Callable[[Features, Features], Matches]


@dataclass(frozen=True)
class Candidate:
    """One selected reference.

    Attributes:
        ref_id: the reference.
        score: the ranking score, higher is better: match count when re-ranked, else the global cosine
            similarity, else minus the distance to the prior (metres).
        similarity: global cosine similarity in [-1, 1], None when not computed.
        num_matches: (verified) local matches when re-ranked, else None.
        distance_m: camera-centre distance to the prior position, None without a prior.
    """

    ref_id: str
    score: float
    similarity: float | None = None
    num_matches: int | None = None
    distance_m: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"ref_id": self.ref_id, "score": round(float(self.score), 6),
                "similarity": None if self.similarity is None else round(float(self.similarity), 6),
                "num_matches": self.num_matches,
                "distance_m": None if self.distance_m is None else round(float(self.distance_m), 3)}


@dataclass
class Selection:
    """The candidates of one query frame (or of a whole batch), best first, and how they were chosen.

    Attributes:
        candidates: at most K candidates, best first.
        reason: how the pool was chosen, e.g. ``"prior(4 within 60 m)+global"``,
            ``"prior-fallback-nearest+global"``, ``"global+rerank"``.
        num_pool: references considered after the spatial filter.
        radius_m: the prior search radius used, None without a prior.
        matches: re-ranking matches (query features, reference features) by ref_id, for the pipeline to reuse.
        timings: seconds (``rerank`` for this frame).
    """

    candidates: list[Candidate]
    reason: str
    num_pool: int
    radius_m: float | None = None
    matches: dict[str, Matches] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def ref_ids(self) -> list[str]:
        return [c.ref_id for c in self.candidates]

    def pairs(self) -> list[tuple[str, float]]:
        """[(ref_id, score)], best first."""
        return [(c.ref_id, c.score) for c in self.candidates]

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible diagnostics (without the matches)."""
        return {"reason": self.reason, "num_pool": self.num_pool, "radius_m": self.radius_m,
                "candidates": [c.to_dict() for c in self.candidates],
                "timings": {k: round(v, 6) for k, v in self.timings.items()}}


class Retriever:
    """The retrieval of one reference set: its vocabulary, and the candidate references per query frame
    (see the module docstring); the pipeline's stage keeps one per reference set
    (:class:`~service.localization.retrieval.stage.RetrievalStage`).

    Typical use::

        ret = Retriever(RetrievalConfig())
        vocab = ret.fit(ref_features)                       # once per cache (store vocab.to_bytes())
        ref_global = ret.describe_references(ref_features)  # store under ret.key per reference
        index = ReferenceIndex.build(references, ref_global)
        selections = ret.select(query_feats, index, prior=batch.prior, matcher=backend.match)
    """

    def __init__(self, config: RetrievalConfig | None = None, vocabulary: Vocabulary | None = None) -> None:
        self.config = config or RetrievalConfig()
        self.vocabulary = vocabulary

    @property
    def key(self) -> str | None:
        """Key of the global descriptors this retriever produces (the vocabulary's), None before fit."""
        return None if self.vocabulary is None else self.vocabulary.key

    # -- vocabulary --------------------------------------------------------------------------------

    def fit(self, ref_features: Mapping[str, Features]) -> Vocabulary:
        """Learn the vocabulary (and the optional PCA-whitening) from reference features
        (:func:`~service.localization.retrieval.vocabulary.fit_vocabulary`); also sets it.

        Args:
            ref_features: {ref_id: Features} of one backend.

        Returns:
            The vocabulary (deterministic for the same features and ``seed``, whatever the mapping order).
        """
        self.vocabulary = fit_vocabulary(self.config, ref_features)
        return self.vocabulary

    def _vocab(self) -> Vocabulary:
        if self.vocabulary is None:
            raise RuntimeError("no vocabulary: call fit() or pass one to Retriever")
        return self.vocabulary

    def describe(self, features: Features) -> np.ndarray:
        """(D_g,) float32 L2-normalised global descriptor of one image's features."""
        return self._vocab().describe(features)

    def describe_references(self, ref_features: Mapping[str, Features]) -> dict[str, np.ndarray]:
        """{ref_id: (D_g,) descriptor} (what the cache stores under :attr:`key`)."""
        vocab = self._vocab()
        return {rid: vocab.describe(f) for rid, f in ref_features.items()}

    # -- selection ---------------------------------------------------------------------------------

    def select(
        self,
        query_feats: Sequence[Features],
        references: ReferenceIndex | Sequence[ReferenceView],
        ref_global: Mapping[str, np.ndarray] | None = None,
        prior: PositionPrior | None = None,
        matcher: MatcherFn | None = None,
        ref_features: Mapping[str, Features] | None = None,
        k: int | None = None,
    ) -> list[Selection]:
        """The K best references for each query frame (``k`` overrides ``config.k``).

        Args:
            query_feats: N frames' features (the vocabulary's backend).
            references: a prebuilt :class:`ReferenceIndex` (preferred: built once) or the reference views.
            ref_global: {ref_id: (D_g,)} descriptors when ``references`` are views (else
                ``view.global_descriptor[self.key]`` is used).
            prior: optional position prior in the reference world.
            matcher: ``backend.match``, required when ``config.rerank``.
            ref_features: reference features for re-ranking (else ``view.features[query backend key]``).

        Returns:
            N selections, each with at most ``k`` candidates, best first.
        """
        cfg = self.config
        index = references if isinstance(references, ReferenceIndex) else ReferenceIndex.build(
            references, ref_global, self.key)
        if cfg.rerank and matcher is None and len(index) and len(query_feats):
            raise ValueError("config.rerank needs a matcher (e.g. backend.match)")
        vocab = self.vocabulary
        k_keep = k if k is not None else cfg.k
        selections = self._rank(index, prior, len(query_feats),
                                None if vocab is None else (lambda: vocab.describe_many(query_feats)),
                                None if k is None else max(k, cfg.rerank_top if cfg.rerank else 0))
        n_keep = len(index) if cfg.method == "all" else k_keep
        for sel, qf in zip(selections, query_feats, strict=True):
            if cfg.rerank and sel.candidates:
                assert matcher is not None
                self._rerank(sel, qf, index, matcher, ref_features)
            sel.candidates = sel.candidates[:n_keep]
        return selections

    def _rank(self, index: ReferenceIndex, prior: PositionPrior | None, n_frames: int,
              describe: Callable[[], np.ndarray] | None, k: int | None = None) -> list[Selection]:
        """Shortlists (``k``, default ``config.k`` or ``rerank_top`` when re-ranking) of ``n_frames`` frames.

        ``describe`` returns the (n_frames, D_g) query descriptors; only called when visual ranking runs.
        """
        cfg = self.config
        if len(index) == 0 or n_frames == 0:
            return [Selection([], "no references", 0) for _ in range(n_frames)]
        n_short_cfg = k if k is not None else max(cfg.k, cfg.rerank_top if cfg.rerank else 0)
        # 1. the pool: spatial filter first
        pool = np.arange(len(index))
        dist: np.ndarray | None = None
        radius: float | None = None
        reason: str = cfg.method
        use_prior = prior is not None and cfg.method in ("prior", "prior+global")
        if use_prior:
            assert prior is not None
            r0 = float(prior.radius_m)
            radius = (r0 if np.isfinite(r0) and r0 > 0 else cfg.prior_radius_m) + cfg.prior_margin_m
            pool, dist = index.within(prior.world_position, radius)
            if len(pool) == 0:
                pool, dist = index.nearest(prior.world_position, n_short_cfg)
                reason = "prior-fallback-nearest"
            else:
                reason = f"prior({len(pool)} within {radius:g} m)"
        # 2. visual similarity on the pool: one (P, D_g) x (D_g, N) product
        visual = cfg.method != "prior" or not use_prior
        sim: np.ndarray | None = None
        if visual and index.descriptors is not None and describe is not None:
            q = describe()
            if index.descriptors.shape[1] != q.shape[1]:
                raise ValueError(f"reference descriptors are {index.descriptors.shape[1]}-D, "
                                 f"the query descriptors {q.shape[1]}-D (another vocabulary?)")
            # no filter: the stored matrix itself (fancy indexing would copy all R rows)
            g = index.descriptors if not use_prior else index.descriptors[pool]
            sim = g @ q.T  # (P, N)
            assert index.has_descriptor is not None
            sim[~index.has_descriptor[pool]] = -2.0  # references without a descriptor rank last
            reason += "+global" if use_prior else ""
        elif visual and not use_prior and cfg.method != "all":
            raise RuntimeError("global retrieval needs a fitted vocabulary and reference descriptors")
        elif visual and use_prior:
            reason += "+distance"  # no descriptors: nearest first
        if cfg.method == "all":
            reason = "all" + ("+global" if sim is not None else "")
        # 3. per-frame shortlists
        n_short = len(pool) if cfg.method == "all" else min(len(pool), n_short_cfg)
        out = []
        for f in range(n_frames):
            if sim is not None:
                order = _top(sim[:, f], n_short)
            elif dist is not None:
                order = np.argsort(dist, kind="stable")[:n_short]
            else:
                order = np.arange(n_short)
            cands = [
                Candidate(
                    index.ref_ids[pool[j]],
                    float(sim[j, f]) if sim is not None else (-float(dist[j]) if dist is not None else 0.0),
                    None if sim is None else float(sim[j, f]),
                    None,
                    None if dist is None else float(dist[j]),
                )
                for j in order
            ]
            out.append(Selection(cands, reason, len(pool), radius))
        return out

    def _rerank(self, sel: Selection, qf: Features, index: ReferenceIndex, matcher: MatcherFn,
                ref_features: Mapping[str, Features] | None) -> None:
        t0 = time.perf_counter()
        cfg = self.config
        head, tail = sel.candidates[: cfg.rerank_top], sel.candidates[cfg.rerank_top :]
        row = {rid: i for i, rid in enumerate(index.ref_ids)} if ref_features is None and index.views else {}
        scored = []
        for rank, c in enumerate(head):
            rf = ref_features.get(c.ref_id) if ref_features is not None else None
            if rf is None and index.views is not None and c.ref_id in row:
                rf = index.views[row[c.ref_id]].features.get(qf.backend)
            if rf is None:
                scored.append((-1, rank, c))
                continue
            m = matcher(qf, rf)
            sel.matches[c.ref_id] = m
            n = count_verified(qf, rf, m, cfg.rerank_verify_px) if cfg.rerank_verify else len(m)
            scored.append((n, rank, Candidate(c.ref_id, float(n), c.similarity, n, c.distance_m)))
        scored.sort(key=lambda s: (-s[0], s[1]))
        sel.candidates = [s[2] for s in scored] + tail
        sel.reason += "+rerank"
        sel.timings["rerank"] = time.perf_counter() - t0

    def select_batch(
        self,
        query_feats: Sequence[Features],
        references: ReferenceIndex | Sequence[ReferenceView],
        ref_global: Mapping[str, np.ndarray] | None = None,
        prior: PositionPrior | None = None,
        matcher: MatcherFn | None = None,
        ref_features: Mapping[str, Features] | None = None,
        mode: Literal["union", "mean"] = "union",
        k: int | None = None,
    ) -> Selection:
        """Candidates for the whole batch (its frames see the same place).

        ``"union"``: the union of the per-frame selections (re-ranked when configured), ordered by how many
        frames chose a reference, then its best score; all of them are returned unless ``k`` caps it (the
        re-ranking matches stay in the per-frame selections of :meth:`select`). ``"mean"``: one ranking by the
        frames' mean similarity (no re-ranking), the ``k`` (default ``config.k``) best.
        Candidate scores are the best per-frame score ("union") or the mean similarity ("mean").
        """
        index = references if isinstance(references, ReferenceIndex) else ReferenceIndex.build(
            references, ref_global, self.key)
        if mode == "union":
            per_frame = self.select(query_feats, index, None, prior, matcher, ref_features)
            votes: dict[str, list[Candidate]] = {}
            matches: dict[str, Matches] = {}
            for s in per_frame:
                for c in s.candidates:
                    votes.setdefault(c.ref_id, []).append(c)
            ranked = sorted(votes.items(), key=lambda kv: (-len(kv[1]), -max(c.score for c in kv[1])))
            cands = [max(cs, key=lambda c: c.score) for _, cs in ranked][: k or None]
            reason = (per_frame[0].reason if per_frame else "") + f"+union({len(per_frame)} frames)"
            return Selection(cands, reason, per_frame[0].num_pool if per_frame else 0,
                             per_frame[0].radius_m if per_frame else None, matches)
        if mode != "mean":
            raise ValueError(f"unknown batch mode {mode!r}")
        vocab = self._vocab()
        q = vocab.describe_many(query_feats).mean(axis=0, keepdims=True)  # mean of unit vectors = mean cosine
        sel = self._rank(index, prior, 1, lambda: q, k or self.config.k)[0]
        sel.reason += f"+mean({len(query_feats)} frames)"
        return sel


def _top(scores: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` largest of (P,) ``scores``, largest first (ties by index), O(P + n log n)."""
    if n <= 0:
        return np.zeros(0, np.int64)
    if n < len(scores):
        part = np.argpartition(-scores, n - 1)[:n]
    else:
        part = np.arange(len(scores))
    return part[np.lexsort((part, -scores[part]))]


def count_verified(f0: Features, f1: Features, matches: Matches, px: float = 3.0) -> int:
    """Matches consistent with a fundamental matrix found by RANSAC (0 with fewer than 8 matches)."""
    if len(matches) < 8:
        return 0
    p0 = f0.keypoints[matches.indices[:, 0]].astype(np.float64)
    p1 = f1.keypoints[matches.indices[:, 1]].astype(np.float64)
    _, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, px, 0.999, 2000)
    return 0 if mask is None else int(mask.sum())
