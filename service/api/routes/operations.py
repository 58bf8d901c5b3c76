"""Admin endpoints behind the operator console (each needs an admin key; everything the console shows):

- ``GET /v1/admin/coverage``: areas, sources and the references of one area in a local ENU frame;
- ``GET /v1/admin/traffic`` and ``/v1/admin/traffic/{batch_id}``: the recent batches (metadata only, never
  images) from the :class:`~service.api.state.RecentBatches` ring buffer;
- ``GET /v1/admin/operations``: workers, queue, import jobs, the config in force, the last hour's localized ratio
  and latency percentiles.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Query, Request
from starlette.concurrency import run_in_threadpool

from .. import API_VERSION
from ..auth import AdminCaller
from ..coverage import coverage
from ..mapillary_adapter import KIND as IMPORT_KIND
from ..problems import Problem
from ..schemas import console as cs
from ..traffic import last_hour, summary
from .common import PROBLEM_RESPONSES, svc_of

router = APIRouter(prefix=f"/{API_VERSION}/admin", tags=["admin"], responses=PROBLEM_RESPONSES)

SECRET_WORDS = ("key", "token", "secret", "password", "url")


@router.get("/coverage", response_model=cs.Coverage, summary="Reference coverage: areas and one area's references")
async def get_coverage(
    request: Request,
    _: AdminCaller,
    lat: float | None = Query(None, ge=-90, le=90, description="Centre latitude (default: the busiest area)."),
    lon: float | None = Query(None, ge=-180, le=180),
    radius_m: float = Query(500.0, gt=0, le=50_000),
    limit: int = Query(2000, ge=1, le=10_000),
) -> dict[str, Any]:
    if (lat is None) != (lon is None):
        raise Problem("invalid-request", "give both lat and lon, or neither")
    svc = svc_of(request)
    out = await run_in_threadpool(
        coverage, svc.store, lat, lon, radius_m, limit, float(svc.settings.reference_area_m)
    )
    tile = getattr(svc.settings, "console_tile_url", None)
    if tile:
        out["tiles"] = {"template": tile, "attribution": getattr(svc.settings, "console_tile_attribution", "") or ""}
    return out


@router.get("/traffic", response_model=cs.TrafficList, summary="Recent batches (metadata only, newest first)")
async def get_traffic(request: Request, _: AdminCaller, limit: int = Query(100, ge=1, le=10_000)) -> dict[str, Any]:
    recent = svc_of(request).state.recent
    items = await run_in_threadpool(recent.list, limit)
    return {"maxlen": recent.maxlen, "count": len(items), "batches": [summary(e) for e in items]}


@router.get("/traffic/{batch_id}", response_model=cs.BatchDetail, summary="One recent batch with its frames")
async def get_batch(request: Request, batch_id: str, _: AdminCaller) -> dict[str, Any]:
    entry = await run_in_threadpool(svc_of(request).state.recent.get, batch_id)
    if entry is None:
        raise Problem("not-found", f"no recent batch {batch_id!r} (unknown, or it left the ring buffer)")
    return entry


def service_settings(settings: Any) -> dict[str, Any]:
    """The service settings in force, without keys, tokens or URLs (which may carry credentials)."""
    out: dict[str, Any] = {}
    for name in type(settings).model_fields:
        if any(w in name for w in SECRET_WORDS):
            continue
        v = getattr(settings, name)
        out[name] = str(v) if isinstance(v, Path) else v
    out["auth_enabled"] = bool(getattr(settings, "auth_enabled", False))
    return out


@router.get("/operations", response_model=cs.Operations, summary="Workers, queue, imports, config, last hour")
async def get_operations(request: Request, _: AdminCaller) -> dict[str, Any]:
    svc = svc_of(request)
    pool = svc.pool
    workers = pool.worker_info()
    recent = svc.state.recent
    entries = await run_in_threadpool(recent.list, recent.maxlen)
    jobs = await run_in_threadpool(svc.state.jobs.list, IMPORT_KIND, 50)
    info = svc.worker_info()
    hour = last_hour(entries, now=time.time())
    hour["source"] = f"the recent-batches ring buffer (its last {recent.maxlen} batches at most)"
    return {
        "workers": {
            "configured": pool.n_workers,
            "alive": sum(1 for w in workers if w.get("ready")),
            "busy": pool.busy,
            "restarts": int(getattr(pool, "restarts", 0)),
        },
        "queue": {"depth": pool.queue_depth, "capacity": pool.queue_size},
        "imports": [
            {"job_id": j.job_id, "status": j.status, "created_at": j.created_at, "finished_at": j.finished_at,
             "owner": j.owner, "progress": j.progress or {}}
            for j in jobs
        ],
        "config": info.get("config", {}),
        "config_hash": info.get("config_hash", ""),
        "service": service_settings(svc.settings),
        "state_backend": svc.state.backend,
        "recent_batches": {"count": len(entries), "maxlen": recent.maxlen},
        "last_hour": hour,
    }
