"""The reference routes' models: upload (position, orientation, stated sigmas, attribution), records out,
lists, batch uploads, registration and Mapillary import requests."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

from .common import Quat, StrictModel, Vec3
from .localize import CameraIn
from .operations import ProblemDetails


class ReferencePosition(StrictModel):
    lat: FiniteFloat = Field(ge=-90, le=90, description="Camera centre latitude, degrees (WGS84).")
    lon: FiniteFloat = Field(ge=-180, le=180, description="Camera centre longitude, degrees (WGS84).")
    h: FiniteFloat = Field(ge=-1e5, le=1e5, description="Camera centre height, metres (datum: height_datum).")
    height_datum: Literal["ellipsoid", "unknown"] = Field(
        default="ellipsoid",
        description="``ellipsoid``: above WGS84; ``unknown``: undocumented datum, used as is.",
    )


class ReferenceOrientation(StrictModel):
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


PositionSigma = Annotated[float, Field(ge=0, le=1000, allow_inf_nan=False)]
OrientationSigma = Annotated[float, Field(ge=0, le=90, allow_inf_nan=False)]


class ReferencePoseSigmaOut(StrictModel):
    """A stored reference's stated 1-sigma pose uncertainty (null: not stated; the localizer then takes the
    source's default)."""

    position_sigma_m: list[float] | None = Field(
        description="[east, north, up]: 1-sigma of the camera centre along the local ENU axes at the camera "
        "centre, metres."
    )
    orientation_sigma_deg: list[float] | None = Field(
        description="[east, north, up]: 1-sigma of the orientation error, a small rotation vector d in the local "
        "ENU axes with enu_from_cam_true = Exp(d) * enu_from_cam (about up: the heading error), degrees."
    )
    axes: str


class ReferenceAttribution(StrictModel):
    """Attribution returned with every result that uses the reference."""

    creator: str | None = Field(default=None, max_length=2000)
    creator_id: str | None = Field(default=None, max_length=2000)
    license: str | None = Field(default=None, max_length=2000)
    url: str | None = Field(default=None, max_length=2000)
    title: str | None = Field(default=None, max_length=2000)
    notes: str | None = Field(default=None, max_length=2000)


class ReferenceUpload(StrictModel):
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
    position_sigma_m: PositionSigma | Annotated[list[PositionSigma], Field(min_length=3, max_length=3)] | None = (
        Field(
            default=None,
            description="Stated 1-sigma of the camera centre (metres): one number (every axis) or [east, north, up] "
            "along the local ENU axes at the camera centre. Absent: nothing stated (the server's default for "
            "uploads applies).",
        )
    )
    orientation_sigma_deg: (
        OrientationSigma | Annotated[list[OrientationSigma], Field(min_length=3, max_length=3)] | None
    ) = Field(
        default=None,
        description="Stated 1-sigma of the orientation (degrees): one number or [east, north, up], a small "
        "rotation vector d in the local ENU axes with enu_from_cam_true = Exp(d) * enu_from_cam.",
    )
    capture_id: str | None = Field(
        default=None,
        min_length=1,
        max_length=256,
        description="The capture session (one receiver, one drive): references of one capture may share "
        "correlated pose errors.",
    )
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
    pose_sigma: ReferencePoseSigmaOut | None = None
    capture_id: str | None = None
    created_at: float
    updated_at: float


class RegistrationRequest(StrictModel):
    """Register the references within ``radius_m`` of (lat, lon): refine their poses from their mutual geometry and
    store each refined pose, covariance and provenance beside the stated pose (docs/reference-uncertainty.md)."""

    lat: FiniteFloat = Field(ge=-90, le=90, description="Area centre latitude, degrees (WGS84).")
    lon: FiniteFloat = Field(ge=-180, le=180, description="Area centre longitude, degrees (WGS84).")
    radius_m: FiniteFloat = Field(gt=0, le=5000, description="Area radius, metres.")
    max_references: int = Field(
        default=500, ge=2, le=500, description="Refuse (422) an area holding more references than this."
    )
    dry_run: bool = Field(default=False, description="Register and answer, store nothing.")
    clear: bool = Field(default=False, description="Drop the area's refined poses instead (stated poses stay).")


class RegistrationSummary(BaseModel):
    """What a registration did: ``references`` in the area, ``registered`` (refined), ``stored``, ``stale`` (changed
    while registered: not stored), ``exact_anchors`` (references taken as exact: anchors, not refined), the pairs,
    per capture variance components, each refined reference's move and sigma, timings; or, for ``clear``,
    ``cleared``."""

    model_config = ConfigDict(extra="allow")

    references: int


class ReferenceList(StrictModel):
    references: list[ReferenceOut]
    count: int = Field(description="References in this page.")
    limit: int
    offset: int


class BatchUploadItem(StrictModel):
    index: int
    source_id: str | None = None
    id: str | None = Field(default=None, description="Stored reference id (when accepted).")
    error: ProblemDetails | None = Field(default=None, description="Why this item was refused.")


class BatchUploadResult(StrictModel):
    """Per-item outcome of a batch upload: items are independent (a refused item does not undo the others)."""

    accepted: int
    rejected: int
    items: list[BatchUploadItem]


class MapillaryImportRequest(StrictModel):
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
