"""Single-image localization on the dev scenes: every query frame sent alone, next to the batch method.

For each scene, each query frame of ``queries.json`` is localized as a one-frame batch (no VIO, no neighbours)
with a simulated phone-grade GPS prior: the ground-truth camera centre + N(0, σ²) per axis (σ = 5 m by
default, seeded per frame), radius ``--prior-radius`` (10 m = 2σ). Two passes per frame:

- **cold**: the structure cache is cleared first, so the reference-reference triangulation is paid on demand;
- **warm**: the structure is in memory (what a service pays once an area's structure is computed, the same
  cost as structure stored at ingest, minus reading it).

Poses are identical in both passes (deterministic); the batch method (the same config, whole sequences of
``queries.json``, noisy VIO) is scored on the same frames, and so is "batch + single image for the frames the
batch method leaves unclaimed" (does a single-image fallback inside ``/v1`` batches help?). Ground truth is read
for scoring only.

    nice -n 10 python bench/single_image.py [--out bench/results/single_image.json] [--scenes kitti00,...]

Prints a markdown table and writes JSON (per scene: metrics of both methods, seconds per frame cold / warm,
per-stage medians, failure reasons).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.localization.bench.runner import fix_threads  # noqa: E402
from service.localization.io.results import predictions_from_batches  # noqa: E402
from service.localization.io.scene import load_groundtruth, load_scene  # noqa: E402
from service.localization.metrics import compute_metrics, round_like_score  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402
from service.localization.types import BatchResult, PositionPrior, QueryBatch  # noqa: E402

DEV_SCENES = [
    "kitti00", "strecha-fountain", "strecha-herzjesus", "tum-longoffice", "tum-rpy", "tum-notexture",
    "kitti02-street",
]


def _prior(gt_world_from_cam_t: np.ndarray, sigma_m: float, radius_m: float, seed: int) -> PositionPrior:
    rng = np.random.default_rng(seed)
    return PositionPrior(gt_world_from_cam_t + rng.normal(0.0, sigma_m, 3), radius_m)


def run_scene(scene_dir: Path, loc: Localizer, sigma_m: float, radius_m: float, batch: bool) -> dict:
    """Both methods on one scene; returns the scene's JSON block."""
    scene = load_scene(scene_dir)
    gt = load_groundtruth(scene_dir)
    assert gt is not None, f"{scene_dir} has no ground truth"
    refs = scene.reference_views()
    singles: list[BatchResult] = []
    cold_s: list[float] = []
    warm_s: list[float] = []
    stages: dict[str, list[float]] = {}
    reasons: Counter = Counter()
    for si, seq in enumerate(scene.sequences):
        full = scene.batch(seq)
        for fi, fr in enumerate(full.frames):
            prior = _prior(gt[fr.image_id].inverse().t, sigma_m, radius_m, seed=1000 * si + fi)
            one = QueryBatch(frames=[fr], prior=prior, query_id=seq.query_id)
            loc.single_image.clear_cache()
            t0 = time.perf_counter()
            res = loc.localize(one, refs)
            cold_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            res_w = loc.localize(one, refs)
            warm_s.append(time.perf_counter() - t0)
            assert res_w.frames[0].status == res.frames[0].status
            for k, v in res_w.timings.items():
                stages.setdefault(k, []).append(v)
            stages.setdefault("structure_cold", []).append(res.timings.get("structure", 0.0))
            reasons[res.frames[0].status.value] += 1
            singles.append(res)
    single_m = round_like_score(compute_metrics(predictions_from_batches(singles), gt, scene.sequences, scene.name))
    out: dict = {
        "scene": scene.name,
        "frames": len(cold_s),
        "references": len(refs),
        "single": single_m,
        "single_status_counts": dict(reasons),
        "single_s_per_frame_cold_median": float(np.median(cold_s)),
        "single_s_per_frame_warm_median": float(np.median(warm_s)),
        "single_s_per_frame_warm_p90": float(np.percentile(warm_s, 90)),
        "single_stage_median_s": {k: round(float(np.median(v)), 4) for k, v in sorted(stages.items())},
    }
    if batch:
        results, secs = [], []
        for seq in scene.sequences:
            b = scene.batch(seq)
            t0 = time.perf_counter()
            results.append(loc.localize(b, refs))
            secs.append(time.perf_counter() - t0)
        batch_preds = predictions_from_batches(results)
        out["batch"] = round_like_score(compute_metrics(batch_preds, gt, scene.sequences, scene.name))
        # Would single-image help a batch? Frames the batch method leaves unclaimed, answered by single image.
        single_preds = predictions_from_batches(singles)
        extra = {k: v for k, v in single_preds.items() if k not in batch_preds}
        out["batch_plus_single_for_unclaimed"] = round_like_score(
            compute_metrics({**batch_preds, **extra}, gt, scene.sequences, scene.name)
        )
        out["single_fills_unclaimed_frames"] = len(extra)
        out["batch_s_per_frame_median"] = float(np.median([s / len(q.frames) for s, q in
                                                          zip(secs, scene.sequences, strict=True)]))
    return out


def _cell(m: dict) -> str:
    def f(v, fmt):
        return "—" if v is None else format(v, fmt)
    return (f"{m['recall_25cm_2deg']:.2f} / {f(m['precision_50cm_5deg'], '.2f')} / "
            f"{f(m['median_t_cm_localized'], '.1f')} cm / {f(m['median_r_deg_localized'], '.2f')}° / "
            f"{m['pct_localized']:.0f} %")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--scenes", default=",".join(DEV_SCENES))
    ap.add_argument("--config", default="default")
    ap.add_argument("--sigma", type=float, default=5.0, help="GPS prior noise per axis (m)")
    ap.add_argument("--prior-radius", type=float, default=10.0, help="prior radius given to the localizer (m)")
    ap.add_argument("--no-batch", action="store_true", help="skip the batch method")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="bench/results/single_image.json")
    a = ap.parse_args(argv)
    fix_threads(a.threads)
    cfg = load_config(a.config).merged({"features": {"threads": a.threads}})
    loc = Localizer(cfg)
    rows = []
    for name in a.scenes.split(","):
        d = Path(a.data) / name
        if not d.exists():
            print(f"skip {name}: {d} absent", file=sys.stderr)
            continue
        r = run_scene(d, loc, a.sigma, a.prior_radius, not a.no_batch)
        rows.append(r)
        print(json.dumps({k: r[k] for k in ("scene", "single", "single_s_per_frame_warm_median")}), file=sys.stderr)
    report = {
        "config_name": cfg.name,
        "config_hash": cfg.config_hash(),
        "single_image_config": cfg.single_image.to_dict(),
        "prior": {"sigma_m_per_axis": a.sigma, "radius_m": a.prior_radius},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_avg": os.getloadavg()},
        "scenes": rows,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(report, indent=2))
    print("| scene | frames | single image: R@(0.25 m, 2°) / precision / median t / median r / % localized | "
          "s/frame cold / warm | batch method, same frames | batch + single image for its unclaimed frames |")
    print("|---|---:|---|---|---|---|")
    for r in rows:
        b = _cell(r["batch"]) + f" ({r['batch_s_per_frame_median']:.2f} s/frame)" if "batch" in r else "—"
        c = (_cell(r["batch_plus_single_for_unclaimed"]) + f" (+{r['single_fills_unclaimed_frames']})"
             if "batch" in r else "—")
        print(f"| {r['scene']} | {r['frames']} | {_cell(r['single'])} | "
              f"{r['single_s_per_frame_cold_median']:.2f} / {r['single_s_per_frame_warm_median']:.2f} | {b} | {c} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
