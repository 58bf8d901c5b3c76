"""Raw HTTP/1.1 over a socket, for what ordinary clients will not send: chunked bodies without end, bodies that
are cut off, arbitrary methods and ``Host`` headers. Loopback only."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass, field


@dataclass
class RawAnswer:
    """What came back: ``status`` (None when the connection closed without an answer), headers (lower-case
    names), body, and how many body bytes had been sent when the answer was read."""

    status: int | None
    headers: dict[str, str] = field(default_factory=dict)
    body: bytes = b""
    sent: int = 0
    error: str | None = None

    def json(self) -> dict:
        return json.loads(self.body)


def _read_answer(sock: socket.socket, deadline: float) -> tuple[int | None, dict[str, str], bytes]:
    buf = b""
    while b"\r\n\r\n" not in buf:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        chunk = sock.recv(65536)
        if not chunk:
            return None, {}, buf
        buf += chunk
    head, _, rest = buf.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
    n = int(headers.get("content-length", "0"))
    while len(rest) < n:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        chunk = sock.recv(65536)
        if not chunk:
            break
        rest += chunk
    return status, headers, rest[:n]


def raw_request(
    port: int,
    method: str,
    path: str,
    headers: dict[str, str] | None = None,
    body_chunks: Iterable[bytes] = (),
    *,
    chunked: bool = False,
    timeout_s: float = 60.0,
    host: str | None = None,
    stop_on_answer: bool = True,
) -> RawAnswer:
    """Send one request to 127.0.0.1:``port`` and read its answer, which may come before the body is sent whole.

    ``body_chunks`` is sent as it is iterated (``chunked=True`` frames each as an HTTP chunk and ends with the
    last chunk); between chunks the socket is polled, and sending stops as soon as an answer has arrived, unless
    ``stop_on_answer`` is False: then the whole body is written before the answer is read, as ordinary clients
    (``requests``, HAProxy) do.
    """
    deadline = time.monotonic() + timeout_s
    hdrs = {"Host": host or f"127.0.0.1:{port}", **(headers or {})}
    if host == "":  # no Host header at all (what an HTTP/1.0 client may send)
        del hdrs["Host"]
    if chunked:
        hdrs["Transfer-Encoding"] = "chunked"
    version = "HTTP/1.0" if host == "" else "HTTP/1.1"
    head = f"{method} {path} {version}\r\n" + "".join(f"{k}: {v}\r\n" for k, v in hdrs.items()) + "\r\n"
    sent = 0
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        sock.sendall(head.encode("latin-1"))
        try:
            for chunk in body_chunks:
                sock.setblocking(False)
                try:
                    peek = sock.recv(1, socket.MSG_PEEK)
                except (BlockingIOError, InterruptedError):
                    peek = None
                sock.setblocking(True)
                if peek is not None and stop_on_answer:  # an answer (or the close) arrived: stop sending
                    break
                if time.monotonic() > deadline:
                    break
                sock.settimeout(max(0.01, deadline - time.monotonic()))
                data = (f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n") if chunked else chunk
                sock.sendall(data)
                sent += len(chunk)
            else:
                if chunked:
                    sock.sendall(b"0\r\n\r\n")
        except (BrokenPipeError, ConnectionResetError) as exc:
            err = type(exc).__name__
        else:
            err = None
        try:
            status, headers_out, body = _read_answer(sock, deadline)
        except (ConnectionResetError, TimeoutError, OSError) as exc:
            return RawAnswer(None, sent=sent, error=err or type(exc).__name__)
    return RawAnswer(status, headers_out, body, sent, err)


def endless(chunk_size: int = 65536, total: int | None = None) -> Iterable[bytes]:
    """Chunks of ``chunk_size`` bytes, ``total`` bytes in all (None: without end)."""
    chunk = b"x" * chunk_size
    sent = 0
    while total is None or sent < total:
        yield chunk
        sent += chunk_size
