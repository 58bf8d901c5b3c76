"""The FastAPI app: ``create_app(settings)``.

Routes (all documented in ``openapi.yaml``): ``POST /v1/localize``, ``POST /v1/localize/jobs``,
``GET /v1/localize/jobs/{job_id}``, the admin routes under ``/v1/admin/``, ``GET /healthz``, ``GET /readyz``,
``GET /metrics``. Errors are RFC 9457 problem documents (:mod:`service.api.problems`).

Frames: the pipeline runs in a local ENU "work" frame at an origin near the candidate references; answers are
converted to ECEF, to the response's ENU frame and to GeoPose / ARCore EUS by :mod:`service.api.frames`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import geodesy
from service.localization.geometry import rotation_angle_deg
from service.localization.types import BatchResult, FrameResult, FrameStatus, PositionPrior, QueryBatch

from . import API_VERSION, schemas
from .auth import Role, require_client
from .continuity import ContinuityStore
from .decode import decode_batch, parse_localize_json
from .frames import FrameConverter, geopose_of, pose_out
from .jobs import JobStore
from .metrics import Metrics
from .pool import DeadlineExceeded, PoolSaturated, TaskFailed, WorkerCrashed, WorkerPool, WorkerSpec
from .problems import PROBLEM_MEDIA_TYPE, Problem
from .settings import Settings

log = logging.getLogger("marloc.api")

Client = Annotated[Role, Depends(require_client)]
AREA_SNAP_DEG = 0.0025  # grid of the reference-area centre (~280 m of latitude)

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


@dataclass
class Prepared:
    """A localize request decoded and ready for a worker."""

    req: schemas.LocalizeRequest
    batch: QueryBatch
    records: list[Any]
    work_origin: tuple[float, float, float]
    prior_source: str
    previous_age_s: float | None
    t_arrival: float
    timings: dict[str, float]


def problem_response(p: Problem, instance: str | None = None) -> JSONResponse:
    return JSONResponse(p.to_dict(instance), status_code=p.status, media_type=PROBLEM_MEDIA_TYPE, headers=p.headers)


# ---------------------------------------------------------------------------------------- service state


class Service:
    """Everything the routes share: settings, pool, stores, metrics."""

    def __init__(self, settings: Settings, start_pool: bool = True) -> None:
        from .references import open_store

        self.settings = settings
        self.metrics = Metrics()
        self.jobs = JobStore(settings.job_ttl_s)
        self.continuity = ContinuityStore(settings.continuity_ttl_s)
        self.store = open_store(settings.cache_dir)
        cv_threads = max(1, (os.cpu_count() or 1) // settings.workers)
        self.pool = WorkerPool(
            WorkerSpec(
                "service.api.worker:make_handler",
                {
                    "cache_dir": str(settings.cache_dir),
                    "pipeline_config": settings.pipeline_config,
                    "pipeline_overrides": settings.pipeline_overrides,
                    "cv_threads": cv_threads,
                    "feature_cache_mb": settings.worker_feature_cache_mb,
                },
            ),
            n_workers=settings.workers,
            queue_size=int(settings.queue_size or 1),
        )
        m = self.metrics
        m.add_gauge("marloc_queue_depth", "Batches waiting for a worker", lambda: self.pool.queue_depth)
        m.add_gauge("marloc_workers_busy", "Workers running a batch", lambda: self.pool.busy)
        m.add_gauge("marloc_workers", "Worker processes configured", lambda: self.pool.n_workers)
        m.add_gauge("marloc_worker_restarts_total", "Workers replaced (crash or deadline)", lambda: self.pool.restarts)
        m.add_gauge("marloc_jobs", "Jobs held in memory", lambda: len(self.jobs))
        self.background_tasks: set[asyncio.Task] = set()
        self._backend: Any = None
        if start_pool:
            self.pool.start()

    def feature_backend(self) -> Any:
        """The pipeline's feature backend in this process (built on first use: uploads extract features)."""
        if self._backend is None:
            from service.localization.features.registry import get_backend
            from service.localization.pipeline import load_config

            cfg = load_config(self.settings.pipeline_config, self.settings.pipeline_overrides)
            self._backend = get_backend(cfg.features.backend, cfg.features.options)
        return self._backend

    def store_count(self) -> int:
        return self.store.count()

    def store_near(self, lat: float, lon: float, radius_m: float) -> list[Any]:
        """References within ``radius_m`` of (lat, lon), nearest first, at most
        max_references_without_prior."""
        return self.store.query_radius(lat, lon, radius_m, limit=self.settings.max_references_without_prior).records

    def store_all(self) -> list[Any]:
        return self.store.list(limit=self.settings.max_references_without_prior).records

    def worker_info(self) -> dict[str, Any]:
        """What a loaded worker reported (versions, feature key, config and its hash); {} before any loaded."""
        return self.pool.loaded_info()

    def close(self) -> None:
        self.pool.close()
        with contextlib.suppress(Exception):
            self.store.close()


# ---------------------------------------------------------------------------------------- the app


def create_app(settings: Settings | None = None, start_pool: bool = True) -> FastAPI:
    """The API app. ``start_pool=False`` builds it without worker processes (OpenAPI generation only)."""
    settings = settings or Settings.from_env()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if not hasattr(app.state, "service"):
            app.state.service = Service(settings, start_pool=start_pool)
        try:
            yield
        finally:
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
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.settings = settings
    _install_error_handlers(app)
    _install_metrics_middleware(app)
    _install_routes(app)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _svc(request: Request) -> Service:
    return request.app.state.service


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(exc, request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {"loc": list(e.get("loc", [])), "msg": str(e.get("msg", "")), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        first = errors[0] if errors else {"loc": [], "msg": "invalid"}
        p = Problem("invalid-request", f"{'.'.join(map(str, first['loc']))}: {first['msg']}", errors=errors)
        return problem_response(p, request.url.path)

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
        return problem_response(p, request.url.path)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error", extra={"path": request.url.path})
        return problem_response(Problem("internal-error", f"{type(exc).__name__}"), request.url.path)


def _install_metrics_middleware(app: FastAPI) -> None:
    @app.middleware("http")
    async def _metrics(request: Request, call_next):  # type: ignore[no-untyped-def]
        t0 = time.perf_counter()
        settings: Settings = request.app.state.settings
        cl = request.headers.get("content-length")
        if cl is not None and cl.isdigit() and int(cl) > settings.max_body_bytes:
            response: Response = problem_response(
                Problem("payload-too-large", f"body of {cl} bytes exceeds {settings.max_body_bytes}"),
                request.url.path,
            )
        else:
            try:
                response = await call_next(request)
            except Exception as exc:  # never let an error escape as a bare 500
                log.exception("unhandled error")
                response = problem_response(Problem("internal-error", type(exc).__name__), request.url.path)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        svc = getattr(request.app.state, "service", None)
        if svc is not None:
            svc.metrics.requests.inc(path, request.method, str(response.status_code))
            svc.metrics.latency.observe(time.perf_counter() - t0, path, request.method)
        log.info(
            "request",
            extra={
                "method": request.method,
                "path": path,
                "status": response.status_code,
                "seconds": round(time.perf_counter() - t0, 4),
            },
        )
        return response


# ---------------------------------------------------------------------------------------- localize


async def _read_localize(
    request: Request, settings: Settings
) -> tuple[schemas.LocalizeRequest, dict[str, bytes] | None]:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json":
        body = await request.body()
        if len(body) > settings.max_body_bytes:
            raise Problem("payload-too-large", f"body exceeds {settings.max_body_bytes} bytes")
        return parse_localize_json(body), None
    if ctype == "multipart/form-data":
        try:
            form = await request.form(
                max_files=settings.max_frames + 1,
                max_fields=settings.max_frames + 8,
                max_part_size=settings.max_image_bytes,
            )
        except Exception as exc:  # malformed multipart (python-multipart / starlette errors)
            raise Problem("malformed-body", f"cannot parse the multipart body: {exc}") from None
        parts: dict[str, bytes] = {}
        req_json: bytes | None = None
        for name, value in form.multi_items():
            if isinstance(value, str):
                data = value.encode()
            else:
                data = await value.read()
                if len(data) > settings.max_image_bytes:
                    raise Problem("payload-too-large", f"part {name!r} exceeds {settings.max_image_bytes} bytes")
            if name == "request":
                req_json = data
            else:
                parts[name] = data
        if req_json is None:
            raise Problem(
                "invalid-request",
                "the multipart body has no 'request' part (the JSON LocalizeRequest)",
                errors=[{"loc": ["body", "request"], "msg": "required"}],
            )
        return parse_localize_json(req_json), parts
    raise Problem(
        "unsupported-media-type",
        f"Content-Type {ctype or '(none)'!r}; use application/json or multipart/form-data",
    )


def _choose_references(
    svc: Service, req: schemas.LocalizeRequest, batch: QueryBatch
) -> tuple[list[Any], tuple[float, float, float], str, float | None]:
    """Candidate references, the work ENU origin, the prior's source and the continuity age. Sets
    batch.prior."""
    s = svc.settings
    prior_geo: tuple[float, float, float | None] | None = None
    radius = s.prior_min_radius_m
    source = "none"
    age: float | None = None
    if req.prior is not None:
        prior_geo = (req.prior.lat, req.prior.lon, req.prior.h)
        radius = max(s.prior_min_radius_m, 3.0 * req.prior.horizontal_accuracy_m)
        source = "request"
    elif req.device_id:
        st = svc.continuity.get(req.device_id)
        if st is not None:
            age = time.monotonic() - st.updated_at
            c_ecef = st.ecef_from_device.transform(batch.frames[0].device_from_cam.t[None])[0]
            g = geodesy.geodetic_from_ecef(c_ecef)
            prior_geo = (float(g[0]), float(g[1]), float(g[2]))
            moved = float(np.linalg.norm(batch.frames[0].device_from_cam.t - np.asarray(st.first_cam_device)))
            radius = s.continuity_radius_m + 0.1 * moved
            source = "previous_batch"
    if prior_geo is not None:
        # The candidate set is the references of the area (a disc around the prior snapped to a ~250 m grid, so
        # successive batches share one set and the pipeline's per-set index stays warm); the pipeline's own
        # spatial filter then applies the prior's tight radius.
        lat_c = round(prior_geo[0] / AREA_SNAP_DEG) * AREA_SNAP_DEG
        lon_c = round(prior_geo[1] / AREA_SNAP_DEG) * AREA_SNAP_DEG
        records = svc.store_near(
            max(-90.0, min(90.0, lat_c)), max(-180.0, min(180.0, lon_c)), max(radius, s.reference_area_m)
        )
    else:
        n = svc.store_count()
        if n > s.max_references_without_prior:
            raise Problem(
                "prior-required",
                f"the cache holds {n} references; send a geolocation prior (lat, lon, "
                "horizontal_accuracy_m) to choose among them",
            )
        records = svc.store_all()
    if not records:
        return [], (0.0, 0.0, 0.0), source, age
    geo = np.array([[r.lat, r.lon, r.h] for r in records])
    # The work origin is the reference nearest the centroid of the candidates: a point of the data, and the same
    # for the same reference set (the pipeline keeps per-set indices warm, with centres in the work frame).
    c = geodesy.ecef_from_geodetic(geo[:, 0], geo[:, 1], geo[:, 2])
    k = int(np.argmin(np.linalg.norm(c - c.mean(axis=0), axis=1)))
    origin = (float(geo[k, 0]), float(geo[k, 1]), float(geo[k, 2]))
    if prior_geo is not None:
        h = prior_geo[2] if prior_geo[2] is not None else float(np.median(geo[:, 2]))
        p = geodesy.enu_from_geodetic(np.array([prior_geo[0], prior_geo[1], h]), origin)
        batch.prior = PositionPrior(world_position=p, radius_m=radius)
    return records, origin, source, age


async def _prepare(request: Request) -> Prepared:
    svc = _svc(request)
    t_arrival = time.monotonic()
    t0 = time.perf_counter()
    req, parts = await _read_localize(request, svc.settings)
    batch = await run_in_threadpool(decode_batch, req, parts, svc.settings)
    t1 = time.perf_counter()
    if svc.settings.store_queries_dir is not None:
        await run_in_threadpool(_store_query, svc.settings.store_queries_dir, req, parts)
    records, origin, source, age = await run_in_threadpool(_choose_references, svc, req, batch)
    t2 = time.perf_counter()
    return Prepared(
        req,
        batch,
        records,
        origin,
        source,
        age,
        t_arrival,
        {"decode": round(t1 - t0, 6), "references": round(t2 - t1, 6)},
    )


def _store_query(root: Path, req: schemas.LocalizeRequest, parts: dict[str, bytes] | None) -> None:
    """Keep the request (only when MARLOC_STORE_QUERIES_DIR is configured)."""
    d = Path(root) / time.strftime("%Y%m%d") / uuid.uuid4().hex
    d.mkdir(parents=True, exist_ok=True)
    (d / "request.json").write_text(req.model_dump_json())
    for name, data in (parts or {}).items():
        (d / Path(name).name).write_bytes(data)


def _submit(svc: Service, prep: Prepared) -> asyncio.Future | None:
    """Queue the batch (None when there is nothing to localize against). Raises 503 when saturated."""
    from .worker import LocalizeTask

    if not prep.records:
        return None
    deadline = prep.t_arrival + svc.settings.deadline_s
    try:
        fut = svc.pool.submit(LocalizeTask(prep.batch, prep.records, prep.work_origin), deadline)
    except PoolSaturated as exc:
        svc.metrics.rejected.inc("saturated")
        raise Problem("overloaded", str(exc), headers={"Retry-After": str(svc.pool.retry_after_s())}) from None
    return asyncio.wrap_future(fut)


async def _finish(svc: Service, prep: Prepared, fut: asyncio.Future | None) -> schemas.LocalizeResult:
    t_q = time.perf_counter()
    if fut is None:
        result = BatchResult(
            frames=[_unlocalized(f.image_id) for f in prep.batch.frames],
            world_from_device=None,
            status="no_references",
            reason="the reference cache has no reference image near this request",
        )
        info: dict[str, Any] = svc.worker_info()
        result.config = info.get("config", {})
        result.config_hash = info.get("config_hash", "")
    else:
        try:
            result = await fut
        except DeadlineExceeded as exc:
            svc.metrics.rejected.inc("deadline")
            raise Problem(
                "deadline-exceeded", str(exc), headers={"Retry-After": str(svc.pool.retry_after_s())}
            ) from None
        except WorkerCrashed as exc:
            svc.metrics.rejected.inc("worker_crashed")
            raise Problem("worker-crashed", str(exc), headers={"Retry-After": "1"}) from None
        except PoolSaturated as exc:
            raise Problem("overloaded", str(exc), headers={"Retry-After": str(svc.pool.retry_after_s())}) from None
        except TaskFailed as exc:
            log.error("pipeline error", extra={"exc_type": exc.exc_type, "error": exc.message})
            if exc.exc_type in ("ValueError", "CameraError"):
                raise Problem("invalid-request", f"the batch cannot be localized: {exc.message}") from None
            raise Problem("internal-error", f"the pipeline failed: {exc.exc_type}") from None
    t_conv = time.perf_counter()
    out = _to_response(svc, prep, result)
    timings = dict(result.timings)
    pipeline_total = timings.pop("total", None)
    if pipeline_total is not None:
        timings["pipeline"] = pipeline_total
    timings.update(prep.timings)
    timings["queue_and_run"] = round(t_conv - t_q, 6)
    timings["convert"] = round(time.perf_counter() - t_conv, 6)
    timings["total"] = round(time.monotonic() - prep.t_arrival, 6)
    out.timings = timings
    m = svc.metrics
    for k, v in timings.items():
        m.stage.observe(float(v), k)
    for f in out.frames:
        m.frames.inc(f.status)
    m.batches.inc("localized" if out.ecef_from_device is not None else "not_localized")
    return out


def _unlocalized(image_id: str) -> FrameResult:
    return FrameResult(image_id=image_id, status=FrameStatus.NO_CANDIDATES, reason="no reference near the request")


def _attribution(rec: Any) -> dict[str, Any]:
    """A reference's attribution as results show it: its own fields, its source, and Mapillary's licence."""
    out = {**rec.attribution, "source": rec.source, "source_id": rec.source_id}
    if rec.source == "mapillary":
        out.setdefault("license", "CC-BY-SA-4.0")
    return out


def _to_response(svc: Service, prep: Prepared, result: BatchResult) -> schemas.LocalizeResult:
    req = prep.req
    recs = {r.id: r for r in prep.records}
    # The response's ENU origin: as asked, else the reference with most inliers, else the work origin.
    origin_source = "request"
    if req.enu_origin is not None:
        origin = (req.enu_origin.lat, req.enu_origin.lon, req.enu_origin.h)
    elif result.references_used:
        best = max(sorted(result.references_used), key=lambda k: result.references_used[k])
        r = recs.get(best)
        origin = (r.lat, r.lon, r.h) if r is not None else prep.work_origin
        origin_source = "best_reference" if r is not None else "references_centroid"
    else:
        origin, origin_source = prep.work_origin, "references_centroid"
    have_origin = bool(prep.records) or req.enu_origin is not None
    conv = FrameConverter(prep.work_origin if prep.records else origin, origin) if have_origin else None
    frames: list[schemas.FrameOut] = []
    for fr in result.frames:
        fo = schemas.FrameOut(
            image_id=fr.image_id, status=fr.status.value, reason=fr.reason, num_inliers=int(fr.num_inliers)
        )
        if fr.status.is_claim and fr.cam_from_world is not None and conv is not None:
            e = conv.ecef(fr.cam_from_world.inverse())
            fo.ecef_from_cam = pose_out(e)
            fo.enu_from_cam = pose_out(conv.enu(e))
            fo.geopose, fo.arcore = geopose_of(e)
            fo.accuracy = schemas.Accuracy(position_m=fr.accuracy_m, orientation_deg=fr.accuracy_deg)
        frames.append(fo)
    ecef_dev = enu_dev = None
    change: tuple[float, float] | None = None
    if result.world_from_device is not None and conv is not None:
        e = conv.ecef(result.world_from_device)
        ecef_dev, enu_dev = pose_out(e), pose_out(conv.enu(e))
        if req.device_id:
            prev = svc.continuity.get(req.device_id)
            if prev is not None:
                c0 = prep.batch.frames[0].device_from_cam.t
                change = (
                    float(np.linalg.norm(e.transform(c0[None])[0] - prev.ecef_from_device.transform(c0[None])[0])),
                    rotation_angle_deg(e.R @ prev.ecef_from_device.R.T),
                )
            svc.continuity.put(req.device_id, e, tuple(float(v) for v in prep.batch.frames[0].device_from_cam.t))
    refs_used = []
    for rid, n in sorted(result.references_used.items(), key=lambda kv: (-kv[1], kv[0])):
        r = recs.get(rid)
        refs_used.append(
            schemas.ReferenceUsed(
                ref_id=rid,
                num_inliers=int(n),
                position=schemas.Geodetic(lat=r.lat, lon=r.lon, h=r.h) if r is not None else None,
                attribution=_attribution(r) if r is not None else {},
            )
        )
    continuity = None
    if req.device_id:
        note = {
            "previous_batch": "reference search centred on the position predicted from this device's "
            "previous "
            "answer; poses are from this batch's own correspondences",
            "request": "the request's own prior was used",
            "none": "no previous answer for this device",
        }
        continuity = schemas.Continuity(
            device_id=req.device_id,
            prior_source=prep.prior_source,  # type: ignore[arg-type]
            previous_batch_age_s=prep.previous_age_s,
            change_from_previous_m=change[0] if change else None,
            change_from_previous_deg=change[1] if change else None,
            answered_on_own_evidence=True,
            note=note[prep.prior_source],
        )
    info = svc.worker_info()
    return schemas.LocalizeResult(
        query_id=req.query_id if req.query_id is not None else result.query_id,
        status=result.status,
        reason=result.reason,
        num_frames=len(frames),
        num_localized=sum(1 for f in result.frames if f.status.is_claim),
        enu_origin=schemas.EnuOrigin(lat=origin[0], lon=origin[1], h=origin[2], source=origin_source)  # type: ignore[arg-type]
        if have_origin
        else None,
        frames=frames,
        ecef_from_device=ecef_dev,
        enu_from_device=enu_dev,
        references_used=refs_used,
        timings={},
        config_hash=result.config_hash,
        config=result.config,
        versions={"api": API_VERSION, **info.get("versions", {})},
        continuity=continuity,
    )


# ---------------------------------------------------------------------------------------- routes


def _install_routes(app: FastAPI) -> None:  # noqa: C901 - a flat list of routes
    from . import admin

    @app.get("/healthz", response_model=schemas.Health, tags=["health"], summary="Liveness")
    async def healthz() -> schemas.Health:
        return schemas.Health(status="ok")

    @app.get(
        "/readyz",
        response_model=schemas.Readiness,
        tags=["health"],
        summary="Readiness: models loaded, cache open",
        responses={503: {"description": "Not ready", "model": schemas.Readiness}},
    )
    async def readyz(request: Request) -> JSONResponse:
        svc = _svc(request)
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

    @app.get(
        "/metrics",
        tags=["health"],
        summary="Prometheus metrics (text format 0.0.4)",
        response_class=PlainTextResponse,
        responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
    )
    async def metrics(request: Request) -> PlainTextResponse:
        return PlainTextResponse(_svc(request).metrics.render(), media_type="text/plain; version=0.0.4")

    @app.post(
        f"/{API_VERSION}/localize",
        response_model=schemas.LocalizeResult,
        tags=["localize"],
        summary="Localize one batch of posed frames (synchronous)",
        openapi_extra={"requestBody": LOCALIZE_BODY},
        responses=PROBLEM_RESPONSES,
    )
    async def localize(request: Request, _: Client) -> schemas.LocalizeResult:
        svc = _svc(request)
        prep = await _prepare(request)
        fut = _submit(svc, prep)
        return await _finish(svc, prep, fut)

    @app.post(
        f"/{API_VERSION}/localize/jobs",
        status_code=202,
        response_model=schemas.JobAccepted,
        tags=["localize"],
        summary="Localize one batch asynchronously",
        openapi_extra={"requestBody": LOCALIZE_BODY},
        responses=PROBLEM_RESPONSES,
    )
    async def localize_job(request: Request, _: Client) -> JSONResponse:
        svc = _svc(request)
        prep = await _prepare(request)
        fut = _submit(svc, prep)
        job = svc.jobs.create("localize")

        async def run() -> None:
            svc.jobs.update(job.job_id, status="running")
            try:
                res = await _finish(svc, prep, fut)
                svc.jobs.update(job.job_id, status="succeeded", result=res)
            except Problem as p:
                svc.jobs.update(job.job_id, status="failed", error=p.to_dict())
            except Exception as exc:  # recorded on the job, never lost
                log.exception("job failed")
                svc.jobs.update(
                    job.job_id, status="failed", error=Problem("internal-error", type(exc).__name__).to_dict()
                )

        task = asyncio.get_running_loop().create_task(run())
        svc.background_tasks.add(task)
        task.add_done_callback(svc.background_tasks.discard)
        url = f"/{API_VERSION}/localize/jobs/{job.job_id}"
        body = schemas.JobAccepted(
            job_id=job.job_id, status="queued", status_url=url, result_ttl_s=svc.settings.job_ttl_s
        )
        return JSONResponse(body.model_dump(), status_code=202, headers={"Location": url})

    @app.get(
        f"/{API_VERSION}/localize/jobs/{{job_id}}",
        response_model=schemas.LocalizeJob,
        tags=["localize"],
        summary="State and result of an asynchronous localization",
        responses=PROBLEM_RESPONSES,
    )
    async def get_localize_job(request: Request, job_id: str, _: Client) -> schemas.LocalizeJob:
        svc = _svc(request)
        job = svc.jobs.get(job_id, "localize")
        if job is None:
            raise Problem(
                "not-found",
                f"no job {job_id!r} (unknown, or expired {svc.settings.job_ttl_s:.0f} s after "
                "it finished; jobs do not survive a restart)",
            )
        return schemas.LocalizeJob(
            job_id=job.job_id,
            status=job.status,
            created_at=job.created_at,  # type: ignore[arg-type]
            finished_at=job.finished_at,
            expires_at=job.expires_at(svc.settings.job_ttl_s),
            result=job.result,
            error=schemas.ProblemDetails(**job.error) if job.error else None,
        )

    admin.install(app, PROBLEM_RESPONSES)


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI document, with the request models that routes read by hand added to the components."""
    if app.openapi_schema:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi
    from pydantic.json_schema import models_json_schema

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
        ],
        ref_template="#/components/schemas/{model}",
    )
    comps = doc.setdefault("components", {}).setdefault("schemas", {})
    for name, sch in defs.get("$defs", {}).items():
        comps.setdefault(name, sch)
    app.openapi_schema = doc
    return doc
