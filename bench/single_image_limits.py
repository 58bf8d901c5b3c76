"""What limits single-image localization on a scene: candidates, structure, correct 2D-3D points, the pose, the gate.

Per query frame (sent alone, the same simulated GPS prior as ``bench/single_image.py``), measured against the
ground truth (read for scoring only, never by the localizer):

- **candidates**: recall of the references that truly see the query (the ``--right`` references whose centres
  are nearest the true centre with optical axes within 70°) among the candidate stage's K;
- **2D-3D**: correspondences the query gets (reference-reference structure of the candidates + tracks through
  the query) and how many are correct (within ``--correct-px`` of their projection under the TRUE pose);
- **pose**: the pipeline's pose with the claim gate opened (every pose it finds; its true error, its stated 68 %
  radius and why the default gate would refuse it), then the default gate's verdict.

    nice -n 10 python bench/single_image_limits.py --scenes kitti02-street --limit 20 [--set single_image.k=5 ...]
        [--out bench/results/single_image_limits.json]

``--set key.sub=value`` overrides the config (numbers parsed as JSON). Prints one line per frame and a summary.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.single_image import _keep, _prior  # noqa: E402
from evaluation.bench.runner import fix_threads  # noqa: E402
from service.geometry import pose_errors  # noqa: E402
from service.localization.camera import project  # noqa: E402
from service.localization.io.scene import load_groundtruth, load_scene  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402
from service.localization.single_image.structure import (  # noqa: E402
    bridged_tracks,
    one_per_query_keypoint,
    structure_tracks,
)


def _override(pairs: list[str]) -> dict:
    out: dict = {}
    for p in pairs:
        key, _, val = p.partition("=")
        try:
            v = json.loads(val)
        except json.JSONDecodeError:
            v = val
        d = out
        parts = key.split(".")
        for k in parts[:-1]:
            d = d.setdefault(k, {})
        d[parts[-1]] = v
    return out


def right_references(gt_world_from_cam, refs, n: int) -> list[int]:
    """The ``n`` references nearest the true centre whose optical axes are within 70° of the query's."""
    axis = gt_world_from_cam.R[:, 2]
    rows = []
    for j, r in enumerate(refs):
        W = r.world_from_cam
        if float(axis @ W.R[:, 2]) < np.cos(np.radians(70)):
            continue
        rows.append((float(np.linalg.norm(W.t - gt_world_from_cam.t)), j))
    return [j for _, j in sorted(rows)[:n]]


def correspondences(loc: Localizer, frame, qf, refs, cands) -> np.ndarray:
    """The single-image path's 2D-3D rows (as ``SingleImageLocalizer.localize`` builds them)."""
    si = loc.single_image
    cfg = si.config
    cands = list(cands)[: cfg.k]
    structs = [si.structure(c, refs) for c in cands]
    rfeats = [si.reference_features(refs[c]) for c in cands]
    matches = [si.backend.match(qf, f) for f in rfeats]
    smatches = [si.backend.match(qf, rfeats[k].subset(structs[k].kp_idx)) if len(structs[k]) >= 2 else None
                for k in range(len(cands))] if cfg.structure_matching else None
    ref_pos = {r.ref_id: i for i, r in enumerate(refs)}
    parts, _ = structure_tracks(cands, structs, rfeats, matches, ref_pos, smatches)
    if cfg.bridge_tracks:
        parts += bridged_tracks(qf, cands, rfeats, matches, refs, cfg)
    if not parts:
        return np.zeros((0, 11))
    tr = np.concatenate(parts)
    tr = tr[tr[:, 8] >= 0]
    return one_per_query_keypoint(tr)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--scenes", default="kitti02-street")
    ap.add_argument("--config", default="default")
    ap.add_argument("--set", action="append", default=[], help="config override key.sub=value")
    ap.add_argument("--limit", type=int, default=20)
    ap.add_argument("--right", type=int, default=3, help="references that count as truly seeing the query")
    ap.add_argument("--correct-px", type=float, default=4.0)
    ap.add_argument("--sigma", type=float, default=5.0)
    ap.add_argument("--prior-radius", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    fix_threads(a.threads)
    over = _override(a.set)
    cfg = load_config(a.config).merged({"features": {"threads": a.threads}, **over})
    loose = cfg.merged({"gates": {"wrong_position_m": 100.0, "wrong_rotation_deg": 179.0}})
    loc = Localizer(cfg)
    loc_loose = Localizer(loose)
    loc_loose.retrieval = loc.retrieval
    loc_loose.single_image.structures = loc.single_image.structures
    report = {"config_overrides": over, "load_avg_before": os.getloadavg(), "scenes": []}
    for name in a.scenes.split(","):
        scene_dir = Path(a.data) / name
        scene = load_scene(scene_dir)
        gt = load_groundtruth(scene_dir)
        refs = scene.reference_views()
        all_ids = [(si, fi) for si, seq in enumerate(scene.sequences) for fi in range(len(seq.frames))]
        keep = {all_ids[i] for i in _keep(len(all_ids), a.limit)}
        t0 = time.perf_counter()
        for c in range(len(refs)):
            loc.single_image.structure(c, refs)
        t_struct = time.perf_counter() - t0
        rows = []
        for si_, seq in enumerate(scene.sequences):
            full = scene.batch(seq)
            for fi, fr in enumerate(full.frames):
                if (si_, fi) not in keep:
                    continue
                T = gt[fr.image_id]
                prior = _prior(T.inverse().t, a.sigma, a.prior_radius, seed=1000 * si_ + fi)
                qf = loc.backend.extract(fr.image)
                rf = loc.retrieval.lazy_features(refs, loc.reference_features)
                cands, _, _ = loc.retrieval.select([qf], refs, rf, prior, k=cfg.single_image.k)
                cands = cands[0]
                right = right_references(T.inverse(), refs, a.right)
                tr = correspondences(loc, fr, qf, refs, cands)
                n_ok = 0
                if len(tr):
                    uv, front = project(fr.camera, T.transform(tr[:, 1:4]))
                    e = np.linalg.norm(uv - qf.keypoints[tr[:, 0].astype(np.int64)], axis=1)
                    n_ok = int((front & (e <= a.correct_px)).sum())
                t1 = time.perf_counter()
                est = loc_loose.single_image.localize(fr, qf, refs, cands, prior)
                dt = time.perf_counter() - t1
                est_g = loc.single_image.localize(fr, qf, refs, cands, prior)
                r = est.result
                g = est.diagnostics.get("gates", {})
                row = {
                    "image": fr.image_id,
                    "candidates": [refs[c].ref_id for c in cands],
                    "right": [refs[c].ref_id for c in right],
                    "right_in_candidates": len(set(right) & set(cands)),
                    "correspondences": int(len(tr)),
                    "correct": n_ok,
                    "status": r.status.value,
                    "claimed_default": est_g.result.status.value == "localized",
                    "default_reason": est_g.result.reason,
                    "s": round(dt, 3),
                    "gates": g,
                }
                if r.cam_from_world is not None:
                    t_err, r_err = pose_errors(r.cam_from_world, T)
                    row.update({"t_err": round(t_err, 4), "r_err": round(r_err, 3),
                                "acc_m": r.accuracy_m, "acc_deg": r.accuracy_deg,
                                "cov_over_scale2": (np.asarray(r.covariance)
                                                    / cfg.single_image.sigma_scale**2).tolist(),
                                "ref_cov": None if r.reference_covariance is None
                                else np.asarray(r.reference_covariance).tolist()})
                rows.append(row)
                print(json.dumps({k: row.get(k) for k in (
                    "image", "right_in_candidates", "correspondences", "correct", "status", "t_err", "r_err",
                    "acc_m", "claimed_default")}), file=sys.stderr)
        n = len(rows)
        posed = [r for r in rows if "t_err" in r]
        good = [r for r in posed if r["t_err"] <= 0.25 and r["r_err"] <= 2]
        wrong = [r for r in posed if r["t_err"] > 0.5 or r["r_err"] > 5]
        claimed = [r for r in rows if r["claimed_default"]]
        cl_good = [r for r in claimed if r.get("t_err", 9) <= 0.25 and r.get("r_err", 99) <= 2]
        cl_wrong = [r for r in claimed if r.get("t_err", 9) > 0.5 or r.get("r_err", 99) > 5]
        summ = {
            "scene": name, "frames": n, "structure_all_s": round(t_struct, 2),
            "right_in_candidates_mean": round(float(np.mean([r["right_in_candidates"] for r in rows])), 2),
            "correspondences_median": float(np.median([r["correspondences"] for r in rows])),
            "correct_median": float(np.median([r["correct"] for r in rows])),
            "ungated_posed": len(posed), "ungated_good": len(good), "ungated_wrong": len(wrong),
            "gated_claims": len(claimed), "gated_good": len(cl_good), "gated_wrong": len(cl_wrong),
            "gated_recall": round(len(cl_good) / max(n, 1), 3),
            "good_t_median": float(np.median([r["t_err"] for r in good])) if good else None,
            "good_acc_median": float(np.median([r["acc_m"] for r in good if r.get("acc_m")])) if good else None,
            "wrong_acc_min": min((r["acc_m"] for r in wrong if r.get("acc_m")), default=None),
            "s_median": float(np.median([r["s"] for r in rows])),
        }
        print(json.dumps(summ))
        report["scenes"].append({"summary": summ, "frames": rows})
    report["load_avg_after"] = os.getloadavg()
    print(f"load average before {report['load_avg_before']}, after {report['load_avg_after']}")
    if a.out:
        Path(a.out).write_text(json.dumps(report, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
