"""Honesty and repeatability per scene × reference variant (issue 18): are the answers' stated accuracies true when
the references' poses are measurements, and does content placed in one localization stay put in the next?

For every scene and reference variant (``exact`` = the scene's own ``references.txt`` with its
``reference_sigmas.txt`` if any; otherwise ``references.V.txt`` + ``reference_sigmas.V.txt``) the default config
localizes every query sequence in process (the runner's ``Localizer``, not the API) and this scores, against
``groundtruth.txt`` (read only here, after all batches ran):

- recall at (0.25 m, 2°) and (1 m, 5°) over all query frames, claimed frames, median position / rotation error;
- **coverage** of the stated 68 % radius (position and rotation), **sharpness** (median stated radius / 68th
  percentile of the true error), and the share of claims whose error exceeds **3×** its stated radius (position
  or rotation);
- **anchor repeatability** (``../shared/data/README.md``): for claimed frames a, b of different sequences whose
  cameras are within 50 m, with ``D = W_est · W_gt⁻¹`` (W = world_from_cam), ``|D_b⁻¹ D_a p − p|`` at ``p`` the
  midpoint of their (true) camera centres; median and 90th percentile over pairs;
- seconds per batch (median, in process, this machine).

``--register`` runs reference registration first (``registration.register_references`` +
``refined_views``: refined poses with their covariances, which the localizer then uses); every run scores its
references' error against ``references.txt`` (position / rotation median; 0 for ``exact``).

``--with-use FOLDS`` measures the service as used (``evaluation/bench/with_use.py``): pass 1 = ``--register``, its
batches' reference constraints gathered; pass 2 = per fold of the sequences (sequence i in fold i mod FOLDS), the
references registered again with the *other* folds' constraints only and the fold's sequences localized on them
(no sequence's own constraints register the references it is scored on). Prints both passes and what the anchor
error is made of (the references' relative error as two batches use it vs the localizations' own).

``--fit`` refits the calibration of the estimate's covariance (``uncertainty.position_scale`` /
``rotation_scale``) on the written records (per claimed frame: the estimate's covariance, the references' term,
the true error): the smallest factors that bring every exact-reference scene's coverage to ≥ ``--fit-target``
(pooled ≥ 0.68), printed with each scene's coverage at them. Writes ``--out`` (JSON) and prints a markdown table.

    python bench/references.py                                      # every scene x variant, default config
    python bench/references.py --runs kitti00:noisy-sfm,tum-longoffice:exact
    python bench/references.py --fit bench/results/references.json
    python bench/references.py --with-use 2 --runs kitti02-street:noisy-sfm --out bench/results/with_use.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.bench.reference_variants import refit, run_one  # noqa: E402
from evaluation.bench.runner import fix_threads  # noqa: E402
from evaluation.bench.with_use import run_with_use  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
RUNS = [
    ("tum-notexture", "exact"), ("tum-rpy", "exact"), ("strecha-fountain", "exact"),
    ("tum-longoffice", "exact"), ("tum-longoffice", "noisy-ar"),
    ("strecha-herzjesus", "exact"), ("strecha-herzjesus", "noisy-sfm"),
    ("kitti00", "exact"), ("kitti00", "noisy-sfm"), ("kitti00", "noisy-gps"),
    ("kitti02-street", "exact"), ("kitti02-street", "noisy-sfm"), ("kitti02-street", "noisy-gps"),
]


def fmt(v: Any, nd: int = 2) -> str:
    return "–" if v is None else f"{v:.{nd}f}"


def print_table(runs: list[dict[str, Any]]) -> None:
    print("\n| scene / variant | claimed | R@(0.25 m, 2°) | R@(1 m, 5°) | median error | coverage pos / rot | "
          "sharpness pos / rot | > 3× stated | anchor median (p90) | s/batch |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s in runs:
        med = "–" if s["median_t_m"] is None else f"{s['median_t_m']:.3f} m / {s['median_r_deg']:.2f}°"
        anc = "–" if s["anchor_median_m"] is None else f"{s['anchor_median_m']:.3f} m ({s['anchor_p90_m']:.3f})"
        print(f"| {s['scene']} / {s['variant']} | {s['claimed']}/{s['frames']} | {fmt(s['recall_25cm_2deg'])} | "
              f"{fmt(s['recall_1m_5deg'])} | {med} | {fmt(s['coverage_position'])} / {fmt(s['coverage_rotation'])} | "
              f"{fmt(s['sharpness_position'])} / {fmt(s['sharpness_rotation'])} | {fmt(s['beyond_3x'], 3)} | "
              f"{anc} | {fmt(s['seconds_per_batch_median'])} |")


def print_with_use(s: dict[str, Any]) -> None:
    """One scene × variant of ``--with-use``: both passes, and the anchor's terms."""
    for p in ("pass1", "pass2"):
        r, a = s[p], s[p]["anchor_terms"]
        med = "–" if r["median_t_m"] is None else f"{r['median_t_m']:.3f} m / {r['median_r_deg']:.2f}°"
        print(f"{s['scene']} / {s['variant']} {p}: claimed {r['claimed']}/{r['frames']} median {med} cov "
              f"{fmt(r['coverage_position'])}/{fmt(r['coverage_rotation'])} >3x {fmt(r['beyond_3x'], 3)} anchor "
              f"{fmt(r['anchor_median_m'], 3)} ({fmt(r['anchor_p90_m'], 3)}) | terms over {a['pairs']} pairs: "
              f"references' relative {fmt(a['references_relative_median_m'], 3)} "
              f"({fmt(a['references_relative_p90_m'], 3)}), own {fmt(a['own_median_m'], 3)} "
              f"({fmt(a['own_p90_m'], 3)}), references larger in {fmt(a['share_references_dominate'])}; anchor over "
              f"the sequences both passes localized {fmt(r['anchor_common']['anchor_median_m'], 3)} "
              f"({r['anchor_common']['anchor_pairs']} pairs)", flush=True)
    folds = [(f["constraints"], round(f["reference_error_median_m"], 3), round(f["moved_median_m"], 3))
             for f in s["pass2"]["folds"]]
    print(f"   constraints per sequence {s['constraints_per_sequence']}; folds {folds} "
          "(constraints, references' error m, moved from pass 1 m); "
          f"registration s {[round(x, 1) for x in s['registration_seconds']]}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default=",".join(f"{s}:{v}" for s, v in RUNS), help="scene:variant,...")
    ap.add_argument("--config", default="default")
    ap.add_argument("--set", action="append", default=[], metavar="JSON", help="config overrides")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--register", action="store_true", help="register the references first (h18reg's module)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "references.json")
    ap.add_argument("--with-use", type=int, default=0, metavar="FOLDS",
                    help="pass 1 registered, pass 2 registered again with the other folds' batch constraints")
    ap.add_argument("--fit", type=Path, default=None, help="refit the calibration on this written JSON and exit")
    ap.add_argument("--fit-target", type=float, default=0.6)
    ap.add_argument("--records", action="store_true", help="keep the per-frame records (for --fit) in --out")
    args = ap.parse_args(argv)
    if args.fit is not None:
        runs = json.loads(args.fit.read_text())["runs"]
        res = refit(runs, args.fit_target)
        print(json.dumps({k: v for k, v in res.items() if not k.endswith("_table")}))
        for q in ("position", "rotation"):
            key = f"{q}_scale"
            if res[key] is not None:
                print(q, res[key], res[f"{q}_table"][res[key]])
        return 0
    fix_threads(2)
    overrides: dict = {}
    for s in args.set:
        from service.localization.config import _deep_merge

        overrides = _deep_merge(overrides, json.loads(s))
    runs = []
    for item in args.runs.split(","):
        scene, variant = item.split(":")
        sd = args.data / scene
        if not sd.is_dir():
            print(f"skip {scene}: {sd} absent", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        if args.with_use:
            s = run_with_use(sd, variant, args.with_use, args.config, overrides or None)
            s["wall_s"] = time.perf_counter() - t0
            runs.append(s)
            print_with_use(s)
            continue
        s = run_one(sd, variant, args.config, overrides or None, args.register)
        s["wall_s"] = time.perf_counter() - t0
        runs.append(s)
        print(f"{scene:18s} {variant:9s} claimed {s['claimed']}/{s['frames']} R25 {fmt(s['recall_25cm_2deg'])} "
              f"cov {fmt(s['coverage_position'])}/{fmt(s['coverage_rotation'])} sharp "
              f"{fmt(s['sharpness_position'])}/{fmt(s['sharpness_rotation'])} >3x {fmt(s['beyond_3x'], 3)} "
              f"anchor {fmt(s['anchor_median_m'], 3)} s/b {fmt(s['seconds_per_batch_median'])}", flush=True)
    if not args.records:
        for s in runs:
            s.pop("records", None)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"config": args.config, "overrides": overrides, "register": args.register,
                                    "machine_note": "shared 2-core VM; seconds in process, noisy", "runs": runs},
                                   indent=1, default=float))
    if not args.with_use:
        print_table(runs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
