"""Problems, jobs and health: RFC 9457 problem details, async job handles and progress, liveness/readiness."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .common import StrictModel
from .localize import LocalizeResult

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class ProblemDetails(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="Stable URI of the error kind, https://marloc.dev/problems/<slug>.")
    title: str
    status: int
    detail: str = ""
    instance: str | None = None
    errors: list[dict[str, Any]] | None = Field(
        default=None, description="Offending fields: {loc, msg}; at most the first 20."
    )
    errors_total: int | None = Field(
        default=None, description="How many errors there were in all, when `errors` lists only the first 20."
    )
    internal: str | None = Field(
        default=None,
        description="Diagnostics (exception text, a worker's message); only in answers to an admin key. Answers "
        "to other callers carry no file path and no exception text.",
    )


class JobAccepted(StrictModel):
    """An accepted asynchronous job."""

    job_id: str
    status: JobState
    status_url: str = Field(description="Poll this URL (GET) for the result.")
    result_ttl_s: float = Field(
        description="How long the result is kept after the job finishes; jobs live in memory and do not "
        "survive "
        "a restart."
    )


class Progress(StrictModel):
    done: int = 0
    total: int | None = None
    failed: int = 0
    message: str = ""


class LocalizeJob(StrictModel):
    """State of an asynchronous localization job."""

    job_id: str
    status: JobState
    created_at: float = Field(description="Unix seconds.")
    finished_at: float | None = None
    expires_at: float | None = Field(default=None, description="Unix seconds after which the job is forgotten.")
    result: LocalizeResult | None = None
    error: ProblemDetails | None = None


class ImportJob(StrictModel):
    """State of a Mapillary import job."""

    job_id: str
    status: JobState
    created_at: float
    finished_at: float | None = None
    expires_at: float | None = None
    progress: Progress
    result: dict[str, Any] | None = Field(default=None, description="Summary: ids added, skipped, failures.")
    error: ProblemDetails | None = None


# ---------------------------------------------------------------------------------------- health


class Health(StrictModel):
    status: Literal["ok"]


class Readiness(StrictModel):
    ready: bool
    workers: list[dict[str, Any]] = Field(
        description="Per worker: ready, busy, last_error (its text only for an admin key; else whether there was "
        "one)."
    )
    cache_open: bool
    cache_error: str | None = Field(
        default=None, description="Why the cache cannot be read (its text only for an admin key)."
    )
    references: int | None = None
    auth: Literal["api-keys", "none (development mode, loopback only)"]
