"""The Mapillary importer (:class:`MapillaryImporter`): search a box through the Graph API client
(:mod:`.client`), fetch each entity's thumbnail, read its pose (:mod:`.entity`), extract features and store it."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import requests

from service.localization.camera import Camera
from service.localization.features.base import Features

from ..errors import ReferenceValidationError
from ..extract import BackendLike, features_for, resolve_backends
from ..images import ImageLimits, decode_image, inspect_image
from ..store import NewReference, ReferenceStore
from .client import GraphClient
from .config import MAPILLARY_LICENSE, EntityError, MapillaryConfig, MapillaryError, ThumbnailExpired
from .entity import MapillaryPose, camera_for_thumbnail, parse_entity_pose, pose_sigma
from .report import BBox, ImportReport

log = logging.getLogger("marloc.reference_cache.mapillary")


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
        self.client = GraphClient(self.config, session, sleep, cancel or threading.Event())
        self.fields = self.client.fields

    @property
    def report(self) -> ImportReport:
        """The report of the current (or last) run; the Graph API client counts its requests into it."""
        return self.client.report

    @report.setter
    def report(self, report: ImportReport) -> None:
        self.client.report = report

    def search(self, bbox: BBox) -> Iterator[dict[str, Any]]:
        """Image entities in ``bbox`` (each once); see :meth:`GraphClient.search`."""
        return self.client.search(bbox)

    def fetch_entity(self, image_id: str, fields: str | None = None) -> dict[str, Any]:
        """``GET /{image_id}?fields=...`` (fresh thumbnail URLs)."""
        return self.client.fetch_entity(image_id, fields)

    # ------------------------------------------------------------------------------------------ import

    def import_entity(self, ent: dict[str, Any]) -> str:
        """Import one entity; returns ``"done"``, ``"skipped"`` or ``"failed"`` (and updates the report)."""
        eid = str(ent.get("id"))
        try:
            if not eid.isdigit() or len(eid) > 30:
                raise EntityError("malformed_entity", f"image id {eid!r} is not a Mapillary id")
            pose = parse_entity_pose(ent, self.config.max_compass_diff_deg)
            data = self._thumbnail(eid, ent)
            info = inspect_image(data, self.limits)
            w0, h0 = ent.get("width"), ent.get("height")
            if isinstance(w0, int) and isinstance(h0, int) and w0 > 0 and h0 > 0:
                if abs(info.width / info.height - w0 / h0) > 0.02 * (w0 / h0):
                    raise EntityError(
                        "size_mismatch",
                        f"thumbnail {info.width}x{info.height} has not the aspect of {w0}x{h0}",
                    )
            image = decode_image(data, self.limits)
            cam = camera_for_thumbnail(pose, info.width, info.height)
            feats = features_for(self.store, "mapillary", eid, data, image, self.backends, self.limits)
            self.store.put(self._new_reference(ent, eid, pose, cam, data, info.format, feats))
        except EntityError as exc:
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

    def _thumbnail(self, eid: str, ent: dict[str, Any]) -> bytes:
        """The bytes of entity ``eid``'s thumbnail (``config.thumbnail``); its URL asked of the API when the entity
        has none, and once more when the signed URL has expired. EntityError with the failure code."""
        url = ent.get(self.config.thumbnail)
        for attempt in range(2):
            if not isinstance(url, str) or not url:
                url = self.fetch_entity(eid, f"id,{self.config.thumbnail}").get(self.config.thumbnail)
                if not isinstance(url, str):
                    raise EntityError("no_thumbnail", f"no {self.config.thumbnail}")
            try:
                return self.client.download(url, self.limits.max_bytes)
            except ThumbnailExpired as exc:
                if attempt == 1:
                    raise EntityError("download_failed", f"thumbnail still refused after refresh: {exc}") from exc
                url = None  # signed URL expired: ask the API for a fresh one
        raise AssertionError("unreachable")  # pragma: no cover

    def _new_reference(
        self,
        ent: dict[str, Any],
        eid: str,
        pose: MapillaryPose,
        cam: Camera,
        data: bytes,
        image_format: str,
        feats: dict[str, Features],
    ) -> NewReference:
        """The reference of entity ``ent`` (id ``eid``, parsed ``pose``) with its thumbnail ``data`` seen by
        ``cam``: the pose in local ENU, the sigmas its pose fields state, CC BY-SA attribution, what it came from."""
        w0, h0 = ent.get("width"), ent.get("height")
        creator = ent.get("creator") if isinstance(ent.get("creator"), dict) else {}
        cap = ent.get("captured_at")
        seq = ent.get("sequence")
        seq_id = seq.get("id") if isinstance(seq, dict) else seq
        pos_sigma, rot_sigma, sigma_basis = pose_sigma(ent)
        return NewReference(
            source="mapillary",
            source_id=eid,
            camera=cam,
            lat=pose.lat,
            lon=pose.lon,
            h=pose.alt,
            q_enu_from_cam=pose.q_enu_from_cam,
            image_bytes=data,
            image_format=image_format,
            height_datum="unknown",
            captured_at_ms=int(cap) if isinstance(cap, int | float) and not isinstance(cap, bool) else None,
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
            self.client.cancel = cancel
        cancel = self.client.cancel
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
