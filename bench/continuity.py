"""What continuity across a device's batches gains: ``kitti00/queries_stream.json`` (16 windows of one
continuous device session, one device frame) replayed through the API twice — as independent batches (no
``device_id``) and as one session (the file's ``device_id``: the service centres its reference search on the
position predicted from the previous answer). Prints accuracy and time of both and writes ``--out`` (JSON).

    python bench/continuity.py [--scene ../shared/data/kitti00] [--out bench/out/continuity.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ANCHOR = "47.37,8.54,400.0"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, default=REPO.parent / "shared" / "data" / "kitti00")
    ap.add_argument("--queries", default="queries_stream.json")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "continuity.json")
    args = ap.parse_args(argv)
    from evaluation.metrics import score_files

    tmp = Path(tempfile.mkdtemp(prefix="marloc-cont-"))
    port = 19000 + os.getpid() % 1000
    url = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--port",
            str(port),
            "--cache",
            str(tmp / "cache"),
            "--workers",
            "1",
        ],
        cwd=REPO,
        env=env,
        stdout=(tmp / "serve.log").open("w"),
        stderr=subprocess.STDOUT,
    )
    client = [sys.executable, "-m", "marloc_client.cli", "--server", url]
    cenv = dict(env, PYTHONPATH=str(REPO / "clients" / "python"))
    rows = {}
    try:
        for _ in range(600):
            r = subprocess.run([*client, "ready"], capture_output=True, env=cenv)
            if r.returncode == 0:
                break
            time.sleep(0.5)
        subprocess.run(
            [*client, "ingest-scene", str(args.scene), "--anchor", ANCHOR], check=True, env=cenv, capture_output=True
        )
        for name, extra in (("independent", ["--no-device-id"]), ("continuity", [])):
            out = tmp / name
            t0 = time.perf_counter()
            subprocess.run(
                [
                    *client,
                    "replay",
                    str(args.scene),
                    "--anchor",
                    ANCHOR,
                    "--out",
                    str(out),
                    "--queries",
                    args.queries,
                    *extra,
                ],
                check=True,
                env=cenv,
                capture_output=True,
            )
            wall = time.perf_counter() - t0
            m = score_files(out / "poses.txt", args.scene / "groundtruth.txt", args.scene / args.queries)
            secs = [json.loads(x)["seconds"] for x in (out / "requests.jsonl").read_text().splitlines()]
            rows[name] = {
                "metrics": m,
                "wall_s": round(wall, 1),
                "median_request_s": statistics.median(secs),
                "mean_request_s": statistics.mean(secs),
            }
    finally:
        server.terminate()
        server.wait(30)
    keys = (
        "pct_localized",
        "recall_10cm_1deg",
        "recall_25cm_2deg",
        "recall_50cm_5deg",
        "median_t_cm_localized",
        "median_r_deg_localized",
    )
    print(f"{'mode':<12} " + " ".join(f"{k:>22}" for k in keys) + f" {'median req s':>13}")
    for name, r in rows.items():
        print(
            f"{name:<12} " + " ".join(f"{r['metrics'].get(k)!s:>22}" for k in keys) + f" {r['median_request_s']:>13.2f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
