"""Warm and cold seconds per image of two single-image configs, alternating frame by frame on one machine.

On a shared machine only a side-by-side comparison means anything: each kept frame is localized by config A, then
by config B (warm: every reference's structure in memory; cold: ``--cold-frames`` of them again with the structure
cache cleared first), so both see the same load. Prints medians, the ratio B / A and the load average; writes JSON.

    nice -n 10 python bench/single_image_ab_speed.py --a bench/configs/single_image_k3n2_two_view.json --b default \\
        --scenes kitti02-street,kitti00 --limit 20 --cold-frames 4 --out bench/results/issue20si_speed_ab.json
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
from service.localization.io.scene import load_groundtruth, load_scene  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402
from service.localization.types import QueryBatch  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--a", default="bench/configs/single_image_k3n2_two_view.json")
    ap.add_argument("--b", default="default")
    ap.add_argument("--scenes", default="kitti02-street,kitti00")
    ap.add_argument("--limit", type=int, default=20)
    ap.add_argument("--cold-frames", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="bench/results/issue20si_speed_ab.json")
    a = ap.parse_args(argv)
    fix_threads(a.threads)
    locs = {}
    for key, name in (("a", a.a), ("b", a.b)):
        cfg = load_config(name).merged({"features": {"threads": a.threads}})
        locs[key] = (Localizer(cfg), Localizer(cfg))
    locs["b"][0].candidates = locs["a"][0].candidates  # one retrieval index: the comparison is the single image's
    for key in ("a", "b"):
        locs[key][1].candidates = locs["a"][0].candidates
    report: dict = {"a": a.a, "b": a.b, "load_avg_before": os.getloadavg(), "scenes": []}
    for name in a.scenes.split(","):
        d = Path(a.data) / name
        scene, gt = load_scene(d), load_groundtruth(d)
        refs = scene.reference_views()
        all_ids = [(si, fi) for si, seq in enumerate(scene.sequences) for fi in range(len(seq.frames))]
        kept = sorted(_keep(len(all_ids), a.limit))
        keep = {all_ids[i] for i in kept}
        cold = {all_ids[kept[i]] for i in _keep(len(kept), a.cold_frames)} if a.cold_frames else set()
        area: dict[str, float] = {}
        for key in ("a", "b"):  # structure of every reference once (what an area costs cold, all at once)
            t0 = time.perf_counter()
            for c in range(len(refs)):
                locs[key][0].single_image.structure(c, refs)
            area[key] = time.perf_counter() - t0
        warm: dict[str, list[float]] = {"a": [], "b": []}
        cold_s: dict[str, list[float]] = {"a": [], "b": []}
        for si, seq in enumerate(scene.sequences):
            full = scene.batch(seq)
            for fi, fr in enumerate(full.frames):
                if (si, fi) not in keep:
                    continue
                one = QueryBatch([fr], prior=_prior(gt[fr.image_id].inverse().t, 5.0, 10.0, 1000 * si + fi),
                                 query_id=seq.query_id)
                for key in ("a", "b"):
                    t0 = time.perf_counter()
                    locs[key][0].localize(one, refs)
                    warm[key].append(time.perf_counter() - t0)
                    if (si, fi) in cold:
                        locs[key][1].single_image.clear_cache()
                        t0 = time.perf_counter()
                        locs[key][1].localize(one, refs)
                        cold_s[key].append(time.perf_counter() - t0)
        row = {
            "scene": name, "frames": len(warm["a"]), "references": len(refs),
            "area_structure_s": {k: round(v, 2) for k, v in area.items()},
            "warm_median_s": {k: round(float(np.median(v)), 3) for k, v in warm.items()},
            "warm_p90_s": {k: round(float(np.percentile(v, 90)), 3) for k, v in warm.items()},
            "cold_median_s": {k: round(float(np.median(v)), 3) if v else None for k, v in cold_s.items()},
            "load_avg": os.getloadavg(),
        }
        row["warm_ratio_b_over_a"] = round(row["warm_median_s"]["b"] / row["warm_median_s"]["a"], 2)
        print(json.dumps(row))
        report["scenes"].append(row)
    report["load_avg_after"] = os.getloadavg()
    Path(a.out).write_text(json.dumps(report, indent=1))
    print(f"load average before {report['load_avg_before']}, after {report['load_avg_after']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
