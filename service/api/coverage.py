"""What the Coverage view shows: references grouped into areas, and the references of one area in a local ENU
frame (metres) with their viewing directions. Speaks only the :class:`~reference_cache.store.ReferenceStore`
interface and :mod:`service.geodesy`.

Areas are cells of a lat/lon grid about ``cell_m`` metres wide (latitude-scaled in longitude); an area's centre is
the mean position of its references. The plot frame is ENU at the chosen centre (x east, y north, z up).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from service import geodesy

M_PER_DEG_LAT = 111_320.0


def _view_enu(q_enu_from_cam: Any) -> list[float]:
    """Viewing direction (camera +z) in ENU of a [qw, qx, qy, qz] camera-to-ENU rotation: R[:, 2]."""
    w, x, y, z = (float(v) for v in q_enu_from_cam)
    return [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]


def scan(store: Any, max_scan: int = 20_000, page: int = 1000) -> tuple[list[Any], bool]:
    """Up to ``max_scan`` records of the store (insertion order), and whether there were more."""
    out: list[Any] = []
    offset = 0
    while len(out) < max_scan:
        pg = store.list(limit=min(page, max_scan - len(out)), offset=offset)
        recs = pg.records
        out.extend(recs)
        offset += len(recs)
        if not recs or offset >= pg.total:
            return out, False
    return out, store.count() > len(out)


def areas(records: list[Any], cell_m: float = 1000.0) -> list[dict[str, Any]]:
    """Areas (grid cells of about ``cell_m``) with their reference count and centre, most references first."""
    d_lat = cell_m / M_PER_DEG_LAT
    cells: dict[tuple[int, int], list[Any]] = {}
    for r in records:
        i = math.floor(r.lat / d_lat)
        d_lon = d_lat / max(0.01, math.cos(math.radians((i + 0.5) * d_lat)))
        cells.setdefault((i, math.floor(r.lon / d_lon)), []).append(r)
    out = []
    for recs in cells.values():
        out.append(
            {
                "lat": float(np.mean([r.lat for r in recs])),
                "lon": float(np.mean([r.lon for r in recs])),
                "h": float(np.mean([r.h for r in recs])),
                "count": len(recs),
            }
        )
    out.sort(key=lambda a: (-a["count"], a["lat"], a["lon"]))
    return out


def reference_view(rec: Any, origin: tuple[float, float, float]) -> dict[str, Any]:
    """One reference as the plot shows it: position (geodetic and ENU at ``origin``), viewing direction,
    source and attribution."""
    e = geodesy.enu_from_geodetic(np.array([[rec.lat, rec.lon, rec.h]]), origin)[0]
    att = dict(rec.attribution or {})
    if rec.source == "mapillary":
        att.setdefault("license", "CC-BY-SA-4.0")
    return {
        "id": rec.id,
        "source": rec.source,
        "source_id": rec.source_id,
        "lat": rec.lat,
        "lon": rec.lon,
        "h": rec.h,
        "enu": [round(float(v), 4) for v in e],
        "view_enu": [round(v, 6) for v in _view_enu(rec.q_enu_from_cam)],
        "captured_at": rec.captured_at_ms / 1000.0 if rec.captured_at_ms is not None else None,
        "attribution": att,
        "position_sigma_m": None if rec.position_sigma_m is None else list(rec.position_sigma_m),
        "orientation_sigma_deg": None if rec.orientation_sigma_deg is None else list(rec.orientation_sigma_deg),
        "capture_id": rec.capture_id,
        "refined_position_sigma_m": None
        if getattr(rec, "refined", None) is None
        else [round(float(v), 4) for v in rec.refined.to_dict()["position_sigma_m"]],
    }


def coverage(
    store: Any,
    lat: float | None = None,
    lon: float | None = None,
    radius_m: float = 500.0,
    limit: int = 2000,
    cell_m: float = 1000.0,
    max_scan: int = 20_000,
) -> dict[str, Any]:
    """The Coverage view's data: totals, areas, sources, and the references within ``radius_m`` of the chosen
    centre (``lat``/``lon``, else the centre of the area with most references), at most ``limit``."""
    records, scan_truncated = scan(store, max_scan)
    area_list = areas(records, cell_m)
    sources: dict[str, int] = {}
    for r in records:
        sources[r.source] = sources.get(r.source, 0) + 1
    if lat is not None and lon is not None:
        near = [r for r in records if geodesy.great_circle_distance_m(lat, lon, r.lat, r.lon) <= radius_m]
        h = float(np.mean([r.h for r in near])) if near else 0.0
        origin = (float(lat), float(lon), h)
    elif area_list:
        a = area_list[0]
        origin = (a["lat"], a["lon"], a["h"])
    else:
        origin = (0.0, 0.0, 0.0)
    hits = store.query_radius(origin[0], origin[1], radius_m, limit=limit).records if records else []
    return {
        "origin": {"lat": origin[0], "lon": origin[1], "h": origin[2]},
        "radius_m": radius_m,
        "total": store.count(),
        "scanned": len(records),
        "scan_truncated": scan_truncated,
        "areas": area_list,
        "sources": [{"source": k, "count": v} for k, v in sorted(sources.items(), key=lambda kv: -kv[1])],
        "references": [reference_view(r, origin) for r in hits],
        "truncated": len(hits) >= limit,
    }
