"""Issue 18 §5: answers stay honest when the references' poses are measurements (one scene per variant kind).

Default config, noisy VIO ``queries.json``, each variant's references as a service would get them
(``references.V.txt`` + ``reference_sigmas.V.txt``; ground truth read only to score):

- what is claimed is honest: no claim beyond 3x its stated 68 % radius, coverage of the stated radius bounded, and
  anchor repeatability (content placed by one sequence, drawn by another: ``../shared/data/README.md``) bounded
  by the two frames' stated radii — or, where the references are too uncertain for any pose to be within
  (0.5 m, 5°) with 99 % probability, nothing is claimed and every batch says so;
- with the "wrong pose" limits of the gate relaxed (so that every batch is claimed), the stated accuracy still
  covers the true error: the references' term is what makes it so (margins from bench/README.md, "References'
  uncertainty (issue 18)", where the measured values are).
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
RELAXED = {"gates": {"wrong_position_m": 20.0, "wrong_rotation_deg": 45.0}}


def _scene(name: str) -> Path:
    return shared_data(name) / name  # skip on a laptop, fail in CI when the scene is absent


@pytest.fixture(scope="module")
def localizer() -> Localizer:
    return Localizer(load_config("default"))


@pytest.mark.parametrize("kind", sorted(CASES))
def test_default_claims_are_honest_or_refused(kind: str, localizer: Localizer) -> None:
    scene, variant, limit = CASES[kind]
    s = run_one(_scene(scene), variant, localizer=localizer, limit=limit)
    print(kind, {k: s[k] for k in ("claimed", "frames", "coverage_position", "coverage_rotation", "beyond_3x",
                                   "anchor_median_m", "frame_status_counts")})
    if s["claimed"] == 0:
        # every batch refused as too uncertain (not for lack of matches): the references' own errors are the cause
        assert s["batch_reasons"] and all("too uncertain" in r for r in s["batch_reasons"]), s["batch_reasons"]
        assert kind in REFUSED, f"{kind} was claimed before (bench/README.md)"
        return
    assert s["beyond_3x"] <= 0.01, s["beyond_3x"]
    lo_p, lo_r, hi = BOUNDS[kind]
    assert lo_p <= s["coverage_position"] <= hi and lo_r <= s["coverage_rotation"] <= hi, s
    assert s["anchor_median_m"] <= ANCHOR_MEDIAN_MAX_M[kind], s["anchor_median_m"]


@pytest.mark.parametrize("kind", sorted(CASES))
def test_stated_accuracy_covers_reference_errors(kind: str) -> None:
    """Every batch claimed (relaxed wrong-pose limits): coverage of the stated radius and anchor repeatability."""
    scene, variant, _ = CASES[kind]
    s = run_one(_scene(scene), variant, overrides=RELAXED)
    print(kind, {k: s[k] for k in ("claimed", "frames", "coverage_position", "coverage_rotation", "beyond_3x",
                                   "sharpness_position", "sharpness_rotation", "anchor_median_m")})
    assert s["claimed"] >= 0.9 * s["frames"]
    lo_p, lo_r, hi = BOUNDS[kind]
    assert lo_p <= s["coverage_position"] <= hi and lo_r <= s["coverage_rotation"] <= hi, s
    assert s["beyond_3x"] <= 0.02, s["beyond_3x"]
    assert s["anchor_median_m"] <= ANCHOR_MEDIAN_MAX_M[kind], s["anchor_median_m"]


# Measured 2026-12-22 (bench/README.md, "References' uncertainty (issue 18)"), bounds with margins.
# Coverage (position low, rotation low, high): noisy-ar 1.00 / 0.77 (13 claims, 2 batches); with relaxed limits
# noisy-sfm 0.33 / 0.95 (3 batches of 7: one batch is a third of the claims), noisy-gps 0.66 / 0.53 (16 batches).
BOUNDS = {"noisy-ar": (0.6, 0.6, 1.0), "noisy-sfm": (0.3, 0.6, 1.0), "noisy-gps": (0.5, 0.45, 1.0)}
# Anchor repeatability median (m), measured 0.150 / 2.30 / 4.49, limits x 1.25-1.35.
ANCHOR_MEDIAN_MAX_M = {"noisy-ar": 0.2, "noisy-sfm": 3.0, "noisy-gps": 5.6}
# At the default config no pose is within (0.5 m, 5 deg) with 99 % probability under these references.
REFUSED = {"noisy-sfm", "noisy-gps"}
