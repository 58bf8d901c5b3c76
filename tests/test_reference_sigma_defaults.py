"""Per-source defaults for references that state no pose sigma (service.localization.io.reference_sigmas): the
built-in ones, the setting (``MARLOC_REFERENCE_SIGMA_DEFAULTS``) and where the service hands them to the worker."""

from __future__ import annotations

import numpy as np
import pytest
from _cache_helpers import encode, textured_image, upload_meta

from service.api.settings import Settings
from service.geometry import Rigid3
from service.localization.camera import Camera
from service.localization.io.reference_sigmas import ReferenceSigmaDefaults, SigmaDefault, apply_default
from service.localization.types import ReferenceView


def _view(**kw) -> ReferenceView:
    cam = Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))
    return ReferenceView(ref_id="r", camera=cam, cam_from_world=Rigid3.identity(), **kw)


def test_built_in_defaults_keep_unstated_upload_and_scene_references_exact() -> None:
    d = ReferenceSigmaDefaults()
    assert d.for_kind("upload") == SigmaDefault() == d.for_kind("scene")
    assert d.for_kind("mapillary") == SigmaDefault(0.5, 1.0)
    v = _view()
    assert apply_default(v, d.for_kind("upload")) is v  # nothing stated, nothing added: today's behaviour
    with pytest.raises(ValueError, match="unknown reference source kind"):
        d.for_kind("gps")


def test_a_default_fills_only_what_is_not_stated() -> None:
    stated = _view(position_sigma_m=np.array([0.1, 0.2, 0.3]))
    out = apply_default(stated, SigmaDefault(3.0, 5.0))
    assert np.allclose(out.position_sigma_m, [0.1, 0.2, 0.3]) and np.allclose(out.orientation_sigma_deg, 5.0)
    assert stated.orientation_sigma_deg is None  # the input view is not changed


@pytest.mark.parametrize(
    "text, match",
    [
        ("[1, 2]", "JSON object"),
        ('{"phone": null}', "unknown kind"),
        ('{"upload": {"position_sigma_m": -1}}', "position_sigma_m"),
        ('{"upload": {"orientation_sigma_deg": 91}}', "orientation_sigma_deg"),
        ('{"upload": {"position": 1}}', "expected"),
        ('{"upload": {"position_sigma_m": true}}', "position_sigma_m"),
    ],
)
def test_bad_defaults_are_refused(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ReferenceSigmaDefaults.parse(text)


def test_setting_from_env_is_checked_at_start_up_and_reaches_the_worker(tmp_path, monkeypatch) -> None:
    from service.api.service import Service

    text = '{"upload": {"position_sigma_m": 3, "orientation_sigma_deg": 5}, "mapillary": null}'
    monkeypatch.setenv("MARLOC_REFERENCE_SIGMA_DEFAULTS", text)
    s = Settings.from_env(cache_dir=tmp_path / "c")
    assert s.reference_sigma_defaults == text
    parsed = ReferenceSigmaDefaults.parse(s.reference_sigma_defaults)
    assert parsed.for_kind("upload") == SigmaDefault(3.0, 5.0) and parsed.for_kind("mapillary") == SigmaDefault()
    assert parsed.for_kind("scene") == SigmaDefault()  # left out: built-in
    svc = Service(s, start_pool=False)
    try:
        assert svc.pool.spec.kwargs["reference_sigma_defaults"] == text
    finally:
        svc.store.close()
    monkeypatch.setenv("MARLOC_REFERENCE_SIGMA_DEFAULTS", '{"upload": {"position_sigma_m": "far"}}')
    with pytest.raises(ValueError, match="position_sigma_m"):
        Settings.from_env(cache_dir=tmp_path / "c")


def test_worker_hands_the_localizer_stated_sigmas_and_the_source_default(tmp_path) -> None:
    """The worker's views (what Localizer.localize receives): a stated sigma as stated, an unstated upload with
    the configured upload default, a scene reference with the scene default (exact)."""
    from reference_cache.ingest import ingest_upload
    from service.api.worker import LocalizeHandler

    h = LocalizeHandler(
        str(tmp_path / "c"),
        "default",
        None,
        reference_sigma_defaults='{"upload": {"position_sigma_m": 3, "orientation_sigma_deg": 5}}',
    )
    img = encode(textured_image(160, 120, 1))
    recs = [
        ingest_upload(h.store, img, upload_meta("a", position_sigma_m=0.5, capture_id="c1"), backends=[]),
        ingest_upload(h.store, img, upload_meta("b"), backends=[]),
        ingest_upload(h.store, img, upload_meta("s/x", extra={"scene": "s", "image_name": "x"}), backends=[]),
    ]
    got: list = []
    h.localizer.localize = lambda batch, views: got.extend(views) or _empty(batch)  # type: ignore[method-assign]
    from service.api.worker import LocalizeTask
    from service.localization.types import QueryBatch

    h._localize(LocalizeTask(QueryBatch(frames=[]), recs, (recs[0].lat, recs[0].lon, recs[0].h)), recs, set())
    assert len(got) == 3
    a, b, s = (next(v for v in got if v.ref_id.startswith(r.id + "@v")) for r in recs)
    assert np.allclose(a.position_sigma_m, 0.5, atol=1e-6) and a.capture_id == "c1"
    assert np.allclose(a.orientation_sigma_deg, 5.0)  # not stated: the upload default, independently of position
    assert np.allclose(b.position_sigma_m, 3.0) and np.allclose(b.orientation_sigma_deg, 5.0)
    assert s.position_sigma_m is None and s.orientation_sigma_deg is None
    h.store.close()


def _empty(batch):
    from service.localization.types import BatchResult

    return BatchResult(frames=[], world_from_device=None, status="failed", reason="test")


@pytest.mark.parametrize("flag, use", [(None, True), ("1", True), ("false", False)])
def test_refined_poses_reach_the_localizer_unless_turned_off(tmp_path, monkeypatch, flag, use) -> None:
    """``MARLOC_USE_REFINED_POSES`` (default on) decides whether a registered reference's refined pose and
    covariance, or its stated pose and sigmas, are what the worker hands the localizer."""
    from reference_cache.ingest import ingest_upload
    from reference_cache.records import RefinedPose
    from service.api.service import Service
    from service.api.worker import LocalizeHandler, LocalizeTask
    from service.localization.types import QueryBatch

    if flag is None:
        monkeypatch.delenv("MARLOC_USE_REFINED_POSES", raising=False)
    else:
        monkeypatch.setenv("MARLOC_USE_REFINED_POSES", flag)
    s = Settings.from_env(cache_dir=tmp_path / "c")
    assert s.use_refined_poses is use
    svc = Service(s, start_pool=False)
    try:
        kwargs = svc.pool.spec.kwargs
        assert kwargs["use_refined_poses"] is use
    finally:
        svc.store.close()
    h = LocalizeHandler(str(tmp_path / "c"), "default", None, use_refined_poses=kwargs["use_refined_poses"])
    rec = ingest_upload(h.store, encode(textured_image(160, 120, 1)), upload_meta("a", position_sigma_m=0.5),
                        backends=[])
    T = rec.ecef_from_cam
    rec = h.store.put_refined(rec.id, RefinedPose.from_pose(
        Rigid3(T.R, T.t + np.array([0.3, 0.0, 0.0])), covariance=np.diag([1e-6] * 3 + [1e-4] * 3),
        common_covariance=np.zeros((6, 6)), provenance={"pairs": 1}, version="marloc-registration/1",
        registered_at=1766400000.0))
    got: list = []
    h.localizer.localize = lambda batch, views: got.extend(views) or _empty(batch)  # type: ignore[method-assign]
    h._localize(LocalizeTask(QueryBatch(frames=[]), [rec], (rec.lat, rec.lon, rec.h)), [rec], set())
    (v,) = got
    assert (v.pose_covariance is not None) is use
    assert np.allclose(v.position_sigma_m, 0.01 if use else 0.5, atol=1e-6)
    h.store.close()


def test_a_bad_refined_poses_flag_is_refused_at_start_up(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MARLOC_USE_REFINED_POSES", "maybe")
    with pytest.raises(ValueError, match="MARLOC_USE_REFINED_POSES"):
        Settings.from_env(cache_dir=tmp_path / "c")
