"""Retrieval (service.localization.retrieval.retriever) on synthetic textured "places" (no shared data)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pydantic
import pytest

from service.geometry import Rigid3
from service.localization.camera import Camera
from service.localization.features.base import Features
from service.localization.features.registry import get_backend
from service.localization.retrieval.config import RetrievalConfig
from service.localization.retrieval.index import ReferenceIndex
from service.localization.retrieval.retriever import Retriever
from service.localization.retrieval.vocabulary import Vocabulary, kmeans
from service.localization.types import PositionPrior, ReferenceView

W, H = 480, 360
N_PLACES = 4
PLACE_SPACING_M = 100.0


def _texture(rng: np.random.Generator, size: tuple[int, int] = (900, 700)) -> np.ndarray:
    """(h, w) uint8 random 'place': blurred noise plus random filled shapes (SIFT-friendly, one per seed)."""
    w, h = size
    img = cv2.GaussianBlur(rng.integers(0, 256, (h, w)).astype(np.uint8), (0, 0), 3.0)
    for _ in range(160):
        colour = int(rng.integers(0, 256))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(4, 40)), colour, -1)
        else:
            dx, dy = int(rng.integers(6, 60)), int(rng.integers(6, 60))
            cv2.rectangle(img, (x, y), (x + dx, y + dy), colour, -1)
    return img


def _view(tex: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """A (H, W) perspective view of the texture's centre, jittered by ``strength`` (0 = frontal crop)."""
    th, tw = tex.shape
    cx, cy = tw / 2 + rng.normal(0, 25 * strength), th / 2 + rng.normal(0, 25 * strength)
    src = np.float32([[cx - W / 2, cy - H / 2], [cx + W / 2, cy - H / 2], [cx + W / 2, cy + H / 2],
                      [cx - W / 2, cy + H / 2]])
    jitter = rng.normal(0, 30 * strength, (4, 2)).astype(np.float32)
    dst = np.float32([[0, 0], [W, 0], [W, H], [0, H]]) + jitter
    M = cv2.getPerspectiveTransform(src, dst)
    img = cv2.warpPerspective(tex, M, (W, H), borderMode=cv2.BORDER_REFLECT)
    noise = rng.normal(0, 4 * strength, img.shape)
    gain = 1.0 + rng.normal(0, 0.1 * strength)
    return np.clip(img.astype(np.float64) * gain + noise, 0, 255).astype(np.uint8)


def _pose_at(centre: np.ndarray) -> Rigid3:
    """cam_from_world of a camera at ``centre`` looking along world +z."""
    return Rigid3(np.eye(3), -np.asarray(centre, float))


@pytest.fixture(scope="module")
def scene() -> dict:
    return build_scene()


def build_scene() -> dict:
    """4 places x 2 reference views, 2 perturbed query views per place; SIFT features of all."""
    rng = np.random.default_rng(1234)
    backend = get_backend("sift", {"max_keypoints": 1024})
    cam = Camera.pinhole(400.0, 400.0, W / 2 - 0.5, H / 2 - 0.5, W, H)
    refs, ref_feats, queries = [], {}, []
    for p in range(N_PLACES):
        tex = _texture(np.random.default_rng(100 + p))
        for v in range(2):
            rid = f"place{p}/ref{v}"
            centre = np.array([PLACE_SPACING_M * p, 2.0 * v, 0.0])
            refs.append(ReferenceView(rid, cam, _pose_at(centre)))
            ref_feats[rid] = backend.extract(_view(tex, rng, 0.3))
        for _ in range(2):
            queries.append((p, backend.extract(_view(tex, rng, 1.0))))
    return {"backend": backend, "refs": refs, "ref_feats": ref_feats, "queries": queries}


def _place(ref_id: str) -> int:
    return int(ref_id.split("/")[0][len("place"):])


def _fitted(scene: dict, **cfg) -> tuple[Retriever, ReferenceIndex]:
    """Selector fitted on the scene's references (default VLAD unless said otherwise)."""
    sel = Retriever(RetrievalConfig(**cfg))
    sel.fit(scene["ref_feats"])
    index = ReferenceIndex.build(scene["refs"], sel.describe_references(scene["ref_feats"]))
    return sel, index


# ------------------------------------------------------------------------------------------------- config


def test_config_is_strict_and_validated() -> None:
    with pytest.raises(pydantic.ValidationError):
        RetrievalConfig(vocab_sise=32)  # type: ignore[call-arg]
    with pytest.raises(pydantic.ValidationError):
        RetrievalConfig().merged({"rerank_topp": 3})
    with pytest.raises(pydantic.ValidationError):
        RetrievalConfig(method="netvlad")  # type: ignore[arg-type]
    with pytest.raises(pydantic.ValidationError):
        RetrievalConfig(k=0)
    cfg = RetrievalConfig()
    assert cfg.descriptor == "vlad" and cfg.num_words == 64
    assert RetrievalConfig(descriptor="bow").num_words == 1024
    assert RetrievalConfig(vocab_size=8).num_words == 8
    assert cfg.merged({"k": 2}).k == 2 and cfg.config_hash() == RetrievalConfig().config_hash()


# --------------------------------------------------------------------------------------------- vocabulary


def test_kmeans_recovers_separated_clusters() -> None:
    rng = np.random.default_rng(0)
    truth = rng.normal(0, 10, (5, 8)).astype(np.float32)
    x = np.concatenate([t + rng.normal(0, 0.1, (200, 8)) for t in truth]).astype(np.float32)
    c = kmeans(x, 5, 20, seed=3)
    d = np.linalg.norm(c[:, None] - truth[None], axis=2)
    assert np.all(d.min(axis=1) < 0.1) and len(set(d.argmin(axis=1))) == 5


@pytest.mark.parametrize("cfg", [{"descriptor": "vlad"},
                                 {"descriptor": "bow", "vocab_size": 64, "bow_assign": 2},
                                 {"descriptor": "vlad", "vocab_size": 8, "pca_dim": 4}])
def test_vocabulary_round_trip(scene: dict, cfg: dict) -> None:
    sel = Retriever(RetrievalConfig(**cfg))
    vocab = sel.fit(scene["ref_feats"])
    back = Vocabulary.from_bytes(vocab.to_bytes())
    assert back.key == vocab.key and back.dim == vocab.dim and back.kind == vocab.kind
    np.testing.assert_array_equal(back.centroids, vocab.centroids)
    np.testing.assert_array_equal(back.idf, vocab.idf)
    qf = scene["queries"][0][1]
    np.testing.assert_array_equal(back.describe(qf), vocab.describe(qf))
    g = vocab.describe(qf)
    assert g.shape == (vocab.dim,) and g.dtype == np.float32 and abs(np.linalg.norm(g) - 1) < 1e-5
    with pytest.raises(ValueError):
        not_vocab = Features(np.zeros((0, 2)), np.zeros((0, 4)), np.zeros(0), (1, 1), "x")
        Vocabulary.from_bytes(not_vocab.to_bytes())


def test_fit_is_deterministic_and_order_independent(scene: dict) -> None:
    feats = scene["ref_feats"]
    cfg = RetrievalConfig(seed=7, descriptor="vlad", vocab_size=32)
    a = Retriever(cfg).fit(feats)
    b = Retriever(cfg).fit(dict(reversed(list(feats.items()))))
    c = Retriever(cfg.model_copy(update={"seed": 8})).fit(feats)
    d = Retriever(RetrievalConfig(seed=7, descriptor="bow", vocab_size=128)).fit(feats)
    e = Retriever(RetrievalConfig(seed=7, descriptor="bow", vocab_size=128)).fit(feats)
    np.testing.assert_array_equal(d.centroids, e.centroids)
    np.testing.assert_array_equal(d.idf, e.idf)
    np.testing.assert_array_equal(a.centroids, b.centroids)
    assert a.key == b.key and a.key != c.key


def test_fit_is_fast(scene: dict) -> None:
    """9 refs x 2048 RootSIFT, default 64-word VLAD: ~0.1 s of CPU (generous bound: shared machine)."""
    rng = np.random.default_rng(0)
    d = np.sqrt(rng.dirichlet(np.ones(128), size=(9 * 2048)).astype(np.float32))
    feats = {f"r{i}": Features(np.zeros((2048, 2), np.float32), d[i * 2048:(i + 1) * 2048],
                               np.ones(2048, np.float32), (640, 480), "sift@x") for i in range(9)}
    t0 = time.process_time()  # CPU seconds (all threads): wall time on a loaded shared machine means little
    Retriever().fit(feats)
    assert time.process_time() - t0 < 2.0


def test_tiny_reference_set_gets_a_smaller_vocabulary() -> None:
    rng = np.random.default_rng(1)
    d = rng.normal(size=(30, 16)).astype(np.float32)
    feats = {"a": Features(np.zeros((30, 2), np.float32), d, np.ones(30, np.float32), (10, 10), "sift@x")}
    vocab = Retriever(RetrievalConfig(vocab_size=1024)).fit(feats)
    assert vocab.num_words == 15 and vocab.key.startswith("vlad15@")
    one = {"a": Features(np.zeros((1, 2), np.float32), d[:1], np.ones(1, np.float32), (10, 10), "sift@x")}
    with pytest.raises(ValueError, match="too few"):
        Retriever().fit(one)


def test_describe_refuses_other_backend_and_handles_empty(scene: dict) -> None:
    sel, _ = _fitted(scene)
    other = Features(np.zeros((3, 2), np.float32), np.ones((3, 128), np.float32) / np.sqrt(128),
                     np.ones(3, np.float32), (W, H), "xfeat@123")
    with pytest.raises(ValueError, match="vocabulary learned on"):
        sel.describe(other)
    empty = Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32),
                     (W, H), scene["backend"].key)
    g = sel.describe(empty)
    assert g.shape == (sel.vocabulary.dim,) and not g.any()


# ---------------------------------------------------------------------------------------------- selection


@pytest.mark.parametrize("cfg", [{"descriptor": "vlad", "vocab_size": 128}, {"descriptor": "vlad", "vocab_size": 16},
                                 {"descriptor": "bow", "vocab_size": 256}])
def test_right_place_ranks_first(scene: dict, cfg: dict) -> None:
    sel, index = _fitted(scene, method="global", k=2, **cfg)
    feats = [f for _, f in scene["queries"]]
    out = sel.select(feats, index)
    assert len(out) == len(feats)
    for (place, _), s in zip(scene["queries"], out, strict=True):
        assert len(s.candidates) == 2
        assert _place(s.candidates[0].ref_id) == place, s.to_dict()
        assert s.candidates[0].score >= s.candidates[1].score
        assert s.reason == "global" and s.num_pool == len(index)


def test_index_from_cached_view_descriptors(scene: dict) -> None:
    sel, _ = _fitted(scene, method="global")
    ref_global = sel.describe_references(scene["ref_feats"])
    views = [ReferenceView(r.ref_id, r.camera, r.cam_from_world,
                           global_descriptor={sel.key: ref_global[r.ref_id]}) for r in scene["refs"]]
    place, qf = scene["queries"][3]
    s = sel.select([qf], views)[0]  # the views' cached descriptors under sel.key
    assert _place(s.candidates[0].ref_id) == place
    bad = Retriever(RetrievalConfig(vocab_size=8))
    bad.fit(scene["ref_feats"])
    with pytest.raises(ValueError, match="-D"):
        bad.select([qf], ReferenceIndex.build(scene["refs"], ref_global))


def test_rerank_by_matches_returns_matches(scene: dict) -> None:
    backend = scene["backend"]
    sel, index = _fitted(scene, method="global", k=1, rerank=True, rerank_top=4)
    out = sel.select([f for _, f in scene["queries"]], index, matcher=backend.match,
                     ref_features=scene["ref_feats"])
    for (place, _), s in zip(scene["queries"], out, strict=True):
        best = s.candidates[0]
        assert len(s.candidates) == 1 and _place(best.ref_id) == place
        assert best.num_matches is not None and best.num_matches >= 20 and best.score == best.num_matches
        assert len(s.matches) == 4 and best.ref_id in s.matches and s.reason.endswith("+rerank")
        assert "rerank" in s.timings
    with pytest.raises(ValueError, match="matcher"):
        sel.select([scene["queries"][0][1]], index)


def test_rerank_uses_features_cached_on_views(scene: dict) -> None:
    backend = scene["backend"]
    sel, _ = _fitted(scene, method="global", k=2, rerank=True, rerank_top=3, rerank_verify=False)
    g = sel.describe_references(scene["ref_feats"])
    views = [ReferenceView(r.ref_id, r.camera, r.cam_from_world,
                           features={backend.key: scene["ref_feats"][r.ref_id]}) for r in scene["refs"]]
    place, qf = scene["queries"][5]
    s = sel.select([qf], ReferenceIndex.build(views, g), matcher=backend.match)[0]
    assert _place(s.candidates[0].ref_id) == place and s.candidates[0].num_matches > 0


def test_prior_filters_first_then_global(scene: dict) -> None:
    sel, index = _fitted(scene, method="prior+global", k=3)
    place, qf = scene["queries"][4]  # place 2
    wrong = (place + 1) % N_PLACES
    # A prior at the wrong place: the spatial filter wins (only that place's references are considered).
    s = sel.select([qf], index, prior=PositionPrior(np.array([PLACE_SPACING_M * wrong, 0, 0]), 5.0))[0]
    assert {_place(c.ref_id) for c in s.candidates} == {wrong} and len(s.candidates) == 2
    assert s.num_pool == 2 and s.radius_m == 5.0 + sel.config.prior_margin_m
    assert s.reason.startswith("prior(2 within") and s.reason.endswith("+global")
    assert all(c.distance_m is not None and c.similarity is not None for c in s.candidates)
    # A wide prior: global similarity ranks inside the pool.
    s = sel.select([qf], index, prior=PositionPrior(np.array([PLACE_SPACING_M * 1.5, 0, 0]), 200.0))[0]
    assert s.num_pool == 8 and _place(s.candidates[0].ref_id) == place
    # No reference within the radius: the nearest ones, said so.
    s = sel.select([qf], index, prior=PositionPrior(np.array([0, 0, 5000.0]), 10.0))[0]
    assert s.reason.startswith("prior-fallback-nearest") and len(s.candidates) == 3
    # No usable radius: the configured default.
    nan_prior = PositionPrior(np.array([PLACE_SPACING_M * place, 0, 0]), float("nan"))
    s = sel.select([qf], index, prior=nan_prior)[0]
    assert s.radius_m == sel.config.prior_radius_m + sel.config.prior_margin_m
    # "global" ignores the prior.
    s = Retriever(sel.config.model_copy(update={"method": "global"}), sel.vocabulary).select(
        [qf], index, prior=PositionPrior(np.array([PLACE_SPACING_M * wrong, 0, 0]), 5.0))[0]
    assert _place(s.candidates[0].ref_id) == place and s.candidates[0].distance_m is None


def test_prior_only_ranks_by_distance_without_vocabulary(scene: dict) -> None:
    sel = Retriever(RetrievalConfig(method="prior", k=2))
    index = ReferenceIndex.build(scene["refs"])
    s = sel.select([scene["queries"][0][1]], index, prior=PositionPrior(np.array([200.0, 1.5, 0]), 30.0))[0]
    assert s.ref_ids == ["place2/ref1", "place2/ref0"]
    assert s.candidates[0].score == pytest.approx(-0.5) and s.candidates[0].similarity is None
    with pytest.raises(RuntimeError, match="vocabulary"):  # no prior, no vocabulary: nothing to rank by
        sel.select([scene["queries"][0][1]], index)


def test_method_all_returns_every_reference(scene: dict) -> None:
    sel, index = _fitted(scene, method="all", k=1)
    place, qf = scene["queries"][6]
    s = sel.select([qf], index)[0]
    assert len(s.candidates) == len(index) and _place(s.candidates[0].ref_id) == place
    assert s.reason == "all+global"


def test_batch_union_and_mean(scene: dict) -> None:
    sel, index = _fitted(scene, method="global", k=1)
    frames = [f for p, f in scene["queries"] if p in (1, 3)]  # a "batch" seeing two places
    union = sel.select_batch(frames, index, mode="union")
    assert {_place(r) for r in union.ref_ids} == {1, 3} and "union(4 frames)" in union.reason
    same_place = [f for p, f in scene["queries"] if p == 0]
    mean = sel.select_batch(same_place, index, mode="mean", k=2)
    assert len(mean.candidates) == 2 and _place(mean.candidates[0].ref_id) == 0
    assert "mean(2 frames)" in mean.reason
    assert sel.select_batch(frames, index, mode="union", k=1).ref_ids == union.ref_ids[:1]


def test_empty_inputs(scene: dict) -> None:
    sel, index = _fitted(scene)
    assert sel.select([], index) == []
    s = sel.select([scene["queries"][0][1]], [])[0]
    assert s.candidates == [] and s.reason == "no references"
    with pytest.raises(RuntimeError, match="fit"):
        Retriever().describe(scene["queries"][0][1])


def test_search_is_vectorised_at_scale() -> None:
    """100k references: the prior filter and the global product stay fast and exact."""
    rng = np.random.default_rng(5)
    r, d = 100_000, 128
    vocab = Vocabulary("vlad", rng.normal(size=(2, 64)).astype(np.float32), "sift@x", np.ones(2, np.float32))
    desc = rng.normal(size=(r, vocab.dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    q_local = Features(np.zeros((50, 2), np.float32), rng.normal(size=(50, 64)).astype(np.float32),
                       np.ones(50, np.float32), (W, H), "sift@x")
    target = 4242
    desc[target] = vocab.describe(q_local)
    centres = rng.uniform(-5000, 5000, (r, 3))
    index = ReferenceIndex([f"r{i}" for i in range(r)], centres, desc, np.ones(r, bool))
    assert d == vocab.dim
    sel = Retriever(RetrievalConfig(method="prior+global", k=5), vocab)
    t0 = time.perf_counter()
    s = sel.select([q_local] * 10, index)  # no prior: global over all 100k
    t_global = time.perf_counter() - t0
    assert all(x.ref_ids[0] == f"r{target}" for x in s)
    assert all(x.candidates[0].score == pytest.approx(1.0, abs=1e-5) for x in s)
    t0 = time.perf_counter()
    s = sel.select([q_local], index, prior=PositionPrior(centres[target] + 1.0, 20.0))[0]
    t_prior = time.perf_counter() - t0
    assert s.ref_ids[0] == f"r{target}" and s.num_pool < 10
    assert t_global < 5.0 and t_prior < 1.0  # generous: shared 2-core machine


def test_fallback_pool_scores_match_their_references(scene: dict) -> None:
    """A fallback pool that holds every reference (in distance order) still pairs each with its own score."""
    sel, index = _fitted(scene, method="prior+global", k=len(scene["refs"]))
    place, qf = scene["queries"][2]
    s = sel.select([qf], index, prior=PositionPrior(np.array([350.0, 0, 9000.0]), 1.0))[0]
    assert s.reason.startswith("prior-fallback-nearest") and len(s.candidates) == len(index)
    assert index.descriptors is not None
    q = sel.describe(qf)
    for c in s.candidates:
        row = index.ref_ids.index(c.ref_id)
        assert c.similarity == pytest.approx(float(index.descriptors[row] @ q), abs=1e-6)
    assert _place(s.candidates[0].ref_id) == place
