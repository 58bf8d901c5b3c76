"""Flood benchmark of the API's memory limits on loopback: peak resident memory of ``marloc serve`` (its process
and its worker processes) while 8 concurrent clients send what one request must not be able to turn into memory.

    nice -n 10 python bench/flood.py                  # 8 clients, each attack 2 x per client, 1 worker
    python bench/flood.py --clients 8 --repeat 2 --out bench/out/flood.json

It starts ``marloc serve`` (127.0.0.1, a fresh cache, client + admin keys, default limits unless given) and
ingests a small synthetic scene. Then, one attack after another, ``--clients`` threads each send ``--repeat``
requests of:

- ``chunked-1GB-no-key``: a 1 GB ``Transfer-Encoding: chunked`` body without a key (expected 401);
- ``chunked-1GB-client-key``: the same with a client key (expected 413 at max_body_bytes);
- ``png-bombs-client-key``: a JSON batch of 8 real PNGs of 4000 x 3000 (96 MP decoded, ~12 KB each encoded)
  with a client key (expected 413 from the headers: over the per-batch pixel budget);
- ``20000-frames-client-key``: a JSON batch of 20 000 frames (expected 413 / 422).

Meanwhile one more client sends a normal batch (one synthetic query sequence, multipart) in a loop: each must be
answered 200. The server's memory (process + children, /proc VmRSS) is sampled every 20 ms. It prints a table
and writes ``--out`` (JSON): per attack the answers, the bytes sent before the answer, peak RSS above idle, and
the normal batches' answers and latency. Pass: every attack answered 4xx, peak within ``--budget-mb`` (200) of
idle, every normal batch 200. Bounded in time (each request has a timeout); traffic to 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import base64
import json
import platform
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import requests

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "clients" / "python"))
sys.path.insert(0, str(REPO / "bench"))

from _serve import rss_tree_mb, start_server, stop_server  # noqa: E402
from load_test import ANCHOR, make_synthetic  # noqa: E402
from marloc_client import MarlocClient  # noqa: E402
from marloc_client.cli import scene_reference_items, sequence_request  # noqa: E402
from marloc_client.scene import read_intrinsics, read_queries  # noqa: E402

from tests._raw_http import RawAnswer, endless, raw_request  # noqa: E402

# the normal client's key; attacker k uses attack_key(k)
CLIENT, ADMIN = "flood-normal-key-0001", "flood-admin-key-0001"


def attack_key(k: int) -> str:
    """Attacker ``k``'s client key: one identity each (``a<k>:<key>``), so that what the gate refuses is the
    body, not the per-identity rate limits."""
    return f"flood-attack-key-{k:04d}"

CAM = {"model": "PINHOLE", "width": 4000, "height": 3000, "params": [3000.0, 3000.0, 2000.0, 1500.0]}
POSE = {"rotation_wxyz": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]}


def png_bomb() -> bytes:
    """A real 4000 x 3000 grey PNG of zeros: 12 MB decoded, a few KB encoded."""
    ok, buf = cv2.imencode(".png", np.zeros((3000, 4000), np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok
    return buf.tobytes()


def bomb_batch(n_frames: int = 8) -> bytes:
    img = base64.b64encode(png_bomb()).decode()
    frames = [
        {"image_id": f"b{i}", "image_base64": img, "camera": CAM, "device_from_cam": POSE, "timestamp": float(i)}
        for i in range(n_frames)
    ]
    return json.dumps({"frames": frames}).encode()


def many_frames_batch(n_frames: int = 20_000) -> bytes:
    f = {"image_part": "p", "camera": {**CAM, "width": 64, "height": 48}, "device_from_cam": POSE}
    return json.dumps({"frames": [dict(f, image_id=f"f{i}") for i in range(n_frames)]}).encode()


def run_attack(
    send: Callable[[int], RawAnswer],
    clients: int,
    repeat: int,
    server_pid: int,
    idle_mb: float,
    url: str,
    normal: tuple[dict, dict[str, bytes]],
    timeout_s: float,
) -> dict:
    """``clients`` threads send ``clients x repeat`` attack requests (``send(k)``: request k, attacker
    k mod clients) while one more client sends the normal batch in a loop and the server's memory is sampled
    every 20 ms."""
    peak = [idle_mb]
    stop = threading.Event()
    answered: list[tuple[int, float]] = []

    def sampler() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss_tree_mb(server_pid))
            time.sleep(0.02)

    def normal_loop() -> None:
        c = MarlocClient(url, api_key=CLIENT, timeout_s=timeout_s)
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                r = c.session.post(url + "/v1/localize", files=c.multipart(*normal), timeout=timeout_s)
                code = r.status_code
            except requests.RequestException:
                code = 0
            answered.append((code, time.perf_counter() - t0))

    threads = [threading.Thread(target=sampler), threading.Thread(target=normal_loop)]
    for t in threads:
        t.start()
    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as ex:
        answers = list(ex.map(send, range(clients * repeat)))
    wall = time.perf_counter() - t0
    while not answered and time.perf_counter() - t0 < timeout_s:  # at least one normal batch is answered
        time.sleep(0.1)
    stop.set()
    for t in threads:
        t.join()
    statuses = Counter(str(a.status) for a in answers)
    lat = [dt for code, dt in answered if code == 200]
    return {
        "requests": len(answers),
        "answers": dict(statuses),
        "all_4xx": all(a.status is not None and 400 <= a.status < 500 for a in answers),
        "median_sent_mb": round(statistics.median(a.sent for a in answers) / 1e6, 1),
        "peak_rss_mb": round(peak[0], 1),
        "peak_above_idle_mb": round(peak[0] - idle_mb, 1),
        "normal_batches": len(answered),
        "normal_200": sum(1 for code, _ in answered if code == 200),
        "normal_median_s": round(statistics.median(lat), 2) if lat else None,
        "wall_s": round(wall, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=2, help="requests per client and attack")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--chunked-gb", type=float, default=1.0, help="size of each chunked body")
    ap.add_argument("--budget-mb", type=float, default=200.0, help="pass: peak RSS within this of idle")
    ap.add_argument("--timeout-s", type=float, default=180.0, help="per request")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "flood.json")
    args = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="marloc-flood-"))
    scene = make_synthetic(tmp / "scene")
    clients = ",".join([f"normal:{CLIENT}", *(f"a{k}:{attack_key(k)}" for k in range(args.clients))])
    keys = {"MARLOC_CLIENT_API_KEYS": clients, "MARLOC_ADMIN_API_KEYS": f"ops:{ADMIN}"}
    server, url = start_server(tmp / "cache", tmp / "serve.log", workers=args.workers, extra_env=keys)
    port = int(url.rsplit(":", 1)[1])
    results: dict = {}
    try:
        admin = MarlocClient(url, api_key=ADMIN, timeout_s=600)
        admin.wait_ready(300)
        admin.upload_references(scene_reference_items(scene, ANCHOR))
        client = MarlocClient(url, api_key=CLIENT, timeout_s=600)
        data = read_queries(scene)
        meta = {k: v for k, v in data.items() if k != "queries"}
        cams = read_intrinsics(scene / "intrinsics.txt")
        normal_req, normal_imgs = sequence_request(scene, data["queries"][0], cams, meta)
        warm = client.localize(normal_req, normal_imgs)  # model first-use costs out of the idle figure
        time.sleep(2.0)
        idle = 0.0
        for _ in range(20):
            idle = max(idle, rss_tree_mb(server.pid))
            time.sleep(0.05)
        bombs, many = bomb_batch(), many_frames_batch()
        gb = int(args.chunked_gb * 1e9)

        def auth(k: int, with_key: bool = True) -> dict[str, str]:
            return {"Authorization": f"Bearer {attack_key(k % args.clients)}"} if with_key else {}

        def chunked(with_key: bool) -> Callable[[int], RawAnswer]:
            def send(k: int) -> RawAnswer:
                hdrs = {"Content-Type": "application/json", **auth(k, with_key)}
                return raw_request(
                    port, "POST", "/v1/localize", hdrs, endless(total=gb), chunked=True, timeout_s=args.timeout_s
                )

            return send

        def body(data_: bytes) -> Callable[[int], RawAnswer]:
            def send(k: int) -> RawAnswer:
                hdrs = {"Content-Type": "application/json", "Content-Length": str(len(data_)), **auth(k)}
                return raw_request(port, "POST", "/v1/localize", hdrs, [data_], timeout_s=args.timeout_s)

            return send

        attacks = {
            "chunked-1GB-no-key": chunked(False),
            "chunked-1GB-client-key": chunked(True),
            "png-bombs-client-key": body(bombs),
            "20000-frames-client-key": body(many),
        }
        for name, send in attacks.items():
            results[name] = run_attack(
                send, args.clients, args.repeat, server.pid, idle, url, (normal_req, normal_imgs), args.timeout_s
            )
            print(name, results[name], flush=True)
        ready = requests.get(url + "/readyz", timeout=30).status_code
    finally:
        stop_server(server)

    ok = ready == 200 and all(
        r["all_4xx"] and r["peak_above_idle_mb"] <= args.budget_mb and r["normal_200"] == r["normal_batches"] > 0
        for r in results.values()
    )
    report = {
        "clients": args.clients,
        "repeat": args.repeat,
        "workers": args.workers,
        "chunked_gb": args.chunked_gb,
        "idle_rss_mb": round(idle, 1),
        "budget_mb": args.budget_mb,
        "warm_status": warm.get("status"),
        "ready_after": ready,
        "attacks": results,
        "pass": ok,
        "machine": f"{platform.machine()} {platform.python_version()}, shared CPU (other jobs running)",
        "date": time.strftime("%Y-%m-%d"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"\nidle RSS (server + workers): {idle:.0f} MB; {args.clients} clients x {args.repeat} requests per attack")
    print(
        "| attack | answers | median MB sent before the answer | peak RSS above idle (MB) | normal batches 200 "
        "| normal median s |"
    )
    print("|---|---|---:|---:|---|---:|")
    for name, r in results.items():
        ans = ", ".join(f"{k}: {v}" for k, v in sorted(r["answers"].items()))
        print(
            f"| {name} | {ans} | {r['median_sent_mb']} | {r['peak_above_idle_mb']} | "
            f"{r['normal_200']}/{r['normal_batches']} | {r['normal_median_s']} |"
        )
    print(f"\nready afterwards: {ready}; pass: {ok}; wrote {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
