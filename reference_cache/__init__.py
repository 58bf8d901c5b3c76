"""marloc's reference cache: geo-registered reference photos, their features, and the ways to fill it.

Frames and conventions: positions are WGS84 geodetic ``lat, lon`` (degrees) and ``h`` (metres above the
ellipsoid, or of ``height_datum = "unknown"``); orientations are ``q_enu_from_cam = [qw, qx, qy, qz]`` (OpenCV
camera axes into the local ENU at the camera centre); every record also holds the derived ``ecef_from_cam``.
The geodesy lives in :mod:`service.geodesy`.

Public API (what the service calls)::

    from reference_cache import (
        open_store, ReferenceStore, NewReference, QueryPage, QueryHit, VerifyReport,
        ReferenceRecord, ReferenceValidationError, ImageRejectedError, ReferenceCacheError, ImageLimits,
        ingest_upload, ingest_batch, ingest_scene, ensure_features, to_reference_views,
        MapillaryImporter, MapillaryConfig, import_mapillary, BBox,
    )

    store = open_store("/var/lib/marloc/cache")            # SQLite (WAL) + R*Tree + sha256 files
    store = open_store("postgresql://db/marloc")             # PostgreSQL/PostGIS, blobs in the database
    store = open_store("postgresql://db/marloc", blobs="/mnt/shared/blobs")   # ... blobs in a shared folder
    rec = ingest_upload(store, jpeg_bytes, metadata, backends=[backend])   # -> ReferenceRecord
    res = ingest_batch(store, [(img, meta), ...], backends=[backend])      # -> BatchIngestResult
    page = store.query_radius(lat, lon, radius_m, limit=50, offset=0)      # nearest first -> QueryPage
    page = store.query_bbox(min_lat, min_lon, max_lat, max_lon, limit=50)
    store.get(ref_id); store.get_by_source("mapillary", image_id); store.delete(ref_id); store.list()
    feats = ensure_features(store, rec, backend)   # exactly backend.key; computed + stored if missing
    views = to_reference_views(store, page.records, (lat0, lon0, h0), backend, compute_missing=True)
    report = MapillaryImporter(store, {"token": ..., "base_url": ...}, backends=[backend]).run(
        "minLon,minLat,maxLon,maxLat", on_progress=callback, cancel=threading.Event())
    store.stats(); store.verify(); store.gc()

Errors: :class:`ReferenceValidationError` has ``field`` (dotted path, e.g. ``"position.lat"``), ``code`` and
``message`` (``to_dict()`` for a problem body); :class:`ImageRejectedError` is its ``field = "image"`` case.

Modules: :mod:`.store` (the interface), :mod:`.stores` (the factory), :mod:`.backends` (one module per backend:
:mod:`.backends.sqlite` embedded default, :mod:`.backends.postgres` PostgreSQL/PostGIS; what they share:
:mod:`.backends.relational`, :mod:`.backends.blobs`, the psycopg door :mod:`.backends.pg`), :mod:`.migrate`
(copy between stores), :mod:`.records` (record + validation), :mod:`.images` (safe decoding), :mod:`.ingest`
(upload, batch, scene), :mod:`.extract` (features of references), :mod:`.views` (records -> ``ReferenceView``),
:mod:`.mapillary` (Graph API v4 import, a package), :mod:`.cli` (``marloc cache ...``).
"""

from __future__ import annotations

from .errors import (
    ImageRejectedError,
    ReferenceCacheError,
    ReferenceNotFoundError,
    ReferenceValidationError,
    StorageFullError,
    StoreCorruptError,
    StoreUnavailableError,
)
from .images import ImageLimits
from .ingest import (
    BatchIngestResult,
    ensure_features,
    ingest_batch,
    ingest_scene,
    ingest_upload,
    parse_anchor,
    parse_upload_metadata,
    to_reference_views,
)
from .mapillary import (
    BBox,
    ImportReport,
    MapillaryConfig,
    MapillaryError,
    MapillaryImporter,
    import_mapillary,
)
from .records import FeatureEntry, ReferenceRecord, reference_id
from .store import (
    NewReference,
    QueryHit,
    QueryPage,
    ReferenceStore,
    VerifyReport,
)
from .stores import open_store

__all__ = [
    "BBox",
    "BatchIngestResult",
    "FeatureEntry",
    "ImageLimits",
    "ImageRejectedError",
    "ImportReport",
    "MapillaryConfig",
    "MapillaryError",
    "MapillaryImporter",
    "NewReference",
    "QueryHit",
    "QueryPage",
    "ReferenceCacheError",
    "ReferenceNotFoundError",
    "ReferenceRecord",
    "ReferenceStore",
    "ReferenceValidationError",
    "StorageFullError",
    "StoreCorruptError",
    "StoreUnavailableError",
    "VerifyReport",
    "ensure_features",
    "import_mapillary",
    "ingest_batch",
    "ingest_scene",
    "ingest_upload",
    "open_store",
    "parse_anchor",
    "parse_upload_metadata",
    "reference_id",
    "to_reference_views",
]
