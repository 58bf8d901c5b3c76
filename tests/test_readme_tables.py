"""The README's "Measured" tables are what ``bench/readme_tables.py`` generates from ``bench/results/*.json``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_readme_tables_match_the_results_json() -> None:
    r = subprocess.run([sys.executable, str(REPO / "bench" / "readme_tables.py"), "--check"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, "README.md's measured tables differ from bench/results (run python " \
        f"bench/readme_tables.py):\n{r.stdout[-4000:]}{r.stderr[-2000:]}"


def test_a_changed_result_changes_the_table(tmp_path) -> None:
    sys.path.insert(0, str(REPO / "bench"))
    try:
        import readme_tables
    finally:
        sys.path.pop(0)
    text = (REPO / "README.md").read_text()
    m = readme_tables.BLOCK.search(text)
    assert m is not None, "README.md has no generated measured block"
    import json

    report = json.loads((REPO / m.group(3)).read_text())
    scene = next(iter(report["api"]["configs"]["default"]["per_scene"]))
    report["api"]["configs"]["default"]["per_scene"][scene]["metrics"]["recall_25cm_2deg"] = 0.123456
    table = readme_tables.api_latency(report, m.group(3))
    assert "0.123" in table and table not in text
