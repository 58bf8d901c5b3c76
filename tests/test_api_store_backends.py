"""The API on every store backend, through a real server: admin routes (batch upload, radius list, get, delete) and
a localize batch run by a worker process that opened the store from its URL. The poses are checked against ground
truth and are the same, frame by frame, on SQLite and on PostgreSQL (the backends return the same references in
the same order). ``--store`` / ``--blobs`` / ``MARLOC_STORE_URL`` precedence of ``marloc serve`` is checked on
its settings."""

from __future__ import annotations

import pytest
import requests

from service.api.settings import Settings
from tests._api_server import ANCHOR, LiveServer
from tests.test_api_contract import check_answer_against_gt, localize_request, ref_uploads, scene_dir  # noqa: F401


def _run(settings: Settings, scene_dir) -> dict:  # noqa: F811
    srv = LiveServer(settings).start()
    try:
        body = {"references": ref_uploads(scene_dir)}
        r = requests.post(srv.url + "/v1/admin/references/batch", json=body, timeout=120)
        assert r.status_code == 200 and r.json()["accepted"] == 3, r.text
        ids = [it["id"] for it in r.json()["items"]]
        near = requests.get(
            srv.url + "/v1/admin/references", params={"lat": ANCHOR[0], "lon": ANCHOR[1], "radius_m": 500}, timeout=30
        )
        assert near.status_code == 200 and set(ids) <= {x["id"] for x in near.json()["references"]}
        r = requests.post(srv.url + "/v1/localize", json=localize_request(scene_dir), timeout=300)
        assert r.status_code == 200, r.text
        res = r.json()
        assert res["status"] == "localized" and check_answer_against_gt(res, scene_dir, None) >= 5
        extra = ref_uploads(scene_dir)[0] | {"source_id": "extra/one"}
        r = requests.post(srv.url + "/v1/admin/references", json=extra, timeout=60)
        assert r.status_code == 201, r.text
        loc = r.headers["location"]
        assert requests.get(srv.url + loc, timeout=10).json()["source_id"] == "extra/one"
        assert requests.delete(srv.url + loc, timeout=10).status_code == 204
        assert requests.get(srv.url + loc, timeout=10).status_code == 404
        ready = requests.get(srv.url + "/readyz", timeout=10)
        assert ready.status_code == 200
        return res
    finally:
        srv.stop()


def test_api_on_sqlite_and_postgres_gives_the_same_poses(tmp_path, scene_dir):  # noqa: F811
    from _store_backends import new_database

    url, drop = new_database()
    try:
        on_pg = _run(Settings(store_url=url, blobs_dir=None, workers=1), scene_dir)
    finally:
        drop()
    on_sqlite = _run(Settings(cache_dir=tmp_path / "cache", workers=1), scene_dir)
    assert [f["status"] for f in on_pg["frames"]] == [f["status"] for f in on_sqlite["frames"]]
    used = [[(r["ref_id"], r["num_inliers"]) for r in res["references_used"]] for res in (on_pg, on_sqlite)]
    assert used[0] == used[1]
    for a, b in zip(on_pg["frames"], on_sqlite["frames"], strict=True):
        if a["ecef_from_cam"] is not None:
            for k in ("rotation_wxyz", "translation"):
                assert a["ecef_from_cam"][k] == pytest.approx(b["ecef_from_cam"][k], abs=1e-6)


def test_serve_store_settings_precedence(tmp_path, monkeypatch):
    """Flag (--store, or its alias --cache), then MARLOC_STORE_URL, then MARLOC_CACHE_DIR; MARLOC_BLOBS_DIR."""
    monkeypatch.setenv("MARLOC_STORE_URL", "postgresql://db.example/marloc")
    monkeypatch.setenv("MARLOC_CACHE_DIR", str(tmp_path / "env-cache"))
    monkeypatch.setenv("MARLOC_BLOBS_DIR", str(tmp_path / "blobs"))
    s = Settings.from_env()
    assert s.store_location == "postgresql://db.example/marloc" and s.blobs_dir == tmp_path / "blobs"
    assert Settings.from_env(cache_dir=tmp_path / "flag").store_location == str(tmp_path / "flag")
    assert Settings.from_env(store_url=str(tmp_path / "f2")).store_location == str(tmp_path / "f2")
    assert Settings.from_env(store_url="postgresql:///x").store_location == "postgresql:///x"
    monkeypatch.delenv("MARLOC_STORE_URL")
    assert Settings.from_env().store_location == str(tmp_path / "env-cache")


def test_postgres_gone_is_503_then_recovers_without_restart(scene_dir):  # noqa: F811
    """The store's database refuses connections and its sessions are terminated (``pg_terminate_backend``) while a
    server on it is running: admin reads and localize answer 503 ``store-unavailable`` with Retry-After (never a
    500) while it is gone; once it accepts connections again the same server answers 200, without a restart."""
    from urllib.parse import urlsplit

    import psycopg
    from _store_backends import PG_ADMIN_URL, new_database

    url, drop = new_database()
    dbname = urlsplit(url).path.lstrip("/")

    def set_gone(gone: bool) -> None:
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as c:
            c.execute(f'ALTER DATABASE "{dbname}" ALLOW_CONNECTIONS {"false" if gone else "true"}')
            if gone:
                c.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (dbname,))

    srv = LiveServer(Settings(store_url=url, workers=1)).start()
    try:
        body = {"references": ref_uploads(scene_dir)}
        assert requests.post(srv.url + "/v1/admin/references/batch", json=body, timeout=120).status_code == 200
        req = localize_request(scene_dir)
        assert requests.post(srv.url + "/v1/localize", json=req, timeout=300).status_code == 200
        set_gone(True)
        try:
            for call in (
                lambda: requests.get(srv.url + "/v1/admin/references", timeout=30),
                lambda: requests.post(srv.url + "/v1/localize", json=req, timeout=300),
            ):
                r = call()
                assert r.status_code == 503, r.text
                assert r.json()["type"].endswith("/store-unavailable") and int(r.headers["retry-after"]) >= 1
        finally:
            set_gone(False)
        r = requests.get(srv.url + "/v1/admin/references", timeout=30)
        assert r.status_code == 200 and r.json()["count"] == 3
        r = requests.post(srv.url + "/v1/localize", json=req, timeout=300)
        assert r.status_code == 200 and r.json()["status"] == "localized", r.text
    finally:
        srv.stop()
        drop()
