"""The request gate: what every request must pass before any route runs, applied once, as ASGI middleware.

In this order, from the request line and headers only (nothing of the body is read):

1. key-less development mode: loopback connections, loopback ``Host`` and same-origin admin requests only
   (:mod:`service.api.keyless`);
2. failed keys, per source address: an address whose wrong keys used up its allowance
   (``auth_fail_burst``, refilled at ``auth_fail_per_s``) gets 429 ``auth-throttled`` with ``Retry-After``
   for every request to a route that needs a key, before its key is even looked at (:class:`FailedAuthThrottle`);
3. keys: a route that needs a key (declared by its ``require_client`` / ``require_admin`` dependency, found by
   matching the request against the app's routes) answers 401 without a valid key and 403 for a client key
   on an admin route, *before* its body is read, whatever the route does with its body later (e.g. a route
   whose body FastAPI parses as a model before its dependencies run);
4. size: a ``Content-Length`` above ``max_body_bytes`` is 413 at once.

Then, while the route reads the body, every received byte is counted: a body (chunked ones included) that
goes past ``max_body_bytes`` is cut off with 413, whatever the route was doing with it. Bodies held in memory
by all requests together are bounded by ``body_memory_bytes``: a request first takes its share (its
``Content-Length``, or ``max_body_bytes`` while a chunked body is read, shrunk to what was received once it is
complete), waiting up to ``body_wait_s`` (then 503 ``overloaded``) without reading its body, so the server
does not read it either (TCP back-pressure); small bodies (<= 1 MB) have a lane of their own, so a flood of
large bodies never delays them. A body must also keep coming: after ``body_grace_s`` it must have arrived at
``body_min_rate`` bytes per second on average (counted from its first read), else 408 ``request-timeout`` and its
share is freed, so a client that drips its body (slowloris) holds a share for seconds, not minutes.

An answer given before the body was read whole (a refusal of the gate, or of a route's dependency such as the
rate limit or a 503 while Redis is gone) first *lingers*: the rest of the body is read and thrown away, up to
``linger_bytes`` and ``linger_s``, before the answer is sent. An ordinary client (``requests``, browsers,
HAProxy) writes its whole body before it reads; closing on it with unread bytes makes the kernel reset the
connection, and the client then sees "connection reset" instead of the answer. Nothing drained is kept (one
chunk at a time), so lingering costs no memory. A body that did not end within those bounds (a flood, an endless
chunked body, a declared ``Content-Length`` over ``max_body_bytes``) is not drained: its answer says
``Connection: close``, so the server never reads the rest.

Multipart bodies: :func:`read_multipart` parses them with per-part and part-count limits; file parts are
spooled to disk by the parser and their size is checked before they are read into memory.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import OrderedDict
from typing import Any

from fastapi import FastAPI, Request
from fastapi.routing import iter_route_contexts
from fastapi.security import HTTPAuthorizationCredentials
from starlette.datastructures import UploadFile
from starlette.routing import compile_path

from .auth import Role, caller_of, require_admin, require_client
from .keyless import check_keyless_settings, header, keyless_refusal
from .problems import PROBLEM_MEDIA_TYPE, Problem
from .settings import Settings

__all__ = ["BodyBudget", "BodyTooLarge", "RequestGate", "install_limits", "read_multipart"]


class BodyTooLarge(Problem):
    """Raised from ``receive`` when the body goes past ``max_body_bytes`` (the gate answers 413)."""

    def __init__(self, limit: int) -> None:
        super().__init__("payload-too-large", f"the request body exceeds {limit} bytes (max_body_bytes)")


SMALL_BODY_BYTES = 1024 * 1024
"""Bodies up to this size (a typical batch of headset frames, every admin JSON call) have a lane of their own in
the body budget: large bodies (floods included) can never make them wait."""


class BodyBudget:
    """Bytes of request bodies that may be held in memory at once, all requests together.

    A request takes its whole share at once (never a part, then more: no request holds a part while it waits
    for the rest, so requests cannot wait on each other forever). Shares above :data:`SMALL_BODY_BYTES` fit in
    ``capacity``; small shares may also use ``small_lane`` bytes beyond it, which large ones never touch.
    """

    def __init__(self, capacity: int, small_lane: int | None = None) -> None:
        self.capacity = int(capacity)
        self.small_lane = int(small_lane if small_lane is not None else max(self.capacity // 8, SMALL_BODY_BYTES))
        self.used = 0
        self._cond: asyncio.Condition | None = None

    async def acquire(self, n: int, timeout_s: float) -> int | None:
        """Take ``n`` bytes (at most the capacity); the bytes taken, or None when they did not free up within
        ``timeout_s``."""
        n = min(int(n), self.capacity)
        limit = self.capacity + (self.small_lane if n <= SMALL_BODY_BYTES else 0)
        if self._cond is None:
            self._cond = asyncio.Condition()
        async with self._cond:
            try:
                await asyncio.wait_for(self._cond.wait_for(lambda: self.used + n <= limit), timeout_s)
            except TimeoutError:
                return None
            self.used += n
            return n

    async def release(self, n: int) -> None:
        if n <= 0:
            return
        assert self._cond is not None
        async with self._cond:
            self.used = max(0, self.used - int(n))
            self._cond.notify_all()


class FailedAuthThrottle:
    """Wrong API keys per source address: a token bucket of ``burst`` failures refilled at ``per_s`` per second.

    Only a key that was sent and is unknown counts (a request without any key is no guess). An address whose
    bucket is empty is refused (429) on every keyed route until a token is back, whatever key it sends, so that
    guessing keys costs ``1 / per_s`` seconds a guess once the burst is spent. At most ``max_sources`` addresses
    are remembered (least recently failed forgotten first). Per process (each replica counts its own). The
    source is the ASGI client address: behind a balancer listed in ``MARLOC_FORWARDED_ALLOW_IPS`` the client its
    ``X-Forwarded-For`` names, otherwise the balancer itself (then one guesser throttles everyone behind it:
    set that variable wherever a balancer is in front; docs/security.md).
    """

    def __init__(self, burst: int, per_s: float, max_sources: int = 10_000) -> None:
        self.burst = max(1, int(burst))
        self.per_s = float(per_s)
        self.max_sources = max_sources
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # source -> (tokens, at)
        self._lock = threading.Lock()

    def _tokens(self, source: str, now: float) -> float:
        tokens, at = self._buckets.get(source, (float(self.burst), now))
        return min(float(self.burst), tokens + (now - at) * self.per_s)

    def retry_after_s(self, source: str) -> int | None:
        """Seconds until ``source`` may try a key again, or None when it may now."""
        with self._lock:
            if source not in self._buckets:
                return None
            tokens = self._tokens(source, time.monotonic())
        if tokens >= 1.0:
            return None
        return max(1, math.ceil((1.0 - tokens) / self.per_s)) if self.per_s > 0 else 3600

    def failed(self, source: str) -> None:
        """One more wrong key from ``source``."""
        with self._lock:
            now = time.monotonic()
            tokens = self._tokens(source, now)
            self._buckets[source] = (max(0.0, tokens - 1.0), now)
            self._buckets.move_to_end(source)
            while len(self._buckets) > self.max_sources:
                self._buckets.popitem(last=False)


def _source(scope: dict[str, Any]) -> str:
    client = scope.get("client")
    return str(client[0]) if client else "unknown"


RouteRow = tuple[Any, "frozenset[str] | None", Any, "str | None"]
"""(path regex, methods or None for all, the route, the key it needs: ``admin`` / ``client`` / None)."""


def route_table(app: Any) -> list[RouteRow]:
    """Every route of ``app`` (included routers flattened): (path regex, methods, route, key it needs)."""
    table = []
    for ctx in iter_route_contexts(app.router.routes):
        path = ctx.path
        if not isinstance(path, str):
            continue
        regex, _, _ = compile_path(path)
        methods = ctx.methods
        table.append((regex, frozenset(methods) if methods else None, ctx.original_route, _needs(ctx)))
    return table


def _route_needs(table: list[RouteRow], scope: dict[str, Any]) -> tuple[Any, str | None]:
    """The route the request will reach and the key it needs there: ``"admin"``, ``"client"`` or None."""
    path, method = scope.get("path", ""), scope.get("method", "")
    for regex, methods, route, needs in table:
        if regex.match(path) and (methods is None or method in methods):
            return route, needs
    return None, None


def _needs(route: Any) -> str | None:
    """``admin`` / ``client`` when one of the route's dependencies (at any depth) is the admin / client check."""
    calls: list[Any] = []
    try:
        todo = [route.dependant]
    except AttributeError:
        return None
    while todo:
        d = todo.pop()
        if d is None:
            continue
        calls.append(d.call)
        todo.extend(d.dependencies)
    if require_admin in calls:
        return "admin"
    if require_client in calls:
        return "client"
    return None


def _auth_refusal(scope: dict[str, Any], needs: str) -> Problem | None:
    """401 / 403 from the ``Authorization`` header alone (the same checks as the route's own dependency)."""
    value = header(scope, b"authorization") or ""
    scheme, _, token = value.partition(" ")
    creds = (
        HTTPAuthorizationCredentials(scheme=scheme, credentials=token.strip())
        if scheme.lower() == "bearer" and token.strip()
        else None
    )
    try:
        caller = caller_of(Request(scope), creds)
    except Problem as p:
        return p
    if needs == "admin" and caller.role is not Role.ADMIN:
        return Problem("forbidden", "admin routes need an admin API key")
    return None


class RequestGate:
    """ASGI middleware: the checks above, once per request, before the routes. See the module docstring."""

    def __init__(self, app: Any, settings: Settings) -> None:
        self.app = app
        self.settings = settings
        self.budget = BodyBudget(int(settings.body_memory_bytes or 2 * settings.max_body_bytes))
        self.auth_failures = FailedAuthThrottle(settings.auth_fail_burst, settings.auth_fail_per_s)
        self._table: list[Any] | None = None  # built on the first request (routes are added after the gate)

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        s = self.settings
        if self._table is None:
            self._table = route_table(scope["app"])
        route, needs = _route_needs(self._table, scope)
        if route is not None:
            scope["route"] = route  # the metrics middleware labels refusals with the route template too
        refusal: Problem | None = None
        if not s.auth_enabled:
            refusal = keyless_refusal(scope, needs_admin=needs == "admin")
        elif needs is not None:
            source = _source(scope)
            wait_s = self.auth_failures.retry_after_s(source)
            if wait_s is not None:
                refusal = Problem(
                    "auth-throttled",
                    f"too many wrong API keys from this address; retry after {wait_s} s",
                    headers={"Retry-After": str(wait_s)},
                )
            else:
                refusal = _auth_refusal(scope, needs)
                if refusal is not None and refusal.status == 401 and header(scope, b"authorization"):
                    self.auth_failures.failed(source)  # a key was sent and it is unknown
        cl_header = header(scope, b"content-length")
        chunked = "chunked" in (header(scope, b"transfer-encoding") or "").lower()
        content_length = int(cl_header) if cl_header is not None and cl_header.strip().isdigit() else None
        if refusal is None and content_length is not None and content_length > s.max_body_bytes:
            refusal = Problem(
                "payload-too-large",
                f"the request body of {content_length} bytes exceeds {s.max_body_bytes} bytes (max_body_bytes)",
            )
        expects_body = chunked or bool(content_length)
        if refusal is not None:
            complete = not expects_body
            if expects_body and _may_linger(scope, 0, content_length, min(s.linger_bytes, s.max_body_bytes)):
                complete = await linger(receive, s.linger_bytes, s.linger_s)
            await _send_problem(send, refusal, scope, close=not complete)
            return
        await self._serve(scope, receive, send, content_length, expects_body)

    async def _serve(
        self, scope: dict[str, Any], receive: Any, send: Any, content_length: int | None, expects_body: bool
    ) -> None:
        s = self.settings
        st: dict[str, Any] = {
            "received": 0, "reserved": 0, "complete": not expects_body, "started": False, "first_read": None
        }
        rejected: list[Problem] = []

        async def counted_receive() -> dict[str, Any]:
            if rejected:
                return {"type": "http.disconnect"}
            if not st["complete"] and not st["reserved"]:
                share = content_length if content_length is not None else s.max_body_bytes
                taken = await self.budget.acquire(share, s.body_wait_s)
                if taken is None:
                    rejected.append(
                        Problem(
                            "overloaded",
                            "too many request bodies are being received at once; retry later",
                            headers={"Retry-After": "1"},
                        )
                    )
                    raise rejected[-1]
                st["reserved"] = taken
            loop = asyncio.get_running_loop()
            if st["first_read"] is None:
                st["first_read"] = loop.time()
            # the next bytes are due by the time the body, at the minimum rate after the grace, reaches them
            due = st["first_read"] + s.body_grace_s + (st["received"] + 1) / s.body_min_rate
            try:
                message = await asyncio.wait_for(receive(), max(0.0, due - loop.time()))
            except TimeoutError:
                rejected.append(
                    Problem(
                        "request-timeout",
                        f"the body arrived slower than {s.body_min_rate:.0f} bytes/s (after {s.body_grace_s:.0f} "
                        f"s); {st['received']} bytes received",
                    )
                )
                raise rejected[-1] from None
            if message["type"] == "http.request":
                st["received"] += len(message.get("body", b""))
                if st["received"] > s.max_body_bytes:
                    rejected.append(BodyTooLarge(s.max_body_bytes))
                    raise rejected[-1]
                if not message.get("more_body", False):
                    st["complete"] = True
                    if st["reserved"] > st["received"]:  # a chunked body ended below its share: give back the rest
                        await self.budget.release(st["reserved"] - st["received"])
                        st["reserved"] = st["received"]
            return message

        async def guarded_send(message: dict[str, Any]) -> None:
            if rejected:
                return  # the gate answers instead of whatever the route made of the cut-off body
            if message["type"] == "http.response.start":
                st["started"] = True
                if not st["complete"] and _may_linger(scope, st["received"], content_length, s.linger_bytes):
                    # an early answer (e.g. a dependency's 429/503): let the client finish writing first
                    st["complete"] = await linger(receive, s.linger_bytes, s.linger_s)
                if not st["complete"]:  # the rest of the body will not be read: close after this answer
                    message = {**message, "headers": [*message.get("headers", []), (b"connection", b"close")]}
            await send(message)

        try:
            await self.app(scope, counted_receive, guarded_send)
        except Problem as p:
            if p not in rejected:
                raise
        finally:
            await self.budget.release(st["reserved"])
        if rejected and not st["started"]:
            # 413 past max_body_bytes: the body is endless or huge, never drained; 503 overloaded / 408 too slow:
            # read nothing more
            await _send_problem(send, rejected[0], scope, close=True)


def _may_linger(scope: dict[str, Any], received: int, content_length: int | None, max_bytes: int) -> bool:
    """Whether an early answer should drain the rest of the body first: not when the client waits for
    ``100 Continue`` and has sent nothing (it sends no body after a final answer), nor when the declared rest is
    over ``max_bytes`` (a chunked body's rest is unknown: drained up to the bounds)."""
    if received == 0 and (header(scope, b"expect") or "").lower() == "100-continue":
        return False
    return content_length is None or content_length - received <= max_bytes


async def linger(receive: Any, max_bytes: int, max_s: float) -> bool:
    """Read and discard the rest of a request body, at most ``max_bytes`` within ``max_s`` seconds.

    Returns True when the body ended (the connection may then be kept alive), False when a bound was reached or
    the client went away. Holds one received chunk at a time."""
    drained = 0
    loop = asyncio.get_running_loop()
    deadline = loop.time() + max_s
    while drained <= max_bytes:
        left = deadline - loop.time()
        if left <= 0:
            return False
        try:
            message = await asyncio.wait_for(receive(), left)
        except TimeoutError:
            return False
        if message["type"] != "http.request":
            return False  # http.disconnect
        drained += len(message.get("body", b""))
        if not message.get("more_body", False):
            return True
    return False


async def _send_problem(send: Any, p: Problem, scope: dict[str, Any], close: bool) -> None:
    body = json.dumps(p.to_dict(scope.get("path"))).encode()
    headers = [
        (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
        (b"content-length", str(len(body)).encode()),
        *((k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in p.headers.items()),
    ]
    if p.status == 401 and "WWW-Authenticate" not in p.headers:
        headers.append((b"www-authenticate", b"Bearer"))
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": p.status, "headers": headers})
    await send({"type": "http.response.body", "body": body, "more_body": False})


def install_limits(app: FastAPI) -> None:
    """Put the request gate in front of the routes (call it before the metrics middleware is added, so that
    the metrics count the gate's refusals). Raises ``RuntimeError`` for key-less settings on a non-loopback
    address (the app refuses to exist, whatever server would run it)."""
    check_keyless_settings(app.state.settings)
    app.add_middleware(RequestGate, settings=app.state.settings)


async def read_multipart(request: Request, max_parts: int, max_part_bytes: int) -> dict[str, list[bytes]]:
    """A multipart body's parts by name, in order.

    The whole body is bounded by the gate (``max_body_bytes``, counted while read); here at most ``max_parts``
    parts, text fields of at most ``max_part_bytes`` (in memory), file parts spooled to disk by the parser and
    refused (413) when larger than ``max_part_bytes`` before they are read into memory.
    """
    try:
        form = await request.form(max_files=max_parts, max_fields=max_parts + 8, max_part_size=max_part_bytes)
    except Problem:
        raise
    except Exception as exc:  # malformed multipart (python-multipart / starlette errors)
        raise Problem("malformed-body", f"cannot parse the multipart body: {type(exc).__name__}") from None
    out: dict[str, list[bytes]] = {}
    try:
        for name, value in form.multi_items():
            if isinstance(value, UploadFile):
                if value.size is not None and value.size > max_part_bytes:
                    raise Problem(
                        "payload-too-large",
                        f"part {name!r} is {value.size} bytes; the limit is {max_part_bytes}",
                        errors=[{"loc": ["body", name], "msg": f"at most {max_part_bytes} bytes"}],
                    )
                data = await value.read()
            else:
                data = value.encode()
            out.setdefault(name, []).append(data)
    finally:
        await form.close()
    return out
