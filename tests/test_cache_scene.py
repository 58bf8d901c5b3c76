"""Scene ingest (marloc-queries/1, geo-registered at an anchor) and the pose round trip:
scene world pose -> geodetic -> stored -> ecef_from_cam -> back to the scene frame, < 1 mm and < 1e-6 rad."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _cache_helpers import encode, textured_image

from reference_cache.errors import ReferenceValidationError
from reference_cache.ingest import ingest_scene, to_reference_views
from reference_cache.records import reference_id
from reference_cache.stores import open_store
from service import geodesy
from service.geometry import Rigid3, matrix_to_rotvec, quat_wxyz_to_matrix
from service.localization.io.scene import read_pose_file

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _round_trip_errors(store, scene_dir: Path, name: str, anchor) -> list[tuple[float, float]]:
    """(position error m, rotation error rad) per reference of the scene."""
    errs = []
    enu_from_ecef = geodesy.enu_from_ecef_transform(anchor)
    for img, cam_from_world in read_pose_file(scene_dir / "references.txt").items():
        rec = store.get_by_source("upload", f"{name}/{img}")
        assert rec is not None, img
        # stored geodetic pose -> ECEF (recomputed independently of the stored derived value)
        T = geodesy.ecef_from_cam(rec.lat, rec.lon, rec.h, quat_wxyz_to_matrix(rec.q_enu_from_cam))
        assert np.linalg.norm(T.t - rec.ecef_from_cam.t) < 1e-6
        back = (enu_from_ecef @ rec.ecef_from_cam).inverse()  # cam_from_world in the scene frame
        dt = float(np.linalg.norm(back.inverse().t - cam_from_world.inverse().t))
        dr = float(np.linalg.norm(matrix_to_rotvec(back.R @ cam_from_world.R.T)))
        errs.append((dt, dr))
    return errs


def _make_scene(root: Path, name: str, n: int = 4) -> Path:
    root.mkdir(parents=True)
    (root / "imgs").mkdir()
    rng = np.random.default_rng(0)
    intr, refs = [], []
    for i in range(n):
        img = f"imgs/{i:04d}.png"
        (root / img).write_bytes(encode(textured_image(160, 120, i), ".png"))
        intr.append(f"{img} 150.0 151.0 79.5 59.5 160 120")
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        t = rng.uniform(-200, 200, 3)
        refs.append(f"{img} {' '.join(f'{v:.9f}' for v in q)} {' '.join(f'{v:.6f}' for v in t)}")
    (root / "intrinsics.txt").write_text("# name fx fy cx cy width height\n" + "\n".join(intr) + "\n")
    (root / "references.txt").write_text("# name qw qx qy qz tx ty tz\n" + "\n".join(refs) + "\n")
    (root / "queries.json").write_text(
        json.dumps({"format": "marloc-queries/1", "scene": name, "queries": []})
    )
    return root


@pytest.mark.parametrize("anchor", [(47.3769, 8.5417, 408.0), (-33.9, 151.2, 20.0), (0.0, 179.99, -30.0)])
def test_synthetic_scene_round_trip(tmp_path, anchor):
    scene = _make_scene(tmp_path / "s", "synth")
    store = open_store(tmp_path / "cache")
    progress = []
    recs = ingest_scene(store, scene, anchor, on_progress=progress.append)
    assert len(recs) == 4 and progress[-1]["done"] == 4 and progress[-1]["total"] == 4
    assert {r.source_id for r in recs} == {f"synth/imgs/{i:04d}.png" for i in range(4)}
    assert all(r.height_datum == "ellipsoid" and r.extra["anchor"] == list(anchor) for r in recs)
    errs = _round_trip_errors(store, scene, "synth", anchor)
    assert max(e[0] for e in errs) < 1e-3 and max(e[1] for e in errs) < 1e-6
    # the converter gives the same scene poses when the ENU origin is the anchor
    refs = read_pose_file(scene / "references.txt")
    for v, r in zip(to_reference_views(store, recs, anchor, "sift"), recs, strict=True):
        gt: Rigid3 = refs[r.extra["image_name"]]
        assert np.linalg.norm(v.world_from_cam.t - gt.inverse().t) < 1e-3
        assert np.linalg.norm(matrix_to_rotvec(v.cam_from_world.R @ gt.R.T)) < 1e-6
        assert v.features
    # idempotent re-run
    again = ingest_scene(store, scene, anchor)
    assert [r.id for r in again] == [r.id for r in recs] and store.count() == 4
    assert store.verify().ok


def test_two_scenes_never_collide(tmp_path):
    a = _make_scene(tmp_path / "a", "alpha", 2)
    b = _make_scene(tmp_path / "b", "beta", 2)  # same image names, different scene names
    store = open_store(tmp_path / "cache")
    ingest_scene(store, a, (10.0, 10.0, 0.0), backends=[])
    ingest_scene(store, b, (10.0, 10.0, 0.0), backends=[])
    assert store.count() == 4
    assert store.get(reference_id("upload", "alpha/imgs/0000.png")) is not None


def test_not_a_scene(tmp_path):
    store = open_store(tmp_path / "cache")
    with pytest.raises(ReferenceValidationError, match="references.txt"):
        ingest_scene(store, tmp_path, (0.0, 0.0, 0.0))
    _make_scene(tmp_path / "s", "s", 1)
    with pytest.raises(ReferenceValidationError, match="anchor"):
        ingest_scene(store, tmp_path / "s", (95.0, 0.0, 0.0))


@pytest.mark.shared_data
def test_dev_scenes_round_trip(tmp_path):
    scenes = sorted(p for p in SHARED_DATA.iterdir() if (p / "references.txt").exists())
    assert scenes, f"no marloc-queries/1 scenes in {SHARED_DATA}"
    anchor = (47.3769, 8.5417, 408.0)
    store = open_store(tmp_path / "cache")
    total = 0
    worst = (0.0, 0.0)
    for scene in scenes:
        name = json.loads((scene / "queries.json").read_text())["scene"]
        recs = ingest_scene(store, scene, anchor)
        n = len(read_pose_file(scene / "references.txt"))
        assert len(recs) == n
        total += n
        errs = _round_trip_errors(store, scene, name, anchor)
        worst = (max(worst[0], *[e[0] for e in errs]), max(worst[1], *[e[1] for e in errs]))
    print(
        f"{total} references of {len(scenes)} scenes; worst round trip {worst[0]:.2e} m, {worst[1]:.2e} rad"
    )
    assert worst[0] < 1e-3 and worst[1] < 1e-6
    assert store.stats()["references"] == total
    assert store.verify().ok
