"""Retrieval quality of candidate selection on the dev scenes (``../shared/data/*``).

For every query frame of every scene the "correct" reference is the one it shares the most **verified
correspondences** with: SIFT matches (RootSIFT, mutual NN + ratio) that agree with the *ground-truth* relative
pose — Sampson distance to the GT epipolar geometry < 8 px, or, for the near-pure rotations of TUM, transfer
error of the GT infinite homography K_r R K_q^-1 < 15 px (loose because the GT poses are good to a few tenths of
a degree only). ``groundtruth.txt`` is read here for scoring only. Frames with fewer than ``--min-covis``
verified correspondences to every reference are left out (counted). A second, pose-only definition (nearest
reference camera centre among those with viewing directions within 60 deg) is reported for comparison (its
agreement with the first).

Metrics per variant and scene: recall@1/@3 (the best reference is among the top 1/3), usable@1 (the top-1 has
at least half the best's verified correspondences), mean rank of the best reference (1 = first), pooled@1 (the
best reference is in the union of the per-frame top-1 of the frame's batch: what a K=1 pipeline pools), and
time per query frame (global description + search + re-ranking matches; re-ranking match times are the
measured times of computing those matches, which the bench memoises across variants). Features are cached
under ``--cache``; extraction time is reported separately (the pipeline extracts query features anyway).

    python bench/retrieval.py --out bench/out/retrieval.json [--markdown] [--backends sift,xfeat,aliked]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.geometry import Rigid3, skew  # noqa: E402
from service.localization.features.base import FeatureBackend, Features, Matches  # noqa: E402
from service.localization.features.registry import available_backends, get_backend  # noqa: E402
from service.localization.io.scene import Scene, load_groundtruth, load_image, load_scene  # noqa: E402
from service.localization.retrieval.config import RetrievalConfig  # noqa: E402
from service.localization.retrieval.index import ReferenceIndex  # noqa: E402
from service.localization.retrieval.retriever import Retriever  # noqa: E402
from service.localization.types import PositionPrior  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data"
SCENES = ["kitti00", "strecha-fountain", "strecha-herzjesus", "tum-longoffice", "tum-rpy"]

# name -> RetrievalConfig overrides (method "global" and k = all references are set by the bench unless given;
# "_prior_sigma_m": simulate a geolocation prior = GT camera centre + N(0, sigma^2) per axis, radius 2 sigma)
VARIANTS: dict[str, dict[str, Any]] = {
    "vlad32": {"descriptor": "vlad", "vocab_size": 32},
    "vlad64": {"descriptor": "vlad", "vocab_size": 64},
    "vlad128": {"descriptor": "vlad", "vocab_size": 128},
    "bow256": {"descriptor": "bow", "vocab_size": 256},
    "bow512": {"descriptor": "bow", "vocab_size": 512},
    "bow1024": {"descriptor": "bow", "vocab_size": 1024},
    "bow2048": {"descriptor": "bow", "vocab_size": 2048},
    "bow1024-nosqrt": {"descriptor": "bow", "vocab_size": 1024, "power": 1.0},
    "bow1024-soft3": {"descriptor": "bow", "vocab_size": 1024, "bow_assign": 3},
    "vlad128+rerank5": {"descriptor": "vlad", "vocab_size": 128, "rerank": True, "rerank_top": 5},
    "bow1024+rerank5": {"descriptor": "bow", "vocab_size": 1024, "rerank": True, "rerank_top": 5},
    "bow1024+rerank5-raw": {"descriptor": "bow", "vocab_size": 1024, "rerank": True, "rerank_top": 5,
                            "rerank_verify": False},
    "rerank-all": {"descriptor": "bow", "vocab_size": 1024, "rerank": True, "rerank_top": 1000},
    "prior5m+bow1024": {"method": "prior+global", "descriptor": "bow", "vocab_size": 1024, "_prior_sigma_m": 5.0},
    "prior-oracle": {"method": "prior"},  # nearest reference camera to the GT position (perfect prior)
}


# ---------------------------------------------------------------------------------------------- ground truth


def verified_count(qf: Features, rf: Features, m: Matches, K_q: np.ndarray, K_r: np.ndarray,
                   q_cfw: Rigid3, r_cfw: Rigid3, epi_px: float = 8.0, rot_px: float = 15.0) -> int:
    """Matches consistent with the GT relative pose (epipolar Sampson or infinite-homography transfer)."""
    if len(m) == 0:
        return 0
    r_from_q = r_cfw @ q_cfw.inverse()
    x0 = np.c_[qf.keypoints[m.indices[:, 0]].astype(np.float64), np.ones(len(m))]  # (M, 3) pixels, query
    x1 = np.c_[rf.keypoints[m.indices[:, 1]].astype(np.float64), np.ones(len(m))]  # (M, 3) pixels, reference
    Kq_inv, Kr_inv = np.linalg.inv(K_q), np.linalg.inv(K_r)
    ok = np.zeros(len(m), bool)
    tn = np.linalg.norm(r_from_q.t)
    if tn > 1e-9:
        F = Kr_inv.T @ skew(r_from_q.t / tn) @ r_from_q.R @ Kq_inv
        Fx0 = x0 @ F.T
        Ftx1 = x1 @ F
        num = np.einsum("ij,ij->i", x1, Fx0) ** 2
        den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
        ok |= num / np.maximum(den, 1e-12) < epi_px**2
    Hinf = K_r @ r_from_q.R @ Kq_inv
    p = x0 @ Hinf.T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(p[:, :2] / p[:, 2:3] - x1[:, :2], axis=1)
    ok |= (p[:, 2] > 0) & (err < rot_px)
    return int(ok.sum())


def pose_gt_best(q_cfw: Rigid3, refs: dict[str, Rigid3], max_angle_deg: float = 60.0) -> str | None:
    """Nearest reference camera centre among those whose viewing direction is within ``max_angle_deg``."""
    cq, dq = q_cfw.inverse().t, q_cfw.R[2]
    best, best_d = None, np.inf
    for rid, r in refs.items():
        ang = np.degrees(np.arccos(np.clip(float(dq @ r.R[2]), -1, 1)))
        d = float(np.linalg.norm(r.inverse().t - cq))
        if ang <= max_angle_deg and d < best_d:
            best, best_d = rid, d
    return best


# ---------------------------------------------------------------------------------------------- features


class FeatureCache:
    """Features per (scene, backend key, image), cached as .npz files."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.extract_s: list[float] = []

    def get(self, scene: Scene, backend: FeatureBackend, name: str) -> Features:
        path = self.root / scene.root.name / backend.key / (name.replace("/", "__") + ".npz")
        if path.exists():
            return Features.from_bytes(path.read_bytes())
        img = load_image(scene.root / name)
        t0 = time.perf_counter()
        f = backend.extract(img)
        self.extract_s.append(time.perf_counter() - t0)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(f.to_bytes())
        return f


class MemoMatcher:
    """A backend's matcher memoised per (query, reference) pair; ``charged`` sums the time the pairs cost."""

    def __init__(self, backend: FeatureBackend, names: dict[int, str], store: Path | None = None) -> None:
        self.backend = backend
        self.names = names  # id(Features) -> image name
        self.memo: dict[tuple[str, str], tuple[Matches, float]] = {}
        self.charged = 0.0
        self.store = store
        if store is not None and store.exists():
            with np.load(store, allow_pickle=False) as z:
                pairs = json.loads(bytes(z["pairs"]).decode())
                for i, (a, b, dt) in enumerate(pairs):
                    self.memo[(a, b)] = (Matches(z[f"i{i}"], z[f"s{i}"]), float(dt))

    def save(self) -> None:
        """Write the memo to ``store`` (matches + the seconds each took), so reruns skip the matching."""
        if self.store is None:
            return
        arrays: dict[str, np.ndarray] = {}
        pairs = []
        for i, ((a, b), (m, dt)) in enumerate(self.memo.items()):
            pairs.append([a, b, dt])
            arrays[f"i{i}"], arrays[f"s{i}"] = m.indices, m.scores
        arrays["pairs"] = np.frombuffer(json.dumps(pairs).encode(), np.uint8)
        self.store.parent.mkdir(parents=True, exist_ok=True)
        np.savez(self.store, **arrays)

    def __call__(self, f0: Features, f1: Features) -> Matches:
        key = (self.names[id(f0)], self.names[id(f1)])
        if key not in self.memo:
            t0 = time.perf_counter()
            m = self.backend.match(f0, f1)
            self.memo[key] = (m, time.perf_counter() - t0)
        m, dt = self.memo[key]
        self.charged += dt
        return m


# ---------------------------------------------------------------------------------------------- evaluation


@dataclass
class Frame:
    query_id: str
    name: str
    best: str | None  # most co-visible reference (None: no reference has min_covis verified matches)
    covis: dict[str, int]
    pose_best: str | None


def ground_truth(scene: Scene, gt: dict[str, Rigid3], feats: dict[str, Features], matcher: MemoMatcher,
                 min_covis: int, epi_px: float, rot_px: float) -> list[Frame]:
    frames = []
    for seq in scene.sequences:
        for fr in seq.frames:
            q = fr["image"]
            covis = {}
            for rid, r_cfw in scene.references.items():
                m = matcher(feats[q], feats[rid])
                covis[rid] = verified_count(feats[q], feats[rid], m, scene.cameras[q].K, scene.cameras[rid].K,
                                            gt[q], r_cfw, epi_px, rot_px)
            best = max(covis, key=lambda r: covis[r])
            frames.append(Frame(seq.query_id, q, best if covis[best] >= min_covis else None, covis,
                                pose_gt_best(gt[q], scene.references)))
    return frames


def evaluate(scene: Scene, gt: dict[str, Rigid3], frames: list[Frame], feats: dict[str, Features],
             backend: FeatureBackend, matcher: MemoMatcher, overrides: dict[str, Any]) -> dict[str, Any]:
    refs = list(scene.references)
    overrides = dict(overrides)
    prior_sigma = overrides.pop("_prior_sigma_m", None)
    cfg = RetrievalConfig(**{"method": "global", "k": len(refs), **overrides})
    rng = np.random.default_rng(0)
    if cfg.rerank:
        cfg = cfg.model_copy(update={"rerank_top": min(cfg.rerank_top, len(refs))})
    sel = Retriever(cfg)
    t0 = time.perf_counter()
    if cfg.method != "prior":
        sel.fit({r: feats[r] for r in refs})
        ref_global = sel.describe_references({r: feats[r] for r in refs})
    else:
        ref_global = None
    fit_s = time.perf_counter() - t0
    index = ReferenceIndex.build(scene.reference_views(), ref_global)
    by_seq: dict[str, list[Frame]] = {}
    for f in frames:
        by_seq.setdefault(f.query_id, []).append(f)
    ranks, usable, pooled1, times = [], [], [], []
    pose_ranks = []
    for seq_frames in by_seq.values():
        qf = [feats[f.name] for f in seq_frames]
        matcher.charged = 0.0
        t0 = time.perf_counter()
        if cfg.method == "prior":  # one perfect prior per frame: the GT camera centre
            out = [sel.select([q], index, prior=PositionPrior(gt[f.name].inverse().t, 1e12))[0]
                   for q, f in zip(qf, seq_frames, strict=True)]
        elif prior_sigma is not None:  # a noisy geolocation per batch, at its middle frame
            mid = gt[seq_frames[len(seq_frames) // 2].name].inverse().t
            prior = PositionPrior(mid + rng.normal(0, prior_sigma, 3), 2 * prior_sigma)
            out = sel.select(qf, index, prior=prior, matcher=matcher if cfg.rerank else None,
                             ref_features={r: feats[r] for r in refs})
            # references outside the prior's pool rank after it, in visual order (a full ranking for scoring)
            rest = sel.select(qf, index, matcher=None) if not cfg.rerank else out
            for s_in, s_all in zip(out, rest, strict=True):
                seen = set(s_in.ref_ids)
                s_in.candidates += [c for c in s_all.candidates if c.ref_id not in seen]
        else:
            out = sel.select(qf, index, matcher=matcher if cfg.rerank else None,
                             ref_features={r: feats[r] for r in refs})
        dt = time.perf_counter() - t0 + matcher.charged
        times.extend([dt / len(qf)] * len(qf))
        top1 = {s.ref_ids[0] for s in out if s.ref_ids}
        for f, s in zip(seq_frames, out, strict=True):
            if f.pose_best is not None:
                pose_ranks.append(s.ref_ids.index(f.pose_best) + 1)
            if f.best is None:
                continue
            ranks.append(s.ref_ids.index(f.best) + 1)
            usable.append(f.covis[s.ref_ids[0]] >= 0.5 * f.covis[f.best])
            pooled1.append(f.best in top1)
    r = np.array(ranks)
    pr = np.array(pose_ranks)
    return {
        "n": len(r), "r1": float(np.mean(r <= 1)), "r3": float(np.mean(r <= 3)),
        "usable1": float(np.mean(usable)),
        "mean_rank": float(r.mean()), "pooled1": float(np.mean(pooled1)),
        "pose_r1": float(np.mean(pr <= 1)) if len(pr) else None,
        "ms_per_frame": 1000 * float(np.mean(times)), "fit_ms": 1000 * fit_s,
        "ranks": [int(x) for x in r],
    }


def chance(n_refs: int, n: int) -> dict[str, Any]:
    return {"n": n, "r1": 1 / n_refs, "r3": min(3, n_refs) / n_refs, "usable1": None,
            "mean_rank": (n_refs + 1) / 2, "pooled1": None, "pose_r1": 1 / n_refs, "ms_per_frame": 0.0,
            "fit_ms": 0.0, "ranks": []}


# ---------------------------------------------------------------------------------------------- report


def pooled(results: dict[str, dict[str, Any]], key: str) -> float | None:
    """Frame-weighted mean of ``key`` over scenes."""
    vals = [(r[key], r["n"]) for r in results.values() if r.get(key) is not None and r["n"]]
    if not vals:
        return None
    return sum(v * n for v, n in vals) / sum(n for _, n in vals)


def table(all_res: dict[str, dict[str, dict[str, Any]]], scenes: list[str], markdown: bool) -> str:
    def f(x: float | None, pct: bool = True) -> str:
        return "–" if x is None else (f"{100 * x:.0f}" if pct else f"{x:.2f}")

    head = ["variant"] + [f"{s} R@1/R@3" for s in scenes] + ["all R@1", "all R@3", "usable@1", "mean rank",
                                                            "pooled@1", "ms/frame"]
    rows = []
    for name, res in all_res.items():
        cells = [name]
        for s in scenes:
            r = res.get(s)
            cells.append("–" if r is None else f"{f(r['r1'])}/{f(r['r3'])}")
        cells += [f(pooled(res, "r1")), f(pooled(res, "r3")), f(pooled(res, "usable1")),
                  f(pooled(res, "mean_rank"), pct=False), f(pooled(res, "pooled1")),
                  f"{pooled(res, 'ms_per_frame') or 0:.1f}"]
        rows.append(cells)
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(c) + " |" for c in rows]
        return "\n".join(lines)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]

    def fmt(cs: list[str]) -> str:
        return "  ".join(c.rjust(w) for c, w in zip(cs, widths, strict=True))

    return "\n".join([fmt(head)] + [fmt(r) for r in rows])


def scene_ground_truth(
    root: Path, queries: str, cache: FeatureCache, gt_backend: FeatureBackend, min_covis: int, epi_px: float,
    rot_px: float,
) -> tuple[Scene, dict[str, Rigid3], list[Frame], dict[str, Features], MemoMatcher]:
    """Load a scene, its SIFT features and its co-visibility ground truth (cached as JSON under the cache)."""
    scene = load_scene(root, queries)
    gt = load_groundtruth(root)
    assert gt is not None, f"{root}: no groundtruth.txt"
    names = list(scene.references) + sorted({fr["image"] for s in scene.sequences for fr in s.frames})
    feats = {n: cache.get(scene, gt_backend, n) for n in names}
    matcher = MemoMatcher(gt_backend, {id(f): n for n, f in feats.items()},
                          cache.root / root.name / f"matches_{gt_backend.key}.npz")
    path = cache.root / root.name / f"covis_{gt_backend.key}_{Path(queries).stem}_{min_covis}_{epi_px}_{rot_px}.json"
    if path.exists():
        frames = [Frame(**d) for d in json.loads(path.read_text())]
    else:
        n_memo = len(matcher.memo)
        frames = ground_truth(scene, gt, feats, matcher, min_covis, epi_px, rot_px)
        path.write_text(json.dumps([f.__dict__ for f in frames]))
        if len(matcher.memo) > n_memo:
            matcher.save()
    return scene, gt, frames, feats, matcher


def gt_summary(entry: tuple[Scene, dict[str, Rigid3], list[Frame], dict[str, Features], MemoMatcher]) -> dict:
    scene, _, frames, _, _ = entry
    n_ok = sum(f.best is not None for f in frames)
    agree = [f.best == f.pose_best for f in frames if f.best is not None and f.pose_best is not None]
    out = {"refs": len(scene.references), "frames": len(frames), "frames_scored": n_ok,
           "pose_gt_agreement": float(np.mean(agree)) if agree else None,
           "best": {f.name: f.best for f in frames}, "covis": {f.name: f.covis for f in frames}}
    print(f"{scene.root.name}: {len(scene.references)} refs, {n_ok}/{len(frames)} frames with a co-visible "
          f"reference, pose-GT agreement {out['pose_gt_agreement']}", file=sys.stderr)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--backends", default="sift",
                    help="comma list of name[:matcher] (e.g. xfeat:mnn); 'auto' = every registered backend")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--queries", default="queries.json")
    ap.add_argument("--min-covis", type=int, default=20,
                    help="verified correspondences a reference needs to count as co-visible")
    ap.add_argument("--epi-px", type=float, default=8.0, help="GT epipolar (Sampson) tolerance, pixels")
    ap.add_argument("--rot-px", type=float, default=15.0, help="GT infinite-homography tolerance, pixels")
    ap.add_argument("--cache", type=Path, default=ROOT / "bench" / "out" / "retrieval-cache")
    ap.add_argument("--out", type=Path, help="write the results as JSON")
    ap.add_argument("--markdown", action="store_true", help="print markdown tables")
    args = ap.parse_args(argv)
    if not args.data.exists():
        print(f"no data at {args.data} (the dev scenes live in ../shared/data)", file=sys.stderr)
        return 2
    scenes = [s for s in args.scenes.split(",") if (args.data / s).exists()]
    backends = available_backends() if args.backends == "auto" else args.backends.split(",")
    variants = args.variants.split(",")
    cache = FeatureCache(args.cache)
    gt_backend = get_backend("sift")
    report: dict[str, Any] = {"scenes": {}, "results": {}, "config": {
        "min_covis": args.min_covis, "epi_px": args.epi_px, "rot_px": args.rot_px, "queries": args.queries}}
    gt_cache: dict[str, tuple[Scene, dict[str, Rigid3], list[Frame], dict[str, Features], MemoMatcher]] = {}
    for bspec in backends:
        bname, _, bmatcher = bspec.partition(":")
        try:
            backend = get_backend(bname, {"matcher": bmatcher} if bmatcher else None)
        except Exception as exc:  # a backend whose models are missing: say so, go on
            print(f"backend {bspec}: unavailable ({exc})", file=sys.stderr)
            continue
        res_b: dict[str, dict[str, dict[str, Any]]] = {"chance": {}}
        for sname in scenes:
            if sname not in gt_cache:
                gt_cache[sname] = scene_ground_truth(args.data / sname, args.queries, cache, gt_backend,
                                                     args.min_covis, args.epi_px, args.rot_px)
                report["scenes"][sname] = gt_summary(gt_cache[sname])
            scene, gt, frames, gt_feats, gt_matcher = gt_cache[sname]
            if bspec == "sift":
                feats, matcher = gt_feats, gt_matcher
            else:
                names = list(gt_feats)
                feats = {n: cache.get(scene, backend, n) for n in names}
                matcher = MemoMatcher(backend, {id(f): n for n, f in feats.items()},
                                      cache.root / sname / f"matches_{backend.key}_{bmatcher or 'default'}.npz")
            n_ok = sum(f.best is not None for f in frames)
            res_b["chance"][sname] = chance(len(scene.references), n_ok)
            print(f"[{bspec}] {sname}", file=sys.stderr)
            for v in variants:
                try:
                    r = evaluate(scene, gt, frames, feats, backend, matcher, VARIANTS[v])
                except ValueError as exc:  # e.g. a vocabulary the scene cannot support: report, go on
                    print(f"  {v:22s} failed: {exc}", file=sys.stderr)
                    continue
                res_b.setdefault(f"{v}", {})[sname] = r
                print(f"  {v:22s} R@1 {r['r1']:.2f} R@3 {r['r3']:.2f} rank {r['mean_rank']:.2f} "
                      f"{r['ms_per_frame']:.1f} ms/frame", file=sys.stderr)
            if bspec != "sift":
                matcher.save()
        report["results"][bspec] = res_b
        if args.out:  # after every backend, so that a later failure loses nothing
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(report, indent=1))
        print(f"\n## backend {bspec} ({backend.key}): recall in % over frames with a co-visible reference")
        print(table(res_b, scenes, args.markdown))
    if cache.extract_s:
        report["extract_ms_median"] = 1000 * float(np.median(cache.extract_s))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
