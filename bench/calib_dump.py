"""Per claimed frame: the raw covariances behind the stated accuracy, and the true error (for fitting the model).

Runs the default config (or ``--config``, a named config or JSON file) on every dev scene with the bundle
adjustment and the batch gate observed (not changed: the answer is the pipeline's own) and writes one record per
claimed frame to ``--out`` (JSON):

- ``cov``: the (6, 6) covariance the pipeline states from [rotation (rad), translation (m)], camera frame;
- ``cov_raw``: the same bundle adjustment's covariance with the a-posteriori pixel sigma unfloored,
  ``sigma_raw_px`` / ``sigma_used_px`` / ``floor_px`` (original pixels), ``processing_scale``;
- ``cov_align``: the batch alignment's (generalized PnP) covariance evaluated at this frame;
- geometry: own reference inliers, points, median point depth, distance to the nearest used reference;
- ``t_err_m``, ``r_err_deg`` (score.py's) and the error vectors in the camera frame (``dt_cam``, ``dr_cam``).

    python bench/calib_dump.py --out bench/out/calib_dump.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import service.localization.batch.joint as bj  # noqa: E402
import service.localization.gates.batch as gb  # noqa: E402
import service.localization.pipeline as pl  # noqa: E402
from evaluation.bench.runner import fix_threads, load_any_scene  # noqa: E402
from evaluation.metrics import pose_error_like_score  # noqa: E402
from service.geometry import matrix_to_rotvec  # noqa: E402
from service.localization.io.scene import load_groundtruth  # noqa: E402
from service.localization.pnp import reference_pose_covariance  # noqa: E402
from service.localization.refinement import cam_covariance_from_device  # noqa: E402
from service.localization.uncertainty import radius  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
SCENES = ["kitti00", "kitti02-street", "strecha-fountain", "strecha-herzjesus", "tum-longoffice", "tum-notexture"]

SIGMA_GRID = np.geomspace(0.03, 6.0, 41)  # original pixels
_calls: list[dict[str, Any]] = []
_gates: list[Any] = []
_orig_ba = bj.bundle_adjust_batch
_orig_gate = gb.alignment_verdict
_orig_refcov = gb.reference_covariance
_unit_ref: dict[int, tuple[Any, Any]] = {}


def _ba(init, X_w, q_obs, cams, r_obs, ref_cfw, ref_cams, meas, sig, huber, iters, pixel_sigma_floor_px=0.5,
        **kw):
    res = _orig_ba(init, X_w, q_obs, cams, r_obs, ref_cfw, ref_cams, meas, sig, huber, iters,
                   pixel_sigma_floor_px=pixel_sigma_floor_px, **kw)
    # the observations below use the RMS sigma (the robust one is asked for where wanted)
    kw = {k: v for k, v in kw.items() if k != "robust_pixel_sigma"}
    raw = _orig_ba(init, X_w, q_obs, cams, r_obs, ref_cfw, ref_cams, meas, sig, huber, iters,
                   pixel_sigma_floor_px=1e-6, **kw)
    F = len(init)
    geo = []
    ref_c = {int(v): -ref_cfw[int(v)].R.T @ ref_cfw[int(v)].t for v in np.unique(r_obs.view)}
    ok = res.ref_residual_px <= 3.0
    for f in range(F):
        T = res.world_from_cams[f]
        m = q_obs.view == f
        pts = res.points_world[np.unique(q_obs.point[m])] if m.any() else np.zeros((0, 3))
        depth = (pts - T.t) @ T.R[:, 2] if len(pts) else np.zeros(0)
        # reference observations of this frame's points
        fpts = np.unique(q_obs.point[q_obs.view == f])
        rm = np.isin(r_obs.point, fpts) & ok
        refs = np.unique(r_obs.view[rm])
        dref = min((float(np.linalg.norm(T.t - ref_c[int(r)])) for r in refs), default=float("nan"))
        geo.append({"points": len(fpts), "ref_obs": int(rm.sum()), "median_depth_m": float(np.median(depth))
                    if len(depth) else float("nan"), "dist_ref_m": dref, "refs": [int(r) for r in refs]})
    rob = _orig_ba(res.world_from_cams, res.points_world, q_obs, cams, r_obs, ref_cfw, ref_cams, meas, sig,
                   huber, 1, pixel_sigma_floor_px=1e-9, robust_pixel_sigma=True, **kw)
    e = np.concatenate([raw.query_residual_px, raw.ref_residual_px])
    e_in = e[e < (kw.get("sigma_inlier_px") or 3 * huber)]
    mad = float(np.median(e_in) / np.sqrt(2 * np.log(2))) if len(e_in) else float("nan")
    robust = {"sigma_robust_px": rob.pixel_sigma_px, "sigma_mad_px": mad,
              "n_obs": int(len(e_in)), "n_ref_obs_all": int(len(raw.ref_residual_px)),
              "res_pct": [float(x) for x in np.percentile(e_in, [50, 75, 90, 95])] if len(e_in) else []}
    # The LM solution does not depend on the pixel sigma, only the covariance does: radii of every frame on a
    # grid of effective pixel sigmas (one LM step from the solution, the raw sigma rescaled to the grid value).
    radii = []
    covs_grid = []  # (S, F) of ((3, 3) position block, (3, 3) rotation block) or None
    s_raw = raw.pixel_sigma_px
    kw_grid = {k: v for k, v in kw.items() if k != "pixel_sigma_scale"}  # the grid sets the scale itself
    for sg in SIGMA_GRID:
        g = _orig_ba(res.world_from_cams, res.points_world, q_obs, cams, r_obs, ref_cfw, ref_cams, meas, sig,
                     huber, 1, pixel_sigma_floor_px=1e-9, pixel_sigma_scale=sg / s_raw, **kw_grid)
        radii.append([[radius(c[3:, 3:]), float(np.degrees(radius(c[:3, :3])))] if c is not None
                      else [float("nan")] * 2 for c in g.covariances])
        covs_grid.append([None if c is None else (c[3:, 3:], c[:3, :3]) for c in g.covariances])
    _calls.append({"res": res, "raw": raw, "radii_grid": np.array(radii), "floor": pixel_sigma_floor_px,
                   "cov_grid": covs_grid,
                   "geo": geo, "robust": robust})
    return res


def _gate(g, unc, est, n_own, n, mid, ref_cov=None, checks=(), ref_amplified=None):
    _gates.append(est)
    return _orig_gate(g, unc, est, n_own, n, mid, ref_cov, checks, ref_amplified)


def _refcov(unc, est, ref_cfw, ref_cams, references):
    """The pipeline's own, plus the alignment's reference-pose covariance per unit sigma (1 rad rotation only,
    1 m position only, every reference independent; it is linear in the two variances) for fitting those sigmas."""
    if est is not None:
        blocks = (np.diag([1.0] * 3 + [0.0] * 3), np.diag([0.0] * 3 + [1.0] * 3))
        unit = [reference_pose_covariance(est.world_from_device, est.correspondences.subset(est.inlier_mask),
                                          ref_cfw, ref_cams, [b] * len(ref_cfw), None, 0.0) for b in blocks]
        _unit_ref[id(est)] = (unit[0], unit[1])
    return _orig_refcov(unc, est, ref_cfw, ref_cams, references)


bj.bundle_adjust_batch = _ba  # the joint refinement's own name
gb.alignment_verdict = _gate  # the names the batch gate (gates/batch.py gate_batch) calls
gb.reference_covariance = _refcov


def _cam_err(est_cfw, gt_cfw) -> tuple[np.ndarray, np.ndarray]:
    """Position error (est - gt centre) and rotation error Log(R_gt_wc^T R_est_wc), both in the camera frame."""
    Rw_e, Rw_g = est_cfw.R.T, gt_cfw.R.T
    c_e, c_g = -Rw_e @ est_cfw.t, -Rw_g @ gt_cfw.t
    return Rw_e.T @ (c_e - c_g), matrix_to_rotvec(Rw_g.T @ Rw_e)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--out", type=Path, default=Path("bench/out/calib_dump.json"))
    ap.add_argument("--config", default="default", help="named config or JSON file (pipeline.load_config)")
    ap.add_argument("--limit", type=int, default=None, help="first N query sequences per scene (slow configs)")
    args = ap.parse_args(argv)
    fix_threads(2)
    cfg = pl.load_config(args.config)
    loc = pl.Localizer(cfg)
    recs = []
    for scene_name in args.scenes.split(","):
        sd = DATA / scene_name
        scene = load_any_scene(sd)
        gt = load_groundtruth(sd)
        refs = scene.reference_views()
        scale = None
        for seq in scene.sequences[: args.limit]:
            batch = scene.batch(seq)
            _calls.clear()
            _gates.clear()
            _unit_ref.clear()
            res = loc.localize(batch, refs)
            if res.status != "localized":
                continue
            dfc = [f.device_from_cam for f in batch.frames]
            cams = [f.camera for f in batch.frames]
            scale = min(loc.backend.processing_scale((int(c.width), int(c.height))) for c in cams)
            # the BA call whose poses are the answer's
            def dist(call, res=res):
                return sum(float(np.linalg.norm(call["res"].world_from_cams[i].t - fr.world_from_cam.t))
                           for i, fr in enumerate(res.frames) if fr.cam_from_world is not None)
            call = min(_calls, key=dist)
            assert dist(call) < 1e-9, dist(call)
            est = min((g for g in _gates if g is not None and g.covariance is not None),
                      key=lambda g: float(np.linalg.norm(g.world_from_device.t - res.world_from_device.t)))
            u_rot, u_pos = _unit_ref.get(id(est), (None, None))
            for i, fr in enumerate(res.frames):
                if not fr.status.is_claim:
                    continue
                g = gt[fr.image_id]
                ref_unit = None
                if u_rot is not None and u_pos is not None:
                    ref_unit = [cam_covariance_from_device(u, dfc[i]).tolist() for u in (u_rot, u_pos)]
                te, re = pose_error_like_score(fr.cam_from_world, g)
                dt, dr = _cam_err(fr.cam_from_world, g)
                rr = call["raw"]
                recs.append({
                    "scene": scene_name, "query_id": seq.query_id, "image": fr.image_id, "frame": i,
                    "n_frames": len(res.frames), "status": fr.status.value, "inliers": fr.num_inliers,
                    "acc_m": fr.accuracy_m, "acc_deg": fr.accuracy_deg, "t_err_m": te, "r_err_deg": re,
                    "dt_cam": dt.tolist(), "dr_cam": dr.tolist(),
                    "cov": fr.covariance.tolist(), "cov_raw": None if rr.covariances[i] is None
                    else rr.covariances[i].tolist(),
                    "cov_align": cam_covariance_from_device(est.covariance, dfc[i]).tolist(),
                    "align_inliers": est.num_inliers,
                    "vio_factors": list(call["res"].vio_variance_factors),
                    "sigma_used_px": call["res"].pixel_sigma_px, "sigma_raw_px": rr.pixel_sigma_px,
                    "floor_px": call["floor"], "processing_scale": scale,
                    "fx": float(cams[i].K[0, 0]),
                    "width": int(cams[i].width),
                    **call["geo"][i], **call["robust"],
                    "radii_grid": call["radii_grid"][:, i, :].tolist(),
                    # per grid sigma: [(3, 3) position block (m^2), (3, 3) rotation block (rad^2)] of the BA
                    "cov_grid": [None if cg[i] is None else [cg[i][0].tolist(), cg[i][1].tolist()]
                                 for cg in call["cov_grid"]],
                    # (6, 6) camera-frame covariances of the batch alignment due to the references' pose errors,
                    # per unit sigma: [1 rad rotation per axis, 1 m position per axis]
                    "ref_unit": ref_unit,
                })
        n = sum(r["scene"] == scene_name for r in recs)
        print(f"{scene_name}: {n} claimed frames, processing scale {scale}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(recs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
