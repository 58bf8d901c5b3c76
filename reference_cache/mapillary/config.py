"""The importer's operator configuration (:class:`MapillaryConfig`: the Graph API base, the hosts it may reach,
limits, retries) and the outbound rules every request is checked against (:func:`url_refusal`), with the errors
they raise. See :mod:`reference_cache.mapillary` for the rules in words."""

from __future__ import annotations

import ipaddress
import json
import os
import re
from typing import Any, Literal
from urllib.parse import urlsplit

from pydantic import Field, SecretStr, model_validator

from service.localization.config import StageConfig

from ..errors import ReferenceCacheError

TOKEN_ENV = "MARLOC_MAPILLARY_TOKEN"
BASE_URL_ENV = "MARLOC_MAPILLARY_API_BASE"
IMAGE_HOSTS_ENV = "MARLOC_MAPILLARY_IMAGE_HOSTS"
ALLOW_HTTP_LOOPBACK_ENV = "MARLOC_MAPILLARY_ALLOW_HTTP_LOOPBACK"
DEFAULT_IMAGE_HOSTS = ("*.fbcdn.net",)
REDIRECTS = (301, 302, 303, 307, 308)
MAPILLARY_LICENSE = "CC-BY-SA-4.0"
MAX_LIMIT = 2000
THUMB_FIELDS = ("thumb_256_url", "thumb_1024_url", "thumb_2048_url", "thumb_original_url")
BASE_FIELDS = (
    "id",
    "geometry",
    "camera_type",
    "camera_parameters",
    "captured_at",
    "computed_geometry",
    "computed_altitude",
    "computed_rotation",
    "computed_compass_angle",
    "width",
    "height",
    "creator",
    "sequence",
    "quality_score",
)


class MapillaryError(ReferenceCacheError):
    """The Graph API could not be used (configuration, HTTP failure after retries, unusable response)."""

    code = "mapillary_error"


class OutboundRefused(MapillaryError):
    """A URL outside the allowed hosts or schemes, a response over its size cap or its time limit: not retried."""

    code = "outbound_refused"


_CONTROL = re.compile(r"[\x00-\x1f\x7f]+")


def safe_reason(text: str, limit: int = 200) -> str:
    """``text`` without control characters, whitespace collapsed, at most ``limit`` characters."""
    out = " ".join(_CONTROL.sub(" ", str(text)).split())
    return out if len(out) <= limit else out[: limit - 1] + "…"


def short_repr(v: Any, limit: int = 40) -> str:
    """A remote value, quoted for a reason text: its repr, at most ``limit`` characters."""
    return safe_reason(repr(v), limit)


def _env_hosts() -> list[str]:
    raw = os.environ.get(IMAGE_HOSTS_ENV, "")
    hosts = [h.strip().lower() for h in raw.split(",") if h.strip()]
    return hosts or list(DEFAULT_IMAGE_HOSTS)


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes")


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost`` (the one test of it: the service's bind rule uses it too)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _host_port(url: str) -> tuple[str, str, int]:
    """(scheme, host, port) of ``url``; raises ValueError for a URL without host or with credentials."""
    u = urlsplit(url)
    if not u.hostname or u.username is not None or u.password is not None:
        raise ValueError("a URL without host or with credentials")
    port = u.port or (443 if u.scheme == "https" else 80)
    return u.scheme.lower(), u.hostname.lower(), port


def _matches(host: str, port: int, scheme: str, pattern: str) -> bool:
    """``host:port`` matches ``pattern`` (``host``, ``host:port`` or ``*.suffix[:port]``; no port = the scheme's
    default port)."""
    pat = pattern.strip().lower()
    want = 443 if scheme == "https" else 80
    m = re.fullmatch(r"([^:]+):(\d+)", pat)
    if m:
        pat, want = m.group(1), int(m.group(2))
    if port != want:
        return False
    if pat.startswith("*."):
        return host.endswith(pat[1:]) and len(host) > len(pat) - 1
    return host == pat


def url_refusal(url: str, hosts: list[str], allow_http_loopback: bool, check_host: bool = True) -> str | None:
    """Why the importer may not fetch ``url`` (None when it may): https only (http only to a loopback host when
    ``allow_http_loopback``), no credentials in the URL, the host:port in ``hosts``."""
    try:
        scheme, host, port = _host_port(url)
    except ValueError as exc:
        return str(exc)
    if scheme not in ("https", "http"):
        return f"scheme {short_repr(scheme, 10)} is not https"
    if scheme == "http" and not (allow_http_loopback and is_loopback(host)):
        return "plain http is refused (https only; http only to a loopback host when allowed)"
    if check_host and not any(_matches(host, port, scheme, p) for p in hosts):
        return f"host {safe_reason(host, 60)}:{port} is not in the allowed hosts"
    return None


class MapillaryConfig(StageConfig):
    """Importer settings (unknown keys are errors).

    Attributes:
        base_url: Graph API root, operator configuration (env ``MARLOC_MAPILLARY_API_BASE``; default
            ``https://graph.mapillary.com``).
        token: client token; None -> env ``MARLOC_MAPILLARY_TOKEN``.
        thumbnail: which thumbnail field to download.
        limit: results per search request (the API allows at most 2000); a box returning ``limit`` results
            is split in four.
        max_split_depth: deepest box splitting (a box still saturated there is imported as is, warned).
        max_box_area_deg2: larger boxes are split before they are searched (the Graph API refuses bbox
            searches over 0.01 square degrees).
        max_retries: retries per request on 429 / 5xx / connection errors.
        backoff_initial_s, backoff_max_s: exponential backoff bounds (with jitter); ``Retry-After`` wins.
        timeout_s: per-request timeout.
        max_compass_diff_deg: refuse images whose pose heading disagrees more with computed_compass_angle
            (None: no check).
        refresh: re-import images already cached (default: skip them, which makes restarts resume).
        max_images: stop after this many imported images (None: no limit).
        api_hosts: hosts besides ``base_url``'s that API calls (redirects, ``paging.next``) may reach.
        image_hosts: hosts thumbnails may be downloaded from (env ``MARLOC_MAPILLARY_IMAGE_HOSTS``,
            comma-separated; default Mapillary's CDN ``*.fbcdn.net``).
        allow_http_loopback: allow plain http to loopback hosts (a local fake Graph API in tests; env
            ``MARLOC_MAPILLARY_ALLOW_HTTP_LOOPBACK=1``); everything else is https only.
        max_response_bytes: cap of one JSON response body.
        total_timeout_s: one request's whole time (connect, redirects, headers, body), checked between reads.
        max_redirects: redirects followed per request (each one within the allowed hosts).
    """

    base_url: str = Field(default_factory=lambda: os.environ.get(BASE_URL_ENV, "https://graph.mapillary.com"))
    token: SecretStr | None = None
    thumbnail: Literal["thumb_256_url", "thumb_1024_url", "thumb_2048_url", "thumb_original_url"] = (
        "thumb_1024_url"
    )
    limit: int = Field(MAX_LIMIT, ge=1, le=MAX_LIMIT)
    max_split_depth: int = Field(10, ge=0, le=20)
    max_box_area_deg2: float = Field(0.01, gt=0)
    max_retries: int = Field(6, ge=0, le=20)
    backoff_initial_s: float = Field(1.0, ge=0)
    backoff_max_s: float = Field(60.0, ge=0)
    timeout_s: float = Field(30.0, gt=0)
    max_compass_diff_deg: float | None = Field(30.0, gt=0, le=180)
    refresh: bool = False
    max_images: int | None = Field(None, ge=1)
    api_hosts: list[str] = Field(default_factory=list, max_length=50)
    image_hosts: list[str] = Field(default_factory=_env_hosts, max_length=50)
    allow_http_loopback: bool = Field(default_factory=lambda: _env_flag(ALLOW_HTTP_LOOPBACK_ENV))
    max_response_bytes: int = Field(32 * 2**20, ge=1024)
    total_timeout_s: float = Field(120.0, gt=0)
    max_redirects: int = Field(5, ge=0, le=20)

    @model_validator(mode="after")
    def _check_base(self) -> MapillaryConfig:
        reason = url_refusal(self.base_url, [], self.allow_http_loopback, check_host=False)
        if reason:
            raise ValueError(f"base_url: {reason} (set {BASE_URL_ENV})")
        return self

    def api_host_list(self) -> list[str]:
        """Where API calls may go: ``base_url``'s host:port and ``api_hosts``."""
        _, host, port = _host_port(self.base_url)
        return [f"{host}:{port}", *self.api_hosts]

    def resolved_token(self) -> str:
        tok = self.token.get_secret_value() if self.token is not None else os.environ.get(TOKEN_ENV, "")
        if not tok:
            raise MapillaryError(f"no Mapillary token: set {TOKEN_ENV} or pass a token in the configuration")
        return tok


class EntityError(Exception):
    def __init__(self, code: str, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class ThumbnailExpired(Exception):
    pass


class TooLarge(Exception):
    pass


def graph_code(body: bytes) -> str:
    """`` (Graph API error code N)`` when the body is a Graph API error with a numeric code, else ''."""
    try:
        err = json.loads(body[:4096]).get("error")
        code = err.get("code") if isinstance(err, dict) else None
    except (ValueError, AttributeError, RecursionError):
        return ""
    return f" (Graph API error code {code})" if isinstance(code, int) and not isinstance(code, bool) else ""
