"""Scale-out end to end: HAProxy (``docker/haproxy.cfg``, the deployment's own file) in front of 2 real
``marloc serve --redis`` replicas (1 worker each) on loopback, with a private ``redis-server`` this module may
kill and restart, on the dev scene tum-longoffice.

Store: the replicas share a PostgreSQL/PostGIS store (a fresh ``marloc_test_<random>`` database, blobs in
PostgreSQL, dropped afterwards).

Checks, each with nothing lost and no 500:
- ``marloc-client ingest-scene`` and ``replay`` through the balancer give the same poses as the embedded
  service (one ``marloc serve`` without Redis) on the same scene and cache;
- ``X-Marloc-Device`` pins one device's batches to one replica; without it requests are spread round robin;
- kill -9 of the replica running a synchronous batch: the client library retries (502 / reset) and the other
  replica answers;
- kill -9 of the replica running an accepted async job: the job completes on the other within 120 s of its
  acceptance (arq's lease: MARLOC_JOB_RUN_TIMEOUT_S=20 here, so it is re-run after at most 30 s);
- Redis connections dropped mid-traffic (``CLIENT KILL``): every request still answered; Redis gone: 503
  ``state-unavailable`` with Retry-After; Redis back: served again, async jobs run again, without a restart;
- PostgreSQL connections dropped mid-traffic (``pg_terminate_backend``): every request answered (a request on a
  dropped connection may get 503 with Retry-After and is retried by the client); the database refusing
  connections (``ALLOW_CONNECTIONS false`` + terminate): 503 ``store-unavailable`` with Retry-After; back: served
  again without a restart.

Needs haproxy, redis-server, PostgreSQL + PostGIS and ../shared/data: skipped with the reason on a laptop,
failed under CI=true.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import requests
from marloc_client.cli import sequence_request
from marloc_client.client import MarlocAPIError, MarlocClient
from marloc_client.scene import read_intrinsics, read_queries

from tests._api_server import ANCHOR, SHARED_DATA
from tests._infra import binary, haproxy_bin, shared_data
from tests._store_backends import PG_ADMIN_URL, new_database
from tools.cluster import SERVED_BY, Cluster, RedisServer, free_port

SCENE = SHARED_DATA / "tum-longoffice"
BIN = Path(sys.executable).parent
ANCHOR_ARG = ",".join(str(v) for v in ANCHOR)
pytestmark = [pytest.mark.shared_data("tum-longoffice"), pytest.mark.slow]


def _client_cli(
    server: str, *args: str, timeout: float = 600, api_key: str | None = None
) -> subprocess.CompletedProcess:
    exe = BIN / "marloc-client"
    key = ["--api-key", api_key] if api_key else []
    cmd = [str(exe) if exe.exists() else "marloc-client", "--server", server, "--retries", "5", *key, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory):
    binary("redis-server", hint="apt-get install redis-server")
    with RedisServer(tmp_path_factory.mktemp("redis")) as rs:
        yield rs


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, redis_server):
    shared_data(SCENE.name)
    haproxy_bin()
    store_url, drop = new_database()
    work = tmp_path_factory.mktemp("cluster")
    try:
        with Cluster(
            work,
            redis_url=redis_server.url,
            cache_dir=work / "unused",
            store_url=store_url,
            replicas=2,
            workers=1,
            env={"MARLOC_JOB_RUN_TIMEOUT_S": "20"},
        ) as c:
            r = _client_cli(c.url, "ingest-scene", str(SCENE), "--anchor", ANCHOR_ARG, api_key=c.api_key)
            assert r.returncode == 0, r.stderr[-2000:]
            yield c
    finally:
        drop()


def _requests() -> list[tuple[dict, dict]]:
    data = read_queries(SCENE, None)
    meta = {k: v for k, v in data.items() if k != "queries"}
    cams = read_intrinsics(SCENE / "intrinsics.txt")
    return [sequence_request(SCENE, q, cams, meta) for q in data["queries"]]


def _poses(path: Path) -> dict[tuple[str, str], list[float]]:
    out = {}
    for line in path.read_text().splitlines():
        p = line.split()
        out[(p[0], p[1])] = [float(v) for v in p[2:9]]
    return out


def test_replay_through_the_balancer_equals_the_embedded_service(cluster, tmp_path):
    r = _client_cli(cluster.url, "replay", str(SCENE), "--anchor", ANCHOR_ARG, "--out", str(tmp_path / "lb"),
                    api_key=cluster.api_key)
    assert r.returncode == 0, r.stderr[-2000:]
    port = free_port()
    log = open(tmp_path / "embedded.log", "w")
    cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--store", cluster.store_url]
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("MARLOC_")}
    proc = subprocess.Popen([*cmd, "--workers", "1"], stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        MarlocClient(f"http://127.0.0.1:{port}").wait_ready(300)
        r = _client_cli(
            f"http://127.0.0.1:{port}",
            "replay",
            str(SCENE),
            "--anchor",
            ANCHOR_ARG,
            "--out",
            str(tmp_path / "embedded"),
        )
        assert r.returncode == 0, r.stderr[-2000:]
    finally:
        proc.terminate()
        proc.wait(30)
    lb, emb = _poses(tmp_path / "lb" / "poses.txt"), _poses(tmp_path / "embedded" / "poses.txt")
    assert emb, "the embedded service localized nothing: nothing to compare"
    assert lb.keys() == emb.keys(), "the same frames must be claimed"
    for k in emb:
        diff = max(abs(a - b) for a, b in zip(lb[k], emb[k], strict=True))
        assert diff < 1e-6, f"{k}: pose differs by {diff}"


def test_device_header_pins_a_device_to_one_replica(cluster):
    req, images = _requests()[0]
    for dev in ("headset-a", "headset-b"):  # real batches: the answer of a pinned device comes from one replica
        c = MarlocClient(cluster.url, cluster.api_key, retries=3, device=dev)
        names = set()
        for _ in range(2):
            c.localize(req, images)
            names.add(c.last_response.headers[SERVED_BY])
        assert len(names) == 1, f"{dev} was served by {names}"
    # the hash pins each device and spreads devices over the replicas (16 devices: all on one replica would be a
    # balancer that ignores the header or hashes everything alike)
    served: dict[str, set[str]] = {}
    for dev in (f"device-{i:02d}" for i in range(16)):
        for _ in range(3):
            r = requests.get(cluster.url + "/healthz", headers={"X-Marloc-Device": dev}, timeout=5)
            served.setdefault(dev, set()).add(r.headers[SERVED_BY])
    assert all(len(v) == 1 for v in served.values()), f"a device moved between replicas: {served}"
    spread = {n for v in served.values() for n in v}
    assert spread == {n.name for n in cluster.nodes}, f"16 devices all went to {spread}: not spread"
    rr = {requests.get(cluster.url + "/healthz", timeout=5).headers[SERVED_BY] for _ in range(6)}
    assert rr == {n.name for n in cluster.nodes}, "without the header, requests go round robin"


def _kill_when_busy(cluster: Cluster, timeout_s: float = 60.0) -> int:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        i = cluster.busy_replica()
        if i is not None:
            cluster.kill(i)
            return i
        time.sleep(0.02)
    raise AssertionError("no replica started the batch")


def test_kill_replica_during_sync_batch(cluster):
    req, images = _requests()[1]
    client = MarlocClient(cluster.url, cluster.api_key, retries=5, device="headset-kill-sync")
    out: dict = {}

    def run() -> None:
        try:
            out["result"] = client.localize(req, images)
            out["served_by"] = client.last_response.headers.get(SERVED_BY)
        except Exception as exc:  # reported by the assertion below
            out["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    killed = _kill_when_busy(cluster)
    t.join(180)
    try:
        assert "error" not in out, out.get("error")
        assert out["result"]["num_frames"] == len(req["frames"])
        assert client.retried >= 1, "the request must have been retried after the kill"
        assert out["served_by"] != cluster.nodes[killed].name
    finally:
        cluster.restart(killed)


def test_kill_replica_holding_async_job(cluster):
    req, images = _requests()[0]
    client = MarlocClient(cluster.url, cluster.api_key, retries=5)
    acc = client.submit_localize_job(req, images)
    killed = _kill_when_busy(cluster)
    try:
        job = client.wait_localize_job(acc["job_id"], timeout_s=150, poll_s=0.5)
        assert job["status"] == "succeeded", job
        assert job["finished_at"] - job["created_at"] <= 120.0
        assert job["result"]["num_frames"] == len(req["frames"])
    finally:
        cluster.restart(killed)


def test_redis_dropped_and_gone(cluster, redis_server):
    import redis as redis_py

    reqs = _requests()
    client = MarlocClient(cluster.url, cluster.api_key, retries=10)
    admin = redis_py.Redis(port=redis_server.port)
    results, errors = [], []

    def traffic() -> None:
        for i in range(6):
            req, images = reqs[i % len(reqs)]
            try:
                results.append(client.localize({**req, "device_id": "headset-redis"}, images))
            except Exception as exc:
                errors.append(exc)

    t = threading.Thread(target=traffic)
    t.start()
    kills = 0
    while t.is_alive():  # drop every client connection (replicas' state and queue) while traffic runs
        kills += int(admin.client_kill_filter(_type="normal", skipme=True) or 0)
        time.sleep(0.3)
    t.join()
    assert not errors, errors
    assert len(results) == 6 and kills > 0
    acc = client.submit_localize_job(*reqs[0])
    assert client.wait_localize_job(acc["job_id"], timeout_s=120)["status"] == "succeeded"

    redis_server.kill()
    try:
        req, images = reqs[0]
        body = {**req, "device_id": "headset-redis"}
        r = requests.post(cluster.url + "/v1/localize", files=MarlocClient.multipart(body, images), timeout=120,
                          headers=cluster.auth)
        assert r.status_code == 503, r.text
        assert r.json()["type"].endswith("/state-unavailable") and int(r.headers["Retry-After"]) >= 1
        r = requests.get(cluster.url + "/v1/localize/jobs/" + acc["job_id"], timeout=120, headers=cluster.auth)
        assert r.status_code == 503 and "Retry-After" in r.headers
    finally:
        redis_server.start()  # same port, empty (no persistence)
    res = client.localize({**reqs[0][0], "device_id": "headset-redis"}, reqs[0][1])
    assert res["num_frames"] == len(reqs[0][0]["frames"])
    acc = client.submit_localize_job(*reqs[1])
    job = client.wait_localize_job(acc["job_id"], timeout_s=120)
    assert job["status"] == "succeeded", job
    with pytest.raises(MarlocAPIError) as e:
        client.get_localize_job("unknown-job")
    assert e.value.status == 404


def test_postgres_dropped_and_refusing(cluster):
    import psycopg

    db = psycopg.conninfo.conninfo_to_dict(cluster.store_url)["dbname"]
    kill_sql = (
        "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity WHERE datname = %s AND pid <> pg_backend_pid()"
    )
    reqs = _requests()
    client = MarlocClient(cluster.url, cluster.api_key, retries=10)
    results, errors = [], []

    def traffic() -> None:
        for i in range(6):
            req, images = reqs[i % len(reqs)]
            try:
                results.append(client.localize(req, images))
            except Exception as exc:
                errors.append(exc)

    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as admin:
        t = threading.Thread(target=traffic)
        t.start()
        dropped = 0
        while t.is_alive():  # every 3 s, drop every connection of the replicas and workers while traffic runs
            dropped += admin.execute(kill_sql, (db,)).fetchone()[0]
            t.join(3.0)
        t.join()
        assert not errors, errors
        assert len(results) == 6 and dropped > 0
        admin.execute(f'ALTER DATABASE "{db}" ALLOW_CONNECTIONS false')
        try:
            admin.execute(kill_sql, (db,))
            req, images = reqs[0]
            r = requests.post(cluster.url + "/v1/localize", files=MarlocClient.multipart(req, images), timeout=120,
                              headers=cluster.auth)
            assert r.status_code == 503, r.text
            assert r.json()["type"].endswith("/store-unavailable") and int(r.headers["Retry-After"]) >= 1
        finally:
            admin.execute(f'ALTER DATABASE "{db}" ALLOW_CONNECTIONS true')
    res = client.localize(*reqs[0])
    assert res["num_frames"] == len(reqs[0][0]["frames"])
