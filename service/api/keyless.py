"""Key-less development mode, enforced by the app itself (whatever server runs it, ``marloc serve`` or
``uvicorn --factory``).

With no API key configured every request is admitted as admin, so the app only serves loopback:

- :func:`check_keyless_settings` makes :func:`~service.api.app.create_app` refuse settings that bind a
  non-loopback address without keys;
- :func:`keyless_refusal` refuses, per request, a connection whose peer or local address is not loopback (a
  server started with ``--host 0.0.0.0`` and reached from the network), a ``Host`` header that is not a loopback
  name (DNS rebinding: a web page's own name resolving to 127.0.0.1; browsers always send ``Host``, so a
  request without one, e.g. a load balancer's HTTP/1.0 health check, is not refused for it), and an admin
  request whose ``Origin`` names another host:port than its ``Host`` (a web page posting to 127.0.0.1). The
  service's own pages (``/docs``, ``/console``) are same-origin and unaffected;
- any request that shows it came through a proxy (``Forwarded``, ``X-Forwarded-*``, ``X-Real-IP``, ``Via``):
  behind a same-host proxy every connection is loopback, so the peer address proves nothing; a proxy in front
  of the service means a network, and a network needs keys;
- a state-changing request (any method but GET / HEAD / OPTIONS: ``POST /v1/localize`` too, not only the
  admin routes) whose ``Origin`` names another origin, or whose ``Sec-Fetch-Site`` says ``cross-site``: a web
  page in the user's browser posting to 127.0.0.1.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import urlsplit

from .problems import Problem
from .settings import Settings, check_bind_allowed, is_loopback

__all__ = ["check_keyless_settings", "keyless_refusal"]

_DEFAULT_PORT = {"http": 80, "https": 443}
_PROXY_HEADERS = (b"forwarded", b"via", b"x-real-ip")
_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def check_keyless_settings(settings: Settings) -> None:
    """Raise ``RuntimeError`` when ``settings`` serve without keys on a non-loopback address."""
    why = check_bind_allowed(settings)
    if why:
        raise RuntimeError(why)


def _split_host(value: str, default_port: int) -> tuple[str, int] | None:
    """``host[:port]`` (IPv6 in brackets) -> (lower-case host without brackets, port); None when malformed."""
    try:
        parts = urlsplit("//" + value)
        host, port = parts.hostname, parts.port
    except ValueError:
        return None
    if not host:
        return None
    return host.lower(), port if port is not None else default_port


def header(scope: dict[str, Any], name: bytes) -> str | None:
    """The first value of header ``name`` (lower-case bytes) of an ASGI scope, or None."""
    for k, v in scope.get("headers", []):
        if k == name:
            return v.decode("latin-1")
    return None


def keyless_refusal(scope: dict[str, Any], needs_admin: bool) -> Problem | None:
    """Why this request may not be served in key-less mode (a 403 problem), or None.

    Args:
        scope: the ASGI HTTP scope (``client``/``server`` addresses, headers).
        needs_admin: the route needs an admin key when keys are configured (its ``Origin`` is checked whatever
            the method).
    """
    for what in ("client", "server"):
        addr = scope.get(what)
        if addr and addr[0] and not str(addr[0]).startswith("/") and not is_loopback(str(addr[0])):
            return Problem(
                "untrusted-origin",
                f"key-less development mode serves loopback connections only (this connection's {what} address "
                "is not loopback); configure MARLOC_ADMIN_API_KEYS / MARLOC_CLIENT_API_KEYS to serve a network",
            )
    names = {k for k, _ in scope.get("headers", [])}
    proxied = sorted(k.decode("latin-1") for k in names if k in _PROXY_HEADERS or k.startswith(b"x-forwarded-"))
    if proxied:
        return Problem(
            "untrusted-origin",
            f"key-less development mode refuses requests that came through a proxy (header {proxied[0]}): behind "
            "a proxy every connection looks loopback; configure MARLOC_ADMIN_API_KEYS / MARLOC_CLIENT_API_KEYS",
        )
    scheme = scope.get("scheme", "http")
    host_header = header(scope, b"host")
    host = _split_host(host_header, _DEFAULT_PORT.get(scheme, 80)) if host_header else None
    # No Host at all (HTTP/1.0, e.g. a load balancer's health check) is no browser, so no DNS rebinding.
    if host_header is not None and (host is None or not is_loopback(host[0])):
        return Problem(
            "untrusted-origin",
            "key-less development mode answers only requests addressed to a loopback name (Host: 127.0.0.1, "
            "localhost or [::1])",
        )
    origin = header(scope, b"origin")
    changes_state = needs_admin or scope.get("method", "GET") not in _SAFE_METHODS
    if changes_state and (header(scope, b"sec-fetch-site") or "").lower() == "cross-site":
        return Problem(
            "untrusted-origin",
            "key-less development mode refuses state-changing requests from another site (Sec-Fetch-Site: "
            "cross-site)",
        )
    if changes_state and origin is not None and host is not None:
        o = urlsplit(origin) if origin != "null" else None
        same = False
        if o is not None and o.scheme == scheme and o.scheme in _DEFAULT_PORT:
            oh = _split_host(o.netloc, _DEFAULT_PORT[o.scheme])
            same = oh == host
        if not same:
            return Problem(
                "untrusted-origin",
                "key-less development mode refuses admin and state-changing requests from another origin than the "
                "service's own (the Origin header names another scheme or host:port than the request)",
            )
    return None
