"""Synthetic scene renderer: exact ground truth, device poses, the marloc-queries/1 files, distortion."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from evaluation.synthetic import (
    SyntheticConfig,
    build_world,
    generate_scene,
    make_batch,
    render,
    write_scene,
)
from service.geometry import Rigid3, rotation_angle_deg
from service.localization.camera import Camera, project
from service.localization.io.scene import load_groundtruth, load_scene

SMALL = dict(width=320, height=240, texels_per_m=32.0, num_boxes=4)


def _bilinear(img: np.ndarray, pix: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    m = pix.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(grey.astype(np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()


def _photo_consistency(camera: Camera, world, pose_a: Rigid3, pose_b: Rigid3) -> tuple[float, float, int]:
    """Back-project view A's pixels with its depth map, project into view B; mean |I_a - I_b| at the true
    positions and at positions shifted by 3 px, and the number of pixels compared."""
    img_a, depth_a, pid_a = render(world, camera, pose_a)
    img_b, depth_b, pid_b = render(world, camera, pose_b)
    rng = np.random.default_rng(1)
    ys, xs = np.nonzero(np.isfinite(depth_a) & (pid_a >= 0))
    pick = rng.choice(len(xs), size=min(4000, len(xs)), replace=False)
    pix_a = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float64)
    # ray of each pixel (undistorted), scaled by the rendered z-depth -> camera-A point -> world -> camera B
    fx, fy = camera.focal_xy
    cx, cy = camera.principal_point
    if camera.is_distorted:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        xy = cv2.undistortPoints(
            pix_a.reshape(-1, 1, 2), camera.K, camera.dist_coeffs, None, None, criteria=crit
        ).reshape(-1, 2)
    else:
        xy = np.stack([(pix_a[:, 0] - cx) / fx, (pix_a[:, 1] - cy) / fy], axis=1)
    z = depth_a[ys[pick], xs[pick]].astype(np.float64)
    X_a = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) * z[:, None]
    X_w = pose_a.inverse().transform(X_a)
    X_b = pose_b.transform(X_w)
    pix_b, front = project(camera, X_b)
    inside = (
        front
        & (pix_b[:, 0] > 2)
        & (pix_b[:, 1] > 2)
        & (pix_b[:, 0] < camera.width - 3)
        & (pix_b[:, 1] < camera.height - 3)
    )
    # visible in B: B's depth at that pixel agrees with the point's depth
    rb = np.clip(np.rint(pix_b[:, 1]).astype(int), 0, camera.height - 1)
    cb = np.clip(np.rint(pix_b[:, 0]).astype(int), 0, camera.width - 1)
    vis = (
        inside
        & (np.abs(depth_b[rb, cb] - X_b[:, 2]) < 0.02 * X_b[:, 2])
        & (pid_b[rb, cb] == pid_a[ys[pick], xs[pick]])
    )
    ia = _bilinear(img_a, pix_a[vis])
    ib = _bilinear(img_b, pix_b[vis])
    ib_shift = _bilinear(img_b, pix_b[vis] + np.array([3.0, 0.0]))
    return float(np.mean(np.abs(ia - ib))), float(np.mean(np.abs(ia - ib_shift))), int(vis.sum())


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> tuple[Path, object]:
    root = tmp_path_factory.mktemp("synthetic")
    t0 = time.perf_counter()
    scene = write_scene(
        root, SyntheticConfig(num_references=3, num_sequences=2, frames_per_sequence=8, seed=3)
    )
    elapsed = time.perf_counter() - t0
    return root, scene, elapsed


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="motion"):
        SyntheticConfig(motion="sideways")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SyntheticConfig(camera_model="FISHEYE")
    assert SyntheticConfig(motion="rotation_only").step == pytest.approx(0.003)
    cam = SyntheticConfig(camera_model="SIMPLE_RADIAL").camera()
    assert cam.model == "SIMPLE_RADIAL" and cam.is_distorted


@pytest.mark.parametrize("model", ["PINHOLE", "OPENCV"])
def test_views_agree_at_projections_of_the_same_3d_point(model: str) -> None:
    cfg = SyntheticConfig(camera_model=model, pixel_noise=0.0, seed=5, **SMALL)
    world = build_world(cfg)
    cam = cfg.camera()
    scene = generate_scene(cfg)
    poses = scene.sequences[0].cam_from_world
    err, err_shift, n = _photo_consistency(cam, scene.world, poses[0], poses[2])
    assert n > 500
    assert err < 6.0, (err, err_shift)
    assert err_shift > 2.0 * err, (err, err_shift)
    assert world.planes  # built independently too


def test_distorted_render_matches_projection_of_plane_points() -> None:
    """A plane point's projection (with distortion) shows that plane at the expected depth."""
    cfg = SyntheticConfig(
        camera_model="OPENCV", distortion=(-0.15, 0.03, 0.001, -0.001), pixel_noise=0.0, **SMALL
    )
    scene = generate_scene(cfg)
    pose = scene.sequences[0].cam_from_world[0]
    _, depth, pid = render(scene.world, scene.camera, pose)
    ground = scene.world.planes[0]
    rng = np.random.default_rng(0)
    a = rng.uniform(0, ground.size_m[0], 20000)
    b = rng.uniform(0, ground.size_m[1], 20000)
    Xc = pose.transform(ground.point(a, b))
    pix, front = project(scene.camera, Xc)
    ok = (
        front & (pix[:, 0] > 1) & (pix[:, 1] > 1) & (pix[:, 0] < cfg.width - 2) & (pix[:, 1] < cfg.height - 2)
    )
    r, c = np.rint(pix[ok, 1]).astype(int), np.rint(pix[ok, 0]).astype(int)
    shown = pid[r, c] == 0
    assert ok.sum() > 200 and shown.mean() > 0.8
    # depth at the nearest pixel centre is within the depth change over half a pixel
    rel = np.abs(depth[r, c][shown] - Xc[ok][shown, 2]) / Xc[ok][shown, 2]
    assert np.median(rel) < 0.01


def test_sift_matches_follow_ground_truth_epipolar_geometry(scene_dir) -> None:
    root, scene, _ = scene_dir
    seq = scene.sequences[0]
    img0, img1 = (cv2.cvtColor(scene.image(n), cv2.COLOR_RGB2GRAY) for n in seq.images[:2])
    sift = cv2.SIFT_create(nfeatures=2000)
    k0, d0 = sift.detectAndCompute(img0, None)
    k1, d1 = sift.detectAndCompute(img1, None)
    assert len(k0) > 800 and len(k1) > 800
    matches = [m for m, n2 in cv2.BFMatcher().knnMatch(d0, d1, k=2) if m.distance < 0.8 * n2.distance]
    assert len(matches) > 200
    p0 = np.array([k0[m.queryIdx].pt for m in matches])
    p1 = np.array([k1[m.trainIdx].pt for m in matches])
    rel = seq.cam_from_world[1] @ seq.cam_from_world[0].inverse()  # cam1_from_cam0
    tx = np.array([[0, -rel.t[2], rel.t[1]], [rel.t[2], 0, -rel.t[0]], [-rel.t[1], rel.t[0], 0]])
    K = scene.camera.K
    F = np.linalg.inv(K).T @ tx @ rel.R @ np.linalg.inv(K)
    h0 = np.concatenate([p0, np.ones((len(p0), 1))], axis=1)
    h1 = np.concatenate([p1, np.ones((len(p1), 1))], axis=1)
    lines = h0 @ F.T
    d = np.abs(np.sum(lines * h1, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert np.median(d) < 0.5
    assert np.mean(d < 2.0) > 0.8


def test_written_scene_loads_and_device_poses_compose_to_gt(scene_dir) -> None:
    root, scene, elapsed = scene_dir
    assert elapsed < 30.0  # ~2-3 s on a free core; generous for a shared machine
    for f in ("references.txt", "intrinsics.txt", "queries.json", "queries_clean.json", "groundtruth.txt"):
        assert (root / f).exists(), f
    loaded = load_scene(root)
    gt = load_groundtruth(root)
    assert gt is not None
    assert loaded.name == "synthetic"
    assert len(loaded.references) == 3 and len(loaded.sequences) == 2
    assert [s.query_id for s in loaded.sequences] == ["synthetic/q00", "synthetic/q01"]
    assert all(len(s.frames) == 8 for s in loaded.sequences)
    assert set(gt) == {f["image"] for s in loaded.sequences for f in s.frames}
    for name, pose in loaded.references.items():
        assert np.allclose(pose.matrix(), scene.references[name].matrix(), atol=1e-7)
    batch = loaded.batch(loaded.sequences[0])
    assert batch.frames[0].image.shape == (480, 640, 3)
    assert batch.vio_sigma == {"trans_frac": 0.01, "rot_deg": 0.1}
    assert np.array_equal(batch.frames[0].image, scene.image(loaded.sequences[0].frames[0]["image"]))
    views = loaded.reference_views()
    assert views[0].load_image().shape == (480, 640, 3)

    clean = load_scene(root, "queries_clean.json")
    assert clean.queries_meta["vio_noise"] is None
    for seq in clean.sequences:
        # exact VIO: world_from_device = world_from_cam_i @ cam_i_from_device is the same for every frame
        wfd = [gt[f["image"]].inverse() @ Rigid3.from_qt7(f["device_from_cam"]).inverse() for f in seq.frames]
        for w in wfd[1:]:
            assert np.allclose(w.matrix(), wfd[0].matrix(), atol=1e-6)
        # and no absolute pose leaks: the device frame is not the world frame
        assert np.linalg.norm(wfd[0].t) > 1e-3 or rotation_angle_deg(wfd[0].R) > 1.0
    for seq, cseq in zip(loaded.sequences, clean.sequences, strict=True):
        d_noisy = [Rigid3.from_qt7(f["device_from_cam"]) for f in seq.frames]
        d_clean = [Rigid3.from_qt7(f["device_from_cam"]) for f in cseq.frames]
        # noisy and clean files use different device frames
        assert not np.allclose(d_noisy[0].matrix(), d_clean[0].matrix(), atol=1e-3)
        for i in range(1, len(d_noisy)):
            rn = d_noisy[i - 1].inverse() @ d_noisy[i]
            rc = d_clean[i - 1].inverse() @ d_clean[i]
            step = np.linalg.norm(rc.t)
            assert np.linalg.norm(rn.t - rc.t) < 6 * 0.01 * step + 1e-9
            assert rotation_angle_deg(rn.R @ rc.R.T) < 6 * 0.1 * np.sqrt(3)
            assert step == pytest.approx(1.0, rel=1e-6)  # forward motion, 1 m/step


def test_distorted_scene_writes_extended_intrinsics(tmp_path: Path) -> None:
    cfg = SyntheticConfig(
        camera_model="SIMPLE_RADIAL", num_references=1, num_sequences=1, frames_per_sequence=2, **SMALL
    )
    write_scene(tmp_path, cfg)
    line = [s for s in (tmp_path / "intrinsics.txt").read_text().splitlines() if not s.startswith("#")][0]
    assert line.split()[1] == "SIMPLE_RADIAL"
    loaded = load_scene(tmp_path)
    cam = next(iter(loaded.cameras.values()))
    assert cam == cfg.camera()
    q = json.loads((tmp_path / "queries.json").read_text())
    assert q["format"] == "marloc-queries/1" and q["synthetic"]["camera_model"] == "SIMPLE_RADIAL"


def test_rotation_only_has_tiny_translation() -> None:
    cfg = SyntheticConfig(
        motion="rotation_only", num_references=2, num_sequences=1, frames_per_sequence=10, **SMALL
    )
    scene = generate_scene(cfg)
    centres = np.array([p.inverse().t for p in scene.sequences[0].cam_from_world])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert np.all(steps < 0.02)
    rots = [
        rotation_angle_deg(a.R @ b.R.T)
        for a, b in zip(
            scene.sequences[0].cam_from_world[:-1], scene.sequences[0].cam_from_world[1:], strict=True
        )
    ]
    assert 1.0 < np.mean(rots) < 3.0
    # references are elsewhere (parallax to the queries)
    for ref in scene.references.values():
        assert np.min(np.linalg.norm(centres - ref.inverse().t, axis=1)) > 0.3


def test_gravity_aligned_device_frames_keep_z_up_under_noise() -> None:
    cfg = SyntheticConfig(device_frame="gravity_aligned", vio_rot_deg=0.5, frames_per_sequence=12, **SMALL)
    scene = generate_scene(cfg)
    z = np.array([0.0, 0.0, 1.0])
    for seq in scene.sequences:
        yaw_drift = []
        for gt, d in zip(seq.cam_from_world, seq.device_from_cam, strict=True):
            R_world_from_device = gt.inverse().R @ d.R.T
            assert np.allclose(R_world_from_device @ z, z, atol=1e-9)  # device z = world up, no tilt drift
            yaw_drift.append(rotation_angle_deg(R_world_from_device @ seq.world_from_device.R.T))
        assert yaw_drift[0] < 1e-6 and max(yaw_drift) > 0.05  # yaw does drift
    with pytest.raises(ValueError, match="device_frame"):
        SyntheticConfig(device_frame="upright")  # type: ignore[arg-type]


@pytest.mark.parametrize("motion", ["forward", "lateral"])
def test_make_batch_in_memory(motion: str) -> None:
    sb = make_batch(num_frames=5, num_references=4, config=SyntheticConfig(motion=motion, **SMALL))
    assert len(sb.batch.frames) == 5 and len(sb.references) == 4
    assert sb.batch.query_id == "synthetic/q00"
    f0 = sb.batch.frames[0]
    assert f0.image.shape == (240, 320, 3)
    gt0 = sb.gt_cam_from_world[f0.image_id]
    # the first frame's VIO pose is exact: world_from_device @ device_from_cam_0 = world_from_cam_0
    assert np.allclose(
        (sb.world_from_device @ f0.device_from_cam).matrix(), gt0.inverse().matrix(), atol=1e-9
    )
    assert sb.references[0].load_image().shape == (240, 320, 3)
    clean = make_batch(
        num_frames=5, num_references=1, config=SyntheticConfig(motion=motion, **SMALL), clean=True
    )
    for fr in clean.batch.frames:
        w = clean.gt_cam_from_world[fr.image_id].inverse()
        assert np.allclose((clean.world_from_device @ fr.device_from_cam).matrix(), w.matrix(), atol=1e-9)
