"""Async localize jobs over Redis (arq, :mod:`service.api.queue.arq_redis`) between two real servers on loopback:
a job accepted by one replica is answered by the other's ``GET /v1/localize/jobs/{id}``; its payload (the
request, base64 images moved to bytes) is enough for any replica to run it; job states are the API's
(queued | running | succeeded). Needs Redis (skips on a laptop without it, fails under CI=true)."""

from __future__ import annotations

import time

import pytest
import requests

from service.api.settings import Settings
from tests import test_api_contract as contract
from tests._api_server import LiveServer
from tests._infra import drop_prefix, new_prefix, redis_url
from tests.test_api_contract import check_answer_against_gt, localize_request, ref_uploads

scene_dir = contract.scene_dir  # the contract tests' synthetic scene (a module-scoped fixture)


@pytest.fixture(scope="module")
def replicas(tmp_path_factory, scene_dir):
    url, prefix = redis_url(), new_prefix()
    cache = tmp_path_factory.mktemp("cache")  # one SQLite folder shared by both replicas (same machine)
    servers = []
    try:
        for _ in range(2):
            s = Settings(cache_dir=cache, workers=1, queue_size=2, redis_url=url, redis_prefix=prefix, max_frames=8)
            servers.append(LiveServer(s).start())
        for body in ref_uploads(scene_dir):
            r = requests.post(servers[0].url + "/v1/admin/references", json=body, timeout=60)
            assert r.status_code in (200, 201), r.text
        yield servers
    finally:
        for s in servers:
            s.stop()
        drop_prefix(url, prefix)


def test_job_accepted_by_one_replica_is_answered_by_the_other(replicas, scene_dir):
    a, b = replicas
    assert a.service.queue.backend == "arq" and a.service.state.backend == "redis"
    r = requests.post(a.url + "/v1/localize/jobs", json=localize_request(scene_dir), timeout=60)
    assert r.status_code == 202, r.text
    url = r.json()["status_url"]
    seen = set()
    end = time.monotonic() + 120
    while time.monotonic() < end:
        job = requests.get(b.url + url, timeout=10).json()
        seen.add(job["status"])
        if job["status"] in ("succeeded", "failed"):
            break
        time.sleep(0.1)
    assert job["status"] == "succeeded", job
    assert seen <= {"queued", "running", "succeeded"}
    assert job["expires_at"] == pytest.approx(job["finished_at"] + 3600)
    assert check_answer_against_gt(job["result"], scene_dir, None) >= 5
    assert requests.get(a.url + url, timeout=10).json()["status"] == "succeeded"
    assert requests.get(b.url + "/v1/localize/jobs/nope", timeout=10).status_code == 404
