"""The localization flow behind the localize routes: read the body, decode, choose references, submit to the
worker pool, wait, convert the answer.

Frames: the pipeline runs in a local ENU "work" frame at an origin near the candidate references; answers are
converted to ECEF, to the response's ENU frame and to GeoPose / ARCore EUS by :mod:`service.api.frames`.
The routes (:mod:`service.api.routes.localize`) only authorize and call :func:`prepare`, :func:`submit` and
:func:`finish`.
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fastapi import Request
from starlette.concurrency import run_in_threadpool

from service import geodesy
from service.geometry import Rigid3, rotation_angle_deg
from service.localization.types import BatchResult, FrameResult, FrameStatus, PositionPrior, QueryBatch

from . import API_VERSION, schemas
from .admission import forgive, strike
from .auth import Caller
from .decode import decode_batch, parse_localize_json
from .frames import FrameConverter, geopose_of, pose_out
from .limits import read_multipart
from .pool import DeadlineExceeded, PoolError, PoolSaturated, TaskFailed, WorkerCrashed
from .problems import Problem, worker_store_problem
from .settings import Settings
from .state import DeviceState
from .traffic import entry_from_problem, entry_from_result
from .worker import LocalizeTask

if TYPE_CHECKING:  # annotations only: the service builds the queue, whose jobs call back into this module
    from .service import Service

log = logging.getLogger("marloc.api")

AREA_SNAP_DEG = 0.0025  # grid of the reference-area centre (~280 m of latitude)


@dataclass
class Prepared:
    """A localize request decoded and ready for a worker; ``owner`` is the caller's key identity."""

    owner: str
    req: schemas.LocalizeRequest
    batch: QueryBatch
    records: list[Any]
    work_origin: tuple[float, float, float]
    prior_source: str
    previous_age_s: float | None
    t_arrival: float
    timings: dict[str, float]
    parts: dict[str, bytes] | None = None
    slot: str = ""  # the admitted batch's concurrency slot, when a job carries it (admission.Admission.slot)


async def read_localize(
    request: Request, settings: Settings
) -> tuple[schemas.LocalizeRequest, dict[str, bytes] | None]:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json":
        body = await request.body()  # bounded while read by the request gate (max_body_bytes)
        return parse_localize_json(body), None
    if ctype == "multipart/form-data":
        form = await read_multipart(request, settings.max_frames + 1, settings.max_image_bytes)
        req_json = form.pop("request", [None])[0]
        parts = {name: values[0] for name, values in form.items()}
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


def choose_references(
    svc: Service, req: schemas.LocalizeRequest, batch: QueryBatch, owner: str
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
        # 3 x the stated accuracy, within [prior_min_radius_m, prior_max_radius_m]: a prior of 10^6 m would
        # otherwise be a 3 000 km store query
        radius = min(s.prior_max_radius_m, max(s.prior_min_radius_m, 3.0 * req.prior.horizontal_accuracy_m))
        source = "request"
    elif req.device_id:
        st = svc.state.continuity.get(owner, req.device_id)
        if st is not None:
            age = max(0.0, time.time() - st.updated_at)
            c_ecef = Rigid3.from_qt7(st.ecef_from_device).transform(batch.frames[0].device_from_cam.t[None])[0]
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


async def prepare(request: Request, caller: Caller) -> Prepared:
    svc: Service = request.app.state.service
    t_arrival = time.monotonic()
    t0 = time.perf_counter()
    req, parts = await read_localize(request, svc.settings)
    return await prepare_parsed(svc, caller.identity, req, parts, t_arrival, t0, keep_query=True)


async def prepare_parsed(
    svc: Service,
    owner: str,
    req: schemas.LocalizeRequest,
    parts: dict[str, bytes] | None,
    t_arrival: float,
    t0: float,
    keep_query: bool = False,
) -> Prepared:
    """Decode a parsed request and choose its references (also where a queued job is run: another replica's
    payload); ``t_arrival`` is ``time.monotonic()`` of its arrival, ``t0`` the ``perf_counter()`` of the start
    of reading it."""
    batch = await run_in_threadpool(decode_batch, req, parts, svc.settings)
    t1 = time.perf_counter()
    if keep_query and svc.settings.store_queries_dir is not None:
        await run_in_threadpool(store_query, svc.settings.store_queries_dir, req, parts)
    return await prepare_decoded(svc, owner, req, batch, t_arrival, t1 - t0, parts)


async def prepare_decoded(
    svc: Service,
    owner: str,
    req: schemas.LocalizeRequest,
    batch: QueryBatch,
    t_arrival: float,
    decode_s: float,
    parts: dict[str, bytes] | None = None,
) -> Prepared:
    """The shared last step of :func:`prepare_parsed` for a request already decoded (``/v1``, or another
    protocol such as the OSCP GeoPose route): choose the references and set the batch prior."""
    t1 = time.perf_counter()
    records, origin, source, age = await run_in_threadpool(choose_references, svc, req, batch, owner)
    t2 = time.perf_counter()
    return Prepared(
        owner,
        req,
        batch,
        records,
        origin,
        source,
        age,
        t_arrival,
        {"decode": round(decode_s, 6), "references": round(t2 - t1, 6)},
        parts,
    )


def store_query(root: Path, req: schemas.LocalizeRequest, parts: dict[str, bytes] | None) -> None:
    """Keep the request (only when MARLOC_STORE_QUERIES_DIR is configured)."""
    d = Path(root) / time.strftime("%Y%m%d") / uuid.uuid4().hex
    d.mkdir(parents=True, exist_ok=True)
    (d / "request.json").write_text(req.model_dump_json())
    for name, data in (parts or {}).items():
        (d / Path(name).name).write_bytes(data)


def submit(svc: Service, prep: Prepared, deadline: float | None = None) -> asyncio.Future | None:
    """Queue the batch on this process's pool (None when there is nothing to localize against). Raises 503 when
    saturated. ``deadline``: ``time.monotonic()`` by which it must be done (default: ``deadline_s`` after its
    arrival)."""
    if not prep.records:
        return None
    if deadline is None:
        deadline = prep.t_arrival + svc.settings.deadline_s
    try:
        fut = svc.pool.submit(LocalizeTask(prep.batch, prep.records, prep.work_origin), deadline)
    except PoolSaturated as exc:
        svc.metrics.rejected.inc("saturated")
        raise _overloaded(svc, exc) from None
    except PoolError as exc:  # e.g. PoolUnavailable: no worker can start
        raise pool_problem(svc, exc) from None
    return asyncio.wrap_future(fut)


def _overloaded(svc: Service, exc: PoolSaturated) -> Problem:
    """503 ``overloaded`` with Retry-After; the pool's own words for admins only."""
    return Problem(
        "overloaded",
        "every worker is busy and the queue is full",
        headers={"Retry-After": str(svc.pool.retry_after_s())},
        internal=str(exc),
    )


def pool_problem(svc: Service, exc: PoolError) -> Problem:
    """The problem answer of a pool failure (``exc.slug``; Retry-After when a retry may succeed)."""
    svc.metrics.rejected.inc(exc.slug.replace("-", "_"))
    headers = {"Retry-After": str(svc.pool.retry_after_s())} if exc.transient else {}
    return Problem(exc.slug, str(exc), headers=headers)


async def finish(svc: Service, prep: Prepared, fut: asyncio.Future | None) -> schemas.LocalizeResult:
    """Wait for the worker, convert the answer; the batch's metadata (never images) goes to the recent-batches
    ring buffer either way (:mod:`service.api.traffic`)."""
    try:
        out = await _finish(svc, prep, fut)
    except Problem as p:
        _record(svc, prep, None, p)
        raise
    _record(svc, prep, out, None)
    return out


def _record(svc: Service, prep: Prepared, out: schemas.LocalizeResult | None, problem: Problem | None) -> None:
    arrived_at = time.time() - (time.monotonic() - prep.t_arrival)
    try:
        if out is not None:
            entry = entry_from_result(out.model_dump(mode="json"), prep.owner, prep.req.device_id, arrived_at)
        else:
            entry = entry_from_problem(problem.to_dict(), prep.owner, prep.req.device_id, prep.req.query_id,
                                       [f.image_id for f in prep.batch.frames], arrived_at)
        svc.state.recent.append(entry)
    except Exception:  # the traffic view must never cost an answer
        log.exception("recording the batch for the console failed")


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
                "deadline-exceeded",
                f"the batch did not finish within its deadline of {svc.settings.deadline_s:g} s",
                headers={"Retry-After": str(svc.pool.retry_after_s())},
                internal=str(exc),
            ) from None
        except WorkerCrashed as exc:
            svc.metrics.rejected.inc("worker_crashed")
            # A strike against the batch's identity: it is refused (429) for a doubling back-off, and this answer's
            # Retry-After says how long.
            wait = await strike(svc, prep.owner)
            raise Problem(
                "worker-crashed",
                "the worker running this batch died; it has been replaced",
                headers={"Retry-After": str(wait)},
                internal=str(exc),
            ) from None
        except PoolSaturated as exc:
            raise _overloaded(svc, exc) from None
        except TaskFailed as exc:
            log.error("pipeline error", extra={"exc_type": exc.exc_type, "error": exc.message})
            store_p = worker_store_problem(exc.exc_type, exc.message)
            if store_p is not None:  # the worker's store is full / unreachable: not the batch's fault
                raise store_p from None
            if exc.exc_type in ("ValueError", "CameraError"):
                raise Problem("invalid-request", f"the batch cannot be localized: {exc.message}") from None
            raise Problem(
                "internal-error", "the pipeline failed (logged)", internal=f"{exc.exc_type}: {exc.message}"
            ) from None
        except PoolError as exc:  # the batch could not be handed over or read back, or the pool failed
            raise pool_problem(svc, exc) from None
        await forgive(svc, prep.owner)
        svc.batch_served(result)
    t_conv = time.perf_counter()
    out = to_response(svc, prep, result)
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
    fc = result.diagnostics.get("feature_cache") if isinstance(result.diagnostics, dict) else None
    if fc:
        m.feature_cache.inc("hit", amount=float(fc.get("hits", 0)))
        m.feature_cache.inc("miss", amount=float(fc.get("misses", 0)))
    return out


def _unlocalized(image_id: str) -> FrameResult:
    return FrameResult(image_id=image_id, status=FrameStatus.NO_CANDIDATES, reason="no reference near the request")


def _attribution(rec: Any) -> dict[str, Any]:
    """A reference's attribution as results show it: its own fields, its source, and Mapillary's licence."""
    out = {**rec.attribution, "source": rec.source, "source_id": rec.source_id}
    if rec.source == "mapillary":
        out.setdefault("license", "CC-BY-SA-4.0")
    return out


def _response_origin(prep: Prepared, result: BatchResult) -> tuple[tuple[float, float, float], str]:
    """The response's ENU origin (lat, lon, h) and its source: as asked, else the reference with most inliers,
    else the work origin (the references' centroid)."""
    req = prep.req
    if req.enu_origin is not None:
        return (req.enu_origin.lat, req.enu_origin.lon, req.enu_origin.h), "request"
    if result.references_used:
        best = max(sorted(result.references_used), key=lambda k: result.references_used[k])
        r = next((rec for rec in prep.records if rec.id == best), None)
        if r is not None:
            return (r.lat, r.lon, r.h), "best_reference"
    return prep.work_origin, "references_centroid"


def _frames_out(result: BatchResult, conv: FrameConverter | None) -> list[schemas.FrameOut]:
    """Each frame's answer; a claim's pose as ecef_from_cam / enu_from_cam / GeoPose (cam_from_world inverted)."""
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
    return frames


def _remember_device(svc: Service, prep: Prepared, ecef_from_device: Rigid3) -> tuple[float, float] | None:
    """Store the device's answer (``ecef_from_device``) for continuity; the change from its previous answer
    (metres, at the first camera's device offset; degrees), None without a previous one."""
    req = prep.req
    e = ecef_from_device
    change: tuple[float, float] | None = None
    prev = svc.state.continuity.get(prep.owner, req.device_id)
    if prev is not None:
        prev_e = Rigid3.from_qt7(prev.ecef_from_device)
        c0 = prep.batch.frames[0].device_from_cam.t
        change = (
            float(np.linalg.norm(e.transform(c0[None])[0] - prev_e.transform(c0[None])[0])),
            rotation_angle_deg(e.R @ prev_e.R.T),
        )
    svc.state.continuity.put(
        prep.owner,
        req.device_id,
        DeviceState(
            ecef_from_device=tuple(float(v) for v in e.to_qt7()),  # type: ignore[arg-type]
            updated_at=time.time(),
            first_cam_device=tuple(float(v) for v in prep.batch.frames[0].device_from_cam.t),  # type: ignore[arg-type]
        ),
    )
    return change


def _references_used(result: BatchResult, recs: dict[str, Any]) -> list[schemas.ReferenceUsed]:
    """The references that gave inliers, most first (ties by id), with position and attribution."""
    out = []
    for rid, n in sorted(result.references_used.items(), key=lambda kv: (-kv[1], kv[0])):
        r = recs.get(rid)
        out.append(
            schemas.ReferenceUsed(
                ref_id=rid,
                num_inliers=int(n),
                position=schemas.Geodetic(lat=r.lat, lon=r.lon, h=r.h) if r is not None else None,
                attribution=_attribution(r) if r is not None else {},
            )
        )
    return out


_CONTINUITY_NOTE = {
    "previous_batch": "reference search centred on the position predicted from this device's "
    "previous "
    "answer; poses are from this batch's own correspondences",
    "request": "the request's own prior was used",
    "none": "no previous answer for this device",
}


def _continuity(prep: Prepared, change: tuple[float, float] | None) -> schemas.Continuity | None:
    """The continuity block of a request that names its device (None otherwise)."""
    if not prep.req.device_id:
        return None
    return schemas.Continuity(
        device_id=prep.req.device_id,
        prior_source=prep.prior_source,  # type: ignore[arg-type]
        previous_batch_age_s=prep.previous_age_s,
        change_from_previous_m=change[0] if change else None,
        change_from_previous_deg=change[1] if change else None,
        answered_on_own_evidence=True,
        note=_CONTINUITY_NOTE[prep.prior_source],
    )


def to_response(svc: Service, prep: Prepared, result: BatchResult) -> schemas.LocalizeResult:
    """The ``LocalizeResult`` of a finished batch: poses in ECEF / ENU; a named device's answer remembered."""
    req = prep.req
    recs = {r.id: r for r in prep.records}
    origin, origin_source = _response_origin(prep, result)
    have_origin = bool(prep.records) or req.enu_origin is not None
    conv = FrameConverter(prep.work_origin if prep.records else origin, origin) if have_origin else None
    frames = _frames_out(result, conv)
    ecef_dev = enu_dev = None
    change: tuple[float, float] | None = None
    if result.world_from_device is not None and conv is not None:
        e = conv.ecef(result.world_from_device)
        ecef_dev, enu_dev = pose_out(e), pose_out(conv.enu(e))
        if req.device_id:
            change = _remember_device(svc, prep, e)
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
        references_used=_references_used(result, recs),
        timings={},
        config_hash=result.config_hash,
        config=result.config,
        versions={"api": API_VERSION, **info.get("versions", {})},
        continuity=_continuity(prep, change),
        notes=[
            f"reference {k.get('ref_id')} skipped: {k.get('reason')}"
            for k in result.diagnostics.get("skipped_references", [])
            if isinstance(k, dict)
        ],
    )
