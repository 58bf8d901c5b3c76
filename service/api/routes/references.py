"""Admin routes over the reference cache (``/v1/admin/references``): upload, batch upload, list by bbox or
radius, get, delete (imports: :mod:`service.api.routes.imports`). Every route needs an admin key (401 without a
valid key, 403 for a client key)."""

from __future__ import annotations

import base64
import binascii
import json
import logging
from typing import Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from reference_cache.errors import ImageRejectedError, ReferenceCacheError
from reference_cache.images import ImageLimits, inspect_image
from reference_cache.ingest import ingest_batch, ingest_upload

from .. import API_VERSION, schemas
from ..auth import AdminCaller
from ..decode import problem_from_validation
from ..limits import read_multipart
from ..problems import Problem, store_problem
from ..references import record_out
from .common import PROBLEM_RESPONSES, svc_of

log = logging.getLogger("marloc.api.admin")

Admin = AdminCaller
PREFIX = f"/{API_VERSION}/admin"
router = APIRouter()

UPLOAD_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/ReferenceUpload"}},
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["metadata", "image"],
                "properties": {
                    "metadata": {
                        "type": "string",
                        "description": "ReferenceUpload as JSON (without image_base64).",
                    },
                    "image": {"type": "string", "format": "binary", "description": "The JPEG/PNG image."},
                },
            },
            "encoding": {"metadata": {"contentType": "application/json"}},
        },
    },
}

BATCH_BODY = {
    "required": True,
    "content": {
        "application/json": {
            "schema": {
                "type": "object",
                "required": ["references"],
                "properties": {
                    "references": {
                        "type": "array",
                        "items": {"$ref": "#/components/schemas/ReferenceUpload"},
                        "maxItems": 1000,
                    }
                },
                "additionalProperties": False,
            }
        },
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["manifest"],
                "properties": {
                    "manifest": {
                        "type": "string",
                        "description": "JSON array of ReferenceUpload, each naming its image_part.",
                    }
                },
                "additionalProperties": {"type": "string", "format": "binary"},
            },
            "encoding": {"manifest": {"contentType": "application/json"}},
        },
    },
}

MAX_BATCH = 1000


def reference_problem(exc: ReferenceCacheError, prefix: list[Any] | None = None) -> Problem:
    """A problem for a refused reference: image errors by kind, metadata errors with the field; a full or
    unreachable store is not the reference's fault (507 / 503, :func:`~service.api.problems.store_problem`)."""
    p = store_problem(exc)
    if p is not None:
        log.warning("reference store failure", extra={"error": str(exc)})
        return p
    field = getattr(exc, "field", "")
    loc = [*(prefix or ["body"]), *(field.split(".") if field else [])]
    errors = [{"loc": loc, "msg": getattr(exc, "message", str(exc)), "code": exc.code}]
    if isinstance(exc, ImageRejectedError):
        slug = {
            "image_too_large": "payload-too-large",
            "unsupported_image_format": "unsupported-media-type",
        }.get(exc.code, "invalid-image")
        return Problem(slug, str(exc), errors=errors)
    if exc.code == "image_size_mismatch":
        return Problem("image-size-mismatch", str(exc), errors=errors)
    return Problem("invalid-reference", str(exc), errors=errors)


def check_image(meta: schemas.ReferenceUpload, image: bytes, limits: ImageLimits, loc: list[Any]) -> None:
    """Header-only checks of an uploaded image (format, size limits, pixel size = camera size)."""
    try:
        info = inspect_image(image, limits)
    except ImageRejectedError as exc:
        raise reference_problem(exc, loc) from None
    if (info.width, info.height) != (meta.camera.width, meta.camera.height):
        raise Problem(
            "image-size-mismatch",
            f"the image is {info.width}x{info.height} px but the camera says {meta.camera.width}x{meta.camera.height}",
            errors=[{"loc": [*loc, "camera"], "msg": f"image is {info.width}x{info.height}"}],
        )


def _parse_json(data: bytes, what: str) -> Any:
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise Problem("malformed-body", f"{what} is not JSON: {type(exc).__name__}") from None


def _upload_model(raw: Any, loc: list[Any]) -> schemas.ReferenceUpload:
    try:
        return schemas.ReferenceUpload.model_validate(raw)
    except ValidationError as exc:
        p = problem_from_validation(exc, tuple(loc))
        return_slug = "invalid-camera" if p.slug == "invalid-camera" else "invalid-reference"
        raise Problem(return_slug, p.detail, errors=p.errors) from None


def _b64(data: str, loc: list[Any]) -> bytes:
    try:
        return base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        raise Problem(
            "invalid-image",
            f"{'.'.join(map(str, loc))} is not valid base64",
            errors=[{"loc": loc, "msg": "invalid base64"}],
        ) from None


async def _form(request: Request, max_files: int, max_part: int) -> dict[str, list[Any]]:
    return await read_multipart(request, max_files, max_part)


def _ctype(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def limits(request: Request) -> ImageLimits:
    """The image limits of the request's service (bytes and decoded pixels of one reference image)."""
    s = svc_of(request).settings
    return ImageLimits(max_bytes=s.max_image_bytes, max_pixels=s.max_image_pixels)


@router.post(
    f"{PREFIX}/references",
    status_code=201,
    response_model=schemas.ReferenceOut,
    tags=["admin"],
    summary="Upload one posed, geo-registered reference image",
    openapi_extra={"requestBody": UPLOAD_BODY},
    responses=PROBLEM_RESPONSES,
)
async def upload_reference(request: Request, _: Admin) -> JSONResponse:
    svc = svc_of(request)
    ct = _ctype(request)
    if ct == "application/json":
        raw = _parse_json(await request.body(), "the body")
        meta = _upload_model(raw, ["body"])
        if meta.image_base64 is None:
            raise Problem(
                "invalid-reference",
                "image_base64 is required in a JSON upload",
                errors=[{"loc": ["body", "image_base64"], "msg": "required"}],
            )
        image = _b64(meta.image_base64, ["body", "image_base64"])
    elif ct == "multipart/form-data":
        form = await _form(request, 2, svc.settings.max_image_bytes)
        if "metadata" not in form or "image" not in form:
            raise Problem(
                "invalid-reference",
                "multipart upload needs the parts 'metadata' and 'image'",
                errors=[{"loc": ["body"], "msg": "metadata and image parts required"}],
            )
        meta = _upload_model(_parse_json(form["metadata"][0], "metadata"), ["body", "metadata"])
        image = form["image"][0]
    else:
        raise Problem(
            "unsupported-media-type",
            f"Content-Type {ct or '(none)'!r}; use application/json or multipart/form-data",
        )
    check_image(meta, image, limits(request), ["body"])
    try:
        rec = await run_in_threadpool(
            ingest_upload,
            svc.store,
            image,
            meta.metadata(),
            backends=[svc.feature_backend()],
            limits=limits(request),
        )
    except ReferenceCacheError as exc:
        raise reference_problem(exc) from None
    log.info("reference stored", extra={"ref_id": rec.id, "source_id": rec.source_id})
    svc.register_arrived([rec.id])
    return JSONResponse(record_out(rec), status_code=201, headers={"Location": f"{PREFIX}/references/{rec.id}"})


@router.post(
    f"{PREFIX}/references/batch",
    response_model=schemas.BatchUploadResult,
    tags=["admin"],
    summary="Upload many references; each item is accepted or refused on its own",
    openapi_extra={"requestBody": BATCH_BODY},
    responses=PROBLEM_RESPONSES,
)
async def upload_batch(request: Request, _: Admin) -> schemas.BatchUploadResult:
    svc = svc_of(request)
    ct = _ctype(request)
    parts: dict[str, bytes] = {}
    if ct == "application/json":
        raw = _parse_json(await request.body(), "the body")
        if not isinstance(raw, dict) or not isinstance(raw.get("references"), list) or set(raw) - {"references"}:
            raise Problem(
                "invalid-request",
                'the body must be {"references": [ReferenceUpload, ...]}',
                errors=[{"loc": ["body", "references"], "msg": "array required"}],
            )
        items = raw["references"]
    elif ct == "multipart/form-data":
        form = await _form(request, MAX_BATCH + 1, svc.settings.max_image_bytes)
        if "manifest" not in form:
            raise Problem(
                "invalid-request",
                "multipart batch upload needs a 'manifest' part",
                errors=[{"loc": ["body", "manifest"], "msg": "required"}],
            )
        items = _parse_json(form.pop("manifest")[0], "manifest")
        if not isinstance(items, list):
            raise Problem("invalid-request", "manifest must be a JSON array of ReferenceUpload")
        parts = {k: v[0] for k, v in form.items()}
    else:
        raise Problem("unsupported-media-type", f"Content-Type {ct or '(none)'!r}")
    if len(items) > MAX_BATCH:
        raise Problem("payload-too-large", f"{len(items)} references in one batch; the limit is {MAX_BATCH}")
    results: dict[int, schemas.BatchUploadItem] = {}
    todo: list[tuple[int, bytes, dict[str, Any]]] = []
    for i, raw_item in enumerate(items):
        loc = ["body", "references", i]
        sid = raw_item.get("source_id") if isinstance(raw_item, dict) else None
        sid = sid if isinstance(sid, str) else None
        try:
            meta = _upload_model(raw_item, loc)
            if meta.image_base64 is not None:
                image = _b64(meta.image_base64, [*loc, "image_base64"])
            elif meta.image_part is not None and meta.image_part in parts:
                image = parts[meta.image_part]
            else:
                raise Problem(
                    "invalid-reference",
                    f"references[{i}]: no image (image_base64 or a sent image_part)",
                    errors=[{"loc": loc, "msg": "image missing"}],
                )
            check_image(meta, image, limits(request), loc)
            todo.append((i, image, meta.metadata()))
            results[i] = schemas.BatchUploadItem(index=i, source_id=meta.source_id)
        except Problem as p:
            results[i] = schemas.BatchUploadItem(
                index=i, source_id=sid, error=schemas.ProblemDetails(**p.to_dict())
            )
    if todo:
        res = await run_in_threadpool(
            ingest_batch,
            svc.store,
            [(img, meta) for _, img, meta in todo],
            backends=[svc.feature_backend()],
            limits=limits(request),
            atomic=False,
        )
        failed = {e.index: e.error for e in res.errors}
        stored = iter(res.records)
        for k, (i, _, _) in enumerate(todo):
            if k in failed:
                p = reference_problem(failed[k], ["body", "references", i])
                results[i].error = schemas.ProblemDetails(**p.to_dict())
            else:
                results[i].id = next(stored).id
    items_out = [results[i] for i in sorted(results)]
    svc.register_arrived([r.id for r in items_out if r.error is None and r.id is not None])
    ok = sum(1 for r in items_out if r.error is None)
    return schemas.BatchUploadResult(accepted=ok, rejected=len(items_out) - ok, items=items_out)


@router.get(
    f"{PREFIX}/references",
    response_model=schemas.ReferenceList,
    tags=["admin"],
    summary="List references, all or inside a bbox or a radius (nearest first)",
    responses=PROBLEM_RESPONSES,
)
async def list_references(
    request: Request,
    _: Admin,
    bbox: str | None = Query(None, description="min_lon,min_lat,max_lon,max_lat (degrees)", max_length=200),
    lat: float | None = Query(None, ge=-90, le=90, description="Centre latitude for a radius query (degrees)"),
    lon: float | None = Query(None, ge=-180, le=180, description="Centre longitude (degrees)"),
    radius_m: float | None = Query(None, ge=0, le=2e7, description="Radius (metres)"),
    limit: int = Query(100, ge=1, le=1000),
    offset: int = Query(0, ge=0, le=10_000_000),
) -> schemas.ReferenceList:
    store = svc_of(request).store
    radius_args = (lat, lon, radius_m)
    if bbox is not None and any(v is not None for v in radius_args):
        raise Problem("invalid-request", "give either bbox or lat/lon/radius_m, not both")
    try:
        if bbox is not None:
            try:
                vals = [float(v) for v in bbox.split(",")]
            except ValueError:
                vals = []
            if len(vals) != 4 or not all(map(_finite, vals)):
                raise Problem(
                    "invalid-request",
                    "bbox must be min_lon,min_lat,max_lon,max_lat (4 numbers)",
                    errors=[{"loc": ["query", "bbox"], "msg": "4 comma-separated numbers"}],
                )
            page = await run_in_threadpool(
                lambda: store.query_bbox(vals[1], vals[0], vals[3], vals[2], limit=limit, offset=offset)
            )
        elif any(v is not None for v in radius_args):
            if any(v is None for v in radius_args):
                raise Problem("invalid-request", "a radius query needs lat, lon and radius_m")
            page = await run_in_threadpool(
                lambda: store.query_radius(lat, lon, radius_m, limit=limit, offset=offset)
            )
        else:
            page = await run_in_threadpool(lambda: store.list(limit=limit, offset=offset))
    except ReferenceCacheError as exc:
        raise reference_problem(exc, ["query"]) from None
    refs = [schemas.ReferenceOut(**record_out(r)) for r in page.records]
    return schemas.ReferenceList(references=refs, count=len(refs), limit=limit, offset=offset)


@router.get(
    f"{PREFIX}/references/{{ref_id}}",
    response_model=schemas.ReferenceOut,
    tags=["admin"],
    summary="One reference",
    responses=PROBLEM_RESPONSES,
)
async def get_reference(request: Request, ref_id: str, _: Admin) -> JSONResponse:
    rec = await run_in_threadpool(svc_of(request).store.get, ref_id)
    if rec is None:
        raise Problem("not-found", f"no reference {ref_id!r}")
    return JSONResponse(record_out(rec))


@router.delete(
    f"{PREFIX}/references/{{ref_id}}",
    status_code=204,
    tags=["admin"],
    summary="Delete a reference",
    responses={204: {"description": "Deleted"}, **PROBLEM_RESPONSES},
)
async def delete_reference(request: Request, ref_id: str, _: Admin) -> Response:
    ok = await run_in_threadpool(svc_of(request).store.delete, ref_id)
    if not ok:
        raise Problem("not-found", f"no reference {ref_id!r}")
    return Response(status_code=204)


def _finite(v: float) -> bool:
    return v == v and abs(v) != float("inf")
