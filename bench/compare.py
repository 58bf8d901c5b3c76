"""Compare configurations across scenes and VIO settings: prints a table, writes JSON (and per-run outputs).

    python bench/compare.py --scenes kitti00 strecha-fountain ... --configs default paper ... \
        [--queries queries.json queries_clean.json] [--set JSON] [--limit N] --out out/compare

Each run is ``marloc bench`` (same code path); the table reports score.py's metrics and seconds per sequence.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from service.localization.bench.runner import fix_threads, run_scene
from service.localization.pipeline import load_config

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
COLS = [
    ("pct_localized", "loc%", "{:.0f}"),
    ("recall_10cm_1deg", "R@10cm1°", "{:.2f}"),
    ("recall_25cm_2deg", "R@25cm2°", "{:.2f}"),
    ("recall_50cm_5deg", "R@50cm5°", "{:.2f}"),
    ("median_t_cm_localized", "med cm", "{:.1f}"),
    ("median_r_deg_localized", "med °", "{:.2f}"),
    ("precision_50cm_5deg", "prec", "{:.2f}"),
    ("seconds_per_sequence_median", "s/seq", "{:.1f}"),
]


def fmt(v, f: str) -> str:
    return "—" if v is None else f.format(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument(
        "--scenes", nargs="+", default=["kitti00", "strecha-fountain", "strecha-herzjesus", "tum-longoffice", "tum-rpy"]
    )
    ap.add_argument("--configs", nargs="+", default=["default"])
    ap.add_argument("--queries", nargs="+", default=["queries.json"])
    ap.add_argument("--set", default=None, help="JSON overrides applied to every config")
    ap.add_argument(
        "--variants", default=None, help="JSON {label: overrides}: extra runs of each config with these overrides"
    )
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--out", type=Path, default=Path("out/compare"))
    args = ap.parse_args()
    fix_threads(2)
    base_over = json.loads(args.set) if args.set else None
    variants = json.loads(args.variants) if args.variants else {"": None}
    rows = []
    for cname in args.configs:
        for vlabel, vover in variants.items():
            cfg = load_config(cname, base_over)
            cfg = cfg.merged(vover) if vover else cfg
            label = cname + (f"+{vlabel}" if vlabel else "")
            for q in args.queries:
                for scene in args.scenes:
                    out = args.out / f"{label}" / q.replace(".json", "") / scene
                    t0 = time.perf_counter()
                    run = run_scene(args.data / scene, cfg, out, q, args.limit, progress=False)
                    rep = json.loads((out / "metrics.json").read_text())
                    row = {"config": label, "queries": q, "scene": scene, "wall_s": time.perf_counter() - t0}
                    row.update({k: rep.get(k) for k, _, _ in COLS})
                    rows.append(row)
                    print(" | ".join([label, q, scene] + [fmt(row[k], f) for k, _, f in COLS]), flush=True)
                    del run
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "compare.json").write_text(json.dumps(rows, indent=1))
    header = "| config | queries | scene | " + " | ".join(h for _, h, _ in COLS) + " |"
    lines = [header, "|" + "---|" * (3 + len(COLS))]
    for r in rows:
        lines.append(
            "| " + " | ".join([r["config"], r["queries"], r["scene"]] + [fmt(r[k], f) for k, _, f in COLS]) + " |"
        )
    table = "\n".join(lines)
    (args.out / "compare.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
