"""Contract of the state backends (service.api.state): every backend runs the same tests.

The memory backend always runs; other backends (Redis) join the ``state`` fixture's parameters.
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from service.api.state import DeviceState, State, StateUnavailable, memory_state
from tests._infra import drop_prefix, new_prefix, redis_url


def _settings(**kw: object) -> SimpleNamespace:
    base = {
        "job_ttl_s": 3600.0,
        "continuity_ttl_s": 600.0,
        "rate_limit_per_s": 2.0,
        "rate_limit_burst": 3,
        "max_concurrent": 2,
        "recent_batches": 5,
        "redis_url": None,
    }
    base.update(kw)
    return SimpleNamespace(**base)


BACKENDS = ["memory", "redis"]

# Redis backends of the running test, each with its own key prefix (removed after the test).
_REDIS: dict[str, str] = {}


def make_state(backend: str, **kw: object) -> State:
    if backend == "memory":
        return memory_state(_settings(**kw))
    if backend == "redis":
        from service.api.state.redis import redis_state

        return redis_state(_settings(redis_prefix=_REDIS["prefix"], **kw), _REDIS["url"])
    raise AssertionError(backend)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> object:
    if request.param == "redis":
        _REDIS.update(url=redis_url(), prefix=new_prefix())
        yield "redis"
        drop_prefix(_REDIS["url"], _REDIS["prefix"])
        _REDIS.clear()
    else:
        yield request.param


def test_jobs_lifecycle_and_ownership(backend: str) -> None:
    st = make_state(backend)
    try:
        job = st.jobs.create("localize", "alice")
        assert job.status == "queued" and job.owner == "alice" and job.created_at > 0
        assert st.jobs.get(job.job_id, owner="alice", kind="localize") is not None
        assert st.jobs.get(job.job_id, owner="bob") is None, "another identity must not see the job"
        assert st.jobs.get(job.job_id, owner="alice", kind="mapillary-import") is None
        assert st.jobs.get(job.job_id) is not None, "owner=None (admin) sees every job"
        st.jobs.update(job.job_id, status="running")
        st.jobs.update(job.job_id, status="succeeded", result={"frames": [1, 2]})
        got = st.jobs.get(job.job_id, owner="alice")
        assert got is not None and got.status == "succeeded" and got.result == {"frames": [1, 2]}
        assert got.finished_at is not None and got.expires_at(st.jobs.ttl_s) == got.finished_at + st.jobs.ttl_s
        st.jobs.update(job.job_id, status="running")  # finished jobs do not change any more
        assert st.jobs.get(job.job_id).status == "succeeded"
        assert st.jobs.get("no-such-job") is None
        assert job.job_id in [j.job_id for j in st.jobs.list(kind="localize")]
        assert st.jobs.count() >= 1
    finally:
        st.close()


def test_cancelled_job_stays_cancelled(backend: str) -> None:
    st = make_state(backend)
    try:
        job = st.jobs.create("mapillary-import", "ops")
        st.jobs.update(job.job_id, status="cancelled")
        st.jobs.update(job.job_id, status="succeeded", result={"imported": 3})
        got = st.jobs.get(job.job_id)
        assert got.status == "cancelled" and got.result is None and got.finished_at is not None
    finally:
        st.close()


def _within(seconds: float, ok, step_s: float = 0.05) -> float:
    """Poll ``ok()`` until it is true; the seconds it took (fails after ``seconds``). Waits on a clock are
    polled, never slept for a fixed time: a loaded machine only makes a test slower, never wrong."""
    t0 = time.monotonic()
    while not ok():
        assert time.monotonic() - t0 < seconds, f"not within {seconds} s"
        time.sleep(step_s)
    return time.monotonic() - t0


def _admitted(rl, who: str):
    """``ok`` for :func:`_within`: ``who`` is admitted (the slot is given back at once)."""

    def ok() -> bool:
        d = rl.acquire(who)
        if d.allowed:
            rl.release(who, d.slot)
        return d.allowed

    return ok


def test_finished_jobs_expire(backend: str) -> None:
    st = make_state(backend, job_ttl_s=0.5)
    try:
        job = st.jobs.create("localize", "alice")
        st.jobs.update(job.job_id, status="failed", error={"type": "x", "status": 503})
        assert st.jobs.get(job.job_id) is not None
        _within(10.0, lambda: st.jobs.get(job.job_id) is None)
    finally:
        st.close()


def test_continuity_is_per_owner_and_expires(backend: str) -> None:
    st = make_state(backend, continuity_ttl_s=1.0)
    try:
        s = DeviceState((1.0, 0.0, 0.0, 0.0, 4e6, 6e5, 4.7e6), time.time(), (0.1, 0.2, 0.3))
        st.continuity.put("alice", "headset-1", s)
        assert st.continuity.get("alice", "headset-1") == s
        assert st.continuity.get("bob", "headset-1") is None, "same device id, other identity: another device"
        st.continuity.put("bob", "headset-1", DeviceState((1.0, 0, 0, 0, 0, 0, 0), time.time()))
        assert st.continuity.get("alice", "headset-1") == s, "bob must not overwrite alice's device"
        _within(10.0, lambda: st.continuity.get("alice", "headset-1") is None)
    finally:
        st.close()


def test_rate_limits_rate_and_concurrency(backend: str) -> None:
    # 1 token per second: the burst's refusal below holds unless a second passes between the first acquire and
    # it (a loaded machine); the refill is polled, not slept for
    st = make_state(backend, rate_limit_per_s=1.0, rate_limit_burst=3, max_concurrent=2)
    rl = st.rate_limits
    try:
        a1, a2 = rl.acquire("alice"), rl.acquire("alice")
        assert a1.allowed and a2.allowed
        a3 = rl.acquire("alice")
        assert not a3.allowed and a3.reason == "concurrency" and a3.retry_after_s >= 1
        assert rl.acquire("bob").allowed, "limits are per identity"
        rl.release("alice", a1.slot)
        a4 = rl.acquire("alice")
        assert a4.allowed  # third token of the burst
        rl.release("alice", a2.slot)
        rl.release("alice", a4.slot)
        d = rl.acquire("alice")
        assert not d.allowed and d.reason == "rate" and d.retry_after_s >= 1
        assert _within(5.0, _admitted(rl, "alice")) <= 1.0 + 2.0  # one more token within a second (+ load)
    finally:
        st.close()


def test_strikes_back_off_an_identity_until_forgiven(backend: str) -> None:
    st = make_state(backend, rate_limit_per_s=100.0, rate_limit_burst=100, max_concurrent=100)
    rl = st.rate_limits
    try:
        assert rl.penalize("mallory", 0.4, 10.0) == 0.0, "the first strike is free"
        assert rl.acquire("mallory").allowed
        rl.release("mallory")
        assert rl.penalize("mallory", 0.4, 10.0) == pytest.approx(0.4)
        d = rl.acquire("mallory")
        assert not d.allowed and d.reason == "penalty" and d.retry_after_s >= 1
        assert rl.acquire("alice").allowed, "a penalty is per identity"
        assert rl.penalize("mallory", 0.4, 10.0) == pytest.approx(0.8), "consecutive strikes double"
        assert rl.penalize("mallory", 0.4, 1.0) == pytest.approx(1.0), "capped at max_s"
        _within(5.0, _admitted(rl, "mallory"))  # the penalty runs out
        rl.forgive("mallory")
        assert rl.penalize("mallory", 0.4, 10.0) == 0.0, "forgiven: strikes start again"
        assert rl.penalize("mallory", 0.4, 10.0) == pytest.approx(0.4)
        rl.forgive("mallory")
        assert not rl.acquire("mallory").allowed, "forgive does not cut a running penalty short"
        _within(5.0, _admitted(rl, "mallory"))
    finally:
        st.close()


def test_rate_limits_hold_under_concurrent_callers(backend: str) -> None:
    st = make_state(backend, rate_limit_per_s=0.001, rate_limit_burst=20, max_concurrent=1000)
    allowed = []
    try:

        def hit() -> None:
            for _ in range(10):
                allowed.append(st.rate_limits.acquire("carol").allowed)

        threads = [threading.Thread(target=hit) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sum(allowed) == 20, "exactly the burst passes, whatever the interleaving"
    finally:
        st.close()


def test_recent_batches_ring(backend: str) -> None:
    st = make_state(backend, recent_batches=5)
    try:
        for i in range(8):
            st.recent.append({"batch_id": f"b{i}", "num_frames": i})
        got = st.recent.list(limit=10)
        assert [e["batch_id"] for e in got] == ["b7", "b6", "b5", "b4", "b3"]
        assert st.recent.get("b6") == {"batch_id": "b6", "num_frames": 6}
        assert st.recent.get("b0") is None
        assert [e["batch_id"] for e in st.recent.list(limit=2)] == ["b7", "b6"]
        with pytest.raises(ValueError):
            st.recent.append({"no_id": 1})
    finally:
        st.close()


def test_two_handles_share_one_state(backend: str) -> None:
    """Two handles on the same backend (two replicas on one Redis) see each other's jobs, devices, limits."""
    if backend == "memory":
        pytest.skip("memory state is per process by design")
    a = make_state(backend, rate_limit_per_s=0.001, rate_limit_burst=2, max_concurrent=10)
    b = make_state(backend, rate_limit_per_s=0.001, rate_limit_burst=2, max_concurrent=10)
    try:
        job = a.jobs.create("localize", "alice")
        b.jobs.update(job.job_id, status="succeeded", result={"ok": True})
        got = a.jobs.get(job.job_id, owner="alice")
        assert got is not None and got.status == "succeeded" and got.result == {"ok": True}
        a.continuity.put("alice", "h1", DeviceState((1.0, 0, 0, 0, 1.0, 2.0, 3.0), time.time()))
        assert b.continuity.get("alice", "h1") is not None
        assert a.rate_limits.acquire("dave").allowed and b.rate_limits.acquire("dave").allowed
        assert not a.rate_limits.acquire("dave").allowed, "the burst is shared by every replica"
        a.recent.append({"batch_id": "x1"})
        assert b.recent.get("x1") == {"batch_id": "x1"}
    finally:
        a.close()
        b.close()


def test_unreachable_server_is_state_unavailable(backend: str) -> None:
    """A backend whose server is gone raises StateUnavailable (the API's 503), never a bare connection error."""
    if backend == "memory":
        pytest.skip("memory state has no server")
    import socket

    from service.api.state.redis import RedisJobs, connect

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    jobs = RedisJobs(connect(f"redis://127.0.0.1:{port}/0"), _REDIS["prefix"])
    with pytest.raises(StateUnavailable):
        jobs.get("x")


def test_slots_of_a_dead_replica_expire_while_traffic_goes_on(backend: str) -> None:
    """A replica killed with a batch in flight never releases its slot. The shared backend's slots are leases:
    it comes back after ``slot_ttl_s`` even though the identity keeps sending (before, every admitted batch
    renewed the whole count's expiry, so a busy identity's leaked slots never came back)."""
    if backend == "memory":
        pytest.skip("memory state dies with its process: nothing to leak")
    from service.api.state.redis import RedisRateLimits, connect

    client = connect(_REDIS["url"])
    dead = RedisRateLimits(client, _REDIS["prefix"], rate_per_s=1000.0, burst=1000, max_concurrent=2, slot_ttl_s=1)
    live = RedisRateLimits(client, _REDIS["prefix"], rate_per_s=1000.0, burst=1000, max_concurrent=2, slot_ttl_s=1)
    try:
        assert dead.acquire("erin").allowed  # the dead replica's batch: never released
        end = time.monotonic() + 2.5
        while time.monotonic() < end:  # the identity keeps sending one batch at a time through a live replica
            d = live.acquire("erin")
            assert d.allowed or d.reason == "concurrency", d
            if d.allowed:
                live.release("erin", d.slot)
            time.sleep(0.05)
        first, second = live.acquire("erin"), live.acquire("erin")
        assert first.allowed and second.allowed, "the dead replica's slot should have expired"
        assert not live.acquire("erin").allowed
    finally:
        client.delete(*client.keys(_REDIS["prefix"] + "*") or ["-"])
        client.close()
