"""Reference registration through the reference store, as ``marloc cache register`` / ``POST
/v1/admin/registration`` run it (issue 18): a scene's noisy-reference variant ingested as if real (stated poses and
sigmas; SIFT features extracted at ingest, as uploads are), registered on demand, the refined poses stored beside
the stated ones. Scored against the scene's exact ``references.txt`` (scoring only): camera-centre and orientation
error of the stated and of the refined poses, and seconds per registered reference (features already stored).

    nice -n 10 python bench/register_store.py ../shared/data/kitti02-street --references noisy-sfm \
        --out bench/results/register_store_kitti02-street_noisy-sfm.json

``--incremental M``: M references spread over the scene (every (N / M)-th by name) arrive after the others were
registered: they are deleted before the on-demand registration, ingested again afterwards and registered one at a
time by ``reference_cache.register.register_new`` (what runs when references arrive), each timed (wall and process
CPU seconds); scored as above, plus the new references' 68 % coverage and NEES against their stated covariance.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from reference_cache.ingest import ingest_scene, to_reference_views
from reference_cache.register import register_area, register_new
from reference_cache.stores import open_store
from service.geometry import rotation_angle_deg
from service.localization.io.scene import load_scene
from service.localization.registration import pose_error_world
from service.localization.uncertainty import radius

ANCHOR = (47.3769, 8.5417, 430.0)


def errors(views: list, exact: dict) -> tuple[np.ndarray, np.ndarray]:
    """(camera-centre error m, orientation error deg) of ``views`` against the exact cam_from_world poses."""
    pos, rot = [], []
    for v in views:
        T = exact[v.attribution["source_id"].split("/", 1)[1]]
        pos.append(np.linalg.norm(v.world_from_cam.t - T.inverse().t))
        rot.append(rotation_angle_deg(v.world_from_cam.R @ T.inverse().R.T))
    return np.array(pos), np.array(rot)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("--references", required=True, help="the variant to ingest")
    ap.add_argument("--radius", type=float, default=1000.0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--incremental", type=int, default=0, help="references that arrive after the registration")
    args = ap.parse_args()
    exact = load_scene(args.scene).references
    with tempfile.TemporaryDirectory() as d:
        store = open_store(Path(d) / "c")
        t0 = time.perf_counter()
        recs = ingest_scene(store, args.scene, ANCHOR, references=args.references)
        ingest_s = time.perf_counter() - t0
        late_sids: list[str] = []
        if args.incremental > 0:
            step = max(len(recs) // args.incremental, 1)
            late = sorted(recs, key=lambda r: r.source_id)[step // 2 :: step][: args.incremental]
            late_sids = [r.source_id for r in late]
            for r in late:
                store.delete(r.id)
        out = register_area(store, ANCHOR[0], ANCHOR[1], args.radius)
        inc: dict = {}
        if late_sids:
            recs = ingest_scene(store, args.scene, ANCHOR, references=args.references)  # the late ones arrive
            by_sid = {r.source_id: r for r in recs}
            each = []
            for sid in late_sids:
                c0 = time.process_time()
                o = register_new(store, [by_sid[sid].id])
                each.append({"source_id": sid, "seconds": o["seconds"], "cpu_seconds": time.process_time() - c0,
                             "stored": o["stored"], "pairs_accepted": o["pairs_accepted"],
                             "neighbours_refined": o["neighbours_refined"]})
            new_recs = [store.get(by_sid[sid].id) for sid in late_sids]
            v_s = to_reference_views(store, new_recs, ANCHOR, use_refined=False)
            v_r = to_reference_views(store, new_recs, ANCHOR)
            ip, ir = errors(v_s, exact)
            jp, jr = errors(v_r, exact)
            nees, cov_p, cov_r = [], [], []
            for v in v_r:
                if v.pose_covariance is None:
                    continue
                T = exact[v.attribution["source_id"].split("/", 1)[1]]
                e = pose_error_world(v.cam_from_world, T)
                nees.append(float(e @ np.linalg.solve(v.pose_covariance, e)))
                cov_p.append(float(np.linalg.norm(e[3:]) <= radius(v.pose_covariance[3:, 3:])))
                cov_r.append(float(np.linalg.norm(e[:3]) <= radius(v.pose_covariance[:3, :3])))
            inc = {
                "new_references": len(late_sids), "each": each,
                "median_seconds": float(np.median([e["seconds"] for e in each])),
                "median_cpu_seconds": float(np.median([e["cpu_seconds"] for e in each])),
                "stated_error": {"position_median_m": float(np.median(ip)),
                                 "rotation_median_deg": float(np.median(ir))},
                "refined_error": {"position_median_m": float(np.median(jp)),
                                  "rotation_median_deg": float(np.median(jr))},
                "nees_mean": float(np.mean(nees)) if nees else None,
                "coverage_68": [float(np.mean(cov_p)), float(np.mean(cov_r))] if nees else None,
                "refined": len(nees),
            }
            print(f"incremental: {len(nees)}/{len(late_sids)} refined, {inc['median_seconds']:.2f} s "
                  f"({inc['median_cpu_seconds']:.2f} CPU-s) median per new reference; centre error "
                  f"{inc['stated_error']['position_median_m']:.3f} -> {inc['refined_error']['position_median_m']:.3f}"
                  f" m, orientation {inc['stated_error']['rotation_median_deg']:.2f} -> "
                  f"{inc['refined_error']['rotation_median_deg']:.2f} deg, NEES {inc['nees_mean']}, coverage "
                  f"{inc['coverage_68']}")
        recs = [store.get(r.id) for r in recs]
        stated = to_reference_views(store, recs, ANCHOR, use_refined=False)
        refined = to_reference_views(store, recs, ANCHOR)
        sp, sr = errors(stated, exact)
        rp, rr = errors(refined, exact)
        n_ref = sum(r.refined is not None for r in recs)
        store.close()
    res = {
        "scene": args.scene.name,
        "references_variant": args.references,
        "references": len(recs),
        "refined": n_ref,
        "stated_error": {"position_median_m": float(np.median(sp)), "rotation_median_deg": float(np.median(sr))},
        "refined_error": {"position_median_m": float(np.median(rp)), "rotation_median_deg": float(np.median(rr))},
        "ingest_seconds": round(ingest_s, 2),
        "register": {k: out[k] for k in out if k not in ("moves",)},
        "incremental": inc,
        "load_average_1min": os.getloadavg()[0],
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print(
        f"{res['scene']} {args.references}: {n_ref}/{len(recs)} refined; centre error median "
        f"{res['stated_error']['position_median_m']:.3f} -> {res['refined_error']['position_median_m']:.3f} m, "
        f"orientation {res['stated_error']['rotation_median_deg']:.2f} -> "
        f"{res['refined_error']['rotation_median_deg']:.2f} deg; {out['seconds_per_reference']:.2f} s/reference "
        f"(features stored at ingest: {ingest_s:.1f} s)"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
