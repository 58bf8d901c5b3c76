"""Per frame: how far the single-image pose moves when one agreement source is left out, next to its true error.

Sources as the agreement with reference clusters counts them (``single_image.cluster_gap_ratio``, set here):
a 2D-3D point's two references' clusters, a pair point's reference's cluster. Shifts are the Gauss-Newton steps
of :func:`service.localization.single_image.pairs.pose_covariance_and_agreement` (right perturbation of
``world_from_cam``: [rotation (rad), translation in the camera frame (m)]); the true error is the true camera
centre seen from the estimate, in the estimate's camera frame (m). The gate is opened (every pose found). Ground
truth is read for scoring only.

    nice -n 5 python bench/single_image_source_shifts.py 000100,000101 [--scene kitti02-street] [--ratio 2.5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.single_image import frames_alone  # noqa: E402
from evaluation.bench.runner import fix_threads  # noqa: E402
from service.localization.io.scene import load_groundtruth, load_scene  # noqa: E402
from service.localization.pipeline import Localizer, load_config  # noqa: E402
from service.localization.single_image import refine  # noqa: E402

_RECORD: list[tuple[Any, ...]] = []
_PCA, _PS = refine.pose_covariance_and_agreement, refine.point_sources


def _pca(*args: Any, **kwargs: Any) -> Any:
    out = _PCA(*args, **kwargs)
    _RECORD.append(("agreement", out[2]))
    return out


def _ps(tracks: np.ndarray, pairs: np.ndarray, n: int, cluster: np.ndarray | None = None) -> np.ndarray:
    lab = _PS(tracks, pairs, n, cluster)
    _RECORD.append(("sources", cluster, lab))
    return lab


def _describe(label: int, n: int) -> str:
    return f"pair points of cluster {label - n * n}" if label >= n * n else f"2D-3D clusters ({label // n},{label % n})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("frames", help="comma-separated image stems, e.g. 000100,000101")
    ap.add_argument("--scene", default="kitti02-street")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--ratio", type=float, default=2.5)
    a = ap.parse_args(argv)
    fix_threads(2)
    refine.pose_covariance_and_agreement, refine.point_sources = _pca, _ps
    cfg = load_config("default").merged({
        "features": {"threads": 2}, "gates": {"wrong_position_m": 100.0, "wrong_rotation_deg": 179.0},
        "single_image": {"cluster_gap_ratio": a.ratio},
    })
    loc = Localizer(cfg)
    d = Path(a.data) / a.scene
    scene, gt = load_scene(d), load_groundtruth(d)
    refs = scene.reference_views()
    for c in range(len(refs)):
        loc.single_image.structure(c, refs)
    want, n = set(a.frames.split(",")), len(refs)
    for fr, T, qf, cands, prior in frames_alone(loc, scene, gt, lambda image_id: Path(image_id).stem in want):
        _RECORD.clear()
        r = loc.single_image.localize(fr, qf, refs, cands, prior).result
        if r.cam_from_world is None:
            print(fr.image_id, "no pose")
            continue
        world_from_cam = r.cam_from_world.inverse()
        err_cam = world_from_cam.R.T @ (T.inverse().t - world_from_cam.t)
        _, cluster, lab = [x for x in _RECORD if x[0] == "sources"][-1]
        ag = [x[1] for x in _RECORD if x[0] == "agreement"][-1]
        labels, counts = np.unique(lab[lab >= 0], return_counts=True)
        labels = labels[counts >= cfg.single_image.agreement_min_points]
        names = {int(c): [Path(refs[i].ref_id).stem for i in np.flatnonzero(cluster == c)]
                 for c in sorted(set(cluster[cluster >= 0].tolist()))}
        print(Path(fr.image_id).stem, "true error (camera frame, m)", np.round(err_cam, 3), "clusters", names)
        for label, shift, chi2 in zip(labels, ag.shifts, ag.chi2, strict=False):
            print(f"   without {_describe(int(label), n):28s} points {int((lab == label).sum()):4d} "
                  f"shift t {np.round(shift[3:], 3)} m, R {np.round(np.degrees(shift[:3]), 3)} deg, χ² {chi2:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
