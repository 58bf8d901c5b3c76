"""The ``/v1/localize`` request and result (frames, priors, poses out, accuracy, references used).
Frames and axes: :mod:`.common`."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import ConfigDict, Field, FiniteFloat

from .common import MAX_FRAMES, Geodetic, Pose, StrictModel


class CameraIn(StrictModel):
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


class FrameIn(StrictModel):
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


class GeolocationPrior(StrictModel):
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


class VioNoise(StrictModel):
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


class LocalizeRequest(StrictModel):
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


class GeoPoseQuaternion(StrictModel):
    """OSCP GeoPose quaternion, order x, y, z, w."""

    x: float
    y: float
    z: float
    w: float


class GeoPose(StrictModel):
    """OSCP / OpenVPS GeoPose of the camera: position, and the orientation of the camera **body frame**
    (x forward, y left, z up) in the local ENU frame **at that position**."""

    position: Geodetic
    quaternion: GeoPoseQuaternion = Field(description="enu_at_position_from_body, order x, y, z, w.")


class ArCoreGeospatialPose(StrictModel):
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


class Accuracy(StrictModel):
    """Stated accuracy of a claimed frame as 68 % radii (as ARCore's horizontal accuracy, but in 3D)."""

    position_m: float | None = Field(
        default=None,
        description="Radius (metres) that holds the true camera-position error with 68 % probability.",
    )
    orientation_deg: float | None = Field(
        default=None,
        description="Angle (degrees) that holds the true rotation error with 68 % probability.",
    )


class FrameOut(StrictModel):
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


class ReferenceUsed(StrictModel):
    """A reference image that supported the answer."""

    ref_id: str
    num_inliers: int
    position: Geodetic | None = Field(default=None, description="Camera centre of the reference.")
    attribution: dict[str, Any] = Field(
        default_factory=dict, description="Creator / licence / source, shown where the licence asks for it."
    )


class Continuity(StrictModel):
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


class LocalizeResult(StrictModel):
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
