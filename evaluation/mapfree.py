"""The Niantic Map-Free relocalization layout: reader into a marloc :class:`Scene`, submission writer.

Layout of one scene folder ``sNNNNN/`` (github.com/nianticlabs/map-free-reloc, README "Organization")::

    seq0/frame_00000.jpg ...     reference scan (val/test: one image, ``seq0/frame_00000.jpg``)
    seq1/frame_00000.jpg ...     query scan
    intrinsics.txt               ``frame_path fx fy cx cy width height`` (PINHOLE, pixels)
    poses.txt                    ``frame_path qw qx qy qz tx ty tz``: **cam_from_world**
                                 (x_cam = R x_world + t), metric; val/test: the world is the reference
                                 camera (``seq0/frame_00000.jpg`` has identity pose); test: query lines are
                                 all zeros (ground truth withheld)
    poses_device.txt (optional)  device tracking poses (phone SDK), same format; val/test: in windows of 9
                                 frames (indices 10k+1 .. 10k+9), each expressed so that its last frame
                                 (10k+9) is identity; frames 10k are omitted

The benchmark's own readers skip every line that contains ``#`` anywhere, and frames are identified by
``int(name[-9:-4])`` (five digits before a three-letter extension).

Submission: ``pose_sNNNNN.txt`` per scene, one line ``frame_path qw qx qy qz tx ty tz confidence`` per
estimated query frame (cam_from_world, same frame as ``poses.txt``), fields separated by **single spaces**
(the benchmark splits on ``' '`` and ignores lines without exactly 9 fields), zipped at the zip's root.

:func:`load_mapfree_scene` maps a Map-Free scene onto marloc's model as the MARLoc paper does: references =
seq0 frames (posed), queries = seq1 frames as one sequence or windows of N frames, whose ``device_from_cam``
are seq1's own relative poses (from ``poses.txt``: exact "VIO"; or from ``poses_device.txt``) re-expressed in
a random device frame per sequence, so no absolute pose leaks. Ground truth is read separately
(:func:`load_mapfree_groundtruth`), for metrics only.
"""

from __future__ import annotations

import json
import re
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from service.geometry import Rigid3
from service.localization.camera import Camera
from service.localization.io.scene import QUERIES_FORMAT, QuerySequence, Scene

REFERENCE_SEQ = "seq0"
QUERY_SEQ = "seq1"
_FRAME_RE = re.compile(r"(\d{5})\.[A-Za-z0-9]{3}$")


def frame_number(name: str) -> int:
    """The benchmark's frame id of a path: ``int(name[-9:-4])`` (e.g. 12 for ``seq1/frame_00012.jpg``)."""
    m = _FRAME_RE.search(name)
    if m is None:
        raise ValueError(
            f"{name!r} does not end in five digits and a three-letter extension (frame_00000.jpg)"
        )
    return int(m.group(1))


def read_mapfree_poses(path: str | Path) -> dict[str, Rigid3 | None]:
    """``poses.txt`` / ``poses_device.txt`` -> {frame_path: cam_from_world, or None for an invalid line}.

    Lines containing ``#`` and blank lines are skipped (as the benchmark does). A line whose quaternion is
    zero or not finite (the test split's withheld poses are all zeros) maps to None.
    """
    out: dict[str, Rigid3 | None] = {}
    for no, line in enumerate(Path(path).read_text().splitlines(), 1):
        if "#" in line or not line.strip():
            continue
        parts = line.split()
        if len(parts) < 8:
            raise ValueError(f"{path}:{no}: expected 'frame_path qw qx qy qz tx ty tz', got {line!r}")
        try:
            v = np.array([float(x) for x in parts[1:8]])
        except ValueError as e:
            raise ValueError(f"{path}:{no}: {e}") from e
        ok = np.all(np.isfinite(v)) and np.linalg.norm(v[:4]) > 1e-6
        out[parts[0]] = Rigid3.from_qt7(v) if ok else None
    return out


def read_mapfree_intrinsics(path: str | Path) -> dict[str, Camera]:
    """``intrinsics.txt`` (``frame_path fx fy cx cy width height``) -> {frame_path: PINHOLE Camera}."""
    out: dict[str, Camera] = {}
    for no, line in enumerate(Path(path).read_text().splitlines(), 1):
        if "#" in line or not line.strip():
            continue
        parts = line.split()
        if len(parts) != 7:
            raise ValueError(f"{path}:{no}: expected 'frame_path fx fy cx cy width height', got {line!r}")
        fx, fy, cx, cy, w, h = (float(x) for x in parts[1:])
        out[parts[0]] = Camera.pinhole(fx, fy, cx, cy, int(round(w)), int(round(h)))
    return out


def _seq_frames(names: Sequence[str], seq: str) -> list[str]:
    return sorted((n for n in names if n.split("/")[0] == seq), key=frame_number)


def _random_rigid(rng: np.random.Generator, translation_sigma_m: float = 10.0) -> Rigid3:
    q = rng.standard_normal(4)
    return Rigid3.from_qt(q / np.linalg.norm(q), rng.normal(0.0, translation_sigma_m, 3))


def _windows(n: int, window: int | None, stride: int | None, offset: int) -> list[tuple[int, int]]:
    if window is None:
        return [(0, n)] if n else []
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    stride = window if stride is None else int(stride)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    return [(i, i + window) for i in range(int(offset), n - window + 1, stride)]


def _device_windows(names: list[str], device: Mapping[str, Rigid3 | None]) -> list[list[str]]:
    """Consecutive runs of frames with device poses, each closed by a frame whose device pose is identity."""
    out, cur = [], []
    for n in names:
        p = device.get(n)
        if p is None:
            cur = []  # a gap: device poses before and after are not known to share a frame
            continue
        cur.append(n)
        if np.allclose(p.R, np.eye(3), atol=1e-9) and np.allclose(p.t, 0.0, atol=1e-9):
            out.append(cur)
            cur = []
    return out


def load_mapfree_scene(
    root: str | Path,
    window: int | None = None,
    stride: int | None = None,
    offset: int = 0,
    device_poses: Literal["groundtruth", "device"] = "groundtruth",
    seed: int = 0,
) -> Scene:
    """Read a Map-Free scene folder as a marloc :class:`Scene`.

    Args:
        root: the scene folder (``sNNNNN``); its name is the scene name, query ids are ``<name>/seq1`` (one
            sequence) or ``<name>/wNNN`` (windows).
        window: None: all seq1 frames as one sequence; N: windows of N consecutive frames (by frame number).
        stride: frames between window starts (default ``window``: no overlap). The Map-Free multi-frame track
            (9 frames ending at every 10th frame, index 9, 19, ...) is ``window=9, stride=10, offset=1``.
        offset: index of the first window's first frame.
        device_poses: ``groundtruth``: ``device_from_cam`` from seq1's poses in ``poses.txt`` (exact relative
            motion, the setting of the paper's Map-Free experiment; needs val/train ground truth);
            ``device``: from ``poses_device.txt`` (the phone's tracking); its windows are the runs closed by
            an identity pose and ``window``/``stride``/``offset`` are ignored.
        seed: seed of the random device frame of each sequence.

    Returns:
        A :class:`Scene` whose ``references`` are the posed seq0 frames (cam_from_world), ``cameras`` cover
        every frame of ``intrinsics.txt``, and whose sequences' frames are ``{"image", "device_from_cam"}``
        dicts. ``queries_meta`` records the source and options.
    """
    root = Path(root)
    name = root.name
    cameras = read_mapfree_intrinsics(root / "intrinsics.txt")
    poses = read_mapfree_poses(root / "poses.txt") if (root / "poses.txt").exists() else {}
    refs = {n: p for n in _seq_frames(list(poses), REFERENCE_SEQ) if (p := poses[n]) is not None}
    if not refs:
        raise ValueError(f"{root}: no posed {REFERENCE_SEQ} frame in poses.txt")
    queries = _seq_frames(list(cameras), QUERY_SEQ)
    rng = np.random.default_rng(seed)
    # (query_id, frames, cam_from_<tracking frame>) per sequence
    groups: list[tuple[str, list[str], dict[str, Rigid3]]] = []
    if device_poses == "groundtruth":
        missing = [n for n in queries if poses.get(n) is None]
        if missing:
            raise ValueError(
                f"{root}: {len(missing)} query frame(s) without a valid pose in poses.txt "
                f"(e.g. {missing[0]}; the test split withholds them): use device_poses='device'"
            )
        spans = _windows(len(queries), window, stride, offset)
        for k, (a, b) in enumerate(spans):
            qid = f"{name}/{QUERY_SEQ}" if window is None else f"{name}/w{k:03d}"
            groups.append((qid, queries[a:b], {n: poses[n] for n in queries[a:b]}))  # type: ignore[misc]
    elif device_poses == "device":
        dev_path = root / "poses_device.txt"
        if not dev_path.exists():
            raise ValueError(f"{root}: device_poses='device' needs poses_device.txt")
        dev = read_mapfree_poses(dev_path)
        for k, frames in enumerate(_device_windows(queries, dev)):
            groups.append((f"{name}/w{k:03d}", frames, {n: dev[n] for n in frames}))  # type: ignore[misc]
    else:
        raise ValueError(f"device_poses must be 'groundtruth' or 'device', got {device_poses!r}")
    sequences = []
    for qid, frames, cam_from_track in groups:
        device_from_track = _random_rigid(rng)
        sequences.append(
            QuerySequence(
                qid,
                [
                    {
                        "image": n,
                        "device_from_cam": [
                            float(v) for v in (device_from_track @ cam_from_track[n].inverse()).to_qt7()
                        ],
                    }
                    for n in frames
                ],
            )
        )
    meta = {
        "format": QUERIES_FORMAT,
        "scene": name,
        "source": "mapfree",
        "device_poses": device_poses,
        "window": window,
        "stride": stride,
        "offset": offset,
        "vio_noise": None,
    }
    return Scene(
        root=root, name=name, cameras=cameras, references=refs, sequences=sequences, queries_meta=meta
    )


def load_mapfree_groundtruth(root: str | Path) -> dict[str, Rigid3] | None:
    """cam_from_world of the seq1 frames with a valid pose in ``poses.txt`` (metrics only); None if there are
    none (test split)."""
    p = Path(root) / "poses.txt"
    if not p.exists():
        return None
    gt = {n: v for n, v in read_mapfree_poses(p).items() if v is not None and n.split("/")[0] == QUERY_SEQ}
    return gt or None


def write_scoring_files(
    scene: Scene, groundtruth: Mapping[str, Rigid3], out_dir: str | Path
) -> tuple[Path, Path]:
    """``queries.json`` and ``groundtruth.txt`` of a loaded scene, for ``score.py PRED GT QUERIES``.

    Returns:
        (queries_json_path, groundtruth_path) under ``out_dir``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    q = dict(scene.queries_meta)
    q["queries"] = [{"id": s.query_id, "frames": s.frames} for s in scene.sequences]
    qp = out / "queries.json"
    qp.write_text(json.dumps(q, indent=1))
    names = sorted({f["image"] for s in scene.sequences for f in s.frames}, key=frame_number)
    gp = out / "groundtruth.txt"
    gp.write_text(
        "# name qw qx qy qz tx ty tz   cam_from_world ground truth (Map-Free poses.txt)\n"
        + "".join(f"{n} " + " ".join(f"{v:.12g}" for v in groundtruth[n].to_qt7()) + "\n" for n in names)
    )
    return qp, gp


# ------------------------------------------------------------------------------------------- submission


def predictions_to_mapfree(
    predictions: Mapping[tuple[str, str], tuple[Rigid3, int]],
) -> dict[str, tuple[Rigid3, float]]:
    """{frame_path: (cam_from_world, confidence)} of predictions {(query_id, image): (pose, inliers)}.

    A frame claimed by several windows keeps the claim with most inliers; confidence = num_inliers.
    Non-finite poses are dropped (the benchmark would ignore them anyway).
    """
    out: dict[str, tuple[Rigid3, float]] = {}
    for (_qid, img), (pose, n) in predictions.items():
        if not (np.all(np.isfinite(pose.R)) and np.all(np.isfinite(pose.t))):
            continue
        if img not in out or n > out[img][1]:
            out[img] = (pose, float(n))
    return out


def format_submission_line(frame_path: str, cam_from_world: Rigid3, confidence: float) -> str:
    """``frame_path qw qx qy qz tx ty tz confidence`` with single spaces (exactly 9 fields)."""
    frame_number(frame_path)  # validates the name
    if any(c.isspace() for c in frame_path):
        raise ValueError(f"frame path {frame_path!r} contains whitespace")
    qt = cam_from_world.to_qt7()
    if not np.all(np.isfinite(qt)) or not np.isfinite(confidence):
        raise ValueError(f"non-finite pose or confidence for {frame_path}")
    return " ".join(
        [frame_path, *(f"{v:.9f}" for v in qt[:4]), *(f"{v:.6f}" for v in qt[4:]), f"{confidence:g}"]
    )


def write_mapfree_submission(
    out_dir: str | Path, scene_name: str, estimates: Mapping[str, tuple[Rigid3, float]]
) -> Path:
    """Write ``out_dir/pose_<scene_name>.txt`` (no header; lines sorted by frame number).

    Args:
        out_dir: folder (created).
        scene_name: e.g. ``s00525``.
        estimates: {frame_path: (cam_from_world, confidence)} (see :func:`predictions_to_mapfree`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"pose_{scene_name}.txt"
    lines = [format_submission_line(n, *estimates[n]) for n in sorted(estimates, key=frame_number)]
    path.write_text("".join(ln + "\n" for ln in lines))
    return path


def write_mapfree_submission_zip(
    zip_path: str | Path, per_scene: Mapping[str, Mapping[str, tuple[Rigid3, float]]]
) -> Path:
    """A submission ZIP: one ``pose_<scene>.txt`` per scene at the zip's root."""
    zip_path = Path(zip_path)
    zip_path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(zip_path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for scene, est in per_scene.items():
            lines = [format_submission_line(n, *est[n]) for n in sorted(est, key=frame_number)]
            zf.writestr(f"pose_{scene}.txt", "".join(ln + "\n" for ln in lines))
    return zip_path


def read_mapfree_submission(path: str | Path) -> dict[str, tuple[Rigid3, float]]:
    """{frame_path: (cam_from_world, confidence)} of a ``pose_<scene>.txt`` (9 single-space fields)."""
    out: dict[str, tuple[Rigid3, float]] = {}
    for no, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.strip().split(" ")
        if len(parts) != 9:
            raise ValueError(f"{path}:{no}: expected 9 single-space separated fields, got {len(parts)}")
        frame_number(parts[0])
        v = [float(x) for x in parts[1:]]
        out[parts[0]] = (Rigid3.from_qt7(v[:7]), v[7])
    return out


# ------------------------------------------------------------------------------------------- writer (tests)


@dataclass
class MapFreeFrame:
    """A frame to write: camera (PINHOLE), cam_from_world in any world, image (H, W[, 3]) uint8 RGB."""

    camera: Camera
    cam_from_world: Rigid3
    image: np.ndarray


def write_mapfree_scene(
    root: str | Path,
    references: Sequence[MapFreeFrame],
    queries: Sequence[MapFreeFrame],
    device_from_cam: Sequence[Rigid3] | None = None,
    device_window: int = 9,
    jpeg_quality: int = 95,
) -> Path:
    """Write frames in the Map-Free layout, poses relative to the first reference (as val/test do).

    Args:
        root: the scene folder to create (its name is the scene name, e.g. ``s00000``).
        references: seq0 frames (the first becomes the identity pose).
        queries: seq1 frames.
        device_from_cam: optional tracking poses of the query frames (any device frame): writes
            ``poses_device.txt`` like val/test, in windows of ``device_window`` frames (indices
            k(w+1)+1 .. k(w+1)+w), each re-expressed so its last frame is identity, frames k(w+1) omitted.
        device_window: frames per device window (Map-Free: 9).
        jpeg_quality: JPEG quality of the written images.

    Returns:
        ``root``.
    """
    root = Path(root)
    for seq in (REFERENCE_SEQ, QUERY_SEQ):
        (root / seq).mkdir(parents=True, exist_ok=True)
    ref0_from_world = references[0].cam_from_world
    world_from_ref0 = ref0_from_world.inverse()
    pose_lines, intr_lines = [], []
    for seq, frames in ((REFERENCE_SEQ, references), (QUERY_SEQ, queries)):
        for i, fr in enumerate(frames):
            if fr.camera.model not in ("PINHOLE", "SIMPLE_PINHOLE") or fr.camera.is_distorted:
                raise ValueError("the Map-Free layout stores PINHOLE intrinsics only")
            name = f"{seq}/frame_{i:05d}.jpg"
            img = fr.image
            ok = cv2.imwrite(
                str(root / name),
                img[:, :, ::-1] if img.ndim == 3 else img,
                [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)],
            )
            if not ok:
                raise OSError(f"cannot write {root / name}")
            pose = fr.cam_from_world @ world_from_ref0  # cam_from_ref0
            if seq == REFERENCE_SEQ and i == 0:
                pose = Rigid3.identity()
            pose_lines.append(name + " " + " ".join(f"{v:.16f}" for v in pose.to_qt7()))
            fx, fy = fr.camera.focal_xy
            cx, cy = fr.camera.principal_point
            intr_lines.append(
                f"{name} {fx:.6f} {fy:.6f} {cx:.6f} {cy:.6f} {fr.camera.width} {fr.camera.height}"
            )
    (root / "poses.txt").write_text("".join(ln + "\n" for ln in pose_lines))
    (root / "intrinsics.txt").write_text("".join(ln + "\n" for ln in intr_lines))
    if device_from_cam is not None:
        if len(device_from_cam) != len(queries):
            raise ValueError("device_from_cam needs one pose per query frame")
        lines = []
        w = int(device_window)
        for start in range(1, len(queries) - w + 1, w + 1):
            last = start + w - 1
            for i in range(start, last + 1):
                # the window's frame is the last camera's: cam_i_from_cam_last (identity for the last frame)
                pose = (
                    device_from_cam[i].inverse() @ device_from_cam[last] if i != last else Rigid3.identity()
                )
                lines.append(f"{QUERY_SEQ}/frame_{i:05d}.jpg " + " ".join(f"{v:.16f}" for v in pose.to_qt7()))
        (root / "poses_device.txt").write_text("".join(ln + "\n" for ln in lines))
    return root
