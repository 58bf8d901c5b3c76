"""The result file of a benchmark run (see ``../shared/data/README.md``, "Result file").

One line per frame the localizer **claims** (localized or propagated)::

    query_id image qw qx qy qz tx ty tz num_inliers

- pose = **cam_from_world** in the reference world (x_cam = R x_world + t), quaternion [qw, qx, qy, qz],
  metres;
- ``query_id`` verbatim from the queries file (e.g. ``kitti00/q00``), ``image`` as named there;
- ``num_inliers`` = that frame's own PnP inliers (0 for a frame placed through VIO from its batch's
  alignment).

Frames not listed count as not localized. ``../shared/tools/score.py`` skips blank lines and lines whose first
field starts with ``#``, and ignores columns after the pose, so the optional header comment written
here is safe.
It treats a line with a non-finite or zero quaternion as a *wrong claim*, and duplicates as an error; so does
:func:`read_results`.

In memory, predictions are ``{(query_id, image): (cam_from_world, num_inliers)}`` (:data:`Predictions`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ...geometry import Rigid3, matrix_to_quat_wxyz
from ..types import BatchResult

FrameKey = tuple[str, str]
"""(query_id, image)."""
Predictions = dict[FrameKey, tuple[Rigid3, int]]
"""{(query_id, image): (cam_from_world, num_inliers)} for the claimed frames only."""

HEADER = "# query_id image qw qx qy qz tx ty tz num_inliers   (cam_from_world in the reference world, metres)"


def invalid_pose() -> Rigid3:
    """The pose of a claimed-but-unusable line (NaN or zero quaternion): all NaN (scored as a wrong claim)."""
    return Rigid3(np.full((3, 3), np.nan), np.full(3, np.nan))


def format_line(query_id: str, image: str, cam_from_world: Rigid3, num_inliers: int) -> str:
    """One result line (no newline). Raises ``ValueError`` when a name contains whitespace or is empty."""
    for what, name in (("query_id", query_id), ("image", image)):
        if not name or any(c.isspace() for c in name):
            raise ValueError(f"{what} {name!r} must be non-empty and contain no whitespace")
    R = np.asarray(cam_from_world.R, dtype=np.float64)
    t = np.asarray(cam_from_world.t, dtype=np.float64)
    if np.all(np.isfinite(R)) and np.all(np.isfinite(t)):
        q = matrix_to_quat_wxyz(R)
    else:  # keep the claim visible; the scorer counts it as a wrong claim
        q, t = np.full(4, np.nan), np.full(3, np.nan)
    qs = " ".join(f"{v:.10f}" for v in q)
    ts = " ".join(f"{v:.6f}" for v in t)
    return f"{query_id} {image} {qs} {ts} {int(num_inliers)}"


def write_results(
    path: str | Path,
    predictions: Mapping[FrameKey, tuple[Rigid3, int]],
    order: Iterable[FrameKey] | None = None,
    header: bool = True,
) -> Path:
    """Write a result file.

    Args:
        path: output file (parent folders are created).
        predictions: {(query_id, image): (cam_from_world, num_inliers)} of the claimed frames.
        order: optional frame order (e.g. query order); keys not in ``predictions`` are skipped, predictions
            not in ``order`` are appended sorted. Default: sorted keys.
        header: write one ``#`` comment line first (score.py skips it).

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keys: list[FrameKey] = []
    seen: set[FrameKey] = set()
    for k in order or ():
        k = (str(k[0]), str(k[1]))
        if k in predictions and k not in seen:
            keys.append(k)
            seen.add(k)
    keys += sorted(k for k in predictions if k not in seen)
    lines = [HEADER] if header else []
    for k in keys:
        pose, n = predictions[k]
        lines.append(format_line(k[0], k[1], pose, n))
    path.write_text("\n".join(lines) + "\n")
    return path


def read_results(path: str | Path) -> Predictions:
    """Read a result file with score.py's rules.

    Blank lines and lines whose first field starts with ``#`` are skipped; at least 9 fields are required
    (``num_inliers`` defaults to 0 when the 10th is missing; further columns are ignored); a duplicate
    (query_id, image) or a malformed number raises ``ValueError`` naming the line. A non-finite or zero
    quaternion / non-finite translation reads as :func:`invalid_pose` (a claimed frame with no usable pose).
    """
    path = Path(path)
    out: Predictions = {}
    for no, line in enumerate(path.read_text().splitlines(), 1):
        s = line.split()
        if not s or s[0].startswith("#"):
            continue
        if len(s) < 9:
            raise ValueError(f"{path}:{no}: expected at least 9 fields, got {len(s)}")
        key = (s[0], s[1])
        if key in out:
            raise ValueError(f"{path}:{no}: duplicate entry for {key}")
        try:
            v = np.array([float(x) for x in s[2:9]])
            n = int(float(s[9])) if len(s) > 9 else 0
        except ValueError as e:
            raise ValueError(f"{path}:{no}: {e}") from e
        if not np.all(np.isfinite(v)) or np.linalg.norm(v[:4]) < 1e-6:
            out[key] = (invalid_pose(), n)
        else:
            out[key] = (Rigid3.from_qt7(v), n)
    return out


def predictions_from_batches(results: Iterable[BatchResult]) -> Predictions:
    """{(query_id, image_id): (cam_from_world, num_inliers)} of the claimed frames of localizer results.

    A claimed frame is one whose status ``is_claim`` and which has a pose. Raises ``ValueError`` when a batch
    has no ``query_id`` or a frame is claimed twice.
    """
    out: Predictions = {}
    for br in results:
        if not br.query_id:
            raise ValueError("a BatchResult without query_id cannot be written to a result file")
        for fr in br.frames:
            if not fr.status.is_claim or fr.cam_from_world is None:
                continue
            key = (br.query_id, fr.image_id)
            if key in out:
                raise ValueError(f"frame {key} claimed twice")
            out[key] = (fr.cam_from_world, int(fr.num_inliers))
    return out
