"""Reference registration on demand (``POST /v1/admin/registration``): refine the poses of the references within a
radius from their mutual geometry and store them beside the stated poses (:mod:`reference_cache.register`), or
drop an area's refined poses (``clear``). Admin key required; the body is read only after the key is checked.

Synchronous: the answer comes when the area is registered (seconds to minutes: feature matching and a bundle
adjustment, in this process's thread pool, at most ``MAX_REFERENCES`` references; larger areas are refused)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from reference_cache.errors import ReferenceCacheError
from reference_cache.register import area_records, register_area
from service.localization.io.reference_sigmas import ReferenceSigmaDefaults

from .. import API_VERSION, schemas
from ..auth import AdminCaller
from ..decode import problem_from_validation
from ..problems import Problem
from .common import PROBLEM_RESPONSES, svc_of
from .references import reference_problem

router = APIRouter(tags=["admin"])
PATH = f"/{API_VERSION}/admin/registration"

BODY = {
    "required": True,
    "content": {"application/json": {"schema": schemas.RegistrationRequest.model_json_schema()}},
}


def _run(svc: Any, body: schemas.RegistrationRequest) -> dict[str, Any]:
    if body.clear:
        ids = [r.id for r in area_records(svc.store, body.lat, body.lon, body.radius_m, body.max_references)]
        return {"cleared": svc.store.clear_refined(ids), "references": len(ids)}
    return register_area(
        svc.store,
        body.lat,
        body.lon,
        body.radius_m,
        backend=svc.feature_backend(),
        sigma_defaults=ReferenceSigmaDefaults.parse(svc.settings.reference_sigma_defaults),
        limit=body.max_references,
        dry_run=body.dry_run,
    )


@router.post(
    PATH,
    response_model=schemas.RegistrationSummary,
    summary="Register an area's references (refined poses stored beside the stated ones), or clear them",
    openapi_extra={"requestBody": BODY},
    responses=PROBLEM_RESPONSES,
)
async def register(request: Request, _: AdminCaller) -> JSONResponse:
    svc = svc_of(request)
    if request.headers.get("content-type", "").split(";")[0].strip().lower() != "application/json":
        raise Problem("unsupported-media-type", "use application/json")
    try:
        body = schemas.RegistrationRequest.model_validate_json(await request.body())
    except ValidationError as exc:
        raise problem_from_validation(exc, ("body",)) from None
    try:
        out = await run_in_threadpool(_run, svc, body)
    except ReferenceCacheError as exc:
        raise reference_problem(exc, ["body"]) from None
    return JSONResponse(out)
