"""The ONNX feature backends end to end on synthetic images with a known homography (no shared data)."""

from __future__ import annotations

import cv2
import numpy as np
import pydantic
import pytest

from service.localization.features.base import Features
from service.localization.features.registry import available_backends, get_backend

W, H = 400, 300  # not multiples of 32: exercises the padding
HOMOGRAPHY = np.array([[0.93, 0.06, 18.0], [-0.04, 0.97, 12.0], [2e-4, -1e-4, 1.0]])
# small and fast: a few hundred keypoints on a 400 x 300 image keeps each test well under a few seconds
FAST = {"max_keypoints": 512}


def textured(w: int = W, h: int = H, seed: int = 0) -> np.ndarray:
    """(h, w, 3) uint8 RGB: blurred noise, random discs/rectangles and a faint checkerboard."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 3.0) * 0.6
    yy, xx = np.mgrid[0:h, 0:w]
    img += 0.15 * (((xx // 23) + (yy // 23)) % 2)
    img = np.repeat(img[:, :, None], 3, axis=2)
    for _ in range(120):
        colour = rng.random(3).astype(np.float32)
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        if rng.random() < 0.5:
            cv2.circle(img, c, int(rng.integers(4, 18)), colour.tolist(), -1, cv2.LINE_AA)
        else:
            d = rng.integers(5, 25, 2)
            cv2.rectangle(img, c, (c[0] + int(d[0]), c[1] + int(d[1])), colour.tolist(), -1)
    img += rng.normal(0, 0.02, img.shape).astype(np.float32)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def pair() -> tuple[np.ndarray, np.ndarray]:
    img0 = textured()
    img1 = cv2.warpPerspective(img0, HOMOGRAPHY, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return img0, img1


def project(pts: np.ndarray, hmat: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(pts[None].astype(np.float64), hmat)[0]


def test_registry_has_onnx_backends() -> None:
    assert {"sift", "xfeat", "aliked"} <= set(available_backends())


@pytest.mark.parametrize(
    ("name", "matcher", "min_matches"),
    [("xfeat", "lightglue", 80), ("xfeat", "mnn", 80), ("aliked", "lightglue", 80), ("aliked", "mnn", 80)],
)
def test_matches_agree_with_homography(pair, name: str, matcher: str, min_matches: int) -> None:  # type: ignore[no-untyped-def]
    img0, img1 = pair
    backend = get_backend(name, {**FAST, "matcher": matcher})
    f0, f1 = backend.extract(img0), backend.extract(img1)
    m = backend.match(f0, f1)
    assert m.indices.dtype == np.int64 and m.scores.dtype == np.float32 and len(m.scores) == len(m)
    p0 = f0.keypoints[m.indices[:, 0]]
    p1 = f1.keypoints[m.indices[:, 1]]
    err = np.linalg.norm(project(p0, HOMOGRAPHY) - p1, axis=1)
    inside = (project(p0, HOMOGRAPHY) >= 0).all(1) & (project(p0, HOMOGRAPHY) <= [W - 1, H - 1]).all(1)
    precision = float((err[inside] < 3.0).mean())
    assert len(m) >= min_matches, (name, matcher, len(m))
    assert precision >= 0.8, (name, matcher, precision, len(m))


@pytest.mark.parametrize("name", ["xfeat", "aliked"])
def test_features_layout(pair, name: str) -> None:  # type: ignore[no-untyped-def]
    img0, _ = pair
    backend = get_backend(name, FAST)
    f = backend.extract(img0)
    dim = {"xfeat": 64, "aliked": 128}[name]
    assert 100 <= len(f) <= 512
    assert f.keypoints.shape == (len(f), 2) and f.keypoints.dtype == np.float32
    assert f.descriptors.shape == (len(f), dim) and f.descriptors.dtype == np.float32
    assert f.scores.shape == (len(f),) and (f.scores > 0).all()
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-4)
    assert f.image_size == (W, H) and f.backend == backend.key
    assert (f.keypoints >= -0.5).all() and (f.keypoints[:, 0] <= W - 0.5).all() and (f.keypoints[:, 1] <= H - 0.5).all()
    again = backend.extract(img0)  # deterministic
    np.testing.assert_array_equal(f.keypoints, again.keypoints)
    np.testing.assert_array_equal(f.descriptors, again.descriptors)


@pytest.mark.parametrize("name", ["xfeat", "aliked"])
def test_grey_equals_replicated_rgb(pair, name: str) -> None:  # type: ignore[no-untyped-def]
    grey = pair[0][:, :, 0]
    backend = get_backend(name, FAST)
    a, b = backend.extract(grey), backend.extract(np.repeat(grey[:, :, None], 3, axis=2))
    np.testing.assert_allclose(a.keypoints, b.keypoints, atol=1e-4)
    np.testing.assert_allclose(a.descriptors, b.descriptors, atol=1e-4)


@pytest.mark.parametrize("name", ["xfeat", "aliked"])
def test_resize_maps_back_to_original_pixels(pair, name: str) -> None:  # type: ignore[no-untyped-def]
    """Features of a 2x upsampled image, extracted at the original size, land at x2 = 2 * (x + 0.5) - 0.5."""
    img0, _ = pair
    big = cv2.resize(img0, (2 * W, 2 * H), interpolation=cv2.INTER_LINEAR)
    small = get_backend(name, {**FAST, "max_edge": 0}).extract(img0)
    large = get_backend(name, {**FAST, "max_edge": max(W, H)}).extract(big)
    assert large.image_size == (2 * W, 2 * H)
    expected = 2.0 * (small.keypoints + 0.5) - 0.5
    d = np.linalg.norm(expected[:, None, :] - large.keypoints[None, :, :], axis=2).min(axis=1)
    assert np.median(d) < 0.35, np.median(d)  # pixel-centre convention; x2 = 2 * x instead would give 0.71


@pytest.mark.parametrize("name", ["xfeat", "aliked"])
def test_serialisation_round_trip(pair, name: str) -> None:  # type: ignore[no-untyped-def]
    backend = get_backend(name, FAST)
    f = backend.extract(pair[0])
    g = Features.from_bytes(f.to_bytes())
    assert g.backend == f.backend and g.image_size == f.image_size
    np.testing.assert_array_equal(g.keypoints, f.keypoints)
    np.testing.assert_array_equal(g.descriptors, f.descriptors)
    np.testing.assert_array_equal(g.scores, f.scores)
    m0, m1 = backend.match(f, f), backend.match(g, g)
    np.testing.assert_array_equal(m0.indices, m1.indices)


def test_features_of_another_backend_are_refused(pair) -> None:  # type: ignore[no-untyped-def]
    xfeat = get_backend("xfeat", FAST)
    aliked = get_backend("aliked", {**FAST, "matcher": "mnn"})
    fx, fa = xfeat.extract(pair[0]), aliked.extract(pair[0])
    with pytest.raises(ValueError, match="cannot be matched"):
        xfeat.match(fx, fa)
    with pytest.raises(ValueError, match="cannot be matched"):
        aliked.match(fa, fx)
    other = get_backend("xfeat", {"max_keypoints": 256})  # same model, other feature config: other key
    with pytest.raises(ValueError, match="cannot be matched"):
        other.match(fx, fx)


@pytest.mark.parametrize("name", ["xfeat", "aliked"])
def test_key_format_and_what_changes_it(name: str) -> None:
    base = get_backend(name, {"matcher": "mnn"})
    assert base.key.startswith(f"{name}@") and len(base.key.split("@")[1]) == 12
    assert get_backend(name, {"matcher": "mnn", "threads": 1}).key == base.key  # run-time options: same features
    assert get_backend(name, {"matcher": "mnn", "max_keypoints": 1000}).key != base.key
    assert get_backend(name, {"matcher": "mnn", "max_edge": 640}).key != base.key
    assert get_backend(name, {"matcher": "mnn", "detection_threshold": 0.3}).key != base.key


@pytest.mark.parametrize("name", ["xfeat", "aliked"])
def test_config_is_strict(name: str) -> None:
    with pytest.raises(pydantic.ValidationError):
        get_backend(name, {"max_keypoint": 100})  # typo
    with pytest.raises(pydantic.ValidationError):
        get_backend(name, {"matcher": "superglue"})
    with pytest.raises(pydantic.ValidationError):
        get_backend(name, {"max_keypoints": 0})


def test_tiny_and_blank_images() -> None:
    backend = get_backend("xfeat", {**FAST, "matcher": "lightglue"})
    tiny = backend.extract(textured(20, 12))
    assert tiny.image_size == (20, 12)
    assert ((tiny.keypoints >= -0.5) & (tiny.keypoints <= [19.5, 11.5])).all()
    blank = backend.extract(np.zeros((64, 80), np.uint8))
    assert len(backend.match(blank, blank)) == 0
    with pytest.raises(ValueError):
        backend.extract(np.zeros((10, 10), np.float32))
