"""What one localize batch costs the shared state, per backend: operations per second of the calls a
synchronous batch makes (continuity get + put, rate-limit acquire + release, one recent-batch append), from
``--threads`` client threads for ``--seconds``, on the in-memory backend and on Redis (``--redis-url``, own key
prefix, removed afterwards).

    nice -n 10 python bench/state_ops.py --redis-url redis://127.0.0.1:6379/0 --out bench/out/state_ops.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import secrets
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.api.state import DeviceState, memory_state  # noqa: E402


def settings(prefix: str) -> SimpleNamespace:
    return SimpleNamespace(
        job_ttl_s=3600.0,
        continuity_ttl_s=600.0,
        rate_limit_per_s=1e6,
        rate_limit_burst=10**9,
        max_concurrent=10**6,
        recent_batches=500,
        deadline_s=120.0,
        redis_prefix=prefix,
    )


def run(state, threads: int, seconds: float) -> dict:
    done = [0] * threads
    end = time.monotonic() + seconds

    def loop(k: int) -> None:
        i = 0
        st = DeviceState((1.0, 0.0, 0.0, 0.0, 4e6, 6e5, 4.7e6), time.time(), (0.1, 0.2, 0.3))
        while time.monotonic() < end:
            dev = f"dev-{k}-{i % 1000}"
            state.rate_limits.acquire(f"id-{k}")
            state.continuity.get("owner", dev)
            state.continuity.put("owner", dev, st)
            state.rate_limits.release(f"id-{k}")
            state.recent.append({"batch_id": f"b{k}-{i}", "num_frames": 10})
            i += 1
            done[k] = i

    ts = [threading.Thread(target=loop, args=(k,)) for k in range(threads)]
    t0 = time.monotonic()
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    wall = time.monotonic() - t0
    batches = sum(done)
    return {
        "batches": batches,
        "batch_state_per_s": round(batches / wall, 1),
        "ops_per_batch": 5,
        "us_per_batch_state": round(1e6 * wall * threads / max(1, batches), 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--redis-url", default="redis://127.0.0.1:6379/0")
    ap.add_argument("--threads", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "state_ops.json"))
    args = ap.parse_args()
    from service.api.state.redis import redis_state

    prefix = f"marloc_bench_{secrets.token_hex(4)}:"
    out = {
        "machine": f"{platform.node()}, {os.cpu_count()} cores (shared with other engineers' jobs)",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "threads": args.threads,
        "memory": run(memory_state(settings(prefix)), args.threads, args.seconds),
    }
    st = redis_state(settings(prefix), args.redis_url)
    try:
        out["redis"] = run(st, args.threads, args.seconds)
    finally:
        keys = list(st.jobs.r.scan_iter(match=prefix + "*", count=1000))
        for i in range(0, len(keys), 500):
            st.jobs.r.delete(*keys[i : i + 500])
        st.close()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print("| backend | batches' state calls / s | µs per batch (per thread) |\n|---|---:|---:|")
    for b in ("memory", "redis"):
        print(f"| {b} | {out[b]['batch_state_per_s']} | {out[b]['us_per_batch_state']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
