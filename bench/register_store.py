"""Reference registration through the reference store, as ``marloc cache register`` / ``POST
/v1/admin/registration`` run it (issue 18): a scene's noisy-reference variant ingested as if real (stated poses and
sigmas; SIFT features extracted at ingest, as uploads are), registered on demand, the refined poses stored beside
the stated ones. Scored against the scene's exact ``references.txt`` (scoring only): camera-centre and orientation
error of the stated and of the refined poses, and seconds per registered reference (features already stored).

    nice -n 10 python bench/register_store.py ../shared/data/kitti02-street --references noisy-sfm \
        --out bench/results/register_store_kitti02-street_noisy-sfm.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from reference_cache.ingest import ingest_scene, to_reference_views
from reference_cache.register import register_area
from reference_cache.stores import open_store
from service.localization.geometry import rotation_angle_deg
from service.localization.io.scene import load_scene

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
    args = ap.parse_args()
    exact = load_scene(args.scene).references
    with tempfile.TemporaryDirectory() as d:
        store = open_store(Path(d) / "c")
        t0 = time.perf_counter()
        recs = ingest_scene(store, args.scene, ANCHOR, references=args.references)
        ingest_s = time.perf_counter() - t0
        out = register_area(store, ANCHOR[0], ANCHOR[1], args.radius)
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
