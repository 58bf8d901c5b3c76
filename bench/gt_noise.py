"""How exact is the ground truth? Two measurements per dev scene, independent of the localizer.

1. **Two-view consistency** of ground-truth-posed image pairs (each query sequence's first and middle frame with
   the nearest reference; consecutive query frames): SIFT matches (full resolution, ratio 0.8), an essential
   matrix fitted by RANSAC and refined on its inliers (``cv2.recoverPose``). Reported per pair: the angle between
   the fitted and the ground-truth relative rotation (GT relative-rotation error + the fit's own error, so an
   upper bound of the former) and the median Sampson distance (pixels) of the fit's inliers under the
   ground-truth essential matrix vs under the fitted one — the ground truth explains the matches as well as the
   best fit when the two agree; an excess is what its pose error adds, in pixels.
2. **Trajectory jitter** (time-ordered query windows): residual of each camera centre / orientation from a
   cubic fit in time over its 10-frame window — high-frequency position / rotation noise of the ground truth
   (an upper bound: real vibration counts too). Meaningful where frames are dense in time (KITTI 10 Hz).

    python bench/gt_noise.py --out bench/out/gt_noise.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.geometry import Rigid3, matrix_to_rotvec, quat_wxyz_to_matrix  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
SCENES = ["kitti00", "kitti02-street", "strecha-fountain", "strecha-herzjesus", "tum-longoffice", "tum-notexture"]


def _poses(path: Path) -> dict[str, Rigid3]:
    out = {}
    for ln in path.read_text().splitlines():
        if ln.startswith("#") or not ln.strip():
            continue
        p = ln.split()
        v = [float(x) for x in p[1:8]]
        out[p[0]] = Rigid3(quat_wxyz_to_matrix(v[:4]), np.array(v[4:7]))  # cam_from_world
    return out


def _intrinsics(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for ln in path.read_text().splitlines():
        if ln.startswith("#") or not ln.strip():
            continue
        p = ln.split()
        fx, fy, cx, cy = (float(x) for x in p[1:5])
        out[p[0]] = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return out


def two_view(root: Path, a: str, b: str, pose: dict[str, Rigid3], K: dict[str, np.ndarray],
             sift: Any) -> dict[str, float] | None:
    """Fitted vs ground-truth relative pose of images ``a`` and ``b`` (see module docstring)."""
    ia = cv2.imread(str(root / a), cv2.IMREAD_GRAYSCALE)
    ib = cv2.imread(str(root / b), cv2.IMREAD_GRAYSCALE)
    ka, da = sift.detectAndCompute(ia, None)
    kb, db = sift.detectAndCompute(ib, None)
    if da is None or db is None or len(ka) < 20 or len(kb) < 20:
        return None
    mm = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in (p for p in mm if len(p) == 2) if m.distance < 0.8 * n.distance]
    if len(good) < 30:
        return None
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    Ka, Kb = K[a], K[b]
    na = cv2.undistortPoints(pa.reshape(-1, 1, 2), Ka, None).reshape(-1, 2)
    nb = cv2.undistortPoints(pb.reshape(-1, 1, 2), Kb, None).reshape(-1, 2)
    f = 0.5 * (Ka[0, 0] + Kb[0, 0])
    try:
        E, mask = cv2.findEssentialMat(na, nb, np.eye(3), cv2.RANSAC, 0.999, 1.0 / f)
        if E is None or E.shape != (3, 3):
            return None
        n_in, R, t, mask = cv2.recoverPose(E, na, nb, np.eye(3), mask=mask)
    except cv2.error:  # degenerate sample (e.g. no parallax)
        return None
    inl = mask.ravel() > 0
    if inl.sum() < 30:
        return None
    # ground truth: x_b = R_ba x_a + t_ba
    Ta, Tb = pose[a], pose[b]
    R_ba = Tb.R @ Ta.R.T
    t_ba = Tb.t - R_ba @ Ta.t
    d_rot = float(np.degrees(np.linalg.norm(matrix_to_rotvec(R @ R_ba.T))))
    tx = np.array([[0, -t_ba[2], t_ba[1]], [t_ba[2], 0, -t_ba[0]], [-t_ba[1], t_ba[0], 0]])
    E_gt = tx @ R_ba
    t_u = t.ravel() / max(np.linalg.norm(t), 1e-12)
    E_fit = np.array([[0, -t_u[2], t_u[1]], [t_u[2], 0, -t_u[0]], [-t_u[1], t_u[0], 0]]) @ R
    # normalised -> pixels of the (mean) focal length
    xa = np.c_[na[inl], np.ones(inl.sum())]
    xb = np.c_[nb[inl], np.ones(inl.sum())]

    def sampson(Em: np.ndarray) -> np.ndarray:
        Em = Em / max(np.linalg.norm(Em), 1e-12)
        Ex = xa @ Em.T
        Etx = xb @ Em
        num = np.sum(xb * Ex, axis=1) ** 2
        den = Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2
        return np.sqrt(num / np.maximum(den, 1e-30)) * f

    s_gt, s_fit = sampson(E_gt), sampson(E_fit)
    return {"inliers": int(inl.sum()), "baseline_m": float(np.linalg.norm(t_ba)), "rot_diff_deg": d_rot,
            "sampson_gt_px": float(np.median(s_gt)), "sampson_fit_px": float(np.median(s_fit))}


def jitter(seqs: list[list[str]], pose: dict[str, Rigid3]) -> dict[str, float] | None:
    """RMS residual of camera centres (m) and orientations (deg) from a cubic fit in frame index per window."""
    dp, dr = [], []
    for names in seqs:
        if len(names) < 6:
            continue
        t = np.arange(len(names), dtype=float)
        c = np.array([-pose[n].R.T @ pose[n].t for n in names])
        V = np.vander(t, 4)
        coef, *_ = np.linalg.lstsq(V, c, rcond=None)
        dp.append(c - V @ coef)
        R0 = pose[names[len(names) // 2]].R
        w = np.array([matrix_to_rotvec(pose[n].R @ R0.T) for n in names])
        coef, *_ = np.linalg.lstsq(V, w, rcond=None)
        dr.append(w - V @ coef)
    if not dp:
        return None
    # 10 samples, 4 parameters: scale the residual RMS by sqrt(n / (n - 4)) to estimate the per-sample noise
    n = 10
    k = np.sqrt(n / (n - 4))
    p = np.concatenate(dp)
    r = np.concatenate(dr)
    return {"position_rms_m": float(k * np.sqrt(np.mean(np.sum(p**2, axis=1)))),
            "rotation_rms_deg": float(k * np.degrees(np.sqrt(np.mean(np.sum(r**2, axis=1)))))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--out", type=Path, default=Path("bench/out/gt_noise.json"))
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create(nfeatures=4000)
    report: dict[str, Any] = {}
    print("| scene | pairs | median rot. diff fitted vs GT (°) | median Sampson GT / fit (px) "
          "| jitter pos (cm) / rot (°) |")
    print("|---|---|---|---|---|")
    for scene in args.scenes.split(","):
        root = DATA / scene
        refs = _poses(root / "references.txt")
        gt = _poses(root / "groundtruth.txt")
        pose = {**refs, **gt}
        K = _intrinsics(root / "intrinsics.txt")
        q = json.loads((root / "queries.json").read_text())
        seqs = [[f["image"] for f in s["frames"]] for s in q["queries"]]
        pairs = []
        for names in seqs:
            for n in (names[0], names[len(names) // 2]):
                c = -pose[n].R.T @ pose[n].t
                ref = min(refs, key=lambda r, c=c: float(np.linalg.norm(-refs[r].R.T @ refs[r].t - c)))
                pairs.append((ref, n))
            pairs.append((names[0], names[1]))
        rows = [r for r in (two_view(root, a, b, pose, K, sift) for a, b in pairs) if r is not None]
        jit = jitter(seqs, gt)
        rep = {"pairs": rows, "jitter": jit}
        if rows:
            rep["median_rot_diff_deg"] = float(np.median([r["rot_diff_deg"] for r in rows]))
            rep["median_sampson_gt_px"] = float(np.median([r["sampson_gt_px"] for r in rows]))
            rep["median_sampson_fit_px"] = float(np.median([r["sampson_fit_px"] for r in rows]))
        report[scene] = rep
        js = "–" if jit is None else f"{100 * jit['position_rms_m']:.2f} / {jit['rotation_rms_deg']:.3f}"
        nan = float("nan")
        print(f"| {scene} | {len(rows)} | {rep.get('median_rot_diff_deg', nan):.3f} | "
              f"{rep.get('median_sampson_gt_px', nan):.2f} / {rep.get('median_sampson_fit_px', nan):.2f} | {js} |",
              flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
