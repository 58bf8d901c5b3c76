"""The API's narrow view of the reference cache (:mod:`reference_cache`): open, query, views in an ENU frame,
uploads. Everything the routes and workers need from the cache goes through here.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from reference_cache.images import ImageLimits, inspect_image
from reference_cache.records import (
    ReferenceRecord,
    validate_camera_dict,
    validate_position,
    validate_unit_quaternion,
)
from reference_cache.store import NewReference, ReferenceStore
from reference_cache.store import open_store as _open_store
from service.localization.features.base import FeatureBackend
from service.localization.types import ReferenceView

from . import schemas


def open_store(cache_dir: str | Path) -> ReferenceStore:
    """The SQLite store in ``cache_dir`` (created when missing)."""
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    return _open_store(Path(cache_dir))


def reference_views(
    store: ReferenceStore,
    records: Sequence[ReferenceRecord],
    origin: Sequence[float],
    backend: FeatureBackend,
) -> list[ReferenceView]:
    """Records as :class:`ReferenceView` s whose ``cam_from_world`` has world = ENU at ``origin``
    ([lat_deg, lon_deg, h_m]); stored features of ``backend`` are attached, images load lazily."""
    views = []
    for rec in records:
        feats = store.load_features(rec, backend.key)
        views.append(
            ReferenceView(
                ref_id=rec.id,
                camera=rec.camera,
                cam_from_world=rec.cam_from_enu(origin),
                load_image=functools.partial(store.load_image, rec),
                features={backend.key: feats} if feats is not None else {},
                attribution=dict(rec.attribution),
            )
        )
    return views


def new_reference_from_upload(
    meta: schemas.ReferenceUpload, image: bytes, limits: ImageLimits
) -> NewReference:
    """A validated :class:`NewReference` (source ``upload``) from API metadata and the encoded image.

    Raises:
        reference_cache.errors.ReferenceValidationError: with the offending field.
    """
    info = inspect_image(image, limits)
    cam = validate_camera_dict(meta.camera.model_dump())
    if (cam.width, cam.height) != (info.width, info.height):
        from reference_cache.errors import ReferenceValidationError

        raise ReferenceValidationError(
            "camera",
            f"the image is {info.width}x{info.height} but camera says {cam.width}x{cam.height}",
            "image_size_mismatch",
        )
    p = meta.position
    lat, lon, h = validate_position(p.lat, p.lon, p.h)
    q = validate_unit_quaternion(list(meta.q_enu_from_cam), "q_enu_from_cam")
    return NewReference(
        source="upload",
        source_id=meta.source_id,
        camera=cam,
        lat=lat,
        lon=lon,
        h=h,
        q_enu_from_cam=[float(v) for v in q],
        image_bytes=bytes(image),
        image_format=info.format,
        height_datum=p.height_datum,
        captured_at_ms=meta.captured_at_ms,
        attribution=dict(meta.attribution),
    )


def record_out(rec: ReferenceRecord) -> dict[str, Any]:
    return rec.to_dict()
