"""The admin endpoints behind the console (``/v1/admin/coverage``, ``traffic``, ``operations``) and the console's
static files, over HTTP against a real uvicorn server (no browser needed): the shipped sample is uploaded and its
two batches localized through the client; the recent-batches ring buffer keeps metadata only, is bounded, names
the key identity and never the key; every data endpoint needs an admin key."""

from __future__ import annotations

import json
import time

import pytest
import requests
from marloc_client import MarlocClient
from marloc_client.cli import sequence_request
from marloc_client.scene import read_intrinsics, read_queries

from service.api.auth import identity_of_key
from service.api.traffic import last_hour
from service.demo import default_sample_dir, load_sample, sample_reference_items
from tests._api_server import auth, live_server

SAMPLE = default_sample_dir()
ADMIN, CLIENT = "adm-console-key-0001", "cli-console-key-0001"


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with live_server(cache_dir=tmp_path_factory.mktemp("c") / "cache", workers=1, recent_batches=3,
                     admin_keys=frozenset({ADMIN}), client_keys=frozenset({CLIENT})) as s:
        sample = load_sample(SAMPLE)
        res = MarlocClient(s.url, ADMIN).upload_references(sample_reference_items(SAMPLE, sample))
        assert res["accepted"] == 3
        yield s


def _send_sample(url: str) -> list[dict]:
    client = MarlocClient(url, CLIENT)
    data = read_queries(SAMPLE)
    cams = read_intrinsics(SAMPLE / "intrinsics.txt")
    out = []
    for seq in data["queries"]:
        req, images = sequence_request(SAMPLE, seq, cams, {})
        req["device_id"] = "dev-" + seq["id"][-3:]
        out.append(client.localize(req, images))
    return out


def test_traffic_records_metadata_of_each_batch(srv):
    t0 = time.time()
    results = _send_sample(srv.url)
    tr = requests.get(srv.url + "/v1/admin/traffic", headers=auth(ADMIN), timeout=10).json()
    assert tr["maxlen"] == 3 and tr["count"] >= 2
    newest = tr["batches"][0]
    assert newest["query_id"] == results[-1]["query_id"] and newest["device_id"] == "dev-q01"
    assert newest["identity"] == identity_of_key(CLIENT)
    assert newest["time"] >= t0 - 1 and newest["latency_s"] == pytest.approx(results[-1]["timings"]["total"])
    frames = results[-1]["frames"]
    claims = sum(f["status"] in ("localized", "propagated") for f in frames)
    c = newest["counts"]
    assert c["localized"] + c["propagated"] == claims and c["failed"] == len(frames) - claims
    assert set(newest["timings"]) == set(results[-1]["timings"])
    detail = requests.get(srv.url + f"/v1/admin/traffic/{newest['batch_id']}", headers=auth(ADMIN), timeout=10)
    d = detail.json()
    assert [f["image_id"] for f in d["frames"]] == [f["image_id"] for f in frames]
    for mine, theirs in zip(d["frames"], frames, strict=True):
        assert mine["status"] == theirs["status"]
        if theirs["geopose"]:
            assert mine["position"]["lat"] == pytest.approx(theirs["geopose"]["position"]["lat"], abs=1e-12)
            assert sum(v * v for v in mine["view_enu"]) == pytest.approx(1.0, abs=1e-5)
    assert {r["id"] for r in d["references_used"]} == {r["ref_id"] for r in results[-1]["references_used"]}
    text = json.dumps(d)
    assert CLIENT not in text and ADMIN not in text and len(text) < 20_000  # metadata only: no image bytes
    assert requests.get(srv.url + "/v1/admin/traffic/b_nope", headers=auth(ADMIN), timeout=10).status_code == 404


def test_ring_buffer_is_bounded(srv):
    _send_sample(srv.url)
    _send_sample(srv.url)
    tr = requests.get(srv.url + "/v1/admin/traffic?limit=100", headers=auth(ADMIN), timeout=10).json()
    assert tr["count"] == 3 == len(tr["batches"])
    times = [b["time"] for b in tr["batches"]]
    assert times == sorted(times, reverse=True)


def test_coverage_areas_sources_and_enu(srv):
    cov = requests.get(srv.url + "/v1/admin/coverage", headers=auth(ADMIN), timeout=10).json()
    assert cov["total"] == 3 and cov["areas"] == [{**cov["areas"][0], "count": 3}]
    assert cov["sources"] == [{"source": "upload", "count": 3}]
    assert len(cov["references"]) == 3 and not cov["truncated"] and cov["tiles"] is None
    anchor = load_sample(SAMPLE)["anchor"]
    o = cov["origin"]
    assert abs(o["lat"] - anchor[0]) < 1e-4 and abs(o["lon"] - anchor[1]) < 1e-4
    for r in cov["references"]:
        assert r["attribution"]["license"] == "CC-BY-4.0" and r["source_id"].startswith("sample-office/")
        assert max(abs(v) for v in r["enu"]) < 10 and sum(v * v for v in r["view_enu"]) == pytest.approx(1, abs=1e-5)
    far = requests.get(srv.url + "/v1/admin/coverage?lat=10&lon=10&radius_m=100", headers=auth(ADMIN), timeout=10)
    assert far.json()["references"] == [] and far.json()["total"] == 3
    bad = requests.get(srv.url + "/v1/admin/coverage?lat=10", headers=auth(ADMIN), timeout=10)
    assert bad.status_code == 422 and bad.headers["content-type"].startswith("application/problem+json")


def test_operations(srv):
    _send_sample(srv.url)  # the last hour holds batches of its own, whatever ran before in this module
    o = requests.get(srv.url + "/v1/admin/operations", headers=auth(ADMIN), timeout=10).json()
    assert o["workers"]["configured"] == 1 and o["workers"]["alive"] == 1
    assert o["queue"]["depth"] == 0 and o["queue"]["capacity"] >= 1
    assert o["config"]["features"] and o["config_hash"]
    assert o["state_backend"] == "memory" and o["recent_batches"]["maxlen"] == 3
    assert "admin_keys" not in o["service"] and "client_keys" not in o["service"]
    assert ADMIN not in json.dumps(o) and CLIENT not in json.dumps(o)
    h = o["last_hour"]
    entries = requests.get(srv.url + "/v1/admin/traffic", headers=auth(ADMIN), timeout=10).json()["batches"]
    assert h["batches"] == len(entries) and h["frames"] == sum(e["num_frames"] for e in entries)
    assert len(h["bins"]) == 12 and sum(b["batches"] for b in h["bins"]) == h["batches"]
    assert 0 < h["localized_ratio"] <= 1 and h["latency_s"]["p50"] <= h["latency_s"]["p90"] <= h["latency_s"]["p99"]


def test_last_hour_statistics():
    now = 10_000.0
    mk = lambda t, n, c, lat: {"time": t, "num_frames": n, "latency_s": lat,  # noqa: E731
                               "counts": {"localized": c, "propagated": 0, "failed": n - c}}
    es = [mk(now - 4000, 10, 10, 9.0), mk(now - 3000, 10, 5, 1.0), mk(now - 10, 10, 0, 3.0), mk(now, 4, 4, 2.0)]
    h = last_hour(es, now=now)
    assert h["batches"] == 3 and h["frames"] == 24  # the entry 4000 s old is outside the hour
    assert h["localized_ratio"] == pytest.approx(9 / 24)
    assert h["latency_s"]["p50"] == pytest.approx(2.0) and h["latency_s"]["p99"] == pytest.approx(2.98)
    assert [b["batches"] for b in h["bins"]] == [0, 0, 1] + [0] * 8 + [2]  # 300 s bins, oldest first


def test_every_data_endpoint_needs_an_admin_key(srv):
    for path in ("/v1/admin/coverage", "/v1/admin/traffic", "/v1/admin/traffic/x", "/v1/admin/operations"):
        assert requests.get(srv.url + path, timeout=10).status_code == 401
        assert requests.get(srv.url + path, headers=auth(CLIENT), timeout=10).status_code == 403
    for path in ("/console", "/console/", "/console/console.js", "/console/console.css"):
        r = requests.get(srv.url + path, timeout=10)
        assert r.status_code == 200 and "connect-src 'self'" in r.headers["content-security-policy"]
    html = requests.get(srv.url + "/console", timeout=10).text
    assert "http://" not in html.replace("http://www.w3.org", "") and "https://" not in html  # nothing external
    for bad in ("/console/..%2Fsettings.py", "/console/index.htm", "/console/x.js"):
        assert requests.get(srv.url + bad, timeout=10).status_code == 404


def test_traffic_in_redis_is_shared_by_replicas(tmp_path):
    """With Redis configured the ring buffer lives there: a batch answered by one replica is in the other's
    Traffic and Operations (needs Redis: skips on a laptop without it, fails under CI=true)."""
    from service.api.settings import Settings
    from tests._api_server import LiveServer
    from tests._infra import drop_prefix, new_prefix, redis_url

    url, prefix = redis_url(), new_prefix()
    servers = []
    try:
        for _ in range(2):
            s = Settings(cache_dir=tmp_path / "cache", workers=1, redis_url=url, redis_prefix=prefix,
                         recent_batches=5, admin_keys=frozenset({ADMIN}), client_keys=frozenset({CLIENT}))
            servers.append(LiveServer(s).start())
        a, b = servers
        assert a.service.state.backend == "redis"
        MarlocClient(a.url, ADMIN).upload_references(sample_reference_items(SAMPLE, load_sample(SAMPLE)))
        results = _send_sample(a.url)
        tr = requests.get(b.url + "/v1/admin/traffic", headers=auth(ADMIN), timeout=10).json()
        assert tr["maxlen"] == 5 and [e["query_id"] for e in tr["batches"]] == [r["query_id"] for r in results][::-1]
        one = requests.get(b.url + f"/v1/admin/traffic/{tr['batches'][0]['batch_id']}", headers=auth(ADMIN),
                           timeout=10).json()
        assert [f["status"] for f in one["frames"]] == [f["status"] for f in results[-1]["frames"]]
        ops = requests.get(b.url + "/v1/admin/operations", headers=auth(ADMIN), timeout=10).json()
        assert ops["state_backend"] == "redis" and ops["last_hour"]["batches"] == 2
        assert url not in json.dumps(ops)  # the Redis URL (it may carry a password) is not shown
    finally:
        for s in servers:
            s.stop()
        drop_prefix(url, prefix)


def test_coverage_reference_carries_the_stated_sigmas(tmp_path):
    """What the console shows per reference: the stated 1-sigma (E, N, U) and the capture, null where unstated;
    the page draws and lists them (console.js)."""
    from _cache_helpers import encode, textured_image, upload_meta

    from reference_cache.ingest import ingest_upload
    from reference_cache.stores import open_store
    from service.api.coverage import reference_view
    from service.api.schemas.console import CoverageReference

    store = open_store(tmp_path / "c")
    img = encode(textured_image(160, 120, 1))
    meta = upload_meta("s", position_sigma_m=[0.5, 0.5, 1.0], orientation_sigma_deg=2.0, capture_id="drive-3")
    stated = ingest_upload(store, img, meta, backends=[])
    plain = ingest_upload(store, img, upload_meta("p"), backends=[])
    origin = (stated.lat, stated.lon, stated.h)
    v = CoverageReference(**reference_view(stated, origin)).model_dump()
    assert v["position_sigma_m"] == [0.5, 0.5, 1.0] and v["orientation_sigma_deg"] == [2.0] * 3
    assert v["capture_id"] == "drive-3"
    p = CoverageReference(**reference_view(plain, origin)).model_dump()
    assert p["position_sigma_m"] is None and p["capture_id"] is None
    assert v["refined_position_sigma_m"] is None and p["refined_position_sigma_m"] is None
    import numpy as np

    from reference_cache.records import RefinedPose

    cov = np.diag([1e-4, 1e-4, 1e-4, 0.04, 0.09, 0.16])
    refined = RefinedPose.from_pose(
        stated.ecef_from_cam, covariance=cov, common_covariance=None, provenance={}, version="t", registered_at=0.0
    )
    reg = store.put_refined(stated.id, refined)
    r = CoverageReference(**reference_view(reg, origin)).model_dump()
    assert r["refined_position_sigma_m"] == [0.2, 0.3, 0.4] and r["position_sigma_m"] == [0.5, 0.5, 1.0]
    store.close()
    from pathlib import Path

    js = (Path(__file__).resolve().parents[1] / "service/api/console/console.js").read_text()
    assert "r.position_sigma_m" in js and "r.capture_id" in js and "r.refined_position_sigma_m" in js
