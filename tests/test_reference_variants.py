"""Issue 18 §5: answers stay honest when the references' poses are measurements (one scene per variant kind).

Default config, noisy VIO ``queries.json``, each variant's references as a service would get them
(``references.V.txt`` + ``reference_sigmas.V.txt``; ground truth read only to score). A claim promises a pose
determined by the data relative to the references with an honest stated accuracy (the claim gate:
``docs/reference-uncertainty.md``), so under noisy references at least half of the frames are claimed, no claim is
beyond 3x its stated 68 % radius, the coverage of the stated radius is bounded, and anchor repeatability (content
placed by one sequence, drawn by another: ``../shared/data/README.md``) is bounded — the bounds are the measured
values (bench/README.md, "Claims under noisy references") with the margins stated below.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from _infra import shared_data

from evaluation.bench.reference_variants import run_one
from service.localization.pipeline import Localizer, load_config

pytestmark = [pytest.mark.shared_data]  # tests/_infra's one guard: skip on a laptop, fail in CI

# variant kind: (scene, variant, sequences used at the default config (None: all))
CASES = {
    "noisy-ar": ("tum-longoffice", "noisy-ar", None),
    "noisy-sfm": ("strecha-herzjesus", "noisy-sfm", None),
    "noisy-gps": ("kitti00", "noisy-gps", 6),
}


def _scene(name: str) -> Path:
    return shared_data(name) / name  # skip on a laptop, fail in CI when the scene is absent


@pytest.fixture(scope="module")
def localizer() -> Localizer:
    return Localizer(load_config("default"))


@pytest.mark.parametrize("kind", sorted(CASES))
def test_default_claims_are_honest(kind: str, localizer: Localizer) -> None:
    scene, variant, limit = CASES[kind]
    s = run_one(_scene(scene), variant, localizer=localizer, limit=limit)
    print(kind, {k: s[k] for k in ("claimed", "frames", "coverage_position", "coverage_rotation", "beyond_3x",
                                   "sharpness_position", "sharpness_rotation", "anchor_median_m", "fused_batches",
                                   "frame_status_counts")})
    assert s["claimed"] >= 0.5 * s["frames"], s["batch_reasons"]
    assert s["beyond_3x"] <= 0.01, s["beyond_3x"]
    lo_p, lo_r, hi = BOUNDS[kind]
    assert lo_p <= s["coverage_position"] <= hi and lo_r <= s["coverage_rotation"] <= hi, s
    assert s["sharpness_position"] <= 2.0 and s["sharpness_rotation"] <= 2.0, s
    assert s["anchor_median_m"] <= ANCHOR_MEDIAN_MAX_M[kind], s["anchor_median_m"]


# Measured 2026-12-22 (bench/README.md, "Claims under noisy references"; kitti00 noisy-gps on all 16 sequences,
# the test uses 6: 55/60, 0.71 / 0.71): claimed 13/13, 19/21, 155/160; coverage (position / rotation) noisy-ar
# 1.00 / 0.77 (2 batches), noisy-sfm 0.37 / 0.95 (3 batches of 7: coverage moves in thirds), noisy-gps 0.68 / 0.55;
# sharpness 0.53-1.20.
# Bounds: (position low, rotation low, high), the measured values less ~0.1, or a third for a 3-batch scene.
BOUNDS = {"noisy-ar": (0.6, 0.6, 1.0), "noisy-sfm": (0.3, 0.6, 1.0), "noisy-gps": (0.5, 0.4, 1.0)}
# Anchor repeatability median (m), measured 0.150 / 2.30 / 4.49 (5.45 on the 6 sequences), limits x 1.2-1.35.
ANCHOR_MEDIAN_MAX_M = {"noisy-ar": 0.2, "noisy-sfm": 3.0, "noisy-gps": 6.5}
