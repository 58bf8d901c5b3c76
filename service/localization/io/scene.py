"""Reader of the marloc-queries/1 scene layout (see ``../shared/data/README.md``).

A scene folder holds ``intrinsics.txt`` (PINHOLE, pixels), ``references.txt`` (cam_from_world of references,
[qw qx qy qz tx ty tz]), ``queries*.json`` (sequences of frames with ``device_from_cam``) and, for scoring only,
``groundtruth.txt``. Optional ``reference_sigmas.txt`` states each reference's 1-sigma pose uncertainty and
capture; a noisy-reference *variant* ``V`` is ``references.V.txt`` + ``reference_sigmas.V.txt``.
Nothing here reads ``groundtruth.txt`` except :func:`load_groundtruth`, which only metrics use.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ...geometry import Rigid3
from ..camera import Camera
from ..types import QueryBatch, QueryFrame, ReferenceView

QUERIES_FORMAT = "marloc-queries/1"


def read_pose_file(path: Path) -> dict[str, Rigid3]:
    """``name qw qx qy qz tx ty tz`` lines (comments with #) -> {name: Rigid3} (whatever frames the file says)."""
    out: dict[str, Rigid3] = {}
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 8:
            raise ValueError(f"{path}: expected 'name qw qx qy qz tx ty tz', got {line!r}")
        out[parts[0]] = Rigid3.from_qt7([float(v) for v in parts[1:8]])
    return out


@dataclass(frozen=True)
class ReferenceSigma:
    """Stated 1-sigma of one reference pose (isotropic per axis, as the files state it) and its capture."""

    position_sigma_m: float
    orientation_sigma_deg: float
    capture_id: str | None


def read_sigma_file(path: Path) -> dict[str, ReferenceSigma]:
    """``name position_sigma_m orientation_sigma_deg [capture]`` lines (comments with #) -> {name: sigma}."""
    out: dict[str, ReferenceSigma] = {}
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 3:
            raise ValueError(f"{path}: expected 'name position_sigma_m orientation_sigma_deg [capture]', got {line!r}")
        pos, rot = float(parts[1]), float(parts[2])
        if not (np.isfinite(pos) and np.isfinite(rot) and pos >= 0 and rot >= 0):
            raise ValueError(f"{path}: sigmas must be finite and >= 0, got {line!r}")
        out[parts[0]] = ReferenceSigma(pos, rot, parts[3] if len(parts) > 3 else None)
    return out


def reference_files(root: Path, references: str | None = None) -> tuple[Path, Path | None]:
    """(poses file, sigma file or None) of a scene's references; ``references`` names a variant (None: the
    scene's own ``references.txt`` and, if present, ``reference_sigmas.txt``). A named variant must have both."""
    if references in (None, "", "default"):
        sig = root / "reference_sigmas.txt"
        return root / "references.txt", (sig if sig.exists() else None)
    if "/" in references or references.startswith("."):
        raise ValueError(f"reference variant must be a bare name, got {references!r}")
    poses, sig = root / f"references.{references}.txt", root / f"reference_sigmas.{references}.txt"
    for p in (poses, sig):
        if not p.exists():
            raise FileNotFoundError(f"reference variant {references!r}: {p} does not exist")
    return poses, sig


def read_intrinsics(path: Path) -> dict[str, Camera]:
    """``name fx fy cx cy width height`` (PINHOLE) lines, or ``name MODEL width height params...`` lines."""
    out: dict[str, Camera] = {}
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if parts[1].isalpha() or "_" in parts[1]:
            out[parts[0]] = Camera(parts[1], int(parts[2]), int(parts[3]), tuple(float(v) for v in parts[4:]))
        else:
            fx, fy, cx, cy = (float(v) for v in parts[1:5])
            out[parts[0]] = Camera.pinhole(fx, fy, cx, cy, int(parts[5]), int(parts[6]))
    return out


def load_image(path: Path) -> np.ndarray:
    """(H, W) uint8 grey or (H, W, 3) uint8 RGB image from disk."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.ndim == 3:
        img = np.ascontiguousarray(img[:, :, ::-1])  # BGR -> RGB
    return img


@dataclass
class QuerySequence:
    """One query sequence of a scene file: its id and frames (image path relative to the scene)."""

    query_id: str
    frames: list[dict]
    device_id: str | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class Scene:
    """A marloc-queries/1 scene on disk."""

    root: Path
    name: str
    cameras: dict[str, Camera]
    references: dict[str, Rigid3]  # name -> cam_from_world
    sequences: list[QuerySequence]
    queries_meta: dict
    reference_sigmas: dict[str, ReferenceSigma] = field(default_factory=dict)  # name -> stated sigma (may be empty)
    references_variant: str | None = None

    def reference_views(self) -> list[ReferenceView]:
        """The posed references as :class:`ReferenceView` (``ref_id`` = image name, images loaded lazily)."""
        views = []
        for name, cam_from_world in sorted(self.references.items()):  # canonical order, as the service uses
            path = self.root / name
            sig = self.reference_sigmas.get(name)
            views.append(
                ReferenceView(
                    ref_id=name,
                    camera=self.cameras[name],
                    cam_from_world=cam_from_world,
                    load_image=(lambda p=path: load_image(p)),
                    position_sigma_m=None if sig is None else np.full(3, sig.position_sigma_m),
                    orientation_sigma_deg=None if sig is None else np.full(3, sig.orientation_sigma_deg),
                    capture_id=None if sig is None else sig.capture_id,
                )
            )
        return views

    def batch(self, seq: QuerySequence) -> QueryBatch:
        """Load one sequence as a :class:`QueryBatch` (images read from disk)."""
        frames = []
        for i, fr in enumerate(seq.frames):
            name = fr["image"]
            cam = Camera.from_dict(fr["camera"]) if "camera" in fr else self.cameras[name]
            frames.append(
                QueryFrame(
                    image_id=name,
                    image=load_image(self.root / name),
                    camera=cam,
                    device_from_cam=Rigid3.from_qt7(fr["device_from_cam"]),
                    timestamp=float(fr.get("timestamp", i)),
                    sensor_id=fr.get("sensor_id"),
                )
            )
        vio = self.queries_meta.get("vio_noise")
        sigma = None
        if vio:
            sigma = {"trans_frac": float(vio.get("trans_frac_per_step", 0.01)),
                     "rot_deg": float(vio.get("rot_deg_per_step", 0.1))}
        return QueryBatch(frames=frames, vio_sigma=sigma, query_id=seq.query_id)


def load_scene(root: str | Path, queries: str | Path | None = None, references: str | None = None) -> Scene:
    """Load a scene folder; ``queries`` defaults to ``root/queries.json`` (a relative path is tried in root);
    ``references`` names a noisy-reference variant (see :func:`reference_files`)."""
    root = Path(root)
    ref_path, sigma_path = reference_files(root, references)
    qpath = Path(queries) if queries is not None else root / "queries.json"
    if not qpath.exists() and (root / qpath).exists():
        qpath = root / qpath
    meta = json.loads(qpath.read_text())
    if meta.get("format") != QUERIES_FORMAT:
        raise ValueError(f"{qpath}: format {meta.get('format')!r}, expected {QUERIES_FORMAT!r}")
    seqs = [
        QuerySequence(
            q["id"], q["frames"], q.get("device_id"), {k: v for k, v in q.items() if k not in ("id", "frames")}
        )
        for q in meta["queries"]
    ]
    return Scene(
        root=root,
        name=str(meta.get("scene", root.name)),
        cameras=read_intrinsics(root / "intrinsics.txt"),
        references=read_pose_file(ref_path),
        sequences=seqs,
        queries_meta={k: v for k, v in meta.items() if k != "queries"},
        reference_sigmas=read_sigma_file(sigma_path) if sigma_path is not None else {},
        references_variant=None if references in (None, "", "default") else references,
    )


def load_groundtruth(root: str | Path) -> dict[str, Rigid3] | None:
    """cam_from_world ground truth (for metrics only), or None when the scene has none."""
    p = Path(root) / "groundtruth.txt"
    return read_pose_file(p) if p.exists() else None
