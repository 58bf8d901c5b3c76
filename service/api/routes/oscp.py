"""OSCP GeoPose Protocol: ``POST /scrs/geopose`` (the endpoint OSCP spatial-service discovery points clients at).

Reads like the ``/v1`` routes: auth (the same bearer keys; none in loopback key-less development mode, where the
reference clients work as they are) -> parse + decode (:mod:`service.api.oscp_decode`) -> the shared flow
(:func:`~service.api.localize_flow.prepare_decoded`, :func:`~service.api.localize_flow.submit`,
:func:`~service.api.localize_flow.finish`: the same reference choice, worker pool, deadlines, limits and metrics
as ``/v1/localize``) -> the answer as a ``GeoPoseResp``.

The one image is a one-frame batch: the pipeline localizes it by single-image localization (structure from the
posed references). Its camera is the batch's device when it has no rig; with ``rigRotation`` /
``rigTranslation`` the rig is the device (``device_from_cam`` = the camera's pose in the rig) and the answer is
the **rig's** GeoPose. A request that cannot be localized is a 422 ``not-localized`` (or ``no-references``)
problem with the reason: OSCP clients treat every non-2xx answer as a failure, and no fallback pose is ever sent.
"""

from __future__ import annotations

import sys
import time

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from service.geometry import Rigid3
from service.localization.types import QueryBatch, QueryFrame

from .. import schemas
from ..admission import AdmittedBatch, batch_outcome
from ..frames import geopose_of, pose_in
from ..localize_flow import Prepared, finish, prepare_decoded, submit
from ..oscp_decode import GppQuery, decode_gpp, parse_gpp_json
from ..problems import Problem
from ..schemas.oscp import (
    OSCP_MEDIA_TYPES,
    GeoPoseRequest,
    GeoPoseResponse,
    GppAccuracy,
    GppGeoPose,
    GppGeoPoseQuaternion,
    GppPosition,
)
from ..settings import Settings
from .common import ADMITTED_RESPONSES, svc_of

router = APIRouter(tags=["oscp"])

GPP_BODY = {
    "required": True,
    "content": {
        t: {"schema": {"$ref": "#/components/schemas/GeoPoseRequest"}} for t in OSCP_MEDIA_TYPES
    },
}

UNKNOWN_ACCURACY = sys.float_info.max
"""``accuracy`` value when the pipeline gives none (the reference clients' own default for "unknown")."""


async def _read_gpp(request: Request, settings: Settings) -> GeoPoseRequest:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in OSCP_MEDIA_TYPES:
        raise Problem(
            "unsupported-media-type",
            f"Content-Type {ctype or '(none)'!r}; a GeoPose request is {' or '.join(OSCP_MEDIA_TYPES)}",
        )
    body = await request.body()
    if len(body) > settings.max_body_bytes:
        raise Problem("payload-too-large", f"body exceeds {settings.max_body_bytes} bytes")
    return await run_in_threadpool(parse_gpp_json, body)  # JSON parsing and validation off the event loop


def _as_v1(q: GppQuery) -> tuple[schemas.LocalizeRequest, QueryBatch]:
    """The query as the ``/v1`` request the shared flow reads (prior, ids) and the decoded one-frame batch."""
    image_id = "camera"
    T = q.rig_from_cam
    prior = None
    if q.prior is not None:
        lat, lon, h, radius = q.prior
        prior = schemas.GeolocationPrior(lat=lat, lon=lon, h=h, horizontal_accuracy_m=min(radius, 1e6))
    req = schemas.LocalizeRequest(
        frames=[
            schemas.FrameIn(
                image_id=image_id,
                image_part="imageBytes",
                camera=schemas.CameraIn(
                    model=q.camera.model, width=q.camera.width, height=q.camera.height, params=list(q.camera.params)
                ),
                device_from_cam=schemas.Pose(rotation_wxyz=[float(v) for v in T.q_wxyz],
                                             translation=[float(v) for v in T.t]),
            )
        ],
        prior=prior,
        query_id=q.request_id[:256],
    )
    frame = QueryFrame(image_id=image_id, image=q.image, camera=q.camera, device_from_cam=T, timestamp=0.0)
    return req, QueryBatch(frames=[frame], query_id=req.query_id)


def _answer(q: GppQuery, prep: Prepared, out: schemas.LocalizeResult) -> GeoPoseResponse:
    """The GeoPose of the rig (= the camera without a rig), or a 422 problem with the reason."""
    fr = out.frames[0]
    if out.status == "no_references":
        raise Problem("no-references", out.reason or "no reference image near this request")
    if out.ecef_from_device is None or fr.ecef_from_cam is None:
        raise Problem("not-localized", f"{fr.status}: {fr.reason}" if fr.reason else fr.status)
    ecef_from_rig: Rigid3 = pose_in(out.ecef_from_device)
    geo, _ = geopose_of(ecef_from_rig)
    acc = fr.accuracy
    pos_m = acc.position_m if acc is not None and acc.position_m is not None else UNKNOWN_ACCURACY
    ori_deg = acc.orientation_deg if acc is not None and acc.orientation_deg is not None else UNKNOWN_ACCURACY
    return GeoPoseResponse(
        type="geopose",
        id=q.request_id,
        timestamp=round(time.time() * 1000.0, 3),
        accuracy=GppAccuracy(position=float(pos_m), orientation=float(ori_deg)),
        geopose=GppGeoPose(
            position=GppPosition(lat=geo.position.lat, lon=geo.position.lon, h=geo.position.h),
            quaternion=GppGeoPoseQuaternion(
                x=geo.quaternion.x, y=geo.quaternion.y, z=geo.quaternion.z, w=geo.quaternion.w
            ),
        ),
    )


@router.post(
    "/scrs/geopose",
    response_model=GeoPoseResponse,
    summary="OSCP GeoPose Protocol: localize one image (GeoPoseReq -> GeoPoseResp)",
    description=(
        "Accepts GPP requests as the OpenArCloud reference clients send them (Python and JavaScript): "
        "`sensorReadings` as a list (protocol text) or as an object with `cameraReadings` / "
        "`geolocationReadings`; camera `params` in the reading or in its sensor; JPG, PNG, raw RGBA32 or GRAY8 "
        "pixels (decoded by content); `Accept: application/vnd.oscp+json;version=2.0;` is fine. The geolocation "
        "reading is the position prior (`accuracy` <= 0 means unknown: 50 m). The answer carries exactly the "
        "protocol's keys; `geopose.quaternion` {x, y, z, w} is the camera (or rig) body frame (x forward, y left, "
        "z up) in the local ENU at `geopose.position`; `accuracy` = 1-sigma radii (m, degrees). A request that "
        "cannot be localized is a 422 `not-localized` problem with the reason, never a fallback pose."
    ),
    openapi_extra={"requestBody": GPP_BODY},
    responses=ADMITTED_RESPONSES,
)
async def geopose(request: Request, admitted: AdmittedBatch) -> GeoPoseResponse:
    svc = svc_of(request)
    t_arrival = time.monotonic()
    t0 = time.perf_counter()
    gpp = await _read_gpp(request, svc.settings)
    q = await run_in_threadpool(decode_gpp, gpp, svc.settings)
    req, batch = _as_v1(q)
    prep = await prepare_decoded(svc, admitted.caller.identity, req, batch, t_arrival, time.perf_counter() - t0)
    fut = submit(svc, prep)
    out = await finish(svc, prep, fut)
    admitted.outcome = batch_outcome(out)
    return _answer(q, prep, out)

