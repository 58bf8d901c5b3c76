"""Synthetic street of posed references for registration tests: world points seen by a chain of cameras,
their keypoints (projections + pixel noise) and descriptors (one random unit vector per point, a little noise per
view) in the SIFT backend's feature format, so the real matcher, essential matrices and solver all run."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.camera import Camera, project
from service.localization.features.base import Features
from service.localization.registration import perturb_pose
from service.localization.types import ReferenceView


@dataclass
class Street:
    truth: list[Rigid3]  # cam_from_world
    views: list[ReferenceView]  # stated (perturbed) poses, features attached
    camera: Camera
    key: str


def make_street(
    n: int = 10,
    spacing_m: float = 5.0,
    sigma_pos: float = 0.5,
    sigma_rot_deg: float = 1.0,
    common_pos: np.ndarray | None = None,
    common_rot: np.ndarray | None = None,
    independent_scale: float = 1.0,
    pixel_noise: float = 0.7,
    seed: int = 0,
    key: str = "sift",
    capture: str = "drive",
    yaw_offset_deg: dict[int, float] | None = None,
) -> Street:
    """``n`` cameras along the x axis looking forward (+x) down a street with façades at y = ±8 m.

    Stated poses: the truth moved by ``independent_scale`` × N(0, σ²) per axis and reference, plus
    ``common_pos`` / ``common_rot`` (rad, world axes) shared by all; the stated sigmas are always σ.
    ``yaw_offset_deg``: view index -> its image is taken turned by this much about the vertical (a mislabelled
    photo); its stated pose and ``truth`` stay those of the unturned camera. The random draws do not depend on it.
    """
    rng = np.random.default_rng(seed)
    cam = Camera.pinhole(500.0, 500.0, 319.5, 239.5, 640, 480)
    length = spacing_m * (n - 1) + 60.0
    P = 2500 + 120 * n
    side = rng.choice([-1.0, 1.0], P)
    pts = np.stack([rng.uniform(-10, length, P), side * rng.uniform(7.0, 9.0, P), rng.uniform(-3.0, 6.0, P)], 1)
    desc = rng.normal(0, 1, (P, 128))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    # columns: the camera's x (right), y (down), z (forward) axes in the world: forward +x, right -y, down -z
    R_wc0 = np.stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]], 1).astype(float)
    truth, views = [], []
    cp = np.zeros(3) if common_pos is None else np.asarray(common_pos, float)
    cr = np.zeros(3) if common_rot is None else np.asarray(common_rot, float)
    for k in range(n):
        yaw = rng.normal(0, 0.15)
        R_wc = rotvec_to_matrix([0, 0, yaw]) @ R_wc0
        c = np.array([k * spacing_m + rng.normal(0, 0.5), rng.normal(0, 1.0), 1.5 + rng.normal(0, 0.1)])
        T = Rigid3(R_wc, c).inverse()
        truth.append(T)
        turn = (yaw_offset_deg or {}).get(k, 0.0)
        T_img = Rigid3(rotvec_to_matrix([0, 0, np.radians(turn)]) @ R_wc, c).inverse()
        Xc = T_img.transform(pts)
        px, valid = project(cam, Xc)
        vis = valid & (Xc[:, 2] > 1.0) & (Xc[:, 2] < 60) & (px[:, 0] >= 0) & (px[:, 0] < 640)
        vis &= (px[:, 1] >= 0) & (px[:, 1] < 480)
        ids = np.flatnonzero(vis)
        kp = px[ids] + rng.normal(0, pixel_noise, (len(ids), 2))
        d = desc[ids] + rng.normal(0, 0.02, (len(ids), 128))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        feats = Features(kp.astype(np.float32), d.astype(np.float32), np.ones(len(ids), np.float32), (640, 480),
                         key)
        d_rot = independent_scale * rng.normal(0, np.radians(sigma_rot_deg), 3) + cr
        d_pos = independent_scale * rng.normal(0, sigma_pos, 3) + cp
        stated = perturb_pose(T, d_rot, d_pos)
        views.append(ReferenceView(
            ref_id=f"r{k:03d}", camera=cam, cam_from_world=stated, features={key: feats},
            position_sigma_m=np.full(3, sigma_pos), orientation_sigma_deg=np.full(3, sigma_rot_deg),
            capture_id=capture,
        ))
    return Street(truth, views, cam, key)
