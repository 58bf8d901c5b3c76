"""Reference registration per scene × reference variant: the refined references' error against the scene's
exact ``references.txt`` (scoring only, never an input), the stated ones' for comparison, and seconds per
registered reference, wall and CPU (process time of all threads: the machine is shared, so the wall time
depends on the load, which is recorded; features are read from a per-reference cache, extracted once; the
extraction is timed apart). ``--incremental M`` also registers the last M references one at a time after a
full registration of the others and times each. ``--with-batches`` also localizes the scene's query batches (noisy
VIO, default config) on the stated references, gathers their reference constraints (metric relative poses) and
registers the area again with them: how registration grows with use.

    nice -n 10 .venv/bin/python bench/registration.py kitti02-street:noisy-sfm kitti00:noisy-gps \
        --out bench/results/registration.json

Prints a table, writes JSON.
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

from service.geometry import matrix_to_rotvec  # noqa: E402
from service.localization.features.base import Features  # noqa: E402
from service.localization.features.registry import get_backend  # noqa: E402
from service.localization.io.scene import load_scene  # noqa: E402
from service.localization.registration import (  # noqa: E402
    RegistrationConfig,
    pose_error_world,
    register_incremental,
    register_references,
)
from service.localization.uncertainty import radius  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
DEFAULT = [
    "kitti00:noisy-sfm", "kitti00:noisy-gps", "kitti02-street:noisy-sfm", "kitti02-street:noisy-gps",
    "strecha-herzjesus:noisy-sfm", "tum-longoffice:noisy-ar",
]


def cached_features(views, backend, cache: Path, scene: str) -> float:
    """Attach each view's features (from ``cache`` or extracted and stored); returns extraction seconds."""
    spent = 0.0
    d = cache / scene / backend.key.replace("/", "_")
    d.mkdir(parents=True, exist_ok=True)
    for v in views:
        p = d / (v.ref_id.replace("/", "_") + ".npz")
        if p.exists():
            v.features[backend.key] = Features.from_bytes(p.read_bytes())
            continue
        t0 = time.perf_counter()
        f = backend.extract(v.load_image())
        spent += time.perf_counter() - t0
        p.write_bytes(f.to_bytes())
        v.features[backend.key] = f
    return spent


def errors(est: dict, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """(N,) position (m) and rotation (deg) errors of cam_from_world poses by name."""
    e = np.array([pose_error_world(est[k], truth[k]) for k in sorted(est)])
    return np.linalg.norm(e[:, 3:], axis=1), np.degrees(np.linalg.norm(e[:, :3], axis=1))


def relative_errors(est: dict, truth: dict, pairs: list[tuple[str, str]]) -> np.ndarray:
    """(P,) error (m) of the centre difference c_b − c_a of neighbouring references."""
    c = {k: -T.R.T @ T.t for k, T in est.items()}
    g = {k: -T.R.T @ T.t for k, T in truth.items()}
    return np.array([np.linalg.norm((c[b] - c[a]) - (g[b] - g[a])) for a, b in pairs])


def run(
    scene_name: str, variant: str, backend, conf: RegistrationConfig, cache: Path, incremental: int,
    with_batches: bool = False,
) -> dict:
    root = DATA / scene_name
    scene = load_scene(root, references=variant)
    truth = load_scene(root).references
    views = scene.reference_views()
    t_feat = cached_features(views, backend, cache, scene_name)
    t0, c0 = time.perf_counter(), time.process_time()
    res = register_references(views, conf, backend=backend)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stated = {v.ref_id: v.cam_from_world for v in views}
    refined = dict(stated)
    refined.update({k: r.cam_from_world for k, r in res.references.items()})
    sp, sr = errors(stated, truth)
    rp, rr = errors(refined, truth)
    acc = [(p["a"], p["b"]) for p in res.pairs if p["status"] == "accepted"]
    rel_s = relative_errors(stated, truth, acc) if acc else np.zeros(0)
    rel_r = relative_errors(refined, truth, acc) if acc else np.zeros(0)
    nees, nees_avg, in_pos, in_rot, r68_pos, r68_rot = [], [], [], [], [], []
    for k, r in res.references.items():
        e = pose_error_world(r.cam_from_world, truth[k])
        nees.append(float(e @ np.linalg.solve(r.covariance, e)))
        nees_avg.append(float(e @ np.linalg.solve(r.covariance - r.common_covariance, e)))
        rad_p, rad_r = radius(r.covariance[3:, 3:]), float(np.degrees(radius(r.covariance[:3, :3])))
        r68_pos.append(rad_p)
        r68_rot.append(rad_r)
        in_pos.append(float(np.linalg.norm(e[3:]) <= rad_p))
        in_rot.append(float(np.degrees(np.linalg.norm(e[:3])) <= rad_r))
    statuses: dict[str, int] = {}
    for p in res.pairs:
        statuses[p["status"]] = statuses.get(p["status"], 0) + 1
    out = {
        "scene": scene_name, "variant": variant, "references": len(views),
        "registered": len(res.references),
        "stated": {"median_pos_m": float(np.median(sp)), "median_rot_deg": float(np.median(sr)),
                   "median_relative_m": float(np.median(rel_s)) if len(rel_s) else None},
        "refined": {"median_pos_m": float(np.median(rp)), "median_rot_deg": float(np.median(rr)),
                    "median_relative_m": float(np.median(rel_r)) if len(rel_r) else None},
        "median_stated_sigma_pos_m": float(np.median([r.position_sigma_m.mean() for r in res.references.values()]))
        if res.references else None,
        "nees_mean": float(np.mean(nees)) if nees else None,
        "nees_median": float(np.median(nees)) if nees else None,
        "nees_mean_without_common": float(np.mean(nees_avg)) if nees else None,
        "coverage_68_pos": float(np.mean(in_pos)) if nees else None,
        "coverage_68_rot": float(np.mean(in_rot)) if nees else None,
        "median_radius_68_pos_m": float(np.median(r68_pos)) if nees else None,
        "median_radius_68_rot_deg": float(np.median(r68_rot)) if nees else None,
        "pair_variance_factor": res.timings.get("pair_variance_factor"),
        "pairs": statuses,
        "variance_components": res.variance_components,
        "seconds_total": wall, "seconds_per_reference": wall / max(len(views), 1),
        "cpu_seconds_total": cpu, "cpu_seconds_per_reference": cpu / max(len(views), 1),
        "load_average_1min": os.getloadavg()[0],
        "seconds_feature_extraction_uncached": t_feat, "timings": res.timings,
    }
    if with_batches:
        # grows with use: the scene's query batches (noisy VIO) localized on the stated references, their
        # reference constraints gathered, the area registered again with them
        from service.localization.pipeline import Localizer, load_config  # lazy: the pipeline only for this option

        qscene = load_scene(root, root / "queries.json", variant)
        loc = Localizer(load_config("default"))
        cons = []
        for seq in qscene.sequences:
            r = loc.localize(qscene.batch(seq), views)
            if r.status == "localized":
                cons += r.reference_constraints
        c_err = []
        for c in cons:
            tr = truth[c.ref_a] @ truth[c.ref_b].inverse()
            d = tr.inverse() @ c.cam_a_from_cam_b
            e = np.concatenate([matrix_to_rotvec(d.R), d.t])
            c_err.append(float(e @ np.linalg.solve(c.covariance, e)))
        res_b = register_references(views, conf, batch_constraints=cons, backend=backend)
        ref_b = dict(stated)
        ref_b.update({k: r.cam_from_world for k, r in res_b.references.items()})
        bp, br = errors(ref_b, truth)
        rel_b = relative_errors(ref_b, truth, acc) if acc else np.zeros(0)
        nees_b = [float(pose_error_world(r.cam_from_world, truth[k]) @ np.linalg.solve(
            r.covariance, pose_error_world(r.cam_from_world, truth[k]))) for k, r in res_b.references.items()]
        out["with_batches"] = {
            "constraints": len(cons), "constraint_nees_mean": float(np.mean(c_err)) if c_err else None,
            "registered": len(res_b.references),
            "refined": {"median_pos_m": float(np.median(bp)), "median_rot_deg": float(np.median(br)),
                        "median_relative_m": float(np.median(rel_b)) if len(rel_b) else None},
            "nees_mean": float(np.mean(nees_b)) if nees_b else None,
        }
    if incremental > 0 and len(views) > incremental + 2:
        base = views[:-incremental]
        prev = register_references(base, conf, backend=backend)
        per = []
        inc_refined = {}
        per_cpu = []
        for k in range(len(views) - incremental, len(views)):
            t1, c1 = time.perf_counter(), time.process_time()
            r = register_incremental([views[k]], views[:k], prev, conf, backend=backend)
            per.append(time.perf_counter() - t1)
            per_cpu.append(time.process_time() - c1)
            inc_refined.update({kk: v.cam_from_world for kk, v in r.references.items()})
            prev.references.update(r.references)
        ip, ir = errors(inc_refined, truth)
        ips, irs = errors({k: stated[k] for k in inc_refined}, truth)
        out["incremental"] = {
            "new_references": incremental, "seconds_each": per, "median_seconds": float(np.median(per)),
            "cpu_seconds_each": per_cpu, "median_cpu_seconds": float(np.median(per_cpu)),
            "new_refined_median_pos_m": float(np.median(ip)), "new_refined_median_rot_deg": float(np.median(ir)),
            "new_stated_median_pos_m": float(np.median(ips)), "new_stated_median_rot_deg": float(np.median(irs)),
        }
    return out


def _f(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="*", default=DEFAULT, help="scene:variant")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "registration.json"))
    ap.add_argument("--cache", default="/tmp/marloc-registration-features")
    ap.add_argument("--incremental", type=int, default=0)
    ap.add_argument("--with-batches", action="store_true",
                    help="also localize the scene's query batches and register again with their constraints")
    args = ap.parse_args()
    backend = get_backend("sift")
    conf = RegistrationConfig()
    rows = []
    for r in args.runs:
        scene, variant = r.split(":")
        rows.append(run(scene, variant, backend, conf, Path(args.cache), args.incremental, args.with_batches))
        row = rows[-1]
        print(f"{scene:20s} {variant:10s} refs {row['references']:3d} reg {row['registered']:3d} "
              f"pos {row['stated']['median_pos_m']:.3f} -> {row['refined']['median_pos_m']:.3f} m  "
              f"rot {row['stated']['median_rot_deg']:.2f} -> {row['refined']['median_rot_deg']:.2f} deg  "
              f"rel {row['stated']['median_relative_m']} -> {row['refined']['median_relative_m']}  "
              f"nees {_f(row['nees_mean'])} (median {_f(row['nees_median'])}, averaged-down "
              f"{_f(row['nees_mean_without_common'])})  cover68 {_f(row['coverage_68_pos'])} / "
              f"{_f(row['coverage_68_rot'])}  r68 {_f(row['median_radius_68_pos_m'])} m / "
              f"{_f(row['median_radius_68_rot_deg'])} deg  k_pairs {_f(row['pair_variance_factor'])}  "
              f"{row['seconds_per_reference']:.2f} s/ref "
              f"({row['cpu_seconds_per_reference']:.2f} cpu-s/ref, load {row['load_average_1min']:.1f})  "
              f"pairs {row['pairs']}",
              flush=True)
        if "with_batches" in row:
            print("   with batch constraints", row["with_batches"], flush=True)
        if "incremental" in row:
            print("   incremental", {k: v for k, v in row["incremental"].items() if k != "seconds_each"}, flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"config": conf.to_dict(), "runs": rows}, indent=2, default=float))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
