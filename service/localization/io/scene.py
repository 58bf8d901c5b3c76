"""Reader of the marloc-queries/1 scene layout (see ``../shared/data/README.md``).

A scene folder holds ``intrinsics.txt`` (PINHOLE, pixels), ``references.txt`` (cam_from_world of references,
[qw qx qy qz tx ty tz]), ``queries*.json`` (sequences of frames with ``device_from_cam``) and, for scoring only,
``groundtruth.txt``. Nothing here reads ``groundtruth.txt`` except :func:`load_groundtruth`, which only metrics use.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from ..geometry import Rigid3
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

    def reference_views(self) -> list[ReferenceView]:
        """The posed references as :class:`ReferenceView` (``ref_id`` = image name, images loaded lazily)."""
        views = []
        for name, cam_from_world in sorted(self.references.items()):  # canonical order, as the service uses
            path = self.root / name
            views.append(
                ReferenceView(
                    ref_id=name,
                    camera=self.cameras[name],
                    cam_from_world=cam_from_world,
                    load_image=(lambda p=path: load_image(p)),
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


def load_scene(root: str | Path, queries: str | Path | None = None) -> Scene:
    """Load a scene folder; ``queries`` defaults to ``root/queries.json`` (a relative path is tried in root)."""
    root = Path(root)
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
        references=read_pose_file(root / "references.txt"),
        sequences=seqs,
        queries_meta={k: v for k, v in meta.items() if k != "queries"},
    )


def load_groundtruth(root: str | Path) -> dict[str, Rigid3] | None:
    """cam_from_world ground truth (for metrics only), or None when the scene has none."""
    p = Path(root) / "groundtruth.txt"
    return read_pose_file(p) if p.exists() else None
