"""The admin Mapillary import job over HTTP, against a fake Graph API on 127.0.0.1: 202 + job id, progress,
summary; the token never comes back."""

from __future__ import annotations

import json
import threading
import time
from http.server import ThreadingHTTPServer

import pytest
import requests

from tests._api_server import auth, live_server
from tests.test_cache_mapillary import LAT0, LON0, TOKEN, FakeGraph, make_handler, populate


@pytest.fixture()
def fake_graph():
    g = FakeGraph(max_limit=2000, page_size=3)
    srv = ThreadingHTTPServer(("127.0.0.1", 0), make_handler(g))
    g.base = f"http://127.0.0.1:{srv.server_address[1]}"
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield g
    srv.shutdown()
    srv.server_close()


def test_mapillary_import_job(fake_graph, tmp_path):
    good = populate(fake_graph, n_good=4)
    with live_server(cache_dir=tmp_path / "cache", workers=1, admin_keys=frozenset({"adm"})) as srv:
        body = {"bbox": [LON0 - 1e-3, LAT0 - 1e-3, LON0 + 1e-3, LAT0 + 1e-3], "access_token": TOKEN,
                "limit": 50, "api_base": fake_graph.base}
        r = requests.post(srv.url + "/v1/admin/imports/mapillary", json=body, headers=auth("adm"), timeout=30)
        assert r.status_code == 202, r.text
        url = srv.url + r.json()["status_url"]
        for _ in range(600):
            job = requests.get(url, headers=auth("adm"), timeout=10).json()
            if job["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.2)
        assert job["status"] == "succeeded", job
        assert job["result"]["done"] == len(good) and job["progress"]["done"] == len(good)
        assert job["result"]["failed"] >= 1  # the malformed entities are refused, with reasons
        assert TOKEN not in json.dumps(job)
        refs = requests.get(srv.url + "/v1/admin/references", headers=auth("adm"), timeout=10).json()
        assert refs["count"] == len(good) and all(x["source"] == "mapillary" for x in refs["references"])
        assert refs["references"][0]["attribution"]
