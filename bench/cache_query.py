"""Reference cache query benchmark: radius-query latency as the store grows (10^3, 10^4, 10^5 records).

The index part needs no images: the store is filled with synthetic records (placeholder image hashes, no
files) through ``SQLiteReferenceStore._bulk_insert_index_only``. Two layouts:

- ``constant-density`` (the scaling claim): N records uniformly over a square whose area grows with N
  (``--density`` records per km², default 1000, i.e. dense street-level coverage), so a query of fixed radius
  returns about the same number of records at every N; latency must grow sublinearly (ideally ~log N).
- ``fixed-area``: N records in a fixed square (``--area-km``), so results per query grow with N (reported for
  completeness).

For each, ``query_radius`` (R*Tree candidates, exact haversine filter, nearest-first, full records of the
first page) is timed on ``--queries`` random centres, against a baseline full scan over the exact columns
without the index. Prints a table and writes JSON (``--out``).

    python bench/cache_query.py --out bench/out/cache_query.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reference_cache.backends.sqlite import SQLiteReferenceStore  # noqa: E402
from service import geodesy  # noqa: E402

LAT0, LON0 = 47.3769, 8.5417
M_PER_DEG_LAT = 111_132.0


def _points(n: int, side_m: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    lat = LAT0 + rng.uniform(-side_m / 2, side_m / 2, n) / M_PER_DEG_LAT
    lon = LON0 + rng.uniform(-side_m / 2, side_m / 2, n) / (M_PER_DEG_LAT * math.cos(math.radians(LAT0)))
    return lat, lon


def _fill(root: Path, n: int, side_m: float, seed: int) -> SQLiteReferenceStore:
    store = SQLiteReferenceStore(root, fsync=False)
    rng = np.random.default_rng(seed)
    lat, lon = _points(n, side_m, rng)
    chunk = 20_000
    for i in range(0, n, chunk):
        store._bulk_insert_index_only(
            [(f"bench/{j}", float(lat[j]), float(lon[j]), 400.0) for j in range(i, min(n, i + chunk))]
        )
    return store


def _full_scan(store: SQLiteReferenceStore, lat: float, lon: float, radius_m: float) -> int:
    """Baseline without the index: exact columns, every row."""
    rows = store._conn().execute("SELECT rid, lat, lon FROM refs").fetchall()
    a = np.array(rows, dtype=np.float64).reshape(-1, 3)
    d = geodesy.great_circle_distance_m(lat, lon, a[:, 1], a[:, 2])
    return int(np.count_nonzero(d <= radius_m))


def _time_queries(store, centres, radius_m: float, limit: int, fn: str) -> tuple[list[float], list[int]]:
    lat_ms, counts = [], []
    for la, lo in centres:
        t0 = time.perf_counter()
        if fn == "index":
            page = store.query_radius(float(la), float(lo), radius_m, limit=limit)
            n = page.total
        else:
            n = _full_scan(store, float(la), float(lo), radius_m)
        lat_ms.append((time.perf_counter() - t0) * 1000)
        counts.append(n)
    return lat_ms, counts


def run(
    sizes: list[int],
    queries: int,
    radius_m: float,
    limit: int,
    density: float,
    area_km: float,
    baseline_queries: int,
    seed: int,
    layouts: list[str],
) -> dict:
    results = []
    with tempfile.TemporaryDirectory(prefix="marloc-bench-cache-") as tmp:
        for layout in layouts:
            for n in sizes:
                side = math.sqrt(n / density) * 1000.0 if layout == "constant-density" else area_km * 1000.0
                t0 = time.perf_counter()
                store = _fill(Path(tmp) / f"{layout}-{n}", n, side, seed)
                fill_s = time.perf_counter() - t0
                rng = np.random.default_rng(seed + 1)
                inner = max(side - 2 * radius_m, side * 0.5)
                centres = np.stack(_points(queries, inner, rng), axis=1)
                store.query_radius(LAT0, LON0, radius_m, limit=limit)  # warm the page cache
                lat_ms, counts = _time_queries(store, centres, radius_m, limit, "index")
                base_ms, base_counts = _time_queries(
                    store, centres[:baseline_queries], radius_m, limit, "scan"
                )
                assert counts[: len(base_counts)] == base_counts, "index query disagrees with the full scan"
                row = {
                    "layout": layout,
                    "records": n,
                    "side_m": round(side, 1),
                    "fill_s": round(fill_s, 3),
                    "queries": queries,
                    "radius_m": radius_m,
                    "mean_results": round(statistics.fmean(counts), 2),
                    "p50_ms": round(float(np.percentile(lat_ms, 50)), 4),
                    "p95_ms": round(float(np.percentile(lat_ms, 95)), 4),
                    "mean_ms": round(statistics.fmean(lat_ms), 4),
                    "full_scan_p50_ms": round(float(np.percentile(base_ms, 50)), 4),
                }
                results.append(row)
                store.close()
                print(
                    f"{layout:<17} {n:>8} {row['mean_results']:>8.1f} {row['p50_ms']:>9.3f} "
                    f"{row['p95_ms']:>9.3f} "
                    f"{row['full_scan_p50_ms']:>12.3f} {fill_s:>8.2f}",
                    flush=True,
                )
    growth = {}
    for layout in layouts:
        rows = [r for r in results if r["layout"] == layout]
        if len(rows) >= 2:
            x = np.log([r["records"] for r in rows])
            growth[layout] = {
                "index_p50_exponent": round(
                    float(np.polyfit(x, np.log([r["p50_ms"] for r in rows]), 1)[0]), 3
                ),
                "full_scan_p50_exponent": round(
                    float(np.polyfit(x, np.log([r["full_scan_p50_ms"] for r in rows]), 1)[0]), 3
                ),
            }
    return {
        "benchmark": "reference_cache.query_radius",
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
        },
        "settings": {
            "sizes": sizes,
            "queries": queries,
            "radius_m": radius_m,
            "limit": limit,
            "density_per_km2": density,
            "fixed_area_km": area_km,
            "seed": seed,
        },
        "results": results,
        "growth": growth,
        "note": "latency ~ N^exponent from a log-log fit over the sizes; < 1 is sublinear",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,10000,100000", help="comma-separated record counts")
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument(
        "--baseline-queries", type=int, default=20, help="queries timed for the full-scan baseline"
    )
    ap.add_argument("--radius", type=float, default=100.0, help="query radius (m)")
    ap.add_argument("--limit", type=int, default=50, help="page size (records fetched per query)")
    ap.add_argument("--density", type=float, default=1000.0, help="records per km² (constant-density layout)")
    ap.add_argument("--area-km", type=float, default=5.0, help="side of the fixed-area layout (km)")
    ap.add_argument("--layouts", default="constant-density,fixed-area")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the JSON report here")
    a = ap.parse_args(argv)
    sizes = [int(float(s)) for s in a.sizes.split(",") if s]
    layouts = [s for s in a.layouts.split(",") if s]
    for lay in layouts:
        if lay not in ("constant-density", "fixed-area"):
            ap.error(f"unknown layout {lay!r}")
    print(
        f"{'layout':<17} {'records':>8} {'results':>8} {'p50 ms':>9} {'p95 ms':>9} "
        f"{'scan p50 ms':>12} {'fill s':>8}"
    )
    rep = run(
        sizes,
        a.queries,
        a.radius,
        a.limit,
        a.density,
        a.area_km,
        min(a.baseline_queries, a.queries),
        a.seed,
        layouts,
    )
    for lay, g in rep["growth"].items():
        print(
            f"{lay}: index latency ~ N^{g['index_p50_exponent']}, full scan ~ N^{g['full_scan_p50_exponent']}"
        )
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(rep, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
