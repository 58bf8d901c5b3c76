"""Health routes: liveness, readiness, Prometheus metrics (no key needed)."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool

from .. import schemas
from ..auth import is_admin
from .common import svc_of

log = logging.getLogger("marloc.api")

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=schemas.Health, summary="Liveness")
async def healthz() -> schemas.Health:
    return schemas.Health(status="ok")


@router.get(
    "/readyz",
    response_model=schemas.Readiness,
    summary="Readiness: models loaded, cache open",
    responses={503: {"description": "Not ready", "model": schemas.Readiness}},
)
async def readyz(request: Request) -> JSONResponse:
    """200 when ready, else 503; the same JSON shape for everyone. Workers' errors and the cache's error text
    (file paths, exception text) are shown only to an admin key (or in keyless development mode); other callers
    get ``last_error`` redacted to whether there was one."""
    svc = svc_of(request)
    admin = is_admin(request)
    cache_open, n, cache_error = True, None, None
    try:
        n = await run_in_threadpool(svc.store_count)
    except Exception as exc:
        cache_open = False
        cache_error = f"{type(exc).__name__}: {exc}"
        log.warning("readiness: the reference cache cannot be read", extra={"error": cache_error})
    ready = svc.pool.ready and cache_open
    workers = svc.pool.worker_info()
    if not admin:
        workers = [{**w, "last_error": "hidden (admin key only)" if w.get("last_error") else None} for w in workers]
    body = schemas.Readiness(
        ready=ready,
        workers=workers,
        cache_open=cache_open,
        cache_error=(cache_error if admin else "hidden (admin key only)") if cache_error else None,
        references=n,
        auth="api-keys" if svc.settings.auth_enabled else "none (development mode, loopback only)",
    )
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get(
    "/metrics",
    summary="Prometheus metrics (text format 0.0.4)",
    response_class=PlainTextResponse,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
async def metrics(request: Request) -> PlainTextResponse:
    return PlainTextResponse(svc_of(request).metrics.render(), media_type="text/plain; version=0.0.4")
