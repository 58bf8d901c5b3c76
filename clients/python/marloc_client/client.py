"""Typed methods for every endpoint of the marloc API (``/v1``), on ``requests``.

Every error answer is raised as :class:`MarlocAPIError` carrying the RFC 9457 problem document (``type`` is a
stable URI per kind of error). 503 and 429 answers carry ``retry_after`` (seconds) when the server sent
Retry-After; ``retries`` makes the client wait and retry those itself. Behind a load balancer, a localize
request is also retried (same ``retries``) when the connection is reset or the balancer answers 502 (the
replica running it died): the balancer sends the retry to another replica.

Device affinity: a localize request names its device in the ``X-Marloc-Device`` header (the ``device`` given to
the client or the call, else the request's ``device_id``), so a balancer hashing on it sends one headset's
batches to one replica, where that area's reference features are warm.
"""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Mapping, Sequence
from typing import Any, TypedDict

import requests

JSON = dict[str, Any]
DEVICE_HEADER = "X-Marloc-Device"
LOST_BACKOFF_S = 0.5  # wait before re-sending a request whose connection was lost (times the attempt number)


class Pose(TypedDict):
    """``b_from_a``: x_b = R x_a + t; rotation_wxyz = [qw, qx, qy, qz]; translation in metres."""

    rotation_wxyz: list[float]
    translation: list[float]


class FrameOut(TypedDict, total=False):
    image_id: str
    status: str
    reason: str
    num_inliers: int
    ecef_from_cam: Pose | None
    enu_from_cam: Pose | None
    geopose: JSON | None
    arcore: JSON | None
    accuracy: JSON | None


class LocalizeResult(TypedDict, total=False):
    query_id: str | None
    status: str
    reason: str
    num_frames: int
    num_localized: int
    enu_origin: JSON | None
    frames: list[FrameOut]
    ecef_from_device: Pose | None
    enu_from_device: Pose | None
    references_used: list[JSON]
    timings: dict[str, float]
    config_hash: str
    config: JSON
    versions: dict[str, str]
    continuity: JSON | None


class MarlocAPIError(Exception):
    """An error answer: ``status`` (HTTP), ``problem`` (the problem document), ``retry_after`` (s or None)."""

    def __init__(self, status: int, problem: JSON, retry_after: float | None = None) -> None:
        self.status = status
        self.problem = problem
        self.retry_after = retry_after
        super().__init__(f"HTTP {status} {problem.get('type', '')}: {problem.get('detail', problem)}")

    @property
    def type(self) -> str:
        return str(self.problem.get("type", ""))


class MarlocClient:
    """Client of one marloc server.

    Args:
        server: base URL, e.g. ``http://127.0.0.1:8080``.
        api_key: sent as ``Authorization: Bearer <key>`` (None: keyless development server).
        timeout_s: per-request timeout.
        retries: how many times to retry a 503 / 429 that came with Retry-After, and a localize request whose
            connection was reset or that got 502 from a balancer (0: raise at once).
        device: sent as ``X-Marloc-Device`` with every localize request (default: the request's ``device_id``).
    """

    def __init__(
        self,
        server: str,
        api_key: str | None = None,
        timeout_s: float = 300.0,
        retries: int = 0,
        device: str | None = None,
    ) -> None:
        self.server = server.rstrip("/")
        self.timeout_s = timeout_s
        self.retries = retries
        self.device = device
        self.session = requests.Session()
        if api_key:
            self.session.headers["Authorization"] = f"Bearer {api_key}"
        self.last_response: requests.Response | None = None
        self.retried = 0  # retries the last request needed

    # -- plumbing ----------------------------------------------------------------------------------------------
    def request(self, method: str, path: str, *, retry_lost: bool = False, **kw: Any) -> requests.Response:
        """Send a request; raise :class:`MarlocAPIError` for an error answer (after the allowed retries).

        ``retry_lost``: also retry when the connection is reset / refused or the answer is 502 (a request that
        is safe to run twice: a localization)."""
        kw.setdefault("timeout", self.timeout_s)
        attempt = 0
        self.retried = 0
        while True:
            try:
                r = self.session.request(method, self.server + path, **kw)
            except (requests.ConnectionError, requests.exceptions.ChunkedEncodingError):
                if not retry_lost or attempt >= self.retries:
                    raise
                attempt += 1
                self.retried += 1
                time.sleep(LOST_BACKOFF_S * attempt)
                continue
            self.last_response = r
            if r.status_code < 400:
                return r
            retry_after = _retry_after(r)
            if r.status_code in (503, 429) and retry_after is not None and attempt < self.retries:
                attempt += 1
                self.retried += 1
                time.sleep(retry_after)
                continue
            if r.status_code == 502 and retry_lost and attempt < self.retries:
                attempt += 1
                self.retried += 1
                time.sleep(LOST_BACKOFF_S * attempt)
                continue
            try:
                problem = r.json()
            except ValueError:
                problem = {"detail": r.text[:500]}
            raise MarlocAPIError(
                r.status_code, problem if isinstance(problem, dict) else {"detail": problem}, retry_after
            )

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        r = self.request(method, path, **kw)
        return r.json() if r.content else None

    # -- health ------------------------------------------------------------------------------------------------
    def healthz(self) -> JSON:
        return self._json("GET", "/healthz")

    def readyz(self) -> JSON:
        """Readiness (raises MarlocAPIError 503 while not ready)."""
        return self._json("GET", "/readyz")

    def wait_ready(self, timeout_s: float = 300.0) -> JSON:
        end = time.monotonic() + timeout_s
        while True:
            try:
                return self.readyz()
            except (MarlocAPIError, requests.ConnectionError):
                if time.monotonic() > end:
                    raise
                time.sleep(0.5)

    def metrics(self) -> str:
        return self.request("GET", "/metrics").text

    def openapi(self) -> JSON:
        return self._json("GET", "/openapi.json")

    # -- localize ----------------------------------------------------------------------------------------------
    @staticmethod
    def multipart(request: Mapping[str, Any], images: Mapping[str, bytes]) -> list[tuple[str, Any]]:
        """Multipart fields of a localize request whose frames name their ``image_part`` in ``images``."""
        files: list[tuple[str, Any]] = [("request", (None, json.dumps(request), "application/json"))]
        for name, data in images.items():
            files.append((name, (name, data, "application/octet-stream")))
        return files

    def _device_headers(self, request: Mapping[str, Any], device: str | None) -> dict[str, str]:
        name = device or self.device or request.get("device_id")
        return {DEVICE_HEADER: str(name)} if name else {}

    def localize(
        self, request: Mapping[str, Any], images: Mapping[str, bytes] | None = None, device: str | None = None
    ) -> LocalizeResult:
        """``POST /v1/localize``: a JSON request (frames with ``image_base64``), or multipart when ``images``
        maps the frames' ``image_part`` names to encoded bytes. ``device``: the ``X-Marloc-Device`` header."""
        headers = self._device_headers(request, device)
        if images is None:
            return self._json("POST", "/v1/localize", json=request, headers=headers, retry_lost=True)
        return self._json(
            "POST", "/v1/localize", files=self.multipart(request, images), headers=headers, retry_lost=True
        )

    def submit_localize_job(
        self, request: Mapping[str, Any], images: Mapping[str, bytes] | None = None, device: str | None = None
    ) -> JSON:
        """``POST /v1/localize/jobs`` -> ``{job_id, status, status_url, result_ttl_s}``."""
        headers = self._device_headers(request, device)
        if images is None:
            return self._json("POST", "/v1/localize/jobs", json=request, headers=headers)
        return self._json("POST", "/v1/localize/jobs", files=self.multipart(request, images), headers=headers)

    def get_localize_job(self, job_id: str) -> JSON:
        return self._json("GET", f"/v1/localize/jobs/{job_id}", retry_lost=True)

    def wait_localize_job(self, job_id: str, timeout_s: float = 300.0, poll_s: float = 0.2) -> JSON:
        end = time.monotonic() + timeout_s
        while True:
            job = self.get_localize_job(job_id)
            if job["status"] in ("succeeded", "failed", "cancelled") or time.monotonic() > end:
                return job
            time.sleep(poll_s)

    # -- admin -------------------------------------------------------------------------------------------------
    def upload_reference(self, metadata: Mapping[str, Any], image: bytes) -> JSON:
        """``POST /v1/admin/references`` (multipart: metadata JSON + image bytes) -> the stored reference."""
        files = [
            ("metadata", (None, json.dumps(metadata), "application/json")),
            ("image", ("image", image, "application/octet-stream")),
        ]
        return self._json("POST", "/v1/admin/references", files=files)

    def upload_references(self, items: Sequence[tuple[Mapping[str, Any], bytes]]) -> JSON:
        """``POST /v1/admin/references/batch`` (multipart) -> ``{accepted, rejected, items}``."""
        manifest, files = [], []
        for i, (meta, image) in enumerate(items):
            manifest.append({**meta, "image_part": f"image{i}"})
            files.append((f"image{i}", (f"image{i}", image, "application/octet-stream")))
        return self._json(
            "POST",
            "/v1/admin/references/batch",
            files=[("manifest", (None, json.dumps(manifest), "application/json")), *files],
        )

    def list_references(
        self,
        *,
        bbox: Sequence[float] | None = None,
        lat: float | None = None,
        lon: float | None = None,
        radius_m: float | None = None,
        limit: int = 100,
        offset: int = 0,
    ) -> JSON:
        """``GET /v1/admin/references``: all, in ``bbox`` = [min_lon, min_lat, max_lon, max_lat], or within
        ``radius_m`` of (lat, lon)."""
        params: dict[str, Any] = {"limit": limit, "offset": offset}
        if bbox is not None:
            params["bbox"] = ",".join(repr(float(v)) for v in bbox)
        if radius_m is not None:
            params.update(lat=lat, lon=lon, radius_m=radius_m)
        return self._json("GET", "/v1/admin/references", params=params)

    def get_reference(self, ref_id: str) -> JSON:
        return self._json("GET", f"/v1/admin/references/{ref_id}")

    def delete_reference(self, ref_id: str) -> None:
        self.request("DELETE", f"/v1/admin/references/{ref_id}")

    def import_mapillary(self, bbox: Sequence[float], access_token: str, limit: int = 200, **kw: Any) -> JSON:
        """``POST /v1/admin/imports/mapillary`` -> job (poll :meth:`get_import`)."""
        return self._json(
            "POST",
            "/v1/admin/imports/mapillary",
            json={"bbox": list(bbox), "access_token": access_token, "limit": limit, **kw},
        )

    def get_import(self, job_id: str) -> JSON:
        return self._json("GET", f"/v1/admin/imports/{job_id}")

    def cancel_import(self, job_id: str) -> JSON:
        """``DELETE /v1/admin/imports/{job_id}`` -> the job, now ``cancelled``."""
        return self._json("DELETE", f"/v1/admin/imports/{job_id}")


def _retry_after(r: requests.Response) -> float | None:
    v = r.headers.get("Retry-After")
    if v is None:
        return None
    try:
        return max(0.0, float(v))
    except ValueError:
        return None


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()
