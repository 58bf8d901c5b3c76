"""What the estimate's covariance misses, per scene (issue 18 §1): batch-common vs per-frame error, and which
calibration factors each scene alone would accept.

Reads the per-frame records of ``bench/references.py --records`` (default config, in process; per claimed frame
the estimate's (6, 6) covariance ``cov`` [rotation (rad), translation (m)], camera frame, uncalibrated; the
references' term ``ref_cov``, same tangent space; the true error, its vectors ``dt_world`` (m) / ``dr_world``
(rotation vector, rad) in world axes; the frame's own inliers and status) and prints / writes per scene:

- **common / scatter**: the median over batches of the norm of the batch's mean error vector (what every frame of
  a batch shares: the alignment's error) and of the RMS deviation from it (per-frame error), position / rotation;
- **z**: the median of true error / the estimate's own 68 % radius (unscaled, references exact), for frames with
  own support (``localized``) and frames placed through the VIO (``propagated``);
- **accepted factors**: the range of one factor ``k`` on the estimate's covariance (``k² Σ_est + Σ_references``,
  the shipped model with ``position_scale = rotation_scale = k``) for which that scene alone has coverage of the
  stated 68 % radius in [0.6, 0.8] and sharpness (median stated radius / 68th percentile of the error) ≤ 1.3;
  ``-`` where no ``k`` in [0.5, 4] does;
- **two-factor fit**: the pair (estimate factor, references' factor) that minimises the summed violation of those
  bounds over the exact-reference scenes, and each scene's coverage / sharpness at it;
- **truth in quadrature**: the same at the shipped factors with the truth's stated sigma (``--truth-sigma``
  SCENE=M,DEG) added to the stated covariance, i.e. scoring ``est − truth`` as if the truth's error were
  independent of the references' (bench/README.md, session 9, says when that is honest).

    python bench/references.py --runs kitti00:exact,... --records --out /tmp/records.json
    python bench/calib_batch.py /tmp/records.json --out bench/results/calib_batch.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.localization.uncertainty import UncertaintyConfig, radius  # noqa: E402

FACTORS = np.round(np.arange(0.5, 4.001, 0.1), 2)
COVERAGE_BOUNDS = (0.6, 0.8)
MAX_SHARPNESS = 1.3


def scene_arrays(run: dict[str, Any]) -> dict[str, np.ndarray]:
    """(N, 6, 6) estimate and references' covariances, (N,) errors (m, deg) of one run's claimed frames."""
    recs = [r for r in run["records"] if r["cov"] is not None]
    return {
        "C": np.array([r["cov"] for r in recs]).reshape(-1, 6, 6),
        "R": np.array([r["ref_cov"] if r["ref_cov"] is not None else np.zeros((6, 6)) for r in recs]).reshape(-1, 6, 6),
        "t": np.array([r["t_err_m"] for r in recs]),
        "r": np.array([r["r_err_deg"] for r in recs]),
        "loc": np.array([r.get("status") == "localized" for r in recs], bool),
    } | common_arrays(recs)


def common_arrays(recs: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Per source of ``uncertainty.batch_common`` recorded (``measure``): ``B_<source>`` (N, 6, 6) the frame's
    camera-frame between-groups term (zero where its batch had fewer than two sub-solutions) and ``K_<source>``
    (N,) the number of sub-solutions (1 there)."""
    out: dict[str, np.ndarray] = {}
    for src in ("frames", "references"):
        if not all(src in (r.get("common") or {}) for r in recs):
            continue
        cams = [r["common"][src]["cam"] for r in recs]
        out[f"B_{src}"] = np.array([np.zeros((6, 6)) if c is None else np.asarray(c) for c in cams]).reshape(-1, 6, 6)
        out[f"K_{src}"] = np.array(
            [max(r["common"][src]["K"], 1) if c is not None else 1 for r, c in zip(recs, cams, strict=True)], float
        )
    return out


def radii(C: np.ndarray, R: np.ndarray, k_est: float, k_ref: float, extra: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) stated 68 % radii (m, deg) of ``k_est² C + k_ref² R (+ extra)``, per frame."""
    out = np.empty((len(C), 2))
    for i, (c, r) in enumerate(zip(C, R, strict=True)):
        s = k_est**2 * c + k_ref**2 * r + (0 if extra is None else extra)
        out[i] = radius(s[3:, 3:]), np.degrees(radius(s[:3, :3]))
    return out


def shipped_radii(x: dict[str, np.ndarray], unc: UncertaintyConfig, extra: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) radii of the shipped model (``position_scale`` on the position, ``rotation_scale`` on the rotation)."""
    return np.column_stack(
        [
            radii(x["C"], x["R"], unc.position_scale, 1.0, extra)[:, 0],
            radii(x["C"], x["R"], unc.rotation_scale, 1.0, extra)[:, 1],
        ]
    )


def scores(a: np.ndarray, t: np.ndarray, r: np.ndarray) -> tuple[float, float, float, float]:
    """(coverage pos, coverage rot, sharpness pos, sharpness rot) of radii ``a`` (N, 2) for errors ``t``, ``r``."""
    return (
        float(np.mean(t <= a[:, 0])),
        float(np.mean(r <= a[:, 1])),
        float(np.median(a[:, 0]) / max(np.percentile(t, 68), 1e-12)),
        float(np.median(a[:, 1]) / max(np.percentile(r, 68), 1e-12)),
    )


def violation(cov: float, sharp: float) -> float:
    """How far (coverage, sharpness) lies outside [0.6, 0.8] x (0, 1.3] (0 inside)."""
    lo, hi = COVERAGE_BOUNDS
    return max(0.0, lo - cov) + max(0.0, cov - hi) + max(0.0, sharp - MAX_SHARPNESS)


def batch_split(run: dict[str, Any]) -> dict[str, float]:
    """Median over batches of the common error (norm of the mean vector) and the per-frame scatter (RMS about it),
    position (m) and rotation (deg)."""
    by_batch: dict[str, list[dict[str, Any]]] = {}
    for rec in run["records"]:
        by_batch.setdefault(rec["query_id"], []).append(rec)
    out: dict[str, list[float]] = {"common_m": [], "scatter_m": [], "common_deg": [], "scatter_deg": []}
    for recs in by_batch.values():
        for key, unit, f in (("dt_world", "m", 1.0), ("dr_world", "deg", float(np.degrees(1.0)))):
            v = np.array([rec[key] for rec in recs]) * f
            m = v.mean(axis=0)
            out[f"common_{unit}"].append(float(np.linalg.norm(m)))
            out[f"scatter_{unit}"].append(float(np.sqrt(np.mean(np.sum((v - m) ** 2, axis=1)))))
    return {k: float(np.median(v)) for k, v in out.items()} | {"batches": len(by_batch)}


def accepted_range(x: dict[str, np.ndarray]) -> dict[str, list[float] | None]:
    """The factors ``k`` (estimate's covariance, references' term unscaled) this scene alone accepts."""
    ok: dict[str, list[float]] = {"position": [], "rotation": []}
    for k in FACTORS:
        cp, cr, sp, sr = scores(radii(x["C"], x["R"], float(k), 1.0), x["t"], x["r"])
        if violation(cp, sp) == 0:
            ok["position"].append(float(k))
        if violation(cr, sr) == 0:
            ok["rotation"].append(float(k))
    return {q: [min(v), max(v)] if v else None for q, v in ok.items()}


def two_factor_fit(arrays: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """Per quantity, the (estimate, references) factor pair with the least summed violation over the scenes."""
    table = {}
    for ke in np.round(np.arange(1.0, 2.501, 0.1), 2):
        for kr in (0.0, 0.5, 1.0, 1.5, 2.0):
            table[(float(ke), kr)] = {
                s: scores(radii(x["C"], x["R"], float(ke), kr), x["t"], x["r"]) for s, x in arrays.items()
            }
    out: dict[str, Any] = {}
    for q, name in enumerate(("position", "rotation")):
        bad = {key: sum(violation(v[q], v[2 + q]) for v in per.values()) for key, per in table.items()}
        (ke, kr) = min(bad, key=lambda key: bad[key])
        out[name] = {
            "estimate_factor": ke,
            "references_factor": kr,
            "violation": round(bad[(ke, kr)], 3),
            "coverage_sharpness": {s: [round(v[q], 3), round(v[2 + q], 3)] for s, v in table[(ke, kr)].items()},
        }
    return out


def beyond_3x(a: np.ndarray, t: np.ndarray, r: np.ndarray) -> float:
    """Share of claims whose position or rotation error exceeds 3x its stated radius ``a`` (N, 2)."""
    return float(np.mean((t > 3 * a[:, 0]) | (r > 3 * a[:, 1])))


def common_variants(x: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The estimate covariances ``C + B`` (and ``C + B / K``) per recorded source of the batch-common term."""
    out = {"none": x["C"]}
    for src in ("frames", "references"):
        if f"B_{src}" in x:
            out[src] = x["C"] + x[f"B_{src}"]
            out[f"{src}/K"] = x["C"] + x[f"B_{src}"] / x[f"K_{src}"][:, None, None]
    return out


def common_fit(arrays: dict[str, dict[str, np.ndarray]], exact: list[str]) -> dict[str, Any]:
    """Per variant of the batch-common term (``common_variants``): the one (position, rotation) factor pair, the
    same for every scene, with the least summed violation over the ``exact`` scenes (``FACTORS``), and every
    run's coverage / sharpness / share beyond 3x at it and at the factors (1, 1)."""
    variants = sorted(set.intersection(*(set(common_variants(x)) for x in arrays.values())))
    out: dict[str, Any] = {}
    for v in variants:
        Cs = {s: common_variants(x)[v] for s, x in arrays.items()}
        per_k = {float(k): {s: radii(Cs[s], x["R"], float(k), 1.0) for s, x in arrays.items()} for k in FACTORS}
        best = []
        for q in (0, 1):
            bad = {
                k: sum(
                    violation(*(lambda sc: (sc[q], sc[2 + q]))(scores(a[s], arrays[s]["t"], arrays[s]["r"])))
                    for s in exact
                )
                for k, a in per_k.items()
            }
            best.append(min(bad, key=lambda k: (bad[k], k)))
        res: dict[str, Any] = {"factors": best}
        for lab, (kp, kr) in (("fitted", best), ("unit", (1.0, 1.0))):
            rows = {}
            for s, x in arrays.items():
                a = np.column_stack([per_k[kp][s][:, 0], per_k[kr][s][:, 1]])
                rows[s] = [round(val, 3) for val in (*scores(a, x["t"], x["r"]), beyond_3x(a, x["t"], x["r"]))]
            res[lab] = rows
        out[v] = res
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("records", type=Path, help="bench/references.py --records output")
    ap.add_argument(
        "--truth-sigma",
        action="append",
        default=["kitti00=0.02,0.1", "kitti02-street=0.02,0.1"],
        metavar="SCENE=M,DEG",
        help="the truth's stated 1-sigma per axis (for the quadrature check)",
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    runs = [
        r
        for r in json.loads(args.records.read_text())["runs"]
        if r["claimed"] and "dt_world" in (r["records"][0] if r["records"] else {})
    ]
    unc = UncertaintyConfig()
    truth = {s.split("=")[0]: [float(v) for v in s.split("=")[1].split(",")] for s in args.truth_sigma}
    rows, exact = [], {}
    for run in runs:
        name = f"{run['scene']}/{run['variant']}"
        x = scene_arrays(run)
        if run["variant"] == "exact":
            exact[name] = x
        z = np.column_stack([x["t"], x["r"]]) / radii(x["C"], np.zeros_like(x["R"]), 1.0, 0.0)
        row: dict[str, Any] = {"run": name, "claimed": len(x["t"]), **batch_split(run)}
        for lab, m in (("localized", x["loc"]), ("propagated", ~x["loc"])):
            row[f"z_{lab}"] = (
                [round(float(np.median(z[m, 0])), 2), round(float(np.median(z[m, 1])), 2)] if m.any() else None
            )
            row[f"frames_{lab}"] = int(m.sum())
        row["shipped"] = [round(v, 3) for v in scores(shipped_radii(x, unc), x["t"], x["r"])]
        row["accepted_factors"] = accepted_range(x)
        if run["scene"] in truth:
            m_, deg = truth[run["scene"]]
            G = np.diag([np.radians(deg) ** 2] * 3 + [m_**2] * 3)
            a = shipped_radii(x, unc, G)
            row["truth_in_quadrature"] = [round(v, 3) for v in scores(a, x["t"], x["r"])]
        rows.append(row)
        print(json.dumps(row), flush=True)
    fit = two_factor_fit(exact) if exact else {}
    print(json.dumps(fit))
    every = {f"{r['scene']}/{r['variant']}": scene_arrays(r) for r in runs}
    common = common_fit(every, list(exact)) if exact else {}
    for v, res in common.items():
        print(f"batch_common {v}: factors {res['factors']}")
        for s in every:
            print(f"  {s:34s} fitted (cov p/r, sharp p/r, >3x) {res['fitted'][s]}   at 1.0 {res['unit'][s]}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps(
                {"records": str(args.records), "scenes": rows, "two_factor_fit": fit, "batch_common": common}, indent=1
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
