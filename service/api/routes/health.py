"""Health routes: liveness, readiness, Prometheus metrics (no key needed)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool

from .. import schemas
from .common import svc_of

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
    svc = svc_of(request)
    cache_open, n = True, None
    try:
        n = await run_in_threadpool(svc.store_count)
    except Exception:
        cache_open = False
    ready = svc.pool.ready and cache_open
    body = schemas.Readiness(
        ready=ready,
        workers=svc.pool.worker_info(),
        cache_open=cache_open,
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
