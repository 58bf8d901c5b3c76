"""Issue 20 §2: each feature backend states its keypoint noise, and the stated value is what it measures.

The measurement (:mod:`evaluation.keypoint_noise`) renders view pairs of a scene of known geometry and takes the
residuals of each backend's matches against their true projections. A backend whose stated ``keypoint_sigma_px``
is far from that (a model swapped, a resize changed, a value copied from another detector) fails here; the full
measurement is ``python bench/keypoint_noise.py`` (bench/README.md, issue 20 §2).
"""

from __future__ import annotations

import pytest

from evaluation.keypoint_noise import measure
from service.localization.features.registry import get_backend


@pytest.mark.parametrize("name", ["sift", "xfeat", "aliked"])
def test_stated_keypoint_noise_matches_the_measured_one(name: str) -> None:
    r = measure(name, pairs=3)
    assert r["matches_checked"] > 300 and r["correct_share"] > 0.9, r
    # within a factor 1.5 either way (3 pairs against the 12 of the bench: ~10 % apart)
    assert r["stated_keypoint_sigma_px"] / 1.5 <= r["keypoint_sigma_px"] <= 1.5 * r["stated_keypoint_sigma_px"], r


def test_the_noise_used_is_the_floor_or_the_measured_noise_in_original_pixels() -> None:
    sift, xfeat = get_backend("sift"), get_backend("xfeat")
    size = (640, 480)
    # SIFT's measured noise is below the pipeline's floors: the floors are what it used before (unchanged).
    assert sift.keypoint_sigma_px < 0.1
    assert sift.keypoint_noise_px(0.1, [size]) == 0.1 / sift.processing_scale(size)
    assert sift.keypoint_noise_px(0.5, [size]) == 0.5 / sift.processing_scale(size)
    # XFeat's is above them: its own value is used.
    assert xfeat.keypoint_noise_px(0.1, [size]) == pytest.approx(xfeat.keypoint_sigma_px / xfeat.processing_scale(size))
    assert xfeat.keypoint_noise_px(0.1, [size]) > 5 * sift.keypoint_noise_px(0.1, [size])
