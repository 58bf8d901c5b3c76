"""App-wide plumbing: every error becomes an RFC 9457 problem answer; every request is counted, timed and
logged (one JSON line, naming the route template and the key identity, never the body or the key).

Error bodies show callers without an admin key no file path and no exception text (:meth:`Problem.to_dict`);
an unexpected exception is logged whole and answered with its type only to admins."""

from __future__ import annotations

import logging
import time
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from reference_cache.errors import StorageFullError, StoreUnavailableError

from .auth import is_admin
from .problems import Problem, problem_response, store_problem
from .state import StateUnavailable

log = logging.getLogger("marloc.api")

KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
"""HTTP methods that get their own metrics label; any other method is counted as ``other``."""


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        if exc.internal:
            log.info("problem", extra={"slug": exc.slug, "internal": exc.internal, "path": request.url.path})
        return problem_response(exc, request.url.path, reveal=is_admin(request))

    @app.exception_handler(StateUnavailable)
    async def _state_unavailable(request: Request, exc: StateUnavailable) -> JSONResponse:
        log.warning("shared state unavailable", extra={"path": request.url.path, "error": str(exc)})
        p = Problem(
            "state-unavailable",
            "the shared state server cannot be reached",
            headers={"Retry-After": str(exc.retry_after_s)},
            internal=str(exc),
        )
        return problem_response(p, request.url.path, reveal=is_admin(request))

    @app.exception_handler(StorageFullError)
    @app.exception_handler(StoreUnavailableError)
    async def _store_failure(request: Request, exc: Exception) -> JSONResponse:
        log.warning("reference store failure", extra={"path": request.url.path, "error": str(exc)})
        p = store_problem(exc)
        assert p is not None
        return problem_response(p, request.url.path, reveal=is_admin(request))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {"loc": list(e.get("loc", [])), "msg": str(e.get("msg", "")), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        first = errors[0] if errors else {"loc": [], "msg": "invalid"}
        p = Problem("invalid-request", f"{'.'.join(map(str, first['loc']))}: {first['msg']}", errors=errors)
        return problem_response(p, request.url.path, reveal=is_admin(request))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        slug = {
            404: "not-found",
            405: "method-not-allowed",
            401: "unauthorized",
            403: "forbidden",
            413: "payload-too-large",
            415: "unsupported-media-type",
            400: "malformed-body",
        }.get(exc.status_code, "invalid-request" if exc.status_code < 500 else "internal-error")
        p = Problem(slug, str(exc.detail), status=exc.status_code, headers=dict(exc.headers or {}))
        return problem_response(p, request.url.path, reveal=is_admin(request))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error", extra={"path": request.url.path})
        return problem_response(unexpected_problem(exc), request.url.path, reveal=is_admin(request))


def unexpected_problem(exc: BaseException) -> Problem:
    """The 500 answer of an unexpected exception: a generic detail; its type and text for admins only."""
    return Problem(
        "internal-error",
        "unexpected server error (logged)",
        internal=f"{type(exc).__name__}: {exc}",
    )


class MetricsMiddleware:
    """Counts, times and logs every request (pure ASGI: it neither buffers nor re-wraps the body stream, so a
    body streams to the routes at the server's speed). Label sets are bounded: the route template (or
    ``unmatched``), a known method (or ``other``), the status."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status: list[int] = []

        async def send_status(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status.append(int(message["status"]))
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        except Exception as exc:  # never let an error escape as a bare 500
            log.exception("unhandled error")
            if status:
                raise
            request = Request(scope)
            await problem_response(unexpected_problem(exc), scope.get("path"), reveal=is_admin(request))(
                scope, receive, send_status
            )
        finally:
            route = scope.get("route")
            path = getattr(route, "path", "unmatched")
            method = scope.get("method", "")
            method = method if method in KNOWN_METHODS else "other"
            code = status[0] if status else 500
            svc = getattr(getattr(scope.get("app"), "state", None), "service", None)
            if svc is not None:
                svc.metrics.requests.inc(path, method, str(code))
                svc.metrics.latency.observe(time.perf_counter() - t0, path, method)
            log.info(
                "request",
                extra={
                    "method": method,
                    "path": path,
                    "status": code,
                    "seconds": round(time.perf_counter() - t0, 4),
                    "identity": (scope.get("state") or {}).get("identity"),
                },
            )


def install_metrics_middleware(app: FastAPI) -> None:
    """Count, time and log every request (outside the request gate, so its refusals are counted too)."""
    app.add_middleware(MetricsMiddleware)
