"""The light client (``clients/python``): its pure-Python geodesy agrees with the service's, its scene ingest
follows the cache's scene convention, it imports without numpy, and ``replay`` writes ``poses.txt`` +
``requests.jsonl`` that score correctly against ground truth (synthetic scene, live server)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from _infra import module

from evaluation.metrics import score_files
from evaluation.synthetic import SyntheticConfig, write_scene
from reference_cache.ingest import geo_register_pose
from service import geodesy
from service.geometry import Rigid3, rotvec_to_matrix
from tests._api_server import ANCHOR, live_server

marloc_client = module("marloc_client", "pip install -e clients/python")
from marloc_client import MarlocAPIError, MarlocClient, geo  # noqa: E402
from marloc_client.cli import main as client_main  # noqa: E402
from marloc_client.cli import result_lines, scene_reference_items  # noqa: E402


def random_pose(rng: np.random.Generator, scale: float = 100.0) -> Rigid3:
    return Rigid3(rotvec_to_matrix(rng.normal(size=3)), rng.normal(size=3) * scale)


def test_geo_matches_service_geodesy():
    rng = np.random.default_rng(0)
    for _ in range(50):
        lat, lon, h = rng.uniform(-89, 89), rng.uniform(-180, 180), rng.uniform(-100, 5000)
        p = geo.ecef_from_geodetic(lat, lon, h)
        assert np.allclose(p, geodesy.ecef_from_geodetic(lat, lon, h), atol=1e-6)
        assert np.allclose(geo.geodetic_from_ecef(p), [lat, lon, h], atol=[1e-10, 1e-10, 1e-6])
        assert np.allclose(geo.R_ecef_from_enu(lat, lon), geodesy.R_ecef_from_enu(lat, lon), atol=1e-12)


def test_geo_register_follows_the_cache_convention():
    rng = np.random.default_rng(1)
    for _ in range(20):
        cam_from_world = random_pose(rng)
        (g_ref, q_ref) = geo_register_pose(cam_from_world, ANCHOR)
        w = cam_from_world.inverse()
        g, q = geo.geo_register((w.R.tolist(), w.t.tolist()), ANCHOR)
        assert np.allclose(g, g_ref, atol=[1e-11, 1e-11, 1e-6])
        assert np.allclose(q, q_ref, atol=1e-9) or np.allclose(q, -np.asarray(q_ref), atol=1e-9)


def test_scene_frame_round_trip():
    """cam_from_world -> ecef_from_cam (as the API answers) -> back to the scene frame (as replay writes)."""
    rng = np.random.default_rng(2)
    for _ in range(20):
        cam_from_world = random_pose(rng)
        ecef = geodesy.ecef_from_cam_of_enu_pose(cam_from_world.inverse(), ANCHOR)
        R, t = geo.scene_cam_from_world((ecef.R.tolist(), ecef.t.tolist()), ANCHOR)
        assert np.allclose(R, cam_from_world.R, atol=1e-9) and np.allclose(t, cam_from_world.t, atol=1e-6)


def test_client_imports_without_numpy():
    code = "import sys, marloc_client.cli, marloc_client.client; sys.exit('numpy' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_result_lines_only_claims():
    res = {
        "frames": [
            {
                "image_id": "a.png",
                "status": "localized",
                "num_inliers": 7,
                "ecef_from_cam": {"rotation_wxyz": [1, 0, 0, 0], "translation": geo.ecef_from_geodetic(*ANCHOR)},
            },
            {"image_id": "b.png", "status": "too_few_inliers", "num_inliers": 2, "ecef_from_cam": None},
        ]
    }
    lines = result_lines("s/q00", res, ANCHOR)
    assert len(lines) == 1 and lines[0].startswith("s/q00 a.png ") and lines[0].endswith(" 7")
    vals = [float(v) for v in lines[0].split()[2:9]]
    assert np.allclose(vals[4:], 0.0, atol=1e-6)  # the camera sits at the anchor


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    write_scene(
        d,
        SyntheticConfig(
            num_references=3, num_sequences=2, frames_per_sequence=6, width=320, height=240, seed=5, scene_name="synth"
        ),
    )
    q = json.loads((d / "queries.json").read_text())
    for s in q["queries"]:
        s["device_id"] = f"dev-{s['id']}"
    (d / "queries.json").write_text(json.dumps(q))
    return d


def test_ingest_scene_and_replay_end_to_end(synthetic, tmp_path, capsys):
    admin, client_key = "client-lib-admin-0001", "client-lib-client-001"
    with live_server(
        cache_dir=tmp_path / "cache", workers=1, admin_keys=frozenset({admin}), client_keys=frozenset({client_key})
    ) as srv:
        anchor = ",".join(map(str, ANCHOR))
        # a client key may not ingest
        assert (
            client_main(
                ["--server", srv.url, "--api-key", client_key, "ingest-scene", str(synthetic), "--anchor", anchor]
            )
            == 1
        )
        assert (
            client_main(["--server", srv.url, "--api-key", admin, "ingest-scene", str(synthetic), "--anchor", anchor])
            == 0
        )
        assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["accepted"] == 3
        items = scene_reference_items(synthetic, ANCHOR)
        c = MarlocClient(srv.url, admin)
        listed = c.list_references(lat=ANCHOR[0], lon=ANCHOR[1], radius_m=1000)
        assert {r["source_id"] for r in listed["references"]} == {m["source_id"] for m, _ in items}
        assert all(r["source_id"].startswith("synth/") for r in listed["references"])
        out = tmp_path / "replay"
        assert (
            client_main(
                [
                    "--server",
                    srv.url,
                    "--api-key",
                    client_key,
                    "replay",
                    str(synthetic),
                    "--anchor",
                    anchor,
                    "--out",
                    str(out),
                ]
            )
            == 0
        )
        with pytest.raises(MarlocAPIError) as ei:
            MarlocClient(srv.url, client_key).list_references()
        assert ei.value.status == 403 and ei.value.type.endswith("/forbidden")
    assert json.loads((out / "run.json").read_text())["references_variant"] is None
    reqs = [json.loads(x) for x in (out / "requests.jsonl").read_text().splitlines()]
    assert [r["query_id"] for r in reqs] == ["synth/q00", "synth/q01"]
    assert all(r["http_status"] == 200 and r["seconds"] > 0 for r in reqs)
    m = score_files(out / "poses.txt", synthetic / "groundtruth.txt", synthetic / "queries.json")
    assert m["recall_25cm_2deg"] >= 0.8, m


def test_ingest_scene_items_of_a_reference_variant(synthetic, tmp_path):
    """``--references V``: the variant's poses with its stated sigmas and captures, in the upload metadata the
    cache accepts; the default reads reference_sigmas.txt when present; the rule is the service's."""
    from marloc_client.scene import reference_files as client_reference_files

    from reference_cache.ingest import parse_upload_metadata
    from service.localization.io.scene import reference_files

    scene = tmp_path / "scene"
    scene.mkdir()
    for p in synthetic.iterdir():
        (scene / p.name).symlink_to(p, target_is_directory=p.is_dir())
    lines = (synthetic / "references.txt").read_text().splitlines()
    names = [ln.split()[0] for ln in lines if ln.strip() and not ln.startswith("#")]
    moved = [ln.split() for ln in lines if ln.strip() and not ln.startswith("#")]
    (scene / "references.noisy.txt").write_text(
        "".join(" ".join([*p[:5], str(float(p[5]) + 0.4), *p[6:8]]) + "\n" for p in moved)
    )
    (scene / "reference_sigmas.noisy.txt").write_text("".join(f"{n} 0.5 1.0 run{i % 2}\n" for i, n in enumerate(names)))
    exact = {m["source_id"]: m for m, _ in scene_reference_items(scene, ANCHOR)}
    assert all("position_sigma_m" not in m for m in exact.values())
    noisy = {m["source_id"]: m for m, _ in scene_reference_items(scene, ANCHOR, "noisy")}
    assert set(noisy) == set(exact)
    for sid, m in noisy.items():
        assert m["position_sigma_m"] == 0.5 and m["orientation_sigma_deg"] == 1.0
        assert m["capture_id"] in ("run0", "run1")
        assert m["extra"]["references_variant"] == "noisy"
        assert m["position"] != exact[sid]["position"]  # the variant's pose, not references.txt's
        um = parse_upload_metadata(m)
        assert um.position_sigma_m == (0.5, 0.5, 0.5) and um.capture_id == m["capture_id"]
    (scene / "reference_sigmas.txt").write_text("".join(f"{n} 0.02 0.1\n" for n in names))
    default = [m for m, _ in scene_reference_items(scene, ANCHOR)]
    assert all(m["position_sigma_m"] == 0.02 and "capture_id" not in m for m in default)
    for variant in (None, "noisy"):
        assert client_reference_files(scene, variant) == reference_files(scene, variant)
    with pytest.raises(FileNotFoundError):
        scene_reference_items(scene, ANCHOR, "absent")
    anchor = ",".join(map(str, ANCHOR))
    argv = ["--server", "http://127.0.0.1:9", "replay", str(scene), "--anchor", anchor, "--out", str(tmp_path / "o")]
    assert client_main([*argv, "--references", "absent"]) == 2  # refused before any request
    assert client_main(["--server", "http://127.0.0.1:9", "ingest-scene", str(scene), "--anchor", anchor,
                        "--references", "../x"]) == 2
