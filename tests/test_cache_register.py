"""Reference registration through the store (reference_cache.register): an area's references refined from their
mutual geometry, stored beside the stated poses, handed to the localizer, on demand from the CLI and the API. The
references are a synthetic street (tests/_registration_scene.py: the real matcher, essential matrices and solver run
on synthetic keypoints) stored with their stated (perturbed) poses and sigmas."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _cache_helpers import encode, textured_image
from _registration_scene import make_street

from reference_cache.ingest import geo_register_pose, to_reference_views
from reference_cache.register import register_area, register_new
from reference_cache.store import NewReference
from reference_cache.stores import open_store
from service import geodesy
from service.cli import main
from service.geometry import Rigid3
from service.localization.features.registry import get_backend

ANCHOR = (47.3769, 8.5417, 430.0)


@pytest.fixture(scope="module")
def street():
    return make_street(n=8, seed=3, key=get_backend("sift").key)


def _fill(store, street, only: range | None = None) -> dict[str, np.ndarray]:
    """Store the street's references (stated poses, sigmas, capture, synthetic features; ``only``: these indices);
    returns source id -> true camera centre in ECEF."""
    img = encode(textured_image(640, 480, 7))
    key = street.key
    truth = {}
    for k, (v, T) in enumerate(zip(street.views, street.truth, strict=True)):
        if only is not None and k not in only:
            continue
        (lat, lon, h), q = geo_register_pose(v.cam_from_world, ANCHOR)
        sid = f"street/{v.ref_id}"
        store.put(
            NewReference(
                source="upload", source_id=sid, camera=v.camera, lat=lat, lon=lon, h=h, q_enu_from_cam=q,
                image_bytes=img, image_format="jpeg", features={key: v.features[key]},
                position_sigma_m=0.5, orientation_sigma_deg=1.0, capture_id="drive",
            )
        )  # fmt: skip
        truth[sid] = geodesy.ecef_from_cam_of_enu_pose(T.inverse(), ANCHOR).t
    return truth


def test_register_area_refines_and_stores_beside_the_stated_pose(tmp_path, street):
    store = open_store(tmp_path / "c")
    truth = _fill(store, street)
    before = {r.source_id: r for r in store.list(limit=100).records}
    dry = register_area(store, ANCHOR[0], ANCHOR[1], 200.0, dry_run=True)
    assert dry["registered"] >= 6 and dry["stored"] == 0 and store.stats()["registered"] == 0
    out = register_area(store, ANCHOR[0], ANCHOR[1], 200.0)
    assert out["stored"] == out["registered"] >= 6 and out["pairs_accepted"] > 0 and out["stale"] == []
    assert json.loads(json.dumps(out)) == out  # plain JSON (the API answers it)
    after = {r.source_id: r for r in store.list(limit=100).records}
    err_stated, err_refined = [], []
    for sid, rec in after.items():
        old = before[sid]
        assert np.allclose(rec.ecef_from_cam.t, old.ecef_from_cam.t) and rec.lat == old.lat  # stated: untouched
        assert rec.position_sigma_m == old.position_sigma_m
        if rec.refined is None:
            continue
        assert rec.updated_at > old.updated_at
        assert rec.refined.provenance["stated_updated_at"] == old.updated_at
        err_stated.append(np.linalg.norm(old.ecef_from_cam.t - truth[sid]))
        err_refined.append(np.linalg.norm(rec.refined.ecef_from_cam.t - truth[sid]))
    # the street's relative geometry pulls the references towards the truth (priors 0.5 m per axis)
    assert np.median(err_refined) < 0.7 * np.median(err_stated), (err_stated, err_refined)
    views = to_reference_views(store, list(after.values()), ANCHOR)
    refined = [v for v, r in zip(views, after.values(), strict=True) if r.refined is not None]
    assert refined and all(v.pose_covariance is not None and v.pose_covariance.shape == (6, 6) for v in refined)
    for v in refined:  # the view's sigma fields are the covariance's marginals, in the same world axes
        assert np.allclose(v.position_sigma_m, np.sqrt(np.diag(v.pose_covariance)[3:]))
    assert store.verify().ok
    store.close()


def test_register_cli_and_clear(tmp_path, street, capsys):
    store = open_store(tmp_path / "c")
    _fill(store, street)
    store.close()
    near = f"--near={ANCHOR[0]},{ANCHOR[1]}"
    assert main(["cache", "--cache", str(tmp_path / "c"), "register", near, "--radius", "200"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["stored"] >= 6 and out["seconds_per_reference"] > 0
    assert main(["cache", "--cache", str(tmp_path / "c"), "stats"]) == 0
    assert json.loads(capsys.readouterr().out)["registered"] == out["stored"]
    assert main(["cache", "--cache", str(tmp_path / "c"), "register", near, "--radius", "200", "--clear"]) == 0
    assert json.loads(capsys.readouterr().out)["cleared"] == out["stored"]
    assert main(["cache", "--cache", str(tmp_path / "c"), "register", near, "--radius", "200", "--limit", "3"]) == 1
    assert "register at most 3" in capsys.readouterr().err


def test_references_that_arrive_later_are_registered_incrementally(tmp_path, street):
    """Six references registered, two more arrive: ``register_new`` pairs only those with their nearest stored
    neighbours (at their refined poses), stores the new ones' refined poses beside their stated ones and leaves
    the neighbours' refined poses as they were; the new references end up nearer their neighbours' truth-relative
    geometry than their stated poses were."""
    store = open_store(tmp_path / "c")
    truth = _fill(store, street, range(6))
    first = register_area(store, ANCHOR[0], ANCHOR[1], 200.0)
    assert first["stored"] >= 5
    before = {r.source_id: r for r in store.list(limit=100).records}
    truth.update(_fill(store, street, range(6, 8)))
    new = [r for r in store.list(limit=100).records if r.source_id not in before]
    assert len(new) == 2
    out = register_new(store, [r.id for r in new])
    assert json.loads(json.dumps(out)) == out
    assert out["new"] == 2 and out["stored"] == 2 and out["neighbours_refined"] >= 3
    assert out["pairs_tried"] > 0 and out["seconds_per_new_reference"] > 0 and out["cpu_seconds_per_new_reference"] > 0
    after = {r.source_id: r for r in store.list(limit=100).records}
    for sid, rec in before.items():  # the neighbours' refined poses are not re-stored
        assert rec.refined is None or after[sid].refined.registered_at == rec.refined.registered_at
    err_stated, err_refined = [], []
    for rec in new:
        got = after[rec.source_id]
        assert got.refined is not None and np.allclose(got.ecef_from_cam.t, rec.ecef_from_cam.t)  # stated kept
        err_stated.append(np.linalg.norm(rec.ecef_from_cam.t - truth[rec.source_id]))
        err_refined.append(np.linalg.norm(got.refined.ecef_from_cam.t - truth[rec.source_id]))
    assert np.mean(err_refined) < np.mean(err_stated), (err_stated, err_refined)
    assert register_new(store, ["no-such-reference"])["new"] == 0
    store.close()


def test_the_service_registers_arriving_references_off_the_request_path(tmp_path, street, monkeypatch):
    """``MARLOC_REGISTER_ON_INGEST`` (default off) gives the service an :class:`IngestRegistrar`: ids handed to
    ``Service.register_arrived`` (the upload routes do, after storing) are registered by its thread, and their
    refined poses stored; without the setting nothing is queued. A full queue drops (and counts) the excess."""
    from reference_cache.register import IngestRegistrar
    from service.api.service import Service
    from service.api.settings import Settings

    monkeypatch.delenv("MARLOC_REGISTER_ON_INGEST", raising=False)
    off = Service(Settings.from_env(cache_dir=tmp_path / "off"), start_pool=False)
    try:
        assert off.registrar is None
        off.register_arrived(["anything"])  # nothing to do, nothing raised
    finally:
        off.close()
    monkeypatch.setenv("MARLOC_REGISTER_ON_INGEST", "1")
    svc = Service(Settings.from_env(cache_dir=tmp_path / "on"), start_pool=False)
    try:
        assert isinstance(svc.registrar, IngestRegistrar)
        _fill(svc.store, street, range(6))
        register_area(svc.store, ANCHOR[0], ANCHOR[1], 200.0)
        known = {r.id for r in svc.store.list(limit=100).records}
        _fill(svc.store, street, range(6, 8))
        new = [r.id for r in svc.store.list(limit=100).records if r.id not in known]
        svc.register_arrived(new)
        assert svc.registrar.wait_idle(120.0)
        st = svc.registrar.stats()
        assert st["submitted"] == 2 and st["stored"] == 2 and st["failed_calls"] == 0 and st["pending"] == 0
        assert all(svc.store.get(i).refined is not None for i in new)
    finally:
        svc.close()
    small = IngestRegistrar(open_store(tmp_path / "q"), max_pending=0)
    try:
        assert small.submit(["a", "b"]) == 0 and small.stats()["dropped"] == 2
    finally:
        small.close()
        small.store.close()


def test_stored_batch_constraints_enter_the_registration(tmp_path, street):
    """Batch constraints stored beside the references (metric relative poses as a localized batch measures them)
    are read by the on-demand registration: listed in the summary and the provenance, and the neighbours'
    relative positions come out nearer the truth than without them."""
    from reference_cache.records import StoredBatchConstraint
    from service.geometry import rotvec_to_matrix

    def relative_error(store, ids_by_sid) -> float:
        out = []
        for a, b in zip(sorted(ids_by_sid)[:-1], sorted(ids_by_sid)[1:], strict=True):
            ra, rb = store.get(ids_by_sid[a]).refined, store.get(ids_by_sid[b]).refined
            est = rb.ecef_from_cam.t - ra.ecef_from_cam.t
            out.append(np.linalg.norm(est - (truth[b] - truth[a])))
        return float(np.mean(out))

    plain = open_store(tmp_path / "plain")
    truth = _fill(plain, street)
    register_area(plain, ANCHOR[0], ANCHOR[1], 200.0)
    ids = {r.source_id: r.id for r in plain.list(limit=100).records}
    store = open_store(tmp_path / "c")
    _fill(store, street)
    ids_c = {r.source_id: r.id for r in store.list(limit=100).records}
    assert ids_c == ids  # ids are content-derived: the same references
    rng = np.random.default_rng(5)
    cons = []
    for a in range(len(street.views) - 1):
        sa, sb = f"street/{street.views[a].ref_id}", f"street/{street.views[a + 1].ref_id}"
        a_from_b = street.truth[a] @ street.truth[a + 1].inverse()  # cam_a_from_world ∘ world_from_cam_b
        noise = Rigid3(rotvec_to_matrix(rng.normal(0, 0.0005, 3)), rng.normal(0, 0.003, 3))
        cons.append(StoredBatchConstraint.from_pose(
            ids[sa], ids[sb], a_from_b @ noise, covariance=np.diag([0.0005**2] * 3 + [0.003**2] * 3),
            source=f"batch{a}", version="test/1", created_at=1766400000.0,
        ))  # fmt: skip
    assert store.put_constraints(cons) == len(cons)
    out = register_area(store, ANCHOR[0], ANCHOR[1], 200.0)
    assert out["batch_constraints"] == len(cons)
    first = store.get(ids[f"street/{street.views[0].ref_id}"]).refined
    assert first.provenance["batch_constraints"] and first.provenance["batch_constraints"][0].startswith("batch0#")
    # the same numbers as the in-process registration with these constraints (0.124 -> 0.075 m): the Huber kernel
    # of the between factors takes 3 mm constraints that disagree with the priors' chain by centimetres only in part
    assert relative_error(store, ids) < 0.7 * relative_error(plain, ids), (
        relative_error(store, ids), relative_error(plain, ids))
    plain.close()
    store.close()


def test_a_served_batchs_constraints_are_stored_for_later_registrations(tmp_path, street, monkeypatch):
    """With ``MARLOC_REGISTER_ON_INGEST`` the service hands a localized batch's reference constraints
    (``BatchResult.reference_constraints``) to the registrar thread, which stores them beside the references; a
    batch that did not localize adds nothing; the next registration of the area uses them."""
    from service.api.service import Service
    from service.api.settings import Settings
    from service.localization.registration import BatchConstraint
    from service.localization.types import BatchResult

    monkeypatch.setenv("MARLOC_REGISTER_ON_INGEST", "1")
    svc = Service(Settings.from_env(cache_dir=tmp_path / "on"), start_pool=False)
    try:
        _fill(svc.store, street)
        ids = {r.source_id: r.id for r in svc.store.list(limit=100).records}
        a, b = ids["street/r000"], ids["street/r001"]
        rel = street.truth[0] @ street.truth[1].inverse()
        con = BatchConstraint(a, b, rel, np.diag([1e-6] * 3 + [1e-4] * 3), "q7")
        svc.batch_served(BatchResult(frames=[], world_from_device=None, status="failed", reference_constraints=[con]))
        svc.batch_served(BatchResult(frames=[], world_from_device=Rigid3.identity(), status="localized",
                                     reference_constraints=[con]))  # fmt: skip
        assert svc.registrar.wait_idle(30.0)
        (got,) = svc.store.constraints_among([a, b])
        assert got.source == "q7" and np.allclose(got.cam_a_from_cam_b.matrix(), rel.matrix())
        assert svc.registrar.stats()["constraints_stored"] == 1
        out = register_area(svc.store, ANCHOR[0], ANCHOR[1], 200.0)
        assert out["batch_constraints"] == 1
    finally:
        svc.close()
