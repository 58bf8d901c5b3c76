"""How fast the worker pool resolves a request hit by a fault, and how the Mapillary importer's outbound limits
end hostile answers (issue 9; the tests assert the outcomes, this measures the times).

Pool: one worker of the tests' tiny handler (``tests/_pool_handlers.py``), each fault armed through the
hook (``evaluation/pool_faults.py``): seconds until the request is answered, the answer, and whether
the next request is served (and by the same worker). Then a worker whose restarts keep failing: seconds until a
request with a 1 s deadline is answered, until the pool refuses at once, until it recovers once the cause goes.

Importer: a loopback fake Graph API answering a search with a slow drip (one byte every 20 ms for 8 s; total
limit 0.5 s, per-read timeout 1 s), an endless body without Content-Length (cap 1 MiB), and a redirect to
another loopback host (what that host received).

    python bench/outbound_and_pool.py [--out bench/out/outbound_and_pool.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from evaluation import pool_faults  # noqa: E402
from service.api.pool import PoolError, PoolUnavailable, WorkerPool, WorkerSpec  # noqa: E402

FAULTS = ("send_pickle", "send_memory", "send_truncated", "recv_memory", "recv_unpickle", "task_exit")


def _arm(spec: str, tag: int) -> None:
    os.environ["MARLOC_ENABLE_TEST_FAULTS"] = "1"
    os.environ["MARLOC_TEST_FAULTS"] = f"{spec}@{tag}"


def bench_pool() -> list[dict[str, Any]]:
    rows = []
    p = WorkerPool(WorkerSpec("tests._pool_handlers:make"), n_workers=1, queue_size=2, start_timeout_s=60)
    pool_faults.install(p)
    p.start()
    assert p.wait_ready(60)
    try:
        for i, fault in enumerate(FAULTS):
            pid = p.worker_pids()[0]
            _arm(fault, i)
            t0 = time.monotonic()
            try:
                p.submit(0.0, time.monotonic() + 30).result(30)
                outcome = "answered"
            except PoolError as exc:
                outcome = f"{type(exc).__name__} ({exc.slug})"
            t_answer = time.monotonic() - t0
            t1 = time.monotonic()
            nxt = p.submit(0.0, time.monotonic() + 60).result(60)
            rows.append(
                {
                    "case": fault,
                    "answer": outcome,
                    "answered_s": round(t_answer, 3),
                    "next_served_s": round(time.monotonic() - t1, 3),
                    "same_worker": nxt["pid"] == pid,
                }
            )
    finally:
        os.environ["MARLOC_TEST_FAULTS"] = ""
        p.close()
    _arm("start_ok:1,start_fail:*,task_exit:1", 100)
    p = WorkerPool(WorkerSpec("tests._pool_handlers:make"), n_workers=1, queue_size=2, start_timeout_s=60)
    pool_faults.install(p)
    p.start()
    try:
        assert p.wait_ready(60)
        try:
            p.submit(0.0, time.monotonic() + 30).result(30)
        except PoolError:
            pass
        t0 = time.monotonic()
        try:
            p.submit(0.0, time.monotonic() + 1.0).result(30)
            outcome = "answered"
        except PoolError as exc:
            outcome = f"{type(exc).__name__} ({exc.slug})"
        rows.append({"case": "restarts keep failing, deadline 1 s", "answer": outcome,
                     "answered_s": round(time.monotonic() - t0, 3)})
        t0 = time.monotonic()
        while not p.broken:
            time.sleep(0.01)
        try:
            p.submit(0.0, time.monotonic() + 30)
            outcome = "queued"
        except PoolUnavailable as exc:
            outcome = f"PoolUnavailable ({exc.slug})"
        rows.append({"case": "refused at once after 2 failed starts", "answer": outcome,
                     "answered_s": round(time.monotonic() - t0, 3)})
        os.environ["MARLOC_TEST_FAULTS"] = ""
        t0 = time.monotonic()
        p.wait_ready(120)
        rows.append({"case": "recovery once starts work again", "answer": "ready" if p.ready else "not ready",
                     "answered_s": round(time.monotonic() - t0, 3)})
    finally:
        os.environ["MARLOC_TEST_FAULTS"] = ""
        p.close()
    return rows


class _Evil(BaseHTTPRequestHandler):
    mode = "drip"
    other = ""

    def log_message(self, *args: Any) -> None:
        pass

    def do_GET(self) -> None:  # noqa: N802
        try:
            if self.mode == "drip":
                self.send_response(200)
                self.send_header("Content-Length", "100000")
                self.end_headers()
                for _ in range(400):
                    self.wfile.write(b" ")
                    self.wfile.flush()
                    time.sleep(0.02)
            elif self.mode == "huge":
                self.send_response(200)
                self.end_headers()
                for _ in range(64):
                    self.wfile.write(b" " * (1 << 20))
            else:
                self.send_response(302)
                self.send_header("Location", self.other + "/images")
                self.send_header("Content-Length", "0")
                self.end_headers()
        except OSError:
            pass


def bench_importer(tmp: Path) -> list[dict[str, Any]]:
    from reference_cache.mapillary import MapillaryImporter
    from reference_cache.stores import open_store

    seen: list[str] = []

    class Other(BaseHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:
            pass

        def do_GET(self) -> None:  # noqa: N802
            seen.append(self.path)
            self.send_response(200)
            self.send_header("Content-Length", "2")
            self.end_headers()
            self.wfile.write(b"{}")

    try:
        other = ThreadingHTTPServer(("127.0.0.2", 0), Other)
    except OSError:
        other = ThreadingHTTPServer(("127.0.0.1", 0), Other)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    evil = ThreadingHTTPServer(("127.0.0.1", 0), _Evil)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    _Evil.other = f"http://{other.server_address[0]}:{other.server_address[1]}"
    base = f"http://127.0.0.1:{evil.server_address[1]}"
    store = open_store(tmp / "cache")
    rows = []
    for mode, what in (("drip", "slow drip 8 s, total limit 0.5 s"), ("huge", "64 MiB body, cap 1 MiB"),
                       ("redirect", "redirect to another loopback host")):
        _Evil.mode = mode
        cfg = {"base_url": base, "token": "bench-token", "allow_http_loopback": True, "max_retries": 0,
               "total_timeout_s": 0.5, "timeout_s": 1.0, "max_response_bytes": 1 << 20}
        imp = MapillaryImporter(store, cfg)  # (builds its feature backend: not part of the time)
        t0 = time.monotonic()
        rep = imp.run("8.54,47.37,8.5401,47.3701")
        rows.append({"case": what, "answer": rep.boxes_failed[0]["error"] if rep.boxes_failed else "no failure",
                     "answered_s": round(time.monotonic() - t0, 3), "other_host_requests": len(seen)})
    evil.shutdown()
    other.shutdown()
    store.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "outbound_and_pool.json")
    args = ap.parse_args()
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        rows = bench_pool() + bench_importer(Path(tmp))
    print("| case | answer | answered s | next served s | same worker |")
    print("|---|---|---:|---:|---|")
    for r in rows:
        print(f"| {r['case']} | {r['answer']} | {r['answered_s']} | {r.get('next_served_s', '')} | "
              f"{r.get('same_worker', r.get('other_host_requests', ''))} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
