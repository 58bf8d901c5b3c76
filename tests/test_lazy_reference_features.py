"""Reference features are read lazily: once per reference set when the retrieval index is built, afterwards only
the candidates' (a worker with a dense area of references must not read every reference's features per batch);
a re-ingested reference (new ``updated_at``) gets a new index and its new features, never stale ones.

Small synthetic scenes (320x240, 512 SIFT keypoints in-process) keep this at a few seconds.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

import reference_cache.ingest as ingest
from evaluation.synthetic import SyntheticConfig, make_batch, write_scene
from reference_cache.ingest import ingest_scene
from service.api.references import open_store
from service.api.worker import LocalizeHandler, LocalizeTask
from service.localization.pipeline import Localizer, load_config
from service.localization.retrieval.stage import LazyFeatures
from service.localization.types import ReferenceView

CONFIG = load_config("sift", {"features": {"options": {"max_keypoints": 512}}, "candidates": {"k": 1}})
SCENE = SyntheticConfig(motion="lateral", width=320, height=240, texels_per_m=24.0, num_boxes=2, seed=0)
ANCHOR = (47.37, 8.54, 400.0)


def _result_key(res) -> list:
    return [(f.image_id, f.status, None if f.cam_from_world is None else f.cam_from_world.matrix().tobytes())
            for f in res.frames]


def _matched(res, min_points: int) -> set[str]:
    """Candidates of the frames that reached the matching stage (enough triangulated points)."""
    d = res.diagnostics
    return {c for i, cs in enumerate(d["candidates"]) if d["triangulated"][i] >= min_points for c in cs}


def test_lazy_features_load_each_reference_once_and_on_demand() -> None:
    calls: Counter[int] = Counter()
    lf = LazyFeatures(list(range(5)), lambda i: calls.update([i]) or f"f{i}")  # type: ignore[arg-type]
    assert len(lf) == 5 and lf.loaded == [] and not calls
    assert lf[3] == "f3" and lf[-1] == "f4" and lf[1:3] == ["f1", "f2"] and lf[3] == "f3"
    assert lf.loaded == [1, 2, 3, 4] and all(n == 1 for n in calls.values())
    with pytest.raises(IndexError):
        lf[5]


def test_warm_index_reads_only_the_candidates_features() -> None:
    sb = make_batch(num_frames=4, num_references=10, config=SCENE)
    loc = Localizer(CONFIG)
    stored = {v.ref_id: loc.backend.extract(v.load_image()) for v in sb.references}  # "the cache"
    calls: Counter[str] = Counter()

    def views() -> list[ReferenceView]:
        """Fresh views per batch, as a worker builds them: no features in memory, a counting loader."""

        def loader(rid: str):
            def load(key: str):
                assert key == loc.feature_key
                calls[rid] += 1
                return stored[rid]

            return load

        return [ReferenceView(v.ref_id, v.camera, v.cam_from_world, features={}, load_features=loader(v.ref_id))
                for v in sb.references]

    # First batch on this reference set: the index is built (vocabulary + descriptors): every reference once.
    first = loc.localize(sb.batch, views())
    assert first.status == "localized", first.reason
    assert dict(calls) == {rid: 1 for rid in stored}
    # Second batch, warm index: only the candidates' features are read (once each), nothing else.
    calls.clear()
    second = loc.localize(sb.batch, views())
    cands = {c for cs in second.diagnostics["candidates"] for c in cs}
    assert set(calls) == _matched(second, CONFIG.triangulation.min_points) and set(calls) <= cands
    assert 0 < len(calls) < len(stored) and all(n == 1 for n in calls.values())
    # Same answers as eager views (features filled up front) on a fresh pipeline.
    eager = [ReferenceView(v.ref_id, v.camera, v.cam_from_world, features={loc.feature_key: stored[v.ref_id]})
             for v in sb.references]
    ref = Localizer(CONFIG).localize(sb.batch, eager)
    assert _result_key(first) == _result_key(second) == _result_key(ref)
    assert second.diagnostics["candidates"] == ref.diagnostics["candidates"]


@pytest.fixture()
def worker_scene(tmp_path: Path):
    d = tmp_path / "scene"
    cfg = SyntheticConfig(num_references=4, num_sequences=1, frames_per_sequence=6, width=320, height=240, seed=3)
    scene = write_scene(d, cfg)
    store_dir = tmp_path / "cache"
    ingest_scene(open_store(store_dir), d, ANCHOR)
    return d, scene, store_dir


def test_worker_reads_lazily_and_never_serves_a_reingested_reference_stale(worker_scene, monkeypatch) -> None:
    scene_dir, scene, store_dir = worker_scene
    handler = LocalizeHandler(str(store_dir), "sift", {"features": {"options": {"max_keypoints": 512}},
                                                       "candidates": {"k": 1}})
    key = handler.localizer.feature_key
    seen: list[list[ReferenceView]] = []
    calls: Counter[str] = Counter()
    real = ingest.to_reference_views

    def counting_views(*args, **kwargs):
        assert kwargs.get("eager") is False  # the worker asks for lazy views
        views = real(*args, **kwargs)
        for v in views:
            inner = v.load_features
            assert inner is not None and not v.features

            def load(k: str, inner=inner, rid=v.ref_id):
                calls[rid] += 1
                return inner(k)

            v.load_features = load
        seen.append(views)
        return views

    monkeypatch.setattr(ingest, "to_reference_views", counting_views)
    batch = scene.batch(scene.sequences[0])

    def run():
        calls.clear()
        recs = handler.store.list(limit=100).records
        return handler(LocalizeTask(batch, recs, ANCHOR)), {r.id: r for r in recs}

    first, recs = run()
    assert first.status == "localized", first.reason
    assert set(calls) == set(recs) and all(n == 1 for n in calls.values())  # index built: every reference once
    warm, _ = run()
    assert set(calls) == _matched(warm, handler.config.triangulation.min_points) and len(calls) < len(recs)
    assert _result_key(warm) == _result_key(first)

    # Re-ingest one reference with another image (same name and pose): a new record version.
    name = next(n for n in scene.references if n.endswith("r001.png"))
    img = cv2.imread(str(scene_dir / name))
    cv2.imwrite(str(scene_dir / name), np.ascontiguousarray(img[::-1, ::-1]))
    ingest_scene(handler.store, scene_dir, ANCHOR)
    recs2 = {r.id: r for r in handler.store.list(limit=100).records}
    rid = next(i for i, r in recs2.items() if r.source_id.endswith("r001.png"))
    assert recs2[rid].updated_at != recs[rid].updated_at
    old_feats = seen[0][[v.attribution["ref_id"] for v in seen[0]].index(rid)].features[key]
    new_feats = handler.localizer.backend.extract(handler.store.load_image(recs2[rid]))
    assert not np.array_equal(new_feats.descriptors, old_feats.descriptors)
    n_sets = len(handler.localizer.retrieval._cache)
    run()
    # A new reference set (versioned ids): its index is built again, from every reference's current features.
    assert len(handler.localizer.retrieval._cache) == n_sets + 1
    assert set(calls) == set(recs2) and all(n == 1 for n in calls.values())
    view = seen[-1][[v.attribution["ref_id"] for v in seen[-1]].index(rid)]
    assert np.array_equal(view.features[key].descriptors, new_feats.descriptors)  # not the LRU's old entry
