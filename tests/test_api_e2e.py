"""End to end on every dev scene: ``marloc serve`` -> ``marloc-client ingest-scene`` -> ``marloc-client replay``
-> ``poses.txt``, scored like ``marloc bench`` on the same scene and config: recall@(0.25 m, 2°) must agree
within 2 points (the API must not lose accuracy; images travel as stored and runs are seeded).

The anchor is far from the origin (47.37 N, 8.54 E, 400 m), so the answers go through ECEF and ENU for real.
The ``marloc bench`` side is the session's default run of the scene (tests/_scene_runs.py: the very
``run_scene`` the command runs, shared with tests/test_real_scenes.py, so no scene is benched twice); one server
serves every scene, each at its own anchor. Needs ../shared/data (a failure in CI); slow.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import requests

from evaluation.metrics import score_files
from tests._api_server import ANCHOR, SHARED_DATA, free_port
from tests._infra import console_script

SCENES = ["kitti00", "strecha-fountain", "strecha-herzjesus", "tum-longoffice", "tum-rpy"]
BIN = Path(sys.executable).parent
pytestmark = [
    pytest.mark.shared_data,
    pytest.mark.slow,
]


def _exe(name: str) -> str:
    return console_script(name)


def serve(cache: Path, log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
    proc = subprocess.Popen(
        [_exe("marloc"), "serve", "--host", "127.0.0.1", "--port", str(port), "--cache", str(cache),
         "--workers", "1"],
        stdout=log.open("w"), stderr=subprocess.STDOUT, env=env,
    )
    url = f"http://127.0.0.1:{port}"
    end = time.monotonic() + 180
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"marloc serve exited: {log.read_text()[-2000:]}")
        try:
            if requests.get(url + "/readyz", timeout=2).status_code == 200:
                return proc, url
        except requests.ConnectionError:
            pass
        time.sleep(0.3)
    proc.kill()
    raise RuntimeError("marloc serve not ready")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One ``marloc serve`` (keyless, one worker) for every scene of the module: each scene is ingested at its own
    anchor (:func:`anchor_of`), ~11 km from the next, so no scene's references are candidates for another's."""
    work = tmp_path_factory.mktemp("e2e-serve")
    proc, url = serve(work / "cache", work / "serve.log")
    try:
        yield url, work / "serve.log"
    finally:
        proc.terminate()
        proc.wait(30)


def anchor_of(scene: str) -> tuple[float, float, float]:
    """Where ``scene`` is geo-registered: ANCHOR moved north by 0.1 deg per scene of :data:`SCENES`."""
    lat, lon, h = ANCHOR
    return lat + 0.1 * SCENES.index(scene), lon, h


@pytest.mark.parametrize("scene", SCENES)
def test_api_matches_bench(scene, tmp_path, server, default_runs):
    root = SHARED_DATA / scene
    url, log = server
    anchor = ",".join(str(v) for v in anchor_of(scene))
    run = default_runs[scene]  # what `marloc bench SCENE` gives (the session's run, shared with test_real_scenes)
    client = [_exe("marloc-client"), "--server", url]
    subprocess.run([*client, "ingest-scene", str(root), "--anchor", anchor], check=True, capture_output=True,
                   timeout=1800)
    t0 = time.perf_counter()
    subprocess.run([*client, "replay", str(root), "--anchor", anchor, "--out", str(tmp_path / "api")],
                   check=True, capture_output=True, timeout=3600)
    t_api = time.perf_counter() - t0
    assert "UNAUTHENTICATED" in log.read_text()  # keyless mode says so at start
    gt, queries = root / "groundtruth.txt", root / "queries.json"
    api = score_files(tmp_path / "api" / "poses.txt", gt, queries)
    bench = score_files(run.out_dir / "poses.txt", gt, queries)
    lines = (tmp_path / "api" / "requests.jsonl").read_text().splitlines()
    reqs = [json.loads(x) for x in lines]
    n_seq = len(json.loads(queries.read_text())["queries"])
    assert len(reqs) == n_seq and all(r["http_status"] == 200 for r in reqs)
    assert set(reqs[0]) == {"query_id", "seconds", "http_status"}
    report = {"scene": scene, "api": api, "bench": bench, "api_replay_s": round(t_api, 1),
              "bench_s": round(sum(run.seconds), 1),
              "median_request_s": sorted(r["seconds"] for r in reqs)[len(reqs) // 2]}
    out = Path(os.environ.get("MARLOC_E2E_REPORT_DIR", tmp_path))
    out.mkdir(parents=True, exist_ok=True)
    (out / f"e2e-{scene}.json").write_text(json.dumps(report, indent=2))
    assert abs(api["recall_25cm_2deg"] - bench["recall_25cm_2deg"]) <= 0.02, report
