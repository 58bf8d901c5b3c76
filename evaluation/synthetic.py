"""Synthetic posed scenes with exact ground truth, written in the marloc-queries/1 layout or built in memory.

The world is a walled courtyard (frame: metres, **z up**): a textured ground plane ``z = 0``, four
inward-facing textured walls and a few textured boxes near the walls. Every surface is a rectangle with its
own random texture (multi-scale value noise, blobs, rectangles, strokes and text-like glyphs), so SIFT and
learned detectors find many distinctive, repeatable keypoints.

Rendering casts one ray per pixel (OpenCV pixel convention: the centre of the top-left pixel is (0, 0); camera
axes x right, y down, z forward) and intersects it with every plane whose image bounding box it falls in; the
nearest hit wins (a z-buffer). The texture is sampled with trilinear mip-mapping (the level follows each
pixel's texel footprint), so distant or grazing surfaces do not alias. A distorted camera (SIMPLE_RADIAL,
RADIAL, OPENCV) is rendered exactly: each distorted pixel's ray is its undistorted normalised coordinate, so
``camera.project`` of a world point lands on the pixel that shows it.

Motions (``SyntheticConfig.motion``):

- ``forward``: driving-like, along the courtyard's long axis, small heading changes (default 1 m/step);
- ``lateral``: a façade walk, camera looking at the +y wall while stepping sideways (default 0.8 m/step);
- ``rotation_only``: tum-rpy-like, rotating ~2°/step about a nearly fixed centre (default 3 mm/step), i.e. no
  parallax for intra-sequence triangulation; a correct localizer reports "not localized".

References are placed near query frames (a lateral/longitudinal offset of ``ref_offset_m`` and a rotation
jitter of ``ref_rot_jitter_deg``), like photos from another capture of the same place.

VIO: each sequence has its own random device frame (a random rigid transform of the world, so no absolute pose
leaks); ``device_from_cam`` = [qw,qx,qy,qz, camera centre in the device frame]. Noisy poses compose the true
relative motion between consecutive frames perturbed by N(0, (vio_trans_frac·step)²) per axis in translation
and N(0, vio_rot_deg²) per axis in rotation (a random walk, as in ``../shared/data/README.md``).
``queries_clean.json`` holds exact relative poses in another random device frame.

Usage::

    scene = write_scene("/tmp/syn", SyntheticConfig(motion="lateral", camera_model="OPENCV"))  # files + GT
    sb = make_batch(num_frames=10, num_references=5, config=SyntheticConfig(seed=3))  # in memory
    result = localizer.localize(sb.batch, sb.references)   # compare with sb.gt_cam_from_world
"""

from __future__ import annotations

import functools
import json
import math
import string
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.camera import Camera, project
from service.localization.io.scene import QUERIES_FORMAT
from service.localization.types import QueryBatch, QueryFrame, ReferenceView

Motion = Literal["forward", "lateral", "rotation_only"]
DEFAULT_STEP_M: dict[str, float] = {"forward": 1.0, "lateral": 0.8, "rotation_only": 0.003}
DEFAULT_ROT_STEP_DEG: dict[str, float] = {"forward": 1.0, "lateral": 1.0, "rotation_only": 2.0}
NEAR_M = 0.05
MIP_LEVELS = 6  # texture sizes are multiples of 2 ** (MIP_LEVELS - 1)


@dataclass(frozen=True)
class SyntheticConfig:
    """Parameters of a synthetic scene (all lengths in metres, angles in degrees).

    Attributes:
        num_references: posed reference images.
        num_sequences: query sequences.
        frames_per_sequence: frames per query sequence.
        motion: ``forward`` | ``lateral`` | ``rotation_only`` (see module docstring).
        step_m: camera-centre distance between consecutive frames; None: per-motion default.
        rot_step_deg: heading random-walk sigma per step (forward/lateral) or rotation per step
            (rotation_only);
            None: per-motion default.
        width, height: image size in pixels.
        focal_px: focal length in pixels; None: 0.8 * width.
        camera_model: ``PINHOLE`` | ``SIMPLE_RADIAL`` | ``RADIAL`` | ``OPENCV``.
        distortion: distortion params in COLMAP order after the focal/principal point (k for SIMPLE_RADIAL,
            k1 k2 for RADIAL, k1 k2 p1 p2 for OPENCV); empty: a moderate default for the model.
        vio_trans_frac: VIO translation noise per step, 1-sigma per axis, as a fraction of the step length.
        vio_rot_deg: VIO rotation noise per step, 1-sigma per axis (deg).
        device_frame: ``random`` (a uniformly random rotation, like ``../shared/data``) or ``gravity_aligned``
            (a random rotation about the world's z = up only, as real VIO frames are; device z is up; VIO
            rotation noise is then about the vertical only).
        ref_offset_m: typical offset of a reference from the query frame it is placed near.
        ref_rot_jitter_deg: typical rotation of a reference away from that frame's orientation.
        color: RGB images (else grey).
        pixel_noise: sigma of additive Gaussian image noise (grey levels); 0 for none.
        texels_per_m: texture resolution.
        courtyard_m: (length along x, width along y, wall height).
        num_boxes: textured boxes in the courtyard.
        seed: random seed (world, trajectories, noise).
        scene_name: name written to ``queries.json`` (query ids are ``<scene_name>/qNN``).
    """

    num_references: int = 3
    num_sequences: int = 2
    frames_per_sequence: int = 8
    motion: Motion = "forward"
    step_m: float | None = None
    rot_step_deg: float | None = None
    width: int = 640
    height: int = 480
    focal_px: float | None = None
    camera_model: str = "PINHOLE"
    distortion: tuple[float, ...] = ()
    vio_trans_frac: float = 0.01
    vio_rot_deg: float = 0.1
    device_frame: Literal["random", "gravity_aligned"] = "random"
    ref_offset_m: float = 1.0
    ref_rot_jitter_deg: float = 8.0
    color: bool = True
    pixel_noise: float = 1.0
    texels_per_m: float = 48.0
    courtyard_m: tuple[float, float, float] = (48.0, 20.0, 8.0)
    num_boxes: int = 6
    seed: int = 0
    scene_name: str = "synthetic"

    def __post_init__(self) -> None:
        if self.motion not in DEFAULT_STEP_M:
            raise ValueError(f"motion must be one of {sorted(DEFAULT_STEP_M)}, got {self.motion!r}")
        if self.device_frame not in ("random", "gravity_aligned"):
            raise ValueError(f"device_frame must be 'random' or 'gravity_aligned', got {self.device_frame!r}")
        if self.num_references < 1 or self.num_sequences < 1 or self.frames_per_sequence < 1:
            raise ValueError("num_references, num_sequences and frames_per_sequence must be >= 1")
        self.camera()  # validates the camera model and parameters

    @property
    def step(self) -> float:
        return DEFAULT_STEP_M[self.motion] if self.step_m is None else float(self.step_m)

    @property
    def rot_step(self) -> float:
        return DEFAULT_ROT_STEP_DEG[self.motion] if self.rot_step_deg is None else float(self.rot_step_deg)

    def camera(self) -> Camera:
        """The camera of every image (principal point at the image centre, pixel-centre convention)."""
        f = 0.8 * self.width if self.focal_px is None else float(self.focal_px)
        cx, cy = (self.width - 1) / 2.0, (self.height - 1) / 2.0
        model = self.camera_model.upper()
        defaults = {
            "PINHOLE": (),
            "SIMPLE_RADIAL": (-0.08,),
            "RADIAL": (-0.08, 0.01),
            "OPENCV": (-0.1, 0.02, 0.0008, -0.0005),
        }
        if model not in defaults:
            raise ValueError(f"camera_model must be one of {sorted(defaults)}, got {self.camera_model!r}")
        d = tuple(self.distortion) if self.distortion else defaults[model]
        if model == "PINHOLE":
            params: tuple[float, ...] = (f, f, cx, cy)
        elif model == "OPENCV":
            params = (f, f, cx, cy, *d)
        else:
            params = (f, cx, cy, *d)
        return Camera(model, self.width, self.height, params)


# ----------------------------------------------------------------------------------------------- textures


def _ceil_to(x: float, m: int) -> int:
    return max(m, int(math.ceil(x / m)) * m)


def make_texture(
    rng: np.random.Generator, width: int, height: int, texels_per_m: float, color: bool
) -> np.ndarray:
    """A rich random texture.

    Args:
        rng: random generator.
        width, height: texture size in texels.
        texels_per_m: resolution, used to size the elements in metres (2 cm .. 1 m).
        color: (H, W, 3) RGB if True, else (H, W).

    Returns:
        uint8 texture.
    """
    h, w = int(height), int(width)
    ch = 3 if color else 1
    # multi-scale value noise (cell sizes in metres): octaves summed on the finest grid, upsampled once
    cells_m, amps = (4.0, 1.0, 0.25, 0.06), (38.0, 30.0, 24.0, 16.0)
    fine = max(cells_m[-1] * texels_per_m, 1.5)
    fh, fw = int(h / fine) + 3, int(w / fine) + 3
    acc = np.zeros((fh, fw, ch), np.float32)
    for cell_m, amp in zip(cells_m, amps, strict=True):
        cell = max(cell_m * texels_per_m, 1.5)
        gh, gw = int(h / cell) + 3, int(w / cell) + 3
        g = amp * rng.standard_normal((gh, gw)).astype(np.float32)
        if color and cell_m >= 1.0:
            g = g[:, :, None] + 0.5 * amp * rng.standard_normal((gh, gw, 3)).astype(np.float32)
        else:
            g = np.repeat(g[:, :, None], ch, axis=2)
        scale = cell / fine
        up = cv2.resize(g, (int(gw * scale), int(gh * scale)), interpolation=cv2.INTER_CUBIC)
        up = up.reshape(up.shape[0], up.shape[1], ch)[:fh, :fw]
        acc[: up.shape[0], : up.shape[1]] += up
    img = cv2.resize(acc, (int(fw * fine), int(fh * fine)), interpolation=cv2.INTER_CUBIC)
    img = img.reshape(img.shape[0], img.shape[1], ch)[:h, :w]
    img += 128.0
    canvas = np.ascontiguousarray(np.clip(img, 0, 255).astype(np.uint8))
    area_m2 = (w / texels_per_m) * (h / texels_per_m)

    def colour() -> tuple[float, ...]:
        if color:
            return tuple(int(v) for v in rng.integers(0, 256, 3))
        return (int(rng.integers(0, 256)),)

    def px(m: float) -> int:
        return max(1, int(round(m * texels_per_m)))

    n = max(8, int(area_m2 * 1.2))
    xs, ys = rng.uniform(0, w, n), rng.uniform(0, h, n)
    rs = np.exp(rng.uniform(np.log(0.02), np.log(0.5), n))
    for i in range(n):  # blobs (filled ellipses)
        ax = (px(rs[i]), px(rs[i] * rng.uniform(0.4, 1.0)))
        cv2.ellipse(
            canvas,
            (int(xs[i]), int(ys[i])),
            ax,
            float(rng.uniform(0, 180)),
            0,
            360,
            colour(),
            -1,
            cv2.LINE_AA,
        )
    n = max(4, int(area_m2 * 0.4))
    for _ in range(n):  # rectangles, filled or outlined
        x0, y0 = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        x1, y1 = x0 + px(rng.uniform(0.05, 0.8)), y0 + px(rng.uniform(0.05, 0.8))
        cv2.rectangle(
            canvas, (x0, y0), (x1, y1), colour(), -1 if rng.random() < 0.5 else px(0.02), cv2.LINE_AA
        )
    n = max(4, int(area_m2 * 0.4))
    for _ in range(n):  # strokes (polylines)
        k = int(rng.integers(2, 5))
        p0 = rng.uniform([0, 0], [w, h])
        pts = (p0 + np.cumsum(rng.normal(0, 0.3 * texels_per_m, (k, 2)), axis=0)).astype(np.int32)
        cv2.polylines(
            canvas, [pts.reshape(-1, 1, 2)], False, colour(), px(rng.uniform(0.01, 0.05)), cv2.LINE_AA
        )
    n = max(4, int(area_m2 * 0.35))
    fonts = (
        cv2.FONT_HERSHEY_SIMPLEX,
        cv2.FONT_HERSHEY_DUPLEX,
        cv2.FONT_HERSHEY_COMPLEX,
        cv2.FONT_HERSHEY_TRIPLEX,
        cv2.FONT_HERSHEY_PLAIN,
    )
    letters = string.ascii_uppercase + string.digits
    for _ in range(n):  # text-like glyph strings
        txt = "".join(rng.choice(list(letters), int(rng.integers(2, 8))))
        height_m = rng.uniform(0.05, 0.35)
        scale = height_m * texels_per_m / 22.0
        cv2.putText(
            canvas,
            txt,
            (int(rng.uniform(-0.1 * w, w)), int(rng.uniform(0, h * 1.05))),
            fonts[int(rng.integers(len(fonts)))],
            scale,
            colour(),
            max(1, int(round(scale * 1.8))),
            cv2.LINE_AA,
        )
    out = cv2.GaussianBlur(canvas, (0, 0), 0.6)
    return out if color else out.reshape(h, w)


# ----------------------------------------------------------------------------------------------- world


@dataclass
class TexturedPlane:
    """A textured rectangle in the world.

    Points: ``X = origin + a * axis_u + b * axis_v`` for a in [0, size_m[0]], b in [0, size_m[1]]; texel
    (col, row) has its centre at ``a = (col + 0.5) / ppm[0]``, ``b = (row + 0.5) / ppm[1]``. Visible from the
    side ``normal = axis_v x axis_u`` points to.

    Attributes:
        name: label.
        origin: (3,) world point of the texture's top-left corner.
        axis_u: (3,) unit vector along texture columns.
        axis_v: (3,) unit vector along texture rows (orthogonal to ``axis_u``).
        size_m: extent along (u, v) in metres.
        levels: mip pyramid, ``levels[0]`` the full texture (H, W[, 3]) uint8, each next one half the size.
    """

    name: str
    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    size_m: tuple[float, float]
    levels: list[np.ndarray]

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.axis_v, self.axis_u)

    @property
    def ppm(self) -> tuple[float, float]:
        h, w = self.levels[0].shape[:2]
        return w / self.size_m[0], h / self.size_m[1]

    def point(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(N, 3) world points at plane coordinates (a, b) in metres."""
        a = np.asarray(a, np.float64).reshape(-1, 1)
        b = np.asarray(b, np.float64).reshape(-1, 1)
        return self.origin + a * self.axis_u + b * self.axis_v

    def corners(self) -> np.ndarray:
        """(4, 3) world corners in order (0,0), (A,0), (A,B), (0,B)."""
        A, B = self.size_m
        return self.point(np.array([0.0, A, A, 0.0]), np.array([0.0, 0.0, B, B]))


def make_plane(
    rng: np.random.Generator,
    name: str,
    center: np.ndarray,
    normal: np.ndarray,
    up: np.ndarray,
    width_m: float,
    height_m: float,
    texels_per_m: float,
    color: bool,
) -> TexturedPlane:
    """A textured rectangle centred at ``center``, seen from ``normal``'s side, texture rows along ``-up``."""
    n = np.asarray(normal, np.float64)
    n /= np.linalg.norm(n)
    v = -np.asarray(up, np.float64)
    v -= n * (v @ n)
    v /= np.linalg.norm(v)
    u = np.cross(n, v)
    m = 2 ** (MIP_LEVELS - 1)
    tw, th = _ceil_to(width_m * texels_per_m, m), _ceil_to(height_m * texels_per_m, m)
    tex = make_texture(rng, tw, th, texels_per_m, color)
    levels = [tex]
    for _ in range(MIP_LEVELS - 1):
        prev = levels[-1]
        levels.append(
            cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
        )
    origin = np.asarray(center, np.float64) - u * width_m / 2 - v * height_m / 2
    return TexturedPlane(name, origin, u, v, (float(width_m), float(height_m)), levels)


@dataclass
class SyntheticWorld:
    """Textured planes of a courtyard (world: metres, z up) and its boxes (obstacles when placing cameras)."""

    planes: list[TexturedPlane]
    bounds_xy: tuple[float, float]  # half length (x), half width (y)
    boxes: list[tuple[np.ndarray, float, np.ndarray]]  # (centre xy, yaw rad, half sizes (hx, hy, hz))
    color: bool

    def render(
        self,
        camera: Camera,
        cam_from_world: Rigid3,
        rng: np.random.Generator | None = None,
        pixel_noise: float = 0.0,
    ) -> np.ndarray:
        """(H, W, 3) RGB or (H, W) grey uint8 image of the world seen by ``camera`` at ``cam_from_world``."""
        return render(self, camera, cam_from_world, rng=rng, pixel_noise=pixel_noise)[0]


def build_world(config: SyntheticConfig, rng: np.random.Generator | None = None) -> SyntheticWorld:
    """The courtyard of ``config`` (ground, four walls, ``num_boxes`` boxes), textures drawn from ``rng``."""
    rng = np.random.default_rng(config.seed) if rng is None else rng
    L, W, Hw = config.courtyard_m
    ppm, col = config.texels_per_m, config.color
    ex, ey, ez = np.eye(3)
    planes = [
        make_plane(rng, "ground", np.zeros(3), ez, ey, L, W, ppm, col),
        make_plane(rng, "wall+y", np.array([0, W / 2, Hw / 2]), -ey, ez, L, Hw, ppm, col),
        make_plane(rng, "wall-y", np.array([0, -W / 2, Hw / 2]), ey, ez, L, Hw, ppm, col),
        make_plane(rng, "wall+x", np.array([L / 2, 0, Hw / 2]), -ex, ez, W, Hw, ppm, col),
        make_plane(rng, "wall-x", np.array([-L / 2, 0, Hw / 2]), ex, ez, W, Hw, ppm, col),
    ]
    boxes = []
    for i in range(config.num_boxes):
        side = 1.0 if i % 2 == 0 else -1.0
        hx, hy, hz = rng.uniform(0.5, 1.5), rng.uniform(0.4, 1.0), rng.uniform(0.5, 1.3)
        c = np.array([rng.uniform(-L / 2 + 3, L / 2 - 3), side * (W / 2 - rng.uniform(1.5, 3.0))])
        yaw = rng.uniform(-0.4, 0.4)
        boxes.append((c, yaw, np.array([hx, hy, hz])))
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        bx, by = Rz[:, 0], Rz[:, 1]
        c3 = np.array([c[0], c[1], hz])
        for sgn in (1.0, -1.0):
            planes.append(
                make_plane(
                    rng, f"box{i}x{sgn:+.0f}", c3 + sgn * hx * bx, sgn * bx, ez, 2 * hy, 2 * hz, ppm, col
                )
            )
            planes.append(
                make_plane(
                    rng, f"box{i}y{sgn:+.0f}", c3 + sgn * hy * by, sgn * by, ez, 2 * hx, 2 * hz, ppm, col
                )
            )
        planes.append(make_plane(rng, f"box{i}top", c3 + hz * ez, ez, by, 2 * hx, 2 * hy, ppm, col))
    return SyntheticWorld(planes, (L / 2, W / 2), boxes, col)


# ----------------------------------------------------------------------------------------------- rendering


@functools.lru_cache(maxsize=8)
def _normalized_grid(camera: Camera) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float]]:
    """(H, W) float32 undistorted normalised X, Y of each pixel and their (xmin, xmax, ymin, ymax)."""
    xs, ys = np.meshgrid(
        np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64)
    )
    fx, fy = camera.focal_xy
    cx, cy = camera.principal_point
    if camera.is_distorted:
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        und = cv2.undistortPoints(pts, camera.K, camera.dist_coeffs, None, None, criteria=crit).reshape(-1, 2)
        X = und[:, 0].reshape(xs.shape)
        Y = und[:, 1].reshape(xs.shape)
    else:
        X, Y = (xs - cx) / fx, (ys - cy) / fy
    bounds = (float(X.min()), float(X.max()), float(Y.min()), float(Y.max()))
    X32, Y32 = X.astype(np.float32), Y.astype(np.float32)
    X32.setflags(write=False)
    Y32.setflags(write=False)
    return X32, Y32, bounds


def _clip_polygon(poly: np.ndarray, keep: callable) -> np.ndarray:  # type: ignore[valid-type]
    """Sutherland-Hodgman clip of a (N, D) polygon against a half-space ``keep(p) -> signed value >= 0``."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        fp, fq = keep(p), keep(q)
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            out.append(p + (q - p) * (fp / (fp - fq)))
    return np.array(out) if out else np.zeros((0, poly.shape[1]))


def _plane_pixel_bbox(
    plane: TexturedPlane, camera: Camera, cam_from_world: Rigid3, bounds: tuple[float, float, float, float]
) -> tuple[int, int, int, int] | None:
    """Pixel bbox (r0, r1, c0, c1), end-exclusive, that contains the plane's image, or None when invisible."""
    poly = cam_from_world.transform(plane.corners())
    poly = _clip_polygon(poly, lambda p: p[2] - NEAR_M)
    if len(poly) < 3:
        return None
    xy = poly[:, :2] / poly[:, 2:3]
    xmin, xmax, ymin, ymax = bounds
    pad = 1e-3
    for keep in (
        lambda p: p[0] - (xmin - pad),
        lambda p: (xmax + pad) - p[0],
        lambda p: p[1] - (ymin - pad),
        lambda p: (ymax + pad) - p[1],
    ):
        xy = _clip_polygon(xy, keep)
        if len(xy) < 3:
            return None
    # sample the boundary densely: distortion bends straight edges
    s = np.linspace(0, 1, 24, endpoint=False)[:, None]
    edges = np.concatenate([xy[i] + s * (xy[(i + 1) % len(xy)] - xy[i]) for i in range(len(xy))])
    pix, _ = _project_normalized(camera, edges)
    c0, r0 = np.floor(pix.min(axis=0)).astype(int) - 2
    c1, r1 = np.ceil(pix.max(axis=0)).astype(int) + 3
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, camera.height), min(c1, camera.width)
    if r0 >= r1 or c0 >= c1:
        return None
    return int(r0), int(r1), int(c0), int(c1)


def _project_normalized(camera: Camera, xy: np.ndarray) -> tuple[np.ndarray, None]:
    """(N, 2) pixels of (N, 2) undistorted normalised coordinates (applies the camera's distortion)."""
    pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return project(camera, pts)[0], None


def _sample_trilinear(
    levels: list[np.ndarray], col: np.ndarray, row: np.ndarray, lod: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    """Trilinear texture lookup on a pixel block.

    Args:
        levels: mip pyramid of the texture.
        col, row: (h, w) float32 level-0 texel coordinates (texel centres at integers).
        lod: (h, w) level of detail in [0, len(levels) - 1] (log2 of the texel footprint of a pixel).
        mask: (h, w) bool, the pixels wanted.

    Returns:
        (M, C) float32 colours of the M masked pixels (row-major order).
    """
    lm = lod[mask]
    lo = int(np.floor(lm.min()))
    hi = min(int(np.ceil(lm.max())), len(levels) - 1)
    acc = np.zeros((len(lm), 1 if levels[0].ndim == 2 else levels[0].shape[2]), np.float32)
    for level in range(lo, hi + 1):
        w = np.clip(1.0 - np.abs(lm - np.float32(level)), 0.0, 1.0)
        if not np.any(w > 0):
            continue
        sc = np.float32(2.0**-level)
        mx = (col + np.float32(0.5)) * sc - np.float32(0.5)
        my = (row + np.float32(0.5)) * sc - np.float32(0.5)
        val = cv2.remap(levels[level], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        acc += val.reshape(val.shape[0], val.shape[1], -1)[mask].astype(np.float32) * w[:, None]
    return acc


def render(
    world: SyntheticWorld,
    camera: Camera,
    cam_from_world: Rigid3,
    rng: np.random.Generator | None = None,
    pixel_noise: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render the world.

    Args:
        world: the textured planes.
        camera: intrinsics (distortion honoured exactly).
        cam_from_world: world-to-camera pose (x_cam = R x_world + t, OpenCV axes).
        rng: generator of the image noise (needed when ``pixel_noise > 0``).
        pixel_noise: sigma of additive Gaussian noise in grey levels.

    Returns:
        image: (H, W, 3) RGB or (H, W) grey uint8.
        depth: (H, W) float32 camera z of the visible surface (inf where nothing is hit).
        plane_id: (H, W) int16 index into ``world.planes`` of the visible surface (-1 for the sky).
    """
    H, W = camera.height, camera.width
    X, Y, bounds = _normalized_grid(camera)
    R_cw = cam_from_world.R
    C = cam_from_world.inverse().t
    depth = np.full((H, W), np.inf, np.float32)
    pid = np.full((H, W), -1, np.int16)
    boxes: dict[int, tuple[int, int, int, int]] = {}
    for k, pl in enumerate(world.planes):
        if (C - pl.origin) @ pl.normal <= 1e-9:  # back face
            continue
        bb = _plane_pixel_bbox(pl, camera, cam_from_world, bounds)
        if bb is None:
            continue
        r0, r1, c0, c1 = bb
        Xs, Ys = X[r0:r1, c0:c1], Y[r0:r1, c0:c1]
        n_c, u_c, v_c = R_cw @ pl.normal, R_cw @ pl.axis_u, R_cw @ pl.axis_v
        denom = Xs * np.float32(n_c[0]) + Ys * np.float32(n_c[1]) + np.float32(n_c[2])
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.float32((pl.origin - C) @ pl.normal) / denom
        a = np.float32((C - pl.origin) @ pl.axis_u) + s * (
            Xs * np.float32(u_c[0]) + Ys * np.float32(u_c[1]) + np.float32(u_c[2])
        )
        b = np.float32((C - pl.origin) @ pl.axis_v) + s * (
            Xs * np.float32(v_c[0]) + Ys * np.float32(v_c[1]) + np.float32(v_c[2])
        )
        A, B = pl.size_m
        dsub = depth[r0:r1, c0:c1]
        hit = (s > NEAR_M) & (a >= 0) & (a < A) & (b >= 0) & (b < B) & (s < dsub)
        if not hit.any():
            continue
        dsub[hit] = s[hit]
        pid[r0:r1, c0:c1][hit] = k
        boxes[k] = bb
    ch = 3 if world.color else 1
    img = np.zeros((H, W, ch), np.float32)
    fx, fy = camera.focal_xy
    for k, (r0, r1, c0, c1) in boxes.items():
        mask = pid[r0:r1, c0:c1] == k
        if not mask.any():
            continue
        pl = world.planes[k]
        x, y = X[r0:r1, c0:c1], Y[r0:r1, c0:c1]
        s = np.where(mask, depth[r0:r1, c0:c1], np.float32(1.0))
        n_c, u_c, v_c = (np.asarray(R_cw @ w, np.float32) for w in (pl.normal, pl.axis_u, pl.axis_v))
        denom = x * n_c[0] + y * n_c[1] + n_c[2]
        du = x * u_c[0] + y * u_c[1] + u_c[2]
        dv = x * v_c[0] + y * v_c[1] + v_c[2]
        pu, pv = pl.ppm
        col = np.float32(pu * ((C - pl.origin) @ pl.axis_u) - 0.5) + np.float32(pu) * s * du
        row = np.float32(pv * ((C - pl.origin) @ pl.axis_v) - 0.5) + np.float32(pv) * s * dv
        # texel footprint per pixel: d(texel)/d(pixel) (normalised coordinates change by 1/f per pixel)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ru, rv = du / denom, dv / denom
            kx, ky = s / np.float32(fx), s / np.float32(fy)
            dcol_dx = np.float32(pu) * kx * (u_c[0] - n_c[0] * ru)
            dcol_dy = np.float32(pu) * ky * (u_c[1] - n_c[1] * ru)
            drow_dx = np.float32(pv) * kx * (v_c[0] - n_c[0] * rv)
            drow_dy = np.float32(pv) * ky * (v_c[1] - n_c[1] * rv)
            foot = np.maximum(dcol_dx * dcol_dx + drow_dx * drow_dx, dcol_dy * dcol_dy + drow_dy * drow_dy)
            lod = 0.5 * np.log2(np.maximum(foot, np.float32(1e-12)))
        lod = np.clip(np.nan_to_num(lod, nan=0.0), 0.0, float(len(pl.levels) - 1))
        img[r0:r1, c0:c1][mask] = _sample_trilinear(pl.levels, col, row, lod, mask)
    sky = pid < 0
    if sky.any():
        d = np.stack([X[sky], Y[sky], np.ones(int(sky.sum()), np.float32)], axis=1) @ R_cw  # world directions
        elev = d[:, 2] / np.linalg.norm(d, axis=1)
        base = np.array([200.0, 215.0, 235.0] if ch == 3 else [212.0], np.float32)
        img[sky] = base[None, :] + (30.0 * elev)[:, None]
    if pixel_noise > 0:
        rng = np.random.default_rng() if rng is None else rng
        img += np.float32(pixel_noise) * rng.standard_normal(img.shape, dtype=np.float32)  # per channel
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return (out if ch == 3 else out[:, :, 0]), depth, pid


# ----------------------------------------------------------------------------------------------- poses


def cam_from_world_look(center: np.ndarray, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> Rigid3:
    """cam_from_world of a camera at ``center`` (world, z up) looking along heading ``yaw`` (rad, from +x
    toward
    +y), tilted up by ``pitch`` and rolled by ``roll`` about its optical axis (OpenCV camera axes)."""
    f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R_wc = np.stack([r, d, f], axis=1)
    cr, sr = np.cos(roll), np.sin(roll)
    R_wc = R_wc @ np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]])
    return Rigid3(R_wc, np.asarray(center, np.float64)).inverse()


def random_rigid(
    rng: np.random.Generator, translation_sigma_m: float = 10.0, gravity_aligned: bool = False
) -> Rigid3:
    """A uniformly random rotation (or a random rotation about z only) and a N(0, sigma²) translation."""
    if gravity_aligned:
        yaw = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        return Rigid3(R, rng.normal(0.0, translation_sigma_m, 3))
    q = rng.standard_normal(4)
    return Rigid3.from_qt(q / np.linalg.norm(q), rng.normal(0.0, translation_sigma_m, 3))


def _clear_of_boxes(world: SyntheticWorld, c: np.ndarray, margin: float = 0.8) -> bool:
    for bc, yaw, hs in world.boxes:
        d = c[:2] - bc
        lx = np.cos(yaw) * d[0] + np.sin(yaw) * d[1]
        ly = -np.sin(yaw) * d[0] + np.cos(yaw) * d[1]
        if abs(lx) < hs[0] + margin and abs(ly) < hs[1] + margin:
            return False
    return True


def _inside(world: SyntheticWorld, c: np.ndarray, margin: float = 1.0) -> bool:
    hx, hy = world.bounds_xy
    return abs(c[0]) < hx - margin and abs(c[1]) < hy - margin and _clear_of_boxes(world, c)


def make_trajectory(
    config: SyntheticConfig, world: SyntheticWorld, n: int, rng: np.random.Generator
) -> list[Rigid3]:
    """``n`` cam_from_world poses of one sequence with ``config.motion``, inside the courtyard."""
    hx, hy = world.bounds_xy
    step, rot = config.step, math.radians(config.rot_step)
    for _attempt in range(200):
        poses = []
        if config.motion == "forward":
            direction = 1.0 if rng.random() < 0.5 else -1.0
            span = step * (n - 1)
            x0 = rng.uniform(-hx + 4, max(-hx + 4, hx - 4 - span))
            x0 = x0 if direction > 0 else -x0
            c = np.array([x0, rng.uniform(-1.0, 1.0), rng.uniform(1.4, 1.7)])
            yaw = (0.0 if direction > 0 else np.pi) + rng.normal(0, math.radians(3))
            yaw_rate = 0.0
            for _ in range(n):
                poses.append(cam_from_world_look(c, yaw, rng.normal(0, 0.01), rng.normal(0, 0.01)))
                yaw_rate = 0.7 * yaw_rate + rng.normal(0, rot)
                yaw += yaw_rate
                c = c + step * np.array([np.cos(yaw), np.sin(yaw), 0.0])
        elif config.motion == "lateral":
            facing = 1.0 if rng.random() < 0.5 else -1.0  # look at the +y or -y wall
            direction = 1.0 if rng.random() < 0.5 else -1.0
            span = step * (n - 1)
            half = max(0.0, hx - 3.0 - span / 2)
            x0 = rng.uniform(-half, half) - direction * span / 2
            dist = rng.uniform(6.5, 9.0)
            c = np.array([x0, facing * (hy - dist), rng.uniform(1.4, 1.8)])
            yaw0 = facing * np.pi / 2
            yaw_off = rng.normal(0, math.radians(5))
            for _ in range(n):
                poses.append(
                    cam_from_world_look(
                        c, yaw0 + yaw_off, math.radians(6) + rng.normal(0, 0.01), rng.normal(0, 0.01)
                    )
                )
                yaw_off = 0.8 * yaw_off + rng.normal(0, rot)
                c = c + step * np.array([direction, rng.normal(0, 0.05), rng.normal(0, 0.02)])
        else:  # rotation_only
            c = np.array([rng.uniform(-hx + 8, hx - 8), rng.uniform(-hy + 5, hy - 5), rng.uniform(1.3, 1.7)])
            yaw, pitch, roll = rng.uniform(-np.pi, np.pi), 0.0, 0.0
            axis = rng.normal(0, 1, 3) * np.array([1.0, 0.5, 0.5])
            axis /= np.linalg.norm(axis)
            for _ in range(n):
                poses.append(cam_from_world_look(c, yaw, pitch, roll))
                axis = axis + rng.normal(0, 0.2, 3)
                axis /= np.linalg.norm(axis)
                yaw += rot * axis[0]
                pitch = float(np.clip(pitch + rot * axis[1], -0.3, 0.3))
                roll = float(np.clip(roll + rot * axis[2], -0.3, 0.3))
                c = c + rng.normal(0, step / math.sqrt(3), 3)
        if all(_inside(world, p.inverse().t) for p in poses):
            return poses
    raise RuntimeError(f"could not place a {config.motion} trajectory of {n} frames in the courtyard")


def place_reference(
    config: SyntheticConfig, world: SyntheticWorld, near: Rigid3, rng: np.random.Generator
) -> Rigid3:
    """cam_from_world of a reference photo taken near the query pose ``near`` (offset and rotated)."""
    wfc = near.inverse()
    for _ in range(200):
        right, fwd = wfc.R[:, 0].copy(), wfc.R[:, 2].copy()
        right[2] = fwd[2] = 0.0
        right /= max(np.linalg.norm(right), 1e-9)
        fwd /= max(np.linalg.norm(fwd), 1e-9)
        off = config.ref_offset_m
        lateral = rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0) * off
        along = rng.uniform(-1.0, 1.0) * off
        c = wfc.t + lateral * right + along * fwd + np.array([0, 0, rng.normal(0, 0.1 * off)])
        if not _inside(world, c):
            continue
        jit = math.radians(config.ref_rot_jitter_deg)
        R_jit = rotvec_to_matrix(rng.normal(0, 1, 3) * np.array([0.3, 1.0, 0.15]) * jit)  # mostly yaw (cam y)
        R_wc = wfc.R @ R_jit
        return Rigid3(R_wc, c).inverse()
    raise RuntimeError("could not place a reference near the query frame")


def vio_device_from_cam(
    cam_from_world: list[Rigid3],
    device_from_world: Rigid3,
    rng: np.random.Generator,
    trans_frac: float,
    rot_deg: float,
    yaw_only: bool = False,
) -> list[Rigid3]:
    """Simulated VIO: device_from_cam of each frame (random walk of relative-motion noise, exact if zero).

    Args:
        cam_from_world: true poses of the sequence.
        device_from_world: the device frame (the first frame's device pose is exact in it).
        rng: noise generator.
        trans_frac: translation noise per step, 1-sigma per axis, as a fraction of the step length.
        rot_deg: rotation noise per step, 1-sigma per axis (deg).
        yaw_only: rotation noise about the world's vertical (z) only, as gravity-aware VIO drifts.
    """
    out = [device_from_world @ cam_from_world[0].inverse()]
    for i in range(1, len(cam_from_world)):
        rel = cam_from_world[i - 1] @ cam_from_world[i].inverse()  # cam_{i-1}_from_cam_i
        if trans_frac > 0 or rot_deg > 0:
            step = float(np.linalg.norm(rel.t))
            if yaw_only:
                up_in_cam = cam_from_world[i].R @ np.array([0.0, 0.0, 1.0])
                dR = rotvec_to_matrix(up_in_cam * rng.normal(0.0, math.radians(rot_deg)))
            else:
                dR = rotvec_to_matrix(rng.normal(0.0, math.radians(rot_deg), 3))
            dt = rng.normal(0.0, trans_frac * step, 3)
            rel = Rigid3(rel.R @ dR, rel.t + dt)
        out.append(out[-1] @ rel)
    return out


# ----------------------------------------------------------------------------------------------- scenes


@dataclass
class SyntheticSequence:
    """One query sequence: image names, GT cam_from_world, VIO device_from_cam (noisy and exact)."""

    query_id: str
    images: list[str]
    cam_from_world: list[Rigid3]
    device_from_cam: list[Rigid3]
    device_from_cam_clean: list[Rigid3]
    world_from_device: Rigid3  # of the noisy file's device frame (exact for its first frame)
    world_from_device_clean: Rigid3


@dataclass
class SyntheticScene:
    """A generated scene in memory (images rendered on demand by :meth:`image`)."""

    config: SyntheticConfig
    world: SyntheticWorld
    camera: Camera
    references: dict[str, Rigid3]  # name -> cam_from_world
    sequences: list[SyntheticSequence]
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def poses(self) -> dict[str, Rigid3]:
        """cam_from_world of every image (references and query frames)."""
        out = dict(self.references)
        for s in self.sequences:
            out.update(zip(s.images, s.cam_from_world, strict=True))
        return out

    def groundtruth(self) -> dict[str, Rigid3]:
        """cam_from_world of every query frame."""
        return {n: p for s in self.sequences for n, p in zip(s.images, s.cam_from_world, strict=True)}

    def image(self, name: str) -> np.ndarray:
        """The rendered image ``name`` (deterministic: noise seeded by config seed and the name)."""
        if name not in self._cache:
            pose = self.poses()[name]
            seed = [self.config.seed, *name.encode()]
            self._cache[name] = self.world.render(
                self.camera, pose, np.random.default_rng(seed), self.config.pixel_noise
            )
        return self._cache[name]

    def reference_views(self) -> list[ReferenceView]:
        return [
            ReferenceView(
                ref_id=n, camera=self.camera, cam_from_world=p, load_image=(lambda n=n: self.image(n))
            )
            for n, p in self.references.items()
        ]

    def batch(self, seq: SyntheticSequence, clean: bool = False) -> QueryBatch:
        dfc = seq.device_from_cam_clean if clean else seq.device_from_cam
        frames = [
            QueryFrame(
                image_id=n, image=self.image(n), camera=self.camera, device_from_cam=d, timestamp=float(i)
            )
            for i, (n, d) in enumerate(zip(seq.images, dfc, strict=True))
        ]
        sigma = None
        if not clean and (self.config.vio_trans_frac > 0 or self.config.vio_rot_deg > 0):
            sigma = {"trans_frac": self.config.vio_trans_frac, "rot_deg": self.config.vio_rot_deg}
        return QueryBatch(frames=frames, vio_sigma=sigma, query_id=seq.query_id)


def generate_scene(config: SyntheticConfig) -> SyntheticScene:
    """Build the world, query trajectories and references of ``config`` (images are rendered lazily)."""
    rng = np.random.default_rng(config.seed)
    world = build_world(config, rng)
    cam = config.camera()
    seqs: list[SyntheticSequence] = []
    for si in range(config.num_sequences):
        poses = make_trajectory(config, world, config.frames_per_sequence, rng)
        names = [f"queries/q{si:02d}/f{j:03d}.png" for j in range(len(poses))]
        up = config.device_frame == "gravity_aligned"
        d_noisy = random_rigid(rng, gravity_aligned=up)
        d_clean = random_rigid(rng, gravity_aligned=up)
        dfc = vio_device_from_cam(poses, d_noisy, rng, config.vio_trans_frac, config.vio_rot_deg, yaw_only=up)
        dfc_clean = vio_device_from_cam(poses, d_clean, rng, 0.0, 0.0)
        seqs.append(
            SyntheticSequence(
                f"{config.scene_name}/q{si:02d}",
                names,
                poses,
                dfc,
                dfc_clean,
                d_noisy.inverse(),
                d_clean.inverse(),
            )
        )
    refs: dict[str, Rigid3] = {}
    K, S = config.num_references, config.num_sequences
    per_seq = math.ceil(K / S)
    for k in range(K):
        seq = seqs[k % S]
        slot = k // S
        j = int(round((slot + 0.5) / per_seq * (len(seq.cam_from_world) - 1)))
        refs[f"references/r{k:03d}.png"] = place_reference(config, world, seq.cam_from_world[j], rng)
    return SyntheticScene(config, world, cam, refs, seqs)


def _pose_line(name: str, cam_from_world: Rigid3) -> str:
    qt = cam_from_world.to_qt7()
    return name + " " + " ".join(f"{v:.10f}" for v in qt[:4]) + " " + " ".join(f"{v:.9f}" for v in qt[4:])


def _intrinsics_line(name: str, cam: Camera) -> str:
    if cam.model == "PINHOLE":
        fx, fy, cx, cy = cam.params
        return f"{name} {fx:.6f} {fy:.6f} {cx:.6f} {cy:.6f} {cam.width} {cam.height}"
    return f"{name} {cam.model} {cam.width} {cam.height} " + " ".join(f"{p:.10g}" for p in cam.params)


def _queries_json(scene: SyntheticScene, clean: bool) -> dict:
    cfg = scene.config
    vio = None if clean else {"trans_frac_per_step": cfg.vio_trans_frac, "rot_deg_per_step": cfg.vio_rot_deg}
    queries = []
    for s in scene.sequences:
        dfc = s.device_from_cam_clean if clean else s.device_from_cam
        queries.append(
            {
                "id": s.query_id,
                "frames": [
                    {"image": n, "device_from_cam": [round(float(v), 10) for v in d.to_qt7()]}
                    for n, d in zip(s.images, dfc, strict=True)
                ],
            }
        )
    return {
        "format": QUERIES_FORMAT,
        "scene": cfg.scene_name,
        "conventions": {
            "pose": "[qw, qx, qy, qz, tx, ty, tz]",
            "device_from_cam": "camera-to-device; t is the camera centre in the device frame",
            "references.txt": "cam_from_world (world-to-camera)",
        },
        "vio_noise": vio,
        "synthetic": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "queries": queries,
    }


def write_scene(
    root: str | Path,
    config: SyntheticConfig | None = None,
    scene: SyntheticScene | None = None,
    images: bool = True,
) -> SyntheticScene:
    """Render a scene into ``root`` in the marloc-queries/1 layout.

    Writes ``references.txt`` (cam_from_world), ``intrinsics.txt`` (PINHOLE lines ``name fx fy cx cy w h``, or
    ``name MODEL w h params...`` for a distorted camera), ``queries.json`` (noisy VIO), ``queries_clean.json``
    (exact relative poses, another device frame), ``groundtruth.txt`` (cam_from_world of the query frames) and
    the PNG images (``images=False`` skips rendering: the text files alone, e.g. for metric tests). Returns
    the
    in-memory scene (GT and device frames included).
    """
    root = Path(root)
    scene = generate_scene(config or SyntheticConfig()) if scene is None else scene
    names = list(scene.references) + [n for s in scene.sequences for n in s.images]
    for n in names if images else ():
        p = root / n
        p.parent.mkdir(parents=True, exist_ok=True)
        img = scene.image(n)
        ok = cv2.imwrite(str(p), img[:, :, ::-1] if img.ndim == 3 else img)
        if not ok:
            raise OSError(f"cannot write {p}")
    root.mkdir(parents=True, exist_ok=True)
    (root / "references.txt").write_text(
        "# name qw qx qy qz tx ty tz   cam_from_world of each posed reference image (x_cam = R x_world + t)\n"
        + "".join(_pose_line(n, p) + "\n" for n, p in scene.references.items())
    )
    (root / "groundtruth.txt").write_text(
        "# name qw qx qy qz tx ty tz   cam_from_world ground truth of every query frame, metres\n"
        + "".join(_pose_line(n, p) + "\n" for n, p in scene.groundtruth().items())
    )
    head = (
        "# name fx fy cx cy width height   (PINHOLE, pixels)\n"
        if scene.camera.model == "PINHOLE"
        else "# name MODEL width height params...   (COLMAP model and parameter order, pixels)\n"
    )
    (root / "intrinsics.txt").write_text(
        head + "".join(_intrinsics_line(n, scene.camera) + "\n" for n in names)
    )
    (root / "queries.json").write_text(json.dumps(_queries_json(scene, clean=False), indent=1))
    (root / "queries_clean.json").write_text(json.dumps(_queries_json(scene, clean=True), indent=1))
    return scene


@dataclass
class SyntheticBatch:
    """One in-memory query batch with its references and exact answers.

    Attributes:
        batch: the query batch (noisy or clean VIO, ``query_id`` set).
        references: posed references with rendered images (``load_image``).
        gt_cam_from_world: {image_id: cam_from_world} of the query frames.
        world_from_device: the true alignment of the batch's device frame (exact for the first frame; with VIO
            noise later frames drift from it).
        scene: the generating scene.
    """

    batch: QueryBatch
    references: list[ReferenceView]
    gt_cam_from_world: dict[str, Rigid3]
    world_from_device: Rigid3
    scene: SyntheticScene


def make_batch(
    num_frames: int = 10,
    num_references: int = 3,
    config: SyntheticConfig | None = None,
    clean: bool = False,
) -> SyntheticBatch:
    """A single synthetic batch in memory, for benchmarks sweeping N frames and K references.

    Args:
        num_frames: frames in the batch (e.g. 5, 10, 20).
        num_references: references placed along the batch's trajectory (e.g. 1..10).
        config: base config (motion, step, noise, seed, ...); its counts are overridden.
        clean: exact VIO (the ``queries_clean.json`` setting) instead of noisy.
    """
    cfg = replace(
        config or SyntheticConfig(),
        num_sequences=1,
        frames_per_sequence=int(num_frames),
        num_references=int(num_references),
    )
    scene = generate_scene(cfg)
    seq = scene.sequences[0]
    return SyntheticBatch(
        batch=scene.batch(seq, clean=clean),
        references=scene.reference_views(),
        gt_cam_from_world=scene.groundtruth(),
        world_from_device=seq.world_from_device_clean if clean else seq.world_from_device,
        scene=scene,
    )
