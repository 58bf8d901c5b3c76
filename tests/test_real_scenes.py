"""Accuracy floors on every real dev scene of ../shared/data (skipped when absent), default config, noisy VIO;
the stated accuracy's coverage; the cheap named configs on the texture-poor and the no-parallax scenes.

Floors sit just below the values measured with ``bench/accuracy.py`` (bench/README.md, "Accuracy per scene x
config"): a collapse on any scene fails CI. The default's runs are shared between the tests of this module (each
test still runs its scenes itself when alone). The default on all seven scenes took 66 s of CPU (4 min wall on
the shared VM at load ~20); the other configs on tum-notexture and 2 tum-rpy sequences took 19 min wall at that
load (xfeat and aliked dominate: ~6.5 / 3.4 s per sequence on an idle 2-core box per issue 13, so a few minutes
in CI); ``reference`` (static LightGlue) is measured in ``bench/`` only.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from evaluation.bench.runner import SceneRun, run_scene
from evaluation.metrics import frame_errors
from service.localization.io.results import predictions_from_batches
from service.localization.io.scene import load_groundtruth
from service.localization.pipeline import Localizer, load_config

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

pytestmark = [
    pytest.mark.shared_data,
    pytest.mark.skipif(not DATA.is_dir(), reason=f"real scenes need ../shared/data ({DATA} is absent)"),
]

# scene: (min recall@(0.25 m, 2 deg), min recall@(0.10 m, 1 deg), max median t (cm), max median r (deg))
# over all query sequences, default config; precision >= 0.95 everywhere.
# kitti02-street's recall@(10 cm, 1 deg) floor was lowered 0.65 -> 0.58 when ``refinement.ba_tracks`` became the
# default (measured 0.71 -> 0.61, its recall@(25 cm, 2 deg) stays 1.00, the issue-13 target there being >= 0.90):
# the same change lifted kitti00 0.76 -> 0.81 and tum-notexture 0.73 -> 1.00 (bench/README.md, issue 13).
FLOORS: dict[str, tuple[float, float, float, float]] = {
    "kitti00": (0.92, 0.79, 7.0, 0.30),
    "kitti02-street": (0.95, 0.58, 9.0, 0.30),
    "strecha-fountain": (1.00, 1.00, 1.5, 0.10),
    "strecha-herzjesus": (0.90, 0.85, 3.0, 0.15),
    "tum-longoffice": (1.00, 1.00, 1.5, 0.30),
    "tum-notexture": (0.95, 0.95, 2.5, 0.40),
}
NO_PARALLAX = "tum-rpy"
CHEAP_CONFIGS = ["default", "sift", "accurate", "paper", "xfeat", "aliked"]


@pytest.fixture(scope="module")
def localizer() -> Localizer:
    return Localizer(load_config("default"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, SceneRun]:
    """Default-config runs per scene, filled on first use (shared by the tests of this module)."""
    return {}


def _run(localizer: Localizer, scene: str, out: Path, limit: int | None = None) -> SceneRun:
    if not (DATA / scene).is_dir():
        pytest.skip(f"{DATA / scene} is absent")
    t0 = time.perf_counter()
    run = run_scene(DATA / scene, localizer.config, out, limit=limit, progress=False, localizer=localizer)
    m = run.metrics or {}
    keys = ("recall_10cm_1deg", "recall_25cm_2deg", "precision_50cm_5deg", "median_t_cm_localized")
    print(f"{scene} [{localizer.config.name}]: {time.perf_counter() - t0:.1f} s, {len(run.results)} sequences, "
          + ", ".join(f"{k} {m.get(k)}" for k in keys))
    return run


def _default_run(runs: dict[str, SceneRun], localizer: Localizer, scene: str, tmp_path_factory) -> SceneRun:
    if scene not in runs:
        runs[scene] = _run(localizer, scene, tmp_path_factory.mktemp(scene))
    return runs[scene]


@pytest.mark.parametrize("scene", sorted(FLOORS))
def test_default_accuracy_floor(scene, localizer, runs, tmp_path_factory) -> None:
    run = _default_run(runs, localizer, scene, tmp_path_factory)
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


def test_tum_rpy_claims_nothing(localizer, runs, tmp_path_factory) -> None:
    _claims_nothing(_default_run(runs, localizer, NO_PARALLAX, tmp_path_factory))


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


def test_stated_accuracy_is_a_calibrated_68_percent_radius(localizer, runs, tmp_path_factory) -> None:
    """Issue 13's targets for the stated accuracy, default config: pooled over every dev scene's claimed frames
    the true error is within the stated radius for 60-80 % of them; on each scene with >= 10 claimed frames for
    50-90 % (position and orientation; only >= 50 % on the scenes of ``OVER_COVERED``); on every scene the
    median stated radius is at most 2x the 68th percentile of the true error (sharp) and at least half of it."""
    t_all, r_all, am_all, ad_all = [], [], [], []
    failures = []
    for scene in sorted(FLOORS):
        run = _default_run(runs, localizer, scene, tmp_path_factory)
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


@pytest.mark.parametrize("config", CHEAP_CONFIGS)
def test_named_configs_no_confident_wrong_pose(config, tmp_path) -> None:
    """Every named config except ``reference`` (bench only) on the texture-poor scene (precision >= 0.95) and on
    the no-parallax trap (claims nothing): the honest-failure gates hold whatever the backend or the method."""
    loc = Localizer(load_config(config))
    run = _run(loc, "tum-notexture", tmp_path / "notexture")
    m = run.metrics
    assert m is not None
    if m["localized"]:
        assert m["precision_50cm_5deg"] >= 0.95, m
    _claims_nothing(_run(loc, NO_PARALLAX, tmp_path / "rpy", limit=2))
