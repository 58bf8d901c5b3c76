"""The README's "Measured" tables, generated from ``bench/results/*.json`` (never typed by hand).

A generated block in ``README.md`` is opened by a marker naming its source and closed by an end marker::

    <!-- measured: api-latency bench/results/latency_accuracy.json config=default -->
    ... (generated) ...
    <!-- end measured -->

``python bench/readme_tables.py`` rewrites every block from its JSON; ``--check`` exits 1 (and prints a diff)
when the README differs from what the JSON gives (tests/test_readme_tables.py runs it).

Kinds: ``api-latency`` -- ``bench/latency.py``'s API section: per scene, % localized, recall@(0.25 m, 2 deg),
median errors of the claimed frames, precision@(0.5 m, 5 deg), median / p95 seconds per request.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
BLOCK = re.compile(r"(<!-- measured: (\S+) (\S+)((?: \S+=\S+)*) -->\n)(.*?)(<!-- end measured -->)", re.S)


def _fmt(v: float | None, digits: int) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def api_latency(report: dict, source: str, config: str = "default") -> str:
    """The table of one config of a ``bench/latency.py`` report (its ``api`` section)."""
    c = report["api"]["configs"][config]
    m = report.get("machine", {})
    load = m.get("load_avg", [None])[0]
    lines = [
        f"`python bench/latency.py` ({report['created'][:10]}, config `{c['config_name']}` "
        f"{c['config_hash']}, {c['workers']} workers, {m.get('cpu_count')}-core machine at load "
        f"{_fmt(load, 2)}; commit {report.get('code', {}).get('commit', '?')[:8]}; from `{source}`):",
        "",
        "| scene | sequences | % localized | recall@(0.25 m, 2°) | median t (cm) / r (°) | precision@(0.5 m, 5°) "
        "| median / p95 request s |",
        "|---|---|---|---|---|---|---|",
    ]
    for scene, s in c["per_scene"].items():
        met, sec = s["metrics"], s["seconds_per_batch"]
        lines.append(
            f"| {scene} | {s['sequences']} | {_fmt(met['pct_localized'], 1)} | {_fmt(met['recall_25cm_2deg'], 3)} "
            f"| {_fmt(met['median_t_cm_localized'], 2)} / {_fmt(met['median_r_deg_localized'], 2)} "
            f"| {_fmt(met['precision_50cm_5deg'], 2)} | {_fmt(sec['median'], 2)} / {_fmt(sec['p95'], 2)} |"
        )
    return "\n".join(lines) + "\n"


KINDS: dict[str, Callable[..., str]] = {"api-latency": api_latency}


def render(text: str) -> str:
    """``text`` (the README) with every generated block rewritten from its source."""

    def one(m: re.Match) -> str:
        kind, source, opts = m.group(2), m.group(3), m.group(4)
        kwargs = dict(kv.split("=", 1) for kv in opts.split())
        report = json.loads((REPO / source).read_text())
        return m.group(1) + KINDS[kind](report, source, **kwargs) + m.group(6)

    return BLOCK.sub(one, text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when README.md differs from the generated tables")
    args = ap.parse_args(argv)
    text = README.read_text()
    if not BLOCK.search(text):
        print("README.md has no '<!-- measured: ... -->' block", file=sys.stderr)
        return 1
    new = render(text)
    if args.check:
        if new != text:
            sys.stdout.writelines(difflib.unified_diff(text.splitlines(True), new.splitlines(True), "README.md",
                                                       "generated"))
            return 1
        return 0
    README.write_text(new)
    print(f"wrote {README}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
