"""Compare configurations across scenes and VIO settings: prints a table, writes JSON (and per-run outputs).

    python bench/compare.py --scenes kitti00 strecha-fountain ... --configs default paper ... \
        [--queries queries.json queries_clean.json] [--set JSON] [--limit N] --out out/compare

Each run is ``marloc bench`` (same code path); the table reports score.py's metrics and seconds per sequence.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from evaluation.bench.runner import fix_threads, run_scene
from service.localization.features.base import FeatureBackend, Features, Matches
from service.localization.pipeline import Localizer, load_config


class MemoBackend(FeatureBackend):
    """Benchmark-only wrapper: memoises extraction (by image bytes) and matching (by feature identity), so that
    configurations differing only after matching (neighbours, PnP, refinement, gates) share the feature work.
    The wrapped backend's results are returned unchanged."""

    def __init__(self, inner: FeatureBackend) -> None:
        super().__init__(inner.config)
        self.inner = inner
        self.name = inner.name
        self._feats: dict[str, Features] = {}
        self._ids: dict[int, str] = {}
        self._matches: dict[tuple[str, str], Matches] = {}

    @property
    def key(self) -> str:
        return self.inner.key

    def extract(self, image: np.ndarray) -> Features:
        h = hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest() + str(image.shape)
        if h not in self._feats:
            f = self.inner.extract(image)
            self._feats[h] = f
            self._ids[id(f)] = h
        return self._feats[h]

    def _fid(self, f: Features) -> str:
        h = self._ids.get(id(f))
        if h is None:  # features not made here (e.g. cached on a reference view): keep them alive, key by id
            h = f"ext{id(f)}"
            self._ids[id(f)] = h
            self._feats[h] = f
        return h

    def match(self, feats0: Features, feats1: Features) -> Matches:
        k = (self._fid(feats0), self._fid(feats1))
        if k not in self._matches:
            self._matches[k] = self.inner.match(feats0, feats1)
        return self._matches[k]


_MEMO: dict[str, MemoBackend] = {}


def memo_localizer(cfg) -> Localizer:
    loc = Localizer(cfg)
    memo = _MEMO.setdefault(loc.backend.key + repr(loc.backend.config), MemoBackend(loc.backend))
    loc.backend = memo
    loc.retrieval.backend = memo
    return loc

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
    ap.add_argument("--timing", action="store_true", help="no memoisation: seconds per sequence are real")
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
                    loc = Localizer(cfg) if args.timing else memo_localizer(cfg)
                    run = run_scene(args.data / scene, cfg, out, q, args.limit, progress=False, localizer=loc)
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
