"""Isolation between clients, attacked through a real uvicorn server on 127.0.0.1 (issue 9).

Keys are identities (``name:key`` or a bare key named from its hash); jobs and device continuity belong to the
identity that created them (another key: 404, and its batches neither see, use nor overwrite the other's device
state); per-identity rate limits (batches per second, batches in flight, crash back-off) answer 429 with
Retry-After and a problem body, for sync and async localize; logs and per-key metrics name identities, never
keys; anonymous ``/readyz`` and error bodies show no file path and no exception text (admins see them).

Each test uses its own identity, so the tests hold in any order and alone.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import requests
from _infra import module

from evaluation.synthetic import SyntheticConfig, write_scene
from service.api.logs import JsonFormatter
from service.api.problems import redact
from service.api.settings import Settings, identity_of_key
from tests._api_server import ANCHOR, LiveServer, auth, free_port, live_server
from tests.test_api_contract import assert_problem, localize_request, ref_uploads

KEYS = {
    "ops": "adm-secret-000001",
    "alice": "alice-secret-000001",
    "bob": "bob-secret-000002",
    "carol": "carol-secret-000003",
    "dave": "dave-secret-000004",
    "mallory": "mallory-secret-000005",
    "erin": "erin-secret-000006",
    "frank": "frank-secret-000008",
    "grace": "grace-secret-000009",  # only the per-identity concurrency test: no other test's slots or tokens
}
BARE = "bare-secret-000007"  # a bare key: its identity is derived from its hash
PRIOR = {"lat": ANCHOR[0], "lon": ANCHOR[1], "horizontal_accuracy_m": 30.0}
REPO = Path(__file__).resolve().parents[1]
NOWHERE = {"lat": -33.0, "lon": 151.0, "horizontal_accuracy_m": 10.0}  # no reference: answered without a worker


def H(name: str) -> dict[str, str]:
    return auth(KEYS[name])


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("synthetic")
    cfg = SyntheticConfig(num_references=3, num_sequences=1, frames_per_sequence=6, width=320, height=240, seed=3)
    write_scene(d, cfg)
    return d


@pytest.fixture(scope="module")
def logs():
    """Every record the service logs while this module runs, formatted as the service writes them."""
    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    handler.setFormatter(JsonFormatter())
    logger = logging.getLogger("marloc.api")
    old = logger.level
    logger.setLevel(logging.INFO)
    logger.addHandler(handler)
    yield buf
    logger.removeHandler(handler)
    logger.setLevel(old)


@pytest.fixture(scope="module")
def server(tmp_path_factory, scene_dir, logs):
    with live_server(
        cache_dir=tmp_path_factory.mktemp("cache"),
        workers=1,
        queue_size=8,
        admin_keys=frozenset({f"ops:{KEYS['ops']}"}),
        client_keys=frozenset({f"{n}:{k}" for n, k in KEYS.items() if n != "ops"} | {BARE}),
        max_references_without_prior=2,  # 3 references: a batch without prior (own or continuity) is 422
        rate_limit_per_s=1.0,
        rate_limit_burst=5,
        max_concurrent=4,
        body_grace_s=600.0,  # _hold_slot's bodies never finish: not cut off by the minimum body rate here
    ) as srv:
        r = requests.post(
            srv.url + "/v1/admin/references/batch",
            json={"references": ref_uploads(scene_dir)},
            headers=H("ops"),
            timeout=120,
        )
        assert r.status_code == 200 and r.json()["accepted"] == 3, r.text
        yield srv


def post(srv: LiveServer, who: str, req: dict, path: str = "/v1/localize") -> requests.Response:
    return requests.post(srv.url + path, json=req, headers=H(who), timeout=300)


def metric(srv: LiveServer, name: str, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    for line in requests.get(srv.url + "/metrics", headers=H("ops"), timeout=10).text.splitlines():  # admin view
        if line.startswith(f"{name}{{{want}}} "):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def wait_job(srv: LiveServer, who: str, url: str) -> dict:
    for _ in range(1200):
        job = requests.get(srv.url + url, headers=H(who), timeout=10).json()
        if job["status"] in ("succeeded", "failed"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {url} did not finish")


# ------------------------------------------------------------------------------------------------ identities


def test_key_entries_become_identities(monkeypatch):
    monkeypatch.setenv("MARLOC_ADMIN_API_KEYS", "ops:a:b:c-0123456789abcdef, root-key-0123456789")
    monkeypatch.setenv(
        "MARLOC_CLIENT_API_KEYS", "alice:k1-0123456789abcdef,bob:k2-0123456789abcdef,alice:k1-rotated-0123456789"
    )
    monkeypatch.setenv("MARLOC_RATE_LIMIT_PER_S", "2.5")
    monkeypatch.setenv("MARLOC_RATE_LIMIT_BURST", "7")
    monkeypatch.setenv("MARLOC_MAX_CONCURRENT", "3")
    s = Settings.from_env()
    admin, client = s.key_identities()
    root = "root-key-0123456789"
    assert admin == {"a:b:c-0123456789abcdef": "ops", root: identity_of_key(root)}, "split at the first ':'"
    assert client == {"k1-0123456789abcdef": "alice", "k2-0123456789abcdef": "bob",
                      "k1-rotated-0123456789": "alice"}, "two keys may share one identity"
    assert identity_of_key("root-key-0123456789") == "key-" + hashlib.sha256(b"root-key-0123456789").hexdigest()[:12]
    assert Settings.from_env().key_identities() == (admin, client), "the same names on every replica/restart"
    assert (s.rate_limit_per_s, s.rate_limit_burst, s.max_concurrent) == (2.5, 7, 3)
    for bad in ("bad name:secret-xyz-0123456789", ":secret-xyz-0123456789", "alice:", "a/b:secret-xyz-0123456789"):
        with pytest.raises(ValueError) as ei:
            Settings(client_keys=frozenset({bad}))
        assert "secret-xyz" not in str(ei.value), "a configuration error never prints the key"
    with pytest.raises(ValueError):
        Settings(client_keys=frozenset({"alice:k-0123456789abcdef", "bob:k-0123456789abcdef"}))  # one key, two names


def test_identity_names_logs_and_metrics_never_the_key(server, logs):
    assert post(server, "alice", localize_request_nowhere()).status_code == 200
    r = requests.post(server.url + "/v1/localize", json=localize_request_nowhere(), headers=auth(BARE), timeout=60)
    assert r.status_code == 200
    assert_problem(requests.post(server.url + "/v1/localize", json={}, headers=auth("nope"), timeout=10), 401,
                   "unauthorized")
    bare_name = identity_of_key(BARE)
    lines = [json.loads(x) for x in logs.getvalue().splitlines()]
    req_lines = [x for x in lines if x["msg"] == "request" and x["path"] == "/v1/localize"]
    assert {"alice", bare_name} <= {x.get("identity") for x in req_lines}
    text = logs.getvalue() + requests.get(server.url + "/metrics", timeout=10).text
    for key in (*KEYS.values(), BARE, "nope"):
        assert key not in text, "a key appeared in the logs or metrics"
    assert metric(server, "marloc_key_batches_total", identity=bare_name, outcome="not_localized") >= 1
    # per-key metrics: only configured identities are label values (an unknown key made no series)
    ids = set()
    for line in requests.get(server.url + "/metrics", headers=H("ops"), timeout=10).text.splitlines():
        if line.startswith("marloc_key_"):
            ids.add(line.split('identity="', 1)[1].split('"', 1)[0])
    assert ids and ids <= set(KEYS) | {bare_name}


def localize_request_nowhere() -> dict:
    """A valid one-frame batch far from every reference (answered ``no_references`` without a worker)."""
    return {
        "frames": [
            {
                "image_id": "f0",
                "camera": {"model": "PINHOLE", "width": 8, "height": 8, "params": [8, 8, 4, 4]},
                "device_from_cam": {"rotation_wxyz": [1, 0, 0, 0], "translation": [0, 0, 0]},
                "timestamp": 0.0,
                "image_base64": TINY_PNG_B64,
            }
        ],
        "prior": NOWHERE,
    }


def _tiny_png() -> str:
    import base64

    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".png", np.full((8, 8), 128, np.uint8))
    assert ok
    return base64.b64encode(buf.tobytes()).decode()


TINY_PNG_B64 = _tiny_png()


# ------------------------------------------------------------------------------------------------ ownership


def test_jobs_belong_to_their_identity(server):
    r = post(server, "alice", localize_request_nowhere(), "/v1/localize/jobs")
    assert r.status_code == 202, r.text
    url, job_id = r.json()["status_url"], r.json()["job_id"]
    job = wait_job(server, "alice", url)
    assert job["status"] == "succeeded" and job["result"]["status"] == "no_references"
    assert all(f["status"] == "no_candidates" for f in job["result"]["frames"])
    theirs = assert_problem(requests.get(server.url + url, headers=H("bob"), timeout=10), 404, "not-found")
    unknown = assert_problem(
        requests.get(server.url + "/v1/localize/jobs/no-such-job", headers=H("bob"), timeout=10), 404, "not-found"
    )
    assert theirs["title"] == unknown["title"], "another identity's job looks exactly like an unknown one"
    assert requests.get(server.url + url, headers=auth(BARE), timeout=10).status_code == 404
    assert server.service.state.jobs.get(job_id).owner == "alice"
    assert requests.get(server.url + url, headers=H("alice"), timeout=10).json()["status"] == "succeeded"


def test_device_state_belongs_to_its_identity(server, scene_dir):
    """Bob sends Alice's device_id: he learns nothing of her device (no prior from it, no age, no change), his
    batch without prior is refused as if the device were new, and her state is left as it was."""
    continuity = server.service.state.continuity
    first = post(server, "alice", localize_request(scene_dir, device_id="headset-7", prior=PRIOR))
    assert first.status_code == 200 and first.json()["status"] == "localized", first.text[:300]
    alices = continuity.get("alice", "headset-7")
    assert alices is not None and continuity.get("bob", "headset-7") is None

    # Without a prior of its own, Bob's batch cannot borrow Alice's device state: 422 prior-required.
    stolen = post(server, "bob", localize_request(scene_dir, device_id="headset-7"))
    body = assert_problem(stolen, 422, "prior-required")
    assert "headset-7" not in json.dumps(body)
    # With his own prior, his answer shows no trace of hers and writes only his own state.
    bobs = post(server, "bob", localize_request(scene_dir, device_id="headset-7", prior=PRIOR)).json()
    c = bobs["continuity"]
    assert c["prior_source"] == "request" and c["previous_batch_age_s"] is None
    assert c["change_from_previous_m"] is None and c["change_from_previous_deg"] is None
    assert continuity.get("alice", "headset-7") == alices, "Bob's batch overwrote Alice's device state"
    assert continuity.get("bob", "headset-7") is not None

    # Alice's device still continues from her own previous answer.
    again = post(server, "alice", localize_request(scene_dir, device_id="headset-7")).json()
    c = again["continuity"]
    assert c["prior_source"] == "previous_batch" and c["change_from_previous_m"] < 0.1
    assert requests.get(server.url + "/readyz", timeout=10).status_code == 200


# ------------------------------------------------------------------------------------------------ rate limits


def test_batches_per_second_are_limited_per_identity(server):
    """The module's server allows 1 batch/s with a burst of 5 per identity."""
    codes, refused = [], None
    for _ in range(12):
        r = post(server, "carol", localize_request_nowhere())
        codes.append(r.status_code)
        if r.status_code == 429:
            refused = r
            break
    assert codes[:5] == [200] * 5 and refused is not None, codes
    body = assert_problem(refused, 429, "rate-limited")
    assert int(refused.headers["retry-after"]) >= 1 and "per second" in body["detail"]
    # async localize is limited by the same bucket
    assert_problem(post(server, "carol", localize_request_nowhere(), "/v1/localize/jobs"), 429, "rate-limited")
    assert post(server, "bob", localize_request_nowhere()).status_code == 200, "limits are per identity"
    time.sleep(int(refused.headers["retry-after"]) + 0.1)
    assert post(server, "carol", localize_request_nowhere()).status_code == 200
    assert metric(server, "marloc_key_rate_limited_total", identity="carol", reason="rate") >= 2


def test_client_library_retries_429_like_503(server):
    marloc_client = module("marloc_client", "pip install -e clients/python")
    patient = marloc_client.MarlocClient(server.url, KEYS["frank"], timeout_s=60, retries=5)
    answers = [patient.localize(localize_request_nowhere()) for _ in range(8)]  # burst 5, then 1/s
    assert all(a["status"] == "no_references" for a in answers)
    assert metric(server, "marloc_key_rate_limited_total", identity="frank", reason="rate") >= 1, "never limited"
    impatient = marloc_client.MarlocClient(server.url, KEYS["frank"], timeout_s=60, retries=0)
    with pytest.raises(marloc_client.MarlocAPIError) as ei:
        for _ in range(8):
            impatient.localize(localize_request_nowhere())
    assert ei.value.status == 429 and ei.value.retry_after >= 1 and ei.value.type.endswith("/rate-limited")


def _hold_slot(srv: LiveServer, key: str) -> socket.socket:
    """A request whose body never finishes arriving: it holds one of its identity's concurrency slots."""
    s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
    s.sendall(
        (
            "POST /v1/localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            f"Authorization: Bearer {key}\r\nContent-Length: 100000\r\n\r\n{{\"frames\": ["
        ).encode()
    )
    return s


def test_batches_in_flight_are_limited_per_identity(server):
    held = [_hold_slot(server, KEYS["dave"]) for _ in range(4)]
    try:
        # wait until the four are admitted (under load they may lag; a probe sent before would take their tokens)
        end = time.monotonic() + 60
        while server.service.state.rate_limits._inflight.get("dave", 0) < 4 and time.monotonic() < end:
            time.sleep(0.05)
        end = time.monotonic() + 20
        r = post(server, "dave", localize_request_nowhere())
        while r.status_code != 429 and time.monotonic() < end:  # until the four have been admitted
            time.sleep(0.1)
            r = post(server, "dave", localize_request_nowhere())
        body = assert_problem(r, 429, "rate-limited")
        assert "in flight" in body["detail"] and int(r.headers["retry-after"]) >= 1
        other = post(server, "grace", localize_request_nowhere())
        assert other.status_code == 200, f"limits are per identity: {other.text[:300]}"
    finally:
        for s in held:
            s.close()
    # the slots of the abandoned requests are given back
    end = time.monotonic() + 20
    while (r := post(server, "dave", localize_request_nowhere())).status_code == 429 and time.monotonic() < end:
        time.sleep(0.2)
    assert r.status_code == 200, r.text
    assert metric(server, "marloc_key_rate_limited_total", identity="dave", reason="concurrency") >= 1


def test_async_jobs_hold_their_slot_until_they_finish(server):
    """Four jobs in flight take Erin's four slots; a fifth submission is 429; once they finished, she is
    admitted again (each slot was given back once)."""
    accepted = []
    for _ in range(4):
        r = post(server, "erin", localize_request_nowhere(), "/v1/localize/jobs")
        assert r.status_code in (202, 429), r.text
        if r.status_code == 429:
            time.sleep(int(r.headers["retry-after"]))
            r = post(server, "erin", localize_request_nowhere(), "/v1/localize/jobs")
        assert r.status_code == 202
        accepted.append(r.json()["status_url"])
    for url in accepted:
        assert wait_job(server, "erin", url)["status"] == "succeeded"
    end = time.monotonic() + 30  # her rate tokens refill meanwhile: retried as a client would, never slept blind
    r = post(server, "erin", localize_request_nowhere(), "/v1/localize/jobs")
    while r.status_code == 429 and time.monotonic() < end:
        assert "in flight" not in r.text, r.text  # every slot was given back (only the rate may refuse)
        time.sleep(min(1.0, int(r.headers.get("retry-after", "1"))))
        r = post(server, "erin", localize_request_nowhere(), "/v1/localize/jobs")
    assert r.status_code == 202, r.text


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (killed, not yet reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _crash_mallorys_batch(srv: LiveServer, scene_dir: Path) -> requests.Response:
    pool = srv.service.pool
    box: dict = {}
    t = threading.Thread(
        target=lambda: box.setdefault("r", post(srv, "mallory", localize_request(scene_dir, prior=PRIOR)))
    )
    t.start()
    end = time.monotonic() + 120
    killed = False
    while not killed and time.monotonic() < end:
        # a worker killed by the previous call may still be listed busy until the pool has reaped it: kill a
        # live busy worker, i.e. retry when the pid is already gone
        for pid in pool.worker_pids(busy_only=True):
            if not _running(pid):
                continue
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue
            killed = True
            break
        time.sleep(0.005)
    assert killed, "the batch never reached a live worker"
    t.join(300)
    return box["r"]


def test_an_identity_crashing_workers_is_backed_off(server, scene_dir):
    first = _crash_mallorys_batch(server, scene_dir)
    assert_problem(first, 503, "worker-crashed")
    assert first.headers["retry-after"] == "1", "one crash may be the service's fault: no penalty"
    second = _crash_mallorys_batch(server, scene_dir)
    body = assert_problem(second, 503, "worker-crashed")
    assert "died" in body["detail"] and "pid" not in body["detail"]
    assert int(second.headers["retry-after"]) >= 1
    refused = post(server, "mallory", localize_request_nowhere())
    body = assert_problem(refused, 429, "rate-limited")
    assert "crashed" in body["detail"] and int(refused.headers["retry-after"]) >= 1
    assert post(server, "bob", localize_request_nowhere()).status_code == 200, "only Mallory backs off"
    time.sleep(int(refused.headers["retry-after"]) + 0.1)
    ok = post(server, "mallory", localize_request(scene_dir, prior=PRIOR))
    assert ok.status_code == 200 and ok.json()["status"] == "localized"
    assert metric(server, "marloc_key_batches_total", identity="mallory", outcome="worker-crashed") == 2
    assert metric(server, "marloc_key_rate_limited_total", identity="mallory", reason="penalty") >= 1
    assert requests.get(server.url + "/readyz", timeout=10).status_code == 200


# ------------------------------------------------------------------------------------------------ what errors show


def test_redact_hides_paths_not_routes():
    assert redact("No such file or directory: '/srv/marloc/cache/x.db'") == "No such file or directory: '<path>'"
    assert redact(r"at C:\marloc\cache\x.db") == "at <path>"
    assert redact("see /v1/localize/jobs/abc and 1/2") == "see /v1/localize/jobs/abc and 1/2"


@pytest.fixture(scope="module")
def broken(tmp_path_factory):
    """A server whose workers cannot load (its pipeline config names a missing file) and whose query store is
    misconfigured (a path under a regular file): readiness says 503 and localize fails with a 500."""
    d = tmp_path_factory.mktemp("broken")
    (d / "not-a-dir").write_text("x")
    srv = LiveServer(
        Settings(
            cache_dir=d / "cache",
            workers=1,
            pipeline_config=str(d / "missing-config.json"),
            store_queries_dir=d / "not-a-dir" / "queries",
            admin_keys=frozenset({f"ops:{KEYS['ops']}"}),
            client_keys=frozenset({f"alice:{KEYS['alice']}"}),
        )
    )
    srv.thread.start()
    end = time.monotonic() + 60
    while time.monotonic() < end:
        try:
            r = requests.get(srv.url + "/readyz", headers=H("ops"), timeout=5)
            if any(w["last_error"] for w in r.json()["workers"]):
                break
        except requests.ConnectionError:
            pass
        time.sleep(0.2)
    yield srv, d
    srv.stop()


def test_anonymous_readiness_shows_no_paths_or_exception_text(broken):
    srv, d = broken
    for headers in ({}, H("alice"), auth("not-a-key")):
        r = requests.get(srv.url + "/readyz", headers=headers, timeout=10)
        assert r.status_code == 503 and r.headers["content-type"].startswith("application/json")
        body = r.json()
        assert body["ready"] is False and body["workers"][0]["last_error"] == "hidden (admin key only)"
        assert str(d) not in r.text and "Error" not in r.text and "config" not in r.text
    admin = requests.get(srv.url + "/readyz", headers=H("ops"), timeout=10)
    assert admin.status_code == 503 and "missing-config.json" in admin.json()["workers"][0]["last_error"]


def test_error_bodies_show_no_paths_or_exception_text(broken):
    srv, d = broken
    req = localize_request_nowhere()
    for headers in (H("alice"), {}):
        r = requests.post(srv.url + "/v1/localize", json=req, headers=headers, timeout=30)
        if headers:
            body = assert_problem(r, 500, "internal-error")
            assert "internal" not in body
        assert str(d) not in r.text and "NotADirectoryError" not in r.text and "Errno" not in r.text
    # an admin may see what happened
    r = requests.post(srv.url + "/v1/localize", json=req, headers=H("ops"), timeout=30)
    body = assert_problem(r, 500, "internal-error")
    assert "NotADirectoryError" in body["internal"] and str(d) in body["internal"]


# ------------------------------------------------------------------------------------------------ marloc serve


def _serve(tmp_path: Path, env_keys: dict[str, str], port: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")} | env_keys
    cmd = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
    cmd += ["--cache", str(tmp_path / "cache"), "--workers", "1"]
    return subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )


def test_marloc_serve_refuses_a_bad_key_entry_without_printing_it(tmp_path):
    bad = {"MARLOC_CLIENT_API_KEYS": "alice:ok-key-0123456789,bad name:secret-xyz-123456"}
    proc = _serve(tmp_path, bad, free_port())
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "invalid settings" in out and "identity" in out
    assert "secret-xyz-123456" not in out and "ok-key-0123456789" not in out


def test_marloc_serve_logs_identities_never_keys(tmp_path):
    """The real CLI, keys from the environment: its JSON log lines name the identities; no key is printed."""
    port = free_port()
    keys = {"MARLOC_ADMIN_API_KEYS": f"ops:{KEYS['ops']}", "MARLOC_CLIENT_API_KEYS": f"alice:{KEYS['alice']},{BARE}"}
    proc = _serve(tmp_path, keys, port)
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 180
        while time.monotonic() < end and proc.poll() is None:
            try:
                if requests.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except requests.ConnectionError:
                pass
            time.sleep(0.3)
        for key in (KEYS["alice"], BARE):
            r = requests.post(url + "/v1/localize", json=localize_request_nowhere(), headers=auth(key), timeout=60)
            assert r.status_code == 200, r.text
        assert requests.post(url + "/v1/localize", json={}, headers=auth("wrong-key-42"), timeout=10).status_code == 401
        assert requests.get(url + "/v1/admin/references", headers=H("ops"), timeout=10).status_code == 200
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    records = []
    for line in out.splitlines():
        with contextlib.suppress(ValueError):
            records.append(json.loads(line))
    idents = {r.get("identity") for r in records if r.get("msg") == "request"}
    assert {"alice", identity_of_key(BARE), "ops"} <= idents, idents
    for key in (KEYS["ops"], KEYS["alice"], BARE, "wrong-key-42"):
        assert key not in out, "a key was printed by marloc serve"
