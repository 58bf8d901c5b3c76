"""Hardening round 2 (issue 19, service side): the review's attacks measured against a real uvicorn server
(in this process, configured as ``marloc serve`` configures it: tests/_api_server.LiveServer), and the cost of
decoding in stoppable processes next to decoding in-process.

    nice -n 10 python bench/hardening2.py --out bench/results/hardening2.json [--skip-attacks]

Prints one table per part and writes everything to ``--out``. The attacks are the criteria of issue 19:
OSCP 1 MB of empty sensors; two progressive-JPEG scan bombs in flight and another client's 3-frame batch (with
the default limits, and with the scan limit lifted so that only the decode time limit acts); 60 connections
dripping header lines; a 20 MP RGBA16 PNG; 150 wrong keys. Memory is this process's resident size (the server
runs in it) plus the decoder children's peak.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import requests  # noqa: E402

from tests._api_server import auth, live_server  # noqa: E402
from tests.test_api_hardening import (  # noqa: E402
    CLIENT,
    OTHER,
    Watch,
    _closing,
    _decoder_hwm_kb,
    _drip,
    _open,
    _reset_decoder_hwm,
    frame,
    png16_rgba,
    scan_bomb,
    small_jpeg,
)

ADMIN = "hardening-admin-key-0001"


def _post(url: str, key: str, body: bytes | dict, path: str = "/v1/localize", timeout: float = 180.0):
    t = time.monotonic()
    if isinstance(body, dict):
        r = requests.post(url + path, json=body, headers=auth(key), timeout=timeout)
    else:
        r = requests.post(url + path, data=body, headers={**auth(key), "Content-Type": "application/json"},
                          timeout=timeout)
    return r, time.monotonic() - t


def attacks(tmp: Path) -> dict:
    out: dict = {}
    keys = dict(admin_keys=frozenset({f"ops:{ADMIN}"}), client_keys=frozenset({f"alice:{CLIENT}", f"bob:{OTHER}"}))
    lax = dict(rate_limit_per_s=1000.0, rate_limit_burst=1000, max_concurrent=64)
    with live_server(cache_dir=tmp / "a", workers=1, **keys, **lax) as srv:
        # OSCP amplification
        body = b'{"id": "amp", "sensorReadings": [], "sensors": [' + b",".join([b"{}"] * 330_000) + b"]}"
        with Watch(srv.url) as w:
            r, took = _post(srv.url, CLIENT, body, "/scrs/geopose")
            time.sleep(0.3)
        out["oscp_amplification"] = {"body_bytes": len(body), "status": r.status_code, "seconds": round(took, 3),
                                     "answer_bytes": len(r.content), "rss_growth_mb": round(w.rss_growth_mb, 1),
                                     "worst_healthz_s": round(w.worst_health_s, 3)}
        # scan bombs, default limits
        out["scan_bombs_default"] = _bombs(srv.url)
        # 16-bit PNG
        data = png16_rgba(5000, 4000)
        cam = {"model": "PINHOLE", "width": 5000, "height": 4000, "params": [4000.0, 4000.0, 2500.0, 2000.0]}
        batch = json.dumps({"frames": [frame(0, data, cam)]}).encode()
        base = _reset_decoder_hwm()
        with Watch(srv.url) as w:
            r, took = _post(srv.url, CLIENT, batch)
        child = (_decoder_hwm_kb() - base) / 1024.0
        out["png16_20mp"] = {"png_bytes": len(data), "status": r.status_code, "seconds": round(took, 3),
                             "api_rss_growth_mb": round(w.rss_growth_mb, 1), "decoder_peak_growth_mb": round(child, 1)}
        # dripping headers, default 10 s header timeout
        with Watch(srv.url) as w, _closing(_drip(srv.port, 60, 5.0, 50.0)) as socks:
            opened = []
            for t in (1, 5, 9, 12, 15, 45):
                time.sleep(t - (opened[-1][0] if opened else 0))
                opened.append((t, _open(socks)))
        out["drip_60_default"] = {"open_after_s": dict(opened), "worst_healthz_s": round(w.worst_health_s, 3)}
    with live_server(cache_dir=tmp / "b", workers=1, **keys, **lax, max_jpeg_scans=100_000) as srv:
        out["scan_bombs_scan_limit_lifted"] = _bombs(srv.url)
    with live_server(cache_dir=tmp / "c", workers=1, **keys) as srv:
        codes = [_post(srv.url, f"wrong-key-{i:012d}", {})[0].status_code for i in range(150)]
        out["wrong_keys_150"] = {"first_429_at": codes.index(429) + 1 if 429 in codes else None,
                                 "answers": {str(c): codes.count(c) for c in sorted(set(codes))}}
    return out


def _bombs(url: str) -> dict:
    bomb = scan_bomb(4000, 4000, 2000)
    cam = {"model": "PINHOLE", "width": 4000, "height": 4000, "params": [3000.0, 3000.0, 2000.0, 2000.0]}
    bomb_batch = {"frames": [frame(0, bomb, cam)]}
    small = {"frames": [frame(i, small_jpeg(i)) for i in range(3)]}
    with ThreadPoolExecutor(2) as ex:
        futs = [ex.submit(_post, url, k, bomb_batch) for k in (CLIENT, ADMIN)]
        time.sleep(0.5)
        r, took = _post(url, OTHER, small)
        bombs = [(f.result()[0].status_code, round(f.result()[1], 2)) for f in futs]
    return {"bomb_bytes": len(bomb), "bombs": bombs, "small_batch_status": r.status_code,
            "small_batch_s": round(took, 3)}


def decode_cost(rounds: int) -> dict:
    """A 10-frame 1920x1080 JPEG batch: in-process decode_image (2 threads, as before) vs the decoder processes
    (2 threads, each handing to a process), alternating, ``rounds`` each."""
    from reference_cache.images import ImageLimits, decode_image
    from service.api.decode import decode_all

    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (270, 480, 3), dtype=np.uint8), (1920, 1080))
    frames = [cv2.imencode(".jpg", np.roll(base, 37 * i, axis=1), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
              for i in range(10)]
    limits = ImageLimits()
    pool = ThreadPoolExecutor(2)
    decode_all(frames[:2], limits, 30.0)  # start the children
    inproc, procs = [], []
    for _ in range(rounds):
        t = time.perf_counter()
        list(pool.map(lambda d: decode_image(d, limits), frames))
        inproc.append(time.perf_counter() - t)
        t = time.perf_counter()
        res = decode_all(frames, limits, 30.0)
        procs.append(time.perf_counter() - t)
        assert all(isinstance(x, np.ndarray) for x in res)
    med_in, med_pr = statistics.median(inproc), statistics.median(procs)
    return {"batch": "10 x 1920x1080 JPEG", "rounds": rounds, "in_process_median_s": round(med_in, 4),
            "processes_median_s": round(med_pr, 4), "ratio": round(med_pr / med_in, 2),
            "in_process_min_s": round(min(inproc), 4), "processes_min_s": round(min(procs), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("bench/results/hardening2.json"))
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--skip-attacks", action="store_true")
    args = ap.parse_args()
    res: dict = {"when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "python": platform.python_version(),
                 "load_avg": list(__import__("os").getloadavg())}
    res["decode_cost"] = decode_cost(args.rounds)
    d = res["decode_cost"]
    print(f"{'decoding':<28} {'median s':>9} {'min s':>8}")
    print(f"{'in-process (before)':<28} {d['in_process_median_s']:>9.4f} {d['in_process_min_s']:>8.4f}")
    print(f"{'decoder processes (now)':<28} {d['processes_median_s']:>9.4f} {d['processes_min_s']:>8.4f}"
          f"   x{d['ratio']}")
    if not args.skip_attacks:
        with tempfile.TemporaryDirectory() as tmp:
            res["attacks"] = attacks(Path(tmp))
        for name, v in res["attacks"].items():
            print(f"{name:<30} {json.dumps(v)}")
    res["load_avg_end"] = list(__import__("os").getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
