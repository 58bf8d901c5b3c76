"""The default config on real scenes of ../shared/data (skipped when absent): strecha-fountain and the tum-rpy trap.

Kept to ~20 s on a loaded 2-core box: strecha-fountain's 2 sequences x 4 frames and 2 of tum-rpy's 6 sequences.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from service.localization.bench.runner import run_scene
from service.localization.pipeline import Localizer, load_config

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

pytestmark = [
    pytest.mark.shared_data,
    pytest.mark.skipif(not DATA.is_dir(), reason=f"real scenes need ../shared/data ({DATA} is absent)"),
]


@pytest.fixture(scope="module")
def localizer() -> Localizer:
    return Localizer(load_config("default"))


def _run(localizer: Localizer, scene: str, out: Path, limit: int | None):
    if not (DATA / scene).is_dir():
        pytest.skip(f"{DATA / scene} is absent")
    t0 = time.perf_counter()
    run = run_scene(DATA / scene, localizer.config, out, limit=limit, progress=False, localizer=localizer)
    seconds = time.perf_counter() - t0
    print(f"{scene}: {seconds:.1f} s for {len(run.results)} sequences; metrics {run.metrics}")
    return run


def test_strecha_fountain_default_config(localizer, tmp_path) -> None:
    run = _run(localizer, "strecha-fountain", tmp_path, None)
    m = run.metrics
    assert m is not None and m["frames"] == 8 and len(run.results) == 2
    assert m["localized"] >= 6, m
    assert m["median_t_cm_localized"] <= 6.0, m
    assert m["median_r_deg_localized"] <= 0.5, m
    assert m["precision_50cm_5deg"] == 1.0, m  # no wrong claim
    assert all(r.status == "localized" for r in run.results), [r.reason for r in run.results]


def test_tum_rpy_claims_nothing(localizer, tmp_path) -> None:
    run = _run(localizer, "tum-rpy", tmp_path, 2)
    m = run.metrics
    assert m is not None and m["frames"] == 20 and len(run.results) == 2
    assert m["localized"] == 0 and m["pct_localized"] == 0.0, m
    assert m["median_t_cm_localized"] is None and m["precision_50cm_5deg"] is None
    for r in run.results:
        assert r.status != "localized" and r.reason and r.world_from_device is None
        for fr in r.frames:
            assert not fr.status.is_claim and fr.cam_from_world is None and fr.reason
    lines = [ln for ln in (tmp_path / "poses.txt").read_text().splitlines() if not ln.startswith("#")]
    assert lines == []
