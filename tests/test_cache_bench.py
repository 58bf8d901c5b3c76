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
    assert (
        mod.main(["--sizes", "200,800", "--queries", "10", "--baseline-queries", "3", "--out", str(out)]) == 0
    )
    rep = json.loads(out.read_text())
    assert [r["records"] for r in rep["results"]] == [200, 800, 200, 800]
    assert {r["layout"] for r in rep["results"]} == {"constant-density", "fixed-area"}
    assert all(r["p50_ms"] > 0 and r["full_scan_p50_ms"] > 0 for r in rep["results"])
    assert set(rep["growth"]) == {"constant-density", "fixed-area"}
    assert "records" in capsys.readouterr().out
