"""Accuracy floors on every real dev scene of ../shared/data (skipped when absent), default config, noisy VIO;
the stated accuracy's coverage; the cheap named configs on the texture-poor and the no-parallax scenes.

Floors are measurements (:data:`MEASURED`, bench/results/) less a stated margin (:func:`floors`): a collapse on any
scene fails CI. The default's runs are the session's (``default_runs``, tests/_scene_runs.py: shared with
tests/test_api_e2e.py; each test still runs its scenes itself when alone); a named config with the default's
method reuses them. ``reference`` (static LightGlue) is measured in ``bench/`` only.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _scene_runs import timed_run

from evaluation.bench.runner import SceneRun
from evaluation.metrics import frame_errors
from service.localization.io.results import predictions_from_batches
from service.localization.io.scene import load_groundtruth
from service.localization.pipeline import Localizer, load_config

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

pytestmark = [pytest.mark.shared_data]

# What the default config measured on every sequence of each scene: (frames, recall@(0.25 m, 2 deg),
# recall@(0.10 m, 1 deg), median t of the claimed frames (cm), median r (deg)); this module's runs on 2026-12-22
# (commit f289004's pipeline; bench/README.md, "Test suite (issue 21)"). kitti00's recall@(10 cm, 1 deg) is 0.775
# there (0.812 in bench/results/accuracy_calibrated.json, 2026-12-16, before the reference-sigma changes).
MEASURED: dict[str, tuple[int, float, float, float, float]] = {
    "kitti00": (160, 0.938, 0.775, 5.84, 0.227),
    "kitti02-street": (70, 1.000, 0.600, 8.30, 0.117),
    "strecha-fountain": (8, 1.000, 1.000, 0.34, 0.029),
    "strecha-herzjesus": (21, 0.905, 0.905, 1.72, 0.071),
    "tum-longoffice": (13, 1.000, 1.000, 0.58, 0.212),
    "tum-notexture": (30, 1.000, 1.000, 1.07, 0.285),
}


def floors(frames: int, r25: float, r10: float, t_cm: float, r_deg: float) -> tuple[float, float, float, float]:
    """The floors a run must meet, from a measurement and a stated margin: each recall may drop by 2 frames of
    the scene or 0.05, whichever is more (a run-to-run wobble of a frame or two is not a regression; a lost
    sequence is); each median error may grow by half, plus 0.5 cm / 0.05 deg (sub-centimetre medians wobble)."""
    slack = max(0.05, 2.0 / frames)
    return r25 - slack, r10 - slack, 1.5 * t_cm + 0.5, 1.5 * r_deg + 0.05


# scene: (min recall@(0.25 m, 2 deg), min recall@(0.10 m, 1 deg), max median t (cm), max median r (deg))
# over all query sequences, default config; precision >= 0.95 everywhere (the product's target, not a measurement).
FLOORS: dict[str, tuple[float, float, float, float]] = {s: floors(*m) for s, m in MEASURED.items()}
NO_PARALLAX = "tum-rpy"
CHEAP_CONFIGS = ["default", "sift", "accurate", "paper", "xfeat", "aliked"]


@pytest.mark.parametrize("scene", sorted(FLOORS))
def test_default_accuracy_floor(scene, default_runs) -> None:
    run = default_runs[scene]
    m = run.metrics
    r25, r10, t_cm, r_deg = FLOORS[scene]
    assert m is not None and len(run.results) == len(run.scene.sequences)
    assert m["recall_25cm_2deg"] >= r25, m
    assert m["recall_10cm_1deg"] >= r10, m
    assert m["precision_50cm_5deg"] is not None and m["precision_50cm_5deg"] >= 0.95, m
    assert m["median_t_cm_localized"] <= t_cm and m["median_r_deg_localized"] <= r_deg, m
    # every claimed frame states its accuracy; frames not claimed state none and say why
    for res in run.results:
        for fr in res.frames:
            if fr.status.is_claim:
                assert fr.accuracy_m is not None and fr.accuracy_m > 0, fr
                assert fr.accuracy_deg is not None and fr.accuracy_deg > 0, fr
            else:
                assert fr.cam_from_world is None and fr.reason, fr
    recs = [json.loads(ln) for ln in (run.out_dir / "frames.jsonl").read_text().splitlines()]
    assert len(recs) == m["frames"]
    assert sum(r["accuracy_position_m"] is not None for r in recs) == m["localized"]


def _claims_nothing(run: SceneRun) -> None:
    m = run.metrics
    assert m is not None and m["localized"] == 0 and m["pct_localized"] == 0.0, m
    assert m["median_t_cm_localized"] is None and m["precision_50cm_5deg"] is None
    for r in run.results:
        assert r.status != "localized" and r.reason and r.world_from_device is None
        for fr in r.frames:
            assert not fr.status.is_claim and fr.cam_from_world is None and fr.reason
    lines = [ln for ln in (run.out_dir / "poses.txt").read_text().splitlines() if not ln.startswith("#")]
    assert lines == []


def test_tum_rpy_claims_nothing(default_runs) -> None:
    _claims_nothing(default_runs[NO_PARALLAX])


# Scenes whose stated accuracy is known to over-cover (coverage > 0.90) under the one pooled model, with why
# (bench/README.md, issue 13): there the coverage is only bounded below (never optimistic) and by sharpness.
OVER_COVERED = {
    "tum-notexture": "queries ~10 cm from their references, few (~90) observations: its errors follow the bundle "
    "adjustment's covariance (needed factor 1.3 / 1.6), without the batch-level error that KITTI's ground-truth "
    "heading adds elsewhere (needed 2.0-3.5); one pooled factor covers all of it (bench/README.md)",
    "kitti02-street": "its references state KITTI's GPS/INS 0.02 m / 0.1 deg, one capture of unknown correlation: the "
    "stated accuracy bounds a common error and independent ones (which would tilt alignments over references 5 m "
    "apart), while its ground truth shares the references' errors along the drive (rotation 0.93, radii 1.96x the "
    "errors' 68th percentile; issue 18, bench/README.md)",
}


def test_stated_accuracy_is_a_calibrated_68_percent_radius(default_runs) -> None:
    """Issue 13's targets for the stated accuracy, default config: pooled over every dev scene's claimed frames
    the true error is within the stated radius for 60-80 % of them; on each scene with >= 10 claimed frames for
    50-90 % (position and orientation; only >= 50 % on the scenes of ``OVER_COVERED``); on every scene the
    median stated radius is at most 2x the 68th percentile of the true error (sharp) and at least half of it."""
    t_all, r_all, am_all, ad_all = [], [], [], []
    failures = []
    for scene in sorted(FLOORS):
        run = default_runs[scene]
        gt = load_groundtruth(DATA / scene)
        errs = frame_errors(predictions_from_batches(run.results), gt, run.scene.sequences)
        by = {(r.query_id, f.image_id): f for r in run.results for f in r.frames}
        t, r, am, ad = [], [], [], []
        for e in errs:
            if e.claimed:
                fr = by[(e.query_id, e.image)]
                t.append(e.t_err_m)
                r.append(e.r_err_deg)
                am.append(fr.accuracy_m)
                ad.append(fr.accuracy_deg)
        t, r, am, ad = map(np.asarray, (t, r, am, ad))
        cov_p, cov_r = float(np.mean(t <= am)), float(np.mean(r <= ad))
        sharp_p = np.median(am) / np.percentile(t, 68)
        sharp_r = np.median(ad) / np.percentile(r, 68)
        print(f"{scene}: {len(t)} claimed, coverage {cov_p:.2f} / {cov_r:.2f}, "
              f"median stated / p68 true {sharp_p:.2f} / {sharp_r:.2f}")
        if not (0.5 <= sharp_p <= 2.0 and 0.5 <= sharp_r <= 2.0):
            failures.append((scene, "sharpness", round(sharp_p, 2), round(sharp_r, 2)))
        if len(t) >= 10:
            hi = 1.0 if scene in OVER_COVERED else 0.9
            if not (0.5 <= cov_p <= hi and 0.5 <= cov_r <= hi):
                failures.append((scene, "coverage", round(cov_p, 2), round(cov_r, 2)))
        t_all += list(t)
        r_all += list(r)
        am_all += list(am)
        ad_all += list(ad)
    cov_p = float(np.mean(np.asarray(t_all) <= np.asarray(am_all)))
    cov_r = float(np.mean(np.asarray(r_all) <= np.asarray(ad_all)))
    print(f"pooled over {len(t_all)} claimed frames: coverage {cov_p:.3f} / {cov_r:.3f}")
    if not (0.60 <= cov_p <= 0.80 and 0.60 <= cov_r <= 0.80):
        failures.append(("pooled", "coverage", round(cov_p, 3), round(cov_r, 3)))
    assert not failures, failures


# recall@(0.25 m, 2 deg) each named config measured on tum-notexture (30 frames; bench/results/named_configs.json,
# bench/README.md; sift is the default's method under another name), floored like the default's scenes.
NOTEXTURE_MEASURED = {"default": 1.00, "sift": 1.00, "accurate": 1.00, "paper": 0.33, "xfeat": 1.00, "aliked": 1.00}


def _default_method(config: str) -> bool:
    """True for a named config that is the default's method under another name (today: default, sift)."""
    return load_config(config).model_dump(exclude={"name"}) == load_config("default").model_dump(exclude={"name"})


# The default's method reuses the session's default runs (no scene benched twice); the others run their own, each
# a scheduling unit of its own under pytest-xdist (conftest.OWN_UNITS).
DEFAULT_METHOD_CONFIGS = [c for c in CHEAP_CONFIGS if _default_method(c)]
OWN_METHOD_CONFIGS = [c for c in CHEAP_CONFIGS if not _default_method(c)]


@pytest.mark.parametrize("config", DEFAULT_METHOD_CONFIGS)
def test_default_method_configs_no_confident_wrong_pose(config, default_runs) -> None:
    """:func:`test_named_configs_no_confident_wrong_pose` for the configs that are the default's method: checked
    on the session's default runs of the same two scenes."""
    _no_confident_wrong_pose(config, default_runs["tum-notexture"], default_runs[NO_PARALLAX])


@pytest.mark.parametrize("config", OWN_METHOD_CONFIGS)
def test_named_configs_no_confident_wrong_pose(config, tmp_path) -> None:
    """Every named config except ``reference`` (bench only) on the texture-poor scene (precision >= 0.95, and
    its measured recall kept: a config that claims nothing does not pass) and on every sequence of the
    no-parallax trap (claims nothing): the honest-failure gates hold whatever the backend or the method."""
    loc = Localizer(load_config(config))
    run = timed_run(loc, "tum-notexture", tmp_path / "notexture")
    rpy = timed_run(loc, NO_PARALLAX, tmp_path / "rpy")
    _no_confident_wrong_pose(config, run, rpy)


def _no_confident_wrong_pose(config: str, run: SceneRun, rpy: SceneRun) -> None:
    m = run.metrics
    assert m is not None
    r25_floor = floors(30, NOTEXTURE_MEASURED[config], 0.0, 0.0, 0.0)[0]
    assert m["recall_25cm_2deg"] >= r25_floor, (config, m)
    assert m["precision_50cm_5deg"] is not None and m["precision_50cm_5deg"] >= 0.95, m
    _claims_nothing(rpy)
