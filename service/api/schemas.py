"""Request and response models of the ``/v1`` API (pydantic; they generate ``openapi.yaml``).

Frames and axes, everywhere in this API:

- A pose named ``b_from_a`` maps points from frame ``a`` to frame ``b``: ``x_b = R x_a + t``;
``rotation_wxyz`` is
  R as a unit quaternion **[qw, qx, qy, qz]** and ``translation`` is t in metres. So
  ``ecef_from_cam.translation``
  is the camera centre in ECEF.
- Camera axes are OpenCV's (x right, y down, z forward) unless a field says otherwise (GeoPose uses the body
frame
  x forward / y left / z up; the ARCore-style quaternion uses OpenGL camera axes x right / y up / -z forward).
- ``device`` is the client's own VIO tracking frame (whatever it is; gravity-aligned on real devices).
- ECEF is WGS84 earth-centred earth-fixed (EPSG:4978). ENU is east/north/up at a stated geodetic origin.
- Geodetic positions are WGS84 latitude/longitude in degrees and ``h`` in metres **above the ellipsoid**.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

MAX_FRAMES = 32
"""Frames of one localize batch, enforced by the schema (a server's ``max_frames`` may only lower it)."""

Quat = list[FiniteFloat]
Vec3 = list[FiniteFloat]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------------------------- common parts


class Pose(_Strict):
    """A rigid transform ``b_from_a`` (``x_b = R x_a + t``); the field holding it names ``b`` and ``a``."""

    rotation_wxyz: Quat = Field(
        min_length=4, max_length=4, description="R as a unit quaternion [qw, qx, qy, qz] (Hamilton)."
    )
    translation: Vec3 = Field(min_length=3, max_length=3, description="t in metres (x_b = R x_a + t).")


class Geodetic(_Strict):
    """A WGS84 geodetic position."""

    lat: FiniteFloat = Field(ge=-90, le=90, description="Latitude, degrees (WGS84).")
    lon: FiniteFloat = Field(ge=-180, le=180, description="Longitude, degrees (WGS84).")
    h: FiniteFloat = Field(ge=-1e5, le=1e6, description="Height above the WGS84 ellipsoid, metres (not sea level).")


class CameraIn(_Strict):
    """Intrinsics of one image, COLMAP model names and parameter orders; pixel (0, 0) is the top-left pixel
    centre.

    Supported models: SIMPLE_PINHOLE (f, cx, cy), PINHOLE (fx, fy, cx, cy), SIMPLE_RADIAL (f, cx, cy, k),
    RADIAL (f, cx, cy, k1, k2), OPENCV (fx, fy, cx, cy, k1, k2, p1, p2). Fisheye and spherical models are
    rejected with 422 ``invalid-camera``.
    """

    model: str = Field(min_length=1, max_length=64, description="COLMAP camera model name, e.g. PINHOLE.")
    width: int = Field(gt=0, le=100_000, description="Image width in pixels; must equal the decoded image's.")
    height: int = Field(gt=0, le=100_000, description="Image height in pixels; must equal the decoded image's.")
    params: list[FiniteFloat] = Field(min_length=1, max_length=16, description="Model parameters, COLMAP order.")


# ---------------------------------------------------------------------------------------- localize request


class FrameIn(_Strict):
    """One posed query frame. Exactly one of ``image_base64`` / ``image_part`` carries the encoded image."""

    image_id: str = Field(min_length=1, max_length=256, description="Name of the frame, unique in the batch.")
    image_base64: str | None = Field(
        default=None, description="The encoded image (JPEG/PNG/...), base64 (JSON requests)."
    )
    image_part: str | None = Field(
        default=None,
        max_length=256,
        description="Name of the multipart part holding the encoded image (multipart requests).",
    )
    camera: CameraIn
    device_from_cam: Pose = Field(
        description="Camera-to-device pose from the device's VIO: x_device = R x_cam + t, so t is the camera "
        "centre in the device tracking frame; OpenCV camera axes (x right, y down, z forward)."
    )
    timestamp: FiniteFloat | None = Field(
        default=None, description="Capture time, seconds (any epoch, same for the whole batch)."
    )
    sensor_id: str | None = Field(
        default=None,
        max_length=128,
        description="Camera id within a rig; frames of one instant share a timestamp.",
    )


class GeolocationPrior(_Strict):
    """A position prior from the device (GNSS, previous fix): used to choose reference images."""

    lat: FiniteFloat = Field(ge=-90, le=90, description="Latitude, degrees (WGS84).")
    lon: FiniteFloat = Field(ge=-180, le=180, description="Longitude, degrees (WGS84).")
    h: FiniteFloat | None = Field(default=None, ge=-1e5, le=1e6, description="Height above the ellipsoid, m.")
    horizontal_accuracy_m: FiniteFloat = Field(
        gt=0,
        le=1e6,
        description="Horizontal accuracy (68 % radius), metres; the reference search radius is 3 x this, within "
        "the server's [prior_min_radius_m, prior_max_radius_m] (default 100 m - 5 km).",
    )


class VioNoise(_Strict):
    """The device's VIO noise per frame-to-frame step (1 sigma per axis)."""

    trans_frac_per_step: FiniteFloat = Field(ge=0, le=1, description="Translation noise, fraction of the step.")
    rot_deg_per_step: FiniteFloat = Field(ge=0, le=45, description="Rotation noise, degrees per step.")


LOCALIZE_EXAMPLE: dict[str, Any] = {
    "frames": [
        {
            "image_id": "frame-0",
            "image_base64": (
                "iVBORw0KGgoAAAANSUhEUgAAACAAAAAYCAAAAAC+OKDoAAAAqUlEQVQoFQXBAQEAAACCoPg/2sCSJEmSJEmSJEmSJEksSZIk"
                "SZIkSZIkSZLEkiRJkiRJkiRJkiRJLEmSJEmSJEmSJEmSxJIkSZIkSZIkSZIkSSxJkiRJkiRJkiRJksSSJEmSJEmSJEmSJEks"
                "SZIkSZIkSZIkSZLEkiRJkiRJkiRJkiRJLEmSJEmSJEmSJEmSxJIkSZIkSZIkSZIkSSxJkiRJkiRJkiRJkuQ4goAco1x5IwAA"
                "AABJRU5ErkJggg=="
            ),
            "camera": {"model": "PINHOLE", "width": 32, "height": 24, "params": [30.0, 30.0, 16.0, 12.0]},
            "device_from_cam": {"rotation_wxyz": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]},
            "timestamp": 0.0,
        }
    ],
    "device_id": "example-device",
    "query_id": "example",
}
"""A complete, valid request: one 32x24 PNG frame (a checkerboard) at the device origin."""


class LocalizeRequest(_Strict):
    """A batch of posed query frames of one device, in time order, all in one device tracking frame."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [LOCALIZE_EXAMPLE]})

    frames: list[FrameIn] = Field(
        min_length=1,
        max_length=MAX_FRAMES,
        description=f"The frames, at most {MAX_FRAMES} (a server may set a lower max_frames).",
    )
    prior: GeolocationPrior | None = None
    vio_noise: VioNoise | None = None
    device_id: str | None = Field(
        default=None,
        max_length=128,
        description="Stable id of the device session; batches naming the same id (and the same tracking "
        "frame) "
        "may use continuity (a position prior from the previous answer).",
    )
    session_id: str | None = Field(default=None, max_length=128, description="Free-form client session id.")
    query_id: str | None = Field(default=None, max_length=256, description="Name of the batch, echoed back.")
    enu_origin: Geodetic | None = Field(
        default=None,
        description="Origin of the ENU frame used by the ``enu_from_*`` answers. Default: the "
        "position of the "
        "reference image with most inliers.",
    )


# ---------------------------------------------------------------------------------------- localize answer


class GeoPoseQuaternion(_Strict):
    """OSCP GeoPose quaternion, order x, y, z, w."""

    x: float
    y: float
    z: float
    w: float


class GeoPose(_Strict):
    """OSCP / OpenVPS GeoPose of the camera: position, and the orientation of the camera **body frame**
    (x forward, y left, z up) in the local ENU frame **at that position**."""

    position: Geodetic
    quaternion: GeoPoseQuaternion = Field(description="enu_at_position_from_body, order x, y, z, w.")


class ArCoreGeospatialPose(_Strict):
    """ARCore Geospatial style pose: WGS84 degrees, altitude above the ellipsoid, and the East-Up-South
    orientation of the camera with **OpenGL camera axes** (x right, y up, -z forward) in the local EUS frame
    at
    the camera position."""

    latitude: float = Field(description="Degrees (WGS84).")
    longitude: float = Field(description="Degrees (WGS84).")
    altitude: float = Field(description="Metres above the WGS84 ellipsoid.")
    eus_quaternion_xyzw: list[float] = Field(
        min_length=4,
        max_length=4,
        description="eus_from_glcam as [x, y, z, w] (ARCore's getEastUpSouthQuaternion order).",
    )


class Accuracy(_Strict):
    """Stated accuracy of a claimed frame as 68 % radii (as ARCore's horizontal accuracy, but in 3D)."""

    position_m: float | None = Field(
        default=None,
        description="Radius (metres) that holds the true camera-position error with 68 % probability.",
    )
    orientation_deg: float | None = Field(
        default=None,
        description="Angle (degrees) that holds the true rotation error with 68 % probability.",
    )


class FrameOut(_Strict):
    """The answer for one frame. Pose fields are null unless ``status`` is ``localized`` or ``propagated``."""

    image_id: str
    status: str = Field(
        description="``localized`` (own PnP support) or ``propagated`` (placed through the batch alignment and "
        "its VIO pose) are claims; every other value (e.g. ``no_neighbour``, ``too_few_triangulated``, "
        "``no_candidates``, ``too_few_inliers``, ``batch_not_localized``) is the reason the frame is not "
        "localized. Clients must treat unknown values as not localized."
    )
    reason: str = ""
    num_inliers: int = Field(description="This frame's own PnP inliers (0 when propagated or not localized).")
    ecef_from_cam: Pose | None = Field(
        default=None,
        description="Camera-to-ECEF (t = camera centre in ECEF, metres), OpenCV camera axes "
        "(x right, y down, z forward).",
    )
    enu_from_cam: Pose | None = Field(
        default=None,
        description="Camera-to-ENU at the response's ``enu_origin`` (t = camera centre in that ENU, metres), "
        "OpenCV camera axes.",
    )
    geopose: GeoPose | None = None
    arcore: ArCoreGeospatialPose | None = None
    accuracy: Accuracy | None = None


class EnuOrigin(Geodetic):
    """Origin of the ENU frame (east, north, up) of every ``enu_from_*`` field of this response."""

    source: Literal["request", "best_reference", "references_centroid"] = Field(
        description="``request``: as asked; ``best_reference``: position of the reference image with most "
        "inliers; ``references_centroid``: centre of the candidate references (when nothing localized)."
    )


class ReferenceUsed(_Strict):
    """A reference image that supported the answer."""

    ref_id: str
    num_inliers: int
    position: Geodetic | None = Field(default=None, description="Camera centre of the reference.")
    attribution: dict[str, Any] = Field(
        default_factory=dict, description="Creator / licence / source, shown where the licence asks for it."
    )


class Continuity(_Strict):
    """What the service used from the same device's previous batches. Each batch is still answered on its own
    evidence: poses are never copied from a previous batch."""

    device_id: str
    prior_source: Literal["request", "previous_batch", "none"] = Field(
        description="Where the reference-search prior came from."
    )
    previous_batch_age_s: float | None = Field(default=None, description="Seconds since that device's last answer.")
    change_from_previous_m: float | None = Field(
        default=None,
        description="How far this answer's ecef_from_device moves the device frame's origin-of-first-frame "
        "compared with the previous answer (metres): VIO drift plus error; large values mean a jump.",
    )
    change_from_previous_deg: float | None = Field(
        default=None, description="Rotation between this and the previous ecef_from_device (degrees)."
    )
    answered_on_own_evidence: bool = Field(
        description="Always true: the poses come from this batch's own correspondences."
    )
    note: str = ""


class LocalizeResult(_Strict):
    """The answer to one batch (HTTP 200 also when some or all frames are not localized)."""

    query_id: str | None = None
    status: str = Field(description="``localized`` when the batch has an alignment, else the reason it has none.")
    reason: str = ""
    num_frames: int
    num_localized: int = Field(description="Frames whose status is a claim (localized or propagated).")
    enu_origin: EnuOrigin | None = None
    frames: list[FrameOut]
    ecef_from_device: Pose | None = Field(
        default=None,
        description="Device-tracking-frame-to-ECEF: what a headset applies to its whole tracking frame "
        "(x_ecef = R x_device + t). Null when the batch is not localized.",
    )
    enu_from_device: Pose | None = Field(
        default=None, description="Device-tracking-frame-to-ENU at ``enu_origin``. Null when not localized."
    )
    references_used: list[ReferenceUsed] = Field(default_factory=list)
    timings: dict[str, float] = Field(
        description="Seconds per stage: the pipeline's stages plus ``decode``, ``queue``, ``references``, "
        "``convert`` and ``total`` (server side)."
    )
    config_hash: str
    config: dict[str, Any] = Field(default_factory=dict, description="The pipeline configuration in force.")
    versions: dict[str, str] = Field(default_factory=dict)
    continuity: Continuity | None = None
    notes: list[str] = Field(
        default_factory=list,
        description="What the client should know about how this answer was made, e.g. a candidate reference "
        "skipped because it was deleted or re-ingested while the batch ran.",
    )


# ---------------------------------------------------------------------------------------- jobs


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


class JobAccepted(_Strict):
    """An accepted asynchronous job."""

    job_id: str
    status: JobState
    status_url: str = Field(description="Poll this URL (GET) for the result.")
    result_ttl_s: float = Field(
        description="How long the result is kept after the job finishes; jobs live in memory and do not "
        "survive "
        "a restart."
    )


class Progress(_Strict):
    done: int = 0
    total: int | None = None
    failed: int = 0
    message: str = ""


class LocalizeJob(_Strict):
    """State of an asynchronous localization job."""

    job_id: str
    status: JobState
    created_at: float = Field(description="Unix seconds.")
    finished_at: float | None = None
    expires_at: float | None = Field(default=None, description="Unix seconds after which the job is forgotten.")
    result: LocalizeResult | None = None
    error: ProblemDetails | None = None


class ImportJob(_Strict):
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


class Health(_Strict):
    status: Literal["ok"]


class Readiness(_Strict):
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


# ---------------------------------------------------------------------------------------- admin


class ReferencePosition(_Strict):
    lat: FiniteFloat = Field(ge=-90, le=90, description="Camera centre latitude, degrees (WGS84).")
    lon: FiniteFloat = Field(ge=-180, le=180, description="Camera centre longitude, degrees (WGS84).")
    h: FiniteFloat = Field(ge=-1e5, le=1e5, description="Camera centre height, metres (datum: height_datum).")
    height_datum: Literal["ellipsoid", "unknown"] = Field(
        default="ellipsoid",
        description="``ellipsoid``: above WGS84; ``unknown``: undocumented datum, used as is.",
    )


class ReferenceOrientation(_Strict):
    """Orientation of the reference camera; give exactly one field."""

    q_enu_from_cam: Quat | None = Field(
        default=None,
        min_length=4,
        max_length=4,
        description="[qw, qx, qy, qz]: OpenCV camera axes (x right, y down, z forward) to the local ENU at the "
        "camera centre.",
    )
    q_cam_from_enu: Quat | None = Field(
        default=None,
        min_length=4,
        max_length=4,
        description="[qw, qx, qy, qz], the inverse of q_enu_from_cam.",
    )
    rotvec_cam_from_enu: Vec3 | None = Field(
        default=None,
        min_length=3,
        max_length=3,
        description="Axis-angle (radians) ENU to camera, as Mapillary's computed_rotation.",
    )
    q_eus_from_glcam: Quat | None = Field(
        default=None,
        min_length=4,
        max_length=4,
        description="[qw, qx, qy, qz] ARCore Geospatial style: OpenGL camera axes (x right, y up, -z forward) "
        "to East-Up-South at the camera centre.",
    )


class ReferenceAttribution(_Strict):
    """Attribution returned with every result that uses the reference."""

    creator: str | None = Field(default=None, max_length=2000)
    creator_id: str | None = Field(default=None, max_length=2000)
    license: str | None = Field(default=None, max_length=2000)
    url: str | None = Field(default=None, max_length=2000)
    title: str | None = Field(default=None, max_length=2000)
    notes: str | None = Field(default=None, max_length=2000)


class ReferenceUpload(_Strict):
    """One posed, geo-registered reference image (the cache's upload metadata). The image travels as
    ``image_base64`` (JSON), as the multipart part ``image`` (single upload) or as the part named by
    ``image_part`` (multipart batch upload). The image's pixel size must equal the camera's."""

    source_id: str | None = Field(
        default=None,
        min_length=1,
        max_length=512,
        description="The uploader's stable id of the image (default: sha256 of the image); re-uploading the same "
        "source_id updates the same reference.",
    )
    captured_at: int | str | None = Field(
        default=None, description="Capture time: Unix milliseconds or ISO 8601 with a timezone."
    )
    position: ReferencePosition
    orientation: ReferenceOrientation
    camera: CameraIn = Field(description="Intrinsics of the uploaded image as stored.")
    attribution: ReferenceAttribution | None = None
    extra: dict[str, Any] | None = Field(default=None, description="Free JSON kept verbatim.")
    image_base64: str | None = Field(default=None, description="The encoded JPEG/PNG image (JSON uploads).")
    image_part: str | None = Field(
        default=None, max_length=256, description="Multipart batch uploads: the part holding this image."
    )

    def metadata(self) -> dict[str, Any]:
        """The cache's upload metadata (without the image fields)."""
        return self.model_dump(mode="json", exclude_none=True, exclude={"image_base64", "image_part"})


class ReferenceOut(BaseModel):
    """A stored reference. ``ecef_from_cam``: x_ecef = R x_cam + t (t = camera centre), OpenCV camera axes;
    ``orientation.q_enu_from_cam``: [qw, qx, qy, qz] camera to local ENU at the camera centre."""

    model_config = ConfigDict(extra="allow")

    id: str
    source: str
    source_id: str
    captured_at_ms: int | None = None
    camera: dict[str, Any]
    position: dict[str, Any]
    orientation: dict[str, Any]
    ecef_from_cam: dict[str, Any]
    image: dict[str, Any]
    features: dict[str, Any]
    attribution: dict[str, Any]
    extra: dict[str, Any]
    created_at: float
    updated_at: float


class ReferenceList(_Strict):
    references: list[ReferenceOut]
    count: int = Field(description="References in this page.")
    limit: int
    offset: int


class BatchUploadItem(_Strict):
    index: int
    source_id: str | None = None
    id: str | None = Field(default=None, description="Stored reference id (when accepted).")
    error: ProblemDetails | None = Field(default=None, description="Why this item was refused.")


class BatchUploadResult(_Strict):
    """Per-item outcome of a batch upload: items are independent (a refused item does not undo the others)."""

    accepted: int
    rejected: int
    items: list[BatchUploadItem]


class MapillaryImportRequest(_Strict):
    """Import the Mapillary images in a bounding box (Graph API v4) into the reference cache."""

    bbox: list[FiniteFloat] = Field(
        min_length=4,
        max_length=4,
        description="[min_lon, min_lat, max_lon, max_lat], degrees (Mapillary order).",
    )
    access_token: str | None = Field(
        default=None,
        min_length=1,
        max_length=512,
        description="Mapillary client token for this job (never stored, sent to the configured Graph API host "
        "only); default: the server's MARLOC_MAPILLARY_TOKEN.",
    )
    limit: int = Field(default=200, ge=1, le=2000, description="At most this many images.")
    thumb_size: Literal[256, 1024, 2048] = Field(default=1024, description="Thumbnail size to fetch.")
