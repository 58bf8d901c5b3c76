"""The store contract, one suite over every backend (``store_spec``: sqlite | postgres | postgres-files, see
tests/_store_backends.py): upload ingest, records, validation, queries, idempotency, features, integrity, gc,
concurrent writers and readers."""

from __future__ import annotations

import math
import struct
import threading
import zlib

import numpy as np
import pytest
from _cache_helpers import encode, textured_image, upload_meta
from _store_backends import break_spatial_index, corrupt_blob, downgrade_to_schema_v1, remove_blob, shift_ecef

from reference_cache.backends.rows import SCHEMA_VERSION
from reference_cache.errors import ImageRejectedError, ReferenceNotFoundError, ReferenceValidationError
from reference_cache.images import ImageLimits
from reference_cache.ingest import (
    ensure_features,
    ingest_batch,
    ingest_upload,
    parse_anchor,
    to_reference_views,
)
from reference_cache.records import RefinedPose, StoredBatchConstraint, reference_id
from reference_cache.store import NewReference
from service import geodesy
from service.geometry import Rigid3, matrix_to_quat_wxyz, matrix_to_rotvec, quat_wxyz_to_matrix
from service.localization.camera import Camera
from service.localization.features.registry import get_backend

JPG = encode(textured_image(160, 120, 1))
JPG2 = encode(textured_image(160, 120, 2))


@pytest.fixture()
def store(store_spec):
    return store_spec.open()  # closed (and its database dropped) by store_spec


def test_ingest_get_and_record_fields(store):
    rec = ingest_upload(store, JPG, upload_meta("u1"))
    assert rec.id == reference_id("upload", "u1") and rec.source == "upload"
    assert rec.captured_at_ms == 1714564800000
    assert rec.camera.model == "PINHOLE" and rec.image_format == "jpeg"
    key = get_backend("sift").key
    assert set(rec.features) == {key} and rec.features[key].num_keypoints > 20
    g = store.get(rec.id)
    assert g is not None and g.to_dict() == rec.to_dict()
    assert store.get_by_source("upload", "u1").id == rec.id
    # derived ECEF pose equals the geodesy of the stored geodetic pose
    T = geodesy.ecef_from_cam(rec.lat, rec.lon, rec.h, rec.enu_from_cam_R)
    assert np.allclose(T.t, rec.ecef_from_cam.t, atol=1e-9) and np.allclose(
        T.R, rec.ecef_from_cam.R, atol=1e-12
    )
    assert rec.heading_deg == pytest.approx(0.0, abs=1e-9)  # looking north
    assert store.load_image(rec).shape == (120, 160, 3)
    assert store.verify().ok


def test_reingest_is_idempotent_update(store):
    r1 = ingest_upload(store, JPG, upload_meta("same"))
    r2 = ingest_upload(store, JPG, upload_meta("same", lat=47.38))
    assert r1.id == r2.id and store.count() == 1
    assert r2.lat == 47.38 and r2.features == r1.features  # same image: features reused
    assert r2.created_at == r1.created_at and r2.updated_at >= r1.updated_at
    r3 = ingest_upload(store, JPG2, upload_meta("same"))
    assert r3.image_sha256 != r1.image_sha256
    assert list(r3.features.values())[0].sha256 != list(r1.features.values())[0].sha256
    assert store.count() == 1
    rep = store.verify()
    assert rep.ok and rep.garbage["unreferenced_files"] == 2  # the old image and its features
    assert store.gc()["removed_files"] == 2
    assert store.verify().garbage["unreferenced_files"] == 0


def test_default_source_id_is_image_hash(store):
    meta = upload_meta()
    meta.pop("source_id")
    r1 = ingest_upload(store, JPG, meta)
    r2 = ingest_upload(store, JPG, meta)
    assert r1.id == r2.id and len(r1.source_id) == 64


@pytest.mark.parametrize(
    "patch, field, text",
    [
        ({"position": {"lat": float("nan"), "lon": 8.5, "h": 400}}, "position.lat", "finite"),
        ({"position": {"lat": 91.0, "lon": 8.5, "h": 400}}, "position.lat", "[-90, 90]"),
        ({"position": {"lat": 47.0, "lon": 181.0, "h": 400}}, "position.lon", "[-180, 180]"),
        ({"position": {"lat": 47.0, "lon": 8.0, "h": 1e9}}, "position.h", "100 km"),
        ({"position": {"lat": 47.0, "lon": 8.0}}, "position.h", "required"),
        (
            {"position": {"lat": 47.0, "lon": 8.0, "h": 1, "height_datum": "geoid"}},
            "position.height_datum",
            "",
        ),
        ({"position": {"lat": "47", "lon": 8.0, "h": 1}}, "position.lat", "number"),
        ({"orientation": {"q_enu_from_cam": [1.0, 0.1, 0, 0]}}, "orientation.q_enu_from_cam", "norm"),
        ({"orientation": {"q_enu_from_cam": [1.0, 0, 0]}}, "orientation.q_enu_from_cam", "4 numbers"),
        (
            {"orientation": {"q_enu_from_cam": [1, 0, 0, 0], "rotvec_cam_from_enu": [0, 0, 0]}},
            "orientation",
            "one",
        ),
        ({"orientation": {"quat": [1, 0, 0, 0]}}, "orientation.quat", "unknown"),
        (
            {"camera": {"model": "PINHOLE", "width": 160, "height": 120, "params": [0, 100, 80, 60]}},
            "camera.params[0]",
            "focal",
        ),
        (
            {"camera": {"model": "SPHERICAL", "width": 160, "height": 120, "params": []}},
            "camera.model",
            "spherical",
        ),
        (
            {"camera": {"model": "OPENCV_FISHEYE", "width": 160, "height": 120, "params": [1] * 8}},
            "camera.model",
            "fisheye",
        ),
        (
            {"camera": {"model": "PINHOLE", "width": 160, "height": 120, "params": [100, 100, 80]}},
            "camera.params",
            "4 params",
        ),
        (
            {"camera": {"model": "PINHOLE", "width": 320, "height": 240, "params": [100, 100, 80, 60]}},
            "camera.width",
            "160x120",
        ),
        ({"captured_at": "yesterday"}, "captured_at", "ISO 8601"),
        ({"captured_at": "2024-01-01T00:00:00"}, "captured_at", "timezone"),
        ({"attribution": {"licence": "x"}}, "attribution.licence", "unknown"),
        ({"colour": 1}, "colour", "unknown field"),
        ({"position_sigma_m": -0.1}, "position_sigma_m", "[0, 1000]"),
        ({"position_sigma_m": [0.5, 0.5]}, "position_sigma_m", "3 numbers"),
        ({"position_sigma_m": "1 m"}, "position_sigma_m", "number"),
        ({"orientation_sigma_deg": [1, 1, float("nan")]}, "orientation_sigma_deg[2]", "finite"),
        ({"orientation_sigma_deg": 120}, "orientation_sigma_deg", "[0, 90]"),
        ({"capture_id": ""}, "capture_id", "non-empty"),
        ({"capture_id": "drive\n1"}, "capture_id", "control"),
    ],
)
def test_bad_metadata_is_refused_precisely(store, patch, field, text):
    meta = upload_meta()
    meta.update(patch)
    with pytest.raises(ReferenceValidationError) as ei:
        ingest_upload(store, JPG, meta)
    assert ei.value.field == field, ei.value
    assert text in ei.value.message
    assert ei.value.to_dict()["field"] == field
    assert store.count() == 0


def _png_header_only(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def test_bad_images_are_refused(store):
    with pytest.raises(ImageRejectedError, match="format"):
        ingest_upload(store, b"GIF89a" + b"\0" * 100, upload_meta())
    with pytest.raises(ImageRejectedError, match="empty"):
        ingest_upload(store, b"", upload_meta())
    # decompression bomb: a tiny file whose header claims 60000 x 60000 pixels is refused before decoding
    bomb = _png_header_only(60000, 60000)
    with pytest.raises(ImageRejectedError) as ei:
        ingest_upload(store, bomb, upload_meta(width=60000, height=60000))
    assert ei.value.code == "image_too_large" and ei.value.field == "image"
    with pytest.raises(ImageRejectedError, match="decoded|decode"):
        ingest_upload(store, _png_header_only(160, 120), upload_meta())
    with pytest.raises(ImageRejectedError, match="bytes"):
        ingest_upload(store, JPG, upload_meta(), limits=ImageLimits(max_bytes=100))
    with pytest.raises(ImageRejectedError, match="pixels"):
        ingest_upload(store, JPG, upload_meta(), limits=ImageLimits(max_pixels=1000))
    with pytest.raises(ImageRejectedError):
        ingest_upload(store, JPG[: len(JPG) // 3], upload_meta())
    with pytest.raises(ImageRejectedError, match="format"):
        ingest_upload(
            store,
            encode(textured_image(160, 120), ".png"),
            upload_meta(),
            limits=ImageLimits(formats=("jpeg",)),
        )
    assert store.count() == 0 and store.verify().ok


def test_png_and_grey_images(store):
    grey = textured_image(160, 120, 5)[:, :, 0]
    rec = ingest_upload(store, encode(grey, ".png"), upload_meta("grey"))
    assert rec.image_format == "png" and store.load_image(rec).shape == (120, 160)


def test_orientation_forms_agree(store):
    R = quat_wxyz_to_matrix([0.3, -0.5, 0.6, 0.2])  # camera -> ENU
    q = matrix_to_quat_wxyz(R)
    forms = {
        "a": {"q_enu_from_cam": q.tolist()},
        "b": {"q_cam_from_enu": matrix_to_quat_wxyz(R.T).tolist()},
        "c": {"rotvec_cam_from_enu": matrix_to_rotvec(R.T).tolist()},
        "d": {"q_eus_from_glcam": geodesy.q_eus_from_glcam(q).tolist()},
    }
    recs = [ingest_upload(store, JPG, upload_meta(k, orientation=o), backends=[]) for k, o in forms.items()]
    for r in recs:
        assert np.allclose(r.enu_from_cam_R, R, atol=1e-12), r.source_id


def _put_point(store, sid: str, lat: float, lon: float) -> None:
    store.put(
        NewReference(
            source="upload",
            source_id=sid,
            camera=Camera.pinhole(100, 100, 79.5, 59.5, 160, 120),
            lat=lat,
            lon=lon,
            h=0.0,
            q_enu_from_cam=[1, 0, 0, 0],
            image_bytes=JPG,
            image_format="jpeg",
        )
    )


def test_radius_bbox_paging_nearest_first(store):
    lat0, lon0 = 47.0, 8.0
    rng = np.random.default_rng(0)
    pts = {}
    for i in range(60):
        d = rng.uniform(0, 300)
        a = rng.uniform(0, 2 * np.pi)
        lat = lat0 + d * np.cos(a) / 111_132
        lon = lon0 + d * np.sin(a) / (111_320 * np.cos(np.radians(lat0)))
        pts[f"p{i}"] = (lat, lon)
        _put_point(store, f"p{i}", lat, lon)
    dist = {k: float(geodesy.great_circle_distance_m(lat0, lon0, *v)) for k, v in pts.items()}
    within = sorted((d, k) for k, d in dist.items() if d <= 150)
    page = store.query_radius(lat0, lon0, 150, limit=1000)
    assert [h.record.source_id for h in page.hits] == [k for _, k in within]
    assert page.total == len(within)
    assert all(abs(h.distance_m - dist[h.record.source_id]) < 1e-6 for h in page.hits)
    # paging concatenates to the full list
    got = []
    for off in range(0, len(within), 7):
        got += [h.record.source_id for h in store.query_radius(lat0, lon0, 150, limit=7, offset=off).hits]
    assert got == [k for _, k in within]
    # bounding box
    box = store.query_bbox(lat0 - 0.001, lon0 - 0.001, lat0 + 0.001, lon0 + 0.001, limit=1000)
    exp = {k for k, (la, lo) in pts.items() if abs(la - lat0) <= 0.001 and abs(lo - lon0) <= 0.001}
    assert {h.record.source_id for h in box.hits} == exp and box.total == len(exp)
    ds = [h.distance_m for h in box.hits]
    assert ds == sorted(ds)
    assert store.query_radius(lat0, lon0, 0.0).total in (0, 1)
    assert store.list(limit=5, offset=58).total == 60 and len(store.list(limit=5, offset=58).hits) == 2
    with pytest.raises(ValueError):
        store.query_radius(lat0, lon0, -1)


def test_index_precision_exact_filtering(store):
    # two points 0.1 m apart: the 32-bit R*Tree cannot tell them apart, the exact columns can
    lat0, lon0 = 47.123456789, 8.987654321
    dlat = 0.1 / 111_132
    _put_point(store, "a", lat0, lon0)
    _put_point(store, "b", lat0 + dlat, lon0)
    r = store.query_radius(lat0, lon0, 0.05)
    assert [h.record.source_id for h in r.hits] == ["a"]
    r = store.query_radius(lat0 + dlat, lon0, 0.05)
    assert [h.record.source_id for h in r.hits] == ["b"]
    rec = store.get_by_source("upload", "b")
    assert rec.lat == lat0 + dlat  # exact float64 round trip


def test_antimeridian_and_poles(store):
    _put_point(store, "east", 10.0, 179.9999)
    _put_point(store, "west", 10.0, -179.9999)
    _put_point(store, "pole", 89.99995, 45.0)
    _put_point(store, "pole2", 89.99995, -135.0)
    r = store.query_radius(10.0, 180.0, 100)
    assert {h.record.source_id for h in r.hits} == {"east", "west"}
    r = store.query_bbox(9.0, 179.0, 11.0, -179.0)  # min_lon > max_lon: across the antimeridian
    assert {h.record.source_id for h in r.hits} == {"east", "west"}
    r = store.query_radius(90.0, 0.0, 20)
    assert {h.record.source_id for h in r.hits} == {"pole", "pole2"}


def test_features_keyed_by_backend_and_ensure(store):
    rec = ingest_upload(store, JPG, upload_meta("f"))
    sift = get_backend("sift")
    sift_small = get_backend("sift", {"max_keypoints": 50})
    assert sift.key != sift_small.key
    f_default = ensure_features(store, rec, sift)
    assert f_default.backend == sift.key
    f_small = ensure_features(store, rec, sift_small)  # a "model change": new key, re-extracted
    assert f_small.backend == sift_small.key and len(f_small) <= 50
    rec = store.get(rec.id)
    assert set(rec.features) == {sift.key, sift_small.key}
    assert store.load_features(rec, "sift@other") is None
    np.testing.assert_array_equal(store.load_features(rec, sift_small.key).keypoints, f_small.keypoints)
    assert store.delete_features(keep=[sift.key]) == 1
    assert set(store.get(rec.id).features) == {sift.key}
    # features of a replaced image are refused
    ingest_upload(store, JPG2, upload_meta("f"), backends=[])
    with pytest.raises(ReferenceValidationError, match="changed"):
        store.put_features(rec.id, f_default, image_sha256=rec.image_sha256)
    assert store.verify().ok


def test_to_reference_views(store):
    lat0, lon0, h0 = 47.3769, 8.5417, 430.0
    recs = [
        ingest_upload(store, JPG, upload_meta("v1", lat=lat0 + 1e-4, lon=lon0, h=432.0)),
        ingest_upload(store, JPG2, upload_meta("v2", lat=lat0, lon=lon0 + 2e-4, h=431.0), backends=[]),
    ]
    origin = (lat0, lon0, h0)
    sift = get_backend("sift")
    views = to_reference_views(store, recs, origin, sift)
    assert [v.ref_id for v in views] == [r.id for r in recs]
    for v, r in zip(views, recs, strict=True):
        c_enu = geodesy.enu_from_geodetic(np.array([r.lat, r.lon, r.h]), origin)
        assert np.allclose(v.world_from_cam.t, c_enu, atol=1e-6)
        # camera looks north: its z axis in the ENU world is ~north (rotation by ~distance / R_earth)
        assert np.allclose(v.world_from_cam.R @ [0, 0, 1], [0, 1, 0], atol=1e-5)
        assert v.attribution["source_id"] == r.source_id and v.attribution["license"] == "CC0-1.0"
        assert v.load_image().shape == (120, 160, 3)
    assert sift.key in views[0].features and views[1].features == {}
    views = to_reference_views(store, recs, origin, sift, compute_missing=True)
    assert sift.key in views[1].features
    assert sift.key in store.get(recs[1].id).features  # persisted
    with pytest.raises(ReferenceValidationError):
        to_reference_views(store, recs, (95.0, 0, 0))


def test_pose_sigmas_and_capture_round_trip(store):
    meta = upload_meta("s1", position_sigma_m=0.5, orientation_sigma_deg=[1.0, 2.0, 3.0], capture_id="drive-7")
    rec = ingest_upload(store, JPG, meta)
    assert rec.position_sigma_m == (0.5, 0.5, 0.5)  # one number = the same on every axis
    assert rec.orientation_sigma_deg == (1.0, 2.0, 3.0) and rec.capture_id == "drive-7"
    got = store.get(rec.id)
    assert got.to_dict() == rec.to_dict()
    d = got.to_dict()
    assert d["pose_sigma"]["position_sigma_m"] == [0.5, 0.5, 0.5] and d["capture_id"] == "drive-7"
    assert "ENU" in d["pose_sigma"]["axes"]
    plain = ingest_upload(store, JPG2, upload_meta("s2"), backends=[])
    assert plain.position_sigma_m is None and plain.orientation_sigma_deg is None and plain.capture_id is None
    # a re-ingest is an update of every field: what it no longer states is no longer stated
    again = ingest_upload(store, JPG, upload_meta("s1", position_sigma_m=[0.1, 0.2, 0.3]))
    assert again.id == rec.id and again.position_sigma_m == (0.1, 0.2, 0.3)
    assert again.orientation_sigma_deg is None and again.capture_id is None
    # only position stated: orientation stays unstated
    page = store.list(limit=10)
    assert [r.position_sigma_m for r in page.records] == [(0.1, 0.2, 0.3), None]
    assert store.verify().ok


def test_reference_views_carry_sigmas_in_world_axes_and_defaults(store):
    from service.localization.io.reference_sigmas import ReferenceSigmaDefaults

    lat0, lon0, h0 = 47.3769, 8.5417, 430.0
    stated = ingest_upload(
        store,
        JPG,
        upload_meta("w1", lat=lat0 + 0.05, position_sigma_m=[1.0, 2.0, 3.0], orientation_sigma_deg=[0, 0, 5.0]),
        backends=[],
    )
    plain = ingest_upload(store, JPG2, upload_meta("w2"), backends=[])
    scene_ref = ingest_upload(
        store, JPG2, upload_meta("sc/a.png", extra={"scene": "sc", "image_name": "a.png"}), backends=[]
    )
    views = to_reference_views(store, [stated, plain, scene_ref], (lat0, lon0, h0))
    # ~5.6 km north of the origin: local ENU there is rotated by ~0.05 degrees about east against the world axes
    assert np.allclose(views[0].position_sigma_m, [1.0, 2.0, 3.0], atol=2e-3)
    assert np.allclose(views[0].orientation_sigma_deg, [0.0, 0.0, 5.0], atol=0.01)
    # rotated, not copied: the heading error about local up has a share about the world's north axis
    assert views[0].orientation_sigma_deg[1] == pytest.approx(5.0 * math.sin(math.radians(0.05)), rel=0.01)
    # nothing stated: the built-in defaults (upload and scene: exact)
    assert views[1].position_sigma_m is None and views[1].orientation_sigma_deg is None
    assert views[2].position_sigma_m is None
    defaults = ReferenceSigmaDefaults.parse('{"upload": {"position_sigma_m": 3, "orientation_sigma_deg": 5}}')
    views = to_reference_views(store, [stated, plain, scene_ref], (lat0, lon0, h0), sigma_defaults=defaults)
    assert np.allclose(views[0].position_sigma_m, [1.0, 2.0, 3.0], atol=2e-3)  # a stated sigma is kept
    assert np.allclose(views[1].position_sigma_m, 3.0) and np.allclose(views[1].orientation_sigma_deg, 5.0)
    assert views[2].position_sigma_m is None  # a scene's reference is not an upload


def test_schema_v1_store_is_upgraded_on_open(store_spec):
    """A store whose tables are schema version 1 (no sigma columns) is upgraded when opened: its references read
    back unchanged, stating nothing; new writes state sigmas; it verifies."""
    store = store_spec.open()
    old = ingest_upload(store, JPG, upload_meta("m1"))
    old2 = ingest_upload(store, JPG2, upload_meta("m2", lat=47.3770), backends=[])
    downgrade_to_schema_v1(store)
    store.close()
    store = store_spec.open()
    assert store.stats()["schema_version"] == SCHEMA_VERSION == 4
    assert store.constraints_among([old.id, old2.id]) == []  # version 4's table exists, empty
    got = store.get(old.id)
    assert got is not None and got.position_sigma_m is None and got.capture_id is None
    d_old, d_got = old.to_dict(), got.to_dict()
    assert d_got == d_old
    assert store.query_radius(47.3769, 8.5417, 50.0).records[0].id == old.id
    assert store.verify().ok
    new = ingest_upload(store, JPG2, upload_meta("m2", lat=47.3770, position_sigma_m=2.0, capture_id="c"))
    assert new.id == old2.id and store.get(new.id).position_sigma_m == (2.0, 2.0, 2.0)
    store.close()
    store = store_spec.open()  # opening an upgraded store again changes nothing
    assert store.get(new.id).capture_id == "c" and store.verify().ok


def _refined(rec, dx: float = 0.3) -> RefinedPose:
    T = rec.ecef_from_cam
    cov = np.diag([1e-4, 1e-4, 4e-4, 0.01, 0.01, 0.04])
    cov[3, 4] = cov[4, 3] = 0.002
    return RefinedPose.from_pose(
        Rigid3(T.R, T.t + np.array([dx, 0.0, 0.0])),
        covariance=cov,
        common_covariance=cov * 0.5,
        provenance={"pairs": 3, "points": 120, "batches": []},
        version="marloc-registration/1",
        registered_at=1766400000.0,
    )


def test_refined_pose_is_stored_beside_the_stated_pose(store):
    rec = ingest_upload(store, JPG, upload_meta("r1", position_sigma_m=0.5, capture_id="c"), backends=[])
    other = ingest_upload(store, JPG2, upload_meta("r2", lat=47.3771), backends=[])
    assert rec.refined is None and store.stats()["registered"] == 0
    got = store.put_refined(rec.id, _refined(rec), updated_at=rec.updated_at)
    assert got.updated_at > rec.updated_at  # a new version: the pose the localizer gets changed
    assert np.allclose(got.ecef_from_cam.t, rec.ecef_from_cam.t) and got.lat == rec.lat  # stated pose untouched
    assert np.allclose(got.refined.ecef_from_cam.t, rec.ecef_from_cam.t + [0.3, 0, 0])
    assert np.allclose(got.refined.covariance, _refined(rec).covariance)
    assert got.refined.provenance["pairs"] == 3 and got.refined.version == "marloc-registration/1"
    d = store.get(rec.id).to_dict()
    assert d == got.to_dict() and d["refined_pose"]["position_sigma_m"] == pytest.approx([0.1, 0.1, 0.2])
    assert store.query_radius(rec.lat, rec.lon, 5.0).records[0].refined is not None  # queries carry it
    assert store.stats()["registered"] == 1 and store.verify().ok
    with pytest.raises(ReferenceValidationError) as ei:  # the record changed since it was read
        store.put_refined(rec.id, _refined(rec), updated_at=rec.updated_at)
    assert ei.value.code == "stale_registration"
    bad = _refined(rec)
    bad.covariance = np.ones((6, 5))
    with pytest.raises(ReferenceValidationError):
        store.put_refined(rec.id, bad)
    bad = _refined(rec)
    bad.provenance = {"x": np.float32(1)}
    with pytest.raises(ReferenceValidationError, match="JSON"):
        store.put_refined(rec.id, bad)
    with pytest.raises(ReferenceNotFoundError):
        store.put_refined("ref_nope", _refined(rec))
    # re-ingesting the same stated pose keeps the refinement; another stated pose (or sigma) drops it
    meta = upload_meta("r1", position_sigma_m=0.5, capture_id="c")
    assert ingest_upload(store, JPG, meta, backends=[]).refined is not None
    assert ingest_upload(store, JPG, {**meta, "position_sigma_m": 0.4}, backends=[]).refined is None
    store.put_refined(rec.id, _refined(rec))
    store.put_refined(other.id, _refined(other, 0.1))
    assert store.clear_refined([other.id]) == 1 and store.get(other.id).refined is None
    assert store.get(rec.id).refined is not None
    assert store.clear_refined() == 1 and store.stats()["registered"] == 0
    store.put_refined(rec.id, _refined(rec))
    assert store.delete(rec.id) and store.stats()["registered"] == 0 and store.verify().ok


def _constraint(a, b, t=(1.0, 0.0, 5.0), created=1766400000.0, source="q1") -> StoredBatchConstraint:
    cov = np.diag([1e-6] * 3 + [1e-4] * 3)
    cov[3, 5] = cov[5, 3] = 2e-5
    return StoredBatchConstraint.from_pose(
        a, b, Rigid3(quat_wxyz_to_matrix([0.9990482, 0.0, 0.0436194, 0.0]), np.array(t)), covariance=cov,
        source=source, version="marloc-batch-constraint/1", created_at=created,
    )


def test_batch_constraints_are_stored_beside_the_references(store):
    """Metric relative poses of reference pairs measured by batches: stored and read back exactly (both ends in the
    asked set), refused when malformed or naming a missing reference, the newest 20 per pair kept, dropped with a
    reference's image or the reference; the references' poses are untouched."""
    a = ingest_upload(store, JPG, upload_meta("ca"), backends=[])
    b = ingest_upload(store, JPG2, upload_meta("cb", lat=47.3770), backends=[])
    c3 = ingest_upload(store, encode(textured_image(160, 120, 3)), upload_meta("cc", lat=47.3771), backends=[])
    assert store.put_constraints([_constraint(a.id, b.id), _constraint(b.id, c3.id, source="q2")]) == 2
    got = store.constraints_among([a.id, b.id])
    assert len(got) == 1 and got[0].ref_a == a.id and got[0].ref_b == b.id and got[0].source == "q1"
    want = _constraint(a.id, b.id)
    assert np.allclose(got[0].cam_a_from_cam_b.matrix(), want.cam_a_from_cam_b.matrix(), atol=1e-12)
    assert np.array_equal(got[0].covariance, want.covariance) and got[0].cid is not None
    assert len(store.constraints_among([a.id, b.id, c3.id])) == 2 and store.constraints_among([a.id]) == []
    assert store.get(a.id).to_dict() == a.to_dict()  # the reference itself is untouched
    for bad in (_constraint(a.id, a.id), _constraint(a.id, b.id, t=(math.nan, 0, 0))):
        with pytest.raises(ReferenceValidationError):
            store.put_constraints([bad])
    bad = _constraint(a.id, b.id)
    bad.covariance = -np.eye(6)
    with pytest.raises(ReferenceValidationError):
        store.put_constraints([bad])
    with pytest.raises(ReferenceNotFoundError):
        store.put_constraints([_constraint(a.id, "ref_nope")])
    assert len(store.constraints_among([a.id, b.id])) == 1  # nothing of a refused call was stored
    store.put_constraints([_constraint(b.id, a.id, created=1766400000.0 + k, source=f"n{k}") for k in range(25)])
    kept = store.constraints_among([a.id, b.id])
    assert len(kept) == 20 and {k.source for k in kept} == {f"n{k}" for k in range(5, 25)}  # the newest, any order
    ingest_upload(store, encode(textured_image(160, 120, 9)), upload_meta("cb", lat=47.3770), backends=[])
    assert store.constraints_among([a.id, b.id, c3.id]) == []  # b's image changed: its constraints went
    store.put_constraints([_constraint(a.id, c3.id)])
    assert store.delete(c3.id) and store.constraints_among([a.id, c3.id]) == [] and store.verify().ok


def test_migrate_copies_batch_constraints(store_spec, tmp_path):
    from reference_cache.migrate import migrate
    from reference_cache.stores import open_store

    src = store_spec.open()
    a = ingest_upload(src, JPG, upload_meta("ma"), backends=[])
    b = ingest_upload(src, JPG2, upload_meta("mb", lat=47.3770), backends=[])
    src.put_constraints([_constraint(a.id, b.id), _constraint(b.id, a.id, source="q2", created=1766400001.0)])
    dst = open_store(tmp_path / "dst")
    try:
        rep = migrate(src, dst)
        assert rep.verified and rep.constraints == 2, rep.mismatches
        assert [(k.ref_a, k.source) for k in dst.constraints_among([a.id, b.id])] == [(a.id, "q1"), (b.id, "q2")]
        assert migrate(src, dst).verified and len(dst.constraints_among([a.id, b.id])) == 2  # resumable: no copies
    finally:
        dst.close()


def test_migrate_copies_refined_poses(store_spec, tmp_path):
    from reference_cache.migrate import migrate
    from reference_cache.stores import open_store

    src = store_spec.open()
    rec = ingest_upload(src, JPG, upload_meta("mr", orientation_sigma_deg=1.0, capture_id="k"), backends=[])
    src.put_refined(rec.id, _refined(rec))
    dst = open_store(tmp_path / "dst")
    try:
        rep = migrate(src, dst)
        assert rep.verified, rep.mismatches
        got = dst.get(rec.id)
        assert got.to_dict() == src.get(rec.id).to_dict() and got.refined is not None
    finally:
        dst.close()


def test_store_of_a_newer_schema_is_refused(store_spec):
    from reference_cache.errors import StoreCorruptError

    store = store_spec.open()
    meta = "meta" if store.__class__.__name__ == "SQLiteReferenceStore" else "marloc_meta"
    store._conn().execute(f"UPDATE {meta} SET value = '99' WHERE key = 'schema_version'")
    store.close()
    with pytest.raises(StoreCorruptError, match="schema version 99"):
        store_spec.open()


def test_batch_ingest(store):
    items = [
        (JPG, upload_meta("b0")),
        (JPG, upload_meta("b1", position={"lat": 99, "lon": 0, "h": 0})),
        (JPG2, upload_meta("b2")),
    ]
    progress = []
    res = ingest_batch(store, items, backends=[], on_progress=progress.append)
    assert [r.source_id for r in res.records] == ["b0", "b2"]
    assert [(e.index, e.error.field) for e in res.errors] == [(1, "position.lat")]
    assert progress[-1] == {"done": 2, "failed": 1, "total": 3}
    res = ingest_batch(store, [(JPG, upload_meta("b3")), items[1]], backends=[], atomic=True)
    assert not res.records and res.errors and store.get_by_source("upload", "b3") is None
    res = ingest_batch(store, [(JPG, upload_meta("b3")), (JPG2, upload_meta("b4"))], backends=[], atomic=True)
    assert len(res.records) == 2 and store.count() == 4
    d = res.to_dict()
    assert len(d["stored"]) == 2 and d["errors"] == []


def test_delete_and_shared_files(store):
    a = ingest_upload(store, JPG, upload_meta("a"))
    b = ingest_upload(store, JPG, upload_meta("b"))  # same bytes: same files
    assert a.image_sha256 == b.image_sha256
    assert store.delete(a.id) and not store.delete(a.id)
    assert store.blobs.exists(b.image_sha256)  # still used by b
    assert store.load_image(b).shape == (120, 160, 3)
    assert store.delete(b.id)
    assert not store.blobs.exists(b.image_sha256)
    assert store.count() == 0 and store.verify().ok
    assert store.query_radius(47.3769, 8.5417, 1000).total == 0


def test_verify_detects_corruption(store):
    recs = [ingest_upload(store, JPG, upload_meta("c0")), ingest_upload(store, JPG2, upload_meta("c1"))]
    assert store.verify().ok
    corrupt_blob(store, recs[0].image_sha256)  # tamper with an image blob
    rep = store.verify()
    assert not rep.ok and any("sha256" in e for e in rep.errors)
    assert store.verify(deep=False).ok  # quick mode only checks presence and size
    remove_blob(store, recs[0].image_sha256)
    assert any("missing" in e for e in store.verify(deep=False).errors)
    # the spatial index broken, and a derived pose changed, behind the store's back
    break_spatial_index(store, "c1")
    shift_ecef(store, "c1")
    errs = store.verify().errors
    assert any("spatial index" in e for e in errs) and any("ecef_from_cam" in e for e in errs), errs


def test_global_descriptors(store):
    rec = ingest_upload(store, JPG, upload_meta("g"), backends=[])
    d = np.random.default_rng(0).normal(size=256).astype(np.float32)
    store.put_global_descriptor(rec.id, "netvlad@x", d)
    np.testing.assert_array_equal(store.load_global_descriptor(rec, "netvlad@x"), d)
    assert store.load_global_descriptor(rec, "other") is None
    v = to_reference_views(store, [rec], (47.3769, 8.5417, 430.0), global_keys=["netvlad@x"])[0]
    np.testing.assert_array_equal(v.global_descriptor["netvlad@x"], d)
    assert store.verify().checked["global_descriptors"] == 1


def test_concurrent_writers_threads(store):
    errors = []

    def work(k: int) -> None:
        try:
            for i in range(5):
                ingest_upload(store, JPG if i % 2 else JPG2, upload_meta(f"t{k}-{i}"), backends=[])
        except Exception as exc:  # pragma: no cover
            errors.append(exc)

    ts = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors and store.count() == 20 and store.verify().ok


def test_stats(store):
    ingest_upload(store, JPG, upload_meta("s"), backends=[])
    s = store.stats()
    assert s["references"] == 1 and s["by_source"] == {"upload": 1} and s["licenses"] == {"CC0-1.0": 1}


def test_parse_anchor():
    assert parse_anchor("-33.9,151.2,20") == (-33.9, 151.2, 20.0)
    for bad in ("1,2", "a,b,c", "91,0,0", "0,0,nan"):
        with pytest.raises(ReferenceValidationError, match="anchor"):
            parse_anchor(bad)
    assert math.isfinite(parse_anchor(" 47.1 , 8.2 , 400 ")[2])


def test_verify_while_writers_ingest_delete_and_gc(store):
    stop = threading.Event()
    errors: list[BaseException] = []

    def writer() -> None:
        i = 0
        try:
            while not stop.is_set():
                rec = ingest_upload(store, JPG if i % 2 else JPG2, upload_meta(f"cw{i % 4}"), backends=[])
                if i % 3 == 0:
                    store.delete(rec.id)
                if i % 5 == 0:
                    store.gc()
                i += 1
        except BaseException as exc:  # pragma: no cover
            errors.append(exc)

    t = threading.Thread(target=writer)
    t.start()
    try:
        for _ in range(15):
            rep = store.verify()
            assert rep.ok, rep.errors
    finally:
        stop.set()
        t.join()
    assert not errors


def test_feature_lru_serves_warm_features_and_never_stale_ones(store, monkeypatch):
    from reference_cache.feature_lru import FeatureLRU, features_nbytes

    origin = (47.3769, 8.5417, 430.0)
    rec = ingest_upload(store, JPG, upload_meta("w1"))
    sift = get_backend("sift")
    lru = FeatureLRU()
    first = to_reference_views(store, [rec], origin, sift, feature_cache=lru)[0].features[sift.key]
    assert lru.stats()["misses"] == 1 and len(lru) == 1
    # Warm: the store is not read again (its loader would fail now).
    monkeypatch.setattr(store, "load_features", lambda *a, **k: (_ for _ in ()).throw(AssertionError("read")))
    again = to_reference_views(store, [rec], origin, sift, feature_cache=lru)[0].features[sift.key]
    assert again is first and lru.stats()["hits"] == 1
    monkeypatch.undo()
    # A re-ingested image is a new record version: the cache misses and serves the new features.
    rec2 = ingest_upload(store, JPG2, upload_meta("w1"))
    assert rec2.id == rec.id and rec2.updated_at != rec.updated_at
    new = to_reference_views(store, [rec2], origin, sift, feature_cache=lru)[0].features[sift.key]
    assert new is not first and not np.array_equal(new.descriptors, first.descriptors)
    # Capacity in bytes: the least recently used entry goes first; 0 keeps nothing.
    size = features_nbytes(first)
    small = FeatureLRU(max_bytes=size + 1)
    small.put("a", 1.0, "k", first)
    small.put("b", 1.0, "k", first)
    assert small.get("a", 1.0, "k") is None and small.get("b", 1.0, "k") is first and small.nbytes == size
    off = FeatureLRU(max_bytes=0)
    off.put("a", 1.0, "k", first)
    assert len(off) == 0 and off.get("a", 1.0, "k") is None
    with pytest.raises(ValueError):
        FeatureLRU(max_bytes=-1)


def test_delete_and_reingest_during_reads(store):
    """Readers querying and loading blobs while a writer deletes and re-ingests the same references: every read
    either succeeds with consistent bytes or says the reference is gone (ReferenceNotFoundError), never a corrupt
    or half record; the store verifies afterwards."""
    sift = get_backend("sift")
    feats = {k: sift.extract(textured_image(160, 120, k)) for k in (1, 2)}
    imgs = {1: JPG, 2: JPG2}
    for i in range(4):
        store.put(_new_ref(f"dr{i}", imgs[1 + i % 2], {sift.key: feats[1 + i % 2]}))
    stop = threading.Event()
    errors: list[BaseException] = []
    gone = {"n": 0, "reads": 0}

    def writer() -> None:
        i = 0
        try:
            while not stop.is_set():
                sid = f"dr{i % 4}"
                if i % 2:
                    store.delete(reference_id("upload", sid))
                else:
                    k = 1 + (i // 2) % 2
                    store.put(_new_ref(sid, imgs[k], {sift.key: feats[k]}))
                if i % 7 == 0:
                    store.gc()
                i += 1
        except BaseException as exc:  # pragma: no cover
            errors.append(exc)

    def reader() -> None:
        try:
            while not stop.is_set():
                for hit in store.query_radius(47.3769, 8.5417, 50, limit=10).hits:
                    rec = hit.record
                    try:
                        img = store.load_image_bytes(rec)
                        f = store.load_features(rec, sift.key)
                    except ReferenceNotFoundError:
                        gone["n"] += 1
                        continue
                    assert img in (JPG, JPG2) and f is not None and f.backend == sift.key
                    gone["reads"] += 1
        except BaseException as exc:
            errors.append(exc)

    ts = [threading.Thread(target=writer)] + [threading.Thread(target=reader) for _ in range(2)]
    for t in ts:
        t.start()
    try:
        import time

        time.sleep(3.0)
    finally:
        stop.set()
        for t in ts:
            t.join(60)
    assert not errors, errors[0]
    assert gone["reads"] > 0
    store.gc()
    rep = store.verify()
    assert rep.ok, rep.errors


def _new_ref(sid: str, img: bytes, features: dict) -> NewReference:
    return NewReference(
        source="upload",
        source_id=sid,
        camera=Camera.pinhole(128, 128, 79.5, 59.5, 160, 120),
        lat=47.3769,
        lon=8.5417,
        h=430.0,
        q_enu_from_cam=[1, 0, 0, 0],
        image_bytes=img,
        image_format="jpeg",
        features=features,
    )


def test_store_written_by_schema_v1_code_upgrades(tmp_path):
    """tests/fixtures/store_v1: a SQLite store written by the schema-1 code (two uploads, one with SIFT
    features). Opened by this code it is upgraded in place and reads back whole, stating no sigma."""
    import shutil
    import sqlite3
    from pathlib import Path

    from reference_cache.stores import open_store

    src = Path(__file__).parent / "fixtures" / "store_v1"
    shutil.copytree(src, tmp_path / "store")
    with sqlite3.connect(tmp_path / "store" / "cache.sqlite") as c:
        assert c.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("1",)
    store = open_store(tmp_path / "store")
    try:
        assert store.stats()["schema_version"] == SCHEMA_VERSION == 4 and store.count() == 2
        a, b = store.get(reference_id("upload", "v1-a")), store.get(reference_id("upload", "v1-b"))
        assert a is not None and b is not None
        assert a.position_sigma_m is None and a.orientation_sigma_deg is None and a.capture_id is None
        key = get_backend("sift").key
        assert set(a.features) == {key} and len(store.load_features(a, key)) == a.features[key].num_keypoints
        assert b.features == {} and store.load_image(b).shape == (120, 160, 3)
        assert store.verify(deep=True).ok
        rec = ingest_upload(store, JPG, upload_meta("v1-c", orientation_sigma_deg=2.0), backends=[])
        assert store.get(rec.id).orientation_sigma_deg == (2.0, 2.0, 2.0)
    finally:
        store.close()


def test_reference_views_take_the_refined_pose_where_it_exists(store):
    lat0, lon0, h0 = 47.3769, 8.5417, 430.0
    rec = ingest_upload(store, JPG, upload_meta("rv", position_sigma_m=0.5), backends=[])
    plain = ingest_upload(store, JPG2, upload_meta("rv2", lat=lat0 + 1e-4), backends=[])
    rec = store.put_refined(rec.id, _refined(rec, dx=0.3))
    origin = (lat0, lon0, h0)
    v, p = to_reference_views(store, [rec, plain], origin)
    stated, _ = to_reference_views(store, [rec, plain], origin, use_refined=False)
    enu_from_ecef = geodesy.enu_from_ecef_transform(origin)
    assert np.allclose(v.world_from_cam.t, (enu_from_ecef @ rec.refined.ecef_from_cam).t, atol=1e-9)
    assert np.linalg.norm(v.world_from_cam.t - stated.world_from_cam.t) == pytest.approx(0.3, abs=1e-6)
    # the refined covariance's marginals (local ENU at the camera ~ the world axes here), not the stated 0.5 m
    assert np.allclose(v.position_sigma_m, [0.1, 0.1, 0.2], atol=1e-4)
    assert np.allclose(v.orientation_sigma_deg, np.degrees([0.01, 0.01, 0.02]), atol=1e-3)
    assert np.allclose(stated.position_sigma_m, 0.5, atol=1e-6)
    assert v.attribution["registration"]["version"] == "marloc-registration/1"
    assert p.position_sigma_m is None and "registration" not in p.attribution
