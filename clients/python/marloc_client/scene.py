"""Reading a marloc-queries/1 scene folder without numpy (see ``shared/data/README.md``).

``intrinsics.txt``: ``name fx fy cx cy width height`` (PINHOLE) or ``name MODEL width height params...``;
``references.txt``: ``name qw qx qy qz tx ty tz`` = cam_from_world; ``queries*.json``: sequences of frames
with
``device_from_cam`` = [qw, qx, qy, qz, tx, ty, tz]; optional ``reference_sigmas.txt``: ``name position_sigma_m
orientation_sigma_deg [capture]`` (stated 1-sigma per axis of each reference pose); a reference *variant* ``V`` is
``references.V.txt`` + ``reference_sigmas.V.txt``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class SceneCamera:
    model: str
    width: int
    height: int
    params: list[float]

    def to_api(self) -> dict[str, Any]:
        return {"model": self.model, "width": self.width, "height": self.height, "params": self.params}


def read_intrinsics(path: Path) -> dict[str, SceneCamera]:
    out = {}
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[1].replace("_", "").isalpha():
            out[parts[0]] = SceneCamera(parts[1].upper(), int(parts[2]), int(parts[3]), [float(v) for v in parts[4:]])
        else:
            fx, fy, cx, cy = (float(v) for v in parts[1:5])
            out[parts[0]] = SceneCamera("PINHOLE", int(parts[5]), int(parts[6]), [fx, fy, cx, cy])
    return out


def read_poses(path: Path) -> dict[str, list[float]]:
    """``name qw qx qy qz tx ty tz`` lines -> {name: [qw, qx, qy, qz, tx, ty, tz]}."""
    out = {}
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        out[parts[0]] = [float(v) for v in parts[1:8]]
    return out


@dataclass
class StatedSigma:
    """A reference's stated 1-sigma (metres / degrees, the same on every axis) and capture id (None: unknown)."""

    position_sigma_m: float
    orientation_sigma_deg: float
    capture_id: str | None


def reference_files(root: Path, references: str | None = None) -> tuple[Path, Path | None]:
    """(poses file, sigma file or None): ``references`` names a variant (both files must exist); None: the scene's
    ``references.txt`` and, if present, ``reference_sigmas.txt`` (the cache's and ``marloc bench``'s rule)."""
    root = Path(root)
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


def read_sigmas(path: Path) -> dict[str, StatedSigma]:
    """``name position_sigma_m orientation_sigma_deg [capture]`` lines (# comments) -> {name: StatedSigma}."""
    out = {}
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 3:
            raise ValueError(f"{path}: expected 'name position_sigma_m orientation_sigma_deg [capture]': {line!r}")
        pos, rot = float(parts[1]), float(parts[2])
        if not (pos >= 0 and rot >= 0) or pos == float("inf") or rot == float("inf"):
            raise ValueError(f"{path}: sigmas must be finite and >= 0: {line!r}")
        out[parts[0]] = StatedSigma(pos, rot, parts[3] if len(parts) > 3 else None)
    return out


def scene_name(root: Path) -> str:
    """``queries.json``'s ``scene`` when present, else the folder name (the cache's convention)."""
    q = root / "queries.json"
    if q.exists():
        try:
            name = json.loads(q.read_text()).get("scene")
            if isinstance(name, str) and name:
                return name
        except ValueError:
            pass
    return root.resolve().name


def read_queries(root: Path, queries: str | Path | None = None) -> dict[str, Any]:
    """The queries file (default ``root/queries.json``; a relative path is tried in ``root`` too)."""
    q = Path(queries) if queries is not None else root / "queries.json"
    if not q.exists() and (root / q).exists():
        q = root / q
    data = json.loads(q.read_text())
    if data.get("format") != "marloc-queries/1":
        raise ValueError(f"{q}: format {data.get('format')!r}, expected 'marloc-queries/1'")
    return data
