"""End to end: the Localizer on synthetic scenes rendered here (exact ground truth, no ../shared needed).

Small images (320x240), 4-6 frames and 512 SIFT keypoints keep each run at ~2 s on a loaded 2-core box.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from evaluation.synthetic import SyntheticBatch, SyntheticConfig, generate_scene, make_batch
from service.geometry import Rigid3, pose_errors, rotvec_to_matrix
from service.localization.camera import Camera
from service.localization.pipeline import Localizer, load_config
from service.localization.types import BatchResult, FrameStatus, QueryBatch, QueryFrame

SCENE = SyntheticConfig(motion="lateral", width=320, height=240, texels_per_m=24.0, num_boxes=2, seed=0)
CONFIG = load_config("sift", {"features": {"options": {"max_keypoints": 512}}})
STAGES = ("features", "retrieval", "neighbours", "triangulation", "matching", "pnp", "refinement", "total")


@pytest.fixture(scope="module")
def localizer() -> Localizer:
    return Localizer(CONFIG)


def frame_errors(result: BatchResult, gt: dict[str, Rigid3]) -> list[tuple[float, float] | None]:
    return [
        pose_errors(fr.cam_from_world, gt[fr.image_id]) if fr.cam_from_world is not None else None
        for fr in result.frames
    ]


def share_within(errs, t_m: float, r_deg: float) -> float:
    return sum(1 for e in errs if e is not None and e[0] <= t_m and e[1] <= r_deg) / len(errs)


def check_claims_contract(result: BatchResult, batch: QueryBatch) -> None:
    """What every result promises: one frame result per query frame, claims carry a pose, failures a reason."""
    assert [f.image_id for f in result.frames] == [f.image_id for f in batch.frames]
    ref_ids = set(result.references_used)
    for fr in result.frames:
        if fr.status.is_claim:
            assert fr.status in (FrameStatus.LOCALIZED, FrameStatus.PROPAGATED)
            assert fr.cam_from_world is not None and fr.cam_from_world.is_valid()
            if fr.status == FrameStatus.LOCALIZED:
                assert fr.num_inliers > 0 and fr.reference_ids and set(fr.reference_ids) <= ref_ids
            else:
                assert fr.num_inliers == 0 and fr.reason
            if fr.covariance is not None:
                assert fr.covariance.shape == (6, 6) and np.allclose(fr.covariance, fr.covariance.T)
                assert fr.accuracy_m is not None and fr.accuracy_m > 0
        else:
            assert fr.cam_from_world is None and fr.reason
    assert result.num_claimed == sum(f.status.is_claim for f in result.frames)


# ---------------------------------------------------------------------------------------------- lateral


@pytest.fixture(scope="module")
def lateral() -> SyntheticBatch:
    return make_batch(num_frames=4, num_references=3, config=SCENE)


@pytest.fixture(scope="module")
def lateral_result(localizer, lateral) -> BatchResult:
    return localizer.localize(lateral.batch, lateral.references)


def test_lateral_motion_with_noisy_vio_localizes(lateral, lateral_result) -> None:
    res = lateral_result
    assert lateral.batch.vio_sigma is not None  # noisy VIO (1 %/step, 0.1 deg/step)
    assert res.status == "localized", res.reason
    check_claims_contract(res, lateral.batch)
    errs = frame_errors(res, lateral.gt_cam_from_world)
    print("lateral errors (m, deg):", [(round(e[0], 4), round(e[1], 3)) for e in errs if e])
    assert share_within(errs, 0.10, 1.0) >= 0.75, errs
    # no claim is badly wrong
    assert all(e[0] <= 0.5 and e[1] <= 5.0 for e in errs if e is not None)
    assert res.num_claimed == len(res.frames)
    assert sum(f.status == FrameStatus.LOCALIZED for f in res.frames) >= 3
    # the batch alignment puts the first frame (exact in the device frame) where it is
    d0 = lateral.batch.frames[0].device_from_cam
    dt, dr = pose_errors((res.world_from_device @ d0).inverse(), lateral.gt_cam_from_world[res.frames[0].image_id])
    assert dt < 0.2 and dr < 1.0, (dt, dr)


def test_result_carries_timings_config_and_hash(lateral, lateral_result) -> None:
    res = lateral_result
    for k in STAGES:
        assert k in res.timings and res.timings[k] >= 0, k
    assert res.timings["total"] >= max(v for k, v in res.timings.items() if k != "total")
    assert res.config == CONFIG.to_dict()
    assert res.config_hash == CONFIG.config_hash()
    assert res.config["features"]["options"]["max_keypoints"] == 512
    assert res.query_id == lateral.batch.query_id
    json.dumps(res.config)
    json.dumps(res.diagnostics)  # JSON-compatible, as documented
    assert res.diagnostics["gates"]["batch_inliers"] >= CONFIG.gates.min_batch_inliers
    assert sum(res.references_used.values()) > 0
    assert set(res.references_used) <= {r.ref_id for r in lateral.references}


def test_two_runs_give_identical_poses(lateral, lateral_result) -> None:
    again = Localizer(CONFIG).localize(lateral.batch, lateral.references)  # a fresh localizer, same input
    assert again.status == lateral_result.status
    assert [f.status for f in again.frames] == [f.status for f in lateral_result.frames]
    assert [f.num_inliers for f in again.frames] == [f.num_inliers for f in lateral_result.frames]
    for a, b in zip(again.frames, lateral_result.frames, strict=True):
        assert np.array_equal(a.cam_from_world.matrix(), b.cam_from_world.matrix())
    assert np.array_equal(again.world_from_device.matrix(), lateral_result.world_from_device.matrix())
    assert again.config_hash == lateral_result.config_hash


# ---------------------------------------------------------------------------------------------- distorted


def test_distorted_camera_scene_localizes_and_propagates_a_blind_frame(localizer) -> None:
    sb = make_batch(num_frames=5, num_references=3, config=replace(SCENE, camera_model="OPENCV", seed=1))
    cam = sb.batch.frames[0].camera
    assert cam.model == "OPENCV" and cam.is_distorted
    # frame 2 sees nothing (a blank image): it has no support of its own and is placed via the batch and VIO
    sb.batch.frames[2].image = np.full_like(sb.batch.frames[2].image, 128)
    res = localizer.localize(sb.batch, sb.references)
    assert res.status == "localized", res.reason
    check_claims_contract(res, sb.batch)
    errs = frame_errors(res, sb.gt_cam_from_world)
    print("OPENCV errors (m, deg):", [(round(e[0], 4), round(e[1], 3)) for e in errs if e])
    assert share_within(errs, 0.10, 1.0) >= 0.8, errs
    blind = res.frames[2]
    assert blind.status == FrameStatus.PROPAGATED and blind.num_inliers == 0
    assert "placed via" in blind.reason
    assert errs[2] is not None and errs[2][0] < 0.10 and errs[2][1] < 1.0
    assert all(res.frames[i].status == FrameStatus.LOCALIZED for i in (0, 1, 3, 4))


# ---------------------------------------------------------------------------------------------- rotation only


def test_rotation_only_claims_nothing(localizer) -> None:
    sb = make_batch(num_frames=5, num_references=3, config=replace(SCENE, motion="rotation_only", seed=2))
    res = localizer.localize(sb.batch, sb.references)
    assert res.status != "localized"
    assert res.reason
    assert res.world_from_device is None
    assert res.num_claimed == 0
    for fr in res.frames:
        assert not fr.status.is_claim and fr.cam_from_world is None
        assert fr.reason, fr
    # the honest reason: no baseline to triangulate with
    assert all(fr.status == FrameStatus.NO_NEIGHBOUR for fr in res.frames)
    assert res.timings["total"] > 0
    assert res.config_hash == CONFIG.config_hash()


# ---------------------------------------------------------------------------------------------- rig


def test_rig_frames_two_cameras_per_timestamp(localizer) -> None:
    """Two cameras per instant (same timestamp, different device_from_cam and intrinsics)."""
    cfg = replace(SCENE, num_sequences=1, frames_per_sequence=3, num_references=3, seed=3)
    scene = generate_scene(cfg)
    seq = scene.sequences[0]
    cam_a = scene.camera
    cam_b = Camera("SIMPLE_RADIAL", 320, 240, (240.0, 159.5, 119.5, -0.05))
    # camera B: 30 cm to the right of A, turned 12 degrees about A's y axis
    a_from_b = Rigid3(rotvec_to_matrix([0.0, np.radians(12.0), 0.0]), [0.3, 0.0, 0.0])
    frames, gt = [], {}
    for i, (name, cfw, dfc) in enumerate(zip(seq.images, seq.cam_from_world, seq.device_from_cam, strict=True)):
        b_from_world = a_from_b.inverse() @ cfw
        name_b = name.replace(".png", "_b.png")
        img_b = scene.world.render(cam_b, b_from_world, np.random.default_rng([7, i]), cfg.pixel_noise)
        frames.append(QueryFrame(name, scene.image(name), cam_a, dfc, timestamp=float(i), sensor_id="a"))
        frames.append(QueryFrame(name_b, img_b, cam_b, dfc @ a_from_b, timestamp=float(i), sensor_id="b"))
        gt[name], gt[name_b] = cfw, b_from_world
    batch = QueryBatch(frames=frames, vio_sigma={"trans_frac": 0.01, "rot_deg": 0.1}, query_id="rig/q00")
    res = localizer.localize(batch, scene.reference_views())
    assert res.status == "localized", res.reason
    check_claims_contract(res, batch)
    errs = frame_errors(res, gt)
    print("rig errors (m, deg):", [(round(e[0], 4), round(e[1], 3)) for e in errs if e])
    assert share_within(errs, 0.10, 1.0) >= 5 / 6, errs
    # both cameras of the rig are localized, and the pair keeps its extrinsic
    by_id = {f.image_id: f for f in res.frames}
    for name in seq.images:
        a, b = by_id[name], by_id[name.replace(".png", "_b.png")]
        assert a.status.is_claim and b.status.is_claim
        rel = a.cam_from_world @ b.cam_from_world.inverse()  # a_from_b as estimated
        assert np.allclose(rel.t, a_from_b.t, atol=0.02)
    assert sum(f.status == FrameStatus.LOCALIZED for f in res.frames if f.image_id.endswith("_b.png")) >= 2


def test_processed_frames_spread_over_the_batch() -> None:
    from service.localization.pipeline import processed_frames

    assert processed_frames(10, 0) == list(range(10)) == processed_frames(10, 12)
    assert processed_frames(10, 5) == [0, 2, 4, 7, 9]
    assert processed_frames(10, 2) == [0, 9] and processed_frames(10, 1) == [5]
    assert processed_frames(3, 3) == [0, 1, 2]


def test_unprocessed_frames_are_placed_through_vio_and_say_so() -> None:
    """With features.max_frames, only some frames are processed; the others are still answered (propagated by the
    batch alignment and VIO in the joint refinement), with a reason, and accurately."""
    sb = make_batch(num_frames=6, num_references=3, config=SCENE)
    cfg = CONFIG.merged({"features": {"max_frames": 3}})
    res = Localizer(cfg).localize(sb.batch, sb.references)
    assert res.status == "localized", res.reason
    assert res.diagnostics["processed_frames"] == [0, 2, 5]
    check_claims_contract(res, sb.batch)
    errs = frame_errors(res, sb.gt_cam_from_world)
    for i, fr in enumerate(res.frames):
        if i not in (0, 2, 5):
            assert fr.status == FrameStatus.PROPAGATED and "not processed" in fr.reason, (fr.status, fr.reason)
            assert errs[i] is not None and errs[i][0] < 0.25 and errs[i][1] < 2.0, errs[i]
    assert sum(f.status == FrameStatus.LOCALIZED for f in res.frames) >= 2


# ------------------------------------------------------------------------------ gtsam refinement variants


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("paper", {"refinement": {"method": "paper"}}),  # the paper's VIO-only pose graph, one frame fixed
        ("paper-config", None),  # the named 'paper' config: Alg. 1 neighbours, every frame, 3 px, paper graph
        ("unary", {"refinement": {"method": "unary"}}),
        ("rigid", {"refinement": {"method": "rigid"}}),
    ],
)
def test_gtsam_refinement_variants_end_to_end(lateral, name, overrides) -> None:
    """Every gtsam pose-graph variant (``refine_batch``) localizes the lateral batch end to end: the graph ran
    (its diagnostics name the method and the frames with unary factors), the claims are right and state their
    accuracy, and the honest-failure gates apply to it as to the default."""
    if overrides is None:
        cfg = load_config("paper", {"features": {"options": {"max_keypoints": 512}}})
        method = "paper"
    else:
        cfg = CONFIG.merged(overrides)
        method = overrides["refinement"]["method"]
    res = Localizer(cfg).localize(lateral.batch, lateral.references)
    assert res.status == "localized", res.reason
    assert res.config["refinement"]["method"] == method
    graph = res.diagnostics.get("pose_graph")
    assert graph is not None and graph["method"] == method and graph["unary_frames"], res.diagnostics.keys()
    assert "joint" not in res.diagnostics  # the bundle adjustment did not run instead
    check_claims_contract(res, lateral.batch)
    errs = frame_errors(res, lateral.gt_cam_from_world)
    print(name, "errors (m, deg):", [(round(e[0], 4), round(e[1], 3)) for e in errs if e])
    assert res.num_claimed >= 3
    assert share_within(errs, 0.10, 1.0) >= 0.75, errs
    assert all(e[0] <= 0.5 and e[1] <= 5.0 for e in errs if e is not None)
    for fr in res.frames:
        if fr.status.is_claim:
            assert fr.accuracy_m is not None and fr.accuracy_deg is not None, fr
    assert "gates" in res.diagnostics and res.diagnostics["gates"]["batch_inliers"] >= cfg.gates.min_batch_inliers


@pytest.mark.parametrize("method", ["paper", "unary", "rigid"])
def test_gtsam_variants_claim_nothing_without_parallax(method) -> None:
    """The rotation-only trap (no parallax) under every gtsam variant: nothing claimed, every frame says why."""
    sb = make_batch(num_frames=4, num_references=3, config=replace(SCENE, motion="rotation_only", seed=2))
    res = Localizer(CONFIG.merged({"refinement": {"method": method}})).localize(sb.batch, sb.references)
    assert res.num_claimed == 0 and res.world_from_device is None, res.reason
    assert all(fr.reason and fr.cam_from_world is None for fr in res.frames)
