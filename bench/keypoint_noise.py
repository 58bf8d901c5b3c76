"""Issue 20 §2: each feature backend's keypoint localisation noise, measured against known geometry.

The method is :mod:`evaluation.keypoint_noise` (residuals of matches against their true projections on a rendered
scene of known geometry, per keypoint and axis, in the pixels the detector saw); each backend states the result
as its ``keypoint_sigma_px`` config default.

``python bench/keypoint_noise.py [--pairs 12] [--backends sift,xfeat,aliked]`` → table +
``bench/results/issue20_keypoint_noise.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.keypoint_noise import measure  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=12)
    ap.add_argument("--backends", default="sift,xfeat,aliked")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "issue20_keypoint_noise.json"))
    a = ap.parse_args()
    rows = [measure(b, a.pairs) for b in a.backends.split(",")]
    print("| backend | matches | correct (< 8 px) | pair error median / p90 (px) | σ keypoint (orig px) "
          "| processing scale | σ keypoint (detector px) | stated | s |")
    print("|---|---:|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['backend']} | {r['matches_checked']} | {r['correct_share']} | {r['median_pair_error_px']} / "
              f"{r['p90_pair_error_px']} | {r['keypoint_sigma_orig_px']} | {r['processing_scale']} | "
              f"{r['keypoint_sigma_px']} | {r['stated_keypoint_sigma_px']} | {r['seconds']} |")
    Path(a.out).write_text(json.dumps({"rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
