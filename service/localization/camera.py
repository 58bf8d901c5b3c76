"""Camera models (COLMAP names and parameter orders), projection and undistortion in numpy/OpenCV.

Supported models and their ``params``:

- ``SIMPLE_PINHOLE``: f, cx, cy
- ``PINHOLE``: fx, fy, cx, cy
- ``SIMPLE_RADIAL``: f, cx, cy, k
- ``RADIAL``: f, cx, cy, k1, k2
- ``OPENCV``: fx, fy, cx, cy, k1, k2, p1, p2

Pixel coordinates follow OpenCV and the data sets in ``../shared/data``: the centre of the top-left pixel is (0, 0).
Keypoints and principal points use the same convention, so pycolmap (whose own convention is (0.5, 0.5)) sees
consistent numbers. Camera axes are OpenCV's.
Spherical and fisheye models are rejected with a reason (not supported yet).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

CAMERA_MODELS: dict[str, int] = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
}
UNSUPPORTED_MODELS = {
    "OPENCV_FISHEYE": "fisheye models are not supported",
    "SIMPLE_RADIAL_FISHEYE": "fisheye models are not supported",
    "RADIAL_FISHEYE": "fisheye models are not supported",
    "THIN_PRISM_FISHEYE": "fisheye models are not supported",
    "FOV": "the FOV model is not supported",
    "FULL_OPENCV": "FULL_OPENCV is not supported",
    "EQUIRECTANGULAR": "spherical (equirectangular) images are not supported",
    "SPHERICAL": "spherical images are not supported",
}


class CameraError(ValueError):
    """Invalid camera model or parameters; the message says precisely what is wrong."""


@dataclass(frozen=True)
class Camera:
    """An intrinsic camera.

    Attributes:
        model: COLMAP model name (see module docstring).
        width: image width in pixels.
        height: image height in pixels.
        params: (P,) parameters in COLMAP order for ``model``.
    """

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        model = str(self.model).upper()
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        validate_camera(self)

    @staticmethod
    def pinhole(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> Camera:
        return Camera("PINHOLE", int(width), int(height), (fx, fy, cx, cy))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) calibration matrix."""
        fx, fy, cx, cy = self.focal_xy + self.principal_point
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])

    @property
    def focal_xy(self) -> tuple[float, float]:
        p = self.params
        if self.model in ("PINHOLE", "OPENCV"):
            return p[0], p[1]
        return p[0], p[0]

    @property
    def principal_point(self) -> tuple[float, float]:
        p = self.params
        if self.model in ("PINHOLE", "OPENCV"):
            return p[2], p[3]
        return p[1], p[2]

    @property
    def mean_focal(self) -> float:
        fx, fy = self.focal_xy
        return 0.5 * (fx + fy)

    @property
    def dist_coeffs(self) -> np.ndarray:
        """(4,) OpenCV distortion coefficients (k1, k2, p1, p2)."""
        p = self.params
        if self.model == "SIMPLE_RADIAL":
            return np.array([p[3], 0.0, 0.0, 0.0])
        if self.model == "RADIAL":
            return np.array([p[3], p[4], 0.0, 0.0])
        if self.model == "OPENCV":
            return np.array(p[4:8])
        return np.zeros(4)

    @property
    def is_distorted(self) -> bool:
        return bool(np.any(self.dist_coeffs != 0))

    def scaled(self, sx: float, sy: float | None = None) -> Camera:
        """The same camera for an image resized by (sx, sy) (pixel-centre convention x' = (x + .5) s - .5)."""
        sy = sx if sy is None else sy
        fx, fy = self.focal_xy
        cx, cy = self.principal_point
        fx, fy, cx, cy = fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
        w, h = int(round(self.width * sx)), int(round(self.height * sy))
        d = self.dist_coeffs
        if self.model == "OPENCV":
            return Camera("OPENCV", w, h, (fx, fy, cx, cy, *d))
        if not self.is_distorted:
            return Camera("PINHOLE", w, h, (fx, fy, cx, cy))
        return Camera("OPENCV", w, h, (fx, fy, cx, cy, *d))

    def to_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params)}

    @staticmethod
    def from_dict(d: dict) -> Camera:
        return Camera(d["model"], int(d["width"]), int(d["height"]), tuple(d["params"]))


def validate_camera(cam: Camera) -> None:
    """Raise :class:`CameraError` with a precise message when ``cam`` is not usable."""
    if cam.model in UNSUPPORTED_MODELS:
        raise CameraError(f"camera model {cam.model}: {UNSUPPORTED_MODELS[cam.model]}")
    if cam.model not in CAMERA_MODELS:
        raise CameraError(f"unknown camera model {cam.model!r}; supported: {sorted(CAMERA_MODELS)}")
    n = CAMERA_MODELS[cam.model]
    if len(cam.params) != n:
        raise CameraError(f"camera model {cam.model} takes {n} params, got {len(cam.params)}")
    if not all(np.isfinite(cam.params)):
        raise CameraError("camera params must be finite")
    if cam.width <= 0 or cam.height <= 0:
        raise CameraError(f"image size must be positive, got {cam.width}x{cam.height}")
    fx, fy = cam.focal_xy
    if fx <= 0 or fy <= 0:
        raise CameraError(f"focal length must be positive, got fx={fx}, fy={fy}")


def image_to_normalized(cam: Camera, points_px: np.ndarray) -> np.ndarray:
    """Undistorted normalised image coordinates of pixels.

    Args:
        cam: the camera.
        points_px: (N, 2) pixel coordinates (distorted, as observed).

    Returns:
        (N, 2) normalised coordinates (x/z, y/z) in OpenCV camera axes.
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2))
    if not cam.is_distorted:
        fx, fy = cam.focal_xy
        cx, cy = cam.principal_point
        return np.stack([(pts[:, 0] - cx) / fx, (pts[:, 1] - cy) / fy], axis=1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    und = cv2.undistortPoints(pts.reshape(-1, 1, 2), cam.K, cam.dist_coeffs, None, None, criteria=crit)
    return und.reshape(-1, 2).astype(np.float64)


def image_to_rays(cam: Camera, points_px: np.ndarray) -> np.ndarray:
    """(N, 3) unit bearing vectors in the camera frame of (N, 2) pixels."""
    xy = image_to_normalized(cam, points_px)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def project(cam: Camera, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to (distorted) pixels.

    Args:
        cam: the camera.
        points_cam: (N, 3) points in the camera frame (OpenCV axes).

    Returns:
        (N, 2) pixel coordinates and (N,) bool mask of points in front of the camera (z > 0).
    """
    X = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = X[:, 2]
    in_front = z > 1e-9
    zs = np.where(in_front, z, 1.0)
    x, y = X[:, 0] / zs, X[:, 1] / zs
    if cam.is_distorted:
        k1, k2, p1, p2 = cam.dist_coeffs
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = xd, yd
    fx, fy = cam.focal_xy
    cx, cy = cam.principal_point
    return np.stack([fx * x + cx, fy * y + cy], axis=1), in_front
