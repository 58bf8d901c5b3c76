"""Accuracy of the localizer per scene x config, and whether its stated accuracy means what it says.

For every config and dev scene, runs ``marloc bench``'s in-process runner (``run_scene``: poses.txt,
frames.jsonl, metrics.json under ``--out-dir/<config>/<scene>``) and scores, against ``groundtruth.txt``:

- recall at (0.10 m, 1°) and (0.25 m, 2°) over all query frames, precision (claimed frames within 0.5 m / 5°),
  % localized, median errors;
- **coverage** of the stated accuracy: the share of claimed frames whose true position error is within
  ``accuracy_position_m`` (and rotation error within ``accuracy_orientation_deg``); the contract says 68 %;
- **sharpness**: median stated radius / 68th percentile of the true error (≤ 2 wanted: not inflated);
- seconds per batch (median, in process, this machine), and per batch the gate's numbers against the true error
  of the batch's frames (``--diag``) to see what the gate sees.

Pooled coverage over all scenes' claimed frames is printed per config. Writes ``--out`` (JSON) and prints a
markdown table.

    python bench/accuracy.py                                   # default config, every dev scene
    python bench/accuracy.py --configs default,sift,xfeat --scenes tum-notexture,kitti02-street --diag
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.bench.runner import fix_threads, frame_records, run_scene  # noqa: E402
from evaluation.metrics import frame_errors, metrics_from_errors  # noqa: E402
from service.localization.io.results import predictions_from_batches  # noqa: E402
from service.localization.io.scene import load_groundtruth  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
DEV_SCENES = [
    "kitti00",
    "kitti02-street",
    "strecha-fountain",
    "strecha-herzjesus",
    "tum-longoffice",
    "tum-notexture",
    "tum-rpy",
]


def coverage_stats(t_err: np.ndarray, r_err: np.ndarray, acc_m: np.ndarray, acc_deg: np.ndarray) -> dict[str, Any]:
    """Coverage and sharpness of stated radii over claimed frames (arrays of equal length, NaN = not stated)."""
    n = len(t_err)
    out: dict[str, Any] = {"claimed": n, "stated": int(np.sum(np.isfinite(acc_m) & np.isfinite(acc_deg)))}
    if n == 0:
        out.update(coverage_position=None, coverage_orientation=None, sharpness_position=None,
                   sharpness_orientation=None, median_stated_m=None, median_stated_deg=None,
                   p68_true_m=None, p68_true_deg=None)
        return out
    out["coverage_position"] = float(np.mean(t_err <= acc_m))
    out["coverage_orientation"] = float(np.mean(r_err <= acc_deg))
    out["median_stated_m"] = float(np.nanmedian(acc_m))
    out["median_stated_deg"] = float(np.nanmedian(acc_deg))
    out["p68_true_m"] = float(np.percentile(t_err, 68))
    out["p68_true_deg"] = float(np.percentile(r_err, 68))
    out["sharpness_position"] = out["median_stated_m"] / max(out["p68_true_m"], 1e-9)
    out["sharpness_orientation"] = out["median_stated_deg"] / max(out["p68_true_deg"], 1e-9)
    return out


def score_run(scene_dir: Path, run: Any, diag: bool) -> dict[str, Any]:
    """Metrics, coverage and (optionally) per-batch gate diagnostics of one ``run_scene`` result."""
    gt = load_groundtruth(scene_dir)
    seqs = run.scene.sequences[: len(run.results)]
    preds = predictions_from_batches(run.results)
    errs = frame_errors(preds, gt, seqs)
    m = metrics_from_errors(errs, scene_dir.name)
    recs = frame_records(seqs, run.results)
    by_key = {(r["query_id"], r["image"]): r for r in recs}
    t, r, am, ad = [], [], [], []
    for e in errs:
        if not e.claimed:
            continue
        rec = by_key[(e.query_id, e.image)]
        t.append(e.t_err_m)
        r.append(e.r_err_deg)
        am.append(np.nan if rec["accuracy_position_m"] is None else rec["accuracy_position_m"])
        ad.append(np.nan if rec["accuracy_orientation_deg"] is None else rec["accuracy_orientation_deg"])
    out = {
        "scene": scene_dir.name,
        "frames": m["frames"],
        "pct_localized": m["pct_localized"],
        "recall_10cm_1deg": m["recall_10cm_1deg"],
        "recall_25cm_2deg": m["recall_25cm_2deg"],
        "precision_50cm_5deg": m["precision_50cm_5deg"],
        "median_t_cm": m["median_t_cm_localized"],
        "median_r_deg": m["median_r_deg_localized"],
        "seconds_per_batch_median": float(np.median(run.seconds)) if run.seconds else None,
        "_t": t, "_r": r, "_am": am, "_ad": ad,
    }
    out.update(coverage_stats(np.array(t), np.array(r), np.array(am, float), np.array(ad, float)))
    if diag:
        batches = []
        err_of = {(e.query_id, e.image): e for e in errs}
        for seq, res in zip(seqs, run.results, strict=True):
            fe = []
            for fr in res.frames:
                e = err_of.get((seq.query_id, fr.image_id))
                fe.append({
                    "image": fr.image_id, "status": fr.status.value, "inliers": fr.num_inliers,
                    "acc_m": fr.accuracy_m, "acc_deg": fr.accuracy_deg,
                    "t_err_m": None if e is None or not e.claimed else round(e.t_err_m, 4),
                    "r_err_deg": None if e is None or not e.claimed else round(e.r_err_deg, 3),
                })
            batches.append({
                "query_id": seq.query_id, "status": res.status, "reason": res.reason,
                "gates": res.diagnostics.get("gates"), "candidates": res.diagnostics.get("candidates"),
                "triangulated": res.diagnostics.get("triangulated"), "joint": res.diagnostics.get("joint"),
                "frames": fe,
            })
        out["batches"] = batches
    return out


def fmt(v: Any, nd: int = 2) -> str:
    return "–" if v is None else f"{v:.{nd}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="default", help="comma-separated named configs or JSON files")
    ap.add_argument("--scenes", default=",".join(DEV_SCENES))
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--queries", default="queries.json", help="queries file name inside each scene")
    ap.add_argument("--limit", type=int, default=None, help="first N sequences per scene")
    ap.add_argument("--set", action="append", default=[], metavar="JSON", help="overrides for every config")
    ap.add_argument("--diag", action="store_true", help="per-batch gate numbers vs true error in the JSON")
    ap.add_argument("--out", type=Path, default=Path("out/bench/accuracy.json"))
    ap.add_argument("--out-dir", type=Path, default=Path("out/bench/accuracy"))
    args = ap.parse_args(argv)
    fix_threads(2)
    overrides: dict = {}
    for s in args.set:
        from service.localization.config import _deep_merge

        overrides = _deep_merge(overrides, json.loads(s))
    report: dict[str, Any] = {"machine_note": "shared 2-core VM; seconds are in process and noisy", "configs": {}}
    rows = []
    for cname in args.configs.split(","):
        cfg = load_config(cname, overrides or None)
        loc = Localizer(cfg)
        per_scene = []
        for scene in args.scenes.split(","):
            sd = args.data / scene
            if not sd.is_dir():
                print(f"skip {scene}: {sd} absent", file=sys.stderr)
                continue
            t0 = time.perf_counter()
            label = Path(cname).stem if cname.endswith(".json") else cname  # a JSON file's name, not its path
            run = run_scene(sd, cfg, args.out_dir / label / scene, sd / args.queries, args.limit, False, loc)
            s = score_run(sd, run, args.diag)
            s["wall_s"] = time.perf_counter() - t0
            per_scene.append(s)
            rows.append((cname, s))
            print(f"{cname:10s} {scene:18s} R10 {fmt(s['recall_10cm_1deg'])} R25 {fmt(s['recall_25cm_2deg'])} "
                  f"P {fmt(s['precision_50cm_5deg'])} cov {fmt(s['coverage_position'])}/"
                  f"{fmt(s['coverage_orientation'])} sharp {fmt(s['sharpness_position'])}/"
                  f"{fmt(s['sharpness_orientation'])} s/b {fmt(s['seconds_per_batch_median'])}", flush=True)
        t = np.concatenate([np.array(s["_t"]) for s in per_scene]) if per_scene else np.zeros(0)
        r = np.concatenate([np.array(s["_r"]) for s in per_scene]) if per_scene else np.zeros(0)
        am = np.concatenate([np.array(s["_am"], float) for s in per_scene]) if per_scene else np.zeros(0)
        ad = np.concatenate([np.array(s["_ad"], float) for s in per_scene]) if per_scene else np.zeros(0)
        pooled = coverage_stats(t, r, am, ad)
        print(f"{cname:10s} pooled coverage {fmt(pooled['coverage_position'])}/{fmt(pooled['coverage_orientation'])}"
              f" over {pooled['claimed']} claimed frames")
        for s in per_scene:
            for k in ("_t", "_r", "_am", "_ad"):
                s.pop(k)
        report["configs"][cname] = {"config_hash": cfg.config_hash(), "scenes": per_scene, "pooled": pooled}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1, default=float))
    print("\n| scene | config | R@(10 cm, 1°) | R@(25 cm, 2°) | precision | % localized | coverage pos / rot "
          "| sharpness pos / rot | s/batch |")
    print("|---|---|---|---|---|---|---|---|---|")
    for cname, s in sorted(rows, key=lambda x: (x[1]["scene"], x[0])):
        print(f"| {s['scene']} | {cname} | {fmt(s['recall_10cm_1deg'])} | {fmt(s['recall_25cm_2deg'])} | "
              f"{fmt(s['precision_50cm_5deg'])} | {s['pct_localized']:.0f} | {fmt(s['coverage_position'])} / "
              f"{fmt(s['coverage_orientation'])} | {fmt(s['sharpness_position'], 1)} / "
              f"{fmt(s['sharpness_orientation'], 1)} | {fmt(s['seconds_per_batch_median'])} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
