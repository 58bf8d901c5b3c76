"""Honesty and repeatability per scene × reference variant (issue 18): are the answers' stated accuracies true when
the references' poses are measurements, and does content placed in one localization stay put in the next?

For every scene and reference variant (``exact`` = the scene's own ``references.txt`` with its
``reference_sigmas.txt`` if any; otherwise ``references.V.txt`` + ``reference_sigmas.V.txt``) the default config
localizes every query sequence in process (the runner's ``Localizer``, not the API) and this scores, against
``groundtruth.txt`` (read only here, after all batches ran):

- recall at (0.25 m, 2°) and (1 m, 5°) over all query frames, claimed frames, median position / rotation error;
- **coverage** of the stated 68 % radius (position and rotation), **sharpness** (median stated radius / 68th
  percentile of the true error), and the share of claims whose error exceeds **3×** its stated radius (position
  or rotation);
- **anchor repeatability** (``../shared/data/README.md``): for claimed frames a, b of different sequences whose
  cameras are within 50 m, with ``D = W_est · W_gt⁻¹`` (W = world_from_cam), ``|D_b⁻¹ D_a p − p|`` at ``p`` the
  midpoint of their (true) camera centres; median and 90th percentile over pairs;
- seconds per batch (median, in process, this machine).

``--register`` runs reference registration first (``service.localization.registration``, when that module
exists: ``register_references(references, config) -> references``) and scores the refined references' error
against ``references.txt`` (position / rotation median).

``--fit`` refits the calibration of the estimate's covariance (``uncertainty.position_scale`` /
``rotation_scale``) on the written records (per claimed frame: the estimate's covariance, the references' term,
the true error): the smallest factors that bring every exact-reference scene's coverage to ≥ ``--fit-target``
(pooled ≥ 0.68), printed with each scene's coverage at them. Writes ``--out`` (JSON) and prints a markdown table.

    python bench/references.py                                      # every scene x variant, default config
    python bench/references.py --runs kitti00:noisy-sfm,tum-longoffice:exact
    python bench/references.py --fit bench/results/references.json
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

from service.localization.bench.runner import fix_threads  # noqa: E402
from service.localization.io.scene import load_groundtruth, load_scene, read_pose_file  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402
from service.localization.uncertainty import UncertaintyConfig, accuracy_radii  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
RUNS = [
    ("tum-notexture", "exact"), ("tum-rpy", "exact"), ("strecha-fountain", "exact"),
    ("tum-longoffice", "exact"), ("tum-longoffice", "noisy-ar"),
    ("strecha-herzjesus", "exact"), ("strecha-herzjesus", "noisy-sfm"),
    ("kitti00", "exact"), ("kitti00", "noisy-sfm"), ("kitti00", "noisy-gps"),
    ("kitti02-street", "exact"), ("kitti02-street", "noisy-sfm"), ("kitti02-street", "noisy-gps"),
]
ANCHOR_RADIUS_M = 50.0


def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def anchor_repeatability(frames: list[dict[str, Any]], radius_m: float = ANCHOR_RADIUS_M) -> np.ndarray:
    """``|D_b⁻¹ D_a p − p|`` over pairs of claimed frames of different sequences within ``radius_m`` (true
    centres), ``D = W_est · W_gt⁻¹``, ``p`` the midpoint of their true centres (data README). ``frames``: dicts
    with ``query_id``, ``W_est`` and ``W_gt`` (world_from_cam, Rigid3)."""
    out = []
    for i, a in enumerate(frames):
        Da = a["W_est"] @ a["W_gt"].inverse()
        ca = a["W_gt"].t
        for b in frames[i + 1:]:
            if b["query_id"] == a["query_id"]:
                continue
            cb = b["W_gt"].t
            if np.linalg.norm(ca - cb) > radius_m:
                continue
            Db = b["W_est"] @ b["W_gt"].inverse()
            p = 0.5 * (ca + cb)
            out.append(float(np.linalg.norm((Db.inverse() @ Da).transform(p[None])[0] - p)))
    return np.array(out)


def _stats(x: np.ndarray) -> tuple[float | None, float | None]:
    return (float(np.median(x)), float(np.percentile(x, 90))) if len(x) else (None, None)


def coverage(t: np.ndarray, r: np.ndarray, am: np.ndarray, ad: np.ndarray) -> dict[str, Any]:
    """Coverage, sharpness and the share beyond 3× of stated radii over claimed frames (equal-length arrays)."""
    if not len(t):
        return {"coverage_position": None, "coverage_rotation": None, "sharpness_position": None,
                "sharpness_rotation": None, "beyond_3x": None}
    return {
        "coverage_position": float(np.mean(t <= am)), "coverage_rotation": float(np.mean(r <= ad)),
        "sharpness_position": float(np.median(am) / max(np.percentile(t, 68), 1e-9)),
        "sharpness_rotation": float(np.median(ad) / max(np.percentile(r, 68), 1e-9)),
        "beyond_3x": float(np.mean((t > 3 * am) | (r > 3 * ad))),
        "median_stated_m": float(np.median(am)), "median_stated_deg": float(np.median(ad)),
    }


def run_one(scene_dir: Path, variant: str, cfg_name: str, overrides: dict | None, register: bool) -> dict[str, Any]:
    """Localize every sequence of one scene × variant and score it (module docstring)."""
    cfg = load_config(cfg_name, overrides)
    scene = load_scene(scene_dir, scene_dir / "queries.json", None if variant == "exact" else variant)
    refs = scene.reference_views()
    out: dict[str, Any] = {"scene": scene_dir.name, "variant": variant, "references": len(refs)}
    if register:
        from service.localization import registration  # type: ignore[attr-defined]

        t0 = time.perf_counter()
        refs = registration.register_references(refs, cfg)
        out["seconds_per_registered_reference"] = (time.perf_counter() - t0) / max(len(refs), 1)
    truth = read_pose_file(scene_dir / "references.txt")
    d_pos = [np.linalg.norm(r.world_from_cam.t - truth[r.ref_id].inverse().t) for r in refs]
    d_rot = [_rot_deg(r.world_from_cam.R @ truth[r.ref_id].inverse().R.T) for r in refs]
    out["reference_error_median_m"], out["reference_error_median_deg"] = float(np.median(d_pos)), float(
        np.median(d_rot))
    loc = Localizer(cfg)
    seconds, results = [], []
    for seq in scene.sequences:
        batch = scene.batch(seq)
        t0 = time.perf_counter()
        results.append(loc.localize(batch, refs))
        seconds.append(time.perf_counter() - t0)
    gt = load_groundtruth(scene_dir)
    frames, records = [], []
    n_all = 0
    for seq, res in zip(scene.sequences, results, strict=True):
        for fr in res.frames:
            n_all += 1
            if not fr.status.is_claim or fr.cam_from_world is None:
                continue
            W_est, W_gt = fr.cam_from_world.inverse(), gt[fr.image_id].inverse()
            t_err = float(np.linalg.norm(W_est.t - W_gt.t))
            r_err = _rot_deg(W_est.R @ W_gt.R.T)
            frames.append({"query_id": seq.query_id, "W_est": W_est, "W_gt": W_gt})
            records.append({
                "query_id": seq.query_id, "image": fr.image_id, "t_err_m": t_err, "r_err_deg": r_err,
                "acc_m": fr.accuracy_m, "acc_deg": fr.accuracy_deg,
                "cov": None if fr.covariance is None else np.asarray(fr.covariance).tolist(),
                "ref_cov": None if fr.reference_covariance is None else np.asarray(fr.reference_covariance).tolist(),
            })
    t = np.array([r["t_err_m"] for r in records])
    r = np.array([r["r_err_deg"] for r in records])
    am = np.array([np.nan if x["acc_m"] is None else x["acc_m"] for x in records], float)
    ad = np.array([np.nan if x["acc_deg"] is None else x["acc_deg"] for x in records], float)
    anchor = anchor_repeatability(frames)
    med, p90 = _stats(anchor)
    out.update({
        "frames": n_all, "claimed": len(records),
        "recall_25cm_2deg": float(np.sum((t <= 0.25) & (r <= 2.0)) / max(n_all, 1)),
        "recall_1m_5deg": float(np.sum((t <= 1.0) & (r <= 5.0)) / max(n_all, 1)),
        "median_t_m": float(np.median(t)) if len(t) else None,
        "median_r_deg": float(np.median(r)) if len(r) else None,
        "anchor_median_m": med, "anchor_p90_m": p90, "anchor_pairs": len(anchor),
        "seconds_per_batch_median": float(np.median(seconds)) if seconds else None,
        "config_hash": cfg.config_hash(),
        "records": records,
    })
    out.update(coverage(t, r, am, ad))
    return out


def refit(runs: list[dict[str, Any]], target: float) -> dict[str, Any]:
    """Smallest (position_scale, rotation_scale) on a grid for which every exact-reference run with claims has
    coverage ≥ ``target`` and the pooled coverage ≥ 0.68, each quantity on its own (the references' term fixed)."""
    grid = np.round(np.arange(0.8, 4.01, 0.05), 2)
    exact = [r for r in runs if r["variant"] == "exact" and r["claimed"]]
    result: dict[str, Any] = {"target": target}
    for q, key, err in (("position", "position_scale", "t_err_m"), ("rotation", "rotation_scale", "r_err_deg")):
        best = None
        table = {}
        for s in grid:
            unc = UncertaintyConfig(position_scale=float(s), rotation_scale=float(s))
            cov_scene, all_in = {}, []
            for run in exact:
                inside = []
                for rec in run["records"]:
                    if rec["cov"] is None:
                        continue
                    pos, rot = accuracy_radii(np.array(rec["cov"]), unc, ref_cov6=None if rec["ref_cov"] is None
                                              else np.array(rec["ref_cov"]))
                    rad = pos if q == "position" else rot
                    inside.append(rec[err] <= rad)
                cov_scene[run["scene"]] = float(np.mean(inside)) if inside else None
                all_in += inside
            table[float(s)] = {"pooled": float(np.mean(all_in)), **cov_scene}
            ok = all(v is None or v >= target for v in cov_scene.values()) and np.mean(all_in) >= 0.68
            if ok and best is None:
                best = float(s)
        result[key] = best
        result[f"{q}_table"] = table
    return result


def fmt(v: Any, nd: int = 2) -> str:
    return "–" if v is None else f"{v:.{nd}f}"


def print_table(runs: list[dict[str, Any]]) -> None:
    print("\n| scene / variant | claimed | R@(0.25 m, 2°) | R@(1 m, 5°) | median error | coverage pos / rot | "
          "sharpness pos / rot | > 3× stated | anchor median (p90) | s/batch |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s in runs:
        med = "–" if s["median_t_m"] is None else f"{s['median_t_m']:.3f} m / {s['median_r_deg']:.2f}°"
        anc = "–" if s["anchor_median_m"] is None else f"{s['anchor_median_m']:.3f} m ({s['anchor_p90_m']:.3f})"
        print(f"| {s['scene']} / {s['variant']} | {s['claimed']}/{s['frames']} | {fmt(s['recall_25cm_2deg'])} | "
              f"{fmt(s['recall_1m_5deg'])} | {med} | {fmt(s['coverage_position'])} / {fmt(s['coverage_rotation'])} | "
              f"{fmt(s['sharpness_position'])} / {fmt(s['sharpness_rotation'])} | {fmt(s['beyond_3x'], 3)} | "
              f"{anc} | {fmt(s['seconds_per_batch_median'])} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default=",".join(f"{s}:{v}" for s, v in RUNS), help="scene:variant,...")
    ap.add_argument("--config", default="default")
    ap.add_argument("--set", action="append", default=[], metavar="JSON", help="config overrides")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--register", action="store_true", help="register the references first (h18reg's module)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "references.json")
    ap.add_argument("--fit", type=Path, default=None, help="refit the calibration on this written JSON and exit")
    ap.add_argument("--fit-target", type=float, default=0.6)
    ap.add_argument("--records", action="store_true", help="keep the per-frame records (for --fit) in --out")
    args = ap.parse_args(argv)
    if args.fit is not None:
        runs = json.loads(args.fit.read_text())["runs"]
        res = refit(runs, args.fit_target)
        print(json.dumps({k: v for k, v in res.items() if not k.endswith("_table")}))
        for q in ("position", "rotation"):
            key = f"{q}_scale"
            if res[key] is not None:
                print(q, res[key], res[f"{q}_table"][res[key]])
        return 0
    fix_threads(2)
    overrides: dict = {}
    for s in args.set:
        from service.localization.config import _deep_merge

        overrides = _deep_merge(overrides, json.loads(s))
    runs = []
    for item in args.runs.split(","):
        scene, variant = item.split(":")
        sd = args.data / scene
        if not sd.is_dir():
            print(f"skip {scene}: {sd} absent", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        s = run_one(sd, variant, args.config, overrides or None, args.register)
        s["wall_s"] = time.perf_counter() - t0
        runs.append(s)
        print(f"{scene:18s} {variant:9s} claimed {s['claimed']}/{s['frames']} R25 {fmt(s['recall_25cm_2deg'])} "
              f"cov {fmt(s['coverage_position'])}/{fmt(s['coverage_rotation'])} sharp "
              f"{fmt(s['sharpness_position'])}/{fmt(s['sharpness_rotation'])} >3x {fmt(s['beyond_3x'], 3)} "
              f"anchor {fmt(s['anchor_median_m'], 3)} s/b {fmt(s['seconds_per_batch_median'])}", flush=True)
    if not args.records:
        for s in runs:
            s.pop("records")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"config": args.config, "overrides": overrides, "register": args.register,
                                    "machine_note": "shared 2-core VM; seconds in process, noisy", "runs": runs},
                                   indent=1, default=float))
    print_table(runs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
