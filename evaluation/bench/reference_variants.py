"""Scoring of one scene × reference variant (issue 18): claims, coverage of the stated accuracy, anchor repeatability.

What ``bench/references.py`` prints and ``tests/test_reference_variants.py`` asserts. Ground truth is read only
after every batch ran (``load_groundtruth``); the localizer sees ``references.V.txt`` + ``reference_sigmas.V.txt``
of the variant (``exact``: the scene's own ``references.txt`` and, if present, ``reference_sigmas.txt``).

Anchor repeatability (``../shared/data/README.md``): for claimed frames a, b of different sequences whose true
camera centres are within 50 m, with ``D = W_est · W_gt⁻¹`` (W = world_from_cam), ``|D_b⁻¹ D_a p − p|`` at ``p``
the midpoint of their true camera centres — how far content placed while localized by a is drawn from where it
was placed when b localizes the device.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from reference_cache.register import EXACT_PRIOR_ORIENTATION_DEG, EXACT_PRIOR_POSITION_M, exact_anchor_ids
from service.geometry import matrix_to_rotvec
from service.localization.io.scene import load_groundtruth, load_scene, read_pose_file
from service.localization.pipeline import Localizer, load_config
from service.localization.uncertainty import UncertaintyConfig, accuracy_radii


def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


ANCHOR_RADIUS_M = 50.0


def anchor_repeatability(frames: list[dict[str, Any]], radius_m: float = ANCHOR_RADIUS_M) -> np.ndarray:
    """``|D_b⁻¹ D_a p − p|`` over pairs of claimed frames of different sequences within ``radius_m`` (true
    centres), ``D = W_est · W_gt⁻¹``, ``p`` the midpoint of their true centres (data README). ``frames``: dicts
    with ``query_id``, ``W_est`` and ``W_gt`` (world_from_cam, Rigid3)."""
    moves = []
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
            moves.append(float(np.linalg.norm((Db.inverse() @ Da).transform(p[None])[0] - p)))
    return np.array(moves)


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


def registered_views(refs: list, constraints: list | None = None, conf: Any = None) -> tuple[list, int]:
    """``refs`` (stated views) registered (``registration.register_references``, with optional batch
    ``constraints``; ``conf``: a ``RegistrationConfig``, default its defaults) and returned as refined views, and
    the number of exact anchors. As the store's registration
    does (``reference_cache.register.register_area``): a reference that states no sigma is an exact anchor the
    solve does not move, and keeps its stated pose."""
    from service.localization import registration  # lazy: gtsam only for a registered run

    exact = exact_anchor_ids(refs)
    prior = registration.PriorModel(EXACT_PRIOR_POSITION_M, EXACT_PRIOR_ORIENTATION_DEG)
    reg = registration.register_references(refs, conf, prior_model=prior, batch_constraints=constraints)
    refined = {r.ref_id: r for r in registration.refined_views(refs, reg)}
    return [r if r.ref_id in exact else refined[r.ref_id] for r in refs], len(exact)


def run_one(
    scene_dir: Path, variant: str, cfg_name: str = "default", overrides: dict | None = None, register: bool = False,
    localizer: Localizer | None = None, limit: int | None = None,
) -> dict[str, Any]:
    """Localize every sequence of one scene × variant and score it (module docstring)."""
    cfg = load_config(cfg_name, overrides)
    scene = load_scene(scene_dir, scene_dir / "queries.json", None if variant == "exact" else variant)
    refs = scene.reference_views()
    out: dict[str, Any] = {"scene": scene_dir.name, "variant": variant, "references": len(refs)}
    if register:
        t0 = time.perf_counter()
        refs, out["exact_anchors"] = registered_views(refs)
        out["seconds_per_registered_reference"] = (time.perf_counter() - t0) / max(len(refs), 1)
    truth = read_pose_file(scene_dir / "references.txt")
    d_pos = [np.linalg.norm(r.world_from_cam.t - truth[r.ref_id].inverse().t) for r in refs]
    d_rot = [_rot_deg(r.world_from_cam.R @ truth[r.ref_id].inverse().R.T) for r in refs]
    out["reference_error_median_m"], out["reference_error_median_deg"] = float(np.median(d_pos)), float(
        np.median(d_rot))
    loc = localizer or Localizer(cfg)
    seconds, results = [], []
    sequences = scene.sequences[:limit] if limit else scene.sequences
    for seq in sequences:
        batch = scene.batch(seq)
        t0 = time.perf_counter()
        results.append(loc.localize(batch, refs))
        seconds.append(time.perf_counter() - t0)
    out.update(score(scene_dir, sequences, results, seconds))
    out["config_hash"] = cfg.config_hash()
    return out


def score(scene_dir: Path, sequences: list, results: list, seconds: list[float]) -> dict[str, Any]:
    """Scores of localized ``sequences`` (their ``results``, in order; ``seconds`` per batch) against the scene's
    ``groundtruth.txt`` (read here, after every batch ran): claims, recall, median errors, coverage, sharpness,
    anchor repeatability, the fusion's diagnostics and per-frame ``records`` (module docstring)."""
    out: dict[str, Any] = {}
    gt = load_groundtruth(scene_dir)
    frames, records = [], []
    n_all = 0
    for seq, res in zip(sequences, results, strict=True):
        common = res.diagnostics.get("batch_common") or {}  # uncertainty.batch_common, batch/common.py
        for i, fr in enumerate(res.frames):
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
                # the error vectors, world axes (est - truth centre; rotation vector of R_est R_gtᵀ): batch-common
                # vs per-frame error (bench/calib_batch.py)
                "status": fr.status.value, "num_inliers": fr.num_inliers,
                "dt_world": (W_est.t - W_gt.t).tolist(), "dr_world": matrix_to_rotvec(W_est.R @ W_gt.R.T).tolist(),
                "cov": None if fr.covariance is None else np.asarray(fr.covariance).tolist(),
                "ref_cov": None if fr.reference_covariance is None else np.asarray(fr.reference_covariance).tolist(),
                "common": {k: {"K": v["K"], "cam": None if v["cam"] is None else v["cam"][i]}
                           for k, v in common.items()},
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
        "batch_reasons": [res.reason for res in results if res.status != "localized"],
        # batch.fusion: batches whose alignment was fused over their references, and the measured independent
        # fraction of one capture's reference errors there
        "fused_batches": sum(1 for res in results if "references" in res.diagnostics.get("fusion", {})
                             and "kept" not in res.diagnostics["fusion"]),
        "fusion": [res.diagnostics.get("fusion") for res in results],
        "joint": {seq.query_id: res.diagnostics.get("joint") for seq, res in zip(sequences, results, strict=True)},
        "frame_status_counts": dict(Counter(f.status.value for res in results for f in res.frames)),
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


