"""Spatial query arithmetic both SQL backends share: the lat/lon boxes around a radius query and a box's centre
and enclosing radius. A backend's spatial index yields a superset of candidates from these boxes; the exact
haversine filter on the float64 columns (:mod:`.sql_reads`) makes both backends return the same pages.
Degrees WGS84 (lat, lon), metres on the mean sphere."""

from __future__ import annotations

import math

import numpy as np

from service import geodesy

_DEG_LAT_M_MIN = 110_574.0  # shortest metres per degree of latitude on WGS84 (at the equator)
_HAVERSINE_DEG_M = math.pi / 180.0 * geodesy.MEAN_EARTH_RADIUS_M  # metres per degree on the mean sphere


def lon_ranges(min_lon: float, max_lon: float) -> list[tuple[float, float]]:
    """Longitude intervals of a box; ``min_lon > max_lon`` crosses the antimeridian (two intervals)."""
    if min_lon <= max_lon:
        return [(min_lon, max_lon)]
    return [(min_lon, 180.0), (-180.0, max_lon)]


def radius_box(lat: float, lon: float, radius_m: float) -> tuple[float, float, list[tuple[float, float]]]:
    """Conservative (lat range, lon ranges) enclosing the haversine disc of ``radius_m`` around (lat, lon)."""
    dlat = radius_m / min(_DEG_LAT_M_MIN, _HAVERSINE_DEG_M) * 1.001 + 1e-9
    lat0, lat1 = lat - dlat, lat + dlat
    if lat0 <= -90.0 or lat1 >= 90.0:
        return max(lat0, -90.0), min(lat1, 90.0), [(-180.0, 180.0)]
    cos_min = math.cos(math.radians(max(abs(lat0), abs(lat1))))
    dlon = radius_m / (_HAVERSINE_DEG_M * cos_min) * 1.001 + 1e-9
    if dlon >= 180.0:
        return lat0, lat1, [(-180.0, 180.0)]
    lo0, lo1 = lon - dlon, lon + dlon
    if lo0 < -180.0:
        return lat0, lat1, [(lo0 + 360.0, 180.0), (-180.0, lo1)]
    if lo1 > 180.0:
        return lat0, lat1, [(lo0, 180.0), (-180.0, lo1 - 360.0)]
    return lat0, lat1, [(lo0, lo1)]


def box_centre(min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> tuple[float, float]:
    span = (max_lon - min_lon) % 360.0 if min_lon > max_lon else max_lon - min_lon
    return (min_lat + max_lat) / 2, (min_lon + span / 2 + 180.0) % 360.0 - 180.0


def bbox_enclosing_radius_m(min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> float:
    """Radius (m) of a disc around :func:`box_centre` that contains the whole lat/lon box (conservative)."""
    span = (max_lon - min_lon) % 360.0 if min_lon > max_lon else max_lon - min_lon
    if span >= 180.0:
        return math.pi * geodesy.MEAN_EARTH_RADIUS_M
    c_lat, c_lon = box_centre(min_lat, min_lon, max_lat, max_lon)
    t = np.linspace(0.0, 1.0, 129)
    lons = min_lon + span * t
    lats = min_lat + (max_lat - min_lat) * t
    b_lat = np.concatenate([np.full_like(t, min_lat), np.full_like(t, max_lat), lats, lats])
    b_lon = np.concatenate([lons, lons, np.full_like(t, min_lon), np.full_like(t, min_lon + span)])
    b_lon = (b_lon + 180.0) % 360.0 - 180.0
    d = float(np.max(geodesy.great_circle_distance_m(c_lat, c_lon, b_lat, b_lon)))
    return d * 1.01 + 1.0  # the distance between boundary samples varies by far less than 1 %
