"""Memory and size limits, and key-less development mode, attacked on a real uvicorn server on 127.0.0.1.

Each attack checks the answer (status, problem type, ``Connection: close`` where the body was not read) and the
server afterwards: still ready, a normal batch still answered, nothing stored, and (for the floods) its
resident memory. Chunked bodies and odd methods / Host headers are sent over raw sockets (tests/_raw_http.py).
"""

from __future__ import annotations

import asyncio
import json
import random
import struct
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
import requests

from service.api.app import create_app
from service.api.settings import Settings
from tests._api_server import auth, b64, live_server
from tests._raw_http import endless, raw_request

ADMIN, CLIENT = "limits-admin-key-0001", "limits-client-key-0001"
PROBLEM = "https://marloc.dev/problems/"
MAX_BODY = 8_000_000
CAM = {"model": "PINHOLE", "width": 64, "height": 48, "params": [50.0, 50.0, 32.0, 24.0]}
POSE = {"rotation_wxyz": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]}


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose IHDR says ``width`` x ``height`` followed by garbage: decoding it would fail (422), so a 413
    proves the budget was decided from the header alone."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk)) + b"junk" * 8


def small_jpeg() -> bytes:
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def frame(i: int, image: bytes, cam: dict | None = None) -> dict:
    return {
        "image_id": f"f{i}",
        "image_base64": b64(image),
        "camera": cam or CAM,
        "device_from_cam": POSE,
        "timestamp": float(i),
    }


def normal_batch() -> dict:
    return {"frames": [frame(0, small_jpeg())], "query_id": "normal"}


def rss_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def series(server, name: str = "marloc_http_requests_total") -> set[str]:
    text = requests.get(server.url + "/metrics", timeout=10).text
    return {ln.rsplit(" ", 1)[0] for ln in text.splitlines() if ln.startswith(name + "{")}


def assert_healthy(server) -> None:
    """Still ready, a normal batch is answered 200, nothing was stored."""
    assert requests.get(server.url + "/readyz", timeout=10).status_code == 200
    r = requests.post(server.url + "/v1/localize", json=normal_batch(), headers=auth(CLIENT), timeout=60)
    assert r.status_code == 200, r.text[:300]
    assert server.service.store_count() == 0


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(
        cache_dir=tmp_path_factory.mktemp("cache"),
        workers=1,
        admin_keys=frozenset({ADMIN}),
        client_keys=frozenset({CLIENT}),
        max_body_bytes=MAX_BODY,
        body_memory_bytes=2 * MAX_BODY,
        max_image_bytes=1_000_000,
        # these tests attack the body limits, not the per-identity rate limits (tests/test_api_isolation.py)
        rate_limit_per_s=1000.0,
        rate_limit_burst=1000,
        max_concurrent=64,
    ) as srv:
        yield srv


def _problem(ans, status: int, slug: str) -> dict:
    assert ans.status == status, (ans.status, ans.error, ans.body[:300])
    body = ans.json()
    assert body["type"] == PROBLEM + slug, body
    return body


# --------------------------------------------------------------------------------------- body limits


ROUTES_NEEDING_KEYS = [
    ("POST", "/v1/localize", "client"),
    ("POST", "/v1/localize/jobs", "client"),
    ("POST", "/v1/admin/references", "admin"),
    ("POST", "/v1/admin/references/batch", "admin"),
    ("POST", "/v1/admin/imports/mapillary", "admin"),  # FastAPI parses its body as a model before the key check
]


@pytest.mark.parametrize(("method", "path", "role"), ROUTES_NEEDING_KEYS)
def test_endless_chunked_body_without_key_is_401_before_the_body_is_read(server, method, path, role):
    ans = raw_request(server.port, method, path, {"Content-Type": "application/json"}, endless(), chunked=True)
    _problem(ans, 401, "unauthorized")
    assert ans.headers.get("connection") == "close" and ans.headers.get("www-authenticate") == "Bearer"
    # the answer came before the body's first max_body_bytes were sent (what was sent sits in socket buffers)
    assert ans.sent < 64 * MAX_BODY
    assert_healthy(server)


@pytest.mark.parametrize(("method", "path", "role"), [r for r in ROUTES_NEEDING_KEYS if r[2] == "admin"])
def test_client_key_on_admin_route_is_403_before_the_body_is_read(server, method, path, role):
    ans = raw_request(
        server.port, method, path, {"Content-Type": "application/json", **auth(CLIENT)}, endless(), chunked=True
    )
    _problem(ans, 403, "forbidden")
    assert ans.headers.get("connection") == "close"


@pytest.mark.parametrize(
    ("path", "key"),
    [("/v1/localize", CLIENT), ("/v1/admin/references/batch", ADMIN), ("/v1/admin/imports/mapillary", ADMIN)],
)
def test_endless_chunked_body_with_key_is_cut_off_with_413(server, path, key):
    ans = raw_request(
        server.port, "POST", path, {"Content-Type": "application/json", **auth(key)}, endless(), chunked=True
    )
    body = _problem(ans, 413, "payload-too-large")
    assert str(MAX_BODY) in body["detail"] and ans.headers.get("connection") == "close"
    assert ans.sent < 64 * MAX_BODY
    assert_healthy(server)


def test_declared_content_length_over_the_limit_is_413_without_reading(server):
    hdrs = {"Content-Type": "application/json", "Content-Length": str(MAX_BODY + 1), **auth(CLIENT)}
    ans = raw_request(server.port, "POST", "/v1/localize", hdrs, [], timeout_s=10)
    _problem(ans, 413, "payload-too-large")


def _written_whole_after_a_pause(total: int, pause_s: float = 0.5):
    """A body of ``total`` bytes that a client writes whole before reading: 64 KiB, a pause (the server answers
    meanwhile), then the rest."""
    yield b"x" * 65536
    time.sleep(pause_s)
    yield from endless(total=total - 65536)


@pytest.mark.parametrize("chunked", [False, True])
def test_early_refusal_is_read_by_a_client_that_writes_its_whole_body_first(server, chunked):
    """401 decided from the headers while a 4 MB body is still coming: the server drains the rest (linger) and the
    client, which reads only after writing everything, gets the problem document (before: the server closed on
    unread bytes, the kernel reset the connection, the client saw no answer) and may reuse the connection."""
    total = 4 * 1024 * 1024
    hdrs = {"Content-Type": "application/json", **({} if chunked else {"Content-Length": str(total)})}
    for _ in range(3):
        ans = raw_request(
            server.port, "POST", "/v1/localize", hdrs, _written_whole_after_a_pause(total), chunked=chunked,
            stop_on_answer=False, timeout_s=30,
        )
        assert ans.error is None and ans.sent == total, (ans.error, ans.sent)
        _problem(ans, 401, "unauthorized")
        assert ans.headers.get("connection") != "close"


def test_early_answer_of_a_route_dependency_lingers_too(tmp_path):
    """The same for an answer a route's dependency gives before the route reads the body (here the rate limit's
    429; a 503 while Redis is gone takes the same path)."""
    total = 3 * 1024 * 1024
    with live_server(
        cache_dir=tmp_path / "cache", workers=1, client_keys=frozenset({CLIENT}), rate_limit_per_s=0.01,
        rate_limit_burst=1,
    ) as srv:
        r = requests.post(srv.url + "/v1/localize", json=normal_batch(), headers=auth(CLIENT), timeout=60)
        assert r.status_code == 200, r.text[:300]
        hdrs = {"Content-Type": "application/json", "Content-Length": str(total), **auth(CLIENT)}
        ans = raw_request(
            srv.port, "POST", "/v1/localize", hdrs, _written_whole_after_a_pause(total), stop_on_answer=False,
            timeout_s=30,
        )
        assert ans.error is None and ans.sent == total, (ans.error, ans.sent)
        _problem(ans, 429, "rate-limited")
        assert int(ans.headers["retry-after"]) >= 1


def _drip(every_s: float, total_s: float):
    """10 bytes every ``every_s`` seconds for ``total_s`` seconds (a slowloris body)."""
    t_end = time.monotonic() + total_s
    while time.monotonic() < t_end:
        yield b"0123456789"
        time.sleep(every_s)


@pytest.mark.parametrize("chunked", [True, False])
def test_a_body_that_drips_is_cut_off_with_408(tmp_path, chunked):
    """A client that sends its body at 20 bytes/s holds its share of the body budget only until the body falls
    below the minimum rate after the grace (here 200 bytes/s after 1 s): 408, then the server serves normally."""
    with live_server(
        cache_dir=tmp_path / "cache", workers=1, client_keys=frozenset({CLIENT}), body_min_rate=200.0,
        body_grace_s=1.0,
    ) as srv:
        hdrs = {"Content-Type": "application/json", **auth(CLIENT)}
        if not chunked:
            hdrs["Content-Length"] = "100000"
        t0 = time.monotonic()
        ans = raw_request(srv.port, "POST", "/v1/localize", hdrs, _drip(0.5, 30.0), chunked=chunked, timeout_s=40)
        waited = time.monotonic() - t0
        body = _problem(ans, 408, "request-timeout")
        assert "200 bytes/s" in body["detail"] and ans.headers.get("connection") == "close"
        assert waited < 15, waited  # cut off within seconds of falling behind, not after the 30 s drip
        r = requests.post(srv.url + "/v1/localize", json=normal_batch(), headers=auth(CLIENT), timeout=60)
        assert r.status_code == 200, r.text[:300]


def test_chunked_body_under_the_limit_is_served(server):
    data = json.dumps(normal_batch()).encode()
    chunks = [data[i : i + 1000] for i in range(0, len(data), 1000)]
    hdrs = {"Content-Type": "application/json", **auth(CLIENT)}
    ans = raw_request(server.port, "POST", "/v1/localize", hdrs, chunks, chunked=True)
    assert ans.status == 200, ans.body[:300]
    assert ans.json()["num_frames"] == 1


def test_multipart_file_part_over_the_part_limit_is_413(server):
    req = {"frames": [{**frame(0, b""), "image_base64": None, "image_part": "img0"}]}
    del req["frames"][0]["image_base64"]
    files = {
        "request": (None, json.dumps(req), "application/json"),
        "img0": ("img0.jpg", b"\xff\xd8\xff" + b"0" * 1_500_000, "image/jpeg"),  # over max_image_bytes
    }
    r = requests.post(server.url + "/v1/localize", files=files, headers=auth(CLIENT), timeout=60)
    assert r.status_code == 413, r.text[:300]
    assert r.json()["type"] == PROBLEM + "payload-too-large" and "img0" in r.json()["detail"]


def test_multipart_total_over_the_body_limit_is_413(server):
    """Every part is under the per-part limit; together they exceed max_body_bytes."""
    req = {"frames": [{"image_id": f"f{i}", "image_part": f"img{i}", "camera": CAM, "device_from_cam": POSE}
                      for i in range(9)]}
    files = {"request": (None, json.dumps(req), "application/json")}
    files.update({f"img{i}": (f"img{i}.jpg", b"\xff\xd8\xff" + b"0" * 990_000, "image/jpeg") for i in range(9)})
    r = requests.post(server.url + "/v1/localize", files=files, headers=auth(CLIENT), timeout=60)
    assert r.status_code == 413, r.text[:300]
    assert "max_body_bytes" in r.json()["detail"]
    assert_healthy(server)


def test_concurrent_chunked_floods_stay_within_the_body_memory_budget(server):
    """8 clients each stream 80 MB chunked with a client key: each is cut off at max_body_bytes, and the bodies
    held at once are bounded by body_memory_bytes (2 x 8 MB), not 8 x 8 MB (nor 8 x 80 MB)."""
    before = rss_kb()
    peak = [before]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss_kb())
            time.sleep(0.01)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    hdrs = {"Content-Type": "application/json", **auth(CLIENT)}
    with ThreadPoolExecutor(8) as ex:
        answers = list(
            ex.map(
                lambda _: raw_request(
                    server.port, "POST", "/v1/localize", hdrs, endless(total=80_000_000), chunked=True
                ),
                range(8),
            )
        )
    stop.set()
    sampler.join()
    assert all(a.status == 413 for a in answers), [(a.status, a.error) for a in answers]
    grown_mb = (peak[0] - before) / 1024
    assert grown_mb < 40, f"RSS grew by {grown_mb:.0f} MB (budget of bodies in memory: 16 MB)"
    assert server.service is not None and server.app.user_middleware  # the gate is installed
    assert_healthy(server)


# ------------------------------------------------------------------------------ frames and pixels


def test_pixel_budget_is_checked_from_headers_before_decoding(server):
    """2 frames of 4000x3000 (24 MP) exceed the default 20 MP batch budget; their pixel data is garbage, so an
    attempt to decode would have answered 422 invalid-image: the 413 came from the headers alone."""
    big = png_header_only(4000, 3000)
    cam = {**CAM, "width": 4000, "height": 3000}
    req = {"frames": [frame(0, big, cam), frame(1, big, cam)]}
    r = requests.post(server.url + "/v1/localize", json=req, headers=auth(CLIENT), timeout=60)
    assert r.status_code == 413, r.text[:300]
    body = r.json()
    assert body["type"] == PROBLEM + "payload-too-large"
    assert "24000000 pixels" in body["detail"] and "20000000" in body["detail"]
    one = requests.post(server.url + "/v1/localize", json={"frames": [frame(0, big, cam)]}, headers=auth(CLIENT))
    assert one.status_code == 422 and one.json()["type"] == PROBLEM + "invalid-image"  # within budget: decoded


def test_frame_cap_is_in_the_schema(server):
    img = small_jpeg()
    req = {"frames": [frame(i, img) for i in range(33)]}
    r = requests.post(server.url + "/v1/localize", json=req, headers=auth(CLIENT), timeout=60)
    assert r.status_code == 422 and r.json()["type"] == PROBLEM + "too-many-frames", r.text[:300]
    schema = requests.get(server.url + "/openapi.json", timeout=10).json()
    assert schema["components"]["schemas"]["LocalizeRequest"]["properties"]["frames"]["maxItems"] == 32


def test_20000_frame_batch_is_refused_before_it_is_parsed(server):
    f = {"image_id": "f", "image_part": "p", "camera": CAM, "device_from_cam": POSE}
    body = json.dumps({"frames": [dict(f, image_id=f"f{i}") for i in range(20_000)]}).encode()
    assert len(body) < MAX_BODY
    r = requests.post(
        server.url + "/v1/localize", data=body, headers={**auth(CLIENT), "Content-Type": "application/json"}
    )
    assert r.status_code == 413, r.text[:300]
    assert "values" in r.json()["detail"]
    assert_healthy(server)


# ----------------------------------------------------------------------------------------- metrics


def test_unknown_methods_and_paths_create_no_new_metric_series(server):
    requests.get(server.url + "/nope", timeout=10)
    raw_request(server.port, "BREW", "/nope", {}, [], timeout_s=10)
    series(server)  # the scrape itself is counted from the next scrape on
    before = series(server)
    rng = random.Random(9)
    for _ in range(300):
        method = "".join(rng.choice("ABCDEFGHIJKLMNOPQRSTUVWXYZ") for _ in range(rng.randint(3, 9)))
        path = "/" + "".join(rng.choice("abcdefghij/") for _ in range(rng.randint(1, 20)))
        raw_request(server.port, method, path, {}, [], timeout_s=10)
    after = series(server)
    new = after - before
    assert len(new) <= 4, sorted(new)  # e.g. other/unmatched with a status not seen before
    assert all('method="other"' in s or 'route="unmatched"' in s for s in new), sorted(new)


# ----------------------------------------------------------------------------- key-less development mode


@pytest.fixture(scope="module")
def keyless(tmp_path_factory):
    with live_server(cache_dir=tmp_path_factory.mktemp("keyless-cache"), workers=1) as srv:
        yield srv


def test_keyless_refuses_a_host_that_is_not_loopback(keyless):
    """DNS rebinding: a page served as evil.example whose name now resolves to 127.0.0.1."""
    for host in ("evil.example", f"evil.example:{keyless.port}", "127.0.0.1.evil.example"):
        ans = raw_request(keyless.port, "GET", "/v1/admin/references", {}, [], host=host, timeout_s=10)
        _problem(ans, 403, "untrusted-origin")
        ans = raw_request(keyless.port, "POST", "/v1/localize", {"Content-Type": "application/json"},
                          [b"{}"], host=host, timeout_s=10)
        _problem(ans, 403, "untrusted-origin")
    for host in (f"127.0.0.1:{keyless.port}", f"localhost:{keyless.port}", f"[::1]:{keyless.port}"):
        ans = raw_request(keyless.port, "GET", "/v1/admin/references", {}, [], host=host, timeout_s=10)
        assert ans.status == 200, (host, ans.body[:200])
    # no Host at all is no browser (e.g. HAProxy's HTTP/1.0 health check): served
    ans = raw_request(keyless.port, "GET", "/readyz", {}, [], host="", timeout_s=10)
    assert ans.status == 200, ans.body[:200]


def test_keyless_refuses_cross_origin_admin_requests(keyless):
    """A web page posting to 127.0.0.1: its Origin names another host:port than the request's Host."""
    url = keyless.url + "/v1/admin/references/batch"
    for origin in ("http://evil.example", "http://127.0.0.1:1", "null", f"https://127.0.0.1:{keyless.port}"):
        r = requests.post(url, json={"references": []}, headers={"Origin": origin}, timeout=10)
        assert r.status_code == 403 and r.json()["type"] == PROBLEM + "untrusted-origin", (origin, r.text)
    same = requests.post(url, json={"references": []}, headers={"Origin": keyless.url}, timeout=10)
    assert same.status_code == 200, same.text  # the service's own pages are same-origin
    assert requests.get(keyless.url + "/docs", headers={"Origin": keyless.url}, timeout=10).status_code == 200
    assert keyless.service.store_count() == 0


def test_keyless_app_refuses_a_non_loopback_binding(tmp_path):
    with pytest.raises(RuntimeError, match="without API keys"):
        create_app(Settings(host="0.0.0.0", cache_dir=tmp_path), start_pool=False)
    create_app(Settings(host="0.0.0.0", cache_dir=tmp_path, admin_keys=frozenset({"k" * 16})), start_pool=False)


def test_keyless_app_refuses_connections_from_outside_loopback(tmp_path):
    """Whatever server runs the app (e.g. ``uvicorn --factory --host 0.0.0.0``), a connection whose peer or
    local address is not loopback is refused. Driven through the app's ASGI interface with such a connection's
    scope: the tests may only open loopback connections."""
    app = create_app(Settings(cache_dir=tmp_path), start_pool=False)

    async def call(client: str, server_addr: str) -> int:
        sent: list[dict] = []
        scope = {
            "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET", "scheme": "http",
            "path": "/healthz", "raw_path": b"/healthz", "query_string": b"", "root_path": "",
            "headers": [(b"host", b"127.0.0.1:8080")], "client": (client, 5000), "server": (server_addr, 8080),
            "app": app,
        }

        async def receive() -> dict:
            return {"type": "http.request", "body": b"", "more_body": False}

        async def send(message: dict) -> None:
            sent.append(message)

        await app(scope, receive, send)
        return next(m["status"] for m in sent if m["type"] == "http.response.start")

    assert asyncio.run(call("10.1.2.3", "10.0.0.5")) == 403
    assert asyncio.run(call("127.0.0.1", "10.0.0.5")) == 403
    assert asyncio.run(call("127.0.0.1", "127.0.0.1")) == 200
