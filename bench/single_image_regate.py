"""Re-gate stored single-image poses at other ``sigma_scale`` values (no re-run): what a fixed scale trades.

Reads ``bench/single_image_limits.py`` JSON (poses found with the claim gate opened, each with its covariance
divided by the run's ``sigma_scale²`` and its references' term) and applies the default claim gate
(:func:`service.localization.gates.claim.claim_gate`) at each scale: recall@(0.25 m, 2°), claims, wrong claims
(> 0.5 m or 5°), coverage of the stated 68 % position radius on the claims; ``--epipolar`` also refuses a pose
whose rotation is farther from the structure-free epipolar rotation than the gate's 99 % rotation radius;
``--agreement cluster`` widens each pose by the agreement of reference clusters (``gates["cluster_variance_factor"]``,
recorded by runs with ``--set single_image.cluster_gap_ratio=2.5``) in place of the per-pair factor (``--scales``
then multiply the scale the run used per pose, ``gates["sigma_scale"]``, instead of replacing it).

    python bench/single_image_regate.py bench/results/issue20si_limits_kitti02_after.json [...] --scales 1,1.2,1.4,1.6
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.localization.gates.claim import claim_gate  # noqa: E402
from service.localization.pipeline import load_config  # noqa: E402


def _cov(r: dict, sc: float, agreement: str, run_scale: float) -> np.ndarray:
    """The pose's covariance to gate: at ``sc`` (``agreement`` "scale"), or at the run's own scale times ``sc``
    widened by the per-pair / per-cluster agreement factor (the run's per-pair factor removed first)."""
    cov = np.asarray(r["cov_over_scale2"])
    if agreement == "scale":
        return cov * sc**2
    g = r["gates"]
    s = float(g.get("sigma_scale", run_scale))
    base = cov * run_scale**2 / (s**2 * max(g.get("agreement_variance_factor") or 0.0, 1.0))
    pair = g.get("pair_variance_factor", g.get("agreement_variance_factor"))  # the run gated on the cluster's
    lam = pair if agreement == "pair" else g.get("cluster_variance_factor")
    return base * (s * sc) ** 2 * max(lam or 0.0, 1.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--scales", default="1.0,1.2,1.4,1.6")
    ap.add_argument("--epipolar", action="store_true",
                    help="also apply single_image.epipolar_rotation_check (needs runs that stored its angle)")
    ap.add_argument("--agreement", choices=["scale", "pair", "cluster"], default="scale",
                    help="scale: re-gate at each --scales value (the run's factors kept); pair / cluster: the run's "
                         "per-pose scale times --scales, widened by the per-pair or the per-cluster agreement")
    a = ap.parse_args(argv)
    cfg = load_config("default")
    print("| scene | frames | sigma_scale | R@(0.25 m, 2°) | claims | wrong | 68 % coverage |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for f in a.files:
        for s in json.loads(Path(f).read_text())["scenes"]:
            rows = s["frames"]
            for sc in (float(x) for x in a.scales.split(",")):
                claims = good = wrong = 0
                inside = []
                for r in rows:
                    if "cov_over_scale2" not in r:
                        continue
                    ref = None if r["ref_cov"] is None else np.asarray(r["ref_cov"])
                    d = claim_gate(_cov(r, sc, a.agreement, cfg.single_image.sigma_scale), cfg.uncertainty,
                                   cfg.gates, ref, shares=False)
                    if not d.claimed:
                        continue
                    epi = r["gates"].get("epipolar_rotation_deg")
                    if a.epipolar and epi is not None and d.rotation_deg_limit is not None \
                            and epi > d.rotation_deg_limit:
                        continue
                    claims += 1
                    good += int(r["t_err"] <= 0.25 and r["r_err"] <= 2.0)
                    wrong += int(r["t_err"] > 0.5 or r["r_err"] > 5.0)
                    inside.append(r["t_err"] <= d.position_m68)
                cov = f"{np.mean(inside):.2f}" if inside else "—"
                print(f"| {s['summary']['scene']} | {len(rows)} | {sc:.1f} | {good / len(rows):.2f} | {claims} | "
                      f"{wrong} | {cov} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
