"""Candidate selection: the K best reference images for each query frame of a batch.

The paper retrieves with NetVLAD + AP-GeM; no such weights can be shipped, so marloc selects candidates from

1. a **position prior** (``PositionPrior``, reference world frame): the spatial filter comes first, so only
   the references whose camera centre lies within the search radius are scored at all;
2. a **global visual descriptor** aggregated from the local features we already extract (RootSIFT, XFeat,
   ALIKED): VLAD (residuals to a k-means vocabulary, intra-normalised, signed-power normalised, optional
   PCA-whitening) or a bag of words with tf-idf. The vocabulary is learned from the references' own
   descriptors (:meth:`CandidateSelector.fit`), is deterministic for a seed, and serialises to bytes so the
   reference cache can store it next to the per-reference global descriptors
   (``ReferenceView.global_descriptor[selector.key]``);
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

import hashlib
import io
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
import scipy.sparse as sp
from pydantic import Field

from ..config import StageConfig
from ..features.base import Features, Matches
from ..types import PositionPrior, ReferenceView

Method = Literal["prior", "global", "prior+global", "all"]
DescriptorKind = Literal["vlad", "bow"]
MatcherFn = Callable[[Features, Features], Matches]

VOCAB_FORMAT = "marloc-vocabulary/1"
DEFAULT_VOCAB_SIZE = {"vlad": 64, "bow": 1024}


class RetrievalConfig(StageConfig):
    """Candidate selection.

    Attributes:
        method: ``"prior"``: references within the prior's radius, nearest first (visual ranking only
            without a prior); ``"global"``: visual similarity over all references, the prior is ignored;
            ``"prior+global"``: spatial filter by the prior when there is one, then visual similarity;
            ``"all"``: every reference is a candidate (tiny caches), ordered by similarity when possible.
        k: candidates per query frame (the pipeline pools the candidates of all frames of a batch).
        descriptor: ``"vlad"`` or ``"bow"`` (tf-idf bag of words).
        vocab_size: k-means words; None = 64 for VLAD (8192-D for 128-D descriptors, 4096-D for XFeat: use
            ``pca_dim`` for caches of ~10^5 references), 1024 for BoW (1024-D). An upper bound: references
            with fewer than 2 descriptors per word get ``n_descriptors // 2`` words (the vocabulary's
            ``num_words`` and ``key`` say what was learned).
        max_train_descriptors: k-means trains on at most this many reference descriptors (sampled evenly per
            reference, seeded), which bounds :meth:`CandidateSelector.fit` whatever the number of references.
        kmeans_iters: Lloyd iterations (stops earlier when assignments settle).
        power: signed power normalisation exponent of VLAD components / BoW term frequencies (0.5 = signed
            square root, 1 = off); it damps bursty repeated structures.
        intra_norm: VLAD: L2-normalise each word's residual block before the global L2 norm.
        bow_assign: BoW: number of nearest words each descriptor votes for (1 = hard assignment).
        pca_dim: PCA-whitening of the global descriptor to this many dimensions, learned on the references at
            :meth:`CandidateSelector.fit` (0 = off; needs more references than dimensions to be meaningful).
        whiten_reg: whitening divides by sqrt(eigenvalue + whiten_reg * mean eigenvalue).
        rerank: re-rank the ``rerank_top`` visually best references by the number of local matches (needs a
            matcher in :meth:`CandidateSelector.select`).
        rerank_top: how many of the visual shortlist to re-rank (when below ``k``, the candidates after the
            first ``rerank_top`` keep their visual order).
        rerank_verify: count fundamental-matrix RANSAC inliers instead of raw matches.
        rerank_verify_px: RANSAC threshold (pixels).
        prior_radius_m: search radius when the prior carries no usable radius (radius_m <= 0 or not finite).
        prior_margin_m: added to the prior's radius: a reference camera this far beyond the query's possible
            position can still see the same place.
        seed: k-means sampling / initialisation seed.
    """

    method: Method = "prior+global"
    k: int = Field(3, ge=1)
    descriptor: DescriptorKind = "vlad"
    vocab_size: int | None = Field(None, ge=2)
    max_train_descriptors: int = Field(10_000, ge=16)
    kmeans_iters: int = Field(10, ge=1)
    power: float = Field(0.5, gt=0.0, le=1.0)
    intra_norm: bool = True
    bow_assign: int = Field(1, ge=1, le=8)
    pca_dim: int = Field(0, ge=0)
    whiten_reg: float = Field(0.1, ge=0.0)
    rerank: bool = False
    rerank_top: int = Field(5, ge=1)
    rerank_verify: bool = True
    rerank_verify_px: float = Field(3.0, gt=0.0)
    prior_radius_m: float = Field(50.0, gt=0.0)
    prior_margin_m: float = Field(10.0, ge=0.0)
    seed: int = 0

    @property
    def num_words(self) -> int:
        """The vocabulary size in force (``vocab_size`` or the descriptor's default)."""
        return int(self.vocab_size or DEFAULT_VOCAB_SIZE[self.descriptor])


# ----------------------------------------------------------------------------------------
# k-means


def kmeans(x: np.ndarray, k: int, iters: int = 15, seed: int = 0) -> np.ndarray:
    """Deterministic k-means (k-means++ seeding on a subsample, then Lloyd iterations).

    Args:
        x: (N, D) float32 samples, N >= k.
        k: number of centroids.
        iters: maximum Lloyd iterations.
        seed: RNG seed (same inputs + seed -> same centroids).

    Returns:
        (k, D) float32 centroids.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    n = len(x)
    if n < k:
        raise ValueError(f"k-means needs at least k={k} samples, got {n}")
    rng = np.random.default_rng(seed)
    # k-means++ seeding on a subsample (cost O(k * S * D) with S <= 4k, independent of N).
    sub = x[rng.choice(n, size=4 * k, replace=False)] if n > 4 * k else x
    sub_sq = np.einsum("ij,ij->i", sub, sub)
    centres = np.empty((k, x.shape[1]), np.float32)
    centres[0] = sub[rng.integers(len(sub))]
    d2 = np.maximum(sub_sq - 2.0 * (sub @ centres[0]) + centres[0] @ centres[0], 0.0)
    for j in range(1, k):
        cum = np.cumsum(d2, dtype=np.float64)
        if cum[-1] > 0:  # sample proportionally to the squared distance to the nearest chosen centre
            i = min(int(np.searchsorted(cum, rng.random() * cum[-1], side="right")), len(sub) - 1)
        else:
            i = int(rng.integers(len(sub)))
        centres[j] = sub[i]
        np.minimum(d2, np.maximum(sub_sq - 2.0 * (sub @ centres[j]) + centres[j] @ centres[j], 0.0), out=d2)
    x_sq = np.einsum("ij,ij->i", x, x)
    assign = np.full(n, -1, np.int64)
    rows = np.arange(n)
    for _ in range(iters):
        dist = (x @ centres.T) * -2.0 + np.einsum("ij,ij->i", centres, centres)[None, :]
        new_assign = np.argmin(dist, axis=1)
        if np.array_equal(new_assign, assign):
            break
        assign = new_assign
        onehot = sp.csr_matrix((np.ones(n, np.float32), (assign, rows)), shape=(k, n))
        counts = np.bincount(assign, minlength=k).astype(np.float32)
        sums = np.asarray(onehot @ x, dtype=np.float32)
        empty = counts == 0
        centres[~empty] = sums[~empty] / counts[~empty, None]
        if empty.any():  # re-seed empty clusters with the worst-fitted samples
            err = dist[rows, assign] + x_sq
            worst = np.argsort(-err, kind="stable")[: int(empty.sum())]
            centres[empty] = x[worst]
    return centres


def _nearest_words(desc: np.ndarray, centres: np.ndarray, centres_sq: np.ndarray, n: int = 1) -> np.ndarray:
    """(N, n) indices of the ``n`` nearest centroids (squared L2) of (N, D) descriptors, nearest first."""
    dist = centres_sq[None, :] - 2.0 * (desc @ centres.T)
    if n == 1:
        return np.argmin(dist, axis=1)[:, None]
    part = np.argpartition(dist, n - 1, axis=1)[:, :n]
    order = np.argsort(np.take_along_axis(dist, part, axis=1), axis=1, kind="stable")
    return np.take_along_axis(part, order, axis=1)


def _l2n(v: np.ndarray, axis: int = -1) -> np.ndarray:
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.where(n > 1e-12, n, 1.0)


# ----------------------------------------------------------------------------------------
# Vocabulary


@dataclass
class Vocabulary:
    """A learned global-descriptor model: k-means words + everything :meth:`describe` needs.

    Attributes:
        kind: ``"vlad"`` or ``"bow"``.
        centroids: (C, D) float32 words.
        backend: ``Features.backend`` key of the local features it was learned on (others are refused).
        idf: (C,) float32 inverse document frequencies (BoW; ones for VLAD).
        power: signed power normalisation exponent.
        intra_norm: VLAD intra-normalisation.
        bow_assign: words per descriptor (BoW).
        pca_mean: (D_raw,) float32 mean of the raw reference descriptors, or None (no PCA).
        pca_proj: (D_raw, P) float32 whitening projection, or None.
    """

    kind: DescriptorKind
    centroids: np.ndarray
    backend: str
    idf: np.ndarray
    power: float = 0.5
    intra_norm: bool = True
    bow_assign: int = 1
    pca_mean: np.ndarray | None = None
    pca_proj: np.ndarray | None = None
    _key: str | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.centroids = np.ascontiguousarray(self.centroids, np.float32)
        self.idf = np.asarray(self.idf, np.float32).reshape(len(self.centroids))
        self._centres_sq = np.einsum("ij,ij->i", self.centroids, self.centroids)

    @property
    def num_words(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def raw_dim(self) -> int:
        """Dimension before PCA: C·D for VLAD, C for BoW."""
        c, d = self.centroids.shape
        return c * d if self.kind == "vlad" else c

    @property
    def dim(self) -> int:
        """D_g, the dimension of :meth:`describe`'s output."""
        return int(self.pca_proj.shape[1]) if self.pca_proj is not None else self.raw_dim

    @property
    def key(self) -> str:
        """Content hash naming the descriptors it produces, e.g. ``"vlad32@1a2b3c4d5e6f"`` (cache key)."""
        if self._key is None:
            self._key = f"{self.kind}{self.num_words}@{hashlib.sha256(self.to_bytes()).hexdigest()[:12]}"
        return self._key

    def describe_raw(self, descriptors: np.ndarray) -> np.ndarray:
        """(raw_dim,) float32 unit (or zero) descriptor of (N, D) local descriptors, before PCA."""
        desc = np.ascontiguousarray(descriptors, np.float32)
        c, d = self.centroids.shape
        if desc.ndim != 2 or (len(desc) and desc.shape[1] != d):
            raise ValueError(f"expected (N, {d}) descriptors, got shape {desc.shape}")
        if len(desc) == 0:
            return np.zeros(self.raw_dim, np.float32)
        if self.kind == "vlad":
            words = _nearest_words(desc, self.centroids, self._centres_sq)[:, 0]
            n = len(desc)
            onehot = sp.csr_matrix((np.ones(n, np.float32), (words, np.arange(n))), shape=(c, n))
            counts = np.bincount(words, minlength=c).astype(np.float32)
            # (C, D) sums of residuals to each word
            v = np.asarray(onehot @ desc, np.float32) - counts[:, None] * self.centroids
            if self.intra_norm:
                v = _l2n(v, axis=1)
            if self.power != 1.0:
                v = np.sign(v) * np.abs(v) ** self.power
            return _l2n(v.reshape(-1)).astype(np.float32)
        words = _nearest_words(desc, self.centroids, self._centres_sq, self.bow_assign)
        tf = np.bincount(words.reshape(-1), minlength=c).astype(np.float32) / self.bow_assign
        if self.power != 1.0:
            tf = tf**self.power
        return _l2n(tf * self.idf).astype(np.float32)

    def project(self, raw: np.ndarray) -> np.ndarray:
        """(..., D_g) PCA-whitened re-normalised descriptors of (..., raw_dim) raw ones (identity w/o PCA)."""
        if self.pca_proj is None or self.pca_mean is None:
            return raw
        return _l2n((raw - self.pca_mean) @ self.pca_proj).astype(np.float32)

    def describe(self, features: Features) -> np.ndarray:
        """(D_g,) float32 L2-normalised global descriptor (all zeros for an image without features)."""
        if features.backend != self.backend:
            raise ValueError(f"vocabulary learned on {self.backend!r} features, got {features.backend!r}")
        raw = self.describe_raw(features.descriptors)
        if not raw.any():
            return np.zeros(self.dim, np.float32)
        return self.project(raw)

    def describe_many(self, feats: Sequence[Features]) -> np.ndarray:
        """(N, D_g) stacked :meth:`describe` of N feature sets."""
        if not feats:
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self.describe(f) for f in feats])

    def to_bytes(self) -> bytes:
        """``.npz`` blob (no pickle) with a JSON header; :meth:`from_bytes` restores an equal vocabulary."""
        meta = {"format": VOCAB_FORMAT, "kind": self.kind, "backend": self.backend, "power": self.power,
                "intra_norm": self.intra_norm, "bow_assign": self.bow_assign}
        arrays: dict[str, np.ndarray] = {
            "meta": np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8),
            "centroids": self.centroids,
            "idf": self.idf,
        }
        if self.pca_proj is not None and self.pca_mean is not None:
            arrays["pca_mean"] = np.asarray(self.pca_mean, np.float32)
            arrays["pca_proj"] = np.asarray(self.pca_proj, np.float32)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    @staticmethod
    def from_bytes(blob: bytes) -> Vocabulary:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode()) if "meta" in z.files else {}
            if meta.get("format") != VOCAB_FORMAT:
                raise ValueError(f"not a {VOCAB_FORMAT} blob (format {meta.get('format')!r})")
            return Vocabulary(
                kind=meta["kind"],
                centroids=z["centroids"],
                backend=meta["backend"],
                idf=z["idf"],
                power=float(meta["power"]),
                intra_norm=bool(meta["intra_norm"]),
                bow_assign=int(meta["bow_assign"]),
                pca_mean=z["pca_mean"] if "pca_mean" in z.files else None,
                pca_proj=z["pca_proj"] if "pca_proj" in z.files else None,
            )


# ----------------------------------------------------------------------------------------
# Reference index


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


# ----------------------------------------------------------------------------------------
# Selection results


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


# ----------------------------------------------------------------------------------------
# The selector


class CandidateSelector:
    """Chooses candidate references per query frame (see the module docstring).

    Typical use::

        sel = CandidateSelector(RetrievalConfig())
        vocab = sel.fit(ref_features)                       # once per cache (store vocab.to_bytes())
        ref_global = sel.describe_references(ref_features)  # store under sel.key per reference
        index = ReferenceIndex.build(references, ref_global)
        selections = sel.select(query_feats, index, prior=batch.prior, matcher=backend.match)
    """

    def __init__(self, config: RetrievalConfig | None = None, vocabulary: Vocabulary | None = None) -> None:
        self.config = config or RetrievalConfig()
        self.vocabulary = vocabulary

    @property
    def key(self) -> str | None:
        """Key of the global descriptors this selector produces (the vocabulary's), None before fit."""
        return None if self.vocabulary is None else self.vocabulary.key

    # -- vocabulary --------------------------------------------------------------------------------

    def fit(self, ref_features: Mapping[str, Features]) -> Vocabulary:
        """Learn the vocabulary (and the optional PCA-whitening) from reference features; also sets it.

        Args:
            ref_features: {ref_id: Features} of one backend.

        Returns:
            The vocabulary (deterministic for the same features and ``seed``, whatever the mapping order).
        """
        cfg = self.config
        ids = sorted(ref_features)
        if not ids:
            raise ValueError("fit needs at least one reference")
        backends = {ref_features[i].backend for i in ids}
        if len(backends) != 1:
            raise ValueError(f"references from several feature backends: {sorted(backends)}")
        rng = np.random.default_rng(cfg.seed)
        per_ref = max(1, cfg.max_train_descriptors // len(ids))
        samples = []
        for rid in ids:
            d = np.asarray(ref_features[rid].descriptors, np.float32)
            if len(d) > per_ref:
                d = d[np.sort(rng.choice(len(d), per_ref, replace=False))]
            samples.append(d)
        train = np.concatenate(samples, axis=0)
        if len(train) > cfg.max_train_descriptors:
            train = train[np.sort(rng.choice(len(train), cfg.max_train_descriptors, replace=False))]
        if len(train) < 2:
            raise ValueError(f"{len(train)} reference descriptors: too few to learn a vocabulary")
        c = min(cfg.num_words, max(2, len(train) // 2))  # tiny reference sets: at least 2 samples per word
        centroids = kmeans(train, c, cfg.kmeans_iters, cfg.seed)
        vocab = Vocabulary(cfg.descriptor, centroids, backends.pop(), np.ones(c, np.float32), cfg.power,
                           cfg.intra_norm, cfg.bow_assign)
        if cfg.descriptor == "bow":  # smoothed idf over the references (ln((1+R)/(1+df)) + 1)
            df = np.zeros(c, np.float64)
            for rid in ids:
                d = np.asarray(ref_features[rid].descriptors, np.float32)
                if len(d):
                    df[np.unique(_nearest_words(d, vocab.centroids, vocab._centres_sq, cfg.bow_assign))] += 1
            idf = (np.log((1 + len(ids)) / (1 + df)) + 1).astype(np.float32)
            vocab = Vocabulary("bow", centroids, vocab.backend, idf, cfg.power, cfg.intra_norm,
                               cfg.bow_assign)
        if cfg.pca_dim > 0:
            raw = np.stack([vocab.describe_raw(ref_features[r].descriptors) for r in ids])
            vocab.pca_mean, vocab.pca_proj = _fit_pca_whitening(raw, cfg.pca_dim, cfg.whiten_reg)
        self.vocabulary = vocab
        return vocab

    def _vocab(self) -> Vocabulary:
        if self.vocabulary is None:
            raise RuntimeError("no vocabulary: call fit() or pass one to CandidateSelector")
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


def _fit_pca_whitening(raw: np.ndarray, dim: int, reg: float) -> tuple[np.ndarray, np.ndarray]:
    """PCA-whitening of (R, D) descriptors: (D,) mean and (D, P) projection, P = min(dim, R - 1, D)."""
    mean = raw.mean(axis=0)
    x = raw - mean
    p = min(dim, len(raw) - 1, raw.shape[1])
    if p < 1:
        raise ValueError(f"PCA-whitening needs at least 2 references, got {len(raw)}")
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    lam = (s[:p] ** 2) / max(len(raw) - 1, 1)
    scale = 1.0 / np.sqrt(lam + reg * float(lam.mean()) + 1e-12)
    return mean.astype(np.float32), (vt[:p].T * scale[None, :]).astype(np.float32)
