"""Health routes: liveness, readiness, Prometheus metrics (no key needed)."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool

from .. import schemas
from ..auth import is_admin
from .common import svc_of

log = logging.getLogger("marloc.api")

router = APIRouter(tags=["health"])

STORE_CHECK_TTL_S = 5.0
"""How long an anonymous ``/readyz`` reuses the last store check (a ``COUNT(*)``): a flood of anonymous
readiness probes costs the store one query per this many seconds, not one per probe. Admin calls always
check."""


async def _store_check(request: Request, fresh: bool) -> tuple[bool, int | None, str | None]:
    """(store readable, reference count, error text): the last check when it is younger than
    :data:`STORE_CHECK_TTL_S` and ``fresh`` is False, else a new one (one at a time)."""
    svc = svc_of(request)
    state: Any = request.app.state
    if not hasattr(state, "readyz_lock"):
        state.readyz_lock, state.readyz_last = asyncio.Lock(), None
    last = state.readyz_last
    if not fresh and last is not None and time.monotonic() - last[0] < STORE_CHECK_TTL_S:
        return last[1]
    async with state.readyz_lock:
        last = state.readyz_last  # another probe may have checked while this one waited
        if not fresh and last is not None and time.monotonic() - last[0] < STORE_CHECK_TTL_S:
            return last[1]
        try:
            n = await run_in_threadpool(svc.store_count)
            out: tuple[bool, int | None, str | None] = (True, n, None)
        except Exception as exc:
            out = (False, None, f"{type(exc).__name__}: {exc}")
            log.warning("readiness: the reference cache cannot be read", extra={"error": out[2]})
        state.readyz_last = (time.monotonic(), out)
        return out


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
    get ``last_error`` redacted to whether there was one, and the store check of the last
    :data:`STORE_CHECK_TTL_S` seconds."""
    svc = svc_of(request)
    admin = is_admin(request)
    cache_open, n, cache_error = await _store_check(request, fresh=admin)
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
    """Per-identity series (``marloc_key_*`` by ``identity``) only for an admin key (or key-less development
    mode); anonymous scrapes get them summed over identities."""
    text = svc_of(request).metrics.render(identities=is_admin(request))
    return PlainTextResponse(text, media_type="text/plain; version=0.0.4")
