"""Contract test of the pycolmap adapter (pinned pycolmap 4.2.1): absolute and generalized absolute pose."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from service.geometry import Rigid3, pose_errors, rotvec_to_matrix
from service.localization.adapters import colmap
from service.localization.camera import Camera, project

W, H = 640, 480
PINHOLE = Camera("PINHOLE", W, H, (500.0, 500.0, 319.5, 239.5))
OPENCV = Camera("OPENCV", W, H, (505.0, 498.0, 321.0, 241.0, -0.1, 0.02, 0.0008, -0.0005))
SIMPLE_RADIAL = Camera("SIMPLE_RADIAL", W, H, (480.0, 319.5, 239.5, -0.06))


def test_pinned_version() -> None:
    assert colmap.PYCOLMAP_VERSION == pycolmap.__version__ == "4.2.1"


def make_observations(
    cam: Camera,
    cam_from_src: Rigid3,
    n: int,
    rng: np.random.Generator,
    noise_px: float = 0.5,
    outlier_frac: float = 0.3,
    src_from_cam_points: Rigid3 | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points2D, points3D in the source frame, true inlier mask): points in view, noisy pixels, far outliers."""
    z = rng.uniform(4.0, 15.0, n)
    Xc = np.stack([rng.uniform(-0.55, 0.55, n) * z, rng.uniform(-0.42, 0.42, n) * z, z], axis=1)
    Xs = cam_from_src.inverse().transform(Xc)
    uv, front = project(cam, Xc)
    assert front.all()
    uv = uv + rng.normal(0, noise_px, uv.shape)
    inlier = np.ones(n, bool)
    out = rng.choice(n, int(round(outlier_frac * n)), replace=False)
    for k in out:
        while True:  # a random pixel at least 15 px from the true projection
            p = rng.uniform([0, 0], [W, H])
            if np.linalg.norm(p - uv[k]) > 15:
                break
        uv[k] = p
    inlier[out] = False
    return uv, Xs, inlier


def reproj_error(cam: Camera, cam_from_src: Rigid3, uv: np.ndarray, Xs: np.ndarray) -> np.ndarray:
    pix, front = project(cam, cam_from_src.transform(Xs))
    e = np.linalg.norm(pix - uv, axis=1)
    e[~front] = np.inf
    return e


TRUE_POSE = Rigid3(rotvec_to_matrix([0.2, -0.5, 0.1]), [0.3, -1.0, 2.0])  # cam_from_world


@pytest.mark.parametrize("cam", [PINHOLE, OPENCV, SIMPLE_RADIAL], ids=lambda c: c.model)
def test_absolute_pose_with_outliers(cam: Camera) -> None:
    rng = np.random.default_rng(0)
    uv, Xw, inlier = make_observations(cam, TRUE_POSE, 200, rng)
    res = colmap.estimate_absolute_pose(uv, Xw, cam, max_error_px=3.0, seed=0)
    assert res is not None
    dt, dr = pose_errors(res.target_from_source, TRUE_POSE)
    assert dt < 0.02 and dr < 0.1, (dt, dr)
    assert res.inlier_mask.dtype == bool and res.inlier_mask.shape == (200,)
    assert np.array_equal(res.inlier_mask, inlier)
    assert res.num_inliers == int(inlier.sum()) == 140
    # exact observations: exact pose (the camera model, its parameter order and pixel convention agree)
    uv0, Xw0, _ = make_observations(cam, TRUE_POSE, 60, rng, noise_px=0.0, outlier_frac=0.0)
    exact = colmap.estimate_absolute_pose(uv0, Xw0, cam)
    assert exact is not None
    dt, dr = pose_errors(exact.target_from_source, TRUE_POSE)
    assert dt < 1e-6 and dr < 1e-5, (dt, dr)


def test_absolute_pose_respects_max_error() -> None:
    rng = np.random.default_rng(1)
    uv, Xw, inlier = make_observations(PINHOLE, TRUE_POSE, 300, rng, noise_px=1.5, outlier_frac=0.2)
    counts = {}
    for thr in (1.0, 3.0, 6.0):
        res = colmap.estimate_absolute_pose(uv, Xw, PINHOLE, max_error_px=thr, seed=0)
        assert res is not None
        e = reproj_error(PINHOLE, res.target_from_source, uv, Xw)
        # inliers are the points within the threshold (a small margin: the mask comes before the refinement)
        assert (e[res.inlier_mask] <= 1.1 * thr).all()
        assert res.inlier_mask[e <= 0.9 * thr].all()
        assert not res.inlier_mask[~inlier].any()  # outliers are >= 15 px off
        counts[thr] = res.num_inliers
    assert counts[1.0] < counts[3.0] < counts[6.0] <= int(inlier.sum())
    # 1.5 px noise (Rayleigh): about 20 % within 1 px, 86 % within 3 px
    assert 0.1 < counts[1.0] / inlier.sum() < 0.35
    assert 0.75 < counts[3.0] / inlier.sum() < 0.95


def test_absolute_pose_too_few_points_and_bad_input() -> None:
    rng = np.random.default_rng(2)
    uv, Xw, _ = make_observations(PINHOLE, TRUE_POSE, 10, rng, 0.0, 0.0)
    assert colmap.estimate_absolute_pose(uv[:3], Xw[:3], PINHOLE) is None
    assert colmap.estimate_absolute_pose(np.zeros((0, 2)), np.zeros((0, 3)), PINHOLE) is None
    with pytest.raises(ValueError, match="differ in length"):
        colmap.estimate_absolute_pose(uv[:5], Xw[:6], PINHOLE)
    # pure garbage: no pose, or one without support
    res = colmap.estimate_absolute_pose(rng.uniform(0, 640, (30, 2)), rng.normal(0, 5, (30, 3)) + [0, 0, 20], PINHOLE)
    assert res is None or res.num_inliers < 15


def test_absolute_pose_seed_reproducible() -> None:
    rng = np.random.default_rng(3)
    uv, Xw, _ = make_observations(OPENCV, TRUE_POSE, 150, rng, noise_px=1.0, outlier_frac=0.4)
    a = colmap.estimate_absolute_pose(uv, Xw, OPENCV, seed=7)
    b = colmap.estimate_absolute_pose(uv, Xw, OPENCV, seed=7)
    assert a is not None and b is not None
    assert np.array_equal(a.target_from_source.matrix(), b.target_from_source.matrix())
    assert np.array_equal(a.inlier_mask, b.inlier_mask)


# --------------------------------------------------------------------------------------------- generalized

WORLD_FROM_DEVICE = Rigid3(rotvec_to_matrix([1.1, 0.4, -2.0]), [12.0, -7.0, 3.0])


def generalized_problem(
    cams: list[Camera], seed: int, n_per_cam: int = 120, noise_px: float = 0.5, outlier_frac: float = 0.3
):
    """Two posed reference cameras observing device-frame points; returns the adapter's inputs and truth."""
    rng = np.random.default_rng(seed)
    refs = [
        Rigid3(rotvec_to_matrix([0.1, -0.3, 0.05]), [0.5, 0.2, 1.0]),  # cam_from_world
        Rigid3(rotvec_to_matrix([-0.05, 0.4, -0.1]), [-1.5, 0.0, 0.3]),
    ]
    p2, p3, idx, inl = [], [], [], []
    device_from_world = WORLD_FROM_DEVICE.inverse()
    for k, (cam, cfw) in enumerate(zip(cams, refs, strict=True)):
        uv, Xw, inlier = make_observations(cam, cfw, n_per_cam, rng, noise_px, outlier_frac)
        p2.append(uv)
        p3.append(device_from_world.transform(Xw))
        idx.append(np.full(n_per_cam, k))
        inl.append(inlier)
    return np.concatenate(p2), np.concatenate(p3), np.concatenate(idx), refs, np.concatenate(inl)


@pytest.mark.parametrize("models", [("PINHOLE", "PINHOLE"), ("OPENCV", "SIMPLE_RADIAL")])
def test_generalized_pose_returns_world_from_device(models) -> None:
    by = {"PINHOLE": PINHOLE, "OPENCV": OPENCV, "SIMPLE_RADIAL": SIMPLE_RADIAL}
    cams = [by[m] for m in models]
    p2, p3, idx, refs, inlier = generalized_problem(cams, seed=4)
    res = colmap.estimate_generalized_absolute_pose(p2, p3, idx, refs, cams, max_error_px=3.0, seed=0)
    assert res is not None
    # rig = the reference world (cams_from_rig = cam_from_world), source = device: world_from_device
    dt, dr = pose_errors(res.target_from_source.inverse(), WORLD_FROM_DEVICE.inverse())
    assert dt < 0.02 and dr < 0.1, (dt, dr)
    assert res.inlier_mask.shape == (len(p2),)
    assert np.array_equal(res.inlier_mask, inlier)
    # the count is the mask's (pycolmap 4.2.1's own num_inliers is not trusted for this solver)
    assert res.num_inliers == int(res.inlier_mask.sum()) == int(inlier.sum())
    # both cameras contribute
    assert res.inlier_mask[idx == 0].sum() == inlier[idx == 0].sum() > 0
    assert res.inlier_mask[idx == 1].sum() == inlier[idx == 1].sum() > 0
    # exact data, exact answer
    q2, q3, qidx, _, _ = generalized_problem(cams, seed=5, n_per_cam=40, noise_px=0.0, outlier_frac=0.0)
    exact = colmap.estimate_generalized_absolute_pose(q2, q3, qidx, refs, cams)
    assert exact is not None
    assert np.allclose(exact.target_from_source.matrix(), WORLD_FROM_DEVICE.matrix(), atol=1e-6)
    assert exact.num_inliers == len(q2)


def test_generalized_pose_max_error_and_reproducible() -> None:
    cams = [PINHOLE, OPENCV]
    p2, p3, idx, refs, inlier = generalized_problem(cams, seed=6, noise_px=1.5, outlier_frac=0.25)
    tight = colmap.estimate_generalized_absolute_pose(p2, p3, idx, refs, cams, max_error_px=1.0, seed=3)
    loose = colmap.estimate_generalized_absolute_pose(p2, p3, idx, refs, cams, max_error_px=4.0, seed=3)
    assert tight is not None and loose is not None
    assert tight.num_inliers < loose.num_inliers <= inlier.sum()
    assert not loose.inlier_mask[~inlier].any()
    for res, thr in ((tight, 1.0), (loose, 4.0)):
        T = res.target_from_source
        e = np.array(
            [reproj_error(cams[k], refs[k] @ T, p2[m : m + 1], p3[m : m + 1])[0] for m, k in enumerate(idx)]
        )
        assert (e[res.inlier_mask] <= 1.1 * thr).all()
        # the generalized solver's inlier test is on ray angles (a pixel threshold converted once per camera),
        # so near the image edges it is stricter than the pixel threshold; pnp.py re-derives inliers in pixels
        assert res.inlier_mask[e <= 0.6 * thr].all()
    again = colmap.estimate_generalized_absolute_pose(p2, p3, idx, refs, cams, max_error_px=1.0, seed=3)
    assert again is not None
    assert np.array_equal(again.target_from_source.matrix(), tight.target_from_source.matrix())
    assert np.array_equal(again.inlier_mask, tight.inlier_mask)


def test_generalized_pose_input_checks() -> None:
    cams = [PINHOLE, PINHOLE]
    p2, p3, idx, refs, _ = generalized_problem(cams, seed=7, n_per_cam=10, noise_px=0.0, outlier_frac=0.0)
    assert colmap.estimate_generalized_absolute_pose(p2[:5], p3[:5], idx[:5], refs, cams) is None
    with pytest.raises(ValueError, match="same length"):
        colmap.estimate_generalized_absolute_pose(p2, p3[:-1], idx, refs, cams)
    with pytest.raises(ValueError, match="same length"):
        colmap.estimate_generalized_absolute_pose(p2, p3, idx, refs, cams[:1])


def test_conversions_round_trip() -> None:
    T = Rigid3(rotvec_to_matrix([0.3, 0.2, -0.1]), [1.0, 2.0, 3.0])
    assert np.allclose(colmap.from_colmap_rigid(colmap.to_colmap_rigid(T)).matrix(), T.matrix(), atol=1e-12)
    pc = colmap.to_colmap_camera(OPENCV)
    assert pc.model.name == "OPENCV" and pc.width == W and pc.height == H
    assert np.allclose(pc.params, OPENCV.params)
