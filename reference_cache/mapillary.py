"""Mapillary Graph API v4 import: search by bounding box, fetch thumbnails, geo-register, store.

Pose (OpenSfM convention, as mapillary-js uses it): ``R = Rodrigues(computed_rotation)`` maps
**ENU -> camera** (OpenCV camera axes); the camera centre is at ``computed_geometry`` ([lon, lat]) and
``computed_altitude``. We take ENU at the camera's own position (Mapillary's reference point is nearby; the
difference is ~distance / R_earth, < 0.01° per km). Self-check: the viewing direction ``Rᵀ [0, 0, 1]`` must
have a heading within ``max_compass_diff_deg`` of ``computed_compass_angle``. Heights are stored with
``height_datum = "unknown"`` (Mapillary does not document the datum of ``computed_altitude``).

Stated pose uncertainty (what the stored reference states, :func:`pose_sigma`), from the pose fields the entity
has: its *computed* pose (``computed_geometry`` / ``computed_altitude`` / ``computed_rotation``, registered by
Mapillary's SfM against the other images of the area) -> 0.5 m per ENU axis and 1 degree per axis (the accuracy of
street imagery registered by its provider's SfM, the ``noisy-sfm`` figure of the shared data); a computed position
that *is* the original GPS ``geometry`` (equal to 1e-9 degrees: the SfM did not move it) -> the original GPS +
compass accuracy, 3 m east/north, 5 m up, and 3 / 3 / 5 degrees about east / north / up (tilt from gravity, heading
from a compass: phone-grade). Images without a computed pose are refused (as before); the capture id is the
entity's ``sequence`` (one device, one walk or drive: correlated errors).

Intrinsics: perspective ``camera_parameters = [f, k1, k2]``, f normalised by max(width, height): COLMAP RADIAL
with f_px = f * max(W, H) of the **downloaded thumbnail** and the principal point at its centre
(cx = W/2 - 0.5 with the top-left pixel centre at 0). Fisheye and spherical images are refused with a reason.

Outbound requests (the importer fetches from the internet on an admin's behalf, so where it may connect is
operator configuration, never a request's): ``base_url`` (env ``MARLOC_MAPILLARY_API_BASE``) must be https,
except a loopback base when ``allow_http_loopback`` (env ``MARLOC_MAPILLARY_ALLOW_HTTP_LOOPBACK=1``, how tests
run a local fake Graph API); API calls go only to the base's host (plus ``api_hosts``) and image downloads
only to ``image_hosts`` (default Mapillary's CDN, ``*.fbcdn.net``; entries ``host``, ``host:port`` or
``*.suffix``, a bare host meaning the scheme's default port); redirects and ``paging.next`` are followed only
within those lists (redirects by hand, at most ``max_redirects``); the token goes to API hosts only; every
response is read with a size cap (``max_response_bytes`` for JSON, the image limit for thumbnails) and a total
time limit (``total_timeout_s``, checked between reads, each read waiting at most ``timeout_s``); proxies from
the environment are not used. Failure reasons in reports are short and sanitized (:func:`safe_reason`): an
HTTP status and the Graph API's numeric error code, never a remote server's text.

Robustness: explicit field list, token from config or ``MARLOC_MAPILLARY_TOKEN`` (sent as
``Authorization: OAuth <token>``, never to thumbnail hosts), pagination (``paging.next``), boxes whose result
hits the limit are split in four, retries with exponential backoff (honouring ``Retry-After``) on 429, 5xx
and connection errors, thumbnails fetched right after their entity arrives and re-requested when a signed URL
has expired, restarts skip what is cached. Usable as a background job: ``MapillaryImporter.run`` takes a
progress callback and a cancel event.

Imagery is CC BY-SA 4.0: every record carries ``attribution = {creator, license, url}``.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import os
import random
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal
from urllib.parse import urljoin, urlsplit

import numpy as np
import requests
from pydantic import Field, SecretStr, model_validator

from service import geodesy
from service.localization.camera import Camera
from service.localization.config import StageConfig
from service.localization.geometry import matrix_to_quat_wxyz, rotvec_to_matrix

from .errors import ReferenceCacheError, ReferenceValidationError
from .images import ImageLimits, decode_image, inspect_image
from .ingest import BackendLike, _features_for, resolve_backends
from .records import validate_position
from .store import NewReference, ReferenceStore

log = logging.getLogger("marloc.reference_cache.mapillary")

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


def _short(v: Any, limit: int = 40) -> str:
    """A remote value, quoted for a reason text: its repr, at most ``limit`` characters."""
    return safe_reason(repr(v), limit)


def _env_hosts() -> list[str]:
    raw = os.environ.get(IMAGE_HOSTS_ENV, "")
    hosts = [h.strip().lower() for h in raw.split(",") if h.strip()]
    return hosts or list(DEFAULT_IMAGE_HOSTS)


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes")


def _is_loopback(host: str) -> bool:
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
        return f"scheme {_short(scheme, 10)} is not https"
    if scheme == "http" and not (allow_http_loopback and _is_loopback(host)):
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


@dataclass(frozen=True)
class BBox:
    """A lon/lat box in Mapillary's order (degrees): ``min_lon, min_lat, max_lon, max_lat``."""

    min_lon: float
    min_lat: float
    max_lon: float
    max_lat: float

    def __post_init__(self) -> None:
        validate_position(self.min_lat, self.min_lon, 0.0, "bbox.min")
        validate_position(self.max_lat, self.max_lon, 0.0, "bbox.max")
        if self.min_lon >= self.max_lon or self.min_lat >= self.max_lat:
            raise ReferenceValidationError(
                "bbox", f"empty box {self.param()} (need min < max; no antimeridian)"
            )

    @staticmethod
    def parse(text: str) -> BBox:
        """``"minLon,minLat,maxLon,maxLat"``."""
        parts = str(text).split(",")
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise ReferenceValidationError(
                "bbox", f"expected minLon,minLat,maxLon,maxLat, got {text!r}"
            ) from exc
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            raise ReferenceValidationError(
                "bbox", f"expected four finite numbers minLon,minLat,maxLon,maxLat: {text!r}"
            )
        return BBox(*vals)

    @property
    def area_deg2(self) -> float:
        return (self.max_lon - self.min_lon) * (self.max_lat - self.min_lat)

    def param(self) -> str:
        return f"{self.min_lon!r},{self.min_lat!r},{self.max_lon!r},{self.max_lat!r}"

    def split(self) -> list[BBox]:
        mx, my = (self.min_lon + self.max_lon) / 2, (self.min_lat + self.max_lat) / 2
        return [
            BBox(self.min_lon, self.min_lat, mx, my),
            BBox(mx, self.min_lat, self.max_lon, my),
            BBox(self.min_lon, my, mx, self.max_lat),
            BBox(mx, my, self.max_lon, self.max_lat),
        ]


@dataclass
class ImportReport:
    """Progress and outcome of an import (``to_dict`` is what the progress callback receives).

    Attributes:
        done: images stored by this run. skipped: already cached. failed: refused or not downloadable.
        failures: up to 1000 ``{"id", "code", "reason"}``; ``failure_counts``: count per code.
        boxes_searched / boxes_split / boxes_failed: search bookkeeping; requests / retries: HTTP calls.
    """

    done: int = 0
    skipped: int = 0
    failed: int = 0
    failures: list[dict[str, str]] = field(default_factory=list)
    failure_counts: Counter = field(default_factory=Counter)
    boxes_searched: int = 0
    boxes_split: int = 0
    boxes_failed: list[dict[str, str]] = field(default_factory=list)
    requests: int = 0
    retries: int = 0
    warnings: list[str] = field(default_factory=list)
    cancelled: bool = False
    finished: bool = False
    started_at: float = field(default_factory=time.time)
    elapsed_s: float = 0.0
    imported_ids: list[str] = field(default_factory=list)

    def fail(self, image_id: str, code: str, reason: str) -> None:
        self.failed += 1
        self.failure_counts[code] += 1
        if len(self.failures) < 1000:
            self.failures.append({"id": safe_reason(image_id, 40), "code": code, "reason": safe_reason(reason)})
        log.info(
            "mapillary image refused", extra={"event": "mapillary.fail", "image_id": image_id, "code": code}
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "done": self.done,
            "skipped": self.skipped,
            "failed": self.failed,
            "failure_counts": dict(self.failure_counts),
            "failures": list(self.failures),
            "boxes_searched": self.boxes_searched,
            "boxes_split": self.boxes_split,
            "boxes_failed": list(self.boxes_failed),
            "requests": self.requests,
            "retries": self.retries,
            "warnings": list(self.warnings),
            "cancelled": self.cancelled,
            "finished": self.finished,
            "elapsed_s": round(self.elapsed_s, 3),
        }


class _EntityError(Exception):
    def __init__(self, code: str, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class _Expired(Exception):
    pass


class _TooLarge(Exception):
    pass


def _graph_code(body: bytes) -> str:
    """`` (Graph API error code N)`` when the body is a Graph API error with a numeric code, else ''."""
    try:
        err = json.loads(body[:4096]).get("error")
        code = err.get("code") if isinstance(err, dict) else None
    except (ValueError, AttributeError, RecursionError):
        return ""
    return f" (Graph API error code {code})" if isinstance(code, int) and not isinstance(code, bool) else ""


@dataclass(frozen=True)
class MapillaryPose:
    """Parsed pose and intrinsics of an image entity (camera in units of the original image)."""

    lat: float
    lon: float
    alt: float
    q_enu_from_cam: tuple[float, float, float, float]
    f_norm: float
    k1: float
    k2: float
    compass_diff_deg: float | None
    heading_deg: float


def _num(entity: dict, key: str, required: bool = True) -> float | None:
    v = entity.get(key)
    if v is None:
        if required:
            raise _EntityError("missing_field", f"missing {key}")
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _EntityError("malformed_field", f"{key} is not a number: {_short(v)}")
    if not math.isfinite(float(v)):
        raise _EntityError("malformed_field", f"{key} is not finite: {_short(v)}")
    return float(v)


def parse_entity_pose(entity: dict[str, Any], max_compass_diff_deg: float | None = 30.0) -> MapillaryPose:
    """Pose + intrinsics of a Graph API image entity; raises ``_EntityError(code, reason)`` when unusable."""
    ctype = entity.get("camera_type", "perspective")
    if ctype is None:
        ctype = "perspective"
    if not isinstance(ctype, str):
        raise _EntityError("malformed_field", f"camera_type is not a string: {_short(ctype)}")
    if ctype.lower() != "perspective":
        raise _EntityError(
            "unsupported_camera", f"camera_type {_short(ctype)}: only perspective images are supported"
        )
    geom = entity.get("computed_geometry")
    if geom is None:
        raise _EntityError(
            "missing_field", "missing computed_geometry (image not reconstructed by Mapillary)"
        )
    coords = geom.get("coordinates") if isinstance(geom, dict) else None
    if (
        not isinstance(geom, dict)
        or geom.get("type") != "Point"
        or not isinstance(coords, list)
        or len(coords) < 2
        or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in coords[:2])
    ):
        raise _EntityError("malformed_field", f"computed_geometry is not a GeoJSON Point: {_short(geom)}")
    lon, lat = float(coords[0]), float(coords[1])
    alt = _num(entity, "computed_altitude")
    try:
        lat, lon, alt = validate_position(lat, lon, alt, "computed_geometry")
    except ReferenceValidationError as exc:
        raise _EntityError("malformed_field", exc.message + f" ({exc.field})") from exc
    rot = entity.get("computed_rotation")
    if rot is None:
        raise _EntityError("missing_field", "missing computed_rotation")
    if (
        not isinstance(rot, list)
        or len(rot) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in rot)
    ):
        raise _EntityError("malformed_field", f"computed_rotation is not 3 finite numbers: {_short(rot)}")
    R_cam_from_enu = rotvec_to_matrix(np.array(rot, dtype=np.float64))
    R_enu_from_cam = R_cam_from_enu.T
    heading = geodesy.heading_deg(R_enu_from_cam)
    compass = _num(entity, "computed_compass_angle", required=False)
    diff = None if compass is None else geodesy.angle_diff_deg(heading, compass)
    if diff is not None and max_compass_diff_deg is not None and diff > max_compass_diff_deg:
        raise _EntityError(
            "compass_mismatch",
            f"pose heading {heading:.1f}° differs from computed_compass_angle {compass:.1f}° by {diff:.1f}°",
        )
    params = entity.get("camera_parameters")
    if (
        not isinstance(params, list)
        or len(params) not in (1, 3)
        or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in params
        )
    ):
        raise _EntityError("malformed_field", f"camera_parameters is not [f, k1, k2]: {_short(params)}")
    f, k1, k2 = (list(map(float, params)) + [0.0, 0.0])[:3]
    if not 0.05 < f < 20.0:
        raise _EntityError("malformed_field", f"normalised focal length {_short(f)} is not plausible (0.05..20)")
    q = matrix_to_quat_wxyz(R_enu_from_cam)
    return MapillaryPose(lat, lon, alt, tuple(float(v) for v in q), f, k1, k2, diff, heading)  # type: ignore[arg-type]


COMPUTED_POSITION_SIGMA_M = (0.5, 0.5, 0.5)  # east, north, up
COMPUTED_ORIENTATION_SIGMA_DEG = (1.0, 1.0, 1.0)  # rotation vector about east, north, up
GPS_POSITION_SIGMA_M = (3.0, 3.0, 5.0)
GPS_ORIENTATION_SIGMA_DEG = (3.0, 3.0, 5.0)
_SAME_POSITION_DEG = 1e-9


def pose_sigma(entity: dict[str, Any]) -> tuple[tuple[float, ...], tuple[float, ...], str]:
    """(position (3,) m, orientation (3,) degrees, basis) the stored reference states: ``basis`` is ``computed``
    (the SfM-registered pose) or ``original_gps`` (a computed position identical to the original GPS
    ``geometry``: not moved by any registration). See the module docstring for the numbers."""
    c = (entity.get("computed_geometry") or {}).get("coordinates") if isinstance(entity, dict) else None
    g = entity.get("geometry") if isinstance(entity, dict) else None
    g = g.get("coordinates") if isinstance(g, dict) else None
    try:
        same = (
            isinstance(c, list)
            and isinstance(g, list)
            and len(c) >= 2
            and len(g) >= 2
            and all(abs(float(a) - float(b)) <= _SAME_POSITION_DEG for a, b in zip(c[:2], g[:2], strict=False))
        )
    except (TypeError, ValueError):
        same = False
    if same:
        return GPS_POSITION_SIGMA_M, GPS_ORIENTATION_SIGMA_DEG, "original_gps"
    return COMPUTED_POSITION_SIGMA_M, COMPUTED_ORIENTATION_SIGMA_DEG, "computed"


def camera_for_thumbnail(pose: MapillaryPose, width: int, height: int) -> Camera:
    """RADIAL camera of a ``width`` x ``height`` thumbnail: f_px = f * max(W, H), principal point centred."""
    s = float(max(width, height))
    return Camera(
        "RADIAL", width, height, (pose.f_norm * s, width / 2.0 - 0.5, height / 2.0 - 0.5, pose.k1, pose.k2)
    )


class MapillaryImporter:
    """Imports Mapillary images of a bounding box into a :class:`ReferenceStore`.

    Args:
        store: where to put them.
        config: :class:`MapillaryConfig` (or a dict of overrides).
        backends: feature backends to extract at ingest (default ``["sift"]``).
        limits: image limits for thumbnails.
        session: a ``requests.Session`` to reuse (one is created otherwise, ignoring proxy settings of the
            environment).
        sleep: the sleep function (tests may shorten backoff through the config instead).
        cancel: set to stop: backoff waits and body reads end early; :meth:`run` stops before the next image.
    """

    def __init__(
        self,
        store: ReferenceStore,
        config: MapillaryConfig | dict[str, Any] | None = None,
        backends: Iterable[BackendLike] | None = None,
        limits: ImageLimits | None = None,
        session: requests.Session | None = None,
        sleep: Callable[[float], None] = time.sleep,
        cancel: threading.Event | None = None,
    ) -> None:
        self.store = store
        if isinstance(config, dict) or config is None:
            config = MapillaryConfig().merged(config or {})  # type: ignore[assignment]
        self.config: MapillaryConfig = config  # type: ignore[assignment]
        self.backends = resolve_backends(backends)
        self.limits = limits or ImageLimits()
        if session is None:
            session = requests.Session()
            session.trust_env = False  # no proxy from the environment sees the token
        self.session = session
        self._sleep = sleep
        self._cancel = cancel or threading.Event()
        self._token = self.config.resolved_token()
        self._api_hosts = self.config.api_host_list()
        self._image_hosts = list(self.config.image_hosts)
        self.fields = ",".join((*BASE_FIELDS, self.config.thumbnail))
        self.report = ImportReport()

    # ------------------------------------------------------------------------------------------ HTTP

    def _request(self, url: str, params: dict[str, Any] | None, *, auth: bool, what: str) -> Any:
        """GET ``url`` (streamed) with retries on 429 / 5xx / connection errors; redirects followed by hand,
        each hop checked against the allowed hosts (API hosts when ``auth``, image hosts otherwise). The token
        is sent to API hosts only. Returns the response (the caller reads it with :meth:`_read_body`) and its
        deadline."""
        cfg = self.config
        hosts = self._api_hosts if auth else self._image_hosts
        attempt = 0
        while True:
            self.report.requests += 1
            deadline = time.monotonic() + cfg.total_timeout_s
            try:
                resp = self._follow(url, params, hosts, auth, deadline, what)
            except (requests.ConnectionError, requests.Timeout) as exc:
                err: str = type(exc).__name__
                resp = None
            else:
                if resp.status_code == 429 or resp.status_code >= 500:
                    err = f"HTTP {resp.status_code}"
                else:
                    return resp, deadline
            if attempt >= cfg.max_retries:
                raise MapillaryError(f"{what} failed after {attempt + 1} attempts: {err}")
            delay = min(cfg.backoff_max_s, cfg.backoff_initial_s * (2**attempt)) * random.uniform(0.5, 1.5)
            if resp is not None and resp.headers.get("Retry-After"):
                try:
                    delay = min(cfg.backoff_max_s, max(0.0, float(resp.headers["Retry-After"])))
                except ValueError:
                    pass
            if resp is not None:
                resp.close()
            self.report.retries += 1
            log.info("retrying", extra={"event": "mapillary.retry", "what": what, "error": err, "delay_s": delay})
            self._wait(delay)
            attempt += 1

    def _follow(
        self, url: str, params: dict[str, Any] | None, hosts: list[str], auth: bool, deadline: float, what: str
    ) -> Any:
        cfg = self.config
        for _ in range(cfg.max_redirects + 1):
            if self._cancel.is_set():
                raise OutboundRefused(f"{what}: cancelled")
            reason = url_refusal(url, hosts, cfg.allow_http_loopback)
            if reason:
                raise OutboundRefused(f"{what}: {reason}")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise OutboundRefused(f"{what}: took longer than {cfg.total_timeout_s:g} s")
            headers = {"Authorization": f"OAuth {self._token}"} if auth else {}
            timeout = min(cfg.timeout_s, remaining)
            resp = self.session.get(
                url, params=params, headers=headers, timeout=(timeout, timeout), stream=True, allow_redirects=False
            )
            if resp.status_code not in REDIRECTS:
                return resp
            loc = resp.headers.get("Location", "")
            resp.close()
            if not loc:
                raise OutboundRefused(f"{what}: HTTP {resp.status_code} without Location")
            url, params = urljoin(resp.url, loc), None
        raise OutboundRefused(f"{what}: more than {cfg.max_redirects} redirects")

    def _read_body(self, resp: Any, cap: int, deadline: float, what: str, too_large: type[Exception]) -> bytes:
        """The body, at most ``cap`` bytes (else ``too_large``), by the deadline (else OutboundRefused)."""
        try:
            n = int(resp.headers.get("Content-Length", "0") or 0)
        except ValueError:
            n = 0
        if n > cap:
            raise too_large(f"{what}: response larger than {cap} bytes")
        chunks, total = [], 0
        while True:
            if time.monotonic() > deadline:
                raise OutboundRefused(f"{what}: took longer than {self.config.total_timeout_s:g} s")
            if self._cancel.is_set():
                raise OutboundRefused(f"{what}: cancelled")
            chunk = resp.raw.read1(1 << 16, decode_content=True)
            if not chunk:
                return b"".join(chunks)
            total += len(chunk)
            if total > cap:
                raise too_large(f"{what}: response larger than {cap} bytes")
            chunks.append(chunk)

    def _wait(self, delay: float) -> None:
        if self._sleep is not time.sleep:
            self._sleep(delay)
        elif self._cancel.wait(delay):
            raise OutboundRefused("cancelled")

    def _get_json(self, url: str, params: dict[str, Any] | None, what: str = "search") -> dict[str, Any]:
        resp, deadline = self._request(url, params, auth=True, what=what)
        try:
            body = self._read_body(resp, self.config.max_response_bytes, deadline, what, OutboundRefused)
        except requests.RequestException as exc:
            raise MapillaryError(f"{what}: {type(exc).__name__} while reading the response") from exc
        finally:
            resp.close()
        if resp.status_code != 200:
            raise MapillaryError(f"{what}: HTTP {resp.status_code}{_graph_code(body)}")
        try:
            data = json.loads(body)
        except (ValueError, RecursionError) as exc:
            raise MapillaryError(f"{what}: response is not JSON") from exc
        if not isinstance(data, dict):
            raise MapillaryError(f"{what}: response is not a JSON object")
        return data

    def _download(self, url: str) -> bytes:
        try:
            resp, deadline = self._request(url, None, auth=False, what="thumbnail")
        except OutboundRefused as exc:
            raise _EntityError("download_refused", str(exc)) from exc
        try:
            if resp.status_code in (401, 403, 404, 410):
                raise _Expired(f"HTTP {resp.status_code}")
            if resp.status_code != 200:
                raise _EntityError("download_failed", f"thumbnail HTTP {resp.status_code}")
            return self._read_body(resp, self.limits.max_bytes, deadline, "thumbnail", _TooLarge)
        except _TooLarge as exc:
            raise _EntityError("image_too_large", str(exc)) from exc
        except OutboundRefused as exc:
            raise _EntityError("download_refused", str(exc)) from exc
        except requests.RequestException as exc:
            raise _EntityError("download_failed", f"thumbnail download: {type(exc).__name__}") from exc
        finally:
            resp.close()

    # ------------------------------------------------------------------------------------------ search

    def search(self, bbox: BBox) -> Iterator[dict[str, Any]]:
        """Image entities in ``bbox`` (each once), box by box, splitting boxes that hit the limit."""
        base = self.config.base_url.rstrip("/")
        stack: list[tuple[BBox, int]] = [(bbox, 0)]
        seen: set[str] = set()
        while stack:
            box, depth = stack.pop()
            if box.area_deg2 > self.config.max_box_area_deg2:  # too large to ask for: split first
                stack.extend((b, depth) for b in reversed(box.split()))
                continue
            self.report.boxes_searched += 1
            n = 0
            url: str | None = f"{base}/images"
            params: dict[str, Any] | None = {
                "bbox": box.param(),
                "fields": self.fields,
                "limit": self.config.limit,
            }
            try:
                while url and not self._cancel.is_set():
                    page = self._get_json(url, params)
                    data = page.get("data")
                    if not isinstance(data, list):
                        raise MapillaryError(f"search response for {box.param()} has no 'data' list")
                    for ent in data:
                        n += 1
                        eid = str(ent.get("id")) if isinstance(ent, dict) else None
                        if eid is None:
                            self.report.fail(
                                "?", "malformed_entity", f"entity is not an object with an id: {_short(ent)}"
                            )
                            continue
                        if eid in seen:
                            continue
                        seen.add(eid)
                        yield ent
                    nxt = (
                        (page.get("paging") or {}).get("next")
                        if isinstance(page.get("paging"), dict)
                        else None
                    )
                    url, params = (nxt, None) if isinstance(nxt, str) and nxt else (None, None)
            except MapillaryError as exc:
                self.report.boxes_failed.append({"bbox": box.param(), "error": safe_reason(str(exc))})
                log.warning("box failed", extra={"event": "mapillary.box_failed", "bbox": box.param()})
                continue
            if n >= self.config.limit:
                if depth < self.config.max_split_depth:
                    self.report.boxes_split += 1
                    stack.extend((b, depth + 1) for b in reversed(box.split()))
                else:
                    self.report.warnings.append(f"box {box.param()} still has >= {self.config.limit} images")

    def fetch_entity(self, image_id: str, fields: str | None = None) -> dict[str, Any]:
        """``GET /{image_id}?fields=...`` (fresh thumbnail URLs)."""
        base = self.config.base_url.rstrip("/")
        return self._get_json(f"{base}/{image_id}", {"fields": fields or self.fields}, "entity")

    # ------------------------------------------------------------------------------------------ import

    def import_entity(self, ent: dict[str, Any]) -> str:
        """Import one entity; returns ``"done"``, ``"skipped"`` or ``"failed"`` (and updates the report)."""
        eid = str(ent.get("id"))
        try:
            if not eid.isdigit() or len(eid) > 30:
                raise _EntityError("malformed_entity", f"image id {eid!r} is not a Mapillary id")
            pose = parse_entity_pose(ent, self.config.max_compass_diff_deg)
            url = ent.get(self.config.thumbnail)
            data = None
            for attempt in range(2):
                if not isinstance(url, str) or not url:
                    url = self.fetch_entity(eid, f"id,{self.config.thumbnail}").get(self.config.thumbnail)
                    if not isinstance(url, str):
                        raise _EntityError("no_thumbnail", f"no {self.config.thumbnail}")
                try:
                    data = self._download(url)
                    break
                except _Expired as exc:
                    if attempt == 1:
                        raise _EntityError(
                            "download_failed", f"thumbnail still refused after refresh: {exc}"
                        ) from exc
                    url = None  # signed URL expired: ask the API for a fresh one
            assert data is not None
            info = inspect_image(data, self.limits)
            w0, h0 = ent.get("width"), ent.get("height")
            if isinstance(w0, int) and isinstance(h0, int) and w0 > 0 and h0 > 0:
                if abs(info.width / info.height - w0 / h0) > 0.02 * (w0 / h0):
                    raise _EntityError(
                        "size_mismatch",
                        f"thumbnail {info.width}x{info.height} has not the aspect of {w0}x{h0}",
                    )
            image = decode_image(data, self.limits)
            cam = camera_for_thumbnail(pose, info.width, info.height)
            feats = _features_for(self.store, "mapillary", eid, data, image, self.backends, self.limits)
            creator = ent.get("creator") if isinstance(ent.get("creator"), dict) else {}
            cap = ent.get("captured_at")
            seq = ent.get("sequence")
            seq_id = seq.get("id") if isinstance(seq, dict) else seq
            pos_sigma, rot_sigma, sigma_basis = pose_sigma(ent)
            new = NewReference(
                source="mapillary",
                source_id=eid,
                camera=cam,
                lat=pose.lat,
                lon=pose.lon,
                h=pose.alt,
                q_enu_from_cam=pose.q_enu_from_cam,
                image_bytes=data,
                image_format=info.format,
                height_datum="unknown",
                captured_at_ms=int(cap)
                if isinstance(cap, int | float) and not isinstance(cap, bool)
                else None,
                features=feats,
                attribution={
                    "creator": str(creator.get("username", "unknown Mapillary contributor")),
                    "license": MAPILLARY_LICENSE,
                    "url": f"https://www.mapillary.com/app/?pKey={eid}",
                },
                extra={
                    "mapillary": {
                        "sequence": seq_id,
                        "pose_sigma_basis": sigma_basis,
                        "creator_id": str(creator.get("id")) if creator.get("id") is not None else None,
                        "computed_compass_angle": ent.get("computed_compass_angle"),
                        "compass_diff_deg": pose.compass_diff_deg,
                        "quality_score": ent.get("quality_score"),
                        "original_size": [w0, h0] if isinstance(w0, int) and isinstance(h0, int) else None,
                        "thumbnail": self.config.thumbnail,
                        "camera_parameters": [pose.f_norm, pose.k1, pose.k2],
                    }
                },
                position_sigma_m=pos_sigma,
                orientation_sigma_deg=rot_sigma,
                capture_id=str(seq_id)[:256] if isinstance(seq_id, str | int) and str(seq_id) else None,
            )
            self.store.put(new)
        except _EntityError as exc:
            self.report.fail(eid, exc.code, exc.reason)
            return "failed"
        except ReferenceValidationError as exc:
            self.report.fail(eid, exc.code, str(exc))
            return "failed"
        except MapillaryError as exc:
            self.report.fail(eid, "api_error", str(exc))
            return "failed"
        self.report.done += 1
        self.report.imported_ids.append(eid)
        return "done"

    def run(
        self,
        bbox: BBox | str,
        on_progress: Callable[[dict[str, Any]], None] | None = None,
        cancel: threading.Event | None = None,
    ) -> ImportReport:
        """Import every image of ``bbox``; returns the report (also given to ``on_progress`` after each one).

        Already-cached images are skipped unless ``config.refresh``; a box that keeps failing is listed in
        ``boxes_failed`` and the import goes on (run again to resume).
        """
        box = BBox.parse(bbox) if isinstance(bbox, str) else bbox
        if cancel is not None:
            self._cancel = cancel
        cancel = self._cancel
        self.report = rep = ImportReport()
        t0 = time.monotonic()
        log.info("mapillary import started", extra={"event": "mapillary.start", "bbox": box.param()})
        try:
            for ent in self.search(box):
                if cancel.is_set():
                    rep.cancelled = True
                    break
                eid = str(ent.get("id"))
                if not self.config.refresh and self.store.existing_source_ids("mapillary", [eid]):
                    rep.skipped += 1
                else:
                    self.import_entity(ent)
                rep.elapsed_s = time.monotonic() - t0
                if on_progress:
                    on_progress(rep.to_dict())
                if self.config.max_images is not None and rep.done >= self.config.max_images:
                    break
        finally:
            rep.cancelled = rep.cancelled or cancel.is_set()
            rep.elapsed_s = time.monotonic() - t0
            rep.finished = not rep.cancelled
            log.info("mapillary import finished", extra={"event": "mapillary.end", **rep.to_dict()})
            if on_progress:
                on_progress(rep.to_dict())
        return rep


def import_mapillary(
    store: ReferenceStore,
    bbox: BBox | str,
    config: MapillaryConfig | dict[str, Any] | None = None,
    *,
    backends: Iterable[BackendLike] | None = None,
    on_progress: Callable[[dict[str, Any]], None] | None = None,
    cancel: threading.Event | None = None,
) -> ImportReport:
    """One-call form of :class:`MapillaryImporter` (e.g. for a background job)."""
    return MapillaryImporter(store, config, backends).run(bbox, on_progress, cancel)
