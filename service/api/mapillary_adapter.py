"""The Mapillary import job of the admin API, on the cache's importer (:mod:`reference_cache.mapillary`).

The access token is used for this job only: it is never stored, logged or returned.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from reference_cache.mapillary import BBox, MapillaryConfig, import_mapillary

from . import schemas


def run_import(
    store: Any, req: schemas.MapillaryImportRequest, backends: list[Any], progress: Callable[..., None]
) -> dict[str, Any]:
    """Import the images of ``req.bbox``; ``progress(done=, total=, failed=, message=)`` after each image."""
    cfg: dict[str, Any] = {"thumbnail": f"thumb_{req.thumb_size}_url", "max_images": req.limit}
    if req.access_token:
        cfg["token"] = req.access_token
    if req.api_base:
        cfg["base_url"] = req.api_base
    bbox = BBox(*req.bbox)

    def on_progress(p: dict[str, Any]) -> None:
        progress(
            done=int(p.get("done", 0)),
            total=req.limit,
            failed=int(p.get("failed", 0)),
            message=f"skipped {p.get('skipped', 0)}, requests {p.get('requests', 0)}",
        )

    report = import_mapillary(
        store, bbox, MapillaryConfig.model_validate(cfg), backends=backends, on_progress=on_progress
    )
    d = report.to_dict()
    progress(done=d["done"], total=req.limit, failed=d["failed"], message="finished")
    return d
