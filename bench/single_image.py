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
        [--limit N] [--cold-frames N] [--no-batch]

``--limit N`` keeps N frames per scene (evenly spread over its sequences; the batch method still runs on whole
sequences and is scored on those frames only), ``--cold-frames N`` gives only N frames per scene a cold pass
(0: none). A quick timing pass: ``--scenes kitti00,tum-notexture --limit 20 --cold-frames 5 --no-batch --out
bench/out/si_quick.json``.

Prints a markdown table (with the load average before and after) and, per scene, the coverage of the stated 68 %
accuracy on the claimed frames; writes JSON (per scene: metrics of both
methods, seconds per frame cold / warm, per-stage medians, failure reasons).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.bench.runner import fix_threads  # noqa: E402
from evaluation.metrics import compute_metrics, round_like_score  # noqa: E402
from service.geometry import pose_errors  # noqa: E402
from service.localization.io.results import predictions_from_batches  # noqa: E402
from service.localization.io.scene import load_groundtruth, load_scene  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402
from service.localization.types import BatchResult, PositionPrior, QueryBatch  # noqa: E402

DEV_SCENES = [
    "kitti00", "strecha-fountain", "strecha-herzjesus", "tum-longoffice", "tum-rpy", "tum-notexture",
    "kitti02-street",
]


def _prior(gt_world_from_cam_t: np.ndarray, sigma_m: float, radius_m: float, seed: int) -> PositionPrior:
    rng = np.random.default_rng(seed)
    return PositionPrior(gt_world_from_cam_t + rng.normal(0.0, sigma_m, 3), radius_m)


def frames_alone(loc: Localizer, scene, gt: dict, keep) -> Iterator[tuple]:
    """Each query frame of ``scene`` whose image id ``keep`` accepts, prepared as a lone request (the simulated
    GPS prior, 5 m σ, radius 10 m, seeded per frame as in :func:`run_scene`): yields (frame, true
    ``cam_from_world``, query features, candidate indices, prior)."""
    refs = scene.reference_views()
    for si, seq in enumerate(scene.sequences):
        for fi, fr in enumerate(scene.batch(seq).frames):
            if not keep(fr.image_id):
                continue
            T = gt[fr.image_id]
            prior = _prior(T.inverse().t, 5.0, 10.0, seed=1000 * si + fi)
            qf = loc.backend.extract(fr.image)
            rf = loc.retrieval.lazy_features(refs, loc.reference_features)
            cands, _, _ = loc.retrieval.select([qf], refs, rf, prior, k=loc.config.single_image.k)
            yield fr, T, qf, cands[0], prior


def _keep(n: int, limit: int) -> set[int]:
    """Indices of ``limit`` of ``n`` items spread evenly (all when ``limit`` <= 0 or >= n)."""
    if limit <= 0 or limit >= n:
        return set(range(n))
    return {int(i) for i in np.linspace(0, n - 1, limit).round()}


def run_scene(
    scene_dir: Path, loc: Localizer, loc_cold: Localizer, sigma_m: float, radius_m: float, batch: bool,
    limit: int = 0, cold_frames: int = -1,
) -> dict:
    """Both methods on one scene; returns the scene's JSON block.

    ``loc`` answers every kept frame with every reference's structure in memory (computed once per scene first:
    the warm pass); ``loc_cold`` (same config) answers ``cold_frames`` of them (-1: all) with its structure cache
    cleared before each (the cold pass; the reference features stay loaded, as in a service).
    """
    scene = load_scene(scene_dir)
    gt = load_groundtruth(scene_dir)
    assert gt is not None, f"{scene_dir} has no ground truth"
    refs = scene.reference_views()
    all_ids = [(si, fi) for si, seq in enumerate(scene.sequences) for fi in range(len(seq.frames))]
    kept = sorted(_keep(len(all_ids), limit))
    keep = {all_ids[i] for i in kept}
    cold_set = {all_ids[kept[i]] for i in _keep(len(kept), cold_frames)} if cold_frames != 0 else set()
    t0 = time.perf_counter()
    for c in range(len(refs)):
        loc.single_image.structure(c, refs)
    structure_all_s = time.perf_counter() - t0
    kept_names: set[str] = set()
    singles: list[BatchResult] = []
    cold_s: list[float] = []
    warm_s: list[float] = []
    stages: dict[str, list[float]] = {}
    reasons: Counter = Counter()
    for si, seq in enumerate(scene.sequences):
        full = scene.batch(seq)
        for fi, fr in enumerate(full.frames):
            if (si, fi) not in keep:
                continue
            kept_names.add(fr.image_id)
            prior = _prior(gt[fr.image_id].inverse().t, sigma_m, radius_m, seed=1000 * si + fi)
            one = QueryBatch(frames=[fr], prior=prior, query_id=seq.query_id)
            t0 = time.perf_counter()
            res = loc.localize(one, refs)
            warm_s.append(time.perf_counter() - t0)
            if (si, fi) in cold_set:
                loc_cold.single_image.clear_cache()
                t0 = time.perf_counter()
                res_c = loc_cold.localize(one, refs)
                cold_s.append(time.perf_counter() - t0)
                assert res_c.frames[0].status == res.frames[0].status
                stages.setdefault("structure_cold", []).append(res_c.timings.get("structure", 0.0))
            for k, v in res.timings.items():
                stages.setdefault(k, []).append(v)
            reasons[res.frames[0].status.value] += 1
            singles.append(res)
    seqs = [replace(q, frames=[f for f in q.frames if f["image"] in kept_names]) for q in scene.sequences]
    seqs = [q for q in seqs if q.frames]
    gt_kept = {k: v for k, v in gt.items() if k in kept_names}
    single_m = round_like_score(compute_metrics(predictions_from_batches(singles), gt_kept, seqs, scene.name))
    coverage = stated_coverage(singles, gt)
    out: dict = {
        "scene": scene.name,
        "frames": len(warm_s),
        "references": len(refs),
        "single": single_m,
        "single_status_counts": dict(reasons),
        "single_coverage_68": coverage,
        "single_s_per_frame_cold_median": float(np.median(cold_s)) if cold_s else None,
        "single_cold_frames": len(cold_s),
        "structure_all_references_s": structure_all_s,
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
        batch_preds = {k: v for k, v in predictions_from_batches(results).items() if k[1] in kept_names}
        out["batch"] = round_like_score(compute_metrics(batch_preds, gt_kept, seqs, scene.name))
        # Would single-image help a batch? Frames the batch method leaves unclaimed, answered by single image.
        single_preds = predictions_from_batches(singles)
        extra = {k: v for k, v in single_preds.items() if k not in batch_preds}
        out["batch_plus_single_for_unclaimed"] = round_like_score(
            compute_metrics({**batch_preds, **extra}, gt_kept, seqs, scene.name)
        )
        out["single_fills_unclaimed_frames"] = len(extra)
        unclaimed = [k for k in out_keys(seqs) if k not in batch_preds]
        out["batch_unclaimed_frames"] = len(unclaimed)
        out["batch_s_per_frame_median"] = float(np.median([s / len(q.frames) for s, q in
                                                          zip(secs, scene.sequences, strict=True)]))
    return out


def stated_coverage(results: list[BatchResult], gt: dict) -> dict:
    """Of the claimed frames, the fraction whose true position / rotation error is within the stated 68 %
    accuracy (``accuracy_m`` / ``accuracy_deg``; ~0.6-0.8 when the stated radii are calibrated), with the
    per-claim errors and radii (m, deg) for inspection."""
    rows = []
    for r in results:
        f = r.frames[0]
        if f.cam_from_world is None or f.accuracy_m is None or f.accuracy_deg is None:
            continue
        t_err, r_err = pose_errors(f.cam_from_world, gt[f.image_id])
        rows.append((t_err, float(f.accuracy_m), r_err, float(f.accuracy_deg)))
    if not rows:
        return {"claims": 0, "position": None, "rotation": None, "claimed": []}
    a = np.asarray(rows)
    return {
        "claims": len(rows),
        "position": round(float(np.mean(a[:, 0] <= a[:, 1])), 3),
        "rotation": round(float(np.mean(a[:, 2] <= a[:, 3])), 3),
        "claimed": [[round(float(x), 4) for x in row] for row in rows],
    }


def out_keys(seqs: list) -> list[tuple[str, str]]:
    """(query_id, image) of every frame of ``seqs``."""
    return [(q.query_id, f["image"]) for q in seqs for f in q.frames]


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
    ap.add_argument("--limit", type=int, default=0, help="frames per scene, evenly spread (0 = all)")
    ap.add_argument("--cold-frames", type=int, default=-1,
                    help="frames per scene that also get a cold pass (structure cache cleared), evenly spread "
                    "(-1 = all, 0 = none)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="bench/results/single_image.json")
    a = ap.parse_args(argv)
    fix_threads(a.threads)
    cfg = load_config(a.config).merged({"features": {"threads": a.threads}})
    loc = Localizer(cfg)
    loc_cold = Localizer(cfg)
    loc_cold.retrieval = loc.retrieval  # one retrieval index (the cold pass is about the structure)
    load_before = os.getloadavg()
    rows = []
    for name in a.scenes.split(","):
        d = Path(a.data) / name
        if not d.exists():
            print(f"skip {name}: {d} absent", file=sys.stderr)
            continue
        r = run_scene(d, loc, loc_cold, a.sigma, a.prior_radius, not a.no_batch, a.limit, a.cold_frames)
        rows.append(r)
        cov = r["single_coverage_68"]
        print(json.dumps({k: r[k] for k in ("scene", "single", "single_s_per_frame_warm_median")}), file=sys.stderr)
        print(f"{name}: {cov['claims']} claims, stated 68 % radius holds position {cov['position']} / rotation "
              f"{cov['rotation']} of them", file=sys.stderr)
    report = {
        "config_name": cfg.name,
        "config_hash": cfg.config_hash(),
        "single_image_config": cfg.single_image.to_dict(),
        "prior": {"sigma_m_per_axis": a.sigma, "radius_m": a.prior_radius},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_avg_before": load_before,
                    "load_avg": os.getloadavg()},
        "limit": a.limit,
        "scenes": rows,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(report, indent=2))
    la0, la1 = load_before, report["machine"]["load_avg"]
    print(f"load average (1/5/15 min) before {la0[0]:.1f}/{la0[1]:.1f}/{la0[2]:.1f}, "
          f"after {la1[0]:.1f}/{la1[1]:.1f}/{la1[2]:.1f}; {a.threads} threads; config {cfg.name} {cfg.config_hash()}")
    print("| scene | frames | single image: R@(0.25 m, 2°) / precision / median t / median r / % localized | "
          "s/frame cold / warm (p90 warm) | features / matching s (warm medians) | batch method, same frames "
          "(s/frame) | batch + single image for its unclaimed frames |")
    print("|---|---:|---|---|---|---|---|")
    for r in rows:
        b = _cell(r["batch"]) + f" ({r['batch_s_per_frame_median']:.2f})" if "batch" in r else "—"
        c = (_cell(r["batch_plus_single_for_unclaimed"])
             + f" (+{r['single_fills_unclaimed_frames']} of {r['batch_unclaimed_frames']} unclaimed)"
             if "batch" in r else "—")
        cold = r["single_s_per_frame_cold_median"]
        st = r["single_stage_median_s"]
        print(f"| {r['scene']} | {r['frames']} | {_cell(r['single'])} | "
              f"{'—' if cold is None else format(cold, '.2f')} / {r['single_s_per_frame_warm_median']:.2f} "
              f"({r['single_s_per_frame_warm_p90']:.2f}) | {st.get('features', 0):.2f} / {st.get('matching', 0):.2f} "
              f"| {b} | {c} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
