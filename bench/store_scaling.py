"""Reference store scaling, SQLite vs PostgreSQL/PostGIS side by side: radius-query latency (p50/p95), ingest rate
and disk per reference at 10^4, 10^5 and 10^6 references, and the log-log slope of query time vs N at constant
density (the area grows with N, so every query returns about the same number of references).

A benchmark tool, not part of the service. What each synthetic row carries: a complete ``refs`` row (id,
source/source_id, PINHOLE 640x480 camera, lat/lon/h, the ENU and ECEF pose columns, placeholder image hash,
empty attribution/extra, timestamps; PostGIS also its generated ``geography`` point) and its spatial index entry
(R*Tree / GiST) -- no image, no features, no blobs (an index-scaling benchmark: the blob bytes are the same on
both backends and do not enter the index). Rows go in through ``_bulk_insert_index_only`` (SQLite: one
transaction of INSERTs; PostgreSQL: COPY), which is the "bulk ingest rate". The "full ingest rate" is
``put_many`` of complete references (a 2 KB image blob each, no features) in batches of 50, the path an import
takes, on a fresh store.

Queries: ``query_radius(lat, lon, --radius)`` at ``--queries`` random centres inside the area, ``limit=50`` (what
the service asks for: candidates from the index, exact haversine filter, nearest first, the page's full records).
Disk: SQLite = the database files; PostgreSQL = ``pg_total_relation_size`` of the tables (indexes and TOAST
included). Each database is created for the run and dropped after it.

    nice -n 10 python bench/store_scaling.py --sizes 10000,100000,1000000 --out bench/out/store_scaling.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sqlite3
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reference_cache.store import NewReference  # noqa: E402
from reference_cache.stores import open_store  # noqa: E402
from service.localization.camera import Camera  # noqa: E402

LAT0, LON0 = 47.3769, 8.5417
M_PER_DEG_LAT = 111_132.0
VERSIONS: dict[str, str] = {}


def _points(n: int, side_m: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    lat = LAT0 + rng.uniform(-side_m / 2, side_m / 2, n) / M_PER_DEG_LAT
    lon = LON0 + rng.uniform(-side_m / 2, side_m / 2, n) / (M_PER_DEG_LAT * math.cos(math.radians(LAT0)))
    return lat, lon


def _open(kind: str, tmp: Path, admin_url: str) -> tuple[object, object]:
    """(store, cleanup) of an empty store of ``kind``."""
    if kind == "sqlite":
        root = tmp / f"sqlite-{uuid.uuid4().hex[:8]}"
        return open_store(root, fsync=False), lambda: None
    from reference_cache.backends import pg

    name = "marloc_bench_" + uuid.uuid4().hex[:10]
    url = pg.create_database(admin_url, name)
    store = open_store(url)
    c = store._conn()
    VERSIONS["postgres"] = c.execute("SHOW server_version").fetchone()[0]
    VERSIONS["postgis"] = c.execute("SELECT postgis_lib_version()").fetchone()[0]
    return store, lambda: (store.close(), pg.drop_database(admin_url, name))


def _disk_bytes(store) -> int:
    return int(store.stats()["database_bytes"])


def _fill(store, n: int, side_m: float, seed: int) -> float:
    rng = np.random.default_rng(seed)
    lat, lon = _points(n, side_m, rng)
    t0 = time.perf_counter()  # one bulk load (SQLite: executemany in one transaction; PostgreSQL: COPY + index)
    store._bulk_insert_index_only((f"bench/{j}", float(lat[j]), float(lon[j]), 400.0) for j in range(n))
    if hasattr(store, "db"):  # what autovacuum does after a load; SQLite's service never runs ANALYZE
        store._conn().execute("ANALYZE refs")
    return time.perf_counter() - t0


def _queries(store, n_q: int, side_m: float, radius_m: float, seed: int) -> tuple[list[float], list[int]]:
    rng = np.random.default_rng(seed + 1)
    lat, lon = _points(n_q, side_m * 0.9, rng)
    for i in range(min(10, n_q)):  # warm caches (first queries pay page faults)
        store.query_radius(float(lat[i]), float(lon[i]), radius_m, limit=50)
    ms, hits = [], []
    for la, lo in zip(lat, lon, strict=True):
        t0 = time.perf_counter()
        page = store.query_radius(float(la), float(lo), radius_m, limit=50)
        ms.append((time.perf_counter() - t0) * 1000)
        hits.append(page.total)
    return ms, hits


def _pg_server_ms(store, n_q: int, side_m: float, radius_m: float, seed: int) -> float | None:
    """PostgreSQL only: median server-side execution time (EXPLAIN ANALYZE) of the GiST candidate query -- the
    index's own cost, without the client round trips that dominate on a loaded machine."""
    if not hasattr(store, "db"):
        return None
    rng = np.random.default_rng(seed + 2)
    lat, lon = _points(n_q, side_m * 0.9, rng)
    c, ms = store._conn(), []
    for la, lo in zip(lat, lon, strict=True):
        plan = c.execute(
            "EXPLAIN (ANALYZE, FORMAT JSON) SELECT rid, lat, lon FROM refs WHERE "
            "ST_DWithin(geog, geography(ST_SetSRID(ST_MakePoint(?, ?), 4326)), ?, false)",
            (float(lo), float(la), radius_m * 1.001 + 1.0),
        ).fetchone()[0]
        ms.append(float(plan[0]["Execution Time"]))
    return round(float(np.median(ms)), 3)


def _full_ingest_rate(kind: str, tmp: Path, admin_url: str, n: int) -> float:
    """References/s of put_many (50 per batch) of complete references with a 2 KB image blob, no features."""
    store, cleanup = _open(kind, tmp, admin_url)
    try:
        cam = Camera.pinhole(500, 500, 319.5, 239.5, 640, 480)
        rng = np.random.default_rng(7)
        refs = [
            NewReference(
                source="upload",
                source_id=f"full/{i}",
                camera=cam,
                lat=LAT0 + i * 1e-6,
                lon=LON0,
                h=400.0,
                q_enu_from_cam=[1, 0, 0, 0],
                image_bytes=rng.bytes(2048),
                image_format="jpeg",
            )
            for i in range(n)
        ]
        t0 = time.perf_counter()
        for i in range(0, n, 50):
            store.put_many(refs[i : i + 50])
        return n / (time.perf_counter() - t0)
    finally:
        cleanup()


def _slope(ns: list[int], ys: list[float]) -> float | None:
    if len(ns) < 2 or min(ys) <= 0:
        return None
    return float(np.polyfit(np.log(ns), np.log(ys), 1)[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--backends", default="sqlite,postgres")
    ap.add_argument("--density", type=float, default=1000.0, help="references per km^2 (constant across N)")
    ap.add_argument("--radius", type=float, default=100.0, help="query radius, metres")
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--full-ingest", type=int, default=1000, help="references for the put_many rate (0: skip)")
    ap.add_argument(
        "--pg-url", default=os.environ.get("MARLOC_BENCH_PG_URL", "postgresql://postgres@127.0.0.1/postgres")
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench/out/store_scaling.json")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    kinds = [k.strip() for k in args.backends.split(",") if k.strip()]
    results = []
    with tempfile.TemporaryDirectory(prefix="marloc-store-bench-") as td:
        tmp = Path(td)
        for n in sizes:
            side_m = math.sqrt(n / args.density) * 1000.0
            for kind in kinds:  # side by side: the same N, points and queries on each backend, one after the other
                store, cleanup = _open(kind, tmp, args.pg_url)
                try:
                    fill_s = _fill(store, n, side_m, args.seed)
                    ms, hits = _queries(store, args.queries, side_m, args.radius, args.seed)
                    server_ms = _pg_server_ms(store, min(100, args.queries), side_m, args.radius, args.seed)
                    disk = _disk_bytes(store)
                finally:
                    cleanup()
                r = {
                    "backend": kind,
                    "references": n,
                    "area_km2": round((side_m / 1000) ** 2, 3),
                    "results_per_query": round(float(np.mean(hits)), 1),
                    "p50_ms": round(float(np.percentile(ms, 50)), 3),
                    "p95_ms": round(float(np.percentile(ms, 95)), 3),
                    "pg_server_exec_p50_ms": server_ms,
                    "bulk_ingest_per_s": round(n / fill_s, 1),
                    "disk_bytes_per_reference": round(disk / n, 1),
                }
                results.append(r)
                print(json.dumps(r), flush=True)
        full = {}
        if args.full_ingest:
            for kind in kinds:
                full[kind] = round(_full_ingest_rate(kind, tmp, args.pg_url, args.full_ingest), 1)
    growth = {}
    for kind in kinds:
        rs = [r for r in results if r["backend"] == kind]
        ns = [r["references"] for r in rs]
        growth[kind] = {
            "p50_slope": _slope(ns, [r["p50_ms"] for r in rs]),
            "p95_slope": _slope(ns, [r["p95_ms"] for r in rs]),
        }
        if kind == "postgres":
            growth[kind]["server_exec_p50_slope"] = _slope(ns, [r["pg_server_exec_p50_ms"] for r in rs])
    rep = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "sqlite": sqlite3.sqlite_version,
        },
        "config": {k: getattr(args, k) for k in ("density", "radius", "queries", "seed", "full_ingest")},
        "results": results,
        "growth_loglog": growth,
        "full_ingest_per_s": full,
    }
    rep["machine"].update(VERSIONS)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rep, indent=2))
    print()
    head = f"{'backend':<9} {'N':>9} {'km2':>8} {'hits/q':>7} {'p50 ms':>8} {'p95 ms':>8} {'srv ms':>7}"
    print(head + f" {'bulk/s':>10} {'B/ref':>7}")
    for r in results:
        print(
            f"{r['backend']:<9} {r['references']:>9} {r['area_km2']:>8} {r['results_per_query']:>7} "
            f"{r['p50_ms']:>8} {r['p95_ms']:>8} {str(r['pg_server_exec_p50_ms'] or '-'):>7} "
            f"{r['bulk_ingest_per_s']:>10} {r['disk_bytes_per_reference']:>7}"
        )
    for kind, g in growth.items():
        print(f"{kind}: log-log slope of query time vs N: p50 {g['p50_slope']}, p95 {g['p95_slope']}")
    for kind, v in full.items():
        print(f"{kind}: put_many of complete references: {v} references/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
