"""Contract tests of ``POST /scrs/geopose`` (OSCP GeoPose Protocol) against real uvicorn servers on 127.0.0.1.

Requests are built exactly as the two OpenArCloud reference clients build them (field names, nesting, defaults):

- the Python client (``oscp-geopose-protocol/python``): ``json.dumps(request, default=lambda o: o.__dict__)``,
  so every attribute is sent (an all-zero ``rigRotation``, empty privacy lists, 0.0 accuracy / heading / speed),
  a JPEG or PNG **file's bytes labelled ``RGBA32``**, params in the camera reading;
- the JavaScript library (``@oarc/gpp-access`` 0.2): ``JSON.stringify`` drops undefined fields, sensors carry only
  ``id`` / ``type``, readings sit in ``cameraReadings`` / ``geoLocationReadings``, JPG or raw RGBA32 pixels;

plus the protocol text's form (a list of readings, params in ``sensors[]``), GRAY8 pixels, a rig camera, no
geolocation, every malformed request (each its 4xx problem), the answer's exact keys (the Python client's
``GeoPoseResponse.fromJson`` builds its classes with ``**json``), auth, metrics, and a round trip on a real dev
scene (skipped without ``../shared/data``) whose GeoPose is turned back into ``ecef_from_cam`` and compared with
the ground truth.
"""

from __future__ import annotations

import base64
import copy
import time
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest
import requests

from evaluation.synthetic import SyntheticConfig, write_scene
from service import geodesy
from service.api.frames import R_CAM_FROM_BODY
from service.geometry import Rigid3, quat_wxyz_to_matrix, rotation_angle_deg, rotvec_to_matrix
from service.localization.io.scene import load_image, load_scene
from tests._api_server import ANCHOR, SHARED_DATA, auth, b64, live_server, reference_uploads

ADMIN, CLIENT = "oscp-admin-key-0001", "oscp-client-key-0001"
PROBLEM = "application/problem+json"
OSCP_ACCEPT = "application/vnd.oscp+json;version=2.0;"


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("oscp-synthetic")
    cfg = SyntheticConfig(motion="lateral", num_references=3, num_sequences=1, frames_per_sequence=3, width=320,
                          height=240, texels_per_m=24.0, num_boxes=2, seed=3)
    write_scene(d, cfg)
    return d


def ref_uploads(scene_dir: Path, anchor: tuple[float, float, float], prefix: str) -> list[dict]:
    return reference_uploads(scene_dir, anchor, prefix, "test")


def ingest(url: str, uploads: list[dict], key: str | None) -> None:
    r = requests.post(url + "/v1/admin/references/batch", json={"references": uploads}, headers=auth(key),
                      timeout=300)
    assert r.status_code == 200, r.text
    assert r.json()["rejected"] == 0


@pytest.fixture(scope="module")
def server(tmp_path_factory, scene_dir):
    """A server with keys (the same bearer keys as /v1)."""
    with live_server(cache_dir=tmp_path_factory.mktemp("oscp-cache"), workers=1, queue_size=2,
                     admin_keys=frozenset({ADMIN}), client_keys=frozenset({CLIENT}),
                     max_image_pixels=2_000_000,
                     rate_limit_per_s=1000.0, rate_limit_burst=1000) as srv:  # many bad requests in a row
        ingest(srv.url, ref_uploads(scene_dir, ANCHOR, "synthetic"), ADMIN)
        yield srv


@pytest.fixture(scope="module")
def devserver(tmp_path_factory, scene_dir):
    """A key-less loopback development server: the reference clients (which send no key) work as they are."""
    with live_server(cache_dir=tmp_path_factory.mktemp("oscp-dev-cache"), workers=1, queue_size=2) as srv:
        ingest(srv.url, ref_uploads(scene_dir, ANCHOR, "synthetic"), None)
        yield srv


def query(scene_dir: Path, k: int = 1) -> tuple[str, np.ndarray, dict, Rigid3]:
    """A query frame: its file name, RGB pixels, camera dict and ground-truth ecef_from_cam."""
    scene = load_scene(scene_dir)
    fr = scene.sequences[0].frames[k]
    name = fr["image"]
    gt = {}
    for line in (scene_dir / "groundtruth.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            p = line.split()
            gt[p[0]] = Rigid3.from_qt7([float(v) for v in p[1:8]])
    ecef_from_cam = geodesy.ecef_from_cam_of_enu_pose(gt[name].inverse(), ANCHOR)
    return name, load_image(scene_dir / name), scene.cameras[name].to_dict(), ecef_from_cam


def near(ecef_from_cam: Rigid3, offset_m: float = 4.0) -> tuple[float, float, float]:
    """A GNSS-like fix ``offset_m`` east of the camera."""
    g = geodesy.geodetic_from_ecef(ecef_from_cam.t)
    enu = geodesy.enu_from_geodetic(np.array([g[0], g[1], g[2]]), g) + [offset_m, 0.0, 0.0]
    e = geodesy.ecef_from_enu_transform(g).transform(enu[None])[0]
    out = geodesy.geodetic_from_ecef(e)
    return float(out[0]), float(out[1]), float(out[2])


def encode(img: np.ndarray, ext: str) -> bytes:
    ok, buf = cv2.imencode(ext, img[:, :, ::-1] if img.ndim == 3 else img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


# ------------------------------------------------------------------------------------------------ clients


PRIVACY = {"dataRetention": [], "dataAcceptableUse": [], "dataSanitizationApplied": [],
           "dataSanitizationRequested": []}


def python_client_request(file_bytes: bytes, size: tuple[int, int], cam: dict, fix: tuple | None) -> dict:
    """As oscp-geopose-protocol/python/demo_client.py builds it (every attribute of every object)."""
    now = time.time() * 1000.0
    sensors = [{"type": "camera", "id": "my_camera_sensor", "name": "", "model": "", "rigIdentifier": "",
                "rigRotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0},
                "rigTranslation": {"x": 0.0, "y": 0.0, "z": 0.0}}]
    geos = []
    if fix is not None:
        sensors.append({"type": "geolocation", "id": "my_gps_sensor", "name": "", "model": "", "rigIdentifier": "",
                        "rigRotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0},
                        "rigTranslation": {"x": 0.0, "y": 0.0, "z": 0.0}})
        geos.append({"timestamp": now, "sensorId": "my_gps_sensor", "privacy": PRIVACY, "latitude": fix[0],
                     "longitude": fix[1], "altitude": fix[2], "accuracy": 0.0, "altitudeAccuracy": 0.0,
                     "heading": 0.0, "speed": 0.0})
    return {
        "type": "geopose", "id": str(uuid.uuid4()), "timestamp": now, "sensors": sensors,
        "sensorReadings": {
            "cameraReadings": [{
                "timestamp": now, "sensorId": "my_camera_sensor", "privacy": PRIVACY, "sequenceNumber": 1,
                "imageFormat": "RGBA32", "size": list(size), "imageBytes": b64(file_bytes),
                "imageOrientation": {"mirrored": False, "rotation": 0.0},
                "params": {"model": cam["model"], "modelParams": cam["params"], "minMaxDepth": [],
                           "minMaxDisparity": []},
            }],
            "geolocationReadings": geos, "accelerometerReadings": [], "gyroscopeReadings": [],
            "magnetometerReadings": [], "wifiReadings": [], "bluetoothReadings": [],
        },
        "priorPoses": [],
    }


def js_client_request(image_format: str, image_bytes: bytes, size: tuple[int, int], cam: dict,
                      fix: tuple | None) -> dict:
    """As @oarc/gpp-access 0.2 (GeoPoseRequest + addSensor / addCameraData / addGeoLocationData) serializes."""
    now = int(time.time() * 1000)
    sensors = [{"id": "0", "type": "camera"}]
    readings: dict = {"cameraReadings": [{
        "sequenceNumber": 0, "imageFormat": image_format, "size": list(size), "imageBytes": b64(image_bytes),
        "imageOrientation": {"mirrored": False, "rotation": 0}, "params": {"model": cam["model"],
                                                                           "modelParams": cam["params"]},
        "timestamp": now, "sensorId": "0", "privacy": PRIVACY,
    }]}
    if fix is not None:
        sensors.append({"id": "1", "type": "geolocation"})
        readings["geoLocationReadings"] = [{
            "latitude": fix[0], "longitude": fix[1], "altitude": 0, "accuracy": 8, "altitudeAccuracy": 0,
            "heading": 0, "speed": 0, "timestamp": now, "sensorId": "1", "privacy": PRIVACY,
        }]
    return {"id": str(uuid.uuid4()), "timestamp": now, "type": "geopose", "sensors": sensors,
            "sensorReadings": readings}


def post(url: str, body: dict | bytes, key: str | None = None, ctype: str = "application/json",
         accept: str | None = OSCP_ACCEPT) -> requests.Response:
    headers = {"Content-Type": ctype, **auth(key)}
    if accept:
        headers["Accept"] = accept
    data = body if isinstance(body, bytes) else __import__("json").dumps(body)
    return requests.post(url + "/scrs/geopose", data=data, headers=headers, timeout=300)


# ------------------------------------------------------------------------------------------------ checks


def python_client_parse(j: dict) -> None:
    """What the Python client's GeoPoseResponse.fromJson does: classes built with **json (extra keys fail)."""
    assert set(j) == {"type", "id", "timestamp", "accuracy", "geopose"}, j
    assert set(j["accuracy"]) == {"position", "orientation"}
    assert set(j["geopose"]) == {"position", "quaternion"}
    assert set(j["geopose"]["position"]) == {"lat", "lon", "h"}
    assert set(j["geopose"]["quaternion"]) == {"x", "y", "z", "w"}
    assert j["type"] == "geopose" and isinstance(j["timestamp"], (int, float))


def ecef_from_body_answer(j: dict) -> tuple[Rigid3, np.ndarray]:
    """The answer's GeoPose back to ``ecef_from_cam`` (OpenCV axes): position -> ECEF, body -> camera axes."""
    g = j["geopose"]["position"]
    q = j["geopose"]["quaternion"]
    R_enu_from_body = quat_wxyz_to_matrix([q["w"], q["x"], q["y"], q["z"]])
    R_enu_from_cam = R_enu_from_body @ R_CAM_FROM_BODY.T
    c = geodesy.ecef_from_geodetic(g["lat"], g["lon"], g["h"])
    R_ecef_from_enu = geodesy.ecef_from_enu_transform([g["lat"], g["lon"], g["h"]]).R
    return Rigid3(R_ecef_from_enu @ R_enu_from_cam, np.asarray(c, float)), R_enu_from_body


def check_pose(j: dict, truth: Rigid3, t_m: float = 0.25, r_deg: float = 2.0) -> None:
    python_client_parse(j)
    est, R_body = ecef_from_body_answer(j)
    dt = float(np.linalg.norm(est.t - truth.t))
    dr = rotation_angle_deg(est.R @ truth.R.T)
    assert dt < t_m and dr < r_deg, (dt, dr)
    # body x (forward) is the camera's viewing direction, z is up-ish for a level camera
    _, R_enu_cam = geodesy.geodetic_pose_from_ecef(truth)
    assert R_body[:, 0] @ R_enu_cam[:, 2] > 0.99
    assert 0 < j["accuracy"]["position"] < 1.0 and 0 < j["accuracy"]["orientation"] < 5.0


def assert_problem(r: requests.Response, status: int, slug: str) -> dict:
    assert r.status_code == status, (r.status_code, r.text[:400])
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["type"] == f"https://marloc.dev/problems/{slug}", body
    assert body["status"] == status and body["detail"]
    return body


# ------------------------------------------------------------------------------------------------ tests


def test_python_client_file_bytes_labelled_rgba32(devserver, scene_dir):
    name, img, cam, truth = query(scene_dir)
    for ext in (".jpg", ".png"):
        body = python_client_request(encode(img, ext), (cam["width"], cam["height"]), cam, near(truth))
        r = post(devserver.url, body, key=None)  # key-less loopback development mode: no key at all
        assert r.status_code == 200, r.text
        assert r.headers["content-type"].startswith("application/json")
        assert r.json()["id"] == body["id"]
        check_pose(r.json(), truth)


def test_js_client_jpg_and_raw_rgba32(server, scene_dir):
    name, img, cam, truth = query(scene_dir)
    size = (cam["width"], cam["height"])
    rgba = np.dstack([img, np.full(img.shape[:2], 255, np.uint8)])
    for fmt, data in (("JPG", encode(img, ".jpg")), ("RGBA32", rgba.tobytes())):
        body = js_client_request(fmt, data, size, cam, near(truth))
        r = post(server.url, body, key=CLIENT)
        assert r.status_code == 200, (fmt, r.text)
        check_pose(r.json(), truth)


def test_gray8_and_protocol_text_form(server, scene_dir):
    """The protocol text's form: sensorReadings a list of {sensorId, reading}, params in sensors[]."""
    name, img, cam, truth = query(scene_dir, k=2)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    lat, lon, h = near(truth)
    body = {
        "id": "text-form", "timestamp": 1700000000000, "type": "geopose",
        "sensors": [{"id": "cam", "type": "camera", "params": {"model": cam["model"], "modelParams": cam["params"]}},
                    {"id": "gps", "type": "geolocation"}],
        "sensorReadings": [
            {"timestamp": 1700000000000, "sensorId": "cam", "privacy": PRIVACY,
             "reading": {"sequenceNumber": 0, "imageFormat": "GRAY8", "size": [cam["width"], cam["height"]],
                         "imageBytes": b64(grey.tobytes())}},
            {"timestamp": 1700000000000, "sensorId": "gps", "privacy": PRIVACY,
             "reading": {"latitude": lat, "longitude": lon, "altitude": h, "accuracy": 5.0,
                         "altitudeAccuracy": 3.0, "heading": 0, "speed": 0}},
        ],
    }
    r = post(server.url, body, key=CLIENT, ctype="application/vnd.oscp+json;version=2.0;")
    assert r.status_code == 200, r.text
    assert r.json()["id"] == "text-form"
    check_pose(r.json(), truth)


def test_rig_camera_answers_the_rig_pose(server, scene_dir):
    name, img, cam, truth = query(scene_dir)
    R = rotvec_to_matrix([0.1, -0.2, 0.05])
    rig_from_cam = Rigid3(R, np.array([0.3, -0.1, 0.05]))
    q = rig_from_cam.q_wxyz
    body = js_client_request("JPG", encode(img, ".jpg"), (cam["width"], cam["height"]), cam, near(truth))
    body["sensors"][0].update({"rigIdentifier": "rig-1",
                               "rigRotation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]},
                               "rigTranslation": [float(v) for v in rig_from_cam.t]})
    r = post(server.url, body, key=CLIENT)
    assert r.status_code == 200, r.text
    # the answer is the rig's GeoPose (body convention applied to the rig frame's axes)
    check_pose(r.json(), truth @ rig_from_cam.inverse())
    # the same rig given as an object translation (Python / protocol-text form) gives the same answer
    body["sensors"][0]["rigTranslation"] = dict(zip("xyz", (float(v) for v in rig_from_cam.t), strict=True))
    r2 = post(server.url, body, key=CLIENT)
    assert r2.status_code == 200
    a, b = ecef_from_body_answer(r.json())[0], ecef_from_body_answer(r2.json())[0]
    assert np.linalg.norm(a.t - b.t) < 1e-6


def test_without_geolocation(server, scene_dir):
    name, img, cam, truth = query(scene_dir)
    body = js_client_request("JPG", encode(img, ".jpg"), (cam["width"], cam["height"]), cam, None)
    r = post(server.url, body, key=CLIENT, accept=None)
    assert r.status_code == 200, r.text
    check_pose(r.json(), truth)


def test_prior_pose_as_the_only_prior(server, scene_dir):
    """A previous answer sent back in priorPoses (no geolocation reading) is the position prior."""
    name, img, cam, truth = query(scene_dir)
    first = post(server.url, js_client_request("JPG", encode(img, ".jpg"), (cam["width"], cam["height"]), cam,
                                               near(truth)), key=CLIENT)
    assert first.status_code == 200, first.text
    name2, img2, cam2, truth2 = query(scene_dir, k=2)
    body = js_client_request("JPG", encode(img2, ".jpg"), (cam2["width"], cam2["height"]), cam2, None)
    body["priorPoses"] = [first.json()]
    r = post(server.url, body, key=CLIENT)
    assert r.status_code == 200, r.text
    check_pose(r.json(), truth2)


def test_prior_rules_without_a_server(scene_dir):
    """Which prior a request gives (decode only): geolocation first, 0 accuracy = unknown (the stated default
    radius), altitude only with an altitudeAccuracy, else the tightest prior pose, else none."""
    import json

    from service.api.oscp_decode import DEFAULT_PRIOR_RADIUS_M, decode_gpp, parse_gpp_json
    from service.api.settings import Settings

    name, img, cam, truth = query(scene_dir)
    fix = near(truth)
    st = Settings()
    py = python_client_request(encode(img, ".jpg"), (cam["width"], cam["height"]), cam, fix)
    q = decode_gpp(parse_gpp_json(json.dumps(py).encode()), st)
    assert q.prior_source == "geolocation" and q.image_format == "jpeg" and q.image.shape == img.shape
    assert q.prior == (fix[0], fix[1], None, DEFAULT_PRIOR_RADIUS_M)  # accuracy 0.0, altitudeAccuracy 0.0
    py["sensorReadings"]["geolocationReadings"][0].update(accuracy=7.5, altitudeAccuracy=2.0)
    q = decode_gpp(parse_gpp_json(json.dumps(py).encode()), st)
    assert q.prior == (fix[0], fix[1], fix[2], 7.5)
    assert np.allclose(q.rig_from_cam.matrix(), np.eye(4))  # the all-zero rigRotation means no rig
    js = js_client_request("JPG", encode(img, ".jpg"), (cam["width"], cam["height"]), cam, None)
    assert decode_gpp(parse_gpp_json(json.dumps(js).encode()), st).prior_source == "none"
    pose = {"geopose": {"position": {"lat": 1.0, "lon": 2.0, "h": 3.0},
                        "quaternion": {"x": 0, "y": 0, "z": 0, "w": 1}}}
    js["priorPoses"] = [{**pose, "accuracy": {"position": 30.0, "orientation": 2}},
                        {**pose, "geopose": {**pose["geopose"], "position": {"lat": 4.0, "lon": 5.0, "h": 6.0}},
                         "accuracy": {"position": 4.0, "orientation": 2}}]
    q = decode_gpp(parse_gpp_json(json.dumps(js).encode()), st)
    assert q.prior_source == "prior_pose" and q.prior == (4.0, 5.0, 6.0, 4.0)


def test_auth_and_metrics(server, scene_dir):
    name, img, cam, truth = query(scene_dir)
    body = js_client_request("JPG", encode(img, ".jpg"), (cam["width"], cam["height"]), cam, near(truth))
    assert_problem(post(server.url, body, key=None), 401, "unauthorized")
    assert_problem(post(server.url, body, key="not-a-key"), 401, "unauthorized")
    assert post(server.url, body, key=ADMIN).status_code == 200  # admin keys may do everything
    m = requests.get(server.url + "/metrics", timeout=10).text
    assert 'route="/scrs/geopose"' in m


def test_not_localized_is_a_problem_never_a_pose(server, scene_dir):
    name, img, cam, truth = query(scene_dir)
    noise = np.random.default_rng(0).integers(0, 255, img.shape, dtype=np.uint8)
    body = js_client_request("JPG", encode(noise, ".jpg"), (cam["width"], cam["height"]), cam, near(truth))
    b = assert_problem(post(server.url, body, key=CLIENT), 422, "not-localized")
    assert "geopose" not in b


def test_malformed_requests(server, scene_dir):
    name, img, cam, truth = query(scene_dir)
    size = (cam["width"], cam["height"])
    good = js_client_request("JPG", encode(img, ".jpg"), size, cam, near(truth))
    url = server.url

    def variant(edit) -> dict:
        b = copy.deepcopy(good)
        edit(b)
        return b

    def reading(b: dict) -> dict:
        return b["sensorReadings"]["cameraReadings"][0]

    assert_problem(post(url, b"{not json", key=CLIENT), 400, "malformed-body")
    assert_problem(post(url, b"[1, 2]", key=CLIENT), 422, "invalid-request")
    assert_problem(post(url, good, key=CLIENT, ctype="text/plain"), 415, "unsupported-media-type")
    assert_problem(post(url, variant(lambda b: b.pop("sensorReadings")), key=CLIENT), 422, "invalid-request")
    assert_problem(post(url, variant(lambda b: b["sensorReadings"].update(cameraReadings=[])), key=CLIENT), 422,
                   "invalid-request")
    two = variant(lambda b: b["sensorReadings"]["cameraReadings"].append(reading(b)))
    assert_problem(post(url, two, key=CLIENT), 422, "invalid-request")
    assert_problem(post(url, variant(lambda b: reading(b).update(imageBytes="@@not base64@@")), key=CLIENT), 422,
                   "invalid-image")
    assert_problem(post(url, variant(lambda b: reading(b).update(imageBytes=b64(b"\xff\xd8\xff\xe0junk"))),
                        key=CLIENT), 422, "invalid-image")
    assert_problem(post(url, variant(lambda b: reading(b).update(imageFormat="JPG", imageBytes=b64(b"x" * 99))),
                        key=CLIENT), 422, "invalid-image")
    assert_problem(post(url, variant(lambda b: reading(b).update(imageFormat="RGBA32", imageBytes=b64(b"x" * 99))),
                        key=CLIENT), 422, "image-size-mismatch")
    assert_problem(post(url, variant(lambda b: reading(b).update(size=[size[0] + 2, size[1]])), key=CLIENT), 422,
                   "image-size-mismatch")
    assert_problem(post(url, variant(lambda b: reading(b).update(imageFormat="DEPTH", imageBytes=b64(b"x" * 9))),
                        key=CLIENT), 415, "unsupported-media-type")
    assert_problem(post(url, variant(lambda b: reading(b).pop("params")), key=CLIENT), 422, "invalid-camera")
    assert_problem(post(url, variant(lambda b: reading(b).update(params={"model": "PINHOLE", "modelParams": [1]})),
                        key=CLIENT), 422, "invalid-camera")
    assert_problem(post(url, variant(lambda b: reading(b).update(params={"model": "OPENCV_FISHEYE",
                                                                         "modelParams": [1] * 8})),
                        key=CLIENT), 422, "invalid-camera")
    assert_problem(post(url, variant(lambda b: reading(b).update(imageOrientation={"mirrored": True,
                                                                                   "rotation": 90})),
                        key=CLIENT), 422, "invalid-image")
    assert_problem(post(url, variant(lambda b: reading(b).update(size=[4000, 4000])), key=CLIENT), 413,
                   "payload-too-large")
    assert_problem(post(url, variant(lambda b: b["sensors"][0].update(rigRotation={"x": 1, "y": 1, "z": 0,
                                                                                     "w": 0})),
                        key=CLIENT), 422, "invalid-pose")
    bad_geo = variant(lambda b: b["sensorReadings"]["geoLocationReadings"][0].update(latitude=123.0))
    assert_problem(post(url, bad_geo, key=CLIENT), 422, "invalid-request")
    # nothing of it reached a worker as a 500
    m = requests.get(url + "/metrics", timeout=10).text
    assert 'route="/scrs/geopose",method="POST",status="500"' not in m


@pytest.mark.shared_data("strecha-fountain")
def test_round_trip_on_a_real_dev_scene(devserver):
    """Real photographs: the strecha-fountain references registered ~20 km away from the synthetic ones, one query
    frame sent as the JavaScript client sends it; its GeoPose back to ecef_from_cam against the ground truth."""
    root = SHARED_DATA / "strecha-fountain"
    anchor = (ANCHOR[0] + 0.2, ANCHOR[1], ANCHOR[2])
    ingest(devserver.url, ref_uploads(root, anchor, "fountain"), None)
    scene = load_scene(root)
    gt = {}
    for line in (root / "groundtruth.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            p = line.split()
            gt[p[0]] = Rigid3.from_qt7([float(v) for v in p[1:8]])
    name = scene.sequences[0].frames[1]["image"]
    truth = geodesy.ecef_from_cam_of_enu_pose(gt[name].inverse(), anchor)
    cam = scene.cameras[name].to_dict()
    data = (root / name).read_bytes()
    body = js_client_request("JPG", data, (cam["width"], cam["height"]), cam, near(truth, 5.0))
    r = post(devserver.url, body)
    assert r.status_code == 200, r.text
    check_pose(r.json(), truth)
    assert base64.b64decode(body["sensorReadings"]["cameraReadings"][0]["imageBytes"]) == data
