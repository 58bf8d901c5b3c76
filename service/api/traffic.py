"""What the Traffic and Operations views know of recent batches: one metadata entry per batch (never images),
kept in the :class:`~service.api.state.RecentBatches` ring buffer, and statistics over the last hour.

An entry (JSON-able; built by :func:`entry_from_result` or :func:`entry_from_problem`):

- ``batch_id`` (random), ``time`` (wall-clock seconds at arrival), ``identity`` (the key identity, never the key),
  ``device_id``, ``query_id``, ``http_status``, ``status`` / ``reason`` (the batch's), ``num_frames``;
- ``counts`` = {localized, propagated, failed}; ``failed_reasons`` = {frame status: count};
- ``latency_s`` (arrival to answer, as the response's ``timings.total``), ``timings`` (per stage, seconds);
- ``frames``: [{image_id, status, reason, num_inliers, position {lat, lon, h} | null, accuracy,
  view_enu [e, n, u] | null}] where ``view_enu`` is the camera's viewing direction (its +z axis) in the response's
  ENU frame; ``references_used``: [{id, source_id, source, num_inliers, position}]; ``enu_origin``; ``config_hash``.
"""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Iterable
from typing import Any

CLAIMS = ("localized", "propagated")


def _view_enu(pose: dict[str, Any] | None) -> list[float] | None:
    """+z (viewing direction) of a camera-to-ENU pose ``{rotation_wxyz, translation}``: R[:, 2]."""
    if not pose:
        return None
    w, x, y, z = pose["rotation_wxyz"]
    return [round(2 * (x * z + w * y), 6), round(2 * (y * z - w * x), 6), round(1 - 2 * (x * x + y * y), 6)]


def entry_from_result(
    result: dict[str, Any], identity: str, device_id: str | None, arrived_at: float, http_status: int = 200
) -> dict[str, Any]:
    """The ring-buffer entry of one answered batch (``result``: a LocalizeResult as JSON)."""
    frames = []
    counts = {"localized": 0, "propagated": 0, "failed": 0}
    reasons: dict[str, int] = {}
    for fr in result.get("frames", []):
        st = fr.get("status", "")
        if st in CLAIMS:
            counts[st] += 1
        else:
            counts["failed"] += 1
            reasons[st] = reasons.get(st, 0) + 1
        pos = (fr.get("geopose") or {}).get("position")
        frames.append(
            {
                "image_id": fr.get("image_id"),
                "status": st,
                "reason": fr.get("reason", ""),
                "num_inliers": int(fr.get("num_inliers") or 0),
                "position": {k: pos[k] for k in ("lat", "lon", "h")} if pos else None,
                "accuracy": fr.get("accuracy"),
                "view_enu": _view_enu(fr.get("enu_from_cam")),
            }
        )
    refs = []
    for r in result.get("references_used", []):
        att = r.get("attribution") or {}
        refs.append(
            {
                "id": r.get("ref_id"),
                "source_id": att.get("source_id"),
                "source": att.get("source"),
                "num_inliers": r.get("num_inliers"),
                "position": r.get("position"),
            }
        )
    timings = {k: float(v) for k, v in (result.get("timings") or {}).items()}
    return {
        "batch_id": "b_" + secrets.token_hex(8),
        "time": float(arrived_at),
        "identity": identity,
        "device_id": device_id,
        "query_id": result.get("query_id"),
        "http_status": int(http_status),
        "status": result.get("status"),
        "reason": result.get("reason", ""),
        "num_frames": len(frames),
        "counts": counts,
        "failed_reasons": reasons,
        "latency_s": timings.get("total"),
        "timings": timings,
        "frames": frames,
        "references_used": refs,
        "enu_origin": result.get("enu_origin"),
        "config_hash": result.get("config_hash", ""),
    }


def entry_from_problem(
    problem: dict[str, Any],
    identity: str,
    device_id: str | None,
    query_id: str | None,
    image_ids: Iterable[str],
    arrived_at: float,
) -> dict[str, Any]:
    """The entry of a batch that was accepted but not answered (overloaded, deadline, worker crash, ...):
    every frame failed with the problem's slug as reason."""
    slug = str(problem.get("type", "")).rsplit("/", 1)[-1] or "error"
    ids = list(image_ids)
    latency = max(0.0, time.time() - arrived_at)
    return {
        "batch_id": "b_" + secrets.token_hex(8),
        "time": float(arrived_at),
        "identity": identity,
        "device_id": device_id,
        "query_id": query_id,
        "http_status": int(problem.get("status") or 500),
        "status": "error",
        "reason": slug,
        "num_frames": len(ids),
        "counts": {"localized": 0, "propagated": 0, "failed": len(ids)},
        "failed_reasons": {slug: len(ids)} if ids else {},
        "latency_s": round(latency, 6),
        "timings": {"total": round(latency, 6)},
        "frames": [
            {"image_id": i, "status": slug, "reason": str(problem.get("detail", "")), "num_inliers": 0,
             "position": None, "accuracy": None, "view_enu": None}
            for i in ids
        ],
        "references_used": [],
        "enu_origin": None,
        "config_hash": "",
    }


def summary(entry: dict[str, Any]) -> dict[str, Any]:
    """An entry without its per-frame and per-reference lists (the Traffic table's row)."""
    return {k: v for k, v in entry.items() if k not in ("frames", "references_used")}


def _percentile(sorted_vals: list[float], q: float) -> float | None:
    """Linear-interpolated percentile ``q`` in [0, 100] of ascending values (None when empty)."""
    if not sorted_vals:
        return None
    pos = (len(sorted_vals) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return sorted_vals[lo] + (sorted_vals[hi] - sorted_vals[lo]) * (pos - lo)


def last_hour(entries: Iterable[dict[str, Any]], now: float | None = None, window_s: float = 3600.0,
              n_bins: int = 12) -> dict[str, Any]:
    """Localized ratio (claimed frames / frames) and latency percentiles (s) of the entries of the last
    ``window_s``, overall and in ``n_bins`` equal time bins (oldest first)."""
    now = time.time() if now is None else now
    start = now - window_s
    width = window_s / n_bins
    recent = [e for e in entries if start <= float(e.get("time", 0.0)) <= now]

    def stats(es: list[dict[str, Any]]) -> dict[str, Any]:
        frames = sum(int(e.get("num_frames", 0)) for e in es)
        claimed = sum(int(e["counts"]["localized"]) + int(e["counts"]["propagated"]) for e in es)
        lat = sorted(float(e["latency_s"]) for e in es if e.get("latency_s") is not None)
        return {
            "batches": len(es),
            "frames": frames,
            "localized_ratio": (claimed / frames) if frames else None,
            "p50_s": _percentile(lat, 50),
            "p90_s": _percentile(lat, 90),
            "p99_s": _percentile(lat, 99),
        }

    overall = stats(recent)
    bins = []
    for i in range(n_bins):
        b0 = start + i * width
        in_bin = [e for e in recent if b0 <= float(e["time"]) < b0 + width or (i == n_bins - 1 and e["time"] == now)]
        bins.append({"start": b0, **stats(in_bin)})
    return {
        "window_s": window_s,
        "batches": overall["batches"],
        "frames": overall["frames"],
        "localized_ratio": overall["localized_ratio"],
        "latency_s": {"p50": overall["p50_s"], "p90": overall["p90_s"], "p99": overall["p99_s"]},
        "bins": bins,
    }
