"""The single image's rotation against the structure-free rotation of the query-reference epipolar geometry.

Per frame (gates opened, default config otherwise, the same 5 m GPS prior as ``bench/single_image.py``): the pose's
true error, and for each candidate with >= 30 matches the rotation of the essential matrix (OpenCV RANSAC, 1 px)
composed with the reference's known rotation; printed for the candidate with the most essential-matrix inliers:
its angle to the pose's rotation and to the TRUE rotation (ground truth read for scoring only).

    nice -n 10 python bench/single_image_epipolar_rotation.py kitti00 000197.png,000128.png   (or: all)
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.single_image import _prior  # noqa: E402
from evaluation.bench.runner import fix_threads  # noqa: E402
from service.geometry import pose_errors, rotation_angle_deg  # noqa: E402
from service.localization.io.scene import load_groundtruth, load_scene  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402
from service.localization.single_image.localizer import epipolar_rotation  # noqa: E402


def main() -> int:
    fix_threads(2)
    scene_name, names = sys.argv[1], sys.argv[2].split(",")
    cfg = load_config("default").merged({"gates": {"wrong_position_m": 100.0, "wrong_rotation_deg": 179.0}})
    loc = Localizer(cfg)
    d = ROOT.parent / "shared" / "data" / scene_name
    scene, gt = load_scene(d), load_groundtruth(d)
    assert gt is not None
    refs = scene.reference_views()
    for si, seq in enumerate(scene.sequences):
        for fi, fr in enumerate(scene.batch(seq).frames):
            if names != ["all"] and not any(fr.image_id.endswith(n) for n in names):
                continue
            T = gt[fr.image_id]
            prior = _prior(T.inverse().t, 5.0, 10.0, seed=1000 * si + fi)
            qf = loc.backend.extract(fr.image)
            rf = loc.retrieval.lazy_features(refs, loc.reference_features)
            cands, _, _ = loc.retrieval.select([qf], refs, rf, prior, k=cfg.single_image.k)
            r = loc.single_image.localize(fr, qf, refs, cands[0], prior).result
            if r.cam_from_world is None:
                continue
            te, re = pose_errors(r.cam_from_world, T)
            c5 = cands[0][: cfg.single_image.k]
            feats = [loc.reference_features(refs[c]) for c in c5]
            R_epi, n = epipolar_rotation(fr.camera, qf.keypoints, c5, feats, [loc.backend.match(qf, f) for f in feats],
                                         refs)
            if R_epi is None:
                continue
            tag = "wrong" if te > 0.5 or re > 5 else ("right" if te <= 0.25 and re <= 2 else "mid")
            print(f"{fr.image_id} {tag} t={te:.2f} m r={re:.2f} deg stated {r.accuracy_m:.3f} m | essential matrix "
                  f"({n} inliers): {rotation_angle_deg(R_epi @ r.cam_from_world.R.T):.2f} deg from the pose, "
                  f"{rotation_angle_deg(R_epi @ T.R.T):.2f} deg from the truth", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
