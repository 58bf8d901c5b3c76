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

Modules: :mod:`.config` (operator configuration, outbound rules, errors), :mod:`.client` (the Graph API client:
requests, retries, paging, box splitting), :mod:`.entity` (an entity's pose, sigmas, thumbnail camera),
:mod:`.report` (box and report), :mod:`.importer` (:class:`MapillaryImporter`: one entity after another into a
store). Callers import from this package.
"""

from __future__ import annotations

from .config import MapillaryConfig, MapillaryError, OutboundRefused, safe_reason, url_refusal
from .entity import MapillaryPose, camera_for_thumbnail, parse_entity_pose, pose_sigma
from .importer import MapillaryImporter, import_mapillary
from .report import BBox, ImportReport

__all__ = [
    "BBox",
    "ImportReport",
    "MapillaryConfig",
    "MapillaryError",
    "MapillaryImporter",
    "MapillaryPose",
    "OutboundRefused",
    "camera_for_thumbnail",
    "import_mapillary",
    "parse_entity_pose",
    "pose_sigma",
    "safe_reason",
    "url_refusal",
]
