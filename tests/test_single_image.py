"""Single-image localization (structure from the posed references): synthetic scenes with exact ground truth, and
one real dev scene when ``../shared/data`` is present.

Small synthetic images (320x240, 512 SIFT keypoints) keep each localization well under a second.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from service.localization.camera import project
from service.localization.features.base import Matches
from service.localization.geometry import Rigid3, pose_errors
from service.localization.pipeline import Localizer, load_config
from service.localization.single_image import SingleImageConfig, structure_neighbours
from service.localization.single_image_structure import bridged_tracks, structure_tracks
from service.localization.synthetic import SyntheticConfig, make_batch
from service.localization.types import FrameStatus, PositionPrior, QueryBatch, ReferenceView
from service.localization.uncertainty import accuracy_radii

SCENE = SyntheticConfig(motion="lateral", width=320, height=240, texels_per_m=24.0, num_boxes=2, seed=0)
CONFIG = load_config("sift", {"features": {"options": {"max_keypoints": 512}}})
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def localizer() -> Localizer:
    return Localizer(CONFIG)


@pytest.fixture(scope="module")
def lateral():
    return make_batch(num_frames=2, num_references=3, config=SCENE)


def one(sb, i: int = 0, prior: PositionPrior | None = None) -> QueryBatch:
    return QueryBatch(frames=[sb.batch.frames[i]], prior=prior, query_id="single")


def test_one_frame_batch_is_localized_from_reference_structure(localizer, lateral) -> None:
    fr = lateral.batch.frames[0]
    res = localizer.localize(one(lateral), lateral.references)
    assert res.status == "localized", res.reason
    (f,) = res.frames
    assert f.status == FrameStatus.LOCALIZED and f.num_inliers >= CONFIG.single_image.pnp.min_inliers
    dt, dr = pose_errors(f.cam_from_world, lateral.gt_cam_from_world[fr.image_id])
    assert dt < 0.05 and dr < 0.3, (dt, dr)
    # the batch alignment is the frame's pose composed with its device_from_cam
    assert res.world_from_device is not None
    wfc = res.world_from_device @ fr.device_from_cam
    assert np.allclose(wfc.matrix(), f.world_from_cam.matrix(), atol=1e-9)
    # honest accuracy: the claimed 1-sigma is finite and of the order of the error, not absurdly small
    assert f.accuracy_m is not None and 0 < f.accuracy_m < 0.25 and f.accuracy_deg is not None
    assert f.covariance is not None and f.covariance.shape == (6, 6)
    assert set(f.reference_ids) <= {r.ref_id for r in lateral.references} and f.reference_ids
    assert set(res.references_used) == set(f.reference_ids)
    for stage in ("features", "retrieval", "structure", "matching", "pnp", "refinement", "total"):
        assert stage in res.timings, stage
    assert res.config_hash == CONFIG.config_hash() and res.config["single_image"]["enabled"] is True


def test_structure_is_cached_per_reference_and_pose(localizer, lateral) -> None:
    si = localizer.single_image
    si.clear_cache()
    refs = lateral.references
    a = si.structure(0, refs)
    assert len(a) > 50 and a.neighbours
    assert si.structure(0, refs) is a  # warm: the same object, nothing recomputed
    # a reference whose pose changes is a different structure (never a stale one)
    moved = [
        ReferenceView(r.ref_id, r.camera, Rigid3(r.cam_from_world.R, r.cam_from_world.t + [0.5, 0, 0]),
                      r.load_image, r.features) if k == 1 else r
        for k, r in enumerate(refs)
    ]
    b = si.structure(0, moved)
    assert b is not a
    # the triangulated points project back onto the reference keypoints they came from
    ref = refs[0]
    kps = localizer.reference_features(ref).keypoints[a.kp_idx]
    Xc = ref.cam_from_world.transform(a.points_world)
    uv = Xc[:, :2] / Xc[:, 2:3] * ref.camera.focal_xy + ref.camera.principal_point
    assert np.median(np.linalg.norm(uv - kps, axis=1)) < 1.0


def _query_reprojection_px(sb, fr, qf, tracks: np.ndarray) -> np.ndarray:
    """Distance (px) between each track's query keypoint and its world point seen from the TRUE query pose."""
    uv, front = project(fr.camera, sb.gt_cam_from_world[fr.image_id].transform(tracks[:, 1:4]))
    err = np.linalg.norm(uv - qf.keypoints[tracks[:, 0].astype(np.int64)], axis=1)
    err[~front] = np.inf
    return err


def test_tracks_through_the_query_triangulate_within_tolerance(localizer, lateral) -> None:
    # A query keypoint matched in two references is triangulated from the two KNOWN reference poses alone; the
    # query (a third view, not used) must see each point where its keypoint is.
    fr = lateral.batch.frames[0]
    refs = lateral.references
    qf = localizer.backend.extract(fr.image)
    rfeats = [localizer.reference_features(r) for r in refs]
    matches = [localizer.backend.match(qf, f) for f in rfeats]
    parts = bridged_tracks(qf, [0, 1, 2], rfeats, matches, refs, CONFIG.single_image)
    tr = np.concatenate(parts)
    assert len(tr) >= 30, len(tr)
    err = _query_reprojection_px(lateral, fr, qf, tr)
    assert np.median(err) < 1.0 and np.mean(err < 3.0) > 0.9, (np.median(err), np.mean(err < 3.0))
    # each row's reference pixels are that point's projections in the two references it names
    for col_ref, col_uv in ((5, 6), (8, 9)):
        for r in np.unique(tr[:, col_ref]).astype(int):
            sel = tr[:, col_ref] == r
            uv, _ = project(refs[r].camera, refs[r].cam_from_world.transform(tr[sel, 1:4]))
            assert np.max(np.linalg.norm(uv - tr[sel, col_uv:col_uv + 2], axis=1)) <= (
                CONFIG.single_image.triangulation.max_reproj_px + 1e-6
            )


def test_query_matched_to_the_structure_alone_lands_on_its_points(localizer, lateral) -> None:
    # structure_matching: the query matched against the candidates' triangulated keypoints only; every track
    # must carry the point of the keypoint it matched (checked from the true query pose).
    fr = lateral.batch.frames[1]
    refs = lateral.references
    si = localizer.single_image
    qf = localizer.backend.extract(fr.image)
    cands = [0, 1, 2]
    structs = [si.structure(c, refs) for c in cands]
    rfeats = [localizer.reference_features(refs[c]) for c in cands]
    smatches = [localizer.backend.match(qf, f.subset(st.kp_idx)) for f, st in zip(rfeats, structs, strict=True)]
    ref_pos = {r.ref_id: i for i, r in enumerate(refs)}
    parts, n = structure_tracks(cands, structs, rfeats, [Matches.empty()] * 3, ref_pos, smatches)
    assert n >= 30 and n == sum(len(p) for p in parts)
    err = _query_reprojection_px(lateral, fr, qf, np.concatenate(parts))
    assert np.median(err) < 1.0 and np.mean(err < 3.0) > 0.8, (np.median(err), np.mean(err < 3.0))


def test_claim_gate_is_the_pipelines_calibrated_uncertainty_model(localizer, lateral) -> None:
    res = localizer.localize(one(lateral), lateral.references)
    (f,) = res.frames
    assert f.status == FrameStatus.LOCALIZED, f.reason
    # the stated accuracy is the calibrated 68 % radius of the answer's covariance, as on the batch path
    assert (f.accuracy_m, f.accuracy_deg) == accuracy_radii(f.covariance, CONFIG.uncertainty)
    g = CONFIG.gates
    lim_m, lim_deg = accuracy_radii(f.covariance, CONFIG.uncertainty, 1.0 - g.max_wrong_probability)
    assert lim_m <= g.wrong_position_m and lim_deg <= g.wrong_rotation_deg
    # the same frame with a stricter definition of "wrong" than its 99 % radius is refused, not claimed
    strict = Localizer(CONFIG.merged({"gates": {"wrong_position_m": lim_m / 2}}))  # type: ignore[arg-type]
    (f2,) = strict.localize(one(lateral), lateral.references).frames
    assert f2.status == FrameStatus.TOO_UNCERTAIN and f2.cam_from_world is None, f2
    assert "P(error" in f2.reason and f2.accuracy_m == pytest.approx(f.accuracy_m)


def test_structure_neighbours_need_baseline_and_overlap(lateral) -> None:
    refs = lateral.references
    cfg = SingleImageConfig()
    nbs = structure_neighbours(0, refs, cfg)
    assert 0 not in nbs and nbs
    # no neighbour beyond a baseline larger than the scene, none with a narrow viewing cone
    assert structure_neighbours(0, refs, cfg.merged({"min_baseline_m": 1e4})) == []  # type: ignore[attr-defined]
    assert structure_neighbours(0, refs, cfg.merged({"max_neighbour_angle_deg": 1e-3})) == []  # type: ignore


def test_pose_far_from_the_prior_is_rejected_not_claimed(localizer, lateral) -> None:
    fr = lateral.batch.frames[0]
    c = lateral.gt_cam_from_world[fr.image_id].inverse().t
    res = localizer.localize(one(lateral, prior=PositionPrior(c + [0.0, 0.0, 300.0], 5.0)), lateral.references)
    (f,) = res.frames
    assert f.status == FrameStatus.REJECTED_INCONSISTENT and f.cam_from_world is None, f
    assert "prior" in f.reason
    assert res.status == "not_localized" and res.world_from_device is None
    # a prior within its radius keeps the claim
    ok = localizer.localize(one(lateral, prior=PositionPrior(c + [3.0, -2.0, 0.0], 5.0)), lateral.references)
    assert ok.frames[0].status == FrameStatus.LOCALIZED


def test_unrelated_image_is_a_failure_with_a_reason(localizer, lateral) -> None:
    other = make_batch(num_frames=1, num_references=1, config=replace(SCENE, seed=7, motion="forward"))
    res = localizer.localize(one(other), lateral.references)
    (f,) = res.frames
    assert not f.status.is_claim and f.cam_from_world is None and f.reason
    assert res.world_from_device is None


def test_guided_rematching_variant_stays_accurate(lateral) -> None:
    loc = Localizer(CONFIG.merged({"single_image": {"guided_radius_px": 12.0}}))  # type: ignore[arg-type]
    fr = lateral.batch.frames[1]
    res = loc.localize(QueryBatch([fr], query_id="g"), lateral.references)
    (f,) = res.frames
    assert f.status == FrameStatus.LOCALIZED, f.reason
    assert res.diagnostics["single_image"]["correspondences_guided"] > 0
    dt, dr = pose_errors(f.cam_from_world, lateral.gt_cam_from_world[fr.image_id])
    assert dt < 0.05 and dr < 0.3, (dt, dr)


def test_disabled_single_image_keeps_the_old_answer(lateral) -> None:
    loc = Localizer(CONFIG.merged({"single_image": {"enabled": False}}))  # type: ignore[arg-type]
    res = loc.localize(one(lateral), lateral.references)
    assert res.frames[0].status == FrameStatus.NO_NEIGHBOUR


@pytest.mark.skipif(not (DATA / "strecha-fountain").exists(), reason="../shared/data/strecha-fountain absent")
def test_real_scene_frame_sent_alone() -> None:
    from service.localization.io.scene import load_groundtruth, load_scene

    scene = load_scene(DATA / "strecha-fountain")
    gt = load_groundtruth(DATA / "strecha-fountain")
    assert gt is not None
    loc = Localizer(load_config("default"))
    batch = scene.batch(scene.sequences[0])
    fr = batch.frames[1]
    rng = np.random.default_rng(0)
    prior = PositionPrior(gt[fr.image_id].inverse().t + rng.normal(0, 5.0, 3), 10.0)
    res = loc.localize(QueryBatch([fr], prior=prior, query_id="q"), scene.reference_views())
    (f,) = res.frames
    assert f.status == FrameStatus.LOCALIZED, f.reason
    dt, dr = pose_errors(f.cam_from_world, gt[fr.image_id])
    assert dt < 0.25 and dr < 2.0, (dt, dr)
