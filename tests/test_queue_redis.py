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


def test_job_serializer_is_json_and_keeps_bytes():
    from service.api.queue.arq_redis import dumps, loads

    job = {"t": 1, "f": "marloc_localize", "a": ["job-1", {"v": 1, "parts": {"i0": b"\x00\xffJPEG"}, "x": 1.5}],
           "k": {}, "et": 123}
    data = dumps(job)
    assert data.startswith(b"{") and b"JPEG" not in data  # JSON, bytes as base64
    back = loads(data)
    assert back["a"][1]["parts"]["i0"] == b"\x00\xffJPEG" and back["a"][1]["x"] == 1.5
    assert loads(dumps({"r": ValueError("boom")}))["r"] == {"error": "ValueError", "detail": "boom"}


class _OpensAFileWhenUnpickled:
    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_a_pickled_job_written_to_redis_runs_nothing(replicas, scene_dir, tmp_path):
    """Someone who can write to Redis enqueues a job the way arq does by default (pickle) whose unpickling would
    create a file: a replica picks it up, its JSON deserializer refuses it and arq drops the job (its key and its
    queue entry are gone), no file appears, and the replicas go on running real jobs.

    The job id is unique per run and the job key expires by itself (``_expires``), so a killed run leaves nothing
    behind that a later run (or another engineer's) could collide with."""
    import asyncio
    import uuid

    import redis
    from arq import create_pool
    from arq.connections import RedisSettings
    from arq.constants import job_key_prefix

    from service.api.queue.arq_redis import FUNCTION

    a, b = replicas
    marker = tmp_path / "pwned"
    job_id = f"{a.service.settings.redis_prefix}evil-{uuid.uuid4().hex}"
    queue_name = a.service.queue.queue_name

    async def enqueue() -> None:
        pool = await create_pool(RedisSettings.from_dsn(a.service.settings.redis_url))  # arq's default: pickle
        try:
            job = await pool.enqueue_job(
                FUNCTION, "evil", _OpensAFileWhenUnpickled(str(marker)), _job_id=job_id,
                _queue_name=queue_name, _expires=120,
            )
            assert job is not None
        finally:
            await pool.aclose()

    r = redis.Redis.from_url(a.service.settings.redis_url)
    try:
        asyncio.run(enqueue())
        assert r.exists(job_key_prefix + job_id) and r.zscore(queue_name, job_id) is not None
        end = time.monotonic() + 30  # both replicas poll every 0.2 s
        while time.monotonic() < end and (r.exists(job_key_prefix + job_id) or r.zscore(queue_name, job_id)):
            time.sleep(0.05)
        assert not r.exists(job_key_prefix + job_id), "no replica picked the pickled job up within 30 s"
        assert r.zscore(queue_name, job_id) is None, "the refused job is still queued"
    finally:
        r.delete(job_key_prefix + job_id)
        r.zrem(queue_name, job_id)
        r.close()
    assert not marker.exists()
    r = requests.post(a.url + "/v1/localize/jobs", json=localize_request(scene_dir), timeout=60)
    assert r.status_code == 202, r.text
    end = time.monotonic() + 120
    while time.monotonic() < end:
        job = requests.get(b.url + r.json()["status_url"], timeout=10).json()
        if job["status"] in ("succeeded", "failed"):
            break
        time.sleep(0.2)
    assert job["status"] == "succeeded", job
    assert not marker.exists()
