"""Scale-out benchmarks on loopback: HAProxy (``docker/haproxy.cfg``) + 2 ``marloc serve --redis`` replicas
(1 worker each, a private ``redis-server``) against the embedded ``marloc serve --workers 2``, on the same
machine and the same SQLite cache folder (``tools/cluster.py``).

    nice -n 10 python bench/scale.py --out bench/out/scale.json

1. **Added latency**: kitti00's 16 sequences replayed one at a time (as ``marloc-client replay``: multipart,
   images as stored, no prior, no device header, so the balancer goes round robin), against the embedded
   server and through the balancer, ``--rounds`` times, interleaved (the order alternates each round), after one
   warm-up pass on each. Per round the median seconds per batch of each and their ratio; the median ratio and
   its spread (min-max over rounds).
2. **Throughput**: ``--clients`` concurrent clients for ``--seconds`` on each (round robin for the cluster),
   batches answered per second, per core (2 cores here).
3. **Device affinity**: four dev scenes ingested at four places 5.5 km apart (each request carries a prior at
   its place, so its candidates are that scene's references only); four devices, one per scene, interleaved
   round robin (``--affinity-batches`` batches). Each mode on a fresh cluster (cold workers): without the
   ``X-Marloc-Device`` header (round robin) and with it (hashed). The workers' reference-feature LRU is sized
   to ~60 % of all four scenes' features (``MARLOC_WORKER_FEATURE_CACHE_MB``), so one replica cannot keep every
   place warm but can keep its own devices' places. Reported: the LRU hit ratio (``/metrics``
   ``marloc_feature_cache_lookups_total`` of both replicas) and the median seconds per batch.

Prints tables and writes ``--out`` (JSON). Traffic goes to 127.0.0.1 only and stops by itself.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import requests

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "clients" / "python"))

from marloc_client import MarlocClient  # noqa: E402
from marloc_client.cli import scene_reference_items, sequence_request  # noqa: E402
from marloc_client.scene import read_intrinsics, read_queries  # noqa: E402

from tools.cluster import SERVED_BY, Cluster, RedisServer, free_port  # noqa: E402

DATA = REPO.parent / "shared" / "data"
ANCHOR = (47.37, 8.54, 400.0)
AFFINITY_SCENES = ["kitti00", "strecha-fountain", "strecha-herzjesus", "tum-longoffice"]


def scene_requests(scene: Path, prior: tuple[float, float] | None = None) -> list[tuple[dict, dict]]:
    data = read_queries(scene, None)
    meta = {k: v for k, v in data.items() if k != "queries"}
    cams = read_intrinsics(scene / "intrinsics.txt")
    out = []
    for q in data["queries"]:
        req, images = sequence_request(scene, q, cams, meta)
        if prior is not None:
            req["prior"] = {"lat": prior[0], "lon": prior[1], "horizontal_accuracy_m": 100.0}
        out.append((req, images))
    return out


def ingest(url: str, scene: Path, anchor: tuple[float, float, float]) -> None:
    c = MarlocClient(url, retries=5)
    items = scene_reference_items(scene, anchor)
    for i in range(0, len(items), 8):
        res = c.upload_references(items[i : i + 8])
        assert res["rejected"] == 0, res


def timed_pass(client: MarlocClient, reqs: list[tuple[dict, dict]], device: str | None = None) -> list[float]:
    out = []
    for req, images in reqs:
        t0 = time.perf_counter()
        client.localize(req, images, device=device)
        out.append(time.perf_counter() - t0)
    return out


def start_embedded(cache: Path, log: Path, workers: int) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
    cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--cache", str(cache)]
    proc = subprocess.Popen(
        [*cmd, "--workers", str(workers)], cwd=REPO, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT
    )
    url = f"http://127.0.0.1:{port}"
    MarlocClient(url).wait_ready(300)
    return proc, url


def throughput(
    url: str, reqs: list[tuple[dict, dict]], clients: int, seconds: float, api_key: str | None = None
) -> dict[str, Any]:
    lat: list[float] = []
    errors: list[str] = []
    end = time.monotonic() + seconds
    lock = threading.Lock()

    def loop(k: int) -> None:
        c = MarlocClient(url, api_key, retries=20)
        i = k
        while time.monotonic() < end:
            req, images = reqs[i % len(reqs)]
            i += clients
            t0 = time.perf_counter()
            try:
                c.localize(req, images)
                with lock:
                    lat.append(time.perf_counter() - t0)
            except Exception as exc:
                with lock:
                    errors.append(type(exc).__name__)

    t0 = time.monotonic()
    threads = [threading.Thread(target=loop, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.monotonic() - t0
    return {
        "batches": len(lat),
        "seconds": round(wall, 2),
        "batches_per_s": round(len(lat) / wall, 3),
        "median_s": round(statistics.median(lat), 3) if lat else None,
        "errors": errors,
    }


def lru_counts(cluster: Cluster) -> tuple[float, float]:
    hits = misses = 0.0
    for node in cluster.nodes:
        for line in requests.get(node.url + "/metrics", headers=cluster.auth, timeout=10).text.splitlines():
            if line.startswith("marloc_feature_cache_lookups_total{"):
                v = float(line.rsplit(" ", 1)[1])
                if 'result="hit"' in line:
                    hits += v
                elif 'result="miss"' in line:
                    misses += v
    return hits, misses


def feature_mb(cache: Path) -> dict[str, float]:
    """Resident MB of each scene's reference features (the default backend's), as the worker LRU counts them."""
    from reference_cache.feature_lru import features_nbytes
    from reference_cache.stores import open_store
    from service.localization.pipeline import Localizer, load_config

    key = Localizer(load_config("default")).feature_key
    out: dict[str, float] = {}
    with open_store(cache) as store:
        for rec in store.list(limit=100_000).records:
            f = store.load_features(rec, key)
            scene = rec.source_id.split("/", 1)[0]
            out[scene] = out.get(scene, 0.0) + (features_nbytes(f) / 2**20 if f is not None else 0.0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--affinity-batches", type=int, default=48)
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "scale.json"))
    args = ap.parse_args()
    for s in ["kitti00", *AFFINITY_SCENES]:
        if not (DATA / s).exists():
            print(f"bench/scale.py: {DATA / s} absent", file=sys.stderr)
            return 2
    tmp = Path(tempfile.mkdtemp(prefix="marloc-scale-"))
    report: dict[str, Any] = {
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores "
        f"(shared with other engineers' jobs), python {platform.python_version()}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    with RedisServer(tmp / "redis") as rs:
        # ---------------------------------------------------------------- 1 + 2: added latency, throughput
        cache = tmp / "cache-kitti"
        emb, emb_url = start_embedded(cache, tmp / "embedded.log", workers=2)
        try:
            ingest(emb_url, DATA / "kitti00", ANCHOR)
            reqs = scene_requests(DATA / "kitti00")
            with Cluster(tmp / "cluster", redis_url=rs.url, cache_dir=cache, replicas=2, workers=1) as cl:
                ce, cb = MarlocClient(emb_url, retries=5), MarlocClient(cl.url, cl.api_key, retries=5)
                timed_pass(ce, reqs)
                timed_pass(cb, reqs)  # warm-up: every worker has seen the area
                rounds = []
                for r in range(args.rounds):
                    order = [("embedded", ce), ("balancer", cb)] if r % 2 == 0 else [("balancer", cb), ("embedded", ce)]
                    row: dict[str, Any] = {"round": r + 1, "order": [n for n, _ in order]}
                    for name, c in order:
                        t = timed_pass(c, reqs)
                        row[name] = {"median_s": round(statistics.median(t), 4), "all_s": [round(v, 4) for v in t]}
                    row["ratio"] = round(row["balancer"]["median_s"] / row["embedded"]["median_s"], 4)
                    rounds.append(row)
                    print(
                        f"round {r + 1}: embedded {row['embedded']['median_s']:.3f} s, balancer "
                        f"{row['balancer']['median_s']:.3f} s, ratio {row['ratio']:.3f}",
                        flush=True,
                    )
                ratios = [row["ratio"] for row in rounds]
                all_e = [v for row in rounds for v in row["embedded"]["all_s"]]
                all_b = [v for row in rounds for v in row["balancer"]["all_s"]]
                report["added_latency"] = {
                    "scene": "kitti00",
                    "batches_per_round": len(reqs),
                    "rounds": rounds,
                    "median_ratio": round(statistics.median(ratios), 4),
                    "ratio_min": min(ratios),
                    "ratio_max": max(ratios),
                    "embedded_median_s": round(statistics.median(all_e), 4),
                    "balancer_median_s": round(statistics.median(all_b), 4),
                    "added_ms": round(1000 * (statistics.median(all_b) - statistics.median(all_e)), 1),
                }
                tp_e = throughput(emb_url, reqs, args.clients, args.seconds)
                tp_b = throughput(cl.url, reqs, args.clients, args.seconds, cl.api_key)
                report["throughput"] = {
                    "clients": args.clients,
                    "embedded_workers2": tp_e,
                    "balancer_2x1": tp_b,
                    "cores": os.cpu_count(),
                    "embedded_batches_per_s_per_core": round(tp_e["batches_per_s"] / (os.cpu_count() or 1), 3),
                    "balancer_batches_per_s_per_core": round(tp_b["batches_per_s"] / (os.cpu_count() or 1), 3),
                }
                print(f"throughput: embedded {tp_e}, balancer {tp_b}", flush=True)
        finally:
            emb.terminate()
            emb.wait(30)

        # ---------------------------------------------------------------- 3: device affinity
        cache = tmp / "cache-areas"
        emb, emb_url = start_embedded(cache, tmp / "embedded-areas.log", workers=1)
        per_scene: dict[str, list[tuple[dict, dict]]] = {}
        try:
            for k, s in enumerate(AFFINITY_SCENES):
                anchor = (ANCHOR[0] + 0.05 * k, ANCHOR[1], ANCHOR[2])
                ingest(emb_url, DATA / s, anchor)
                per_scene[s] = scene_requests(DATA / s, prior=anchor[:2])
        finally:
            emb.terminate()
            emb.wait(30)
        mb = feature_mb(cache)
        lru_mb = max(1, math.ceil(0.6 * sum(mb.values())))
        devices = {f"headset-{s}": s for s in AFFINITY_SCENES}
        plan: list[tuple[str, tuple[dict, dict]]] = []
        counters = dict.fromkeys(devices, 0)
        while len(plan) < args.affinity_batches:
            for dev, s in devices.items():
                plan.append((dev, per_scene[s][counters[dev] % len(per_scene[s])]))
                counters[dev] += 1
        modes = {}
        for mode in ("round_robin", "device_header"):
            env = {"MARLOC_WORKER_FEATURE_CACHE_MB": str(lru_mb)}
            with Cluster(tmp / f"cluster-{mode}", redis_url=rs.url, cache_dir=cache, env=env) as cl:
                c = MarlocClient(cl.url, cl.api_key, retries=5)
                lat, placed = [], {}
                for dev, (req, images) in plan[: args.affinity_batches]:
                    t0 = time.perf_counter()
                    c.localize(req, images, device=dev if mode == "device_header" else None)
                    lat.append(time.perf_counter() - t0)
                    placed.setdefault(dev, set()).add(c.last_response.headers.get(SERVED_BY))
                hits, misses = lru_counts(cl)
            modes[mode] = {
                "batches": len(lat),
                "median_s": round(statistics.median(lat), 4),
                "p95_s": round(sorted(lat)[int(0.95 * (len(lat) - 1))], 4),
                "lru_hits": hits,
                "lru_misses": misses,
                "lru_hit_ratio": round(hits / (hits + misses), 4) if hits + misses else None,
                "replicas_per_device": {d: sorted(p) for d, p in placed.items()},
            }
            print(f"affinity {mode}: {modes[mode]}", flush=True)
        report["affinity"] = {"scenes": AFFINITY_SCENES, "feature_mb_per_scene": mb, "worker_lru_mb": lru_mb, **modes}

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    a, t, f = report["added_latency"], report["throughput"], report["affinity"]
    print("\n| run | embedded median s | balancer median s | ratio |\n|---|---:|---:|---:|")
    for row in a["rounds"]:
        print(
            f"| {row['round']} | {row['embedded']['median_s']:.3f} | {row['balancer']['median_s']:.3f} "
            f"| {row['ratio']:.3f} |"
        )
    print(
        f"median ratio {a['median_ratio']:.3f} (spread {a['ratio_min']:.3f}-{a['ratio_max']:.3f}), "
        f"added {a['added_ms']} ms"
    )
    print(
        f"throughput batches/s: embedded {t['embedded_workers2']['batches_per_s']}, "
        f"balancer {t['balancer_2x1']['batches_per_s']}"
    )
    for mode in ("round_robin", "device_header"):
        m = f[mode]
        print(f"affinity {mode}: LRU hit ratio {m['lru_hit_ratio']}, median {m['median_s']} s")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
