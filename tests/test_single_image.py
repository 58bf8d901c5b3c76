"""Single-image localization (structure from the posed references): synthetic scenes with exact ground truth, and
one real dev scene when ``../shared/data`` is present.

Small synthetic images (320x240, 512 SIFT keypoints) keep each localization well under a second.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from _infra import shared_data

from evaluation.synthetic import SyntheticConfig, make_batch
from service.geometry import Rigid3, pose_errors
from service.localization.camera import project
from service.localization.features.base import Matches
from service.localization.pipeline import Localizer, load_config
from service.localization.single_image.localizer import SingleImageConfig, structure_neighbours
from service.localization.single_image.pairs import (
    PAIR_COLUMNS,
    pair_points,
    point_sources,
    pose_covariance_by_group,
    reference_clusters,
)
from service.localization.single_image.refine import claim_sigma_scale
from service.localization.single_image.structure import bridged_tracks, structure_tracks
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
    # (with what the references' own pose errors carry to it)
    assert f.reference_covariance is not None and f.reference_covariance.shape == (6, 6)
    assert (f.accuracy_m, f.accuracy_deg) == accuracy_radii(
        f.covariance, CONFIG.uncertainty, ref_cov6=f.reference_covariance
    )
    g = CONFIG.gates
    lim_m, lim_deg = accuracy_radii(f.covariance, CONFIG.uncertainty, 1.0 - g.max_wrong_probability,
                                    f.reference_covariance)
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


@pytest.mark.shared_data("strecha-fountain")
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


# ----------------------------------------------------------------------- query-reference 2D-2D constraints
FORWARD = replace(SCENE, motion="forward", step_m=2.0, ref_offset_m=0.3, ref_rot_jitter_deg=2.0, seed=1)


@pytest.fixture(scope="module")
def forward():
    return make_batch(num_frames=8, num_references=3, config=FORWARD)


def test_pair_constraints_claim_a_forward_frame_that_2d3d_alone_leaves_too_uncertain(forward) -> None:
    # A drive-like scene (query and references nearly on one line, looking along it): from the 2D-3D points
    # alone frame 0's 99 % position radius is > 0.5 m (refused); with the query-reference 2D-2D matches as
    # two-view points the rotation / baseline direction are pinned and the frame is claimed, and right.
    fr = forward.batch.frames[0]
    gt = forward.gt_cam_from_world[fr.image_id]
    off = Localizer(CONFIG.merged({"single_image": {"pair_constraints": False}}))  # type: ignore[arg-type]
    r_off = off.localize(QueryBatch([fr], query_id="f"), forward.references)
    assert r_off.frames[0].status == FrameStatus.TOO_UNCERTAIN, r_off.frames[0]
    on = Localizer(CONFIG)
    assert CONFIG.single_image.pair_constraints
    r_on = on.localize(QueryBatch([fr], query_id="f"), forward.references)
    (f,) = r_on.frames
    assert f.status == FrameStatus.LOCALIZED, f.reason
    g_on, g_off = r_on.diagnostics["single_image"]["gates"], r_off.diagnostics["single_image"]["gates"]
    assert g_on["pair_points"] >= 30 and g_on["inliers"] == g_off["inliers"]
    assert g_on["position_m_limit"] < 0.5 * g_off["position_m_limit"], (g_on, g_off)
    dt, dr = pose_errors(f.cam_from_world, gt)
    assert dt < 0.05 and dr < 0.3, (dt, dr)
    assert f.accuracy_m is not None and dt < 3 * f.accuracy_m


def test_pair_points_are_epipolar_consistent_and_skip_the_2d3d_keypoints(localizer, lateral) -> None:
    fr = lateral.batch.frames[0]
    refs = lateral.references
    gt = lateral.gt_cam_from_world[fr.image_id]
    qf = localizer.backend.extract(fr.image)
    rfeats = [localizer.reference_features(r) for r in refs]
    matches = [localizer.backend.match(qf, f) for f in rfeats]
    # corrupt half of the first candidate's matches (random reference keypoints: off their epipolar lines)
    rng = np.random.default_rng(0)
    bad = matches[0].indices.copy()
    bad[::2, 1] = rng.integers(0, len(rfeats[0].keypoints), len(bad[::2]))
    matches[0] = Matches(bad, matches[0].scores)
    exclude = matches[1].indices[:10, 0]
    pp = pair_points(qf.keypoints, fr.camera, gt.inverse(), [0, 1, 2], rfeats, matches, refs, exclude,
                     CONFIG.single_image.pair_triangulation)
    assert pp.shape[1] == PAIR_COLUMNS and len(pp) >= 50
    q = pp[:, 0].astype(np.int64)
    assert len(np.unique(q)) == len(q) and not np.isin(q, exclude).any()
    uv, front = project(fr.camera, gt.transform(pp[:, 1:4]))
    assert front.all() and np.max(np.linalg.norm(uv - qf.keypoints[q], axis=1)) <= 2.0 + 1e-6
    for r in np.unique(pp[:, 4]).astype(int):
        sel = pp[:, 4] == r
        uv, _ = project(refs[r].camera, refs[r].cam_from_world.transform(pp[sel, 1:4]))
        assert np.max(np.linalg.norm(uv - pp[sel, 5:7], axis=1)) <= 2.0 + 1e-6
    # most corrupted matches are rejected (a random keypoint rarely lies within 2 px of the epipolar line)
    kept0 = pp[pp[:, 4] == 0, 0].astype(np.int64)
    assert np.isin(kept0, bad[::2, 0]).sum() < 0.2 * len(bad[::2]), (np.isin(kept0, bad[::2, 0]).sum(), len(bad))
    assert np.isin(kept0, bad[1::2, 0]).sum() > 0.3 * len(bad[1::2])  # the intact ones mostly stay


def test_per_group_pixel_sigma_keeps_the_along_track_uncertainty_of_the_2d3d_points() -> None:
    # Collinear views A (10 m behind), query, B (10 m ahead), all looking along +z. 2D-3D points (query + A + B)
    # with 2 px noise carry the along-track position; 200 pair points (query + A) with 0.3 px noise cannot (their
    # epipolar constraint is blind to a motion along the baseline). With one sigma per group the pairs pin the
    # rotation but leave the along-track sigma; one common sigma would shrink it by the pairs' precision.
    from service.localization.camera import Camera

    cam = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    rng = np.random.default_rng(1)
    q = Rigid3.identity()  # world_from_cam of the query = cam_from_world (identity)
    A = Rigid3(np.eye(3), np.array([0.0, 0.0, 10.0]))  # cam_from_world: centre at z = -10
    B = Rigid3(np.eye(3), np.array([0.0, 0.0, -10.0]))  # centre at z = +10

    def pts(n: int, zmin: float) -> np.ndarray:
        return np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(zmin, zmin + 30, n)])

    X3, X2 = pts(25, 15.0), pts(200, 5.0)
    X = np.concatenate([X3, X2])
    uvq = project(cam, X)[0] + np.concatenate([rng.normal(0, 2.0, (25, 2)), rng.normal(0, 0.3, (200, 2))])
    ra = project(cam, A.transform(X))[0] + np.concatenate([rng.normal(0, 2.0, (25, 2)), rng.normal(0, 0.3, (200, 2))])
    rb = project(cam, B.transform(X3))[0] + rng.normal(0, 2.0, (25, 2))
    rp = np.concatenate([np.arange(225), np.arange(25)])
    rv = np.concatenate([np.zeros(225, np.int64), np.ones(25, np.int64)])
    ruv = np.concatenate([ra, rb])
    args = (q, cam, X, uvq, rp, rv, ruv, [A, B], [cam, cam])
    only3 = np.arange(225) < 25
    C3, s3 = pose_covariance_by_group(q, cam, X3, uvq[:25], np.concatenate([np.arange(25), np.arange(25)]),
                                      np.concatenate([np.zeros(25, np.int64), np.ones(25, np.int64)]),
                                      np.concatenate([ra[:25], rb]), [A, B], [cam, cam], np.zeros(25, np.int64),
                                      huber_px=10.0)
    C, s = pose_covariance_by_group(*args, group=(~only3).astype(np.int64), huber_px=10.0)
    C1, s1 = pose_covariance_by_group(*args, group=np.zeros(225, np.int64), huber_px=10.0)
    assert C3 is not None and C is not None and C1 is not None
    # (true points, not refined ones: the 2D-3D residuals are not reduced by a fit, hence > 2 px)
    assert 2.0 < s[0] < 3.5 and 0.5 <= s[1] < 0.8  # each group its own noise (the pairs near the 0.5 px floor)
    z3, z, z1 = (float(np.sqrt(c[5, 5])) for c in (C3, C, C1))
    assert z > 0.7 * z3, (z, z3)  # the pairs do not know the along-track position ...
    assert z1 < 0.6 * z, (z1, z)  # ... which a common sigma would pretend they do
    rot3, rot = (float(np.sqrt(np.trace(c[:3, :3]))) for c in (C3, C))
    assert rot < 0.5 * rot3, (rot, rot3)  # while they pin the rotation


def _three_view_points(rng: np.random.Generator, n: int):
    """n points seen by a query at the origin and references A (z = -10) and B (x = 3, z = -6), OpenCV axes."""
    from service.localization.camera import Camera

    cam = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    A = Rigid3(np.eye(3), np.array([0.0, 0.0, 10.0]))  # cam_from_world
    B = Rigid3(np.eye(3), np.array([-3.0, 0.0, 6.0]))
    X = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(15, 45, n)])
    return cam, A, B, X


def test_structure_agreement_finds_a_consistently_wrong_source():
    # Four sources of points, pixel noise 0.5 px everywhere. When every source is right, leaving one out moves
    # the pose as far as the covariance says (variance factor ~1); when one source's points are all displaced
    # the same way (a consistent error that no residual of its own views can show, the points being re-fitted),
    # the others pull the pose elsewhere and the factor grows far beyond 1.
    from service.localization.single_image.pairs import pose_covariance_and_agreement

    rng = np.random.default_rng(3)
    cam, A, B, X = _three_view_points(rng, 160)
    src = np.repeat(np.arange(4), 40)
    q = Rigid3.identity()

    def factor(X_obs: np.ndarray) -> float:
        noise = lambda: rng.normal(0, 0.5, (160, 2))  # noqa: E731
        uvq = project(cam, X)[0] + noise()
        ra = project(cam, A.transform(X_obs))[0] + noise()
        rb = project(cam, B.transform(X_obs))[0] + noise()
        rp = np.concatenate([np.arange(160), np.arange(160)])
        rv = np.concatenate([np.zeros(160, np.int64), np.ones(160, np.int64)])
        # the refinement's points: triangulated from the references (here: the displaced ones, as a wrong
        # reference-reference match gives them)
        C, _, ag = pose_covariance_and_agreement(
            q, cam, X_obs, uvq, rp, rv, np.concatenate([ra, rb]), [A, B], [cam, cam], np.zeros(160, np.int64),
            src, huber_px=10.0,
        )
        assert C is not None and ag is not None and ag.groups == 4
        return ag.variance_factor

    ok = [factor(X) for _ in range(5)]
    assert 0.2 < float(np.median(ok)) < 3.0, ok
    Xb = X.copy()
    Xb[src == 2, 2] += 2.0  # one source 2 m too deep
    assert factor(Xb) > 10.0 * float(np.median(ok))


def test_more_reference_views_adds_only_consistent_views():
    from service.localization.batch.structure import Observations
    from service.localization.single_image.structure import more_reference_views

    rng = np.random.default_rng(4)
    cam, A, B, X = _three_view_points(rng, 30)
    refs = [ReferenceView(f"r{i}", cam, T) for i, T in enumerate([A, B])]
    kp_b = project(cam, B.transform(X))[0]
    kp_b[20:] += 30.0  # the last ten matched to the wrong keypoint in B
    from service.localization.features.base import Features

    fb = Features(kp_b.astype(np.float32), np.zeros((30, 128), np.float32), np.ones(30, np.float32),
                  (cam.width, cam.height), "test")
    m = Matches(np.column_stack([np.arange(30), np.arange(30)]).astype(np.int64), np.ones(30, np.float32))
    seen = Observations(np.arange(30), np.zeros(30, np.int64), np.zeros((30, 2)))  # every point already in A
    extra = more_reference_views(X, np.arange(30), seen, [0, 1], [fb, fb], [m, m], refs, 4.0)
    assert set(extra.view.tolist()) == {1}  # A observes them already
    assert sorted(extra.point.tolist()) == list(range(20))
    assert np.allclose(extra.uv, kp_b[:20])


class RealScene:
    """A dev scene as the real-scene single-image tests read it: the scene, its ground truth (cam_from_world per
    image) and its reference views (their features, once extracted, kept on the views)."""

    def __init__(self, name: str) -> None:
        from service.localization.io.scene import load_groundtruth, load_scene

        d = shared_data(name) / name
        self.scene, self.gt = load_scene(d), load_groundtruth(d)
        assert self.gt is not None
        self.refs = self.scene.reference_views()

    def frames(self, numbers: tuple[int, ...]):
        """``(sequence index, frame index, sequence, frame)`` of the KITTI frames ``image_0/<number>.png``."""
        names = {f"image_0/{n:06d}.png" for n in numbers}
        for si, seq in enumerate(self.scene.sequences):
            for fi, fr in enumerate(self.scene.batch(seq).frames):
                if fr.image_id in names:
                    yield si, fi, seq, fr


@pytest.fixture(scope="module")
def real_scenes():
    """Each dev scene loaded once for the module (``real_scenes(name)``): its reference features are extracted
    once, not once per test."""
    loaded: dict[str, RealScene] = {}

    def get(name: str) -> RealScene:
        if name not in loaded:
            loaded[name] = RealScene(name)
        return loaded[name]

    return get


@pytest.fixture(scope="module")
def default_localizer() -> Localizer:
    """The default config's localizer shared by the real-scene tests: its retrieval indices and reference
    structures (per reference set / reference and pose, deterministic) are built once for the module."""
    return Localizer(load_config("default"))


def sharing_caches(base: Localizer, overrides: dict) -> Localizer:
    """A localizer for ``base``'s config with ``overrides`` (gates / single_image only) that reuses ``base``'s
    retrieval stage and structure cache: both depend on the features and candidates configs, which the overrides
    leave alone (checked)."""
    loc = Localizer(base.config.merged(overrides))  # type: ignore[arg-type]
    assert loc.config.features == base.config.features and loc.config.candidates == base.config.candidates
    assert set(overrides) <= {"gates", "single_image"}, overrides
    loc.retrieval = base.retrieval
    loc.single_image.structures = base.single_image.structures
    return loc


@pytest.mark.shared_data("kitti02-street")
def test_street_density_frames_get_a_right_pose_and_no_wrong_claim(real_scenes, default_localizer) -> None:
    # kitti02-street (references ~5 m apart along a street), six of the frames that were hardest for the single
    # image (bench/README.md, "Issue 20 §1 (h20si)"), each sent alone with a 5 m GPS prior. With the claim gate
    # opened, the pose the path finds is within (0.25 m, 2 deg) of the truth for 3 of the 6 with the default
    # (K 5 candidates, 4 structure neighbours, more views), 0 of 6 with K 3 / 2 neighbours: floor 2. With the
    # default gate, nothing claimed is wrong (> 0.5 m or 5 deg).
    street = real_scenes("kitti02-street")
    gt, refs = street.gt, street.refs
    gated = default_localizer
    opened = sharing_caches(gated, {"gates": {"wrong_position_m": 100.0, "wrong_rotation_deg": 179.0}})
    right = wrong_claims = seen = 0
    for si, fi, seq, fr in street.frames((102, 105, 143, 221, 224, 262)):
        seen += 1
        rng = np.random.default_rng(1000 * si + fi)
        one = QueryBatch([fr], prior=PositionPrior(gt[fr.image_id].inverse().t + rng.normal(0, 5.0, 3), 10.0),
                         query_id=seq.query_id)
        f_open = opened.localize(one, refs).frames[0]
        if f_open.cam_from_world is not None:
            dt, dr = pose_errors(f_open.cam_from_world, gt[fr.image_id])
            right += int(dt <= 0.25 and dr <= 2.0)
        f = gated.localize(one, refs).frames[0]
        if f.status == FrameStatus.LOCALIZED:
            dt, dr = pose_errors(f.cam_from_world, gt[fr.image_id])
            wrong_claims += int(dt > 0.5 or dr > 5.0)
    assert seen == 6
    assert right >= 2, right
    assert wrong_claims == 0


@pytest.mark.shared_data("kitti00", "kitti02-street")
def test_two_view_structure_keeps_the_wide_scale_a_third_view_earns_the_narrow_one(real_scenes,
                                                                                     default_localizer) -> None:
    # kitti00 (references 22 m apart along a straight road): frames 117 / 146 / 197 get poses 0.5-1.5 m off that
    # every source agrees on, on points no third reference sees (``more_views`` 0); at ``sigma_scale`` 1.0 for
    # every pose two of them are claimed (bench/README.md, "Session 9 — si"). The default keeps 1.6 for them and
    # claims none wrong; kitti02-street 024 / 140 (5 m references, 56 / 48 third-view observations, poses
    # 0.17 / 0.12 m off) are claimed only at the verified scale.
    locs = {"default": default_localizer,
            "wide": sharing_caches(default_localizer, {"single_image": {"verified_sigma_scale": None}}),
            "everywhere": sharing_caches(default_localizer, {"single_image": {"sigma_scale": 1.0}})}
    claimed: dict[str, list[tuple[str, float, float]]] = {"default": [], "wide": [], "everywhere": []}
    for scene_name, frames in (("kitti00", (117, 146, 197)), ("kitti02-street", (24, 140))):
        real = real_scenes(scene_name)
        for si, fi, seq, fr in real.frames(frames):
            rng = np.random.default_rng(1000 * si + fi)
            prior = PositionPrior(real.gt[fr.image_id].inverse().t + rng.normal(0, 5.0, 3), 10.0)
            for key, loc in locs.items():
                f = loc.localize(QueryBatch([fr], prior=prior, query_id=seq.query_id), real.refs).frames[0]
                if f.status == FrameStatus.LOCALIZED:
                    claimed[key].append((fr.image_id, *pose_errors(f.cam_from_world, real.gt[fr.image_id])))
    wrong = {k: [c for c in v if c[1] > 0.5 or c[2] > 5.0] for k, v in claimed.items()}
    assert wrong["everywhere"], claimed  # the narrow scale alone claims kitti00's two-view poses
    assert not wrong["default"] and not wrong["wide"], claimed
    assert len(claimed["default"]) > len(claimed["wide"]), claimed  # the third view earns claims


def test_claim_scale_is_the_verified_one_only_where_a_third_view_checks_the_structure() -> None:
    cfg = SingleImageConfig()
    for views, expected in ((0, cfg.sigma_scale), (cfg.verified_min_views - 1, cfg.sigma_scale),
                            (cfg.verified_min_views, cfg.verified_sigma_scale), (200, cfg.verified_sigma_scale)):
        gates: dict = {"more_views": views}
        assert claim_sigma_scale(cfg, gates) == expected and gates["sigma_scale"] == expected
    assert cfg.verified_sigma_scale is not None and cfg.verified_sigma_scale < cfg.sigma_scale
    assert claim_sigma_scale(cfg, {}) == cfg.sigma_scale  # no more_views measured: the wide scale
    off = SingleImageConfig(verified_sigma_scale=None)
    assert claim_sigma_scale(off, {"more_views": 200}) == off.sigma_scale


def test_reference_clusters_split_at_a_gap_of_several_spacings_and_map_point_sources() -> None:
    # Two groups of four references 5 m apart along z, 20 m between the groups, and one unused reference.
    z = np.array([0.0, 5.0, 10.0, 15.0, 35.0, 40.0, 45.0, 50.0, 500.0])
    world_centres = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    used = np.arange(8)
    lab = reference_clusters(world_centres, used, 2.5)
    assert list(lab[:4]) == [0] * 4 and list(lab[4:8]) == [1] * 4 and lab[8] == -1
    # Evenly spaced references are one cluster at any ratio above 1.
    even = reference_clusters(world_centres[:4], np.arange(4), 1.5)
    assert len(set(even.tolist())) == 1
    # Points of pairs (0, 1) and (2, 3) are one source with the clusters, two without; a cross-gap pair is its own.
    tracks = np.zeros((3, 11))
    tracks[:, 5] = [0, 2, 1]
    tracks[:, 8] = [1, 3, 5]
    pairs = np.zeros((2, PAIR_COLUMNS))
    pairs[:, 4] = [0, 3]
    by_pair = point_sources(tracks, pairs, 9)
    by_cluster = point_sources(tracks, pairs, 9, lab)
    assert by_pair[0] != by_pair[1] and by_cluster[0] == by_cluster[1] != by_cluster[2]
    assert by_pair[3] != by_pair[4] and by_cluster[3] == by_cluster[4]
