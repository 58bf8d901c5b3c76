"""What the stated reference pose sigmas cost on the data path (issue 18 part 1).

1. ``to_reference_views`` as the worker calls it (lazy views, no features read), per batch's reference set:
   the same records once stating nothing and once stating sigmas and a capture (the rotation of both sigmas into
   the work frame, :func:`reference_cache.ingest.world_sigmas`). Side by side in one run, alternating, on one store.
2. The upgrade of a schema-1 SQLite store when opened by this code (``ALTER TABLE ... ADD COLUMN`` x 7 in the
   schema transaction): a store of N references (index-only rows) turned into schema 1, then opened.

    nice -n 10 python bench/reference_sigmas.py --out bench/results/reference_sigmas.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _cache_helpers import encode, textured_image, upload_meta  # noqa: E402

from reference_cache.backends.rows import SIGMA_COLUMNS  # noqa: E402
from reference_cache.ingest import ingest_upload, to_reference_views  # noqa: E402
from reference_cache.stores import open_store  # noqa: E402

LAT0, LON0, H0 = 47.3769, 8.5417, 430.0


def views_timing(n_refs: int, repeats: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        store = open_store(Path(d) / "c")
        img = encode(textured_image(160, 120, 1))
        rng = np.random.default_rng(0)
        plain, stated = [], []
        for i in range(n_refs):
            lat, lon = LAT0 + rng.uniform(-2e-3, 2e-3), LON0 + rng.uniform(-3e-3, 3e-3)
            plain.append(ingest_upload(store, img, upload_meta(f"p{i}", lat=lat, lon=lon), backends=[]))
            meta = upload_meta(f"s{i}", lat=lat, lon=lon, position_sigma_m=[0.5, 0.5, 1.0])
            meta.update(orientation_sigma_deg=[1.0, 1.0, 2.0], capture_id=f"drive{i % 3}")
            stated.append(ingest_upload(store, img, meta, backends=[]))
        t = {"plain": [], "stated": []}
        for _ in range(repeats):  # alternating, so drift of a shared machine hits both alike
            for name, recs in (("plain", plain), ("stated", stated)):
                t0 = time.perf_counter()
                to_reference_views(store, recs, (LAT0, LON0, H0), None, eager=False)
                t[name].append(time.perf_counter() - t0)
        store.close()
    med = {k: float(np.median(v)) for k, v in t.items()}
    return {
        "references": n_refs,
        "repeats": repeats,
        "median_ms": {k: round(1000 * v, 3) for k, v in med.items()},
        "us_per_reference": {k: round(1e6 * v / n_refs, 2) for k, v in med.items()},
        "ratio_stated_over_plain": round(med["stated"] / med["plain"], 3),
    }


def upgrade_timing(n_refs: int) -> dict:
    import sqlite3

    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "c"
        store = open_store(root)
        rng = np.random.default_rng(1)
        t0 = time.perf_counter()
        store._bulk_insert_index_only(
            (f"x{i}", LAT0 + rng.uniform(-0.05, 0.05), LON0 + rng.uniform(-0.05, 0.05), H0) for i in range(n_refs)
        )
        fill_s = time.perf_counter() - t0
        store.close()
        with sqlite3.connect(root / "cache.sqlite") as c:  # schema 1: the layout before the sigma columns
            for name, _ in SIGMA_COLUMNS:
                c.execute(f"ALTER TABLE refs DROP COLUMN {name}")
            c.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
        t0 = time.perf_counter()
        store = open_store(root)
        open_s = time.perf_counter() - t0
        version = store.stats()["schema_version"]
        t0 = time.perf_counter()
        store.close()
        store = open_store(root)
        reopen_s = time.perf_counter() - t0
        hits = store.query_radius(LAT0, LON0, 200.0, limit=50).records
        assert all(r.position_sigma_m is None for r in hits)
        store.close()
    return {
        "references": n_refs,
        "fill_s": round(fill_s, 2),
        "open_with_upgrade_s": round(open_s, 4),
        "open_upgraded_s": round(reopen_s, 4),
        "schema_version_after": version,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results/reference_sigmas.json"))
    ap.add_argument("--repeats", type=int, default=41)
    args = ap.parse_args()
    views = [views_timing(n, args.repeats) for n in (54, 500)]
    upgrades = [upgrade_timing(n) for n in (1_000, 100_000)]
    print(f"{'refs':>6} {'plain ms':>9} {'stated ms':>10} {'us/ref plain':>13} {'us/ref stated':>14} {'ratio':>6}")
    for v in views:
        m, u = v["median_ms"], v["us_per_reference"]
        print(
            f"{v['references']:>6} {m['plain']:>9.3f} {m['stated']:>10.3f} {u['plain']:>13.2f} {u['stated']:>14.2f} "
            f"{v['ratio_stated_over_plain']:>6.3f}"
        )
    print(f"\n{'refs':>8} {'fill s':>7} {'open+upgrade s':>15} {'open again s':>13}")
    for u in upgrades:
        print(
            f"{u['references']:>8} {u['fill_s']:>7.2f} {u['open_with_upgrade_s']:>15.4f} "
            f"{u['open_upgraded_s']:>13.4f}"
        )
    out = {
        "to_reference_views": views,
        "schema_upgrade_sqlite": upgrades,
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
