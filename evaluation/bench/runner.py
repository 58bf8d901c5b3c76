"""Run the localizer over every query sequence of a scene and write poses, metrics and plots.

Outputs in ``out_dir``:

- ``poses.txt``: the result format of ``../shared/data/README.md`` (cam_from_world, claimed frames only);
- ``metrics.json``: score.py's metrics (same key names) when ground truth exists, plus seconds per sequence and
  per-stage medians, per-sequence metrics, failure reasons and the config in force;
- ``frames.jsonl``: one JSON object per query frame, claimed or not, in query order: ``query_id``, ``image``,
  ``status``, ``num_inliers``, ``accuracy_position_m``, ``accuracy_orientation_deg`` (the 68 % radii the API
  returns in ``frames[].accuracy``; null for frames not claimed), so anyone can score the stated accuracy;
- ``recall.png``: recall against translation and rotation thresholds;
- for a Map-Free scene (``seq0/``, ``seq1/``): ``pose_<scene>.txt`` in the Map-Free submission format.

Ground truth (``groundtruth.txt``) is read **only** for metrics, after all sequences ran.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from service.localization.io.results import predictions_from_batches, write_results
from service.localization.io.scene import Scene, load_groundtruth, load_scene
from service.localization.pipeline import Localizer, PipelineConfig
from service.localization.types import BatchResult

from ..mapfree import (
    load_mapfree_groundtruth,
    load_mapfree_scene,
    predictions_to_mapfree,
    write_mapfree_submission,
)
from ..metrics import compute_metrics, frame_errors, per_sequence_metrics, plot_recall

log = logging.getLogger("marloc.bench")


def is_mapfree_scene(root: Path) -> bool:
    return (root / "seq0").is_dir() and (root / "seq1").is_dir() and (root / "poses.txt").exists()


def load_any_scene(root: str | Path, queries: str | Path | None = None, mapfree_window: int | None = None) -> Scene:
    """A marloc-queries/1 scene, or a Map-Free scene folder (``sNNNNN/seq0|seq1``)."""
    root = Path(root)
    if is_mapfree_scene(root):
        return load_mapfree_scene(root, window=mapfree_window)
    return load_scene(root, queries)


def _groundtruth(scene: Scene) -> dict | None:
    if is_mapfree_scene(scene.root):
        return load_mapfree_groundtruth(scene.root)
    return load_groundtruth(scene.root)


def fix_threads(threads: int) -> None:
    """Fixed thread counts so runs are reproducible and comparable."""
    cv2.setNumThreads(threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))


@dataclass
class SceneRun:
    scene: Scene
    results: list[BatchResult]
    seconds: list[float]
    metrics: dict[str, Any] | None
    out_dir: Path


def run_scene(
    scene_dir: str | Path,
    config: PipelineConfig,
    out_dir: str | Path,
    queries: str | Path | None = None,
    limit: int | None = None,
    progress: bool = True,
    localizer: Localizer | None = None,
    mapfree_window: int | None = None,
) -> SceneRun:
    """Localize every sequence of a scene and write the outputs (see module docstring)."""
    scene = load_any_scene(scene_dir, queries, mapfree_window)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    loc = localizer or Localizer(config)
    refs = scene.reference_views()
    seqs = scene.sequences[:limit] if limit else scene.sequences
    results: list[BatchResult] = []
    seconds: list[float] = []
    bar = tqdm(seqs, desc=f"{scene.name} [{config.name}]", unit="seq", disable=not progress)
    for seq in bar:
        batch = scene.batch(seq)
        t0 = time.perf_counter()
        res = loc.localize(batch, refs)
        seconds.append(time.perf_counter() - t0)
        results.append(res)
        bar.set_postfix(claimed=f"{res.num_claimed}/{len(res.frames)}", s=f"{seconds[-1]:.1f}")
    preds = predictions_from_batches(results)
    order = [(s.query_id, f["image"]) for s in seqs for f in s.frames]
    write_results(out / "poses.txt", preds, order=order)
    write_frames_jsonl(out / "frames.jsonl", seqs, results)
    if is_mapfree_scene(scene.root):
        write_mapfree_submission(out, scene.root.name, predictions_to_mapfree(preds))

    stage_names = sorted({k for r in results for k in r.timings})
    stage_median = {k: float(np.median([r.timings.get(k, 0.0) for r in results])) for k in stage_names}
    reasons = Counter(f.status.value for r in results for f in r.frames)
    batch_reasons = Counter(r.reason for r in results if r.status != "localized")
    report: dict[str, Any] = {
        "scene": scene.name,
        "config_name": config.name,
        "config_hash": config.config_hash(),
        "config": config.to_dict(),
        "feature_key": loc.feature_key,
        "sequences": len(seqs),
        "seconds_per_sequence": {s.query_id: round(t, 4) for s, t in zip(seqs, seconds, strict=True)},
        "seconds_per_sequence_median": float(np.median(seconds)) if seconds else None,
        "seconds_per_stage_median": stage_median,
        "frame_status_counts": dict(reasons),
        "batch_failure_reasons": dict(batch_reasons),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
    }
    metrics = None
    gt = _groundtruth(scene)
    if gt is not None:
        metrics = compute_metrics(preds, gt, seqs, scene.name)
        report.update(metrics)
        report["per_sequence"] = per_sequence_metrics(preds, gt, seqs, scene.name)
        plot_recall({config.name: frame_errors(preds, gt, seqs)}, out / "recall.png", title=scene.name)
    (out / "metrics.json").write_text(json.dumps(report, indent=2, default=_json_default))
    return SceneRun(scene, results, seconds, metrics, out)


def frame_records(sequences: list, results: list[BatchResult]) -> list[dict[str, Any]]:
    """One record per query frame of ``sequences`` (query order), claimed or not, from the localizer's results.

    Keys: ``query_id``, ``image``, ``status`` (a :class:`FrameStatus` value, ``missing`` if the localizer returned
    no result for the frame), ``num_inliers``, ``accuracy_position_m`` and ``accuracy_orientation_deg`` (the
    68 % radii, metres / degrees, as ``frames[].accuracy`` of the API; None unless the frame is claimed).
    """
    out: list[dict[str, Any]] = []
    for seq, res in zip(sequences, results, strict=True):
        by_image = {fr.image_id: fr for fr in res.frames}
        for f in seq.frames:
            image = str(f["image"] if isinstance(f, dict) else f)
            fr = by_image.get(image)
            claimed = fr is not None and fr.status.is_claim and fr.cam_from_world is not None
            out.append(
                {
                    "query_id": seq.query_id,
                    "image": image,
                    "status": fr.status.value if fr is not None else "missing",
                    "num_inliers": int(fr.num_inliers) if fr is not None else 0,
                    "accuracy_position_m": fr.accuracy_m if claimed else None,
                    "accuracy_orientation_deg": fr.accuracy_deg if claimed else None,
                }
            )
    return out


def write_frames_jsonl(path: Path, sequences: list, results: list[BatchResult]) -> None:
    """``frames.jsonl``: :func:`frame_records`, one JSON object per line."""
    with open(path, "w") as fh:
        for rec in frame_records(sequences, results):
            fh.write(json.dumps(rec, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")
