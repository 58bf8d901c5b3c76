"""RFC 9457 problem details: one stable ``type`` URI per error, never a 500 for bad input.

Every error the API returns is ``application/problem+json`` with ``type``, ``title``, ``status``, ``detail``
and,
where useful, ``errors`` (a list of ``{"loc", "msg"}`` pointing at the offending request field).

What a caller without an admin key sees is the public part only: ``detail`` and ``errors`` with file paths
redacted (:func:`redact`); exception text and other diagnostics go to ``internal``, which only admins get (as
the ``internal`` member) and the logs always get.
"""

from __future__ import annotations

import re
from typing import Any

from fastapi.responses import JSONResponse

from reference_cache.errors import StorageFullError, StoreUnavailableError

PROBLEM_BASE = "https://marloc.dev/problems/"
PROBLEM_MEDIA_TYPE = "application/problem+json"

# type slug -> (HTTP status, title). The slugs are part of the contract: never rename one.
PROBLEM_TYPES: dict[str, tuple[int, str]] = {
    "invalid-request": (422, "The request does not match the schema"),
    "malformed-body": (400, "The request body cannot be parsed"),
    "invalid-image": (422, "An image cannot be decoded"),
    "image-size-mismatch": (422, "An image's size differs from its camera's width/height"),
    "invalid-camera": (422, "Unknown or invalid camera model or parameters"),
    "invalid-pose": (422, "A pose is not finite or not rigid"),
    "too-many-frames": (422, "Too many frames in one batch"),
    "payload-too-large": (413, "The request or one of its images is too large"),
    "request-timeout": (408, "The request body arrived too slowly"),
    "unsupported-media-type": (415, "Unsupported Content-Type"),
    "missing-image-part": (422, "A frame names a multipart part that was not sent"),
    "prior-required": (422, "A geolocation prior is needed to choose references"),
    "no-references": (422, "The reference cache has no reference near the request"),
    "not-localized": (422, "The image could not be localized (the reason is in detail)"),
    "invalid-reference": (422, "The uploaded reference is invalid"),
    "unauthorized": (401, "Missing or unknown API key"),
    "forbidden": (403, "This API key may not use this endpoint"),
    "untrusted-origin": (403, "Key-less development mode serves only loopback, same-origin requests"),
    "not-found": (404, "No such resource"),
    "method-not-allowed": (405, "Method not allowed"),
    "conflict": (409, "The resource already exists"),
    "rate-limited": (429, "This API key sends more batches than its limit; retry after Retry-After seconds"),
    "auth-throttled": (429, "Too many wrong API keys from this address; retry after Retry-After seconds"),
    "overloaded": (503, "The worker pool is saturated; retry later"),
    "deadline-exceeded": (503, "The request did not finish within its deadline"),
    "worker-crashed": (503, "The worker processing the request died; it has been replaced"),
    "not-ready": (503, "The service is starting or its cache is not open"),
    "state-unavailable": (503, "The shared state server (Redis) cannot be reached; retry later"),
    "imports-saturated": (503, "Too many imports are running; retry later"),
    "store-unavailable": (503, "The reference store's database cannot be reached; retry later"),
    "insufficient-storage": (507, "The reference store has no space left; nothing was stored"),
    "job-finished": (409, "The job has already finished"),
    "internal-error": (500, "Unexpected server error"),
}


# An absolute POSIX path of two or more components (not an API route, /v1/...), or a Windows drive path: what a
# file name in an exception text looks like. Redacted from what callers without an admin key see.
_PATH = re.compile(r"(?<![\w:/.])(?!/v\d+/)(?:/[\w.@%+~-]+){2,}/?|\b[A-Za-z]:\\[^\s'\"]+")


def redact(text: str) -> str:
    """``text`` with file paths replaced by ``<path>``."""
    return _PATH.sub("<path>", text)


def problem_type_uri(slug: str) -> str:
    """The stable ``type`` URI of a problem slug."""
    return PROBLEM_BASE + slug


class Problem(Exception):
    """An API error rendered as an RFC 9457 problem document.

    Args:
        slug: a key of :data:`PROBLEM_TYPES` (gives ``type``, ``title`` and the default status).
        detail: human-readable explanation of this occurrence (never image data).
        status: overrides the slug's status.
        errors: optional list of ``{"loc": [...], "msg": str}`` naming offending fields.
        headers: extra response headers (e.g. ``Retry-After``).
        internal: diagnostics for admins and logs only (exception text, a worker's message); never shown to
            a caller without an admin key.
    """

    def __init__(
        self,
        slug: str,
        detail: str,
        *,
        status: int | None = None,
        errors: list[dict[str, Any]] | None = None,
        headers: dict[str, str] | None = None,
        internal: str | None = None,
    ) -> None:
        if slug not in PROBLEM_TYPES:
            raise KeyError(f"unknown problem type {slug!r}")
        super().__init__(detail)
        self.slug = slug
        self.status = status or PROBLEM_TYPES[slug][0]
        self.title = PROBLEM_TYPES[slug][1]
        self.detail = detail
        # A problem body stays small whatever the request held: the first MAX_PROBLEM_ERRORS errors, each with a
        # bounded loc and msg, and the count of all of them (``errors_total``) when some were left out.
        self.errors_total = len(errors) if errors else 0
        self.errors = [_bounded_error(e) for e in errors[:MAX_PROBLEM_ERRORS]] if errors else errors
        self.headers = headers or {}
        self.internal = internal

    def to_dict(self, instance: str | None = None, *, reveal: bool = False) -> dict[str, Any]:
        """The problem document; ``reveal`` (admins only) keeps paths and adds ``internal``."""
        clean = (lambda t: t) if reveal else redact
        body: dict[str, Any] = {
            "type": problem_type_uri(self.slug),
            "title": self.title,
            "status": self.status,
            "detail": clean(self.detail),
        }
        if instance:
            body["instance"] = instance
        if self.errors:
            body["errors"] = [
                {k: clean(v) if k == "msg" and isinstance(v, str) else v for k, v in e.items()} for e in self.errors
            ]
        if self.errors and self.errors_total > len(self.errors):
            body["errors_total"] = self.errors_total
        if reveal and self.internal:
            body["internal"] = self.internal
        return body


MAX_PROBLEM_ERRORS = 20
"""Most ``errors`` entries of one problem document (the rest are counted in ``errors_total``)."""
MAX_ERROR_LOC = 16
"""Most ``loc`` parts of one error entry (deeper ones are cut, ending with ``...``)."""
MAX_ERROR_TEXT = 256
"""Most characters of one error's ``msg`` / ``type`` / ``loc`` part (longer ones are cut)."""


def _bounded_error(e: dict[str, Any]) -> dict[str, Any]:
    """An ``errors`` entry with at most :data:`MAX_ERROR_LOC` loc parts of at most :data:`MAX_ERROR_TEXT`
    characters, and ``msg`` / ``type`` of at most :data:`MAX_ERROR_TEXT` characters (loc parts may echo request
    keys)."""

    def cut(v: Any) -> Any:
        return v[:MAX_ERROR_TEXT] if isinstance(v, str) else v

    out = {k: cut(v) for k, v in e.items() if k != "loc"}
    if "loc" in e:
        loc = [cut(v) if isinstance(v, str | int) else cut(str(v)) for v in list(e["loc"])[:MAX_ERROR_LOC]]
        if len(e["loc"]) > MAX_ERROR_LOC:
            loc.append("...")
        out = {"loc": loc, **out}
    return out


def overloaded(detail: str, retry_after_s: int = 1) -> Problem:
    """503 with ``Retry-After`` (seconds) for a saturated pool."""
    return Problem("overloaded", detail, headers={"Retry-After": str(max(1, int(retry_after_s)))})


def rate_limited(detail: str, retry_after_s: int) -> Problem:
    """429 with ``Retry-After`` (seconds) for an identity over its limits."""
    return Problem("rate-limited", detail, headers={"Retry-After": str(max(1, int(retry_after_s)))})


def problem_response(p: Problem, instance: str | None = None, *, reveal: bool = False) -> JSONResponse:
    """The problem as an ``application/problem+json`` answer with its headers (e.g. ``Retry-After``);
    ``reveal`` only for admin callers (:meth:`Problem.to_dict`)."""
    return JSONResponse(
        p.to_dict(instance, reveal=reveal), status_code=p.status, media_type=PROBLEM_MEDIA_TYPE, headers=p.headers
    )


def store_problem(exc: Exception) -> Problem | None:
    """The problem for a store failure that is not the request's fault, else None: a full disk -> 507
    ``insufficient-storage`` (the write rolled back, no partial file left), the store's database gone -> 503
    ``store-unavailable`` with ``Retry-After``. The detail names no path or host (the log has them)."""
    if isinstance(exc, StorageFullError):
        return Problem(
            "insufficient-storage",
            "no space left in the reference store; nothing of this request was stored",
            internal=str(exc),
        )
    if isinstance(exc, StoreUnavailableError):
        return Problem(
            "store-unavailable",
            "the reference store is unavailable; retry later",
            headers={"Retry-After": "2"},
            internal=str(exc),
        )
    return None


def worker_store_problem(exc_type: str, message: str) -> Problem | None:
    """:func:`store_problem` for a store error raised in a worker process (known there only by its type name)."""
    cls = {c.__name__: c for c in (StorageFullError, StoreUnavailableError)}.get(exc_type)
    return None if cls is None else store_problem(cls(message))
