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
from reference_cache.register import register_area
from reference_cache.store import NewReference
from reference_cache.stores import open_store
from service import geodesy
from service.cli import main
from service.localization.features.registry import get_backend

ANCHOR = (47.3769, 8.5417, 430.0)


@pytest.fixture(scope="module")
def street():
    return make_street(n=8, seed=3, key=get_backend("sift").key)


def _fill(store, street) -> dict[str, np.ndarray]:
    """Store the street's references (stated poses, sigmas, capture, synthetic features); returns source id ->
    true camera centre in ECEF."""
    img = encode(textured_image(640, 480, 7))
    key = street.key
    truth = {}
    for v, T in zip(street.views, street.truth, strict=True):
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
