"""The FastAPI app: ``create_app(settings)``.

Routes (all documented in ``openapi.yaml``) live in :mod:`service.api.routes`, one module per resource:
``POST /v1/localize``, ``POST /v1/localize/jobs``, ``GET /v1/localize/jobs/{job_id}``, the admin routes under
``/v1/admin/``, ``GET /healthz``, ``GET /readyz``, ``GET /metrics``. What they share is a
:class:`~service.api.service.Service` (settings, store, pool, state backends, metrics); errors are RFC 9457
problem documents (:mod:`service.api.problems`, :mod:`service.api.handlers`); the localization flow is
:mod:`service.api.localize_flow`.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from . import schemas
from .decoder import DECODERS
from .handlers import install_error_handlers, install_metrics_middleware
from .limits import install_limits
from .routes import install_routes
from .schemas.oscp import GeoPoseRequest
from .service import Service
from .settings import Settings

__all__ = ["Service", "create_app"]


def create_app(settings: Settings | None = None, start_pool: bool = True) -> FastAPI:
    """The API app. ``start_pool=False`` builds it without worker processes (OpenAPI generation only)."""
    settings = settings or Settings.from_env()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if not hasattr(app.state, "service"):
            app.state.service = Service(settings, start_pool=start_pool)
        if start_pool:
            DECODERS.warm()  # the image decoder processes load while the workers do
        await app.state.service.queue.start()
        try:
            yield
        finally:
            await app.state.service.queue.close()
            app.state.service.close()

    app = FastAPI(
        title="marloc",
        version="1.0.0",
        summary="Map-free visual positioning for AR: VIO-posed frame batches -> ECEF / ENU / GeoPose.",
        description=(
            "Frames and axes: a pose named `b_from_a` maps points from frame a to frame b (x_b = R x_a + t); "
            "quaternions are [qw, qx, qy, qz] unless a field says otherwise; camera axes are OpenCV's "
            "(x right, y down, z forward) unless a field says otherwise; heights are above the WGS84 "
            "ellipsoid. "
            "Errors are RFC 9457 problem documents with a stable `type`. Asynchronous job results live in "
            "memory for the server's job TTL (default 3600 s, stated in every 202 answer as `result_ttl_s`) "
            "after the "
            "job finishes, and do not survive a restart."
        ),
        lifespan=lifespan,
        separate_input_output_schemas=False,
        openapi_url="/openapi.json",
        docs_url=None,  # /docs is served by routes/docs.py from the packaged Swagger UI (no CDN)
        redoc_url=None,
    )
    app.state.settings = settings
    install_error_handlers(app)
    install_limits(app)  # body / key / key-less checks, once, before any route (service/api/limits.py)
    install_metrics_middleware(app)
    install_routes(app)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI document, with the request models that routes read by hand added to the components."""
    if app.openapi_schema:
        return app.openapi_schema

    doc = get_openapi(
        title=app.title,
        version=app.version,
        summary=app.summary,
        description=app.description,
        routes=app.routes,
        separate_input_output_schemas=False,
    )
    _, defs = models_json_schema(
        [
            (schemas.LocalizeRequest, "validation"),
            (schemas.ProblemDetails, "validation"),
            (schemas.ReferenceUpload, "validation"),
            (GeoPoseRequest, "validation"),
        ],
        ref_template="#/components/schemas/{model}",
    )
    comps = doc.setdefault("components", {}).setdefault("schemas", {})
    for name, sch in defs.get("$defs", {}).items():
        comps.setdefault(name, sch)
    app.openapi_schema = doc
    return doc
