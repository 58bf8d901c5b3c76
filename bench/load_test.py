"""Load test of the API on loopback: N concurrent headset clients for a fixed time against a W-worker server.

    python bench/load_test.py                       # 8 clients, 120 s, 2 workers, synthetic scene
    python bench/load_test.py --scene ../shared/data/tum-longoffice --clients 8 --seconds 120 --workers 2

It starts ``marloc serve`` (keyless, 127.0.0.1, a fresh cache), ingests the scene's references with the client,
then every client loops: POST one query sequence (chosen round-robin) to ``/v1/localize``; a 503 is honoured by
sleeping its Retry-After. Every answer is recorded; the server's resident memory (its process and its workers)
is sampled every 2 s. It prints a table (counts, p50/p95 latency of the 200s, memory first/last/max) and writes
``--out`` (JSON). Pass: no answer other than 200 and 503-with-Retry-After, and memory growth under 10 % between the
first and the last quarter of the run. Traffic goes to 127.0.0.1 only and stops by itself.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import requests

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "clients" / "python"))
sys.path.insert(0, str(REPO / "bench"))

from _serve import rss_tree_mb, start_server, stop_server  # noqa: E402
from marloc_client import MarlocClient  # noqa: E402
from marloc_client.cli import scene_reference_items, sequence_request  # noqa: E402
from marloc_client.scene import read_intrinsics, read_queries  # noqa: E402

ANCHOR = (47.37, 8.54, 400.0)


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


def make_synthetic(root: Path) -> Path:
    from evaluation.synthetic import SyntheticConfig, write_scene

    write_scene(
        root,
        SyntheticConfig(
            num_references=3, num_sequences=4, frames_per_sequence=6, width=320, height=240, seed=11, scene_name="load"
        ),
    )
    return root


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, default=None, help="marloc-queries/1 scene (default: a synthetic one)")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--queue-size", type=int, default=None)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "load_test.json")
    args = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="marloc-load-"))
    scene = args.scene or make_synthetic(tmp / "scene")
    server, url = start_server(tmp / "cache", tmp / "serve.log", workers=args.workers, queue_size=args.queue_size)
    try:
        client = MarlocClient(url, timeout_s=600)
        client.wait_ready(300)
        items = scene_reference_items(scene, ANCHOR)
        client.upload_references(items)
        data = read_queries(scene)
        meta = {k: v for k, v in data.items() if k != "queries"}
        cams = read_intrinsics(scene / "intrinsics.txt")
        requests_ = [sequence_request(scene, s, cams, meta) for s in data["queries"]]
        # one warm-up request per worker so model loading and first-use costs are not in the numbers
        for req, imgs in requests_[: args.workers]:
            client.localize(req, imgs)

        records: list[dict] = []
        lock = threading.Lock()
        mem: list[tuple[float, float]] = []
        t_start = time.monotonic()
        t_end = t_start + args.seconds
        stop = threading.Event()

        def headset(k: int) -> None:
            c = MarlocClient(url, timeout_s=600)
            i = k
            while time.monotonic() < t_end:
                req, imgs = requests_[i % len(requests_)]
                i += 1
                files = c.multipart(req, imgs)
                t0 = time.perf_counter()
                try:
                    r = c.session.post(url + "/v1/localize", files=files, timeout=600)
                    code, ra = r.status_code, r.headers.get("Retry-After")
                except requests.RequestException as exc:
                    code, ra = 0, None
                    print(f"client {k}: {exc}", file=sys.stderr)
                dt = time.perf_counter() - t0
                with lock:
                    records.append(
                        {
                            "client": k,
                            "t": round(time.monotonic() - t_start, 3),
                            "seconds": dt,
                            "status": code,
                            "retry_after": ra,
                        }
                    )
                if code == 503 and ra is not None:
                    time.sleep(min(float(ra), max(0.0, t_end - time.monotonic())))

        def sampler() -> None:
            while not stop.is_set():
                mem.append((round(time.monotonic() - t_start, 1), round(rss_tree_mb(server.pid), 1)))
                stop.wait(2.0)

        ts = [threading.Thread(target=headset, args=(k,)) for k in range(args.clients)]
        sm = threading.Thread(target=sampler)
        sm.start()
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        stop.set()
        sm.join()
        wall = time.monotonic() - t_start
    finally:
        stop_server(server)

    ok = [r["seconds"] for r in records if r["status"] == 200]
    s503 = [r for r in records if r["status"] == 503]
    bad = [r for r in records if r["status"] not in (200, 503) or (r["status"] == 503 and not r["retry_after"])]
    q = max(1, len(mem) // 4)
    mem_first = statistics.mean(m for _, m in mem[:q]) if mem else 0.0
    mem_last = statistics.mean(m for _, m in mem[-q:]) if mem else 0.0
    report = {
        "scene": str(scene),
        "clients": args.clients,
        "workers": args.workers,
        "seconds": round(wall, 1),
        "requests": len(records),
        "ok_200": len(ok),
        "rejected_503": len(s503),
        "errors": len(bad),
        "throughput_rps": round(len(ok) / wall, 3) if wall else None,
        "latency_200_s": {"p50": pct(ok, 0.5), "p95": pct(ok, 0.95), "max": max(ok) if ok else None},
        "memory_mb": {
            "first_quarter": round(mem_first, 1),
            "last_quarter": round(mem_last, 1),
            "max": max((m for _, m in mem), default=0.0),
            "growth_pct": round(100 * (mem_last - mem_first) / mem_first, 2) if mem_first else None,
        },
        "memory_samples": mem,
        "records": records,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    lat = report["latency_200_s"]
    print(
        f"{'clients':>8} {'workers':>8} {'requests':>9} {'200':>5} {'503':>5} {'errors':>7} {'p50 s':>7} "
        f"{'p95 s':>7} {'rps':>6} {'mem MB first->last (max)':>26}"
    )
    print(
        f"{args.clients:>8} {args.workers:>8} {len(records):>9} {len(ok):>5} {len(s503):>5} {len(bad):>7} "
        f"{(lat['p50'] or 0):>7.2f} {(lat['p95'] or 0):>7.2f} {report['throughput_rps'] or 0:>6.2f} "
        f"{mem_first:>9.0f} -> {mem_last:.0f} ({report['memory_mb']['max']:.0f})"
    )
    print(f"wrote {args.out}")
    growth = report["memory_mb"]["growth_pct"] or 0.0
    return 0 if not bad and growth < 10.0 else 1


if __name__ == "__main__":
    sys.exit(main())
