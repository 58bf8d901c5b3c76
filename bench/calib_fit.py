"""Fit the stated-accuracy model's parameters pooled over the dev scenes, and check it leave-one-scene-out.

Reads ``bench/calib_dump.py``'s records (per claimed frame: its 68 % radii on a grid of effective pixel sigmas,
the bundle adjustment's RMS and robust a-posteriori sigmas, the processing scale, the true errors) and scores,
for each parameter set on a grid, what ``bench/accuracy.py`` would measure:

    sigma_eff = max(sigma_hat, floor_px / processing_scale)      (sigma_hat: robust or RMS, original pixels)
    stated    = scale x r68(BA covariance at sigma_eff)           (position and rotation)

Loss: squared distance of each scene's coverage (>= 10 claimed frames) from 0.68, position and rotation, plus a
count of violated targets (per scene coverage in [0.5, 0.9], sharpness <= 2, pooled in [0.6, 0.8]) that ranks
first. Leave-one-scene-out: fit on the other scenes, score the held-out one.

``--additive`` also scores models with terms that do not scale with the pixel noise, on the dump's per-frame BA
covariance blocks (``cov_grid``) and the batch alignment's covariance per unit reference-pose sigma
(``ref_unit``): ``Σ = scale² Σ_BA(sigma_eff) + σ_r² C_rot + σ_p² C_pos`` with ``sigma_eff = sqrt(max(sigma_hat,
floor)² + add²)`` (references' own rotation / position errors through the alignment; an additive keypoint noise),
every target counted (no scene exempt).

``--reference-sigma POS,ROT`` asks the converse per scene: with the BA covariance × POS / ROT (where
tum-notexture is covered), the smallest reference-pose sigmas (rotation first, from the rotation coverage; then
position, given it) that bring the scene's coverage to 0.68 — how much of its error a per-dataset reference /
ground-truth term would have to carry.

``--fragility`` draws, per scene, the errors a *perfectly calibrated* model would make if every frame of a batch
shared one error (as the dev scenes' batches nearly do): one draw per batch from its middle frame's stated
covariance (scaled so that its 68 % radius is the stated one), each frame covered when the draw is within its
own stated radius; it prints how often the scene's coverage lands in [0.5, 0.9] — what a per-scene bound can
say with that many batches.

    python bench/calib_fit.py bench/out/calib_dump.json [--additive] [--reference-sigma 1.5,1.8] [--fragility]
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

SIGMA_GRID = np.geomspace(0.03, 6.0, 41)  # as bench/calib_dump.py
FLOORS = [0.1, 0.2, 0.3, 0.4, 0.5]
SCALES = [round(x, 2) for x in np.arange(1.2, 3.01, 0.1)]


class Data:
    def __init__(self, recs: list[dict]) -> None:
        self.scene = np.array([r["scene"] for r in recs])
        self.scenes = list(dict.fromkeys(self.scene))
        self.t = np.array([r["t_err_m"] for r in recs])
        self.e = np.array([r["r_err_deg"] for r in recs])
        self.grid = np.log(np.array([r["radii_grid"] for r in recs]))  # (n, S, 2)
        self.s_rms = np.array([r["sigma_raw_px"] for r in recs])
        self.s_rob = np.array([r["sigma_robust_px"] for r in recs])
        self.pscale = np.array([r["processing_scale"] for r in recs])

    def radii(self, robust: bool, floor: float) -> np.ndarray:
        """(n, 2) unscaled 68 % radii [m, deg] at the effective sigma of each frame."""
        s = np.maximum(self.s_rob if robust else self.s_rms, floor / self.pscale)
        x = np.log(s)
        lg = np.log(SIGMA_GRID)
        return np.exp(np.stack([[np.interp(x[i], lg, self.grid[i, :, j]) for j in range(2)]
                                for i in range(len(x))]))


def scene_stats(d: Data, stated: np.ndarray, scene: str) -> dict[str, float]:
    m = d.scene == scene
    return {"n": int(m.sum()), "cov_p": float(np.mean(d.t[m] <= stated[m, 0])),
            "cov_r": float(np.mean(d.e[m] <= stated[m, 1])),
            "sharp_p": float(np.median(stated[m, 0]) / np.percentile(d.t[m], 68)),
            "sharp_r": float(np.median(stated[m, 1]) / np.percentile(d.e[m], 68))}


def evaluate(d: Data, stated: np.ndarray, scenes: list[str]) -> tuple[int, float, dict]:
    bad, loss, per = 0, 0.0, {}
    for s in scenes:
        st = scene_stats(d, stated, s)
        per[s] = st
        if st["n"] >= 10:
            loss += (st["cov_p"] - 0.68) ** 2 + (st["cov_r"] - 0.68) ** 2
            bad += not (0.5 <= st["cov_p"] <= 0.9 and 0.5 <= st["cov_r"] <= 0.9)
        bad += not (st["sharp_p"] <= 2 and st["sharp_r"] <= 2)
    m = np.isin(d.scene, scenes)
    cp, cr = float(np.mean(d.t[m] <= stated[m, 0])), float(np.mean(d.e[m] <= stated[m, 1]))
    bad += not (0.6 <= cp <= 0.8 and 0.6 <= cr <= 0.8)
    per["pooled"] = {"cov_p": cp, "cov_r": cr}
    return bad, loss, per


def fit(d: Data, scenes: list[str], robust_opts=(True, False)) -> tuple[tuple, tuple, dict]:
    best = None
    for robust, floor in itertools.product(robust_opts, FLOORS):
        r = d.radii(robust, floor)
        for sp, sr in itertools.product(SCALES, SCALES):
            stated = r * np.array([sp, sr])
            bad, loss, per = evaluate(d, stated, scenes)
            key = (bad, loss)
            if best is None or key < best[0]:
                best = (key, (robust, floor, sp, sr), per)
    assert best is not None
    return best


_Z2 = np.random.default_rng(68).standard_normal((4000, 3)) ** 2


def _r68(C: np.ndarray) -> np.ndarray:
    """(n,) 68 % radii of the norm of x ~ N(0, C_i), C (n, 3, 3)."""
    lam = np.clip(np.linalg.eigvalsh(0.5 * (C + np.swapaxes(C, 1, 2))), 0, None)
    return np.sqrt(np.quantile(_Z2 @ lam.T, 0.68, axis=0))


def ba_blocks(recs: list[dict], d: Data, floor: float = 0.1, add: float = 0.0) -> np.ndarray:
    """(n, 2, 3, 3) BA covariance blocks [position (m²), rotation (rad²)] of every frame at its effective pixel
    sigma ``sqrt(max(sigma_robust, floor)² + add²)`` (detector px over the processing scale), interpolated
    log-linearly between the dump's ``cov_grid`` entries."""
    lg = np.log(SIGMA_GRID)
    s = np.sqrt(np.maximum(d.s_rob, floor / d.pscale) ** 2 + (add / d.pscale) ** 2)
    j = np.clip(np.searchsorted(lg, np.log(s)) - 1, 0, len(lg) - 2)
    w = ((np.log(s) - lg[j]) / (lg[j + 1] - lg[j]))[:, None, None, None]
    blk = [np.array([r["cov_grid"][k] for r, k in zip(recs, j + o, strict=True)]) for o in (0, 1)]
    return (1 - w) * blk[0] + w * blk[1]


def additive_fit(recs: list[dict], d: Data, floor: float = 0.1) -> list[dict]:
    """Best scale per quantity for each (σ_r deg, σ_p m, additive px) on a grid; sorted by (violations, loss).
    Position and rotation are scored separately (their targets are), violations summed."""
    c_rot = np.array([r["ref_unit"][0] for r in recs])
    c_pos = np.array([r["ref_unit"][1] for r in recs])
    out = []
    for add in (0.0, 0.1, 0.2, 0.3):
        ba = ba_blocks(recs, d, floor, add)  # (n, 2, 3, 3): position, rotation blocks
        for sr, sp in itertools.product((0.0, 0.01, 0.02, 0.05, 0.1), (0.0, 0.002, 0.005, 0.01)):
            srad = np.radians(sr)
            best = []
            for q, err, sl, conv in ((0, d.t, slice(3, 6), 1.0), (1, d.e, slice(0, 3), np.degrees(1.0))):
                extra = srad**2 * c_rot[:, sl, sl] + sp**2 * c_pos[:, sl, sl]
                cands = []
                for k in np.arange(0.8, 3.61, 0.1):
                    st = conv * _r68(k**2 * ba[:, q] + extra)
                    bad, loss = 0, 0.0
                    per = {}
                    for sc in d.scenes:
                        m = d.scene == sc
                        cov = float(np.mean(err[m] <= st[m]))
                        sharp = float(np.median(st[m]) / np.percentile(err[m], 68))
                        per[sc] = (round(cov, 2), round(sharp, 2))
                        if m.sum() >= 10:
                            bad += not 0.5 <= cov <= 0.9
                            loss += (cov - 0.68) ** 2
                        bad += not sharp <= 2
                    pooled = float(np.mean(err <= st))
                    bad += not 0.6 <= pooled <= 0.8
                    cands.append((bad, loss, round(float(k), 2), per))
                best.append(min(cands, key=lambda c: c[:2]))
            out.append({"add_px": add, "ref_rot_deg": sr, "ref_pos_m": sp, "violations": best[0][0] + best[1][0],
                        "loss": best[0][1] + best[1][1], "position_scale": best[0][2], "rotation_scale": best[1][2],
                        "per_scene_pos": best[0][3], "per_scene_rot": best[1][3]})
    return sorted(out, key=lambda o: (o["violations"], o["loss"]))


REF_ROT_DEG = [0.0, 0.01, 0.02, 0.05, 0.07, 0.1, 0.15, 0.2, 0.3, 0.5, 0.7, 1.0]
REF_POS_M = [0.0, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1]


def reference_sigma_needed(recs: list[dict], d: Data, kp: float, kr: float, floor: float = 0.1) -> dict[str, dict]:
    """Per scene: with Σ = k² Σ_BA + σ_r² C_rot + σ_p² C_pos, the smallest grid σ_r (deg) whose rotation coverage
    reaches 0.68, then the smallest σ_p (m) whose position coverage does; None when the grid does not reach it."""
    ba = ba_blocks(recs, d, floor)
    c_rot = np.array([r["ref_unit"][0] for r in recs])
    c_pos = np.array([r["ref_unit"][1] for r in recs])
    dist = np.array([r.get("dist_ref_m", np.nan) for r in recs], dtype=float)
    out: dict[str, dict] = {}
    for sc in d.scenes:
        m = d.scene == sc
        row: dict = {"n": int(m.sum()), "dist_ref_m_p10_50_90": [round(float(x), 2) for x in np.nanpercentile(
            dist[m], [10, 50, 90])] if np.isfinite(dist[m]).any() else None}
        sr = None
        for x in REF_ROT_DEG:
            st = np.degrees(_r68(kr**2 * ba[m][:, 1] + np.radians(x) ** 2 * c_rot[m][:, :3, :3]))
            if np.mean(d.e[m] <= st) >= 0.68:
                sr, row["cov_r"] = x, round(float(np.mean(d.e[m] <= st)), 2)
                break
        row["ref_rot_deg"] = sr
        for x in REF_POS_M if sr is not None else []:
            st = _r68(kp**2 * ba[m][:, 0] + np.radians(sr) ** 2 * c_rot[m][:, 3:, 3:] + x**2 * c_pos[m][:, 3:, 3:])
            if np.mean(d.t[m] <= st) >= 0.68:
                row["ref_pos_m"], row["cov_p"] = x, round(float(np.mean(d.t[m] <= st)), 2)
                row["sharp_p"] = round(float(np.median(st) / np.percentile(d.t[m], 68)), 2)
                break
        out[sc] = row
    return out


def coverage_fragility(recs: list[dict], draws: int = 20000, seed: int = 0) -> dict[str, dict]:
    """Per scene with >= 10 claims: P(coverage in [0.5, 0.9]) for position, rotation and both, under a perfectly
    calibrated model whose frames share one error per batch (see ``--fragility``)."""
    rng = np.random.default_rng(seed)
    out: dict[str, dict] = {}
    for sc in dict.fromkeys(r["scene"] for r in recs):
        batches: dict[str, list[dict]] = {}
        for r in recs:
            if r["scene"] == sc:
                batches.setdefault(r["query_id"], []).append(r)
        n = sum(len(b) for b in batches.values())
        if n < 10:
            continue
        cov = []
        for sl, key, conv in ((slice(3, 6), "acc_m", 1.0), (slice(0, 3), "acc_deg", float(np.degrees(1.0)))):
            hits = np.zeros(draws)
            for rs in batches.values():
                mid = rs[len(rs) // 2]
                L = np.linalg.cholesky(np.array(mid["cov"])[sl, sl] + 1e-18 * np.eye(3)) * conv
                r68 = np.quantile(np.linalg.norm(rng.standard_normal((draws, 3)) @ L.T, axis=1), 0.68)
                x = np.linalg.norm(rng.standard_normal((draws, 3)) @ L.T, axis=1) * (mid[key] / r68)
                hits += (x[:, None] <= np.array([r[key] for r in rs])[None, :]).sum(axis=1)
            cov.append(hits / n)
        inb = [(c >= 0.5) & (c <= 0.9) for c in cov]
        # how far the assumption holds: per batch, RMS scatter of the true error vectors about their mean over
        # the norm of the mean (0 = one shared error), median over batches
        shared = []
        for key in ("dt_cam", "dr_cam"):
            ratios = []
            for rs in batches.values():
                e = np.array([r[key] for r in rs])
                ratios.append(float(np.sqrt(np.mean(np.sum((e - e.mean(0)) ** 2, axis=1))) / max(
                    float(np.linalg.norm(e.mean(0))), 1e-12)))
            shared.append(round(float(np.median(ratios)), 2))
        out[sc] = {"batches": len(batches), "claims": n, "p_pos": round(float(inb[0].mean()), 2),
                   "p_rot": round(float(inb[1].mean()), 2), "p_both": round(float((inb[0] & inb[1]).mean()), 2),
                   "scatter_over_shared_pos_rot": shared}
    return out


def fmt(st: dict) -> str:
    s = f"{st['cov_p']:.2f} / {st['cov_r']:.2f}"
    return s + (f" ({st['sharp_p']:.2f} / {st['sharp_r']:.2f})" if "sharp_p" in st else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dump", type=Path, nargs="?", default=Path("bench/out/calib_dump.json"))
    ap.add_argument("--out", type=Path, default=Path("bench/out/calib_fit.json"))
    ap.add_argument("--additive", action="store_true", help="also score additive (non-pixel) error terms")
    ap.add_argument("--fragility", action="store_true",
                    help="how often a perfectly calibrated model meets each scene's [0.5, 0.9] bound")
    ap.add_argument("--reference-sigma", default=None, metavar="POS,ROT",
                    help="per scene, the reference-pose sigmas needed on top of the BA covariance x POS / ROT")
    args = ap.parse_args(argv)
    recs = json.loads(args.dump.read_text())
    d = Data(recs)
    out: dict = {}
    key, params, per = fit(d, d.scenes)
    print(f"pooled fit: robust={params[0]} floor={params[1]} px (detector) position_scale={params[2]} "
          f"rotation_scale={params[3]}; violated targets {key[0]}, loss {key[1]:.3f}")
    for s in [*d.scenes, "pooled"]:
        print(f"  {s:18s} coverage pos / rot (sharpness) {fmt(per[s])}")
    out["pooled_fit"] = {"params": params, "violations": key[0], "per_scene": per}
    key1, params1, per1 = fit(d, d.scenes, robust_opts=(False,))
    print(f"same fit with the RMS sigma: floor={params1[1]} scales {params1[2]}/{params1[3]}, violated {key1[0]}")
    out["rms_fit"] = {"params": params1, "violations": key1[0], "per_scene": per1}
    print("\nleave-one-scene-out (fit on the others, score the held-out scene):")
    print("| held out | fitted (robust, floor px, pos scale, rot scale) | held-out coverage pos / rot (sharpness) |")
    print("|---|---|---|")
    loso = {}
    for h in d.scenes:
        others = [s for s in d.scenes if s != h]
        _, p, _ = fit(d, others, robust_opts=(params[0],))  # the pooled fit's sigma
        stated = d.radii(p[0], p[1]) * np.array([p[2], p[3]])
        st = scene_stats(d, stated, h)
        loso[h] = {"params": p, **st}
        print(f"| {h} | {p[1]}, {p[2]}, {p[3]} | {fmt(st)} (n = {st['n']}) |")
    out["leave_one_scene_out"] = loso
    if args.additive:
        add = additive_fit(recs, d)
        print("\nadditive terms (best 5; per scene: coverage, sharpness):")
        for o in add[:5]:
            print(f"  add {o['add_px']} px, reference {o['ref_rot_deg']} deg / {o['ref_pos_m']} m: "
                  f"x {o['position_scale']} / {o['rotation_scale']}, violated {o['violations']}, loss {o['loss']:.3f}")
            for sc in d.scenes:
                print(f"    {sc:18s} pos {o['per_scene_pos'][sc]} rot {o['per_scene_rot'][sc]}")
        out["additive"] = add[:20]
    if args.reference_sigma:
        kp, kr = (float(x) for x in args.reference_sigma.split(","))
        need = reference_sigma_needed(recs, d, kp, kr)
        print(f"\nreference-pose sigmas each scene needs on top of the BA covariance x {kp} / {kr}:")
        print("| scene | distance query - reference used (p10 / 50 / 90, m) | rotation sigma (deg) | + position "
              "sigma (m) | coverage pos / rot then |")
        print("|---|---|---|---|---|")
        for sc, r in need.items():
            print(f"| {sc} | {r['dist_ref_m_p10_50_90']} | {r['ref_rot_deg']} | {r.get('ref_pos_m')} | "
                  f"{r.get('cov_p')} / {r.get('cov_r')} |")
        out["reference_sigma_needed"] = {"ba_scales": [kp, kr], "per_scene": need}
    if args.fragility:
        frag = coverage_fragility(recs)
        print("\nP(coverage in [0.5, 0.9]) of a perfectly calibrated model, one shared error per batch:")
        print("| scene | batches / claims | scatter / shared error pos, rot | position | rotation | both |")
        print("|---|---|---|---|---|---|")
        for sc, f in frag.items():
            sp, sr = f["scatter_over_shared_pos_rot"]
            print(f"| {sc} | {f['batches']} / {f['claims']} | {sp}, {sr} | {f['p_pos']} | {f['p_rot']} | "
                  f"{f['p_both']} |")
        out["fragility"] = frag
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
