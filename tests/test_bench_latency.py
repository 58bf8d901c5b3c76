"""``bench/latency.py --quick`` runs and writes a sane JSON report (no timing assertions).

With ``../shared/data`` present it runs the API part (``marloc serve`` + one dev scene, one sequence) and the tiny
synthetic sweep; without it only the sweep (``--quick --sweep``), and the API checks are skipped (a failure in CI).
The API answer must also be right: tum-longoffice's first sequence (7 frames) is localized entirely by the default
config (recall@(25 cm, 2 deg) 1.00 measured on every sequence: tests/test_real_scenes.py, bench/results/); the floor
allows one frame of the seven to drop (>= 6/7).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench" / "latency.py"
SHARED_DATA = REPO.parent / "shared" / "data"
QUICK_SCENE = SHARED_DATA / "tum-longoffice"
HAVE_DATA = (QUICK_SCENE / "references.txt").exists()


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("latency") / "latency.json"
    cmd = [sys.executable, str(BENCH), "--quick", "--out", str(out)]
    if not HAVE_DATA:
        cmd.append("--sweep")  # the sweep needs no shared data
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "wrote" in proc.stdout
    return json.loads(out.read_text())


def _positive(v: Any) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


def test_report_header(report: dict[str, Any]) -> None:
    assert report["benchmark"] == "latency" and report["quick"] is True
    m = report["machine"]
    assert m["cpu_count"] >= 1 and m["platform"]


def test_sweep_section(report: dict[str, Any]) -> None:
    sw = report["sweep"]
    assert sw is not None
    rows = sw["batches"]["rows"]
    assert rows and all(_positive(r["seconds"]["median"]) for r in rows)
    assert all(r["frames"] >= 1 and r["k"] >= 1 and 0 <= r["claimed"] <= r["frames"] for r in rows)
    assert all("total" in r["stage_medians"] for r in rows)
    cs = sw["candidate_selection"]
    sizes = [r["records"] for r in cs["rows"]]
    assert len(sizes) >= 2 and sizes == sorted(sizes)
    for r in cs["rows"]:
        assert r["area_refs"] >= 1
        assert all(_positive(r[k]) for k in ("references_ms", "views_ms", "select_ms", "total_ms", "cold_ms"))
    assert set(cs["loglog_slope_vs_records"]) == {"references", "views", "select", "total"}
    assert all(v is None or math.isfinite(v) for v in cs["loglog_slope_vs_records"].values())


# tum-longoffice's first sequence: 7 frames, all within (25 cm, 2 deg) when measured; one may drop.
LONGOFFICE_FLOOR = 6 / 7 - 1e-9


@pytest.mark.shared_data("tum-longoffice")
def test_api_section(report: dict[str, Any]) -> None:
    api = report["api"]
    assert api is not None and list(api["configs"]) == ["default"]
    c = api["configs"]["default"]
    assert c["errors"] == 0 and c["requests"] == 1
    assert c["config_name"] == "default" and isinstance(c["config_hash"], str) and c["config_hash"]
    assert _positive(c["seconds_per_batch"]["median"]) and _positive(c["seconds_per_batch"]["p95"])
    for key in ("features", "pipeline", "total"):
        assert _positive(c["stage_medians"][key]), key
    assert c["worker_peak_rss_mb"] and all(_positive(v) for v in c["worker_peak_rss_mb"].values())
    assert _positive(c["server_peak_rss_mb"])
    ((name, scene),) = c["per_scene"].items()
    assert name == "tum-longoffice" and scene["sequences"] == 1
    assert LONGOFFICE_FLOOR <= scene["recall_25cm_2deg"] <= 1.0, scene
    assert LONGOFFICE_FLOOR <= scene["fraction_localized"] <= 1.0, scene
    assert _positive(scene["seconds_per_batch"]["median"])
    assert Path(scene["poses"]).exists()
    cmp = api["comparison"]
    assert cmp["baseline"] == "default" and cmp["configs"]["default"]["ratio_to_baseline"] == 1.0
