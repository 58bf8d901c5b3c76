"""Reference registration (service/localization/registration/): refined references closer to the truth than
the stated ones, wrong pairs rejected, honest covariances (NEES near 6 over independent draws), a capture-common
offset not averaged away, metric batch constraints, incremental registration; and on a real scene."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _infra import shared_file
from _registration_scene import make_street

from service.geometry import Rigid3, matrix_to_rotvec, rotvec_to_matrix
from service.localization.features.registry import get_backend
from service.localization.registration import (
    BatchConstraint,
    RegisteredReference,
    RegistrationConfig,
    pose_error_world,
    refined_views,
    register_incremental,
    register_references,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="module")
def backend():
    return get_backend("sift")


def _errors(poses: dict[str, Rigid3], truth: dict[str, Rigid3]) -> np.ndarray:
    return np.array([pose_error_world(poses[k], truth[k]) for k in sorted(poses)])


def _relative(e: np.ndarray) -> float:
    """Mean distance of the position errors from their mean (what the absolute frame does not explain)."""
    return float(np.linalg.norm(e[:, 3:] - e[:, 3:].mean(0), axis=1).mean())


def test_refined_references_are_closer_to_the_truth(backend) -> None:
    st = make_street(n=8, key=backend.key, seed=11)
    stated_before = [v.cam_from_world.to_qt7() for v in st.views]
    res = register_references(st.views, backend=backend)
    truth = {v.ref_id: T for v, T in zip(st.views, st.truth, strict=True)}
    assert sorted(res.references) == sorted(truth) and not res.unregistered
    e_stated = _errors({v.ref_id: v.cam_from_world for v in st.views}, truth)
    e_ref = _errors({k: r.cam_from_world for k, r in res.references.items()}, truth)
    rot_s, rot_r = np.degrees(np.linalg.norm(e_stated[:, :3], axis=1)), np.degrees(np.linalg.norm(e_ref[:, :3], axis=1))
    assert np.median(rot_r) < 0.7 * np.median(rot_s), (np.median(rot_r), np.median(rot_s))
    assert _relative(e_ref) < 0.5 * _relative(e_stated), (_relative(e_ref), _relative(e_stated))
    # the stated poses are untouched; refined views carry the refined pose, covariance and provenance
    assert all(np.array_equal(v.cam_from_world.to_qt7(), q) for v, q in zip(st.views, stated_before, strict=True))
    out = refined_views(st.views, res)
    r0 = res.references[st.views[0].ref_id]
    assert out[0].pose_covariance is not None and out[0].pose_covariance.shape == (6, 6)
    assert np.allclose(out[0].cam_from_world.t, r0.cam_from_world.t)
    assert out[0].attribution["stated_cam_from_world_qt7"] == [float(x) for x in st.views[0].cam_from_world.to_qt7()]
    prov = r0.provenance
    assert prov["version"].startswith("marloc-registration/") and prov["pairs"] and prov["observations"] > 50
    assert np.all(np.linalg.eigvalsh(r0.covariance) > 0)
    back = RegisteredReference.from_dict(json.loads(json.dumps(r0.to_dict())))
    assert np.allclose(back.cam_from_world.matrix(), r0.cam_from_world.matrix())
    assert np.allclose(back.covariance, r0.covariance) and back.provenance == r0.provenance


def test_wrong_pairs_are_rejected(backend) -> None:
    """One reference's image was taken 25° away from its stated heading (a mislabelled photo): every pair with it
    contradicts the priors and is rejected, the others are registered as without it; a reference whose features
    come from somewhere else entirely finds no inliers."""
    st = make_street(n=8, key=backend.key, seed=12)
    ref_st = make_street(n=8, key=backend.key, seed=12)
    bad = st.views[3]
    turned = make_street(n=8, key=backend.key, seed=12, yaw_offset_deg={3: 25.0})
    bad.features = turned.views[3].features
    other = make_street(n=8, key=backend.key, seed=99).views[5]
    st.views[5].features = other.features
    res = register_references(st.views, backend=backend)
    with_bad = [p for p in res.pairs if bad.ref_id in (p["a"], p["b"])]
    assert with_bad and all(p["status"] != "accepted" for p in with_bad), with_bad
    assert any(p["status"].endswith("disagrees_with_priors") for p in with_bad), with_bad
    with_other = [p for p in res.pairs if st.views[5].ref_id in (p["a"], p["b"])]
    assert with_other and all(p["status"] in ("too_few_matches", "too_few_inliers") for p in with_other)
    assert bad.ref_id in res.unregistered and st.views[5].ref_id in res.unregistered
    truth = {v.ref_id: T for v, T in zip(st.views, st.truth, strict=True)}
    good = [v.ref_id for v in st.views if v.ref_id not in (bad.ref_id, st.views[5].ref_id)]
    clean = register_references([v for v in ref_st.views if v.ref_id in good], backend=backend)
    e_res = _errors({k: res.references[k].cam_from_world for k in good}, truth)
    e_clean = _errors({k: clean.references[k].cam_from_world for k in good}, truth)
    assert np.abs(e_res - e_clean).max() < 0.05, np.abs(e_res - e_clean).max()


def _nees(res, views, truth) -> float:
    vals = []
    for v, T in zip(views, truth, strict=True):
        r = res.references[v.ref_id]
        e = pose_error_world(r.cam_from_world, T)
        vals.append(float(e @ np.linalg.solve(r.covariance, e)))
    return float(np.mean(vals))


def _nees_without_common(res, views, truth) -> float:
    """NEES against the covariance less its capture-common term (what averaging the priors down would state)."""
    vals = []
    for v, T in zip(views, truth, strict=True):
        r = res.references[v.ref_id]
        e = pose_error_world(r.cam_from_world, T)
        vals.append(float(e @ np.linalg.solve(r.covariance - r.common_covariance, e)))
    return float(np.mean(vals))


def test_covariance_is_not_over_confident_over_independent_draws(backend) -> None:
    """NEES of the refined poses (6 dof) averaged over draws of independent stated errors: not above 6 (nothing
    over-stated), and not far below it. Six references cannot show that their errors are independent (the
    variance component's standard error is ~0.3), so the common share's posterior mean keeps part of the stated
    variance and the mean NEES is below 6, not far below."""
    conf = RegistrationConfig(max_points_per_pair=80)
    nees = []
    for seed in range(12):
        st = make_street(n=6, key=backend.key, seed=100 + seed)
        res = register_references(st.views, conf, backend=backend)
        nees.append(_nees(res, st.views, st.truth))
    m = float(np.mean(nees))
    assert 1.5 < m < 8.0, (m, np.round(nees, 2))


def test_a_common_offset_the_sigmas_do_not_state_is_covered(backend) -> None:
    """Known model error: every draw's priors share one offset N(0, (σ/2)²) per axis on top of their independent
    errors of the stated σ, which the stated sigmas do not include (they state the independent part only). The
    scatter of the priors shows nothing (λ ≈ 1), so a covariance that averages the priors down (σ/√N) is far too
    small; the common share that the data cannot rule out brings the mean NEES back near 6."""
    conf = RegistrationConfig(max_points_per_pair=80)
    rng = np.random.default_rng(21)
    full, averaged = [], []
    for seed in range(10):
        cp = rng.normal(0, 0.25, 3)
        cr = rng.normal(0, np.radians(0.5), 3)
        st = make_street(n=8, key=backend.key, seed=200 + seed, common_pos=cp, common_rot=cr)
        res = register_references(st.views, conf, backend=backend)
        full.append(_nees(res, st.views, st.truth))
        averaged.append(_nees_without_common(res, st.views, st.truth))
    m, m0 = float(np.mean(full)), float(np.mean(averaged))
    assert m0 > 12.0, (m0, np.round(averaged, 1))
    assert 3.5 < m < 9.0, (m, np.round(full, 2))


def test_a_common_offset_is_not_averaged_away(backend) -> None:
    """All references of one capture share one error of the stated size (plus a little of their own): the images
    cannot see it, so the refined covariance keeps about the stated marginal instead of σ/√N."""
    st = make_street(n=8, key=backend.key, seed=13, common_pos=np.array([0.45, -0.35, 0.3]),
                     common_rot=np.radians([0.8, -0.6, 0.7]), independent_scale=0.1)
    res = register_references(st.views, backend=backend)
    vc = res.variance_components["drive"]
    assert vc["position"] < 0.3 and vc["orientation"] < 0.3, vc
    sig = np.array([r.position_sigma_m for r in res.references.values()])
    assert np.all(sig > 0.4), sig.min()
    assert _nees(res, st.views, st.truth) < 12.0
    # the same independent draws stated honestly as independent average down, partly: eight references cannot
    # rule out a common share of ~0.3 of the stated variance (λ's standard error), which they keep
    ind = make_street(n=8, key=backend.key, seed=13)
    res_i = register_references(ind.views, backend=backend)
    sig_i = np.median([r.position_sigma_m.mean() for r in res_i.references.values()])
    assert sig_i < 0.85 * np.median(sig.mean(axis=1)) and sig_i < 0.45, (sig_i, np.median(sig.mean(axis=1)))


def test_batch_constraints_add_metric_relative_poses(backend) -> None:
    """Metric relative poses of neighbouring references (as a localized batch's VIO measures them) make the
    references' relative positions more consistent than the images and priors alone."""
    st = make_street(n=6, key=backend.key, seed=14)
    rng = np.random.default_rng(5)
    cons = []
    for a, b in [(0, 1), (2, 3), (4, 5), (1, 2), (3, 4)]:
        a_from_b = st.truth[a] @ st.truth[b].inverse()  # cam_a_from_cam_b = cam_a_from_world ∘ world_from_cam_b
        noise = Rigid3(rotvec_to_matrix(rng.normal(0, 0.0005, 3)), rng.normal(0, 0.003, 3))
        cov = np.diag([0.0005**2] * 3 + [0.003**2] * 3)
        cons.append(BatchConstraint(st.views[a].ref_id, st.views[b].ref_id, a_from_b @ noise, cov, f"batch{a}"))
    conf = RegistrationConfig(max_points_per_pair=80)
    plain = register_references(st.views, conf, backend=backend)
    with_c = register_references(st.views, conf, batch_constraints=cons, backend=backend)
    truth = {v.ref_id: T for v, T in zip(st.views, st.truth, strict=True)}
    # neighbours' relative poses (cam_a_from_cam_b: independent of the absolute frame, which the priors fix)
    def rel_err(res) -> float:
        out = []
        for a in range(len(st.views) - 1):
            ka, kb = st.views[a].ref_id, st.views[a + 1].ref_id
            est = res.references[ka].cam_from_world @ res.references[kb].cam_from_world.inverse()
            tru = truth[ka] @ truth[kb].inverse()
            out.append(np.linalg.norm(est.t - tru.t))
        return float(np.mean(out))

    assert rel_err(with_c) < 0.5 * rel_err(plain), (rel_err(with_c), rel_err(plain))
    assert with_c.references[st.views[0].ref_id].provenance["batch_constraints"] == ["batch0"]


def test_batch_constraint_from_device_poses() -> None:
    rng = np.random.default_rng(0)
    a = Rigid3(rotvec_to_matrix(rng.normal(0, 0.5, 3)), rng.normal(0, 3, 3))
    b = Rigid3(rotvec_to_matrix(rng.normal(0, 0.5, 3)), rng.normal(0, 3, 3))
    ca, cb = np.diag([1e-4] * 3 + [1e-2] * 3), np.diag([2e-4] * 3 + [3e-2] * 3)
    c = BatchConstraint.from_device_poses("a", a, ca, "b", b, cb, "q")
    assert np.allclose((a @ c.cam_a_from_cam_b).matrix(), b.matrix())
    # Monte Carlo: perturb both device poses on the right with their covariances; the relative pose's right
    # perturbation has the stated covariance (small sigmas: first order holds)
    ca, cb = np.diag([1e-6] * 3 + [4e-6] * 3), np.diag([2e-6] * 3 + [1e-6] * 3)
    c = BatchConstraint.from_device_poses("a", a, ca, "b", b, cb)
    samples = []
    xas, xbs = rng.multivariate_normal(np.zeros(6), ca, 3000), rng.multivariate_normal(np.zeros(6), cb, 3000)
    for xa, xb in zip(xas, xbs, strict=True):
        a2 = a @ Rigid3(rotvec_to_matrix(xa[:3]), xa[3:])
        b2 = b @ Rigid3(rotvec_to_matrix(xb[:3]), xb[3:])
        d = c.cam_a_from_cam_b.inverse() @ (a2.inverse() @ b2)
        samples.append(np.concatenate([matrix_to_rotvec(d.R), d.t]))
    emp = np.cov(np.array(samples).T)
    assert np.allclose(emp, c.covariance, atol=0.1 * np.abs(c.covariance).max()), (emp, c.covariance)


def test_incremental_registration_of_a_new_reference(backend) -> None:
    st = make_street(n=9, key=backend.key, seed=15)
    prev = register_references(st.views[:-1], backend=backend)
    new = st.views[-1]
    res = register_incremental([new], st.views, prev, backend=backend)
    assert list(res.references) == [new.ref_id]
    # only pairs that touch the new reference were matched
    assert res.pairs and all(new.ref_id in (p["a"], p["b"]) for p in res.pairs)
    e_s = pose_error_world(new.cam_from_world, st.truth[-1])
    e_r = pose_error_world(res.references[new.ref_id].cam_from_world, st.truth[-1])
    assert np.linalg.norm(e_r[:3]) < np.linalg.norm(e_s[:3])
    # its position relative to its registered neighbour is better than the stated one
    def centre(T: Rigid3) -> np.ndarray:
        return -T.R.T @ T.t

    nb = st.views[-2].ref_id
    rel_r = centre(res.references[new.ref_id].cam_from_world) - centre(prev.references[nb].cam_from_world)
    rel_s = centre(new.cam_from_world) - centre(st.views[-2].cam_from_world)
    rel_t = centre(st.truth[-1]) - centre(st.truth[-2])
    assert np.linalg.norm(rel_r - rel_t) < np.linalg.norm(rel_s - rel_t)


def test_views_without_features_are_extracted_once_and_kept(backend) -> None:
    """References given as images only (the synthetic renderer's) get the backend's features, kept on the view as
    the pipeline keeps them, and are paired by their stated poses."""
    from evaluation.synthetic import SyntheticConfig, generate_scene

    scene = generate_scene(SyntheticConfig(num_references=3, num_sequences=1, frames_per_sequence=6, seed=3))
    views = scene.reference_views()
    assert all(backend.key not in v.features for v in views)
    res = register_references(views, backend=backend)
    assert all(len(v.features[backend.key]) > 50 for v in views)
    assert res.pairs and res.timings["features"] > 0


@pytest.mark.shared_data("strecha-herzjesus")
def test_real_scene_refined_references_are_closer(backend) -> None:
    shared_file(DATA / "strecha-herzjesus" / "references.noisy-sfm.txt")  # skip on a laptop, fail in CI
    from service.localization.io.scene import load_scene

    scene = load_scene(DATA / "strecha-herzjesus", references="noisy-sfm")
    truth = load_scene(DATA / "strecha-herzjesus").references  # scoring only
    views = scene.reference_views()
    res = register_references(views, backend=backend)
    assert len(res.references) >= 3
    e_s = _errors({k: v.cam_from_world for v in views for k in [v.ref_id] if k in res.references}, truth)
    e_r = _errors({k: r.cam_from_world for k, r in res.references.items()}, truth)
    rot_s, rot_r = np.linalg.norm(e_s[:, :3], axis=1), np.linalg.norm(e_r[:, :3], axis=1)
    assert np.median(rot_r) < np.median(rot_s), (np.degrees(np.median(rot_r)), np.degrees(np.median(rot_s)))
    assert _relative(e_r) < _relative(e_s), (_relative(e_r), _relative(e_s))


def test_nothing_to_register_is_said_not_invented(backend) -> None:
    """No references, or a single one, or references that share nothing: no refined pose, every reference listed
    as unregistered, and refined_views hands the stated views back unchanged."""
    assert register_references([], backend=backend).references == {}
    st = make_street(n=3, key=backend.key, seed=17)
    one = register_references(st.views[:1], backend=backend)
    assert one.references == {} and one.unregistered == [st.views[0].ref_id] and one.pairs == []
    far = make_street(n=2, spacing_m=200.0, key=backend.key, seed=18)
    res = register_references(far.views, backend=backend)
    assert res.references == {} and sorted(res.unregistered) == sorted(v.ref_id for v in far.views)
    assert all(a is b for a, b in zip(refined_views(far.views, res), far.views, strict=True))


def test_common_share_is_the_posterior_mean_of_what_the_scatter_cannot_show() -> None:
    """λ ≈ 0 (no scatter): all common; λ ≈ 1 with many degrees of freedom: little; with few, more (the data cannot
    tell); nothing to check (no dof): the prior mean 0.5; more scatter than stated (λ > 1): less still."""
    from service.localization.registration import common_share

    assert common_share(0.0, 500.0) > 0.9
    assert common_share(1.0, 5000.0) < 0.02
    few, many = common_share(1.0, 20.0), common_share(1.0, 200.0)
    assert 0.15 < few < 0.4 and many < few, (few, many)
    assert common_share(1.0, 0.0) == 0.5
    assert common_share(1.5, 200.0) < many
    assert 0.0 <= common_share(-3.0, 10.0) <= 1.0 and 0.0 <= common_share(9.0, 10.0) <= 1.0


def test_batch_constraints_from_a_batchs_correspondences_are_metric_and_honest() -> None:
    """Two references resected in a batch's device frame from its device-frame points (their stated poses
    unused) give their relative pose with the metric scale; over noise draws its NEES (6 dof, VIO terms off) is
    near 6; one reference, or too few inliers, gives nothing."""
    from service.localization.camera import Camera, project
    from service.localization.registration import batch_constraints_from_correspondences
    from service.localization.types import ReferenceView

    rng = np.random.default_rng(3)
    cam = Camera.pinhole(500.0, 500.0, 319.5, 239.5, 640, 480)
    R0 = np.stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]], 1).astype(float)  # camera looking along world +x
    wfc = [Rigid3(rotvec_to_matrix([0, 0, 0.05]) @ R0, np.array([0.0, 0.5, 1.5])),
           Rigid3(rotvec_to_matrix([0, 0, -0.04]) @ R0, np.array([6.0, -0.3, 1.6]))]
    views = [ReferenceView(ref_id=f"r{k}", camera=cam, cam_from_world=T.inverse()) for k, T in enumerate(wfc)]
    world_from_device = Rigid3(rotvec_to_matrix([0.3, -0.2, 1.0]), np.array([40.0, -7.0, 3.0]))
    pts_w = np.stack([rng.uniform(12, 40, 400), rng.uniform(-8, 8, 400), rng.uniform(-2, 6, 400)], 1)
    truth = wfc[0].inverse() @ wfc[1]
    nees = []
    for _ in range(40):
        P, X2, idx = [], [], []
        for k, T in enumerate(wfc):
            px, ok = project(cam, T.inverse().transform(pts_w))
            ok &= (px[:, 0] >= 0) & (px[:, 0] < 640) & (px[:, 1] >= 0) & (px[:, 1] < 480)
            P.append(world_from_device.inverse().transform(pts_w[ok]))
            X2.append(px[ok] + rng.normal(0, 0.7, (int(ok.sum()), 2)))
            idx.append(np.full(int(ok.sum()), k))
        cons = batch_constraints_from_correspondences(np.concatenate(P), np.concatenate(X2), np.concatenate(idx),
                                                      views, 0.0, 0.0, source="q")  # fmt: skip
        assert len(cons) == 1 and (cons[0].ref_a, cons[0].ref_b, cons[0].source) == ("r0", "r1", "q")
        d = truth.inverse() @ cons[0].cam_a_from_cam_b
        e = np.concatenate([matrix_to_rotvec(d.R), d.t])
        nees.append(float(e @ np.linalg.solve(cons[0].covariance, e)))
    assert np.linalg.norm(cons[0].cam_a_from_cam_b.t - truth.t) < 0.05  # metric: the true 6 m, not up to scale
    assert 3.5 < np.mean(nees) < 9.0, np.mean(nees)
    one = batch_constraints_from_correspondences(P[0], X2[0], idx[0], views, 0.1, 0.01)
    few = batch_constraints_from_correspondences(np.concatenate(P), np.concatenate(X2), np.concatenate(idx), views,
                                                 0.1, 0.01, min_inliers=10_000)  # fmt: skip
    assert one == [] and few == []
    with_vio = batch_constraints_from_correspondences(np.concatenate(P), np.concatenate(X2), np.concatenate(idx),
                                                      views, 0.1, 0.01)  # fmt: skip
    assert np.all(np.diag(with_vio[0].covariance) > np.diag(cons[0].covariance))


@pytest.mark.shared_data("kitti02-street")
def test_a_localized_batch_measures_its_references_relative_pose() -> None:
    """A kitti02-street batch that localized against two references states their metric relative pose
    (``BatchResult.reference_constraints``), resected in its own device frame: within 3 stated sigmas of the
    exact references' relative pose (scoring only)."""
    shared_file(DATA / "kitti02-street" / "queries.json")  # skip on a laptop, fail in CI
    from service.localization.io.scene import load_scene
    from service.localization.pipeline import Localizer, load_config

    root = DATA / "kitti02-street"
    scene = load_scene(root, root / "queries.json")
    res = Localizer(load_config("default")).localize(scene.batch(scene.sequences[1]), scene.reference_views())
    assert res.status == "localized" and res.reference_constraints, (res.status, res.reason)
    for c in res.reference_constraints:
        assert c.ref_a in res.references_used and c.ref_b in res.references_used
        truth = scene.references[c.ref_a] @ scene.references[c.ref_b].inverse()  # cam_a_from_cam_b
        d = truth.inverse() @ c.cam_a_from_cam_b
        e = np.concatenate([matrix_to_rotvec(d.R), d.t])
        assert float(e @ np.linalg.solve(c.covariance, e)) < 3.0**2 * 6, (e, np.diag(c.covariance))
        assert np.linalg.norm(d.t) < 0.5 and np.linalg.norm(truth.t) > 5.0  # metric: metres apart, cm off
