"""Recall@K of the pipeline's candidate stage against a pose oracle, per scene (the street-density diagnosis).

For every query frame the *oracle* references are the 2 nearest reference cameras (ground-truth centres) among
those whose viewing direction is within 60° of the frame's; the stage (the config's backend and retrieval, no
prior, as the pipeline runs it) is asked for its top K, and a frame counts as a hit at K when one of its oracle
references is among them. Also printed: the median distance from each frame to the candidate at rank 1 and to
the nearest reference. Ground truth is read for scoring only.

    python bench/candidates_recall.py --scenes kitti02-street,kitti00 --k 1,3,5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.bench.runner import fix_threads  # noqa: E402
from service.localization.io.scene import load_groundtruth, load_scene  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="kitti02-street")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--config", default="default")
    ap.add_argument("--k", default="1,3,5")
    ap.add_argument("--out", type=Path, default=Path("out/bench/candidates_recall.json"))
    args = ap.parse_args(argv)
    fix_threads(2)
    ks = [int(x) for x in args.k.split(",")]
    loc = Localizer(load_config(args.config))
    report = {}
    for scene_name in args.scenes.split(","):
        scene = load_scene(args.data / scene_name)
        refs = scene.reference_views()
        rfeats = loc.retrieval.lazy_features(refs, loc.reference_features)
        gt = load_groundtruth(args.data / scene_name)
        ref_c = np.stack([r.world_from_cam.t for r in refs])
        ref_z = np.stack([r.world_from_cam.R[:, 2] for r in refs])
        hits = {k: 0 for k in ks}
        n = 0
        d_rank1, d_near = [], []
        for seq in scene.sequences:
            batch = scene.batch(seq)
            feats = [loc.backend.extract(f.image) for f in batch.frames]
            cands, _, _ = loc.retrieval.select(feats, refs, rfeats, None, k=max(ks))
            for fr, c in zip(batch.frames, cands, strict=True):
                T = gt[fr.image_id].inverse()
                d = np.linalg.norm(ref_c - T.t, axis=1)
                ok = np.flatnonzero(ref_z @ T.R[:, 2] >= np.cos(np.radians(60)))
                oracle = set(ok[np.argsort(d[ok])[:2]].tolist()) if len(ok) else set()
                n += 1
                for k in ks:
                    hits[k] += bool(oracle & set(c[:k]))
                if c:
                    d_rank1.append(float(d[c[0]]))
                d_near.append(float(d.min()))
        row = {f"recall@{k}": hits[k] / max(n, 1) for k in ks}
        row.update(frames=n, references=len(refs), median_dist_rank1_m=float(np.median(d_rank1)),
                   median_dist_nearest_m=float(np.median(d_near)))
        report[scene_name] = row
        print(scene_name, json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
