"""The shipped balancer config (``docker/haproxy.cfg``) run by a real HAProxy: TLS termination with a
self-signed certificate made here, HTTP -> HTTPS redirect, HSTS, the forwarding headers it adds, the header
timeout for slow clients and the per-source connection / request-rate limits (stick tables).

Behind it: a small header-recording HTTP server (what the balancer sends is what is checked) and, for the
key-less refusal, a real marloc app. Needs haproxy and the openssl CLI: skipped with the reason on a laptop,
failed under CI=true.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import ssl
import subprocess
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import requests

from tests._api_server import free_port, live_server
from tests._infra import absent, haproxy_bin

HAPROXY_CFG = Path(__file__).resolve().parents[1] / "docker" / "haproxy.cfg"


class _Recorder(BaseHTTPRequestHandler):
    """Answers every request 200 with the request's headers as JSON, and keeps them (``server.seen``)."""

    protocol_version = "HTTP/1.1"

    def _answer(self) -> None:
        n = int(self.headers.get("Content-Length") or 0)
        if n:
            self.rfile.read(n)
        headers = {k.lower(): v for k, v in self.headers.items()}
        if self.path != "/readyz":
            self.server.seen.append((self.command, self.path, headers))  # type: ignore[attr-defined]
        body = json.dumps(headers).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_GET = do_POST = do_DELETE = _answer

    def log_message(self, *args: object) -> None:
        pass


@contextlib.contextmanager
def _recorder() -> Iterator[ThreadingHTTPServer]:
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Recorder)
    srv.seen = []  # type: ignore[attr-defined]
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        yield srv
    finally:
        srv.shutdown()
        srv.server_close()


@pytest.fixture(scope="module")
def cert(tmp_path_factory) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 / localhost: (HAProxy's PEM: chain + key, the CA file to trust)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        absent("the openssl CLI is not installed")
    d = tmp_path_factory.mktemp("tls")
    key, crt = d / "key.pem", d / "crt.pem"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost", "-keyout", str(key), "-out", str(crt)],
        check=True, capture_output=True, timeout=60,
    )
    pem = d / "marloc.pem"
    pem.write_bytes(crt.read_bytes() + key.read_bytes())
    return pem, crt


class _Balancer:
    def __init__(self, http_port: int, https_port: int | None) -> None:
        self.http_port, self.https_port = http_port, https_port

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def https(self) -> str:
        return f"https://127.0.0.1:{self.https_port}"


@contextlib.contextmanager
def _haproxy(tmp: Path, backend_port: int, pem: Path | None, ca: Path | None = None,
             **extra: str) -> Iterator[_Balancer]:
    """HAProxy with the shipped config on free loopback ports, one replica at ``backend_port``; returns once a
    request through it reaches the replica."""
    exe = haproxy_bin()
    lb = _Balancer(free_port(), free_port() if pem else None)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
    env.update(MARLOC_LB_BIND=f"127.0.0.1:{lb.http_port}", MARLOC_LB_TIMEOUT_S="130",
               MARLOC_REPLICA_1=f"127.0.0.1:{backend_port}", **extra)
    if pem is not None:
        env.update(MARLOC_LB_CERT=str(pem), MARLOC_LB_TLS_BIND=f"127.0.0.1:{lb.https_port}",
                   MARLOC_LB_HTTPS_PORT=str(lb.https_port))
    log = open(tmp / f"haproxy-{lb.http_port}.log", "w")
    proc = subprocess.Popen([exe, "-db", "-f", str(HAPROXY_CFG)], env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        url = lb.https if pem else lb.http
        end = time.monotonic() + 30
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"haproxy exited: {(tmp / log.name).read_text()[-2000:]}")
            try:
                if requests.get(url + "/readyz", timeout=2, verify=str(ca) if ca else True).status_code == 200:
                    break
            except requests.RequestException:
                pass
            if time.monotonic() > end:
                raise RuntimeError("haproxy never routed to its replica")
            time.sleep(0.2)
        yield lb
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(15)
        log.close()


def test_plain_http_is_redirected_to_https_keeping_path_query_and_method(tmp_path, cert):
    pem, ca = cert
    with _recorder() as rec, _haproxy(tmp_path, rec.server_address[1], pem, ca) as lb:
        rec.seen.clear()
        r = requests.post(lb.http + "/v1/localize?x=1&y=2", data=b"{}", allow_redirects=False, timeout=10)
        assert r.status_code == 308, r.text
        assert r.headers["Location"] == f"https://127.0.0.1:{lb.https_port}/v1/localize?x=1&y=2"
        r = requests.get(lb.http + "/docs", headers={"Host": "marloc.example.org:80"}, allow_redirects=False,
                         timeout=10)
        assert r.headers["Location"] == f"https://marloc.example.org:{lb.https_port}/docs"
        assert rec.seen == []  # nothing went to the replica in clear


def test_https_answers_with_hsts_and_tells_the_replica_it_was_forwarded(tmp_path, cert):
    pem, ca = cert
    with _recorder() as rec, _haproxy(tmp_path, rec.server_address[1], pem, ca) as lb:
        r = requests.get(lb.https + "/v1/admin/references", verify=str(ca), timeout=10,
                         headers={"X-Forwarded-For": "203.0.113.9", "X-Forwarded-Proto": "http"})
        assert r.status_code == 200
        assert r.headers["Strict-Transport-Security"].startswith("max-age=")
        assert int(r.headers["Strict-Transport-Security"].split("=")[1].split(";")[0]) >= 180 * 86400
        method, path, headers = rec.seen[-1]
        assert (method, path) == ("GET", "/v1/admin/references")
        # client-sent values are replaced, not passed on
        assert headers["x-forwarded-for"] == "127.0.0.1"
        assert headers["x-forwarded-proto"] == "https"
        # the certificate served is the mounted one (verified against it alone above, and here by its bytes)
        ctx = ssl.create_default_context(cafile=str(ca))
        with socket.create_connection(("127.0.0.1", lb.https_port), 5) as raw, ctx.wrap_socket(
            raw, server_hostname="127.0.0.1"
        ) as tls:
            served = ssl.DER_cert_to_PEM_cert(tls.getpeercert(binary_form=True))
        assert served.strip() == ca.read_text().strip()


def test_without_a_certificate_plain_http_is_served_with_forwarding_headers(tmp_path):
    """The development / test layout (tools/cluster.py): no MARLOC_LB_CERT, plain HTTP, still forwarded."""
    with _recorder() as rec, _haproxy(tmp_path, rec.server_address[1], None) as lb:
        r = requests.get(lb.http + "/healthz", timeout=10)
        assert r.status_code == 200 and "Strict-Transport-Security" not in r.headers
        assert rec.seen[-1][2]["x-forwarded-for"] == "127.0.0.1"
        assert rec.seen[-1][2]["x-forwarded-proto"] == "http"


def _open_dripping(port: int, n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), 5)
        s.sendall(b"GET /drip HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        out.append(s)
    return out


def _is_closed(s: socket.socket) -> bool:
    """True once the balancer answered/closed this connection (its 408 or EOF is readable)."""
    s.setblocking(False)
    try:
        data = s.recv(4096)
    except BlockingIOError:
        return False
    except OSError:
        return True
    finally:
        s.setblocking(True)
    return data == b"" or data.startswith(b"HTTP/1.1 408") or data.startswith(b"HTTP/1.0 408")


def test_headers_not_complete_within_10s_are_cut(tmp_path):
    """60 clients that drip one header line every 5 s (the review's attack): every connection is cut ~10 s after
    it opened, none reaches the replica, and the balancer keeps answering others meanwhile."""
    with _recorder() as rec, _haproxy(tmp_path, rec.server_address[1], None) as lb:
        rec.seen.clear()
        t0 = time.monotonic()
        socks = _open_dripping(lb.http_port, 60)
        worst = 0.0
        try:
            open_at_8s = None
            next_drip = t0 + 5
            with requests.Session() as probe:
                while time.monotonic() - t0 < 16:
                    t = time.monotonic()
                    assert probe.get(lb.http + "/healthz", timeout=10).status_code == 200
                    worst = max(worst, time.monotonic() - t)
                    if time.monotonic() >= next_drip:
                        next_drip += 5
                        for s in socks:
                            with contextlib.suppress(OSError):
                                s.sendall(b"X-Drip: 1\r\n")
                    if open_at_8s is None and time.monotonic() - t0 >= 8:
                        open_at_8s = sum(not _is_closed(s) for s in socks)
                    time.sleep(0.5)
            still_open = sum(not _is_closed(s) for s in socks)
        finally:
            for s in socks:
                s.close()
        assert open_at_8s == 60  # not cut early: a slow link gets its 10 s
        assert still_open == 0
        assert [p for _, p, _ in rec.seen if p == "/drip"] == []  # none of the dripping ones reached the replica
        assert worst < 2.0, f"/healthz through the balancer took {worst:.2f} s while 60 connections dripped"


def test_per_source_connection_limit(tmp_path):
    with _recorder() as rec, _haproxy(tmp_path, rec.server_address[1], None, MARLOC_LB_MAX_CONN_PER_SOURCE="5") as lb:
        time.sleep(1.0)  # the readiness poll's connections are gone
        held = [socket.create_connection(("127.0.0.1", lb.http_port), 5) for _ in range(5)]
        try:
            for s in held:  # each of the 5 is served
                s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
                assert s.recv(4096).startswith(b"HTTP/1.1 200")
            got = b"?"
            try:
                extra = socket.create_connection(("127.0.0.1", lb.http_port), 5)
                extra.settimeout(5)
                extra.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
                got = extra.recv(4096)
                extra.close()
            except OSError:  # reset at accept
                got = b""
            assert got == b""  # the 6th connection from this address is closed without an answer
        finally:
            for s in held:
                s.close()
        time.sleep(0.3)
        assert requests.get(lb.http + "/healthz", timeout=10).status_code == 200  # freed slots serve again


def test_per_source_request_rate_limit_answers_429_problem(tmp_path):
    with _recorder() as rec, _haproxy(tmp_path, rec.server_address[1], None, MARLOC_LB_MAX_REQ_PER_10S="20") as lb:
        with requests.Session() as s:
            codes = [s.get(lb.http + "/healthz", timeout=10) for _ in range(30)]
        statuses = [r.status_code for r in codes]
        # the readiness poll while starting counted too: at most 20 served in the window, the rest refused
        assert statuses.count(200) <= 20 and statuses[-1] == 429, statuses
        r = codes[-1]
        assert r.headers["Content-Type"] == "application/problem+json"
        assert r.headers["Retry-After"] == "10"
        assert r.json()["status"] == 429


@pytest.mark.xfail(
    strict=True,
    reason="the service-side refusal of forwarded requests in key-less mode is branch h19api's (issue 19); here the "
    "client is loopback, so the X-Forwarded-For the balancer adds names a loopback address; remove this marker "
    "once h19api is merged",
)
def test_keyless_marloc_behind_the_balancer_refuses_forwarded_admin_requests(tmp_path, cert):
    """A key-less development server put behind the shipped balancer: every request arrives from loopback, but
    carries the forwarding headers the balancer adds, so admin requests are refused."""
    pem, ca = cert
    with live_server(cache_dir=tmp_path / "cache", workers=1) as srv, _haproxy(tmp_path, srv.port, pem, ca) as lb:
        r = requests.delete(lb.https + "/v1/admin/references/ref-1", verify=str(ca), timeout=30)
        assert r.status_code in (401, 403), (r.status_code, r.text[:300])
        r = requests.get(lb.https + "/v1/admin/references", verify=str(ca), timeout=30)
        assert r.status_code in (401, 403), (r.status_code, r.text[:300])
        # the same request straight to the loopback server is served: the refusal is the balancer's headers
        assert requests.get(srv.url + "/v1/admin/references", timeout=30).status_code == 200
