"""What every route module shares: the service of a request, the documented problem answers, request bodies
that routes read by hand."""

from __future__ import annotations

from typing import Any

from fastapi import Request
from fastapi.responses import JSONResponse

from .. import schemas
from ..problems import PROBLEM_MEDIA_TYPE
from ..service import Service


def svc_of(request: Request) -> Service:
    """The app's :class:`~service.api.service.Service`."""
    return request.app.state.service


PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {
        "description": desc,
        "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/ProblemDetails"}}},
    }
    for code, desc in (
        (400, "Malformed body"),
        (401, "Missing or unknown API key"),
        (403, "The key may not use this route"),
        (404, "No such resource (or an expired job)"),
        (413, "Payload too large"),
        (415, "Unsupported media type"),
        (422, "Invalid input (problem type names the kind)"),
        (503, "Saturated, deadline exceeded, worker crashed or not ready (Retry-After set when saturated)"),
    )
}

# The answers of a route behind service.api.admission.AdmittedBatch (the per-identity limits).
ADMITTED_RESPONSES: dict[int | str, dict[str, Any]] = {
    **PROBLEM_RESPONSES,
    429: {
        "description": "Rate limited: this key identity's batches per second, batches in flight, or crash "
        "back-off (problem type rate-limited; Retry-After in seconds)",
        "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/ProblemDetails"}}},
        "headers": {"Retry-After": {"schema": {"type": "integer"}, "description": "Seconds to wait"}},
    },
}

LOCALIZE_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/LocalizeRequest"}},
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["request"],
                "properties": {
                    "request": {
                        "type": "string",
                        "description": "The LocalizeRequest as JSON; frames name their part in image_part.",
                    }
                },
                "additionalProperties": {"type": "string", "format": "binary"},
            },
            "encoding": {"request": {"contentType": "application/json"}},
        },
    },
}


def job_accepted(svc: Service, job_id: str, status_url: str) -> JSONResponse:
    """The 202 answer of a route that started a job: ``JobAccepted`` and a ``Location`` header to poll."""
    body = schemas.JobAccepted(
        job_id=job_id, status="queued", status_url=status_url, result_ttl_s=svc.settings.job_ttl_s
    )
    return JSONResponse(body.model_dump(), status_code=202, headers={"Location": status_url})
