"""The retrieval stage's config: how the K candidate references of each query frame are chosen.

The pipeline config holds it under the key ``candidates`` (what the stage produces; the key persisted configs and
the API's config in force show).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ..config import StageConfig

Method = Literal["prior", "global", "prior+global", "all"]
DescriptorKind = Literal["vlad", "bow"]

DEFAULT_VOCAB_SIZE = {"vlad": 64, "bow": 1024}


class RetrievalConfig(StageConfig):
    """The retrieval stage (pipeline config key ``candidates``): K candidate references per query frame.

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
            reference, seeded), which bounds fitting the vocabulary whatever the number of references.
        kmeans_iters: Lloyd iterations (stops earlier when assignments settle).
        power: signed power normalisation exponent of VLAD components / BoW term frequencies (0.5 = signed
            square root, 1 = off); it damps bursty repeated structures.
        intra_norm: VLAD: L2-normalise each word's residual block before the global L2 norm.
        bow_assign: BoW: number of nearest words each descriptor votes for (1 = hard assignment).
        pca_dim: PCA-whitening of the global descriptor to this many dimensions, learned on the references with the
            vocabulary (0 = off; needs more references than dimensions to be meaningful).
        whiten_reg: whitening divides by sqrt(eigenvalue + whiten_reg * mean eigenvalue).
        rerank: re-rank the ``rerank_top`` visually best references by the number of local matches (needs a
            matcher in ``Retriever.select``).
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
