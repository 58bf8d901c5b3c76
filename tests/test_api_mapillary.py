"""The admin Mapillary import jobs over HTTP, against a fake Graph API on 127.0.0.1: 202 + job id, progress,
summary, the token never comes back; the Graph API's address is the operator's (a body naming one is refused);
a job can be cancelled (DELETE) and nothing is half-stored; concurrent imports are capped (503 with
Retry-After); shutdown cancels running imports."""

from __future__ import annotations

import json
import threading
import time
from http.server import ThreadingHTTPServer

import pytest
import requests

from reference_cache.stores import open_store
from service.api.settings import Settings
from tests._api_server import LiveServer, auth, live_server
from tests.test_api_contract import assert_problem
from tests.test_cache_mapillary import LAT0, LON0, TOKEN, FakeGraph, make_handler, populate

ADMIN = "mapillary-admin-key-0001"

BBOX = [LON0 - 1e-3, LAT0 - 1e-3, LON0 + 1e-3, LAT0 + 1e-3]


@pytest.fixture(scope="module")
def _graph_server():
    g = FakeGraph(max_limit=2000, page_size=3)
    srv = ThreadingHTTPServer(("127.0.0.1", 0), make_handler(g))
    g.base = f"http://127.0.0.1:{srv.server_address[1]}"
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield g
    srv.shutdown()
    srv.server_close()


@pytest.fixture()
def fake_graph(_graph_server):
    """The module's fake Graph API, emptied for each test."""
    g = _graph_server
    g.entities.clear()
    g.thumbs.clear()
    g.log.clear()
    g.override, g.thumb_delay_s = None, 0.0
    yield g
    g.thumb_delay_s = 0.0


def server_settings(g: FakeGraph, tmp_path, **over) -> dict:
    kw = dict(
        cache_dir=tmp_path / "cache",
        workers=1,
        admin_keys=frozenset({ADMIN}),
        mapillary_api_base=g.base,
        mapillary_allow_http_loopback=True,
        mapillary_image_hosts=[g.cdn_host],
    )
    kw.update(over)
    return kw


@pytest.fixture(scope="module")
def _shared_server(_graph_server, tmp_path_factory):
    with live_server(**server_settings(_graph_server, tmp_path_factory.mktemp("imports"))) as srv:
        yield srv


@pytest.fixture()
def server(_shared_server, fake_graph):
    """One server for the module (its workers load once), its cache emptied and its settings restored for each
    test; every test leaves no import running."""
    srv = _shared_server
    for rec in srv.service.store.list(limit=100000).records:
        srv.service.store.delete(rec.id)
    s = srv.service.settings
    s.mapillary_allow_http_loopback, srv.service.imports.max_concurrent = True, 2
    yield srv
    fake_graph.thumb_delay_s = 0.0
    for job in srv.service.jobs.list(kind="mapillary-import"):
        srv.service.imports.cancel(job.job_id)
    end = time.monotonic() + 30
    while srv.service.imports.running and time.monotonic() < end:
        time.sleep(0.05)


def start_import(srv, **body) -> requests.Response:
    req = {"bbox": BBOX, "access_token": TOKEN, "limit": 50, **body}
    return requests.post(srv.url + "/v1/admin/imports/mapillary", json=req, headers=auth(ADMIN), timeout=30)


def wait_job(srv, url: str, states=("succeeded", "failed", "cancelled"), timeout_s: float = 120) -> dict:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        job = requests.get(srv.url + url, headers=auth(ADMIN), timeout=10).json()
        if job["status"] in states:
            return job
        time.sleep(0.1)
    raise AssertionError(f"job not in {states}: {job}")


def test_mapillary_import_job(fake_graph, server):
    good = populate(fake_graph, n_good=4)
    srv = server
    r = start_import(srv)
    assert r.status_code == 202, r.text
    job = wait_job(srv, r.json()["status_url"])
    assert job["status"] == "succeeded", job
    assert job["result"]["done"] == len(good) and job["progress"]["done"] == len(good)
    assert job["result"]["failed"] >= 1  # the malformed entities are refused, with reasons
    assert TOKEN not in json.dumps(job)
    refs = requests.get(srv.url + "/v1/admin/references", headers=auth(ADMIN), timeout=10).json()
    assert refs["count"] == len(good) and all(x["source"] == "mapillary" for x in refs["references"])
    assert refs["references"][0]["attribution"]
    # the thumbnails came without the token (the fake CDN answers 400 to a request carrying it)
    assert not any(f["code"] == "download_failed" for f in job["result"]["failures"])


def test_a_body_cannot_choose_the_graph_api_host(fake_graph, server):
    populate(fake_graph, n_good=2)
    n_jobs = server.service.jobs.count()
    r = start_import(server, api_base="http://127.0.0.2:9/")
    assert_problem(r, 422, "invalid-request")
    assert "api_base" in r.text
    assert server.service.jobs.count() == n_jobs and not fake_graph.log


def test_operator_base_must_be_https_unless_loopback_http_is_allowed(fake_graph, server):
    server.service.settings.mapillary_allow_http_loopback = False  # the operator did not allow plain http
    r = start_import(server)
    body = assert_problem(r, 422, "invalid-request")
    assert "https" in body["detail"] and not fake_graph.log


def test_cancel_stops_the_import_and_stores_nothing_half(fake_graph, server):
    populate(fake_graph, n_good=12)
    fake_graph.thumb_delay_s = 0.3
    srv = server
    url = start_import(srv).json()["status_url"]
    end = time.monotonic() + 60
    while time.monotonic() < end and srv.service.store.count() < 1:
        time.sleep(0.05)
    r = requests.delete(srv.url + url, headers=auth(ADMIN), timeout=10)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled"
    # the importer stops: no more images arrive, the job stays cancelled, and its thread is gone
    end = time.monotonic() + 30
    while srv.service.imports.running and time.monotonic() < end:
        time.sleep(0.05)
    assert srv.service.imports.running == 0
    n = srv.service.store.count()
    assert 1 <= n < 12
    time.sleep(0.5)
    job = requests.get(srv.url + url, headers=auth(ADMIN), timeout=10).json()
    assert job["status"] == "cancelled" and srv.service.store.count() == n
    assert srv.service.store.verify().ok  # every stored reference is whole
    # cancelling again answers the same; an unknown job is 404; a finished one is 409
    assert requests.delete(srv.url + url, headers=auth(ADMIN), timeout=10).json()["status"] == "cancelled"
    assert_problem(requests.delete(srv.url + url + "x", headers=auth(ADMIN), timeout=10), 404, "not-found")
    fake_graph.thumb_delay_s = 0.0
    done_url = start_import(srv).json()["status_url"]
    assert wait_job(srv, done_url)["status"] == "succeeded"
    assert_problem(requests.delete(srv.url + done_url, headers=auth(ADMIN), timeout=10), 409, "job-finished")
    assert requests.get(srv.url + "/readyz", timeout=10).status_code == 200


def test_concurrent_imports_are_capped(fake_graph, server):
    populate(fake_graph, n_good=6)
    fake_graph.thumb_delay_s = 0.5
    server.service.imports.max_concurrent = 1  # (MARLOC_MAX_CONCURRENT_IMPORTS=1)
    srv = server
    first = start_import(srv)
    assert first.status_code == 202
    n_jobs = srv.service.jobs.count()
    second = start_import(srv)
    assert_problem(second, 503, "imports-saturated")
    assert int(second.headers["retry-after"]) >= 1
    assert srv.service.jobs.count() == n_jobs  # the refused one left no job behind
    requests.delete(srv.url + first.json()["status_url"], headers=auth(ADMIN), timeout=10)
    end = time.monotonic() + 30
    while srv.service.imports.running and time.monotonic() < end:
        time.sleep(0.05)
    fake_graph.thumb_delay_s = 0.0
    assert start_import(srv).status_code == 202


def test_shutdown_cancels_running_imports(fake_graph, tmp_path):
    populate(fake_graph, n_good=12)
    fake_graph.thumb_delay_s = 0.3
    srv = LiveServer(Settings(**server_settings(fake_graph, tmp_path))).start()
    try:
        url = start_import(srv).json()["status_url"]
        end = time.monotonic() + 60
        while srv.service.store.count() < 1:
            assert time.monotonic() < end, "the import stored nothing within 60 s"
            time.sleep(0.05)
        svc = srv.service
    finally:
        srv.stop()
    assert svc.imports.running == 0
    job = svc.jobs.get(url.rsplit("/", 1)[1])
    assert job.status == "cancelled" and "shut down" in job.progress["message"]
    store = open_store(tmp_path / "cache")
    n = store.count()
    assert 1 <= n < 12 and store.verify().ok
    store.close()


def test_a_job_cancelled_on_another_replica_stops(fake_graph, tmp_path):
    """Two replicas sharing job state in Redis: DELETE on one stops the import running on the other (it re-reads
    its job after every image). Needs Redis (skips on a laptop without it, fails under CI=true)."""
    from tests._infra import drop_prefix, new_prefix, redis_url

    url, prefix = redis_url(), new_prefix()
    populate(fake_graph, n_good=12)
    fake_graph.thumb_delay_s = 0.3
    servers = []
    try:
        for _ in range(2):
            kw = server_settings(fake_graph, tmp_path, redis_url=url, redis_prefix=prefix)
            servers.append(LiveServer(Settings(**kw)).start())
        a, b = servers
        status_url = start_import(a).json()["status_url"]
        end = time.monotonic() + 60
        while a.service.store.count() < 1 and time.monotonic() < end:
            time.sleep(0.05)
        r = requests.delete(b.url + status_url, headers=auth(ADMIN), timeout=10)
        assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
        end = time.monotonic() + 30
        while a.service.imports.running and time.monotonic() < end:
            time.sleep(0.05)
        assert a.service.imports.running == 0  # the replica running it noticed
        n = a.service.store.count()
        time.sleep(0.8)
        assert a.service.store.count() == n < 12 and a.service.store.verify().ok
        assert requests.get(a.url + status_url, headers=auth(ADMIN), timeout=10).json()["status"] == "cancelled"
    finally:
        fake_graph.thumb_delay_s = 0.0
        for s in servers:
            s.stop()
        drop_prefix(url, prefix)
