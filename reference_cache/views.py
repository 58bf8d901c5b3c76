"""Stored references as the localization core sees them: :func:`to_reference_views` (records -> lazy
:class:`~service.localization.types.ReferenceView` in a local ENU world frame, with their sigmas and refined poses
rotated into it), and the pieces it uses (:func:`world_sigmas`, :func:`refined_covariance_world`,
:func:`source_kind`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from service import geodesy
from service.localization.features.base import FeatureBackend, Features
from service.localization.io.reference_sigmas import ReferenceSigmaDefaults, apply_default
from service.localization.types import ReferenceView

from .errors import ReferenceValidationError
from .extract import BackendLike, ensure_features, resolve_backends
from .feature_lru import FeatureLRU
from .records import ReferenceRecord, RefinedPose, validate_position
from .store import ReferenceStore


def _feature_loader(
    store: ReferenceStore,
    record: ReferenceRecord,
    backend: FeatureBackend | None,
    compute_missing: bool,
    feature_cache: FeatureLRU | None,
) -> Callable[[str], Features | None]:
    """``ReferenceView.load_features`` of one record: backend key -> features or None.

    The LRU first (keyed by record id, ``updated_at`` and backend key, so a re-ingested record never gets stale
    features), then the store; with ``compute_missing``, features of ``backend`` itself are extracted and
    persisted when not stored (:func:`ensure_features`). What the store gives is put into the LRU.
    """

    def load(key: str) -> Features | None:
        f = feature_cache.get(record.id, record.updated_at, key) if feature_cache is not None else None
        if f is not None:
            return f
        if compute_missing and backend is not None and key == backend.key:
            f = ensure_features(store, record, backend)
        else:
            f = store.load_features(record, key)
        if f is not None and feature_cache is not None:
            feature_cache.put(record.id, record.updated_at, key, f)
        return f

    return load


def to_reference_views(
    store: ReferenceStore,
    records: Iterable[ReferenceRecord],
    enu_origin_geodetic: Sequence[float],
    backend: BackendLike | None = None,
    *,
    compute_missing: bool = False,
    global_keys: Sequence[str] = (),
    feature_cache: FeatureLRU | None = None,
    eager: bool = True,
    sigma_defaults: ReferenceSigmaDefaults | None = None,
    use_refined: bool = True,
) -> list[ReferenceView]:
    """Records as :class:`ReferenceView` in the local ENU frame at ``enu_origin_geodetic``.

    Args:
        enu_origin_geodetic: [lat_deg, lon_deg, h_m] of the world origin; world = ENU there (x east, y north,
            z up). Choose it near the data (orientation error grows ~0.009°/km away from it).
        backend: features of exactly this backend key are attached when stored (``compute_missing``: extracted
            and persisted otherwise, see :func:`ensure_features`); None attaches no features.
        global_keys: retrieval keys of global descriptors to attach when stored.
        feature_cache: optional in-memory LRU consulted before the store (a worker keeps one warm) and filled
            from it; keyed by record id, ``updated_at`` and backend key.
        eager: load ``backend``'s features of every record now (into ``view.features``); False leaves
            ``view.features`` empty and the pipeline loads them through ``view.load_features`` only for the
            references it needs (a worker with a large area of references: the candidates per batch, and every
            reference once per reference set when the retrieval index is built).
        sigma_defaults: the per-source-kind 1-sigma of references that state none (:func:`source_kind`);
            None = the built-in defaults (:class:`ReferenceSigmaDefaults`).
        use_refined: hand over a record's refined pose (reference registration, :attr:`ReferenceRecord.refined`)
            where it has one, its (6, 6) covariance rotated into the world axes as ``pose_covariance`` and that
            covariance's marginals as the sigma fields; False: the stated poses.

    Returns:
        One view per record (same order): ``ref_id`` = record id, ``cam_from_world`` = cam_from_ENU,
        ``load_image`` lazily reads the stored image, ``load_features`` reads features (the LRU, then the
        store, then extracted with ``compute_missing``; see :func:`_feature_loader`), ``attribution`` has source,
        source_id and licence info; ``position_sigma_m`` / ``orientation_sigma_deg`` (3,) along the world
        (ENU at the origin) axes: the stated ones (local ENU at the camera) rotated into the world frame (marginal
        1-sigma per world axis), else the source kind's default; ``capture_id`` as stored.
    """
    origin = [float(v) for v in enu_origin_geodetic]
    validate_position(*origin, "enu_origin")
    enu_from_ecef = geodesy.enu_from_ecef_transform(origin)
    b = resolve_backends([backend])[0] if backend is not None else None
    defaults = sigma_defaults if sigma_defaults is not None else ReferenceSigmaDefaults()
    records = list(records)
    sigmas = world_sigmas(records, enu_from_ecef.R)
    views = []
    for rec, (pos_sigma, rot_sigma) in zip(records, sigmas, strict=True):
        ecef_from_cam = rec.ecef_from_cam
        refined = rec.refined if use_refined else None
        cov_world = None
        if refined is not None:
            ecef_from_cam = refined.ecef_from_cam
            cov_world = refined_covariance_world(rec, enu_from_ecef.R)
            pos_sigma = np.sqrt(np.clip(np.diag(cov_world)[3:], 0.0, None))
            rot_sigma = np.degrees(np.sqrt(np.clip(np.diag(cov_world)[:3], 0.0, None)))
        load_features = _feature_loader(store, rec, b, compute_missing, feature_cache)
        feats: dict[str, Features] = {}
        if b is not None and eager:
            f = load_features(b.key)
            if f is not None:
                feats[b.key] = f
        view = ReferenceView(
            ref_id=rec.id,
            camera=rec.camera,
            cam_from_world=(enu_from_ecef @ ecef_from_cam).inverse(),
            load_image=(lambda r=rec: store.load_image(r)),
            features=feats,
            global_descriptor=_global_descriptors(store, rec, global_keys),
            attribution=_attribution(rec, refined),
            load_features=load_features,
            position_sigma_m=pos_sigma,
            orientation_sigma_deg=rot_sigma,
            capture_id=rec.capture_id,
            pose_covariance=cov_world,
        )
        views.append(apply_default(view, defaults.for_kind(source_kind(rec))))
    return views


def _global_descriptors(store: ReferenceStore, rec: ReferenceRecord, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """Retrieval key -> (D,) float32 global descriptor of ``rec``, for the ``keys`` it has stored."""
    out = {}
    for k in keys:
        d = store.load_global_descriptor(rec, k)
        if d is not None:
            out[k] = d
    return out


def _attribution(rec: ReferenceRecord, refined: RefinedPose | None) -> dict[str, Any]:
    """What a view credits: the stored attribution with the record's id, source and source id (Mapillary's
    licence by default), and the registration's version when the view carries its ``refined`` pose."""
    attribution = {
        **rec.attribution,
        "ref_id": rec.id,
        "source": rec.source,
        "source_id": rec.source_id,
    }
    if rec.source == "mapillary":
        attribution.setdefault("license", "CC-BY-SA-4.0")
    if refined is not None:
        attribution["registration"] = {"version": refined.version, "registered_at": refined.registered_at}
    return attribution


def refined_covariance_world(rec: ReferenceRecord, world_from_ecef_R: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of a record's refined pose over [rotation vector (rad), camera centre (m)] in the world
    axes (ENU at another origin, ``world_from_ecef_R``): the stored one (local ENU at the stated camera centre)
    rotated by ``M = world_from_ecef_R @ ecef_from_localenu`` in both blocks."""
    assert rec.refined is not None
    M = world_from_ecef_R @ geodesy.R_ecef_from_enu(rec.lat, rec.lon)
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = M
    return B @ np.asarray(rec.refined.covariance, dtype=np.float64) @ B.T


def source_kind(rec: ReferenceRecord) -> str:
    """Which per-source default a record takes when it states no sigma: ``mapillary`` (a Mapillary import),
    ``scene`` (a scene's reference: ingested by ``ingest-scene``, which records ``extra.scene`` and
    ``extra.image_name``) or ``upload`` (anything else uploaded)."""
    if rec.source == "mapillary":
        return "mapillary"
    if isinstance(rec.extra.get("scene"), str) and isinstance(rec.extra.get("image_name"), str):
        return "scene"
    return "upload"


def world_sigmas(
    records: Sequence[ReferenceRecord], world_from_ecef_R: np.ndarray
) -> list[tuple[np.ndarray | None, np.ndarray | None]]:
    """Per record, its stated (3,) position / orientation 1-sigma along the world axes (None where not stated).

    Stated along local ENU at the camera centre; the world is ENU at another origin (``world_from_ecef_R``, 3x3),
    a rotation ``M = world_from_ecef_R @ ecef_from_localenu`` away (~distance / earth radius). Both errors rotate
    with it (a position offset, and the rotation vector: ``Exp(d_l)`` on the left of ``enu_from_cam`` becomes
    ``Exp(M d_l)`` on the left of ``world_from_cam``); the per-axis figure is the marginal 1-sigma of the rotated
    diagonal covariance, ``sqrt(diag(M diag(s^2) M^T))``. One vectorised pass over the records that state one.
    """
    out: list[tuple[np.ndarray | None, np.ndarray | None]] = [(None, None)] * len(records)
    idx = [i for i, r in enumerate(records) if r.position_sigma_m is not None or r.orientation_sigma_deg is not None]
    if not idx:
        return out
    lat = np.array([records[i].lat for i in idx])
    lon = np.array([records[i].lon for i in idx])
    M2 = np.square(world_from_ecef_R @ geodesy.R_ecef_from_enu(lat, lon))  # (K, 3, 3)
    nan3 = (np.nan, np.nan, np.nan)
    pos = np.array([records[i].position_sigma_m or nan3 for i in idx], dtype=np.float64)
    rot = np.array([records[i].orientation_sigma_deg or nan3 for i in idx], dtype=np.float64)
    pos_w = np.sqrt(np.einsum("kij,kj->ki", M2, pos * pos))
    rot_w = np.sqrt(np.einsum("kij,kj->ki", M2, rot * rot))
    for k, i in enumerate(idx):
        r = records[i]
        out[i] = (
            None if r.position_sigma_m is None else pos_w[k],
            None if r.orientation_sigma_deg is None else rot_w[k],
        )
    return out


def nearest_references(
    store: ReferenceStore, lat: float, lon: float, radius_m: float, limit: int = 50
) -> list[ReferenceRecord]:
    """Convenience: up to ``limit`` records within ``radius_m`` of (lat, lon), nearest first."""
    if not (math.isfinite(radius_m) and radius_m >= 0):
        raise ReferenceValidationError("radius_m", "must be a finite non-negative number")
    return store.query_radius(lat, lon, radius_m, limit=limit).records
