"""On-demand reference registration of one area of the cache (``marloc cache register``, ``POST
/v1/admin/registration``): read the area's references, refine their poses from their mutual geometry
(:mod:`service.localization.registration`, the algorithm) and store each refined pose, its covariance and provenance
**beside** the stated pose (:meth:`ReferenceStore.put_refined`; the stated pose is never changed).

Frames: the algorithm works in ENU at the area's centre (x east, y north, z up); a refined ``world_from_cam`` is
stored as ``ecef_from_cam``, its (6, 6) covariance over [rotation vector (rad), camera centre (m)] rotated from the
area's ENU axes into the local ENU axes at the reference's stated camera centre (how every stored sigma is given).

References that state no sigma and whose source kind's default is exact (:mod:`service.localization.io.
reference_sigmas`) take part as near-fixed anchors (1 mm, 0.01 degree priors) and are not refined: by policy their
pose is exact. Every registration starts from the stated poses (a full registration, not an increment on earlier
refinements).
"""

from __future__ import annotations

import json
import logging
import math
import time
from typing import Any

import numpy as np

from service import geodesy
from service.localization.io.reference_sigmas import ReferenceSigmaDefaults
from service.localization.registration import PriorModel, register_references

from .errors import ReferenceValidationError
from .ingest import BackendLike, resolve_backends, to_reference_views
from .records import ReferenceRecord, RefinedPose, validate_position
from .store import ReferenceStore

log = logging.getLogger("marloc.reference_cache.register")

MAX_REFERENCES = 500  # one on-demand registration: pairs and the bundle adjustment grow with the area
EXACT_PRIOR_POSITION_M = 1e-3  # what "exact" is worth as a prior (an anchor the solve does not move)
EXACT_PRIOR_ORIENTATION_DEG = 0.01


def _json(obj: Any) -> Any:
    """``obj`` as plain JSON values (numpy scalars and arrays become floats and lists)."""

    def default(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(f"not JSON serialisable: {type(o).__name__}")

    return json.loads(json.dumps(obj, default=default, allow_nan=False))


def _blocks(M: np.ndarray) -> np.ndarray:
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = M
    return B


def area_records(store: ReferenceStore, lat: float, lon: float, radius_m: float, limit: int) -> list[ReferenceRecord]:
    """Every reference within ``radius_m`` of (lat, lon), at most ``limit`` (refused beyond it)."""
    lat, lon, _ = validate_position(lat, lon, 0.0, "near")
    if not (math.isfinite(radius_m) and 0 < radius_m <= 5000):
        raise ReferenceValidationError("radius_m", f"must be in (0, 5000] m, got {radius_m!r}")
    page = store.query_radius(lat, lon, radius_m, limit=limit + 1)
    if page.total > limit:
        raise ReferenceValidationError(
            "radius_m", f"{page.total} references within {radius_m:g} m; register at most {limit} at once"
        )
    return page.records


def register_area(
    store: ReferenceStore,
    lat: float,
    lon: float,
    radius_m: float,
    *,
    backend: BackendLike = "sift",
    sigma_defaults: ReferenceSigmaDefaults | None = None,
    limit: int = MAX_REFERENCES,
    dry_run: bool = False,
) -> dict[str, Any]:
    """Register the references within ``radius_m`` of (lat, lon) and store their refined poses (unless
    ``dry_run``). Returns a JSON summary: counts, the refined references' moves and sigmas, the pairs' outcome,
    the variance components per capture, timings (``seconds_per_reference``), and references skipped because they
    changed while being registered."""
    t0 = time.perf_counter()
    records = area_records(store, lat, lon, radius_m, limit)
    if len(records) < 2:
        return {"references": len(records), "registered": 0, "note": "fewer than two references: nothing to pair"}
    records.sort(key=lambda r: (r.source, r.source_id))  # a canonical order (pairing, RANSAC seeds)
    h0 = float(np.mean([r.h for r in records]))
    origin = (lat, lon, h0)
    b = resolve_backends([backend])[0]
    defaults = sigma_defaults if sigma_defaults is not None else ReferenceSigmaDefaults()
    views = to_reference_views(
        store, records, origin, b, compute_missing=True, eager=False, sigma_defaults=defaults, use_refined=False
    )
    exact = {v.ref_id for v in views if v.position_sigma_m is None and v.orientation_sigma_deg is None}
    prior = PriorModel(EXACT_PRIOR_POSITION_M, EXACT_PRIOR_ORIENTATION_DEG)
    result = register_references(views, prior_model=prior, backend=b)
    ecef_from_world = geodesy.ecef_from_enu_transform(origin)
    by_id = {r.id: r for r in records}
    stated_by_id = {v.ref_id: v for v in views}
    stored, stale, moves = [], [], []
    for ref_id, reg in sorted(result.references.items()):
        rec = by_id[ref_id]
        if ref_id in exact:
            continue
        # covariance: area ENU axes -> local ENU at the stated camera centre (M maps local -> area)
        M = ecef_from_world.R.T @ geodesy.R_ecef_from_enu(rec.lat, rec.lon)
        B = _blocks(M)
        cov = B.T @ np.asarray(reg.covariance) @ B
        common = B.T @ np.asarray(reg.common_covariance) @ B if reg.common_covariance is not None else None
        cov, common = (cov + cov.T) / 2, None if common is None else (common + common.T) / 2
        ecef_from_cam = ecef_from_world @ reg.cam_from_world.inverse()
        provenance = _json(
            {
                **reg.provenance,
                "area": {"lat": lat, "lon": lon, "radius_m": radius_m, "references": len(records)},
                "stated_updated_at": rec.updated_at,
            }
        )
        refined = RefinedPose.from_pose(
            ecef_from_cam,
            covariance=cov,
            common_covariance=common,
            provenance=provenance,
            version=str(result.version),
            registered_at=time.time(),
        )
        stated_c = stated_by_id[ref_id].world_from_cam.t
        refined_c = reg.cam_from_world.inverse().t
        moves.append(
            {
                "ref_id": ref_id,
                "source_id": rec.source_id,
                "moved_m": round(float(np.linalg.norm(refined_c - stated_c)), 4),
                "position_sigma_m": [round(float(v), 4) for v in np.sqrt(np.clip(np.diag(cov)[3:], 0, None))],
            }
        )
        if dry_run:
            continue
        try:
            store.put_refined(ref_id, refined, updated_at=rec.updated_at)
            stored.append(ref_id)
        except ReferenceValidationError as exc:
            if exc.code != "stale_registration":
                raise
            stale.append(ref_id)
    seconds = time.perf_counter() - t0
    out = {
        "references": len(records),
        "exact_anchors": len(exact),
        "registered": len(moves),
        "stored": len(stored),
        "stale": stale,
        "unregistered": len(result.unregistered),
        "pairs_tried": len(result.pairs),
        "pairs_accepted": sum(1 for p in result.pairs if p.get("status") == "accepted"),
        "version": result.version,
        "variance_components": _json(result.variance_components),
        "moves": moves,
        "timings": _json(result.timings),
        "seconds": round(seconds, 3),
        "seconds_per_reference": round(seconds / len(records), 4),
        "origin": list(origin),
        "dry_run": dry_run,
    }
    log.info(
        "registered area",
        extra={"event": "cache.register", "references": len(records), "stored": len(stored), "seconds": seconds},
    )
    return out


__all__ = ["MAX_REFERENCES", "area_records", "register_area"]
