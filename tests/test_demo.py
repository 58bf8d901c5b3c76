"""``marloc demo`` against a real ``marloc serve`` (subprocess, loopback, own cache, an admin key), with the sample
shipped in ``examples/sample-office`` only: no ``../shared`` is read.

The demo must ingest the sample, localize its two batches, print every frame and a summary, and exit 0 only when
>= 10 frames are claimed and all lie within (0.25 m, 2 deg) of the sample's ground truth; with stricter thresholds
(a copy of the sample) the same run must exit 1, and a wrong key must exit non-zero with a clear word.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import requests

from service.demo import default_sample_dir
from tests._api_server import installed, marloc_serve

SAMPLE = default_sample_dir()
ADMIN_KEY = "demo-admin-key-0123456789"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo")
    with marloc_serve(tmp, {"MARLOC_ADMIN_API_KEYS": ADMIN_KEY}) as url:
        yield url, tmp


def _demo(url: str, cwd: Path, *extra: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
    return subprocess.run([installed("marloc"), "demo", "--server", url, *extra], capture_output=True, text=True,
                          timeout=600, env=env, cwd=cwd)


def test_sample_is_small_licensed_and_complete():
    files = [p for p in SAMPLE.rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) <= 3 * 1024 * 1024
    assert "CC BY 4.0" in (SAMPLE / "LICENSE.md").read_text()
    meta = json.loads((SAMPLE / "sample.json").read_text())
    assert len(meta["anchor"]) == 3 and meta["license"] == "CC-BY-4.0"
    queries = json.loads((SAMPLE / "queries.json").read_text())
    assert [len(q["frames"]) for q in queries["queries"]] == [7, 6]
    gt = [ln.split()[0] for ln in (SAMPLE / "groundtruth.txt").read_text().splitlines() if not ln.startswith("#")]
    refs = [ln.split()[0] for ln in (SAMPLE / "references.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(gt) == 13 and len(refs) == 3
    for name in gt + refs:
        assert (SAMPLE / name).read_bytes()[:2] == b"\xff\xd8", name  # JPEG


def test_demo_localizes_the_sample(server):
    url, tmp = server
    r = _demo(url, tmp, "--api-key", ADMIN_KEY)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert any("references: 3 accepted" in ln for ln in lines)
    frame_lines = [ln for ln in lines if ln.startswith("  ") and ".jpg" in ln]
    assert len(frame_lines) == 13
    summary = next(ln for ln in lines if ln.startswith("summary:"))
    claimed = int(summary.split()[1].split("/")[0])
    assert claimed >= 10 and summary.endswith("PASS")
    assert f"{url}/console" in r.stdout
    # the service saw the references and the batches through the API
    refs = requests.get(url + "/v1/admin/references", headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=10)
    assert sorted(r["source_id"] for r in refs.json()["references"]) == sorted(
        f"sample-office/{ln.split()[0]}"
        for ln in (SAMPLE / "references.txt").read_text().splitlines()
        if not ln.startswith("#")
    )


def test_demo_fails_when_claims_are_off_the_thresholds(server, tmp_path):
    url, tmp = server
    strict = tmp_path / "strict-sample"
    shutil.copytree(SAMPLE, strict)
    meta = json.loads((strict / "sample.json").read_text())
    meta["claim_thresholds"] = {"translation_m": 0.0001, "rotation_deg": 0.001}
    (strict / "sample.json").write_text(json.dumps(meta))
    r = _demo(url, tmp, "--api-key", ADMIN_KEY, "--sample", str(strict))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "TOO FAR" in r.stdout and "FAIL" in r.stdout


def test_demo_with_a_wrong_key_says_so(server):
    url, tmp = server
    r = _demo(url, tmp, "--api-key", "not-a-key")
    assert r.returncode != 0
    assert "admin key" in r.stdout
