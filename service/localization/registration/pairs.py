"""Pair geometry from reference-reference matches: which pairs, their matches, their essential matrices.

Each reference is paired with its nearest neighbours (stated camera centres, ``cam_from_world``), matched with the
pipeline's feature backend (optionally inside the stated relative pose's epipolar band) and given an essential
matrix: ``cam_j_from_cam_i`` rotation and unit translation (camera j axes), gated against the stated poses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from ...geometry import rotation_angle_deg
from ..camera import image_to_normalized
from ..epipolar import epipolar_band
from ..features.base import FeatureBackend, Features, Matches
from ..types import ReferenceView
from .model import PairGeometry, RegistrationConfig, _centre


def select_pairs(
    views: Sequence[ReferenceView], conf: RegistrationConfig, only: set[int] | None = None,
    among: set[int] | None = None,
) -> list[tuple[int, int]]:
    """Candidate pairs (i < j): each view with its ``conf.neighbours`` nearest (stated centres) within
    ``max_distance_m`` whose optical axes differ by at most ``max_axis_angle_deg``. ``only``: pairs touching
    these views; ``among``: both views in this set."""
    n = len(views)
    idx = sorted(among) if among is not None else list(range(n))
    C = np.array([_centre(views[k].cam_from_world) for k in idx]).reshape(-1, 3)
    Z = np.array([views[k].cam_from_world.R[2] for k in idx]).reshape(-1, 3)  # optical axis in the world
    cos_max = math.cos(math.radians(conf.max_axis_angle_deg))
    out: set[tuple[int, int]] = set()
    for a, i in enumerate(idx):
        if only is not None and i not in only:
            continue
        d = np.linalg.norm(C - C[a], axis=1)
        ok = (d <= conf.max_distance_m) & (Z @ Z[a] >= cos_max)
        ok[a] = False
        cand = np.flatnonzero(ok)
        for b in cand[np.argsort(d[cand])][: conf.neighbours]:
            j = idx[int(b)]
            out.add((min(i, j), max(i, j)))
    return sorted(out)


def _match_pair(
    i: int, j: int, views: Sequence[ReferenceView], feats: Sequence[Features], backend: FeatureBackend,
    sig_pos: np.ndarray, sig_rot: np.ndarray, conf: RegistrationConfig,
) -> Matches:
    """Descriptor matches of a pair, searched inside the epipolar band of the stated relative pose widened by
    ``guided_sigmas`` of its stated uncertainty (fewer distractors for the ratio test), or freely when the band
    would say little (a baseline short against the position sigmas, or wider than a quarter of the image)."""
    if conf.guided_sigmas > 0:
        vi, vj = views[i], views[j]
        Ti, Tj = vi.cam_from_world, vj.cam_from_world
        base = float(np.linalg.norm(_centre(Ti) - _centre(Tj)))
        sp = math.sqrt(np.mean(sig_pos[i] ** 2) + np.mean(sig_pos[j] ** 2))
        sr = math.sqrt(np.mean(sig_rot[i] ** 2) + np.mean(sig_rot[j] ** 2))
        if base > 3.0 * sp:
            ang = math.hypot(sr, math.sqrt(2.0) * sp / base)
            f = max(vi.camera.mean_focal, vj.camera.mean_focal)
            band = conf.guided_sigmas * f * math.tan(min(ang, 1.0)) + conf.ransac_px
            if band < 0.25 * max(vi.camera.width, vj.camera.width):
                allowed = epipolar_band(feats[i].keypoints, feats[j].keypoints, vi.camera, vj.camera,
                                        Tj @ Ti.inverse(), band)
                if allowed is not None:
                    return backend.match_guided(feats[i], feats[j], allowed)
    return backend.match(feats[i], feats[j])


def _pair_geometry(
    i: int, j: int, views: Sequence[ReferenceView], feats: Sequence[Features], matches: Matches,
    sig_pos: np.ndarray, sig_rot: np.ndarray, conf: RegistrationConfig,
) -> PairGeometry:
    """Essential matrix of one matched pair, gated against the stated poses."""
    pg = PairGeometry(i, j, "accepted", num_matches=len(matches))
    if len(matches) < conf.min_inliers:
        pg.status = "too_few_matches"
        return pg
    vi, vj = views[i], views[j]
    xi = image_to_normalized(vi.camera, feats[i].keypoints[matches.indices[:, 0]].astype(np.float64))
    xj = image_to_normalized(vj.camera, feats[j].keypoints[matches.indices[:, 1]].astype(np.float64))
    f = 0.5 * (vi.camera.mean_focal + vj.camera.mean_focal)
    E, mask = cv2.findEssentialMat(xi, xj, np.eye(3), method=cv2.RANSAC, prob=0.9999,
                                   threshold=conf.ransac_px / f)
    if E is None or E.shape != (3, 3) or mask is None:
        pg.status = "no_essential_matrix"
        return pg
    _, R, t, mask2 = cv2.recoverPose(E, xi, xj, np.eye(3), mask=mask.copy())
    inl = np.flatnonzero(mask2.ravel() > 0)
    pg.num_inliers = len(inl)
    if len(inl) < conf.min_inliers:
        pg.status = "too_few_inliers"
        return pg
    pg.cam_j_from_cam_i_R = R
    pg.direction_j = t.ravel() / max(np.linalg.norm(t), 1e-12)
    # Against the stated poses: relative rotation and (long baselines) direction.
    Ti, Tj = vi.cam_from_world, vj.cam_from_world
    R_stated = Tj.R @ Ti.R.T
    pg.rotation_disagreement_deg = rotation_angle_deg(R @ R_stated.T)
    sr = math.degrees(math.sqrt(np.mean(sig_rot[i] ** 2) + np.mean(sig_rot[j] ** 2)))
    if pg.rotation_disagreement_deg > max(conf.gate_floor_deg, conf.gate_sigma * sr * math.sqrt(3.0)):
        pg.status = "rotation_disagrees_with_priors"
        return pg
    ci, cj = _centre(Ti), _centre(Tj)
    base = float(np.linalg.norm(ci - cj))
    sp = math.sqrt(np.mean(sig_pos[i] ** 2) + np.mean(sig_pos[j] ** 2))
    if base > 3.0 * conf.gate_sigma * sp:  # the stated direction means something
        d_stated = Tj.R @ (ci - cj) / base
        pg.direction_disagreement_deg = math.degrees(math.acos(float(np.clip(d_stated @ pg.direction_j, -1, 1))))
        s_dir = math.degrees(math.hypot(math.sqrt(2.0) * sp / base, math.radians(sr)))
        if pg.direction_disagreement_deg > max(conf.gate_floor_deg, conf.gate_sigma * s_dir * math.sqrt(2.0)):
            pg.status = "direction_disagrees_with_priors"
            return pg
    keep = inl
    if len(keep) > conf.max_points_per_pair:
        keep = keep[np.argsort(-matches.scores[keep], kind="stable")[: conf.max_points_per_pair]]
    pg.inliers = matches.indices[keep].astype(np.int64)
    return pg
