"""The reference-cache query benchmark runs (at a tiny size) and writes its JSON report."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench" / "cache_query.py"


def test_cache_query_bench_runs_tiny(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("cache_query_bench", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "bench.json"
    assert mod.main(["--sizes", "200,800", "--queries", "10", "--baseline-queries", "3", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert [r["records"] for r in rep["results"]] == [200, 800, 200, 800]
    assert {r["layout"] for r in rep["results"]} == {"constant-density", "fixed-area"}
    assert all(r["p50_ms"] > 0 and r["full_scan_p50_ms"] > 0 for r in rep["results"])
    assert set(rep["growth"]) == {"constant-density", "fixed-area"}
    assert "records" in capsys.readouterr().out


def test_store_scaling_bench_runs_tiny(tmp_path, capsys):
    """bench/store_scaling.py at a tiny size on both backends (PostgreSQL skipped / failed in CI as the store suite)."""
    from _store_backends import PG_ADMIN_URL, require_pg

    require_pg()
    path = BENCH.parent / "store_scaling.py"
    spec = importlib.util.spec_from_file_location("store_scaling_bench", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "scaling.json"
    argv = [
        "--sizes",
        "300,1200",
        "--queries",
        "10",
        "--full-ingest",
        "20",
        "--pg-url",
        PG_ADMIN_URL,
        "--out",
        str(out),
    ]
    assert mod.main(argv) == 0
    rep = json.loads(out.read_text())
    assert [(r["backend"], r["references"]) for r in rep["results"]] == [
        ("sqlite", 300),
        ("postgres", 300),
        ("sqlite", 1200),
        ("postgres", 1200),
    ]
    # constant density: about the same number of results per query at every N, on both backends
    assert all(20 < r["results_per_query"] < 45 and r["p50_ms"] > 0 for r in rep["results"])
    assert all(r["disk_bytes_per_reference"] > 0 and r["bulk_ingest_per_s"] > 0 for r in rep["results"])
    assert set(rep["growth_loglog"]) == {"sqlite", "postgres"} and set(rep["full_ingest_per_s"]) == {
        "sqlite",
        "postgres",
    }
    assert "log-log slope" in capsys.readouterr().out
