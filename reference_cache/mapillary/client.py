"""The Graph API client (:class:`GraphClient`): every outbound request of an import, with the checks of
:mod:`.config` (allowed hosts and schemes, redirects by hand, size caps, a total time limit, the token to API hosts
only), retries with backoff, paging and the splitting of boxes that hit the limit."""

from __future__ import annotations

import json
import logging
import random
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import urljoin

import requests

from .config import (
    BASE_FIELDS,
    REDIRECTS,
    EntityError,
    MapillaryConfig,
    MapillaryError,
    OutboundRefused,
    ThumbnailExpired,
    TooLarge,
    graph_code,
    safe_reason,
    short_repr,
    url_refusal,
)
from .report import BBox, ImportReport

log = logging.getLogger("marloc.reference_cache.mapillary")


class GraphClient:
    """Talks to the Graph API of ``config.base_url`` on an admin's behalf.

    Args:
        config: the operator's configuration (hosts, limits, retries, token).
        session: a ``requests.Session`` to reuse (one is created otherwise, ignoring proxy settings of the
            environment).
        sleep: the sleep function of backoff waits (``time.sleep``: waits end early when ``cancel`` is set).
        cancel: set to stop: backoff waits and body reads end early.

    ``report`` (an :class:`ImportReport`) counts requests, retries and searched / split / failed boxes.
    """

    def __init__(
        self,
        config: MapillaryConfig,
        session: requests.Session | None,
        sleep: Callable[[float], None],
        cancel: threading.Event,
    ) -> None:
        self.config = config
        if session is None:
            session = requests.Session()
            session.trust_env = False  # no proxy from the environment sees the token
        self.session = session
        self._sleep = sleep
        self.cancel = cancel
        self._token = config.resolved_token()
        self._api_hosts = config.api_host_list()
        self._image_hosts = list(config.image_hosts)
        self.fields = ",".join((*BASE_FIELDS, config.thumbnail))
        self.report = ImportReport()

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
            if self.cancel.is_set():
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
            if self.cancel.is_set():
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
        elif self.cancel.wait(delay):
            raise OutboundRefused("cancelled")

    def get_json(self, url: str, params: dict[str, Any] | None, what: str = "search") -> dict[str, Any]:
        resp, deadline = self._request(url, params, auth=True, what=what)
        try:
            body = self._read_body(resp, self.config.max_response_bytes, deadline, what, OutboundRefused)
        except requests.RequestException as exc:
            raise MapillaryError(f"{what}: {type(exc).__name__} while reading the response") from exc
        finally:
            resp.close()
        if resp.status_code != 200:
            raise MapillaryError(f"{what}: HTTP {resp.status_code}{graph_code(body)}")
        try:
            data = json.loads(body)
        except (ValueError, RecursionError) as exc:
            raise MapillaryError(f"{what}: response is not JSON") from exc
        if not isinstance(data, dict):
            raise MapillaryError(f"{what}: response is not a JSON object")
        return data

    def download(self, url: str, max_bytes: int) -> bytes:
        """The thumbnail at ``url`` (image hosts only, no token), at most ``max_bytes``; EntityError with the
        failure code, ThumbnailExpired for 401/403/404/410 (a signed URL that expired: ask for a fresh one)."""
        try:
            resp, deadline = self._request(url, None, auth=False, what="thumbnail")
        except OutboundRefused as exc:
            raise EntityError("download_refused", str(exc)) from exc
        try:
            if resp.status_code in (401, 403, 404, 410):
                raise ThumbnailExpired(f"HTTP {resp.status_code}")
            if resp.status_code != 200:
                raise EntityError("download_failed", f"thumbnail HTTP {resp.status_code}")
            return self._read_body(resp, max_bytes, deadline, "thumbnail", TooLarge)
        except TooLarge as exc:
            raise EntityError("image_too_large", str(exc)) from exc
        except OutboundRefused as exc:
            raise EntityError("download_refused", str(exc)) from exc
        except requests.RequestException as exc:
            raise EntityError("download_failed", f"thumbnail download: {type(exc).__name__}") from exc
        finally:
            resp.close()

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
                while url and not self.cancel.is_set():
                    page = self.get_json(url, params)
                    data = page.get("data")
                    if not isinstance(data, list):
                        raise MapillaryError(f"search response for {box.param()} has no 'data' list")
                    for ent in data:
                        n += 1
                        eid = str(ent.get("id")) if isinstance(ent, dict) else None
                        if eid is None:
                            self.report.fail(
                                "?", "malformed_entity", f"entity is not an object with an id: {short_repr(ent)}"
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
        return self.get_json(f"{base}/{image_id}", {"fields": fields or self.fields}, "entity")
