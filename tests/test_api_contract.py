"""Contract tests of the HTTP API against a real uvicorn server on 127.0.0.1 (one worker process running the
real pipeline on a small synthetic scene with exact ground truth).

Checks: the served OpenAPI document equals ``openapi.yaml``; auth (401/403); the admin routes; localization
answers in ECEF / ENU / GeoPose / ARCore EUS checked against ground truth converted with the geodesy module at
an anchor far from the origin (47.37 N, 8.54 E, 400 m); asynchronous jobs; RFC 9457 problems for bad input.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import requests
from _infra import module

from evaluation.synthetic import SyntheticConfig, write_scene
from service import geodesy
from service.api.frames import R_CAM_FROM_BODY
from service.geometry import Rigid3, quat_wxyz_to_matrix, rotation_angle_deg
from service.localization.io.scene import load_scene
from tests._api_server import ANCHOR, auth, b64, live_server, reference_uploads

ADMIN, CLIENT = "admin-key-000000001", "client-key-00000001"
REPO = Path(__file__).resolve().parents[1]
PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("synthetic")
    cfg = SyntheticConfig(num_references=3, num_sequences=1, frames_per_sequence=6, width=320, height=240, seed=3)
    write_scene(d, cfg)
    return d


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(
        cache_dir=tmp_path_factory.mktemp("cache"),
        workers=1,
        queue_size=1,
        admin_keys=frozenset({ADMIN}),
        client_keys=frozenset({CLIENT}),
        max_frames=8,
        max_image_bytes=2_000_000,
        rate_limit_per_s=1000.0,  # many bad requests in a row: this module is not about rate limits
        rate_limit_burst=1000,
    ) as srv:
        yield srv


def ref_uploads(scene_dir: Path) -> list[dict]:
    """Upload bodies (JSON, base64) of the synthetic references, geo-registered at ANCHOR."""
    return reference_uploads(scene_dir, ANCHOR, "synthetic", "marloc synthetic")


def frame_json(scene_dir: Path, seq_frame: dict, cam: dict, i: int, *, as_part: bool = False) -> dict:
    qt = seq_frame["device_from_cam"]
    f = {
        "image_id": seq_frame["image"],
        "camera": cam,
        "device_from_cam": {"rotation_wxyz": qt[:4], "translation": qt[4:]},
        "timestamp": float(i),
    }
    if as_part:
        f["image_part"] = f"img{i}"
    else:
        f["image_base64"] = b64((scene_dir / seq_frame["image"]).read_bytes())
    return f


def localize_request(scene_dir: Path, **extra) -> dict:
    scene = load_scene(scene_dir)
    seq = scene.sequences[0]
    frames = [frame_json(scene_dir, fr, scene.cameras[fr["image"]].to_dict(), i) for i, fr in enumerate(seq.frames)]
    return {"frames": frames, "query_id": seq.query_id, **extra}


def assert_problem(r: requests.Response, status: int, slug: str) -> dict:
    assert r.status_code == status, (r.status_code, r.text[:500])
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["type"] == f"https://marloc.dev/problems/{slug}", body
    assert body["status"] == status and body["title"] and body["detail"]
    return body


@pytest.fixture(scope="module")
def ingested(server, scene_dir):
    r = requests.post(
        server.url + "/v1/admin/references/batch",
        json={"references": ref_uploads(scene_dir)},
        headers=auth(ADMIN),
        timeout=120,
    )
    assert r.status_code == 200, r.text
    assert r.json()["accepted"] == 3 and r.json()["rejected"] == 0
    return [it["id"] for it in r.json()["items"]]


# ------------------------------------------------------------------------------------------------ contract


def test_served_openapi_is_the_file(server):
    yaml = module("yaml", "pyyaml reads openapi.yaml")
    served = requests.get(server.url + "/openapi.json", timeout=10).json()
    on_disk = yaml.safe_load((REPO / "openapi.yaml").read_text())
    assert served == on_disk, "openapi.yaml drifted from the app: run python -m service.api.openapi --write"
    assert all(p.startswith(("/v1/", "/healthz", "/readyz", "/metrics", "/scrs/geopose")) for p in served["paths"])


def test_health_ready_metrics(server):
    assert requests.get(server.url + "/healthz", timeout=5).json() == {"status": "ok"}
    r = requests.get(server.url + "/readyz", timeout=5)
    assert r.status_code == 200 and r.json()["ready"] and r.json()["cache_open"]
    text = requests.get(server.url + "/metrics", timeout=5).text
    for name in (
        "marloc_http_requests_total",
        "marloc_queue_depth",
        "marloc_localized_ratio",
        "marloc_http_request_duration_seconds",
    ):
        assert name in text


# ------------------------------------------------------------------------------------------------ auth


@pytest.mark.parametrize(
    "method,path",
    [
        ("GET", "/v1/admin/references"),
        ("POST", "/v1/admin/references"),
        ("POST", "/v1/admin/references/batch"),
        ("GET", "/v1/admin/references/ref_x"),
        ("DELETE", "/v1/admin/references/ref_x"),
        ("POST", "/v1/admin/imports/mapillary"),
        ("GET", "/v1/admin/imports/abc"),
        ("POST", "/v1/admin/registration"),
    ],
)
def test_admin_routes_need_an_admin_key(server, method, path):
    assert_problem(requests.request(method, server.url + path, timeout=10), 401, "unauthorized")
    assert_problem(requests.request(method, server.url + path, headers=auth("wrong"), timeout=10), 401, "unauthorized")
    assert_problem(requests.request(method, server.url + path, headers=auth(CLIENT), timeout=10), 403, "forbidden")


def test_localize_needs_a_key(server, scene_dir):
    r = requests.post(server.url + "/v1/localize", json={"frames": []}, timeout=10)
    assert_problem(r, 401, "unauthorized")
    assert r.headers["www-authenticate"] == "Bearer"
    assert_problem(requests.get(server.url + "/v1/localize/jobs/x", timeout=10), 401, "unauthorized")


# ------------------------------------------------------------------------------------------------ admin


def test_admin_upload_get_list_delete(server, scene_dir, ingested):
    body = ref_uploads(scene_dir)[0]
    body["source_id"] = "extra/one"
    meta = {k: v for k, v in body.items() if k != "image_base64"}
    image = (scene_dir / load_scene(scene_dir).sequences[0].frames[0]["image"]).read_bytes()
    r = requests.post(
        server.url + "/v1/admin/references",
        headers=auth(ADMIN),
        timeout=60,
        files={"metadata": (None, json.dumps(meta), "application/json"), "image": ("i.png", image)},
    )
    assert r.status_code == 201, r.text
    ref = r.json()
    assert r.headers["location"] == f"/v1/admin/references/{ref['id']}"
    got = requests.get(server.url + r.headers["location"], headers=auth(ADMIN), timeout=10).json()
    assert got["id"] == ref["id"] and got["source_id"] == "extra/one"
    assert got["position"]["lat"] == pytest.approx(body["position"]["lat"], abs=1e-12)
    near = requests.get(
        server.url + "/v1/admin/references",
        headers=auth(ADMIN),
        timeout=10,
        params={"lat": ANCHOR[0], "lon": ANCHOR[1], "radius_m": 500},
    ).json()
    assert {ref["id"], *ingested} <= {x["id"] for x in near["references"]}
    far = requests.get(
        server.url + "/v1/admin/references", headers=auth(ADMIN), timeout=10, params={"bbox": "0,0,1,1"}
    ).json()
    assert far["count"] == 0
    box = f"{ANCHOR[1] - 0.01},{ANCHOR[0] - 0.01},{ANCHOR[1] + 0.01},{ANCHOR[0] + 0.01}"
    inside = requests.get(
        server.url + "/v1/admin/references", headers=auth(ADMIN), timeout=10, params={"bbox": box}
    ).json()
    assert inside["count"] == 4
    assert requests.delete(server.url + r.headers["location"], headers=auth(ADMIN), timeout=10).status_code == 204
    assert_problem(requests.get(server.url + r.headers["location"], headers=auth(ADMIN), timeout=10), 404, "not-found")
    assert_problem(
        requests.delete(server.url + r.headers["location"], headers=auth(ADMIN), timeout=10), 404, "not-found"
    )


def test_batch_upload_reports_each_item(server, scene_dir):
    good, bad_q, bad_img = ref_uploads(scene_dir)[:3]
    good["source_id"], bad_q["source_id"], bad_img["source_id"] = "b/good", "b/badq", "b/badimg"
    bad_q["orientation"] = {"q_enu_from_cam": [1.0, 1.0, 0.0, 0.0]}  # not a unit quaternion
    bad_img["image_base64"] = b64(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    r = requests.post(
        server.url + "/v1/admin/references/batch",
        json={"references": [good, bad_q, bad_img]},
        headers=auth(ADMIN),
        timeout=60,
    )
    assert r.status_code == 200, r.text
    res = r.json()
    assert (res["accepted"], res["rejected"]) == (1, 2)
    items = res["items"]
    assert items[0]["id"] and items[0]["error"] is None
    assert items[1]["error"]["type"].endswith("/invalid-reference")
    assert "orientation.q_enu_from_cam" in items[1]["error"]["detail"]
    assert items[2]["error"]["type"].endswith("/invalid-image")
    requests.delete(server.url + f"/v1/admin/references/{items[0]['id']}", headers=auth(ADMIN), timeout=10)


def test_upload_pose_sigmas_round_trip_and_refusals(server, scene_dir):
    """Stated sigmas and the capture id travel through single and batch uploads into GET answers; bad ones are
    refused per item with the field named."""
    one, two, bad_neg, bad_len, bad_cap = ref_uploads(scene_dir)[:1] * 5
    one = dict(one, source_id="s/one", position_sigma_m=0.5, orientation_sigma_deg=[1, 1, 3], capture_id="drive-1")
    r = requests.post(server.url + "/v1/admin/references", json=one, headers=auth(ADMIN), timeout=60)
    assert r.status_code == 201, r.text
    got = requests.get(server.url + r.headers["location"], headers=auth(ADMIN), timeout=10).json()
    assert got["pose_sigma"]["position_sigma_m"] == [0.5, 0.5, 0.5]
    assert got["pose_sigma"]["orientation_sigma_deg"] == [1.0, 1.0, 3.0] and got["capture_id"] == "drive-1"
    assert r.json() == got
    two = dict(two, source_id="s/two")
    bad_neg = dict(bad_neg, source_id="s/neg", position_sigma_m=-1.0)
    bad_len = dict(bad_len, source_id="s/len", orientation_sigma_deg=[1.0, 2.0])
    bad_cap = dict(bad_cap, source_id="s/cap", capture_id="a\u0001b")
    r = requests.post(
        server.url + "/v1/admin/references/batch",
        json={"references": [two, bad_neg, bad_len, bad_cap]},
        headers=auth(ADMIN),
        timeout=60,
    )
    assert r.status_code == 200, r.text
    items = r.json()["items"]
    assert items[0]["error"] is None and [it["error"] is None for it in items[1:]] == [False] * 3
    assert "position_sigma_m" in json.dumps(items[1]["error"]) and "orientation_sigma_deg" in json.dumps(items[2])
    assert items[3]["error"]["type"].endswith("/invalid-reference") and "capture_id" in items[3]["error"]["detail"]
    plain = requests.get(server.url + f"/v1/admin/references/{items[0]['id']}", headers=auth(ADMIN), timeout=10)
    assert plain.json()["pose_sigma"]["position_sigma_m"] is None and plain.json()["capture_id"] is None
    for ref_id in (got["id"], items[0]["id"]):
        requests.delete(server.url + f"/v1/admin/references/{ref_id}", headers=auth(ADMIN), timeout=10)


def test_registration_endpoint(server, scene_dir, ingested):
    """``POST /v1/admin/registration``: the area's references are registered on demand (the synthetic scene's state
    no sigma, so they are exact anchors: nothing to refine, nothing stored); clear; bad bodies are 4xx."""
    body = {"lat": ANCHOR[0], "lon": ANCHOR[1], "radius_m": 500}
    r = requests.post(server.url + "/v1/admin/registration", json=body, headers=auth(ADMIN), timeout=300)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["references"] == 3 and out["exact_anchors"] == 3 and out["stored"] == 0
    got = requests.get(server.url + f"/v1/admin/references/{ingested[0]}", headers=auth(ADMIN), timeout=10).json()
    assert got["refined_pose"] is None
    r = requests.post(
        server.url + "/v1/admin/registration", json={**body, "clear": True}, headers=auth(ADMIN), timeout=60
    )
    assert r.status_code == 200 and r.json() == {"cleared": 0, "references": 3}
    r = requests.post(
        server.url + "/v1/admin/registration", json={**body, "max_references": 2}, headers=auth(ADMIN), timeout=60
    )
    assert_problem(r, 422, "invalid-reference")
    for bad in ({**body, "radius_m": 0}, {"lat": 1, "lon": 2}, {**body, "extra": 1}):
        r = requests.post(server.url + "/v1/admin/registration", json=bad, headers=auth(ADMIN), timeout=10)
        assert r.status_code == 422 and r.headers["content-type"].startswith(PROBLEM), r.text


def test_upload_errors(server, scene_dir):
    body = ref_uploads(scene_dir)[0]
    bad = dict(body, camera=dict(body["camera"], width=999))
    assert_problem(
        requests.post(server.url + "/v1/admin/references", json=bad, headers=auth(ADMIN), timeout=30),
        422,
        "image-size-mismatch",
    )
    bad = dict(body, camera=dict(body["camera"], model="OPENCV_FISHEYE"))
    assert_problem(
        requests.post(server.url + "/v1/admin/references", json=bad, headers=auth(ADMIN), timeout=30),
        422,
        "invalid-reference",
    )
    assert_problem(
        requests.post(
            server.url + "/v1/admin/references",
            data="x",
            headers={**auth(ADMIN), "content-type": "text/plain"},
            timeout=30,
        ),
        415,
        "unsupported-media-type",
    )


# ------------------------------------------------------------------------------------------------ localize


def gt_ecef_from_cam(scene_dir: Path) -> dict[str, Rigid3]:
    gt = {}
    for line in (scene_dir / "groundtruth.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        p = line.split()
        cam_from_world = Rigid3.from_qt7([float(v) for v in p[1:8]])
        gt[p[0]] = geodesy.ecef_from_cam_of_enu_pose(cam_from_world.inverse(), ANCHOR)
    return gt


def pose(p: dict) -> Rigid3:
    return Rigid3.from_qt(p["rotation_wxyz"], p["translation"])


def errors(a: Rigid3, b: Rigid3) -> tuple[float, float]:
    return float(np.linalg.norm(a.t - b.t)), rotation_angle_deg(a.R @ b.R.T)


def check_answer_against_gt(res: dict, scene_dir: Path, enu_origin: tuple[float, float, float] | None) -> int:
    gt = gt_ecef_from_cam(scene_dir)
    origin = res["enu_origin"]
    if enu_origin is not None:
        assert (origin["lat"], origin["lon"], origin["h"], origin["source"]) == (*enu_origin, "request")
    else:
        assert origin["source"] == "best_reference"
        best = res["references_used"][0]
        assert (origin["lat"], origin["lon"], origin["h"]) == (
            best["position"]["lat"],
            best["position"]["lon"],
            best["position"]["h"],
        )
    enu_from_ecef = geodesy.enu_from_ecef_transform([origin["lat"], origin["lon"], origin["h"]])
    claimed = 0
    for fr in res["frames"]:
        if fr["status"] not in ("localized", "propagated"):
            assert fr["ecef_from_cam"] is None and fr["geopose"] is None and fr["reason"]
            continue
        claimed += 1
        truth = gt[fr["image_id"]]
        dt, dr = errors(pose(fr["ecef_from_cam"]), truth)
        assert dt < 0.25 and dr < 2.0, (fr["image_id"], dt, dr)
        # ENU at the stated origin
        dt, dr = errors(pose(fr["enu_from_cam"]), enu_from_ecef @ truth)
        assert dt < 0.25 and dr < 2.0
        # GeoPose: position geodetic, body frame (x fwd, y left, z up) in ENU at the camera position
        g_true, R_enu_cam = geodesy.geodetic_pose_from_ecef(truth)
        gp = fr["geopose"]
        g = gp["position"]
        c_est = geodesy.ecef_from_geodetic(g["lat"], g["lon"], g["h"])
        assert np.linalg.norm(c_est - truth.t) < 0.25
        q = gp["quaternion"]
        R_body = quat_wxyz_to_matrix([q["w"], q["x"], q["y"], q["z"]])
        assert rotation_angle_deg(R_body @ (R_enu_cam @ R_CAM_FROM_BODY).T) < 2.0
        # the body x axis (forward) is the camera's viewing direction
        assert np.dot(R_body[:, 0], R_enu_cam[:, 2]) > 0.99
        # ARCore: EUS quaternion of the OpenGL camera (x right, y up, -z forward), order x, y, z, w
        a = fr["arcore"]
        assert (a["latitude"], a["longitude"], a["altitude"]) == (g["lat"], g["lon"], g["h"])
        x, y, z, w = a["eus_quaternion_xyzw"]
        R_eus_gl = quat_wxyz_to_matrix([w, x, y, z])
        expect = geodesy.R_EUS_FROM_ENU @ R_enu_cam @ np.diag([1.0, -1.0, -1.0])
        assert rotation_angle_deg(R_eus_gl @ expect.T) < 2.0
        assert -R_eus_gl[:, 2] @ (geodesy.R_EUS_FROM_ENU @ R_enu_cam[:, 2]) > 0.99  # -z_gl looks forward
        assert fr["accuracy"] is not None
    # the batch alignment: ecef_from_device @ device_from_cam reproduces each claimed frame's pose
    e_dev = pose(res["ecef_from_device"])
    enu_dev = pose(res["enu_from_device"])
    assert errors(enu_dev, enu_from_ecef @ e_dev)[0] < 1e-6
    return claimed


def test_localize_json_against_ground_truth(server, scene_dir, ingested):
    req = localize_request(scene_dir)
    r = requests.post(server.url + "/v1/localize", json=req, headers=auth(CLIENT), timeout=300)
    assert r.status_code == 200, r.text
    res = r.json()
    assert res["status"] == "localized" and res["query_id"] == req["query_id"]
    assert res["num_frames"] == 6
    assert check_answer_against_gt(res, scene_dir, None) >= 5
    for fr, fin in zip(res["frames"], req["frames"], strict=True):
        if fr["status"] in ("localized", "propagated"):
            d = fin["device_from_cam"]
            composed = pose(res["ecef_from_device"]) @ Rigid3.from_qt(d["rotation_wxyz"], d["translation"])
            assert errors(composed, pose(fr["ecef_from_cam"]))[0] < 0.25
    assert {"decode", "references", "total", "pipeline"} <= set(res["timings"])
    assert res["config_hash"] and res["config"] and res["versions"]["api"] == "v1"
    used = res["references_used"]
    assert used and used[0]["attribution"]["license"] == "CC0-1.0" and used[0]["num_inliers"] > 0
    assert res["continuity"] is None


def _lru_lookups(server) -> dict[str, float]:
    """``marloc_feature_cache_lookups_total`` by result, from /metrics."""
    out = {"hit": 0.0, "miss": 0.0}
    for line in requests.get(server.url + "/metrics", timeout=10).text.splitlines():
        if line.startswith("marloc_feature_cache_lookups_total{"):
            out["hit" if 'result="hit"' in line else "miss"] += float(line.rsplit(" ", 1)[1])
    return out


def test_reference_feature_lru_lookups_are_counted(server, scene_dir, ingested):
    # The worker's reference-feature LRU is what device affinity buys (bench/scale.py reads this metric): a
    # batch's lookups are counted, and the same batch again finds its references' features in the LRU.
    before = _lru_lookups(server)
    req = localize_request(scene_dir)
    for _ in range(2):
        r = requests.post(server.url + "/v1/localize", json=req, headers=auth(CLIENT), timeout=300)
        assert r.status_code == 200, r.text
    after = _lru_lookups(server)
    assert after["hit"] + after["miss"] > before["hit"] + before["miss"], (before, after)
    assert after["hit"] > before["hit"], (before, after)


def test_localize_multipart_with_enu_origin_and_prior(server, scene_dir, ingested):
    scene = load_scene(scene_dir)
    seq = scene.sequences[0]
    frames = [
        frame_json(scene_dir, fr, scene.cameras[fr["image"]].to_dict(), i, as_part=True)
        for i, fr in enumerate(seq.frames)
    ]
    origin = (47.3701, 8.5402, 410.0)
    req = {
        "frames": frames,
        "enu_origin": {"lat": origin[0], "lon": origin[1], "h": origin[2]},
        "prior": {"lat": ANCHOR[0], "lon": ANCHOR[1], "horizontal_accuracy_m": 30.0},
    }
    files = [("request", (None, json.dumps(req), "application/json"))]
    files += [(f"img{i}", (f"img{i}.png", (scene_dir / fr["image"]).read_bytes())) for i, fr in enumerate(seq.frames)]
    r = requests.post(server.url + "/v1/localize", files=files, headers=auth(CLIENT), timeout=300)
    assert r.status_code == 200, r.text
    assert check_answer_against_gt(r.json(), scene_dir, origin) >= 5


def test_continuity_uses_previous_batch_but_answers_on_own_evidence(server, scene_dir, ingested):
    req = localize_request(scene_dir, device_id="headset-1")
    first = requests.post(server.url + "/v1/localize", json=req, headers=auth(CLIENT), timeout=300).json()
    assert first["continuity"]["prior_source"] == "none"
    second = requests.post(server.url + "/v1/localize", json=req, headers=auth(CLIENT), timeout=300).json()
    c = second["continuity"]
    assert c["prior_source"] == "previous_batch" and c["answered_on_own_evidence"] is True
    assert c["previous_batch_age_s"] >= 0
    assert c["change_from_previous_m"] < 0.1 and c["change_from_previous_deg"] < 0.5  # the same batch twice
    assert check_answer_against_gt(second, scene_dir, None) >= 5


def test_async_job(server, scene_dir, ingested):
    r = requests.post(
        server.url + "/v1/localize/jobs", json=localize_request(scene_dir), headers=auth(CLIENT), timeout=60
    )
    assert r.status_code == 202, r.text
    acc = r.json()
    assert acc["status_url"] == r.headers["location"] and acc["result_ttl_s"] == 3600
    import time

    for _ in range(600):
        job = requests.get(server.url + acc["status_url"], headers=auth(CLIENT), timeout=10).json()
        if job["status"] in ("succeeded", "failed"):
            break
        time.sleep(0.25)
    assert job["status"] == "succeeded", job
    assert job["expires_at"] == pytest.approx(job["finished_at"] + 3600)
    assert check_answer_against_gt(job["result"], scene_dir, None) >= 5
    assert_problem(
        requests.get(server.url + "/v1/localize/jobs/nope", headers=auth(CLIENT), timeout=10), 404, "not-found"
    )


def test_empty_region_answers_not_localized(server, scene_dir, ingested):
    req = localize_request(scene_dir, prior={"lat": -33.0, "lon": 151.0, "horizontal_accuracy_m": 10.0})
    r = requests.post(server.url + "/v1/localize", json=req, headers=auth(CLIENT), timeout=60)
    assert r.status_code == 200
    res = r.json()
    assert res["status"] == "no_references" and res["num_localized"] == 0
    assert all(f["status"] == "no_candidates" and f["ecef_from_cam"] is None for f in res["frames"])


# ------------------------------------------------------------------------------------------------ bad input


def _post(server, body=None, **kw):
    return requests.post(server.url + "/v1/localize", json=body, headers=auth(CLIENT), timeout=60, **kw)


def test_bad_input_problems(server, scene_dir):
    base = localize_request(scene_dir)
    f0 = base["frames"][0]

    def with_frame(**changes):
        return dict(base, frames=[dict(f0, **changes)])

    assert_problem(_post(server, with_frame(image_base64=b64(b"\xff\xd8\xff" + b"\x00" * 100))), 422, "invalid-image")
    assert_problem(_post(server, with_frame(image_base64="%%%not base64")), 422, "invalid-image")
    assert_problem(_post(server, with_frame(image_base64=b64(b"GIF89a" + b"\x00" * 50))), 415, "unsupported-media-type")
    assert_problem(_post(server, with_frame(camera=dict(f0["camera"], width=321))), 422, "image-size-mismatch")
    assert_problem(_post(server, with_frame(camera=dict(f0["camera"], model="FISHEYE_X"))), 422, "invalid-camera")
    assert_problem(_post(server, with_frame(camera=dict(f0["camera"], params=[1.0]))), 422, "invalid-camera")
    rigid = f0["device_from_cam"]
    assert_problem(
        _post(server, with_frame(device_from_cam=dict(rigid, rotation_wxyz=[1, 1, 0, 0]))), 422, "invalid-pose"
    )
    nan_body = json.dumps(with_frame()).replace(json.dumps(rigid["translation"][0]), "NaN", 1)
    assert "NaN" in nan_body
    r = requests.post(
        server.url + "/v1/localize",
        data=nan_body,
        headers={**auth(CLIENT), "content-type": "application/json"},
        timeout=60,
    )
    assert_problem(r, 422, "invalid-pose")
    many = dict(base, frames=[dict(f0, image_id=f"f{i}") for i in range(9)])
    assert_problem(_post(server, many), 422, "too-many-frames")
    assert_problem(_post(server, dict(base, frames=[f0, f0])), 422, "invalid-request")
    assert_problem(_post(server, with_frame(image_part="nope", image_base64=None)), 422, "missing-image-part")
    big = with_frame(image_base64=b64(b"\x89PNG\r\n\x1a\n" + b"\x00" * 2_100_000))
    assert_problem(_post(server, big), 413, "payload-too-large")
    r = requests.post(
        server.url + "/v1/localize",
        data=b"{not json",
        headers={**auth(CLIENT), "content-type": "application/json"},
        timeout=60,
    )
    assert_problem(r, 400, "malformed-body")
    r = requests.post(
        server.url + "/v1/localize", data=b"x", headers={**auth(CLIENT), "content-type": "text/csv"}, timeout=60
    )
    assert_problem(r, 415, "unsupported-media-type")
    r = requests.post(
        server.url + "/v1/localize",
        data=b"[" * 100000 + b"]" * 100000,
        headers={**auth(CLIENT), "content-type": "application/json"},
        timeout=60,
    )
    assert r.status_code in (400, 422)
    assert_problem(requests.get(server.url + "/v1/nothing", timeout=10), 404, "not-found")


def test_logs_carry_no_image_data(server, scene_dir, ingested, caplog):
    import logging

    caplog.set_level(logging.DEBUG)
    req = localize_request(scene_dir)
    r = requests.post(server.url + "/v1/localize", json=req, headers=auth(CLIENT), timeout=300)
    assert r.status_code == 200
    bad = dict(req, frames=[dict(req["frames"][0], camera=dict(req["frames"][0]["camera"], width=1))])
    assert requests.post(server.url + "/v1/localize", json=bad, headers=auth(CLIENT), timeout=60).status_code == 422
    needle = req["frames"][0]["image_base64"][100:160]
    assert caplog.records, "the server logged nothing"
    for rec in caplog.records:
        text = rec.getMessage() + " " + " ".join(str(v) for v in vars(rec).values())
        assert needle not in text and len(text) < 20_000, rec.name
