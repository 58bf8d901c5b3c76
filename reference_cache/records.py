"""The reference record and the validation of its parts.

A reference is one posed, geo-registered photo:

- position: ``lat``, ``lon`` (degrees, WGS84) and ``h`` (metres; ``height_datum`` says above what:
  ``"ellipsoid"`` = WGS84 ellipsoid, ``"unknown"`` = a height of undocumented datum such as Mapillary's
  ``computed_altitude``, used as if ellipsoidal);
- orientation: ``q_enu_from_cam`` = ``[qw, qx, qy, qz]`` rotating OpenCV camera axes (x right, y down,
  z forward) into the local ENU frame **at the camera centre**;
- derived ``ecef_from_cam`` (:class:`Rigid3`, t = camera centre in ECEF), recomputed on every write;
- intrinsics (:class:`Camera`, COLMAP model names) of the **stored** image;
- content hashes of the image and of its features per backend key;
- optional stated pose uncertainty: ``position_sigma_m`` (3,) 1-sigma of the camera centre along the local ENU
  axes at the camera centre (east, north, up; metres) and ``orientation_sigma_deg`` (3,) 1-sigma of a small
  rotation vector ``d`` in those ENU axes (degrees; ``enu_from_cam_true = Exp(d) * enu_from_cam``: rotation about
  *up* is the heading error), and a ``capture_id`` (the capture session: one receiver, one drive; references of one
  capture may share correlated errors). None: nothing stated (the localizer then takes its per-source default).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service import geodesy
from service.geometry import Rigid3, quat_wxyz_to_matrix
from service.localization.camera import Camera, CameraError

from .errors import ReferenceValidationError


def sha256_hex(data: bytes) -> str:
    """The content hash every blob is stored under: SHA-256 of ``data``, 64 lowercase hex digits."""
    return hashlib.sha256(data).hexdigest()

SOURCES = ("upload", "mapillary")
HEIGHT_DATUMS = ("ellipsoid", "unknown")
SUPPORTED_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
QUAT_NORM_TOL = 1e-6
MAX_SOURCE_ID_LEN = 512
MAX_CAPTURE_ID_LEN = 256
MAX_POSITION_SIGMA_M = 1000.0  # a reference more than a kilometre off is no reference
MAX_ORIENTATION_SIGMA_DEG = 90.0
SIGMA_AXES = "local ENU at the camera centre (east, north, up)"


def reference_id(source: str, source_id: str) -> str:
    """Stable id of a reference: ``ref_`` + 24 hex digits of sha256(source NUL source_id).

    Deterministic, so re-ingesting the same source id updates the same record.
    """
    return "ref_" + hashlib.sha256(f"{source}\0{source_id}".encode()).hexdigest()[:24]


@dataclass(frozen=True)
class FeatureEntry:
    """Stored features of one backend: ``backend_key`` (``FeatureBackend.key``), blob ``sha256``, count."""

    backend_key: str
    sha256: str
    num_keypoints: int


REFINED_CONVENTION = (
    "ecef_from_cam: x_ecef = R x_cam + t (t = camera centre); covariance (6, 6) over [rotation vector d (rad), "
    "camera centre offset (m)], both in the local ENU axes at the stated camera centre, with "
    "enu_from_cam_true = Exp(d) * enu_from_cam"
)


@dataclass
class RefinedPose:
    """A reference pose refined by reference registration, stored **beside** the stated pose (never over it).

    Attributes:
        ecef_q_wxyz, ecef_t: the refined ``ecef_from_cam`` ([qw, qx, qy, qz], t = camera centre in ECEF metres),
            stored exactly as given (:meth:`from_pose` builds them from a :class:`Rigid3`).
        covariance: (6, 6) over [rotation vector d (rad), camera centre offset (m)], both in the local ENU axes
            at the stated camera centre (``enu_from_cam_true = Exp(d) * enu_from_cam``), including the part
            shared by the references of one capture that no image can see.
        common_covariance: (6, 6) the capture-common part of ``covariance`` (same axes), or None.
        provenance: what moved it (pairs, points, batches, solver settings), JSON.
        version: the registration's version string (e.g. ``marloc-registration/1``).
        registered_at: Unix seconds.
    """

    ecef_q_wxyz: tuple[float, float, float, float]
    ecef_t: tuple[float, float, float]
    covariance: np.ndarray
    common_covariance: np.ndarray | None
    provenance: dict[str, Any]
    version: str
    registered_at: float

    @property
    def ecef_from_cam(self) -> Rigid3:
        return Rigid3.from_qt(list(self.ecef_q_wxyz), list(self.ecef_t))

    @staticmethod
    def from_pose(ecef_from_cam: Rigid3, **kw: Any) -> RefinedPose:
        """From a :class:`Rigid3` (canonical quaternion, qw >= 0) and the other fields as keywords."""
        q = np.asarray(ecef_from_cam.q_wxyz, dtype=np.float64)
        q = -q if q[0] < 0 else q
        return RefinedPose(
            ecef_q_wxyz=tuple(float(v) for v in q),  # type: ignore[arg-type]
            ecef_t=tuple(float(v) for v in ecef_from_cam.t),  # type: ignore[arg-type]
            **kw,
        )

    def to_dict(self) -> dict[str, Any]:
        common = self.common_covariance
        return {
            "ecef_from_cam": {"q_wxyz": list(self.ecef_q_wxyz), "t": list(self.ecef_t)},
            "covariance": np.asarray(self.covariance).tolist(),
            "common_covariance": None if common is None else np.asarray(common).tolist(),
            "position_sigma_m": np.sqrt(np.clip(np.diag(self.covariance)[3:], 0, None)).tolist(),
            "orientation_sigma_deg": np.degrees(np.sqrt(np.clip(np.diag(self.covariance)[:3], 0, None))).tolist(),
            "provenance": dict(self.provenance),
            "version": self.version,
            "registered_at": self.registered_at,
            "convention": REFINED_CONVENTION,
        }


def validate_refined(r: RefinedPose) -> None:
    """Finite pose, unit rotation, (6, 6) finite symmetric covariance(s) with a non-negative diagonal, JSON
    provenance, a non-empty version. Raises :class:`ReferenceValidationError`."""
    q, t = np.asarray(r.ecef_q_wxyz, dtype=np.float64), np.asarray(r.ecef_t, dtype=np.float64)
    if q.shape != (4,) or t.shape != (3,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise ReferenceValidationError("refined_pose", "pose must be a finite [qw, qx, qy, qz] and t")
    if abs(float(np.linalg.norm(q)) - 1.0) > QUAT_NORM_TOL:
        raise ReferenceValidationError("refined_pose", "quaternion [qw, qx, qy, qz] must have norm 1")
    for name, cov in (("covariance", r.covariance), ("common_covariance", r.common_covariance)):
        if cov is None and name == "common_covariance":
            continue
        c = np.asarray(cov, dtype=np.float64)
        if c.shape != (6, 6) or not np.all(np.isfinite(c)):
            raise ReferenceValidationError(f"refined_pose.{name}", "must be a finite (6, 6) matrix")
        if np.abs(c - c.T).max() > 1e-9 * max(1.0, float(np.abs(c).max())) or np.any(np.diag(c) < 0):
            raise ReferenceValidationError(f"refined_pose.{name}", "must be symmetric with a non-negative diagonal")
    if not isinstance(r.version, str) or not r.version:
        raise ReferenceValidationError("refined_pose.version", "must be a non-empty string")
    try:
        json.dumps(r.provenance, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ReferenceValidationError("refined_pose.provenance", f"must be JSON: {exc}") from exc


@dataclass
class StoredBatchConstraint:
    """A metric relative pose of two references measured by a served batch that localized against both (the VIO
    has scale), stored beside the references (their stated and refined poses are not changed); later
    registrations of their area use it (:class:`service.localization.registration.BatchConstraint`).

    Attributes:
        ref_a, ref_b: reference ids (different).
        q_wxyz, t: ``cam_a_from_cam_b`` = world_from_cam_a⁻¹ ∘ world_from_cam_b ([qw, qx, qy, qz]; t in metres, camera
            a axes): a relative pose between two cameras, independent of any world frame.
        covariance: (6, 6) of ``cam_a_from_cam_b``'s right perturbation ([rotation (rad), translation (m)], camera b
            axes; gtsam's Pose3 tangent).
        source: what measured it (e.g. the batch's query id), free text.
        version: the producer's version string.
        created_at: Unix seconds.
        cid: the store's row id (None before it is stored).
    """

    ref_a: str
    ref_b: str
    q_wxyz: tuple[float, float, float, float]
    t: tuple[float, float, float]
    covariance: np.ndarray
    source: str
    version: str
    created_at: float
    cid: int | None = None

    @property
    def cam_a_from_cam_b(self) -> Rigid3:
        return Rigid3.from_qt(list(self.q_wxyz), list(self.t))

    @staticmethod
    def from_pose(ref_a: str, ref_b: str, cam_a_from_cam_b: Rigid3, **kw: Any) -> StoredBatchConstraint:
        """From a :class:`Rigid3` (canonical quaternion, qw >= 0) and the other fields as keywords."""
        q = np.asarray(cam_a_from_cam_b.q_wxyz, dtype=np.float64)
        q = -q if q[0] < 0 else q
        return StoredBatchConstraint(
            ref_a, ref_b, tuple(float(v) for v in q), tuple(float(v) for v in cam_a_from_cam_b.t), **kw,  # type: ignore[arg-type]
        )


def validate_constraint(c: StoredBatchConstraint) -> None:
    """Two different ids, a finite pose with a unit quaternion, a finite symmetric (6, 6) covariance with a
    positive diagonal, a non-empty version. Raises :class:`ReferenceValidationError`."""
    if not (isinstance(c.ref_a, str) and isinstance(c.ref_b, str) and c.ref_a and c.ref_b and c.ref_a != c.ref_b):
        raise ReferenceValidationError("batch_constraint.refs", "needs two different reference ids")
    q, t = np.asarray(c.q_wxyz, dtype=np.float64), np.asarray(c.t, dtype=np.float64)
    if q.shape != (4,) or t.shape != (3,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise ReferenceValidationError("batch_constraint", "pose must be a finite [qw, qx, qy, qz] and t")
    if abs(float(np.linalg.norm(q)) - 1.0) > QUAT_NORM_TOL:
        raise ReferenceValidationError("batch_constraint", "quaternion [qw, qx, qy, qz] must have norm 1")
    cov = np.asarray(c.covariance, dtype=np.float64)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise ReferenceValidationError("batch_constraint.covariance", "must be a finite (6, 6) matrix")
    if np.abs(cov - cov.T).max() > 1e-9 * max(1.0, float(np.abs(cov).max())) or np.any(np.diag(cov) <= 0):
        raise ReferenceValidationError("batch_constraint.covariance", "must be symmetric with a positive diagonal")
    if not isinstance(c.version, str) or not c.version or not isinstance(c.source, str):
        raise ReferenceValidationError("batch_constraint.version", "must be a non-empty string (source a string)")
    if not math.isfinite(float(c.created_at)):
        raise ReferenceValidationError("batch_constraint.created_at", "must be finite")


@dataclass
class ReferenceRecord:
    """A stored reference (see module docstring for frames).

    Attributes:
        id: stable id (:func:`reference_id`).
        source: ``upload`` | ``mapillary``.
        source_id: id within the source (Mapillary image id, ``<scene>/<image>``, an upload's own id).
        captured_at_ms: capture time, Unix milliseconds UTC, or None.
        camera: intrinsics of the stored image.
        lat, lon, h: camera centre (degrees, degrees, metres).
        height_datum: ``ellipsoid`` | ``unknown``.
        q_enu_from_cam: (4,) [qw, qx, qy, qz].
        ecef_from_cam: derived pose (t = camera centre, ECEF metres).
        image_sha256, image_format, image_size_bytes: the stored image file.
        features: backend key -> :class:`FeatureEntry`.
        attribution: ``creator``, ``license``, ``url``, ... (passed through to results).
        extra: source-specific facts retrieval may use (sequence id, compass angle, quality score, ...).
        created_at, updated_at: Unix seconds.
        position_sigma_m: (3,) stated 1-sigma of the camera centre along local ENU (east, north, up) at the
            camera centre, metres; None = not stated.
        orientation_sigma_deg: (3,) stated 1-sigma of the orientation error, a small rotation vector in local ENU
            axes (degrees; ``enu_from_cam_true = Exp(d) * enu_from_cam``); None = not stated.
        capture_id: capture session (references of one capture may share correlated errors); None = unknown.
        refined: the pose refined by reference registration (:class:`RefinedPose`), beside the stated pose; None =
            not registered (or re-ingested with another stated pose since).
    """

    id: str
    source: str
    source_id: str
    captured_at_ms: int | None
    camera: Camera
    lat: float
    lon: float
    h: float
    height_datum: str
    q_enu_from_cam: tuple[float, float, float, float]
    ecef_from_cam: Rigid3
    image_sha256: str
    image_format: str
    image_size_bytes: int
    features: dict[str, FeatureEntry] = field(default_factory=dict)
    attribution: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    created_at: float = 0.0
    updated_at: float = 0.0
    position_sigma_m: tuple[float, float, float] | None = None
    orientation_sigma_deg: tuple[float, float, float] | None = None
    capture_id: str | None = None
    refined: RefinedPose | None = None

    @property
    def geodetic(self) -> np.ndarray:
        """(3,) [lat_deg, lon_deg, h_m]."""
        return np.array([self.lat, self.lon, self.h])

    @property
    def enu_from_cam_R(self) -> np.ndarray:
        """(3, 3) camera -> local ENU at the camera centre."""
        return quat_wxyz_to_matrix(self.q_enu_from_cam)

    @property
    def heading_deg(self) -> float:
        return geodesy.heading_deg(self.enu_from_cam_R)

    def cam_from_enu(self, origin_geodetic: Sequence[float] | np.ndarray) -> Rigid3:
        """``cam_from_world`` with world = ENU at ``origin_geodetic`` ([lat_deg, lon_deg, h_m])."""
        return geodesy.enu_from_cam(self.ecef_from_cam, origin_geodetic).inverse()

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible view (what ``marloc cache show`` prints and the API can return)."""
        return {
            "id": self.id,
            "source": self.source,
            "source_id": self.source_id,
            "captured_at_ms": self.captured_at_ms,
            "camera": self.camera.to_dict(),
            "position": {"lat": self.lat, "lon": self.lon, "h": self.h, "height_datum": self.height_datum},
            "orientation": {"q_enu_from_cam": list(self.q_enu_from_cam), "heading_deg": self.heading_deg},
            "ecef_from_cam": {
                "q_wxyz": self.ecef_from_cam.q_wxyz.tolist(),
                "t": self.ecef_from_cam.t.tolist(),
                "convention": "x_ecef = R x_cam + t; OpenCV camera axes; t = camera centre (m)",
            },
            "image": {
                "sha256": self.image_sha256,
                "format": self.image_format,
                "bytes": self.image_size_bytes,
            },
            "features": {
                k: {"sha256": v.sha256, "num_keypoints": v.num_keypoints}
                for k, v in sorted(self.features.items())
            },
            "pose_sigma": {
                "position_sigma_m": None if self.position_sigma_m is None else list(self.position_sigma_m),
                "orientation_sigma_deg": (
                    None if self.orientation_sigma_deg is None else list(self.orientation_sigma_deg)
                ),
                "axes": SIGMA_AXES,
            },
            "capture_id": self.capture_id,
            "refined_pose": None if self.refined is None else self.refined.to_dict(),
            "attribution": dict(self.attribution),
            "extra": dict(self.extra),
            "created_at": self.created_at,
            "updated_at": self.updated_at,
        }


# ----------------------------------------------------------------------------------------------- validation


def _finite_float(value: Any, field_name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ReferenceValidationError(field_name, f"must be a number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ReferenceValidationError(field_name, f"must be finite, got {v!r}")
    return v


def _float_vector(value: Any, n: int, field_name: str) -> np.ndarray:
    if not isinstance(value, list | tuple | np.ndarray) or len(value) != n:
        raise ReferenceValidationError(field_name, f"must be a list of {n} numbers")
    return np.array([_finite_float(v, f"{field_name}[{i}]") for i, v in enumerate(value)])


def validate_position(
    lat: Any, lon: Any, h: Any, field_prefix: str = "position"
) -> tuple[float, float, float]:
    """Finite lat in [-90, 90], lon in [-180, 180] (degrees), |h| < 1e5 m (references are near the ground)."""
    la = _finite_float(lat, f"{field_prefix}.lat")
    lo = _finite_float(lon, f"{field_prefix}.lon")
    hh = _finite_float(h, f"{field_prefix}.h")
    if not -90.0 <= la <= 90.0:
        raise ReferenceValidationError(f"{field_prefix}.lat", f"latitude {la!r} outside [-90, 90] degrees")
    if not -180.0 <= lo <= 180.0:
        raise ReferenceValidationError(f"{field_prefix}.lon", f"longitude {lo!r} outside [-180, 180] degrees")
    if not abs(hh) < 1e5:
        raise ReferenceValidationError(f"{field_prefix}.h", f"height {hh!r} m is not within +-100 km")
    return la, lo, hh


def validate_unit_quaternion(q: Any, field_name: str) -> np.ndarray:
    """(4,) [qw, qx, qy, qz] with | |q| - 1 | <= 1e-6, renormalised; non-unit quaternions are refused."""
    v = _float_vector(q, 4, field_name)
    n = float(np.linalg.norm(v))
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise ReferenceValidationError(
            field_name,
            f"quaternion [qw, qx, qy, qz] has norm {n:.9g}, must be 1 (tolerance {QUAT_NORM_TOL:g})",
        )
    return v / n


def validate_rotvec(r: Any, field_name: str) -> np.ndarray:
    """(3,) finite axis-angle vector (radians)."""
    return _float_vector(r, 3, field_name)


def validate_camera_dict(cam: Any, field_prefix: str = "camera") -> Camera:
    """A :class:`Camera` from ``{"model", "width", "height", "params"}``, precise error on any problem."""
    if not isinstance(cam, dict):
        raise ReferenceValidationError(field_prefix, "must be an object {model, width, height, params}")
    unknown = set(cam) - {"model", "width", "height", "params"}
    if unknown:
        raise ReferenceValidationError(f"{field_prefix}.{sorted(unknown)[0]}", "unknown field")
    for k in ("model", "width", "height", "params"):
        if k not in cam:
            raise ReferenceValidationError(f"{field_prefix}.{k}", "is required")
    model = cam["model"]
    if not isinstance(model, str):
        raise ReferenceValidationError(f"{field_prefix}.model", "must be a COLMAP camera model name")
    model = model.upper()
    if model not in SUPPORTED_CAMERA_MODELS:
        why = {
            "SPHERICAL": "spherical (360°) images are not supported as references",
            "EQUIRECTANGULAR": "spherical (360°) images are not supported as references",
        }.get(model, "fisheye and other models are not supported" if "FISHEYE" in model else "unknown model")
        raise ReferenceValidationError(
            f"{field_prefix}.model", f"{model}: {why}; supported: {', '.join(SUPPORTED_CAMERA_MODELS)}"
        )
    for k in ("width", "height"):
        v = cam[k]
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
            raise ReferenceValidationError(f"{field_prefix}.{k}", f"must be a positive integer, got {v!r}")
    params = cam["params"]
    if not isinstance(params, list | tuple):
        raise ReferenceValidationError(f"{field_prefix}.params", "must be a list of numbers")
    vals = [_finite_float(p, f"{field_prefix}.params[{i}]") for i, p in enumerate(params)]
    try:
        camera = Camera(model, int(cam["width"]), int(cam["height"]), tuple(vals))
    except CameraError as exc:
        msg = str(exc)
        sub = "params[0]" if "focal" in msg else "params"
        raise ReferenceValidationError(f"{field_prefix}.{sub}", msg) from exc
    return camera


def validate_sigma(value: Any, field_name: str, upper: float) -> tuple[float, float, float] | None:
    """A stated 1-sigma per axis: None (not stated), one number (the same on every axis) or a list of 3; each
    finite, >= 0 and <= ``upper``. Returns the (3,) tuple or None."""
    if value is None:
        return None
    if isinstance(value, list | tuple | np.ndarray):
        v = _float_vector(value, 3, field_name)
    else:
        v = np.full(3, _finite_float(value, field_name))
    if np.any(v < 0) or np.any(v > upper):
        raise ReferenceValidationError(field_name, f"1-sigma per axis must be in [0, {upper:g}], got {v.tolist()}")
    return float(v[0]), float(v[1]), float(v[2])


def validate_pose_sigmas(
    position_sigma_m: Any, orientation_sigma_deg: Any
) -> tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]:
    """(position (3,) m, orientation (3,) degrees) stated sigmas, each None when not stated."""
    return (
        validate_sigma(position_sigma_m, "position_sigma_m", MAX_POSITION_SIGMA_M),
        validate_sigma(orientation_sigma_deg, "orientation_sigma_deg", MAX_ORIENTATION_SIGMA_DEG),
    )


def validate_capture_id(value: Any, field_name: str = "capture_id") -> str | None:
    """None, or a non-empty string of <= 256 characters without control characters."""
    if value is None:
        return None
    if not isinstance(value, str) or not value or len(value) > MAX_CAPTURE_ID_LEN:
        raise ReferenceValidationError(field_name, f"must be a non-empty string of <= {MAX_CAPTURE_ID_LEN} chars")
    if any(ord(c) < 32 for c in value):
        raise ReferenceValidationError(field_name, "must not contain control characters")
    return value


def validate_source(source: Any, source_id: Any) -> tuple[str, str]:
    if source not in SOURCES:
        raise ReferenceValidationError("source", f"must be one of {', '.join(SOURCES)}, got {source!r}")
    if not isinstance(source_id, str) or not source_id or len(source_id) > MAX_SOURCE_ID_LEN:
        raise ReferenceValidationError(
            "source_id", f"must be a non-empty string of <= {MAX_SOURCE_ID_LEN} chars"
        )
    if any(ord(c) < 32 for c in source_id):
        raise ReferenceValidationError("source_id", "must not contain control characters")
    return source, source_id


def pose_from_enu_quaternion(
    lat: float, lon: float, h: float, q_enu_from_cam: Sequence[float]
) -> tuple[tuple[float, float, float, float], Rigid3]:
    """Canonical (qw >= 0) ``q_enu_from_cam`` and the derived ``ecef_from_cam``."""
    q = np.asarray(q_enu_from_cam, dtype=np.float64)
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    R = quat_wxyz_to_matrix(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3])), geodesy.ecef_from_cam(lat, lon, h, R)
