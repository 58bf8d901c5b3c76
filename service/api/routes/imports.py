"""Import routes (``/v1/admin/imports/``): start a Mapillary import job, its progress, cancel it. Every route
needs an admin key; the body is read only after the key is checked."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from .. import API_VERSION, schemas
from ..auth import AdminCaller
from ..decode import problem_from_validation
from ..mapillary_adapter import KIND
from ..problems import Problem
from .common import PROBLEM_RESPONSES, job_accepted, svc_of

router = APIRouter(tags=["admin"])
PREFIX = f"/{API_VERSION}/admin/imports"

IMPORT_BODY = {
    "required": True,
    "content": {"application/json": {"schema": schemas.MapillaryImportRequest.model_json_schema()}},
}

IMPORT_RESPONSES = {
    **PROBLEM_RESPONSES,
    503: {
        **PROBLEM_RESPONSES[503],
        "description": "Too many imports running (imports-saturated, Retry-After set) or not ready",
    },
}


def _job_out(svc: Any, job: Any) -> schemas.ImportJob:
    return schemas.ImportJob(
        job_id=job.job_id,
        status=job.status,
        created_at=job.created_at,
        finished_at=job.finished_at,
        expires_at=job.expires_at(svc.settings.job_ttl_s),
        progress=schemas.Progress(**job.progress),
        result=job.result,
        error=schemas.ProblemDetails(**job.error) if job.error else None,
    )


def _get(svc: Any, job_id: str) -> Any:
    job = svc.jobs.get(job_id, kind=KIND)
    if job is None:
        raise Problem("not-found", "no import job with this id (unknown, expired, or the service restarted)")
    return job


@router.post(
    f"{PREFIX}/mapillary",
    status_code=202,
    response_model=schemas.JobAccepted,
    summary="Start importing Mapillary images of a bbox (asynchronous)",
    openapi_extra={"requestBody": IMPORT_BODY},
    responses=IMPORT_RESPONSES,
)
async def import_mapillary(request: Request, caller: AdminCaller) -> JSONResponse:
    svc = svc_of(request)
    if request.headers.get("content-type", "").split(";")[0].strip().lower() != "application/json":
        raise Problem("unsupported-media-type", "use application/json")
    try:
        body = schemas.MapillaryImportRequest.model_validate_json(await request.body())
    except ValidationError as exc:
        raise problem_from_validation(exc, ("body",)) from None
    job = svc.imports.start(caller.identity, body, svc.store, lambda: [svc.feature_backend()], svc.settings)
    return job_accepted(svc, job.job_id, f"{PREFIX}/{job.job_id}")


@router.get(
    f"{PREFIX}/{{job_id}}",
    response_model=schemas.ImportJob,
    summary="Progress and outcome of an import job",
    responses=PROBLEM_RESPONSES,
)
async def get_import(request: Request, job_id: str, _: AdminCaller) -> schemas.ImportJob:
    svc = svc_of(request)
    return _job_out(svc, _get(svc, job_id))


@router.delete(
    f"{PREFIX}/{{job_id}}",
    response_model=schemas.ImportJob,
    summary="Cancel an import job",
    description=(
        "The job becomes `cancelled` at once; its importer stops before the next image (images already stored "
        "stay, each one whole). Cancelling a cancelled job answers it again; a job that already succeeded or "
        "failed answers 409 `conflict`."
    ),
    responses={**PROBLEM_RESPONSES, 409: {**PROBLEM_RESPONSES[422], "description": "The job already finished"}},
)
async def cancel_import(request: Request, job_id: str, _: AdminCaller) -> schemas.ImportJob:
    svc = svc_of(request)
    job = _get(svc, job_id)
    if job.status in ("succeeded", "failed"):
        raise Problem("job-finished", f"the import job already {job.status}")
    svc.imports.cancel(job_id)
    return _job_out(svc, _get(svc, job_id))
