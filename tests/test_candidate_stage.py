"""The candidate stage answers the same whatever the callers call their references (bench names vs cache ids)."""

from __future__ import annotations

import numpy as np

from service.geometry import Rigid3
from service.localization.camera import Camera
from service.localization.features.base import Features
from service.localization.features.registry import get_backend
from service.localization.retrieval.config import RetrievalConfig
from service.localization.retrieval.stage import RetrievalStage
from service.localization.types import ReferenceView


def _feats(rng: np.random.Generator, centre: np.ndarray, key: str, n: int = 300) -> Features:
    d = centre[None] + 0.35 * rng.normal(size=(n, 128))
    d = np.abs(d).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    kps = rng.uniform(0, 300, (n, 2)).astype(np.float32)
    return Features(kps, d, np.ones(n, np.float32), (320, 240), key)


def _views(names: list[str]) -> list[ReferenceView]:
    cam = Camera.pinhole(300, 300, 160, 120, 320, 240)
    return [ReferenceView(n, cam, Rigid3(np.eye(3), [i, 0.0, 0.0])) for i, n in enumerate(names)]


def test_candidates_do_not_depend_on_reference_names():
    backend = get_backend("sift")
    rng = np.random.default_rng(3)
    places = [np.abs(rng.normal(size=128)) for _ in range(6)]
    ref_feats = [_feats(rng, p, backend.key) for p in places]
    queries = [_feats(rng, places[i], backend.key) for i in (4, 1, 2)]
    cfg = RetrievalConfig(k=2, rerank=False)
    named = _views([f"image_{i:03d}.png" for i in range(6)])
    hashed = _views([f"ref_{h}" for h in "fa01e9d4c7b2"[:6]])  # sorts in another order than the names
    sa, sb = RetrievalStage(cfg, backend), RetrievalStage(cfg, backend)
    assert sa.prepare(named, ref_feats)[0].vocabulary.key == sb.prepare(hashed, ref_feats)[0].vocabulary.key
    assert sa.select(queries, named, ref_feats, None)[0] == sb.select(queries, hashed, ref_feats, None)[0]


def test_stage_cache_follows_reference_poses():
    backend = get_backend("sift")
    rng = np.random.default_rng(4)
    places = [np.abs(rng.normal(size=128)) for _ in range(4)]
    ref_feats = [_feats(rng, p, backend.key) for p in places]
    stage = RetrievalStage(RetrievalConfig(k=1), backend)
    views = _views(["a", "b", "c", "d"])
    _, index0 = stage.prepare(views, ref_feats)
    moved = _views(["a", "b", "c", "d"])
    moved[0].cam_from_world = Rigid3(np.eye(3), [0.0, 0.0, 50.0])
    _, index1 = stage.prepare(moved, ref_feats)
    assert not np.allclose(index0.centres, index1.centres)  # a re-posed reference is not served from stale state
