"""Localization metrics, identical to ``../shared/tools/score.py`` (the team's official scorer), from memory.

Definitions (score.py, ``../shared/data/README.md``):

- Every frame of every query sequence counts. A frame without a prediction is *not localized*: its errors are
  ``inf`` and it fails every threshold. A claimed frame with an unusable pose (non-finite) is a *wrong claim*:
  translation error 1e9 m, rotation error 180° (it counts as localized, and in the medians).
- translation error = distance between camera centres (m); rotation error = angle of R_est·R_gtᵀ (deg),
  computed as ``arccos((trace - 1) / 2)`` exactly as score.py does.
- ``recall_<cm>cm_<deg>deg`` at (0.10 m, 1°), (0.25 m, 2°), (0.5 m, 5°), (1 m, 10°) over **all** frames
  (``<=`` on both errors);
- ``pct_localized`` = claimed / all frames (%); ``median_t_cm_localized``, ``median_r_deg_localized`` over the
  claimed frames; ``precision_50cm_5deg`` = share of claimed frames within (0.5 m, 5°); the three are ``None``
  when nothing is claimed.

:func:`compute_metrics` returns those keys unrounded; :func:`round_like_score` applies score.py's rounding, so
``round_like_score(compute_metrics(...))`` equals ``score.py --json`` on the same result file. Extra keys
(not in score.py) are listed in :data:`EXTRA_KEYS`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.geometry import Rigid3
from service.localization.io.results import read_results
from service.localization.io.scene import read_pose_file

THRESHOLDS: tuple[tuple[float, float], ...] = ((0.10, 1.0), (0.25, 2.0), (0.50, 5.0), (1.0, 10.0))
"""(metres, degrees) recall thresholds of score.py."""
PRECISION_THRESHOLD: tuple[float, float] = (0.5, 5.0)
WRONG_CLAIM_T_M = 1e9
WRONG_CLAIM_R_DEG = 180.0

SCORE_KEYS: tuple[str, ...] = (
    "scene",
    "frames",
    "localized",
    "pct_localized",
    "median_t_cm_localized",
    "median_r_deg_localized",
    "precision_50cm_5deg",
    *(f"recall_{int(t * 100)}cm_{r:g}deg" for t, r in THRESHOLDS),
)
"""The keys score.py prints / returns, in its order."""
EXTRA_KEYS: tuple[str, ...] = (
    "localized_with_inliers",
    "precision_50cm_5deg_with_inliers",
    "precision_50cm_5deg_propagated",
)
"""Extra keys of :func:`compute_metrics`: frames claimed with own PnP inliers (num_inliers > 0), the precision
over those, and the precision over the claimed frames with 0 inliers (placed through VIO); ``None``
when empty."""


def recall_key(t_m: float, r_deg: float) -> str:
    """score.py's key of a recall threshold, e.g. ``recall_25cm_2deg``."""
    return f"recall_{int(t_m * 100)}cm_{r_deg:g}deg"


@dataclass(frozen=True)
class FrameError:
    """Error of one query frame.

    Attributes:
        query_id: the sequence id (verbatim).
        image: the frame's image name.
        claimed: whether the localizer claimed a pose for it.
        t_err_m: camera-centre distance (m); ``inf`` if not claimed, 1e9 for an unusable claimed pose.
        r_err_deg: rotation angle of R_est R_gtᵀ (deg); ``inf`` if not claimed, 180 for an unusable pose.
        num_inliers: the frame's own PnP inliers (0 if not claimed or propagated).
    """

    query_id: str
    image: str
    claimed: bool
    t_err_m: float
    r_err_deg: float
    num_inliers: int = 0


def _frame_list(sequences: Sequence) -> list[tuple[str, str]]:
    """(query_id, image) of every frame of ``sequences`` (``QuerySequence`` objects or queries-json dicts)."""
    frames = []
    for s in sequences:
        if isinstance(s, Mapping):
            qid, frs = s["id"], s["frames"]
        else:
            qid, frs = s.query_id, s.frames
        for f in frs:
            frames.append((str(qid), str(f["image"] if isinstance(f, Mapping) else f)))
    return frames


def pose_error_like_score(est_cam_from_world: Rigid3, gt_cam_from_world: Rigid3) -> tuple[float, float]:
    """(translation error m, rotation error deg) by score.py's formulas; (1e9, 180) for a non-finite pose."""
    Rp, tp = np.asarray(est_cam_from_world.R), np.asarray(est_cam_from_world.t)
    if not (np.all(np.isfinite(Rp)) and np.all(np.isfinite(tp))):
        return WRONG_CLAIM_T_M, WRONG_CLAIM_R_DEG
    Rg, tg = np.asarray(gt_cam_from_world.R), np.asarray(gt_cam_from_world.t)
    cg, cp = -Rg.T @ tg, -Rp.T @ tp
    te = float(np.linalg.norm(cp - cg))
    re = float(np.degrees(np.arccos(np.clip((np.trace(Rp @ Rg.T) - 1) / 2, -1, 1))))
    return te, re


def frame_errors(
    predictions: Mapping[tuple[str, str], tuple[Rigid3, int]],
    groundtruth: Mapping[str, Rigid3],
    sequences: Sequence,
) -> list[FrameError]:
    """Errors of every query frame, in query order.

    Args:
        predictions: {(query_id, image): (cam_from_world, num_inliers)} of the claimed frames.
        groundtruth: {image: cam_from_world} (``load_groundtruth``).
        sequences: the query sequences that were localized (``Scene.sequences`` or the queries-json list).

    Raises:
        ValueError: a prediction names no query frame (score.py: an error), or a frame has no ground truth.
    """
    frames = _frame_list(sequences)
    known = set(frames)
    unknown = sorted(set(predictions) - known)
    if unknown:
        raise ValueError(f"{len(unknown)} prediction(s) name no query frame, e.g. {unknown[0]}")
    out = []
    for qid, img in frames:
        if img not in groundtruth:
            raise ValueError(f"no ground truth for query frame {img!r} of {qid!r}")
        if (qid, img) not in predictions:
            out.append(FrameError(qid, img, False, float("inf"), float("inf"), 0))
            continue
        pose, n = predictions[(qid, img)]
        te, re = pose_error_like_score(pose, groundtruth[img])
        out.append(FrameError(qid, img, True, te, re, int(n)))
    return out


def metrics_from_errors(errors: Sequence[FrameError], scene: str | None = None) -> dict:
    """score.py's metrics (unrounded) plus :data:`EXTRA_KEYS` from per-frame errors."""
    te = np.array([e.t_err_m for e in errors], dtype=np.float64)
    re = np.array([e.r_err_deg for e in errors], dtype=np.float64)
    loc = np.isfinite(te)
    own = loc & np.array([e.num_inliers > 0 for e in errors], dtype=bool)
    prop = loc & ~own
    pt, pr = PRECISION_THRESHOLD

    def precision(mask: np.ndarray) -> float | None:
        return float(np.mean((te[mask] <= pt) & (re[mask] <= pr))) if mask.any() else None

    n = len(errors)
    m: dict = {
        "scene": scene,
        "frames": n,
        "localized": int(loc.sum()),
        "pct_localized": 100 * float(loc.mean()) if n else 0.0,
        "median_t_cm_localized": 100 * float(np.median(te[loc])) if loc.any() else None,
        "median_r_deg_localized": float(np.median(re[loc])) if loc.any() else None,
        "precision_50cm_5deg": precision(loc),
    }
    for t, r in THRESHOLDS:
        # score.py takes np.mean of an empty array here (NaN) when there are no frames
        m[recall_key(t, r)] = float(np.mean((te <= t) & (re <= r))) if n else float("nan")
    m["localized_with_inliers"] = int(own.sum())
    m["precision_50cm_5deg_with_inliers"] = precision(own)
    m["precision_50cm_5deg_propagated"] = precision(prop)
    return m


def compute_metrics(
    predictions: Mapping[tuple[str, str], tuple[Rigid3, int]],
    groundtruth: Mapping[str, Rigid3],
    sequences: Sequence,
    scene: str | None = None,
) -> dict:
    """score.py's metrics (keys :data:`SCORE_KEYS`, unrounded) plus :data:`EXTRA_KEYS`, from memory.

    Args:
        predictions: {(query_id, image): (cam_from_world, num_inliers)} of the claimed frames.
        groundtruth: {image: cam_from_world}.
        sequences: the localized query sequences (``QuerySequence`` objects or queries-json dicts).
        scene: the scene name reported under ``scene`` (score.py: the queries file's ``scene``).
    """
    return metrics_from_errors(frame_errors(predictions, groundtruth, sequences), scene)


def per_sequence_metrics(
    predictions: Mapping[tuple[str, str], tuple[Rigid3, int]],
    groundtruth: Mapping[str, Rigid3],
    sequences: Sequence,
    scene: str | None = None,
) -> dict[str, dict]:
    """{query_id: metrics of that sequence alone} (same keys as :func:`compute_metrics`), in query order."""
    errors = frame_errors(predictions, groundtruth, sequences)
    by_seq: dict[str, list[FrameError]] = {}
    for e in errors:
        by_seq.setdefault(e.query_id, []).append(e)
    return {qid: metrics_from_errors(errs, scene) for qid, errs in by_seq.items()}


def score_files(pred_path: str | Path, gt_path: str | Path, queries_path: str | Path) -> dict:
    """In-process equivalent of ``score.py PRED GT QUERIES_JSON --json`` (same keys, same rounding).

    Raises ``ValueError`` where score.py exits with an error (malformed or duplicate lines, unknown frames).
    """
    q = json.loads(Path(queries_path).read_text())
    m = compute_metrics(read_results(pred_path), read_pose_file(Path(gt_path)), q["queries"], q.get("scene"))
    return round_like_score(m)


def round_like_score(m: Mapping) -> dict:
    """The score.py keys of ``m``, rounded like score.py (pct 2, cm 2, deg 3, others 3 decimals)."""
    digits = {
        "pct_localized": 2,
        "median_t_cm_localized": 2,
        "median_r_deg_localized": 3,
        "precision_50cm_5deg": 3,
    }
    out = {}
    for k in SCORE_KEYS:
        v = m[k]
        if k.startswith("recall_"):
            v = round(v, 3)
        elif k in digits and v is not None:
            v = round(v, digits[k])
        out[k] = v
    return out


def plot_recall(
    runs: Mapping[str, Sequence[FrameError]],
    path: str | Path,
    max_t_m: float = 2.0,
    max_r_deg: float = 10.0,
    title: str | None = None,
) -> Path:
    """Write ``recall.png``-style curves: recall vs translation threshold and vs rotation threshold.

    Recall at x = share of **all** frames (not localized ones count as failures) whose translation error
    (left) / rotation error (right) is <= x; one curve per run label. The score.py thresholds are marked.

    Args:
        runs: {label: per-frame errors of that run (:func:`frame_errors`)}.
        path: output PNG path (a folder gets ``recall.png`` inside).
        max_t_m: x range of the translation plot (m).
        max_r_deg: x range of the rotation plot (deg).
        title: optional figure title.

    Returns:
        The PNG path written.
    """
    import matplotlib  # lazy: the plotting stack is only needed when a plot is written

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    if path.suffix.lower() != ".png":
        path = path / "recall.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(11, 4.2))
    xt = np.linspace(0.0, max_t_m, 401)
    xr = np.linspace(0.0, max_r_deg, 401)
    for label, errs in runs.items():
        te = np.array([e.t_err_m for e in errs], dtype=np.float64)
        re = np.array([e.r_err_deg for e in errs], dtype=np.float64)
        n = max(len(errs), 1)
        ax_t.plot(xt, [(te <= x).sum() / n for x in xt], label=f"{label} (n={len(errs)})")
        ax_r.plot(xr, [(re <= x).sum() / n for x in xr], label=f"{label} (n={len(errs)})")
    for t, r in THRESHOLDS:
        if t <= max_t_m:
            ax_t.axvline(t, color="grey", ls=":", lw=0.8)
        if r <= max_r_deg:
            ax_r.axvline(r, color="grey", ls=":", lw=0.8)
    ax_t.set_xlabel("translation threshold (m)")
    ax_r.set_xlabel("rotation threshold (deg)")
    for ax in (ax_t, ax_r):
        ax.set_ylabel("recall (share of all query frames)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
