"""Guided (epipolar) matching between posed frames: the band keeps true correspondences, drops the rest."""

from __future__ import annotations

import numpy as np

from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.camera import Camera, project
from service.localization.epipolar import epipolar_band
from service.localization.features.base import Features, mutual_nearest_neighbours
from service.localization.features.sift import SiftBackend


def _two_views(rng: np.random.Generator, n: int = 300):
    cam0 = Camera("OPENCV", 640, 480, [500.0, 505.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.001])
    cam1 = Camera("PINHOLE", 640, 480, [480.0, 480.0, 330.0, 235.0])
    cam1_from_cam0 = Rigid3(rotvec_to_matrix([0.02, -0.05, 0.01]), np.array([-0.5, 0.05, -0.2]))
    X0 = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 12, n)])
    uv0, f0 = project(cam0, X0)
    uv1, f1 = project(cam1, cam1_from_cam0.transform(X0))
    keep = f0 & f1
    return cam0, cam1, cam1_from_cam0, uv0[keep], uv1[keep]


def test_band_keeps_true_pairs_and_rejects_most_others():
    rng = np.random.default_rng(0)
    cam0, cam1, T, uv0, uv1 = _two_views(rng)
    noisy1 = uv1 + rng.normal(0, 0.5, uv1.shape)
    ok = epipolar_band(uv0, noisy1, cam0, cam1, T, max_px=3.0)
    assert ok.shape == (len(uv0), len(uv1))
    assert np.diag(ok).mean() > 0.99  # true correspondences are inside the band (distortion handled)
    off = ok[~np.eye(len(uv0), dtype=bool)]
    assert off.mean() < 0.05  # a 3 px band over a 640 px image
    # A wrong relative pose moves the band off the true pairs.
    wrong = Rigid3(T.R, T.t + np.array([0.0, 0.3, 0.0]))
    assert np.diag(epipolar_band(uv0, noisy1, cam0, cam1, wrong, max_px=3.0)).mean() < 0.5


def test_band_cheirality_and_degenerate_baseline():
    rng = np.random.default_rng(1)
    cam0, cam1, T, uv0, uv1 = _two_views(rng, 100)
    ok = epipolar_band(uv0, uv1, cam0, cam1, T, max_px=2.0)
    deep = epipolar_band(uv0, uv1, cam0, cam1, T, max_px=2.0, min_depth_m=20.0)  # all points are < 13 m deep
    assert np.diag(ok).all() and not np.diag(deep).any()
    assert epipolar_band(uv0, uv1, cam0, cam1, Rigid3(T.R, np.zeros(3)), max_px=2.0) is None  # no baseline


def test_guided_mnn_only_returns_allowed_pairs():
    rng = np.random.default_rng(2)
    d0 = rng.normal(size=(50, 16)).astype(np.float32)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 = d0 + rng.normal(0, 0.05, d0.shape).astype(np.float32)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    free = mutual_nearest_neighbours(d0, d1, ratio=0.9)
    assert len(free) >= 45 and np.all(free.indices[:, 0] == free.indices[:, 1])
    allowed = np.zeros((50, 50), bool)
    allowed[np.arange(25), np.arange(25)] = True
    allowed[30:, :] = True  # rows with several candidates
    g = mutual_nearest_neighbours(d0, d1, ratio=0.9, allowed=allowed)
    assert len(g) and allowed[g.indices[:, 0], g.indices[:, 1]].all()
    assert not np.isin(g.indices[:, 0], np.arange(25, 30)).any()  # rows with no allowed pair get no match
    # The backend's guided matcher applies the same mask.
    sift = SiftBackend.create()
    feats = [Features(np.zeros((50, 2), np.float32), d, np.ones(50, np.float32), (10, 10), sift.key) for d in (d0, d1)]
    m = sift.match_guided(feats[0], feats[1], allowed)
    assert allowed[m.indices[:, 0], m.indices[:, 1]].all()
