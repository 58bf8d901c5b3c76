"""Localize routes: one batch synchronously, or as a job (202) and its state. Each reads: admission (auth and
the key identity's rate limits, :mod:`service.api.admission`) -> prepare (limits, parse, decode, references) ->
submit -> finish (convert). Jobs and device state belong to the key identity that created them: another key
gets 404 for a job that is not its own."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from .. import API_VERSION, schemas
from ..admission import AdmittedBatch, batch_outcome
from ..auth import ClientCaller
from ..localize_flow import finish, prepare, submit
from ..problems import Problem
from .common import ADMITTED_RESPONSES, LOCALIZE_BODY, PROBLEM_RESPONSES, job_accepted, svc_of

log = logging.getLogger("marloc.api")

router = APIRouter(tags=["localize"])


@router.post(
    f"/{API_VERSION}/localize",
    response_model=schemas.LocalizeResult,
    summary="Localize one batch of posed frames (synchronous)",
    openapi_extra={"requestBody": LOCALIZE_BODY},
    responses=ADMITTED_RESPONSES,
)
async def localize(request: Request, admitted: AdmittedBatch) -> schemas.LocalizeResult:
    svc = svc_of(request)
    prep = await prepare(request, admitted.caller)
    fut = submit(svc, prep)
    res = await finish(svc, prep, fut)
    admitted.outcome = _outcome(res)
    return res


def _outcome(res: schemas.LocalizeResult) -> str:
    return batch_outcome(res)


@router.post(
    f"/{API_VERSION}/localize/jobs",
    status_code=202,
    response_model=schemas.JobAccepted,
    summary="Localize one batch asynchronously",
    openapi_extra={"requestBody": LOCALIZE_BODY},
    responses=ADMITTED_RESPONSES,
)
async def localize_job(request: Request, admitted: AdmittedBatch) -> JSONResponse:
    svc = svc_of(request)
    prep = await prepare(request, admitted.caller)
    prep.slot = admitted.slot  # the job gives the slot back when it finishes, on whichever replica
    job = await svc.queue.submit_localize(prep)
    admitted.detach()  # the job holds the batch's concurrency slot until it finishes (queue.base.run_job)
    return job_accepted(svc, job.job_id, f"/{API_VERSION}/localize/jobs/{job.job_id}")


@router.get(
    f"/{API_VERSION}/localize/jobs/{{job_id}}",
    response_model=schemas.LocalizeJob,
    summary="State and result of an asynchronous localization",
    responses=PROBLEM_RESPONSES,
)
async def get_localize_job(request: Request, job_id: str, caller: ClientCaller) -> schemas.LocalizeJob:
    svc = svc_of(request)
    job = svc.state.jobs.get(job_id, owner=caller.identity, kind="localize")
    if job is None:
        raise Problem(
            "not-found",
            f"no job {job_id!r} (unknown, another key's, or expired {svc.settings.job_ttl_s:.0f} s after "
            "it finished)",
        )
    return schemas.LocalizeJob(
        job_id=job.job_id,
        status=job.status,  # type: ignore[arg-type]
        created_at=job.created_at,
        finished_at=job.finished_at,
        expires_at=job.expires_at(svc.settings.job_ttl_s),
        result=job.result,
        error=schemas.ProblemDetails(**job.error) if job.error else None,
    )
