"""Measured keypoint localisation noise of a feature backend, against the known geometry of a rendered scene.

A synthetic scene (:mod:`evaluation.synthetic`: textured planes 1–3 m away, image noise 1 grey level, TUM-like
640×480 pinhole, f 535 px) is rendered from pairs of posed views (10–25 cm apart, 2–8° of rotation). The backend
extracts and matches each pair; for a match (x0, x1) the true correspondence of x0 is its ray cut with the visible
surface (the renderer's depth at x0, exact on a plane) projected into view 1 through the TRUE poses and
intrinsics. The error ``e = x1 − x1_true`` (original pixels) holds both keypoints' errors, so per keypoint and axis

    σ_kp = median(‖e‖) / sqrt(2 ln 2) / sqrt(2)      (Rayleigh median; two independent keypoints)

over the correct matches (‖e‖ < 8 px; matches whose 3×3 depth window is not on one plane are skipped), times the
backend's ``processing_scale`` for the pixels the detector saw. ``bench/keypoint_noise.py`` runs it per backend;
each backend states the result as its ``keypoint_sigma_px`` default.
"""

from __future__ import annotations

import math
import time

import numpy as np

from evaluation.synthetic import SyntheticWorld, cam_from_world_look, make_plane, render
from service.geometry import Rigid3
from service.localization.camera import Camera
from service.localization.features.registry import get_backend

W, H, F = 640, 480, 535.0


def make_world(rng: np.random.Generator) -> SyntheticWorld:
    """Textured planes at 1–3 m in front of the cameras (world z up; the cameras look along +y)."""
    ex, ey, ez = np.eye(3)
    tpm = 1.2 * F / 1.2
    planes = [
        make_plane(rng, "wall", np.array([0.0, 3.0, 1.2]), -ey, ez, 6.0, 3.0, 0.5 * tpm, True),
        make_plane(rng, "cabinet", np.array([-0.4, 1.6, 1.0]), -ey, ez, 0.8, 1.0, tpm, True),
        make_plane(rng, "box", np.array([0.7, 2.2, 0.8]), np.array([-0.5, -1.0, 0.0]), ez, 0.8, 0.9, 0.7 * tpm, True),
        make_plane(rng, "floor", np.array([0.0, 1.5, 0.0]), ez, ey, 6.0, 6.0, 0.4 * tpm, True),
    ]
    return SyntheticWorld(planes, (4.0, 4.0), [], True)


def true_projection(
    x0: np.ndarray, depth0: np.ndarray, pid0: np.ndarray, cam: Camera, c0_from_w: Rigid3, c1_from_w: Rigid3
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) true positions in view 1 of keypoints ``x0`` (N, 2) of view 0 and an (N,) bool of those valid (on
    one plane in their 3×3 neighbourhood, in front of view 1)."""
    fx, fy, cx, cy = (float(v) for v in cam.params[:4])
    c = np.rint(x0[:, 0]).astype(int)
    r = np.rint(x0[:, 1]).astype(int)
    ok = (c >= 1) & (c < W - 1) & (r >= 1) & (r < H - 1)
    c, r = np.clip(c, 1, W - 2), np.clip(r, 1, H - 2)
    win = np.stack([pid0[r + dr, c + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], axis=1)
    ok &= (win == win[:, :1]).all(axis=1) & (win[:, 0] >= 0)
    # depth at the sub-pixel position: bilinear (exact to first order on a plane)
    c0, r0 = np.floor(x0[:, 0]).astype(int).clip(0, W - 2), np.floor(x0[:, 1]).astype(int).clip(0, H - 2)
    a, b = x0[:, 0] - c0, x0[:, 1] - r0
    with np.errstate(invalid="ignore"):  # inf depth (sky) times a zero weight
        d = ((1 - a) * (1 - b) * depth0[r0, c0] + a * (1 - b) * depth0[r0, c0 + 1]
             + (1 - a) * b * depth0[r0 + 1, c0] + a * b * depth0[r0 + 1, c0 + 1])
    ok &= np.isfinite(d)
    d = np.where(np.isfinite(d), d, 1.0)
    X_c0 = np.stack([(x0[:, 0] - cx) / fx * d, (x0[:, 1] - cy) / fy * d, d], axis=1)
    X_c1 = (c1_from_w @ c0_from_w.inverse()).transform(X_c0)
    ok &= X_c1[:, 2] > 0.1
    z = np.where(X_c1[:, 2] > 0.1, X_c1[:, 2], 1.0)
    return np.stack([fx * X_c1[:, 0] / z + cx, fy * X_c1[:, 1] / z + cy], axis=1), ok


def measure(backend_name: str, pairs: int, gate_px: float = 8.0) -> dict:
    """Keypoint noise of backend ``backend_name`` over ``pairs`` rendered view pairs (seeded: deterministic).

    Returns:
        dict: matches checked, share correct, pair error median / p90 (original px), ``keypoint_sigma_orig_px``,
        ``processing_scale``, ``keypoint_sigma_px`` (detector px, the measured value), the stated one, seconds.
    """
    backend = get_backend(backend_name)
    cam = Camera.pinhole(F, F, (W - 1) / 2, (H - 1) / 2, W, H)
    errs: list[np.ndarray] = []
    n_matches = 0
    t0 = time.perf_counter()
    for k in range(pairs):
        rng = np.random.default_rng([20, 2, k])
        world = make_world(rng)
        c0 = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.6, 0.0), rng.uniform(0.9, 1.5)])
        yaw0, pitch0 = math.pi / 2 + rng.normal(0, 0.1), rng.normal(-0.15, 0.05)
        base = rng.uniform(0.10, 0.25)
        d = rng.normal(0, 1, 3)
        c1 = c0 + base * d / np.linalg.norm(d)
        turn = np.radians(rng.uniform(2, 8))
        u = rng.normal(0, 1, 2)
        u /= np.linalg.norm(u)
        p0 = cam_from_world_look(c0, yaw0, pitch0, rng.normal(0, 0.03))
        p1 = cam_from_world_look(c1, yaw0 + turn * u[0], pitch0 + turn * u[1], rng.normal(0, 0.03))
        img0, depth0, pid0 = render(world, cam, p0, np.random.default_rng([k, 0]), 1.0)
        img1 = render(world, cam, p1, np.random.default_rng([k, 1]), 1.0)[0]
        f0, f1 = backend.extract(img0), backend.extract(img1)
        m = backend.match(f0, f1)
        if len(m) == 0:
            continue
        x0 = f0.keypoints[m.indices[:, 0]].astype(np.float64)
        x1 = f1.keypoints[m.indices[:, 1]].astype(np.float64)
        x1_true, ok = true_projection(x0, depth0, pid0, cam, p0, p1)
        n_matches += int(ok.sum())
        errs.append((x1 - x1_true)[ok])
    e = np.concatenate(errs) if errs else np.zeros((0, 2))
    en = np.linalg.norm(e, axis=1)
    good = en < gate_px
    med = float(np.median(en[good])) if good.any() else float("nan")
    sigma_orig = med / math.sqrt(2 * math.log(2)) / math.sqrt(2)
    scale = backend.processing_scale((W, H))
    return {
        "backend": backend_name,
        "pairs": pairs,
        "matches_checked": n_matches,
        "correct_share": round(float(good.mean()) if len(en) else float("nan"), 3),
        "median_pair_error_px": round(med, 3),
        "p90_pair_error_px": round(float(np.percentile(en[good], 90)) if good.any() else float("nan"), 3),
        "keypoint_sigma_orig_px": round(sigma_orig, 3),
        "processing_scale": round(scale, 4),
        "keypoint_sigma_px": round(sigma_orig * scale, 3),
        "stated_keypoint_sigma_px": float(backend.config.keypoint_sigma_px),
        "seconds": round(time.perf_counter() - t0, 1),
    }
