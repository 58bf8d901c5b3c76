"""The store path and the in-process bench hand the localizer the same references for every noisy-reference
variant of the shared data: a scene ingested with ``references=V`` (as ``marloc cache ingest-scene --references V``
and ``marloc-client ingest-scene --references V`` do), read back through ``to_reference_views`` at the anchor (as
the worker does), equals ``load_scene(references=V).reference_views()`` (as ``marloc bench --references V``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from reference_cache.ingest import ingest_scene, to_reference_views
from reference_cache.stores import open_store
from service.geometry import rotation_angle_deg
from service.localization.io.scene import load_scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ANCHOR = (47.3769, 8.5417, 430.0)
CASES = [
    ("kitti00", None),
    ("kitti00", "noisy-gps"),
    ("strecha-herzjesus", "noisy-sfm"),
    ("tum-longoffice", "noisy-ar"),
]


@pytest.mark.parametrize("scene_name, variant", CASES)
def test_store_views_equal_scene_views(tmp_path, scene_name: str, variant: str | None) -> None:
    root = DATA / scene_name
    if not root.is_dir():
        pytest.skip(f"needs ../shared/data/{scene_name}")
    if variant is not None and not (root / f"references.{variant}.txt").exists():
        pytest.skip(f"../shared/data/{scene_name} has no variant {variant}")
    store = open_store(tmp_path / "c")
    try:
        recs = ingest_scene(store, root, ANCHOR, backends=[], references=variant)
        api = {r.extra["image_name"]: v for r, v in zip(recs, to_reference_views(store, recs, ANCHOR), strict=True)}
        scene = load_scene(root, references=variant)
        bench = {v.ref_id: v for v in scene.reference_views()}
        assert set(api) == set(bench)
        for name, b in bench.items():
            a = api[name]
            assert np.linalg.norm(a.world_from_cam.t - b.world_from_cam.t) < 1e-5
            assert rotation_angle_deg(a.world_from_cam.R @ b.world_from_cam.R.T) < 1e-5  # geodetic round trip
            pairs = ((a.position_sigma_m, b.position_sigma_m), (a.orientation_sigma_deg, b.orientation_sigma_deg))
            for fa, fb in pairs:
                assert (fa is None) == (fb is None)
                if fb is not None:  # the store's local ENU axes differ from the scene's by < 1e-4 rad here
                    assert np.allclose(fa, fb, rtol=1e-6, atol=1e-9)
            assert a.capture_id == b.capture_id
        stated = [v for v in bench.values() if v.position_sigma_m is not None]
        assert len(stated) == (len(bench) if (variant or (root / "reference_sigmas.txt").exists()) else 0)
    finally:
        store.close()
