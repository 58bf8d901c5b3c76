"""The global descriptor of an image: a vocabulary learned from the references' own local descriptors.

VLAD (residuals to a k-means vocabulary, intra-normalised, signed-power normalised, optional PCA-whitening) or a
bag of words with tf-idf, over the local features the pipeline already extracts (RootSIFT, XFeat, ALIKED). A
:class:`Vocabulary` is deterministic for a seed (:func:`fit_vocabulary`) and serialises to bytes, so the
reference cache can store it next to the per-reference global descriptors
(``ReferenceView.global_descriptor[vocabulary.key]``).
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..features.base import Features
from .config import DescriptorKind, RetrievalConfig

VOCAB_FORMAT = "marloc-vocabulary/1"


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


def fit_vocabulary(cfg: RetrievalConfig, ref_features: Mapping[str, Features]) -> Vocabulary:
    """Learn the vocabulary (and the optional PCA-whitening) of ``cfg`` from reference features.

    Args:
        ref_features: {ref_id: Features} of one backend.

    Returns:
        The vocabulary (deterministic for the same features and ``seed``, whatever the mapping order).
    """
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
    return vocab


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
