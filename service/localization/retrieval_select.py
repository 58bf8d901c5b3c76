"""Candidate selection: the K best references per query frame.

With a position prior, references within its radius (nearest first); otherwise ranked by a global visual
similarity (see :mod:`service.localization.retrieval`), optionally re-ranked by match counts.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import Field

from .config import StageConfig
from .features.base import FeatureBackend, Features, Matches
from .types import PositionPrior, ReferenceView


class CandidateConfig(StageConfig):
    """Candidate selection.

    Attributes:
        k: candidates per query frame.
        method: ``all`` (every reference, when there are at most ``k``; else like ``matches``), ``prior``
            (nearest to the position prior, then ``matches``), ``matches`` (re-rank by match count).
    """

    k: int = Field(3, ge=1)
    method: Literal["all", "prior", "matches"] = "matches"


def select_candidates(
    query_feats: Sequence[Features],
    references: Sequence[ReferenceView],
    ref_feats: Sequence[Features],
    prior: PositionPrior | None,
    config: CandidateConfig,
    backend: FeatureBackend,
) -> tuple[list[list[int]], dict[tuple[int, int], Matches]]:
    """Per query frame, indices into ``references`` of its candidates, best first.

    Returns:
        candidates per frame, and the matches computed on the way ({(frame, ref): Matches}) for reuse.
    """
    n_ref = len(references)
    cache: dict[tuple[int, int], Matches] = {}
    if n_ref == 0:
        return [[] for _ in query_feats], cache
    pool = np.arange(n_ref)
    if prior is not None:
        centres = np.array([r.world_from_cam.t for r in references])
        d = np.linalg.norm(centres - np.asarray(prior.world_position)[None], axis=1)
        within = np.flatnonzero(d <= prior.radius_m)
        pool = within[np.argsort(d[within])] if len(within) else np.argsort(d)[: config.k]
    if config.method == "all" and len(pool) <= config.k:
        return [list(map(int, pool)) for _ in query_feats], cache
    out = []
    for i, qf in enumerate(query_feats):
        for r in pool:
            cache[(i, int(r))] = backend.match(qf, ref_feats[r])
        counts = np.array([len(cache[(i, int(r))]) for r in pool])
        order = np.argsort(-counts, kind="stable")[: config.k]
        out.append([int(pool[o]) for o in order])
    return out, cache
