"""Hardening, round 2 (issue 19, the service side): each attack of the second review, on a real uvicorn server
on 127.0.0.1 configured as ``marloc serve`` configures it (tests/_api_server.py: header timeout, connection
limit), with raw sockets where ordinary clients would not do it.

Each test states the criterion it checks; each failed on the code before its fix (OSCP amplification: 422 after
11 s with a 52 MB body; scan bombs: another client's batch waited 29 s; dripped headers: every connection stayed
open; a forwarded key-less admin request: served; ...).
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
import zlib
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
import requests

from tests._api_server import auth, b64, live_server

ADMIN, CLIENT, OTHER = "hardening-admin-key-0001", "hardening-client-key-0001", "hardening-other-key-00001"
PROBLEM = "https://marloc.dev/problems/"
CAM = {"model": "PINHOLE", "width": 64, "height": 48, "params": [50.0, 50.0, 32.0, 24.0]}
POSE = {"rotation_wxyz": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]}


# ------------------------------------------------------------------------------------------------ helpers


def rss_kb(pid: int | str = "self") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


class Watch:
    """While active: /healthz polled every 50 ms (its slowest answer) and this process's resident memory sampled
    (its highest value); the server runs in this process (tests/_api_server.LiveServer)."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.worst_health_s = 0.0
        self.health_failures = 0
        self.rss0 = rss_kb()
        self.peak_rss = self.rss0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._health, daemon=True),
                         threading.Thread(target=self._rss, daemon=True)]

    def _health(self) -> None:
        with requests.Session() as s:
            while not self._stop.is_set():
                t = time.monotonic()
                try:
                    ok = s.get(self.url + "/healthz", timeout=10).status_code == 200
                except requests.RequestException:
                    ok = False
                self.worst_health_s = max(self.worst_health_s, time.monotonic() - t)
                self.health_failures += 0 if ok else 1
                self._stop.wait(0.05)

    def _rss(self) -> None:
        while not self._stop.is_set():
            self.peak_rss = max(self.peak_rss, rss_kb())
            self._stop.wait(0.01)

    @property
    def rss_growth_mb(self) -> float:
        return (self.peak_rss - self.rss0) / 1024.0

    def __enter__(self) -> Watch:
        for t in self._threads:
            t.start()
        time.sleep(0.2)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(15)


def small_jpeg(seed: int = 0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def frame(i: int, image: bytes, cam: dict | None = None) -> dict:
    return {"image_id": f"f{i}", "image_base64": b64(image), "camera": cam or CAM, "device_from_cam": POSE,
            "timestamp": float(i)}


def scan_bomb(width: int, height: int, repeats: int) -> bytes:
    """A progressive JPEG (OpenCV writes libjpeg's standard 10-scan progression) of a smooth image whose last
    scan (an AC refinement scan: a few bytes for a smooth image) is repeated ``repeats`` more times: small, and
    ~15-30 ms of decoding per repeat at 16 MP."""
    y, x = np.mgrid[0:height, 0:width]
    img = np.dstack([x * 255 // width, y * 255 // height, (x + y) * 127 // (width + height)]).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_QUALITY, 50])
    assert ok
    data = buf.tobytes()
    last_sos, eoi = data.rfind(b"\xff\xda"), data.rfind(b"\xff\xd9")
    return data[:eoi] + data[last_sos:eoi] * repeats + data[eoi:]


def png16_rgba(width: int, height: int) -> bytes:
    """A 16-bit RGBA PNG of a vertical ramp, written row by row (never held whole: 8 bytes per pixel)."""
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return len(payload).to_bytes(4, "big") + kind + payload + zlib.crc32(kind + payload).to_bytes(4, "big")

    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([16, 6, 0, 0, 0])
    z = zlib.compressobj(9)
    parts = []
    row = np.empty((width, 4), ">u2")
    for yy in range(height):  # each row one colour (a vertical ramp): small once compressed
        row[:, 0], row[:, 1], row[:, 2], row[:, 3] = yy * 65535 // max(1, height - 1), 20000, 40000, 65535
        parts.append(z.compress(b"\x00" + row.tobytes()))
    parts.append(z.flush())
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b"")


def problem(r: requests.Response, status: int, slug: str) -> dict:
    assert r.status_code == status, (r.status_code, r.text[:300])
    body = r.json()
    assert body["type"] == PROBLEM + slug, body
    return body


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(
        cache_dir=tmp_path_factory.mktemp("hardening-cache"),
        workers=1,
        admin_keys=frozenset({f"ops:{ADMIN}"}),
        client_keys=frozenset({f"alice:{CLIENT}", f"bob:{OTHER}"}),
        rate_limit_per_s=1000.0,  # these tests attack other limits than the per-identity rate limits
        rate_limit_burst=1000,
        max_concurrent=64,
    ) as srv:
        yield srv


# ------------------------------------------------------------------------------- OSCP JSON amplification


def test_oscp_json_of_330000_empty_sensors_is_refused_cheaply(server):
    """1 MB of ``"sensors": [{}, {}, ...]``: 4xx within 5 s, an answer under 64 kB, resident memory growth under
    200 MB, /healthz never slower than 2 s meanwhile."""
    body = b'{"id": "amp", "sensorReadings": [], "sensors": [' + b",".join([b"{}"] * 330_000) + b"]}"
    assert len(body) >= 990_000
    with Watch(server.url) as w:
        t = time.monotonic()
        r = requests.post(server.url + "/scrs/geopose", data=body,
                          headers={**auth(CLIENT), "Content-Type": "application/json"}, timeout=60)
        took = time.monotonic() - t
        time.sleep(0.3)
    assert 400 <= r.status_code < 500, r.text[:300]
    assert took < 5.0, took
    assert len(r.content) < 64 * 1024, len(r.content)
    assert w.rss_growth_mb < 200, w.rss_growth_mb
    assert w.worst_health_s < 2.0 and w.health_failures == 0, (w.worst_health_s, w.health_failures)


def test_oscp_problem_bodies_are_bounded_whatever_the_errors(server):
    """Below the value bound, lists are bounded by the schema and a problem lists its first 20 errors and their
    count: 60 camera readings with 4 errors each -> one short answer."""
    bad = {"imageFormat": 1, "size": "x", "imageBytes": 2, "timestamp": {}}
    req = {"id": "e", "sensorReadings": {"cameraReadings": [bad] * 60}}
    r = requests.post(server.url + "/scrs/geopose", json=req, headers=auth(CLIENT), timeout=30)
    body = problem(r, 422, "invalid-request")
    assert len(body["errors"]) == 20 and body["errors_total"] > 20, body
    assert len(r.content) < 16 * 1024
    many = {"id": "m", "sensors": [{"id": f"s{i}", "type": "wifi"} for i in range(200)], "sensorReadings": []}
    r = requests.post(server.url + "/scrs/geopose", json=many, headers=auth(CLIENT), timeout=30)
    body = problem(r, 422, "invalid-request")
    assert body["errors"][0]["type"] == "too_long" and body["errors"][0]["loc"] == ["body", "sensors"], body


def test_oscp_request_id_is_bounded(server):
    """The GeoPose ``id`` is echoed in the answer: at most 256 characters (or a 64-bit integer)."""
    reading = {"sensorId": "c", "imageFormat": "JPG", "size": [64, 48], "imageBytes": b64(small_jpeg()),
               "params": {"model": "PINHOLE", "modelParams": [50.0, 50.0, 32.0, 24.0]}}
    req = {"id": "x" * 100_000, "sensorReadings": {"cameraReadings": [reading]}}
    r = requests.post(server.url + "/scrs/geopose", json=req, headers=auth(CLIENT), timeout=30)
    body = problem(r, 422, "invalid-request")
    assert body["errors"][0]["loc"][:2] == ["body", "id"] and len(r.content) < 4096, body
    r = requests.post(server.url + "/scrs/geopose", json={**req, "id": 10**30}, headers=auth(CLIENT), timeout=30)
    problem(r, 422, "invalid-request")


# -------------------------------------------------------------------------------- progressive JPEG bombs


def _bomb_batch(bomb: bytes) -> dict:
    return {"frames": [frame(0, bomb, {**CAM, "width": 4000, "height": 4000})], "query_id": "bomb"}


def _race_bombs(server, bomb: bytes) -> tuple[list[tuple[int, float]], float, int]:
    """Two bomb batches (two clients) in flight, then a third client's 3-frame batch: (status, seconds) of each
    bomb, and the seconds and status of the small batch."""
    small = {"frames": [frame(i, small_jpeg(i)) for i in range(3)], "query_id": "small"}

    def send(key: str, batch: dict) -> tuple[int, float]:
        t = time.monotonic()
        r = requests.post(server.url + "/v1/localize", json=batch, headers=auth(key), timeout=120)
        return r.status_code, time.monotonic() - t

    with ThreadPoolExecutor(2) as ex:
        bombs = [ex.submit(send, key, _bomb_batch(bomb)) for key in (CLIENT, ADMIN)]
        time.sleep(0.5)  # both bombs are being decoded
        status, took = send(OTHER, small)
        return [b.result() for b in bombs], took, status


def test_scan_bomb_is_refused_from_its_header(server):
    """A 4000 x 4000 progressive JPEG whose last scan is repeated 2000 times (~170 kB, ~30-60 s to decode):
    the scans are counted while the header is read, so each bomb is answered 413 at once and another client's
    small batch within 5 s."""
    bomb = scan_bomb(4000, 4000, 2000)
    assert len(bomb) < 1_000_000
    bombs, took, status = _race_bombs(server, bomb)
    for code, secs in bombs:
        assert code == 413 and secs < 15.0, bombs
    assert status == 200 and took < 5.0, (status, took)


def test_decoding_time_is_bounded_per_image(tmp_path):
    """The same bombs with the scan limit lifted (as if a file cost more than its header says): each image is
    decoded in a process that is stopped after ``decode_timeout_s``, so each bomb is answered (413) within 15 s
    and another client's small batch within 5 s, although both decoding slots were taken."""
    with live_server(cache_dir=tmp_path / "cache", workers=1, client_keys=frozenset({CLIENT, OTHER}),
                     admin_keys=frozenset({ADMIN}), max_jpeg_scans=100_000, decode_timeout_s=2.0,
                     rate_limit_per_s=1000.0, rate_limit_burst=1000) as srv:
        bomb = scan_bomb(4000, 4000, 2000)
        bombs, took, status = _race_bombs(srv, bomb)
        for code, secs in bombs:
            assert code == 413 and secs < 15.0, bombs
        assert status == 200 and took < 5.0, (status, took)
        r = requests.post(srv.url + "/v1/localize", json=_bomb_batch(bomb), headers=auth(CLIENT), timeout=60)
        assert "decode_timeout_s" in problem(r, 413, "payload-too-large")["detail"]


def test_a_normal_progressive_jpeg_is_decoded(server):
    img = np.random.default_rng(5).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    r = requests.post(server.url + "/v1/localize", json={"frames": [frame(0, buf.tobytes())]},
                      headers=auth(CLIENT), timeout=60)
    assert r.status_code == 200, r.text[:300]


# ----------------------------------------------------------------------------------------- 16-bit PNG


def _decoder_hwm_kb() -> int:
    """Peak resident memory of the API process's decoder children since :func:`_reset_decoder_hwm`."""
    from service.api.decoder import DECODERS

    total = 0
    for pid in DECODERS.pids():
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                total += int(line.split()[1])
    return total


def _reset_decoder_hwm() -> int:
    from service.api.decoder import DECODERS

    base = 0
    for pid in DECODERS.pids():
        Path(f"/proc/{pid}/clear_refs").write_text("5")  # resets VmHWM to the current resident size
        base += rss_kb(pid)
    return base


def test_16_bit_png_is_reduced_while_decoded(server):
    """A 20 MP RGBA 16-bit PNG (160 MB at full depth) costs under 250 MB more resident memory, the API
    process and its decoder processes together: libpng strips it to 8 bits row by row."""
    data = png16_rgba(5000, 4000)
    assert len(data) < 2_000_000
    cam = {**CAM, "width": 5000, "height": 4000, "params": [4000.0, 4000.0, 2500.0, 2000.0]}
    requests.post(server.url + "/v1/localize", json={"frames": [frame(0, small_jpeg())]}, headers=auth(CLIENT))
    batch = json.dumps({"frames": [frame(0, data, cam)]}).encode()
    base = _reset_decoder_hwm()
    with Watch(server.url) as w:
        r = requests.post(server.url + "/v1/localize", data=batch,
                          headers={**auth(CLIENT), "Content-Type": "application/json"}, timeout=120)
    assert r.status_code == 200, r.text[:300]
    children_mb = (_decoder_hwm_kb() - base) / 1024.0
    assert w.rss_growth_mb + children_mb < 250, (w.rss_growth_mb, children_mb)


# -------------------------------------------------------------------------------------------- slow headers


def _drip(port: int, n: int, every_s: float, for_s: float) -> list[socket.socket]:
    """``n`` connections that each send a request line, then one header line every ``every_s`` seconds for
    ``for_s`` seconds (never the blank line ending the head); the sockets, for :func:`_open`."""
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        socks.append(s)

    def drip() -> None:
        end = time.monotonic() + for_s
        i = 0
        while time.monotonic() < end:
            time.sleep(every_s)
            i += 1
            for s in socks:
                with contextlib.suppress(OSError):
                    s.sendall(f"X-Drip-{i}: {'a' * 20}\r\n".encode())

    threading.Thread(target=drip, daemon=True).start()
    return socks


def _open(socks: list[socket.socket]) -> int:
    """How many of ``socks`` the server has not closed (a closed one reads EOF or a reset)."""
    n = 0
    for s in socks:
        s.setblocking(False)
        try:
            n += 1 if s.recv(1, socket.MSG_PEEK) else 0
        except BlockingIOError:
            n += 1  # nothing to read: still open
        except OSError:
            pass
    return n


@contextlib.contextmanager
def _closing(socks: list[socket.socket]) -> Iterator[list[socket.socket]]:
    try:
        yield socks
    finally:
        for s in socks:
            s.close()


def test_dripping_headers_are_cut_at_the_header_timeout(tmp_path):
    """60 connections that drip a header line every second: with a 3 s header timeout, at most 6 are still
    open after 9 s (all of them were cut), /healthz answers within 2 s meanwhile."""
    with live_server(cache_dir=tmp_path / "cache", workers=1, header_timeout_s=3.0) as srv:
        with Watch(srv.url) as w, _closing(_drip(srv.port, 60, 1.0, 12.0)) as socks:
            time.sleep(1.5)
            assert _open(socks) == 60  # within the timeout they are served as usual
            time.sleep(7.5)
            still = _open(socks)
        assert still <= 6, still
        assert w.worst_health_s < 2.0 and w.health_failures == 0, (w.worst_health_s, w.health_failures)
        # a complete request that takes a while to send its head (within the timeout) is answered
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
        with s:
            s.sendall(b"GET /healthz HTTP/1.1\r\n")
            time.sleep(1.0)
            s.sendall(b"Host: 127.0.0.1\r\n\r\n")
            assert s.recv(100).startswith(b"HTTP/1.1 200")


def test_dripping_headers_with_the_default_timeout(server):
    """The default: 60 connections dripping a header line every 5 s, at most 6 still open after 15 s (the
    header timeout is 10 s), /healthz within 2 s meanwhile."""
    assert server.settings.header_timeout_s == 10.0
    with Watch(server.url) as w, _closing(_drip(server.port, 60, 5.0, 20.0)) as socks:
        time.sleep(15.0)
        still = _open(socks)
    assert still <= 6, still
    assert w.worst_health_s < 2.0 and w.health_failures == 0, (w.worst_health_s, w.health_failures)


# ------------------------------------------------------------------------------------------ key-less mode


@pytest.fixture(scope="module")
def keyless(tmp_path_factory):
    with live_server(cache_dir=tmp_path_factory.mktemp("hardening-keyless"), workers=1) as srv:
        yield srv


@pytest.mark.parametrize("proxy_header", [
    ("Forwarded", "for=198.51.100.7;proto=https"),
    ("X-Forwarded-For", "198.51.100.7"),
    ("X-Forwarded-Host", "marloc.example"),
    ("X-Forwarded-Proto", "https"),
    ("X-Real-IP", "198.51.100.7"),
    ("Via", "1.1 haproxy"),
])
def test_keyless_refuses_requests_that_came_through_a_proxy(keyless, proxy_header):
    """Behind a same-host proxy every connection is loopback: a forwarded admin DELETE (or any request) that
    shows a proxy header is refused 403, and nothing is deleted."""
    from tests._raw_http import raw_request

    name, value = proxy_header
    ans = raw_request(keyless.port, "DELETE", "/v1/admin/references/some-id", {name: value}, [], timeout_s=10)
    assert ans.status == 403, (ans.status, ans.body[:200])
    assert ans.json()["type"] == PROBLEM + "untrusted-origin"  # (uvicorn itself reads X-Forwarded-For from 127.0.0.1)
    r = requests.get(keyless.url + "/v1/admin/references", headers={name: value}, timeout=10)
    problem(r, 403, "untrusted-origin")
    assert requests.get(keyless.url + "/v1/admin/references", timeout=10).status_code == 200  # direct: served


def test_keyless_checks_origin_on_every_state_changing_route(keyless):
    """A web page on another origin posting to /v1/localize on 127.0.0.1 is refused; the same POST without an
    Origin (curl, the Python client) or from the service's own origin is served; GETs are unaffected."""
    batch = {"frames": [frame(0, small_jpeg())]}
    for hdrs in ({"Origin": "http://evil.example"}, {"Origin": "null"}, {"Sec-Fetch-Site": "cross-site"}):
        for path in ("/v1/localize", "/v1/localize/jobs", "/scrs/geopose"):
            r = requests.post(keyless.url + path, json=batch, headers=hdrs, timeout=30)
            problem(r, 403, "untrusted-origin")
    assert requests.post(keyless.url + "/v1/localize", json=batch, timeout=60).status_code == 200
    own = requests.post(keyless.url + "/v1/localize", json=batch, headers={"Origin": keyless.url}, timeout=60)
    assert own.status_code == 200, own.text[:300]
    assert requests.get(keyless.url + "/healthz", headers={"Origin": "http://evil.example"}).status_code == 200


# ----------------------------------------------------------------------------------------------- keys


def test_wrong_keys_are_throttled_per_source(tmp_path):
    """150 wrong keys in a row from one address: 429 with Retry-After by the 50th at the latest (after the
    default burst of 20); then even the right key waits (a guess is not checked); another route that needs no
    key is unaffected; requests without any key do not count."""
    with live_server(cache_dir=tmp_path / "cache", workers=1, client_keys=frozenset({CLIENT})) as srv:
        for _ in range(30):  # no key at all: 401, never throttled
            assert requests.post(srv.url + "/v1/localize", json={}, timeout=10).status_code == 401
        codes = []
        for i in range(150):
            r = requests.post(srv.url + "/v1/localize", json={}, headers=auth(f"wrong-key-{i:012d}"), timeout=10)
            codes.append(r.status_code)
            if r.status_code == 429:
                body = problem(r, 429, "auth-throttled")
                assert int(r.headers["Retry-After"]) >= 1 and "wrong API keys" in body["detail"]
        first = codes.index(429)
        assert first < 50 and codes[:first] == [401] * first, codes[:60]
        assert set(codes[first:]) == {429}
        r = requests.post(srv.url + "/v1/localize", json={"frames": [frame(0, small_jpeg())]}, headers=auth(CLIENT))
        problem(r, 429, "auth-throttled")
        assert requests.get(srv.url + "/healthz", timeout=10).status_code == 200


def test_short_keys_are_refused_at_start_up(tmp_path):
    """A key under 16 characters is refused when the settings are made (``marloc serve`` exits 2); the message
    names the entry, never the key."""
    from service.api.settings import Settings

    for entry in ("alice:change-me", "change-me", "ops:0123456789abcde"):
        with pytest.raises(ValueError, match="at least 16 characters") as ei:
            Settings(cache_dir=tmp_path, admin_keys=frozenset({entry}))
        assert entry.rpartition(":")[2] not in str(ei.value)
    Settings(cache_dir=tmp_path, admin_keys=frozenset({"ops:0123456789abcdef"}))


# ------------------------------------------------------------------ priors, continuity, metrics, readiness


@pytest.fixture(scope="module")
def scene_server(tmp_path_factory):
    """A server with the references of a small synthetic scene at ANCHOR; 2 devices remembered per identity;
    no batch without a prior (so a forgotten device state shows as 422 prior-required)."""
    from evaluation.synthetic import SyntheticConfig, write_scene
    from tests.test_api_contract import ref_uploads

    d = tmp_path_factory.mktemp("hardening-scene")
    write_scene(d, SyntheticConfig(num_references=3, num_sequences=1, frames_per_sequence=6, width=320,
                                   height=240, seed=3))
    with live_server(
        cache_dir=tmp_path_factory.mktemp("hardening-scene-cache"), workers=1,
        admin_keys=frozenset({f"ops:{ADMIN}"}), client_keys=frozenset({f"alice:{CLIENT}", f"bob:{OTHER}"}),
        continuity_devices_per_identity=2, max_references_without_prior=2,  # 3 refs: no prior = 422
        rate_limit_per_s=1000.0, rate_limit_burst=1000,
    ) as srv:
        r = requests.post(srv.url + "/v1/admin/references/batch", json={"references": ref_uploads(d)},
                          headers=auth(ADMIN), timeout=300)
        assert r.json()["accepted"] == 3, r.text[:300]
        yield srv, d


def test_a_huge_prior_radius_is_capped(scene_server):
    """A prior 30 km from the references stating 10^5 m accuracy would search 300 km (and find them); capped at
    prior_max_radius_m (5 km) it searches 5 km: no references. Within the cap the references are found."""
    from tests._api_server import ANCHOR
    from tests.test_api_contract import localize_request

    srv, d = scene_server
    assert srv.settings.prior_max_radius_m == 5000.0
    far = {"lat": ANCHOR[0] + 0.27, "lon": ANCHOR[1], "horizontal_accuracy_m": 1e5}  # ~30 km north
    r = requests.post(srv.url + "/v1/localize", json=localize_request(d, prior=far), headers=auth(CLIENT),
                      timeout=300)
    assert r.status_code == 200 and r.json()["status"] == "no_references", r.text[:300]
    near = {"lat": ANCHOR[0] + 0.009, "lon": ANCHOR[1], "horizontal_accuracy_m": 1e5}  # 1 km north
    r = requests.post(srv.url + "/v1/localize", json=localize_request(d, prior=near), headers=auth(CLIENT),
                      timeout=300)
    assert r.status_code == 200 and r.json()["status"] != "no_references", r.text[:300]


def test_continuity_quota_is_per_identity(scene_server):
    """Bob sends 3 devices with a quota of 2: he forgets his own oldest device, never Alice's."""
    from tests._api_server import ANCHOR
    from tests.test_api_contract import localize_request

    srv, d = scene_server
    prior = {"lat": ANCHOR[0], "lon": ANCHOR[1], "horizontal_accuracy_m": 30.0}

    def post(key: str, **extra: object) -> requests.Response:
        return requests.post(srv.url + "/v1/localize", json=localize_request(d, **extra), headers=auth(key),
                             timeout=300)

    first = post(CLIENT, device_id="alice-0", prior=prior)
    assert first.status_code == 200 and first.json()["status"] == "localized", first.text[:300]
    for i in range(3):
        r = post(OTHER, device_id=f"bob-{i}", prior=prior)
        assert r.status_code == 200 and r.json()["status"] == "localized", r.text[:300]
    again = post(CLIENT, device_id="alice-0")  # no prior: only her device state can give one
    assert again.status_code == 200 and again.json()["continuity"]["prior_source"] == "previous_batch"
    problem(post(OTHER, device_id="bob-0"), 422, "prior-required")  # his oldest device was forgotten
    assert post(OTHER, device_id="bob-2").json()["continuity"]["prior_source"] == "previous_batch"


def test_anonymous_metrics_show_no_identity(scene_server):
    """/metrics without a key: the per-identity counters summed over identities (no name, no per-key
    traffic); with an admin key: per identity."""
    srv, _ = scene_server
    requests.post(srv.url + "/v1/localize", json={"frames": [frame(0, small_jpeg())]}, headers=auth(OTHER))
    anon = requests.get(srv.url + "/metrics", timeout=10).text
    assert "identity=" not in anon and "alice" not in anon and "bob" not in anon
    assert any(ln.startswith("marloc_key_batches_total{outcome=") for ln in anon.splitlines()), anon[-2000:]
    admin = requests.get(srv.url + "/metrics", headers=auth(ADMIN), timeout=10).text
    assert 'marloc_key_batches_total{identity="bob"' in admin
    client = requests.get(srv.url + "/metrics", headers=auth(CLIENT), timeout=10).text
    assert "identity=" not in client


def test_anonymous_readiness_does_not_count_the_store_per_call(scene_server):
    """50 anonymous /readyz: at most 2 store counts (one per 5 s); every admin /readyz counts afresh. The
    store's real count is spied on, not replaced."""
    srv, _ = scene_server
    svc = srv.service
    real, calls = svc.store_count, []
    # The start-up readiness probe (anonymous, before the references were uploaded) left a check of 0
    # references that anonymous calls reuse for 5 s; an admin call checks afresh and replaces it.
    assert requests.get(srv.url + "/readyz", headers=auth(ADMIN), timeout=10).json()["references"] == 3

    def counting() -> int:
        calls.append(time.monotonic())
        return real()

    svc.store_count = counting
    try:
        t0 = time.monotonic()
        for _ in range(50):
            r = requests.get(srv.url + "/readyz", timeout=10)
            assert r.status_code == 200 and r.json()["references"] == 3
        assert len(calls) <= 1 + int((time.monotonic() - t0) / 5.0) + 1, len(calls)
        n = len(calls)
        for _ in range(3):
            assert requests.get(srv.url + "/readyz", headers=auth(ADMIN), timeout=10).status_code == 200
        assert len(calls) == n + 3
    finally:
        svc.store_count = real


# ----------------------------------------------------------------------------------------- pool watchdog


@pytest.fixture()
def pool():
    from evaluation import pool_faults
    from service.api.pool import WorkerPool, WorkerSpec

    p = WorkerPool(WorkerSpec("tests._pool_handlers:make"), n_workers=1, queue_size=2, start_timeout_s=60)
    pool_faults.install(p)  # the product's pool never fires a fault; the evaluation package's hook does
    p.start()
    assert p.wait_ready(60)
    yield p
    p.close()


def _arm(monkeypatch, spec: str) -> None:
    monkeypatch.setenv("MARLOC_ENABLE_TEST_FAULTS", "1")
    monkeypatch.setenv("MARLOC_TEST_FAULTS", f"{spec}@{time.monotonic_ns()}")


def test_the_watchdog_survives_its_own_errors(pool, monkeypatch):
    """Three watchdog rounds raise: the thread lives on, counts them, and deadlines are still kept."""
    from service.api.pool import DeadlineExceeded

    _arm(monkeypatch, "watch_error:3")
    end = time.monotonic() + 10
    while pool.watchdog_errors < 3 and time.monotonic() < end:
        time.sleep(0.05)
    assert pool.watchdog_errors == 3 and pool._watchdog.is_alive() and pool.ready
    t = time.monotonic()
    with pytest.raises(DeadlineExceeded):
        pool.submit(30.0, time.monotonic() + 0.5).result(30)
    assert time.monotonic() - t < 5.0


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread ends on purpose
def test_a_dead_watchdog_is_restarted(pool, monkeypatch):
    """The watchdog thread ends (a BaseException): it says so in the log, readiness and the next submit
    restart it, and deadlines are kept again."""
    from service.api.pool import DeadlineExceeded

    _arm(monkeypatch, "watch_exit:1")
    end = time.monotonic() + 10
    while pool._watchdog.is_alive() and time.monotonic() < end:
        time.sleep(0.05)
    assert not pool._watchdog.is_alive()
    with pytest.raises(DeadlineExceeded):
        pool.submit(30.0, time.monotonic() + 0.5).result(30)
    # the worker that ran past its deadline is replaced: readiness returns once its successor is up
    assert pool.watchdog_restarts == 1 and pool._watchdog.is_alive() and pool.wait_ready(60)


def test_marloc_serve_has_the_header_timeout_and_a_connection_limit(tmp_path):
    """The real CLI: ``MARLOC_HEADER_TIMEOUT_S`` cuts dripping connections; with ``MARLOC_MAX_CONNECTIONS=4``
    a request arriving while 4 other connections are open is answered 503 at once, and served once they
    are gone."""
    from tests._api_server import marloc_serve

    env = {"MARLOC_HEADER_TIMEOUT_S": "2", "MARLOC_MAX_CONNECTIONS": "4"}
    with marloc_serve(tmp_path, env) as url:
        port = int(url.rsplit(":", 1)[1])
        with _closing(_drip(port, 4, 0.5, 6.0)) as socks:
            time.sleep(0.5)
            r = requests.get(url + "/healthz", timeout=10)
            assert r.status_code == 503, r.text[:200]
            time.sleep(3.5)
            assert _open(socks) == 0
        assert requests.get(url + "/healthz", timeout=10).status_code == 200


def test_jpeg_scans_are_counted_from_the_marker_segments():
    """Scans are counted by walking the segments: a thumbnail inside APP1 (with its own scans) is skipped,
    restart markers and stuffed bytes inside a scan's data are no markers; the limit refuses before decoding."""
    from reference_cache.errors import ImageRejectedError
    from reference_cache.images import ImageLimits, inspect_image

    img = np.random.default_rng(2).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    progressive = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    baseline = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_RST_INTERVAL, 2])[1].tobytes()
    assert inspect_image(progressive).scans == 10 and inspect_image(baseline).scans == 1
    thumb = scan_bomb(64, 64, 200)  # 210 scans, inside an APP1 segment of the baseline file
    app1 = b"Exif\x00\x00" + thumb
    with_thumb = baseline[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + baseline[2:]
    info = inspect_image(with_thumb)
    assert (info.width, info.height, info.scans) == (96, 64, 1)
    with pytest.raises(ImageRejectedError, match="more than 100 scans"):
        inspect_image(thumb)
    assert inspect_image(thumb, ImageLimits(max_scans=1000)).scans == 210
    grey = cv2.imencode(".jpg", img[:, :, 0])[1].tobytes()
    assert inspect_image(grey).grey and not inspect_image(baseline).grey


def test_wrong_keys_behind_a_trusted_proxy_are_counted_per_forwarded_client(tmp_path):
    """Behind a balancer listed in ``forwarded_allow_ips`` the source is the client its X-Forwarded-For names:
    one guesser is throttled, another client behind the same balancer is served."""
    with live_server(cache_dir=tmp_path / "cache", workers=1, client_keys=frozenset({CLIENT}),
                     forwarded_allow_ips="127.0.0.1", auth_fail_burst=5) as srv:
        guesser, other = {"X-Forwarded-For": "203.0.113.5"}, {"X-Forwarded-For": "203.0.113.6"}
        codes = [requests.post(srv.url + "/v1/localize", json={}, headers={**auth(f"wrong-key-{i:012d}"),
                                                                          **guesser}, timeout=10).status_code
                 for i in range(8)]
        assert codes == [401] * 5 + [429] * 3, codes
        batch = {"frames": [frame(0, small_jpeg())]}
        r = requests.post(srv.url + "/v1/localize", json=batch, headers={**auth(CLIENT), **other}, timeout=60)
        assert r.status_code == 200, r.text[:300]
