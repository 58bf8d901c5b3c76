"""Mapillary import against a real HTTP server on 127.0.0.1 that answers like the Graph API v4.

The server serves ``/images?bbox=...&fields=...&limit=...`` (GeoJSON [lon, lat] geometry, a result cap and
cursor pagination), ``/{id}?fields=...`` and signed, expiring thumbnail URLs made from images the test draws;
it injects 429s (with Retry-After), 500s, expired URLs and malformed entities. No mocks of ``requests``.
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlparse

import numpy as np
import pytest
from _cache_helpers import encode, textured_image

from reference_cache.images import ImageLimits
from reference_cache.mapillary import (
    BBox,
    MapillaryConfig,
    MapillaryError,
    MapillaryImporter,
    camera_for_thumbnail,
    parse_entity_pose,
    url_refusal,
)
from reference_cache.stores import open_store
from service import geodesy

TOKEN = "MLY|test|secret"
LAT0, LON0 = 47.3769, 8.5417


def enu_from_cam_heading(theta_deg: float) -> np.ndarray:
    """(3, 3) camera -> ENU of a level camera looking at compass heading ``theta_deg``."""
    t = np.radians(theta_deg)
    x = [np.cos(t), -np.sin(t), 0.0]  # right
    y = [0.0, 0.0, -1.0]  # down
    z = [np.sin(t), np.cos(t), 0.0]  # forward
    return np.array([x, y, z]).T


def documented_rotation(theta_deg: float) -> list[float]:
    """``computed_rotation`` of a level camera looking at compass heading ``theta_deg``, as the Graph API documents
    it -- an angle-axis vector (OpenSfM, mapillary-js) rotating world (east, north, up) into the camera (x right,
    y down, z forward) -- built independently of the importer: Rz(theta) (turn the heading onto north, about up)
    then Rx(+90 deg) (north onto the camera's z, up onto its -y), composed and converted by scipy."""
    from scipy.spatial.transform import Rotation

    to_north = Rotation.from_rotvec([0.0, 0.0, np.radians(theta_deg)])
    cam_from_enu = Rotation.from_rotvec([np.pi / 2, 0.0, 0.0]) * to_north
    return cam_from_enu.as_rotvec().tolist()


class FakeGraph:
    """State of the fake Graph API."""

    def __init__(self, max_limit: int = 2000, page_size: int = 1000) -> None:
        self.entities: dict[str, dict[str, Any]] = {}
        self.thumbs: dict[str, bytes] = {}
        self.max_limit = max_limit
        self.page_size = page_size
        self.faults: dict[str, list[int]] = {}  # path kind -> status codes to answer first
        self.expire_first: set[str] = set()
        self.issued: dict[str, int] = {}
        self.log: list[tuple[str, str]] = []
        self.always_fail: set[str] = set()
        self.lock = threading.Lock()
        self.base = ""
        self.override: Any = None  # (handler, kind, query) -> True when it answered (attacks of a test)
        self.thumb_delay_s = 0.0  # each thumbnail answer waits this long (slow imports, to cancel them)
        self.cdn_base = ""  # where thumbnail URLs point (the API server itself unless a test starts a CDN)

    @property
    def cdn_host(self) -> str:
        return (self.cdn_base or self.base).split("//", 1)[1]

    def add(self, eid: str, lat: float, lon: float, heading: float, seed: int, **over: Any) -> None:
        ent = {
            "id": eid,
            "camera_type": "perspective",
            "camera_parameters": [0.85, -0.02, 0.001],
            "captured_at": 1700000000000 + seed,
            "computed_geometry": {"type": "Point", "coordinates": [lon, lat]},
            "geometry": {"type": "Point", "coordinates": [lon + 1e-5, lat]},
            "computed_altitude": 431.5,
            "computed_rotation": documented_rotation(heading),
            "computed_compass_angle": heading,
            "width": 4000,
            "height": 3000,
            "creator": {"username": f"user{seed % 3}", "id": str(900 + seed % 3)},
            "sequence": f"seq{seed % 2}",
            "quality_score": 0.9,
        }
        ent.update(over)
        self.entities[eid] = ent
        self.thumbs[eid] = encode(textured_image(160, 120, seed))

    def render(self, ent: dict[str, Any], fields: list[str]) -> dict[str, Any]:
        out = {k: ent[k] for k in fields if k in ent and k != "thumb_1024_url"}
        if "thumb_1024_url" in fields:
            eid = str(ent["id"])
            with self.lock:
                n = self.issued.get(eid, 0)
                self.issued[eid] = n + 1
            exp = time.time() - 10 if (eid in self.expire_first and n == 0) else time.time() + 3600
            out["thumb_1024_url"] = f"{self.cdn_base or self.base}/thumbs/{eid}.jpg?exp={exp:.0f}&sig=abc"
        return out

    def take_fault(self, kind: str) -> int | None:
        with self.lock:
            q = self.faults.get(kind)
            if q:
                return q.pop(0)
        return None


def make_handler(g: FakeGraph):
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:  # quiet
            pass

        def _json(self, code: int, obj: Any, headers: dict[str, str] | None = None) -> None:
            body = json.dumps(obj).encode()  # NaN stays NaN, as a sloppy server would send it
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:  # noqa: N802
            u = urlparse(self.path)
            q = {k: v[0] for k, v in parse_qs(u.query).items()}
            kind = (
                "thumbs" if u.path.startswith("/thumbs/") else ("images" if u.path == "/images" else "entity")
            )
            g.log.append((kind, self.path))
            if g.override is not None and g.override(self, kind, q):
                return
            code = g.take_fault(kind)
            if kind == "thumbs":
                eid = u.path.split("/")[-1].split(".")[0]
                if code or eid in g.always_fail:
                    return self._json(code or 500, {"error": "cdn"})
                if "Authorization" in self.headers:
                    return self._json(400, {"error": "token sent to the CDN"})
                if float(q.get("exp", 0)) < time.time():
                    return self._json(403, {"error": "URL signature expired"})
                body = g.thumbs[eid]
                time.sleep(g.thumb_delay_s)
                self.send_response(200)
                self.send_header("Content-Type", "image/jpeg")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
                return
            if self.headers.get("Authorization") != f"OAuth {TOKEN}":
                return self._json(401, {"error": {"message": "Invalid OAuth access token", "code": 190}})
            if code == 429:
                return self._json(429, {"error": {"message": "rate limit"}}, {"Retry-After": "0"})
            if code:
                return self._json(code, {"error": {"message": "internal"}})
            fields = [f for f in q.get("fields", "").split(",") if f]
            if not fields:
                return self._json(400, {"error": {"message": "fields required"}})
            if kind == "images":
                try:
                    w, s, e, n = (float(v) for v in q["bbox"].split(","))
                except (KeyError, ValueError):
                    return self._json(400, {"error": {"message": "bad bbox"}})
                cap = min(int(q.get("limit", 2000)), g.max_limit, 2000)
                hits = []
                for _eid, ent in sorted(g.entities.items()):
                    geom = ent.get("geometry")  # the search filters on the original geometry
                    try:
                        lon, lat = geom["coordinates"][:2]
                    except (TypeError, KeyError):
                        continue
                    if w <= lon <= e and s <= lat <= n:
                        hits.append(ent)
                hits = hits[:cap]
                after = int(q.get("after", 0))
                page = hits[after : after + g.page_size]
                out: dict[str, Any] = {"data": [g.render(ent, fields) for ent in page]}
                if after + g.page_size < len(hits):
                    nq = dict(q, after=str(after + g.page_size))
                    out["paging"] = {
                        "cursors": {"after": str(after + g.page_size)},
                        "next": f"{g.base}/images?" + "&".join(f"{k}={v}" for k, v in nq.items()),
                    }
                return self._json(200, out)
            eid = u.path.strip("/")
            if eid not in g.entities:
                return self._json(404, {"error": {"message": f"unknown image {eid}"}})
            return self._json(200, g.render(g.entities[eid], fields))

    return Handler


@pytest.fixture()
def graph():
    g = FakeGraph(max_limit=2000, page_size=3)
    srv = ThreadingHTTPServer(("127.0.0.1", 0), make_handler(g))
    g.base = f"http://127.0.0.1:{srv.server_address[1]}"
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield g
    srv.shutdown()
    srv.server_close()


def fast_config(g: FakeGraph, **over: Any) -> dict[str, Any]:
    cfg = {
        "base_url": g.base,
        "token": TOKEN,
        "limit": 5,
        "backoff_initial_s": 0.001,
        "backoff_max_s": 0.01,
        "max_retries": 3,
        "timeout_s": 5,
        "allow_http_loopback": True,
        "image_hosts": [g.cdn_host],
    }
    cfg.update(over)
    return cfg


def populate(g: FakeGraph, n_good: int = 12) -> list[str]:
    rng = np.random.default_rng(0)
    good = []
    for i in range(n_good):
        eid = str(1000000000000000 + i)
        g.add(
            eid,
            LAT0 + rng.uniform(-4e-4, 4e-4),
            LON0 + rng.uniform(-4e-4, 4e-4),
            float(rng.uniform(0, 360)),
            i,
        )
        good.append(eid)

    def base(
        k: int,
    ) -> dict[str, float]:  # malformed ones at distinct places, so box splitting separates them
        return dict(lat=LAT0 + 1e-4 * k - 5e-4, lon=LON0 - 1e-4 * k + 5e-4, heading=10.0)

    g.add("1000000000000101", **base(1), seed=101, camera_type="spherical")
    g.add("1000000000000102", **base(2), seed=102)
    g.entities["1000000000000102"].pop("computed_rotation")
    g.add("1000000000000103", **base(3), seed=103, computed_altitude=float("nan"))
    g.add("1000000000000104", **base(4), seed=104, computed_compass_angle=100.0)
    g.add("1000000000000105", **base(5), seed=105)
    g.entities["1000000000000105"]["computed_geometry"] = {"type": "Point", "coordinates": [LON0, 95.0]}
    g.add("abc", **base(6), seed=106)
    g.add("1000000000000107", **base(7), seed=107, camera_parameters=[0.0])
    g.add("1000000000000108", **base(8), seed=108, computed_geometry=[LON0, LAT0])
    return good


BOX = BBox(LON0 - 1e-3, LAT0 - 1e-3, LON0 + 1e-3, LAT0 + 1e-3)


def test_import_end_to_end(graph, tmp_path):
    good = populate(graph)
    graph.faults = {"images": [429, 500, 429], "thumbs": [503]}
    graph.expire_first = {good[0], good[5]}
    store = open_store(tmp_path / "cache")
    progress: list[dict] = []
    imp = MapillaryImporter(store, fast_config(graph), backends=["sift"])
    rep = imp.run(BOX, on_progress=progress.append)
    d = rep.to_dict()
    assert d["done"] == len(good), d
    assert d["skipped"] == 0
    assert d["boxes_split"] >= 1  # 20 entities, limit 5
    assert d["retries"] >= 4  # 3 search faults + 1 thumbnail fault
    assert not d["boxes_failed"], d["boxes_failed"]
    assert d["failure_counts"] == {
        "unsupported_camera": 1,
        "missing_field": 1,
        "malformed_field": 4,
        "compass_mismatch": 1,
        "malformed_entity": 1,
    }, d["failures"]
    reasons = {f["id"]: f["reason"] for f in d["failures"]}
    assert "spherical" in reasons["1000000000000101"]
    assert "computed_rotation" in reasons["1000000000000102"]
    assert "computed_compass_angle" in reasons["1000000000000104"]
    assert progress and progress[-1]["finished"] is True
    # expired thumbnail URLs were refreshed through GET /{id}
    assert any(k == "entity" and good[0] in p for k, p in graph.log)
    assert store.count("mapillary") == len(good)

    # records: pose, intrinsics of the thumbnail, attribution
    ent = graph.entities[good[3]]
    rec = store.get_by_source("mapillary", good[3])
    assert rec is not None
    lon, lat = ent["computed_geometry"]["coordinates"]
    assert (rec.lat, rec.lon, rec.h) == (lat, lon, 431.5)
    assert rec.height_datum == "unknown"
    R_expected = enu_from_cam_heading(ent["computed_compass_angle"])
    assert np.allclose(rec.enu_from_cam_R, R_expected, atol=1e-12)
    assert abs(geodesy.angle_diff_deg(rec.heading_deg, ent["computed_compass_angle"])) < 1e-6
    assert rec.camera.model == "RADIAL" and (rec.camera.width, rec.camera.height) == (160, 120)
    assert rec.camera.params[0] == pytest.approx(0.85 * 160)
    assert rec.camera.params[1:3] == (79.5, 59.5)
    assert rec.attribution["license"] == "CC-BY-SA-4.0"
    assert rec.attribution["creator"] == "user0"
    assert rec.captured_at_ms == ent["captured_at"]
    assert rec.extra["mapillary"]["sequence"] == "seq1"
    assert len(rec.features) == 1
    assert store.verify().ok

    # restart: everything cached is skipped, nothing downloaded again
    n_thumbs = sum(1 for k, _ in graph.log if k == "thumbs")
    rep2 = MapillaryImporter(store, fast_config(graph)).run(BOX)
    assert rep2.done == 0 and rep2.skipped == len(good)
    assert sum(1 for k, _ in graph.log if k == "thumbs") == n_thumbs


def test_import_resumes_after_interruption(graph, tmp_path):
    good = populate(graph, n_good=8)
    store = open_store(tmp_path / "cache")
    cancel = threading.Event()

    def stop_after_three(p: dict) -> None:
        if p["done"] >= 3:
            cancel.set()

    rep = MapillaryImporter(store, fast_config(graph, limit=2000)).run(BOX, stop_after_three, cancel)
    assert rep.cancelled and rep.done == 3
    rep2 = MapillaryImporter(store, fast_config(graph, limit=2000)).run(BOX)
    assert rep2.skipped == 3 and rep2.done == len(good) - 3 and rep2.finished
    assert store.count() == len(good)


def test_persistent_server_errors_are_reported_not_fatal(graph, tmp_path):
    populate(graph, n_good=4)
    graph.faults = {"images": [500] * 50}
    store = open_store(tmp_path / "cache")
    rep = MapillaryImporter(store, fast_config(graph, max_retries=2)).run(BOX)
    assert rep.done == 0 and len(rep.boxes_failed) == 1
    assert "HTTP 500" in rep.boxes_failed[0]["error"] and "3 attempts" in rep.boxes_failed[0]["error"]
    # a thumbnail that always fails becomes a per-image failure
    graph.faults = {}
    bad = "1000000000000000"
    graph.always_fail = {bad}
    rep = MapillaryImporter(store, fast_config(graph, max_retries=1)).run(BOX)
    assert rep.done == 3 and rep.failure_counts["api_error"] == 1
    assert store.get_by_source("mapillary", bad) is None
    assert store.verify().ok


def test_wrong_or_missing_token(graph, tmp_path, monkeypatch):
    populate(graph, n_good=2)
    store = open_store(tmp_path / "cache")
    rep = MapillaryImporter(store, fast_config(graph, token="nope")).run(BOX)
    assert rep.done == 0 and "401" in rep.boxes_failed[0]["error"]
    monkeypatch.delenv("MARLOC_MAPILLARY_TOKEN", raising=False)
    cfg = fast_config(graph)
    cfg.pop("token")
    with pytest.raises(MapillaryError, match="MARLOC_MAPILLARY_TOKEN"):
        MapillaryImporter(store, cfg)
    monkeypatch.setenv("MARLOC_MAPILLARY_TOKEN", TOKEN)
    assert MapillaryImporter(store, cfg).run(BOX).done == 2


def test_token_not_in_config_dump():
    cfg = MapillaryConfig(token=TOKEN)
    assert TOKEN not in json.dumps(cfg.to_dict()) and TOKEN not in repr(cfg)
    with pytest.raises(ValueError):
        MapillaryConfig.model_validate({"tokn": "x"})


def test_documented_rotation_of_a_camera_looking_north_east_and_down_the_street():
    """Entities as the API documents them: a level camera looking north has ``computed_rotation`` (pi/2, 0, 0)
    (x east, y down, z north); looking east, the rotation by 120 deg about (1, -1, 1)/sqrt(3) ((x, y, z) = (south,
    down, east)); the importer reads their headings, forward axes and the camera's down = -up."""
    base = {"camera_type": "perspective", "camera_parameters": [0.9, 0.0, 0.0],
            "computed_geometry": {"type": "Point", "coordinates": [8.5, 47.3]}, "computed_altitude": 400.0}
    from scipy.spatial.transform import Rotation

    def enu_from_cam(pose) -> np.ndarray:  # q_enu_from_cam is stored (w, x, y, z); scipy takes (x, y, z, w)
        w, x, y, z = pose.q_enu_from_cam
        return Rotation.from_quat([x, y, z, w]).as_matrix()

    north = parse_entity_pose({**base, "computed_rotation": [np.pi / 2, 0.0, 0.0], "computed_compass_angle": 0.0})
    assert north.heading_deg == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(enu_from_cam(north), [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    east_rotvec = (2 * np.pi / 3 / np.sqrt(3) * np.array([1.0, -1.0, 1.0])).tolist()
    assert np.allclose(east_rotvec, documented_rotation(90.0))  # the fake's entities agree with the hand-made ones
    east = parse_entity_pose({**base, "computed_rotation": east_rotvec, "computed_compass_angle": 90.0})
    assert east.heading_deg == pytest.approx(90.0, abs=1e-9)
    assert np.allclose(enu_from_cam(east), [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)


def test_pose_parsing_and_camera():
    ent = {
        "camera_type": "perspective",
        "camera_parameters": [0.9, 0.01, -0.002],
        "computed_geometry": {"type": "Point", "coordinates": [8.5, 47.3]},
        "computed_altitude": 400.0,
        "computed_rotation": documented_rotation(33.0),
        "computed_compass_angle": 35.0,
    }
    p = parse_entity_pose(ent)
    assert (p.lat, p.lon) == (47.3, 8.5) and p.compass_diff_deg == pytest.approx(2.0)
    cam = camera_for_thumbnail(p, 1024, 768)
    assert cam.model == "RADIAL" and cam.params == pytest.approx((0.9 * 1024, 511.5, 383.5, 0.01, -0.002))
    for bad in ("fisheye", "spherical", "equirectangular"):
        with pytest.raises(Exception, match="only perspective"):
            parse_entity_pose({**ent, "camera_type": bad})


def test_large_boxes_are_split_before_searching(graph, tmp_path):
    populate(graph, n_good=3)
    store = open_store(tmp_path / "cache")
    cfg = fast_config(graph, limit=2000, max_box_area_deg2=1e-6)  # BOX is 4e-6 deg²: searched as 4 boxes
    rep = MapillaryImporter(store, cfg).run(BOX)
    assert rep.boxes_searched == 4 and rep.boxes_split == 0 and rep.done == 3
    for kind, path in graph.log:
        if kind == "images":
            w, s_, e, n = (
                float(v) for v in path.split("bbox=")[1].split("&")[0].replace("%2C", ",").split(",")
            )
            assert (e - w) * (n - s_) <= 1e-6 + 1e-15


def test_bbox_parse_and_split():
    b = BBox.parse("8.5,47.3,8.6,47.4")
    parts = b.split()
    assert len(parts) == 4 and parts[0].max_lon == pytest.approx(8.55)
    with pytest.raises(ValueError, match="bbox"):
        BBox.parse("8.6,47.3,8.5,47.4")
    with pytest.raises(ValueError, match="bbox"):
        BBox.parse("8.6,47.3,8.5")


def test_box_that_cannot_be_split_enough_is_warned(graph, tmp_path):
    for i in range(7):  # seven images at one spot, limit 5: splitting cannot separate them
        graph.add(str(2000000000000000 + i), LAT0, LON0, 45.0, 200 + i)
    store = open_store(tmp_path / "cache")
    rep = MapillaryImporter(store, fast_config(graph, max_split_depth=2)).run(BOX)
    assert rep.done == 5 and rep.boxes_split >= 2
    assert any("still has >= 5 images" in w for w in rep.warnings)


def test_cli_import_mapillary(graph, tmp_path, monkeypatch, capsys):
    from service.cli import main

    good = populate(graph, n_good=3)
    monkeypatch.setenv("MARLOC_MAPILLARY_TOKEN", TOKEN)
    fast = {"backoff_initial_s": 0.001, "backoff_max_s": 0.01}
    cfg = json.dumps({**fast, "allow_http_loopback": True, "image_hosts": [graph.cdn_host]})
    argv = ["cache", "--cache", str(tmp_path / "c"), "import-mapillary", "--bbox", BOX.param()]
    argv += ["--base-url", graph.base, "--limit", "5", "--config", cfg]
    capsys.readouterr()
    assert main(argv) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["done"] == len(good) and rep["failed"] == 8 and rep["finished"]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["skipped"] == len(good)


# ------------------------------------------------------------------------------------------ outbound attacks


class Recorder:
    """Another loopback host (127.0.0.2 where it can be bound, else another port): records every request it gets
    (path, Authorization header) and answers 200 with a small JSON page."""

    def __init__(self) -> None:
        self.seen: list[tuple[str, str | None]] = []
        rec = self

        class H(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def do_GET(self) -> None:  # noqa: N802
                rec.seen.append((self.path, self.headers.get("Authorization")))
                body = b'{"data": []}'
                self.send_response(200)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        try:
            self.srv = ThreadingHTTPServer(("127.0.0.2", 0), H)
        except OSError:
            self.srv = ThreadingHTTPServer(("127.0.0.1", 0), H)
        host, port = self.srv.server_address[:2]
        self.base = f"http://{host}:{port}"
        threading.Thread(target=self.srv.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.srv.shutdown()
        self.srv.server_close()


@pytest.fixture()
def other_host():
    r = Recorder()
    yield r
    r.close()


def _answer(h: BaseHTTPRequestHandler, code: int, body: bytes, headers: dict[str, str] | None = None) -> None:
    h.send_response(code)
    for k, v in (headers or {}).items():
        h.send_header(k, v)
    h.end_headers()
    h.wfile.write(body)


def test_redirect_to_another_host_is_not_followed(graph, other_host, tmp_path):
    populate(graph, n_good=2)

    def redirect(h, kind, q):
        if kind == "images":
            _answer(h, 302, b"", {"Location": other_host.base + "/images?stolen=1", "Content-Length": "0"})
            return True
        return False

    graph.override = redirect
    store = open_store(tmp_path / "cache")
    rep = MapillaryImporter(store, fast_config(graph)).run(BOX)
    assert rep.done == 0 and rep.boxes_failed and "not in the allowed hosts" in rep.boxes_failed[0]["error"]
    assert other_host.seen == []  # the other host got nothing (and so never the token)
    assert rep.retries == 0  # a refusal is not retried


def test_redirect_within_the_api_host_is_followed(graph, tmp_path):
    good = populate(graph, n_good=2)
    hops: list[str] = []

    def redirect_once(h, kind, q):
        if kind == "images" and "moved" not in q:
            hops.append(h.path)
            _answer(h, 307, b"", {"Location": h.path + "&moved=1", "Content-Length": "0"})
            return True
        return False

    graph.override = redirect_once
    store = open_store(tmp_path / "cache")
    rep = MapillaryImporter(store, fast_config(graph, limit=2000)).run(BOX)
    assert hops and rep.done == len(good) and not rep.boxes_failed  # the token went along (the fake checks it)


def test_paging_next_to_another_host_is_not_followed(graph, other_host, tmp_path):
    populate(graph, n_good=4)

    def foreign_next(h, kind, q):
        if kind == "images":
            page = {"data": [], "paging": {"next": other_host.base + "/images?after=3"}}
            body = json.dumps(page).encode()
            _answer(h, 200, body, {"Content-Type": "application/json", "Content-Length": str(len(body))})
            return True
        return False

    graph.override = foreign_next
    rep = MapillaryImporter(open_store(tmp_path / "cache"), fast_config(graph)).run(BOX)
    assert rep.boxes_failed and "not in the allowed hosts" in rep.boxes_failed[0]["error"]
    assert other_host.seen == []


def test_thumbnails_come_only_from_image_hosts_and_never_get_the_token(graph, other_host, tmp_path):
    good = populate(graph, n_good=3)
    store = open_store(tmp_path / "cache")
    # thumbnail URLs pointing at a host that is not an image host are refused, nothing is fetched there
    graph.cdn_base = other_host.base
    rep = MapillaryImporter(store, fast_config(graph, image_hosts=["*.fbcdn.net"])).run(BOX)
    assert rep.done == 0 and rep.failure_counts["download_refused"] == len(good)
    assert other_host.seen == [] and store.count() == 0
    # an allowed image host gets the download, without the token
    rep = MapillaryImporter(store, fast_config(graph, image_hosts=[other_host.base.split("//")[1]])).run(BOX)
    assert other_host.seen and all(auth is None for _, auth in other_host.seen)


def test_oversized_responses_are_cut_off(graph, tmp_path):
    populate(graph, n_good=2)
    huge = b'{"data": [' + b" " * (2 << 20) + b"]}"

    def oversized(h, kind, q):
        if kind == "images":  # no Content-Length: the cap is enforced while reading
            h.send_response(200)
            h.send_header("Content-Type", "application/json")
            h.end_headers()
            h.wfile.write(huge)
            h.close_connection = True
            return True
        if kind == "thumbs":
            _answer(h, 200, b"\xff\xd8" + b"\0" * (300 << 10), {"Content-Length": str(2 + (300 << 10))})
            return True
        return False

    graph.override = oversized
    store = open_store(tmp_path / "cache")
    rep = MapillaryImporter(store, fast_config(graph, max_response_bytes=1 << 20)).run(BOX)
    assert rep.boxes_failed and "larger than 1048576 bytes" in rep.boxes_failed[0]["error"]
    # thumbnails over the image limit: refused per image (Content-Length says so before any byte is read)
    ent = graph.entities[sorted(graph.entities)[0]]
    imp = MapillaryImporter(store, fast_config(graph), limits=ImageLimits(max_bytes=100 << 10))
    assert imp.import_entity(dict(ent, thumb_1024_url=graph.base + "/thumbs/x.jpg")) == "failed"
    assert imp.report.failures[0]["code"] == "image_too_large" and store.count() == 0


def test_a_slow_drip_hits_the_total_time_limit(graph, tmp_path):
    populate(graph, n_good=2)

    def drip(h, kind, q):
        if kind == "images":
            h.send_response(200)
            h.send_header("Content-Length", "100000")
            h.end_headers()
            try:
                for _ in range(400):  # one byte every 20 ms: each read is fast, the whole is not
                    h.wfile.write(b" ")
                    h.wfile.flush()
                    time.sleep(0.02)
            except OSError:
                pass
            return True
        return False

    graph.override = drip
    rep = MapillaryImporter(
        open_store(tmp_path / "cache"), fast_config(graph, total_timeout_s=0.5, timeout_s=1.0)
    ).run(BOX)
    # the total limit ended it (each read is answered within 20 ms, far below the 1 s per-read timeout);
    # bench/outbound_and_pool.py measures how long it took
    assert rep.boxes_failed and "took longer than 0.5 s" in rep.boxes_failed[0]["error"]


def test_remote_error_text_is_not_copied(graph, tmp_path):
    populate(graph, n_good=2)
    evil = "<script>alert(1)</script> internal path /srv/secret\nSet-Cookie: x"

    def error(h, kind, q):
        if kind == "images":
            body = json.dumps({"error": {"message": evil, "code": 100, "type": evil}}).encode()
            _answer(h, 400, body, {"Content-Length": str(len(body))})
            return True
        return False

    graph.override = error
    rep = MapillaryImporter(open_store(tmp_path / "cache"), fast_config(graph)).run(BOX)
    text = json.dumps(rep.to_dict())
    assert "HTTP 400" in text and "Graph API error code 100" in text
    assert "script" not in text and "secret" not in text and "Cookie" not in text


def test_base_url_policy():
    with pytest.raises(ValueError, match="plain http is refused"):
        MapillaryConfig(base_url="http://127.0.0.1:9", token=TOKEN)
    with pytest.raises(ValueError, match="plain http is refused"):  # http to a non-loopback host: never
        MapillaryConfig(base_url="http://graph.example", token=TOKEN, allow_http_loopback=True)
    with pytest.raises(ValueError, match="credentials"):
        MapillaryConfig(base_url="https://u:p@graph.mapillary.com", token=TOKEN)
    assert MapillaryConfig(base_url="http://127.0.0.1:9", allow_http_loopback=True).api_host_list() == [
        "127.0.0.1:9"
    ]
    assert url_refusal("https://scontent-cdg4-2.xx.fbcdn.net/m1/x.jpg", ["*.fbcdn.net"], False) is None
    assert url_refusal("https://fbcdn.net.evil.example/x.jpg", ["*.fbcdn.net"], False)
    assert url_refusal("https://x.fbcdn.net:8443/x.jpg", ["*.fbcdn.net"], False)  # another port
