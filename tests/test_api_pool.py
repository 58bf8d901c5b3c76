"""The worker pool: bounded queue (back-pressure), deadlines, crash replacement; then the same over HTTP with the
real pipeline (a worker killed mid-request answers a clean 503 problem and is replaced; a saturated pool answers
503 with Retry-After)."""

from __future__ import annotations

import os
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
import requests

from evaluation import pool_faults
from evaluation.synthetic import SyntheticConfig, write_scene
from service.api.pool import (
    DeadlineExceeded,
    PoolSaturated,
    PoolUnavailable,
    TaskFailed,
    TaskNotDelivered,
    WorkerCrashed,
    WorkerPool,
    WorkerSpec,
)
from tests._api_server import live_server
from tests.test_api_contract import assert_problem, localize_request, ref_uploads


@pytest.fixture(scope="module")
def module_pool():
    p = WorkerPool(WorkerSpec("tests._pool_handlers:make"), n_workers=1, queue_size=1, start_timeout_s=60)
    pool_faults.install(p)
    p.start()
    assert p.wait_ready(60)
    yield p
    p.close()


@pytest.fixture
def pool(module_pool):
    """The module's pool once it is idle and ready: a test may leave a task behind that the worker has yet to take
    (a task whose deadline passed while it waited holds its queue slot until then) or a worker being replaced,
    and with a queue of 1 the next test's first submit would find the pool saturated (whatever order they run in)."""
    end = time.monotonic() + 60
    while not (module_pool.ready and module_pool.queue_depth == 0 and module_pool.busy == 0):
        assert time.monotonic() < end, "the pool did not become idle within 60 s"
        time.sleep(0.02)
    return module_pool


def test_pool_runs_and_reports_handler_errors(pool):
    assert pool.submit(0.0, time.monotonic() + 30).result(30)["slept"] == 0.0
    with pytest.raises(TaskFailed) as ei:
        pool.submit("raise", time.monotonic() + 30).result(30)
    assert ei.value.exc_type == "ValueError" and "bad payload" in ei.value.message


def test_pool_back_pressure(pool):
    running = pool.submit(1.0, time.monotonic() + 30)
    time.sleep(0.3)  # the worker has taken it
    queued = pool.submit(0.0, time.monotonic() + 30)
    with pytest.raises(PoolSaturated):
        pool.submit(0.0, time.monotonic() + 30)
    assert pool.retry_after_s() >= 1
    assert running.result(30)["slept"] == 1.0 and queued.result(30)["slept"] == 0.0


def test_pool_replaces_a_crashed_worker(pool):
    pid = pool.worker_pids()[0]
    with pytest.raises(WorkerCrashed):
        pool.submit("crash", time.monotonic() + 30).result(30)
    assert pool.submit(0.0, time.monotonic() + 60).result(60)["pid"] != pid
    assert pool.restarts >= 1 and pool.ready


def test_pool_deadline_kills_and_replaces(pool):
    pid = pool.worker_pids()[0]
    with pytest.raises(DeadlineExceeded):
        pool.submit(30.0, time.monotonic() + 0.5).result(30)
    assert pool.submit(0.0, time.monotonic() + 60).result(60)["pid"] != pid
    # a task whose deadline passed while it waited is not run
    blocker = pool.submit(0.8, time.monotonic() + 30)
    time.sleep(0.2)
    late = pool.submit(0.0, time.monotonic() + 0.3)
    with pytest.raises(DeadlineExceeded):
        late.result(30)
    blocker.result(30)


# ------------------------------------------------------------------------------------------------ over HTTP


@pytest.fixture(scope="module")
def http(tmp_path_factory):
    d = tmp_path_factory.mktemp("synthetic")
    write_scene(
        d, SyntheticConfig(num_references=3, num_sequences=1, frames_per_sequence=6, width=320, height=240, seed=3)
    )
    with live_server(cache_dir=tmp_path_factory.mktemp("cache"), workers=1, queue_size=1) as srv:
        pool_faults.install(srv.service.pool)
        r = requests.post(srv.url + "/v1/admin/references/batch", json={"references": ref_uploads(d)}, timeout=120)
        assert r.json()["accepted"] == 3
        yield srv, d


def _restarts_metric(srv) -> float:
    """``marloc_worker_restarts_total`` as /metrics exposes it."""
    for line in requests.get(srv.url + "/metrics", timeout=10).text.splitlines():
        if line.startswith("marloc_worker_restarts_total "):
            return float(line.split()[1])
    raise AssertionError("/metrics has no marloc_worker_restarts_total")


def test_killed_worker_fails_its_request_cleanly_and_is_replaced(http):
    srv, d = http
    pool = srv.service.pool
    old = set(pool.worker_pids())
    restarts_before = _restarts_metric(srv)  # other tests of this module's server may have replaced workers
    box: dict = {}
    t = threading.Thread(
        target=lambda: box.setdefault(
            "r", requests.post(srv.url + "/v1/localize", json=localize_request(d), timeout=300)
        )
    )
    t.start()
    end = time.monotonic() + 60
    while not pool.worker_pids(busy_only=True) and time.monotonic() < end:
        time.sleep(0.005)
    busy = pool.worker_pids(busy_only=True)
    assert busy, "the request never reached a worker"
    os.kill(busy[0], signal.SIGKILL)
    t.join(300)
    body = assert_problem(box["r"], 503, "worker-crashed")
    assert box["r"].headers["retry-after"] == "1" and "died" in body["detail"]
    r = requests.post(srv.url + "/v1/localize", json=localize_request(d), timeout=300)
    assert r.status_code == 200 and r.json()["num_localized"] >= 5
    assert set(pool.worker_pids()).isdisjoint(old)
    assert _restarts_metric(srv) == restarts_before + 1


def test_saturated_pool_answers_503_with_retry_after(http):
    srv, d = http
    req = localize_request(d)
    with ThreadPoolExecutor(4) as ex:
        rs = list(ex.map(lambda _: requests.post(srv.url + "/v1/localize", json=req, timeout=300), range(4)))
    codes = sorted(r.status_code for r in rs)
    assert set(codes) <= {200, 503} and codes.count(200) >= 2 and 503 in codes, codes
    for r in rs:
        if r.status_code == 503:
            assert_problem(r, 503, "overloaded")
            assert int(r.headers["retry-after"]) >= 1


def test_deadline_exceeded_is_a_problem(http):
    srv, d = http
    settings = srv.service.settings
    old = settings.deadline_s
    settings.deadline_s = 0.05
    try:
        r = requests.post(srv.url + "/v1/localize", json=localize_request(d), timeout=300)
    finally:
        settings.deadline_s = old
    assert_problem(r, 503, "deadline-exceeded")
    assert requests.post(srv.url + "/v1/localize", json=localize_request(d), timeout=300).status_code == 200


# ------------------------------------------------------------------------------------------------ faults
# Faults that only a fault can cause, armed through the pool's fault hook (evaluation/pool_faults.py).


_ARMED = iter(range(10**6))


def arm(monkeypatch, spec: str) -> None:
    """Arm test faults (a fresh ``@n`` tag re-arms a spec used before)."""
    monkeypatch.setenv("MARLOC_ENABLE_TEST_FAULTS", "1")
    monkeypatch.setenv("MARLOC_TEST_FAULTS", f"{spec}@{next(_ARMED)}")


@pytest.mark.parametrize(
    "fault, slug",
    [
        ("send_pickle", "internal-error"),
        ("send_memory", "overloaded"),
        ("recv_memory", "overloaded"),
        ("recv_unpickle", "internal-error"),
    ],
)
def test_serialization_faults_fail_only_that_task_and_keep_the_worker(pool, monkeypatch, fault, slug):
    pid = pool.worker_pids()[0]
    arm(monkeypatch, fault)
    with pytest.raises(TaskNotDelivered) as ei:
        pool.submit(0.0, time.monotonic() + 30).result(30)
    assert ei.value.slug == slug
    assert pool.submit(0.0, time.monotonic() + 30).result(30)["pid"] == pid  # same worker, still serving
    assert pool.ready


@pytest.mark.parametrize("fault", ["send_truncated", "task_exit"])
def test_a_broken_pipe_or_exiting_worker_fails_the_task_and_is_replaced(pool, monkeypatch, fault):
    pid = pool.worker_pids()[0]
    arm(monkeypatch, fault)
    with pytest.raises(WorkerCrashed):
        pool.submit(0.0, time.monotonic() + 30).result(30)
    assert pool.submit(0.0, time.monotonic() + 60).result(60)["pid"] != pid
    assert pool.ready


def test_a_worker_that_cannot_restart_bounds_every_wait_by_its_deadline(monkeypatch):
    arm(monkeypatch, "start_ok:1,start_fail:*,task_exit:1")  # the first start works, every restart fails
    p = WorkerPool(WorkerSpec("tests._pool_handlers:make"), n_workers=1, queue_size=2, start_timeout_s=60)
    pool_faults.install(p)
    p.start()
    try:
        assert p.wait_ready(60)
        with pytest.raises(WorkerCrashed):
            p.submit(0.0, time.monotonic() + 30).result(30)
        with pytest.raises(DeadlineExceeded):  # queued while the worker fails to start: answered by its deadline
            p.submit(0.0, time.monotonic() + 1.0).result(10)  # (a hang would raise TimeoutError instead)
        assert not p.ready
        end = time.monotonic() + 30
        while not p.broken and time.monotonic() < end:
            time.sleep(0.05)
        with pytest.raises(PoolUnavailable):  # every start keeps failing: refused at once
            p.submit(0.0, time.monotonic() + 30)
        assert p.worker_info()[0]["failed_starts"] >= 2 and p.worker_info()[0]["driver_alive"]
        monkeypatch.setenv("MARLOC_TEST_FAULTS", "")  # the cause goes away: the pool recovers by itself
        assert p.wait_ready(60)
        assert p.submit(0.0, time.monotonic() + 30).result(30)["slept"] == 0.0
    finally:
        p.close()


def test_http_faults_answer_problems_and_the_slot_keeps_serving(http, monkeypatch):
    srv, d = http
    req = localize_request(d)
    for fault, status, slug in (
        ("send_pickle", 500, "internal-error"),
        ("recv_memory", 503, "overloaded"),
        ("send_truncated", 503, "worker-crashed"),
    ):
        arm(monkeypatch, fault)
        r = requests.post(srv.url + "/v1/localize", json=req, timeout=300)
        assert_problem(r, status, slug)
        if status == 503:
            assert int(r.headers["retry-after"]) >= 1
        ok = requests.post(srv.url + "/v1/localize", json=req, timeout=300)
        assert ok.status_code == 200 and ok.json()["num_localized"] >= 5, (fault, ok.text[:300])
        assert requests.get(srv.url + "/readyz", timeout=10).status_code == 200


def test_http_crash_loop_at_start_is_not_ready_and_bounded(http, monkeypatch):
    srv, d = http
    req = localize_request(d)
    settings = srv.service.settings
    old = settings.deadline_s
    arm(monkeypatch, "start_fail:*,task_exit:1")
    try:
        settings.deadline_s = 2.0
        assert_problem(requests.post(srv.url + "/v1/localize", json=req, timeout=300), 503, "worker-crashed")
        r = requests.post(srv.url + "/v1/localize", json=req, timeout=30)  # a hang would time out
        assert r.status_code == 503 and r.json()["type"].rsplit("/", 1)[1] in ("deadline-exceeded", "not-ready")
        ready = requests.get(srv.url + "/readyz", timeout=10)
        assert ready.status_code == 503 and ready.json()["ready"] is False
    finally:
        settings.deadline_s = old
        monkeypatch.setenv("MARLOC_TEST_FAULTS", "")
    assert srv.service.pool.wait_ready(120)
    assert requests.get(srv.url + "/readyz", timeout=10).status_code == 200
    assert requests.post(srv.url + "/v1/localize", json=req, timeout=300).status_code == 200


# ------------------------------------------------------------------------------------------------ references change


def _during(srv, req: dict, change) -> requests.Response:
    """POST the batch; while its task waits on the worker's slot (test fault send_delay), apply ``change``."""
    box: dict = {}
    t = threading.Thread(
        target=lambda: box.setdefault("r", requests.post(srv.url + "/v1/localize", json=req, timeout=300))
    )
    t.start()
    end = time.monotonic() + 60
    while not srv.service.pool.busy and time.monotonic() < end:
        time.sleep(0.005)
    assert srv.service.pool.busy, "the batch never reached its slot"
    change()
    t.join(300)
    return box["r"]


def test_a_reference_deleted_or_reingested_while_in_use_is_skipped(tmp_path_factory, monkeypatch):
    d = tmp_path_factory.mktemp("synthetic4")
    write_scene(
        d, SyntheticConfig(num_references=4, num_sequences=1, frames_per_sequence=6, width=320, height=240, seed=3)
    )
    uploads = ref_uploads(d)
    with live_server(cache_dir=tmp_path_factory.mktemp("cache4"), workers=1, queue_size=1) as srv:
        pool_faults.install(srv.service.pool)
        items = requests.post(srv.url + "/v1/admin/references/batch", json={"references": uploads}, timeout=120)
        ids = [it["id"] for it in items.json()["items"]]
        req = localize_request(d)
        # deleted while the batch runs (first batch: the worker reads every reference from the store)
        arm(monkeypatch, "send_delay")
        r = _during(srv, req, lambda: requests.delete(srv.url + f"/v1/admin/references/{ids[0]}", timeout=30))
        assert r.status_code == 200, r.text[:500]
        body = r.json()
        assert any(ids[0] in n and "deleted or re-ingested" in n for n in body["notes"]), body["notes"]
        assert ids[0] not in {u["ref_id"] for u in body["references_used"]}
        # re-ingested while the batch runs (the worker holds its features in memory: the version tells)
        used = [u["ref_id"] for u in body["references_used"]]
        assert used, "the batch must use a reference for the re-ingest case"
        again = next(u for u, i in zip(uploads, ids, strict=True) if i == used[0])
        arm(monkeypatch, "send_delay")
        r = _during(
            srv, req, lambda: requests.post(srv.url + "/v1/admin/references", json=again, timeout=120)
        )
        assert r.status_code == 200, r.text[:500]
        assert any(used[0] in n for n in r.json()["notes"]), r.json()["notes"]
        # the server is ready, the next batch uses the new version and has nothing to note
        assert requests.get(srv.url + "/readyz", timeout=10).status_code == 200
        r = requests.post(srv.url + "/v1/localize", json=req, timeout=300)
        assert r.status_code == 200 and r.json()["notes"] == []
        refs = requests.get(srv.url + "/v1/admin/references", timeout=10).json()
        assert refs["count"] == 3 and ids[0] not in {x["id"] for x in refs["references"]}
