"""The Redis state backend (scale-out): jobs, device continuity, rate limits and recent batches shared by every
replica that names the same Redis server and key prefix. The only module that speaks to Redis for state
(redis-py, pinned in ``pyproject.toml``); the queue library (:mod:`service.api.queue`) has its own connection.

Keys (``P`` = the prefix, default ``marloc:``; ``MARLOC_REDIS_PREFIX`` / ``Settings.redis_prefix``):

- ``P job:<id>``: one job as JSON; expires ``ttl_s`` after it finished (a day after creation while unfinished,
  so a job whose replica vanished before it was queued does not stay forever). ``P jobs:created`` /
  ``P jobs:expiry``: sorted sets (score: created / expiry time) for listing and counting.
  Updates are optimistic transactions (WATCH/MULTI): a job already finished is never changed, whichever
  replica writes.
- ``P dev:<owner>:<device>``: a device's last answer as JSON, expiring ``ttl_s`` after it was written.
- ``P rl:<identity>``: token bucket (hash ``tokens``, ``at``) and ``P rl:<identity>:inflight`` (counter):
  taken and given back by Lua scripts, so one decision is atomic across replicas. The bucket's clock is the
  Redis server's ``TIME`` (replicas' clocks do not matter); the in-flight counter expires
  ``slot_ttl_s`` after the last acquire, so slots held by a replica killed mid-batch come back.
- ``P recent``: a list (newest first) trimmed to ``maxlen``.

Connection failures (refused, dropped by ``CLIENT KILL``, timed out) are retried once on a fresh connection by
redis-py; when that fails too they raise :class:`~service.api.state.base.StateUnavailable` (the API answers
503 with ``Retry-After``), and the next call reconnects by itself: no restart is needed.
"""

from __future__ import annotations

import functools
import json
import math
import secrets
import time
from collections.abc import Callable
from typing import Any, TypeVar

import redis
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from .base import (
    FINISHED_STATES,
    DeviceContinuity,
    DeviceState,
    Job,
    Jobs,
    RateDecision,
    RateLimits,
    RecentBatches,
    State,
    StateUnavailable,
)

DEFAULT_PREFIX = "marloc:"
UNFINISHED_JOB_TTL_S = 86_400.0

F = TypeVar("F", bound=Callable[..., Any])

_CONNECTION_ERRORS = (redis.ConnectionError, redis.TimeoutError, redis.BusyLoadingError)


def _guard(fn: F) -> F:
    """Turn Redis connection failures into :class:`StateUnavailable` (the client reconnects on the next call)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except _CONNECTION_ERRORS as exc:
            raise StateUnavailable(f"redis: {type(exc).__name__}: {exc}") from None

    return wrapper  # type: ignore[return-value]


def connect(url: str) -> redis.Redis:
    """A redis-py client for ``url`` (``redis://host:port/db``): short timeouts, one retry on a fresh
    connection after a dropped one, liveness check of pooled connections idle for more than 5 s."""
    return redis.Redis.from_url(
        url,
        socket_timeout=5.0,
        socket_connect_timeout=2.0,
        retry=Retry(ExponentialBackoff(cap=0.2, base=0.02), 1),
        retry_on_error=[redis.ConnectionError, redis.TimeoutError],
        health_check_interval=5,
        decode_responses=True,
    )


class RedisJobs(Jobs):
    """Jobs as JSON strings under ``P job:<id>``."""

    def __init__(self, client: redis.Redis, prefix: str, ttl_s: float = 3600.0) -> None:
        self.r = client
        self.p = prefix
        self.ttl_s = ttl_s

    def _key(self, job_id: str) -> str:
        return f"{self.p}job:{job_id}"

    @_guard
    def create(self, kind: str, owner: str) -> Job:
        job = Job(job_id=secrets.token_urlsafe(12), kind=kind, owner=owner, created_at=time.time())
        with self.r.pipeline(transaction=True) as pipe:
            pipe.set(self._key(job.job_id), json.dumps(job.to_dict()), px=int(UNFINISHED_JOB_TTL_S * 1000))
            pipe.zadd(f"{self.p}jobs:created", {job.job_id: job.created_at})
            pipe.zadd(f"{self.p}jobs:expiry", {job.job_id: job.created_at + UNFINISHED_JOB_TTL_S})
            pipe.execute()
        return job

    @_guard
    def get(self, job_id: str, owner: str | None = None, kind: str | None = None) -> Job | None:
        raw = self.r.get(self._key(job_id))
        if raw is None:
            return None
        job = Job.from_dict(json.loads(raw))
        if (kind is not None and job.kind != kind) or (owner is not None and job.owner != owner):
            return None
        if job.finished_at is not None and time.time() > job.finished_at + self.ttl_s:
            return None
        return job

    @_guard
    def update(self, job_id: str, **changes: Any) -> None:
        key = self._key(job_id)

        def apply(pipe: redis.client.Pipeline) -> None:
            raw = pipe.get(key)
            if raw is None:
                return
            d = json.loads(raw)
            if d.get("status") in FINISHED_STATES:
                return
            d.update(changes)
            pipe.multi()
            if d.get("status") in FINISHED_STATES:
                if d.get("finished_at") is None:
                    d["finished_at"] = time.time()
                pipe.set(key, json.dumps(d), px=max(1, int(self.ttl_s * 1000)))
                pipe.zadd(f"{self.p}jobs:expiry", {job_id: d["finished_at"] + self.ttl_s})
            else:
                pipe.set(key, json.dumps(d), keepttl=True)

        self.r.transaction(apply, key)

    def _purge(self) -> None:
        now = time.time()
        dead = self.r.zrangebyscore(f"{self.p}jobs:expiry", "-inf", now)
        if dead:
            with self.r.pipeline(transaction=True) as pipe:
                pipe.zrem(f"{self.p}jobs:expiry", *dead)
                pipe.zrem(f"{self.p}jobs:created", *dead)
                pipe.execute()

    @_guard
    def list(self, kind: str | None = None, limit: int = 100) -> list[Job]:
        self._purge()
        out: list[Job] = []
        start, page = 0, max(limit, 100)
        while len(out) < limit:
            ids = self.r.zrevrange(f"{self.p}jobs:created", start, start + page - 1)
            if not ids:
                break
            raws = self.r.mget([self._key(i) for i in ids])
            for raw in raws:
                if raw is None:
                    continue
                job = Job.from_dict(json.loads(raw))
                if kind is None or job.kind == kind:
                    out.append(job)
            start += page
        return out[:limit]

    @_guard
    def count(self) -> int:
        self._purge()
        return int(self.r.zcard(f"{self.p}jobs:created"))


class RedisContinuity(DeviceContinuity):
    """Device states under ``P dev:<owner>:<device>``, expiring ``ttl_s`` after they were written."""

    def __init__(self, client: redis.Redis, prefix: str, ttl_s: float = 600.0) -> None:
        self.r = client
        self.p = prefix
        self.ttl_s = ttl_s

    def _key(self, owner: str, device_id: str) -> str:
        # The owner's length first, so that ("a:b", "c") and ("a", "b:c") are different keys.
        return f"{self.p}dev:{len(owner)}:{owner}:{device_id}"

    @_guard
    def get(self, owner: str, device_id: str) -> DeviceState | None:
        raw = self.r.get(self._key(owner, device_id))
        if raw is None:
            return None
        d = json.loads(raw)
        st = DeviceState(tuple(d["ecef_from_device"]), float(d["updated_at"]), tuple(d["first_cam_device"]))  # type: ignore[arg-type]
        if time.time() - st.updated_at > self.ttl_s:
            return None
        return st

    @_guard
    def put(self, owner: str, device_id: str, state: DeviceState) -> None:
        d = {
            "ecef_from_device": list(state.ecef_from_device),
            "updated_at": state.updated_at,
            "first_cam_device": list(state.first_cam_device),
        }
        self.r.set(self._key(owner, device_id), json.dumps(d), px=max(1, int(self.ttl_s * 1000)))


# KEYS: bucket, slots, penalty (set by _PENALIZE). ARGV: rate_per_s, burst, max_concurrent, slot_ttl_s, slot id.
# Returns {allowed (0|1), retry_after_s, reason}. The concurrency slots are a sorted set of leases (member: a slot
# id, score: when it expires): a slot that its replica never gives back (killed) expires on its own, whatever
# traffic the identity keeps sending.
_ACQUIRE = """
local t = redis.call('TIME')
local now = tonumber(t[1]) + tonumber(t[2]) / 1000000
local rate = tonumber(ARGV[1])
local burst = tonumber(ARGV[2])
local maxc = tonumber(ARGV[3])
local slot_ttl = tonumber(ARGV[4])
local penalty = redis.call('PTTL', KEYS[3])
if penalty > 0 then return {0, math.max(1, math.ceil(penalty / 1000)), 'penalty'} end
local b = redis.call('HMGET', KEYS[1], 'tokens', 'at')
local tokens = tonumber(b[1]) or burst
local at = tonumber(b[2]) or now
if now > at then tokens = math.min(burst, tokens + (now - at) * rate) end
local idle_ttl = 3600
if rate > 0 then idle_ttl = math.ceil(burst / rate) + 1 end
redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', now)
local inflight = redis.call('ZCARD', KEYS[2])
if inflight >= maxc then
  redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'at', tostring(now))
  redis.call('EXPIRE', KEYS[1], idle_ttl)
  return {0, 1, 'concurrency'}
end
if tokens < 1 then
  redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'at', tostring(now))
  redis.call('EXPIRE', KEYS[1], idle_ttl)
  local wait = 60
  if rate > 0 then wait = math.max(1, math.ceil((1 - tokens) / rate)) end
  return {0, wait, 'rate'}
end
redis.call('HSET', KEYS[1], 'tokens', tostring(tokens - 1), 'at', tostring(now))
redis.call('EXPIRE', KEYS[1], idle_ttl)
redis.call('ZADD', KEYS[2], now + slot_ttl, ARGV[5])
redis.call('EXPIRE', KEYS[2], slot_ttl + 1)
return {1, 0, ''}
"""

# KEYS: strikes, penalty. ARGV: base_s, max_s. Returns the penalty in seconds (as a string).
_PENALIZE = """
local base = tonumber(ARGV[1])
local maxs = tonumber(ARGV[2])
local n = redis.call('INCR', KEYS[1])
redis.call('EXPIRE', KEYS[1], math.max(1, math.ceil(maxs)))
local s = 0
if n > 1 then s = math.min(maxs, base * 2 ^ (n - 2)) end
local ms = math.ceil(s * 1000)
if ms > 0 and redis.call('PTTL', KEYS[2]) < ms then redis.call('SET', KEYS[2], '1', 'PX', ms) end
return tostring(s)
"""

# KEYS: slots. ARGV: the slot id (its own lease is given back; without an id, the one expiring first).
_RELEASE = """
if ARGV[1] ~= '' then redis.call('ZREM', KEYS[1], ARGV[1]) else redis.call('ZPOPMIN', KEYS[1]) end
if redis.call('ZCARD', KEYS[1]) == 0 then redis.call('DEL', KEYS[1]) end
return 1
"""


class RedisRateLimits(RateLimits):
    """Token bucket + concurrency slots per identity, decided atomically in Redis (Lua scripts). A slot is a
    lease of ``slot_ttl_s`` (the deadline of a batch plus a margin: no batch holds one longer), so the slots of a
    replica that died with batches in flight come back by themselves."""

    def __init__(
        self,
        client: redis.Redis,
        prefix: str,
        rate_per_s: float,
        burst: int,
        max_concurrent: int,
        slot_ttl_s: float = 300.0,
    ) -> None:
        self.r = client
        self.p = prefix
        self.rate_per_s = float(rate_per_s)
        self.burst = int(burst)
        self.max_concurrent = int(max_concurrent)
        self.slot_ttl_s = max(1, math.ceil(slot_ttl_s))
        self._acquire = client.register_script(_ACQUIRE)
        self._release = client.register_script(_RELEASE)
        self._penalize = client.register_script(_PENALIZE)

    @_guard
    def acquire(self, identity: str) -> RateDecision:
        k = f"{self.p}rl:{identity}"
        slot = secrets.token_hex(8)
        allowed, retry, reason = self._acquire(
            keys=[k, k + ":slots", k + ":penalty"],
            args=[self.rate_per_s, self.burst, self.max_concurrent, self.slot_ttl_s, slot],
        )
        ok = bool(int(allowed))
        return RateDecision(ok, int(retry), str(reason or ""), slot if ok else "")

    @_guard
    def release(self, identity: str, slot: str = "") -> None:
        self._release(keys=[f"{self.p}rl:{identity}:slots"], args=[slot])

    @_guard
    def penalize(self, identity: str, base_s: float, max_s: float) -> float:
        k = f"{self.p}rl:{identity}"
        return float(self._penalize(keys=[k + ":strikes", k + ":penalty"], args=[float(base_s), float(max_s)]))

    @_guard
    def forgive(self, identity: str) -> None:
        self.r.delete(f"{self.p}rl:{identity}:strikes")


class RedisRecentBatches(RecentBatches):
    """The newest ``maxlen`` batch entries as a Redis list (newest first)."""

    def __init__(self, client: redis.Redis, prefix: str, maxlen: int = 500) -> None:
        self.r = client
        self.key = f"{prefix}recent"
        self.maxlen = maxlen

    @_guard
    def append(self, entry: dict[str, Any]) -> None:
        if "batch_id" not in entry:
            raise ValueError("a recent-batch entry needs a batch_id")
        with self.r.pipeline(transaction=True) as pipe:
            pipe.lpush(self.key, json.dumps(entry))
            pipe.ltrim(self.key, 0, self.maxlen - 1)
            pipe.execute()

    @_guard
    def list(self, limit: int = 100) -> list[dict[str, Any]]:
        if limit <= 0:
            return []
        return [json.loads(x) for x in self.r.lrange(self.key, 0, limit - 1)]

    @_guard
    def get(self, batch_id: str) -> dict[str, Any] | None:
        for raw in self.r.lrange(self.key, 0, -1):
            e = json.loads(raw)
            if e.get("batch_id") == batch_id:
                return e
        return None


class _SharedClient:
    """Closes the one client the four backends share, once."""

    def __init__(self, client: redis.Redis) -> None:
        self.client = client
        self.closed = False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.client.close()


def redis_state(settings: Any, url: str) -> State:
    """The Redis backends for ``settings`` on the server at ``url``, keys under ``settings.redis_prefix``.

    Raises :class:`StateUnavailable` when the server cannot be reached at start-up."""
    prefix = getattr(settings, "redis_prefix", None) or DEFAULT_PREFIX
    client = connect(url)
    try:
        client.ping()
    except _CONNECTION_ERRORS as exc:
        raise StateUnavailable(f"redis at start-up: {type(exc).__name__}: {exc}") from None
    shared = _SharedClient(client)
    jobs = RedisJobs(client, prefix, settings.job_ttl_s)
    continuity = RedisContinuity(client, prefix, settings.continuity_ttl_s)
    slot_ttl = float(getattr(settings, "deadline_s", 120.0)) + 60.0
    rates = RedisRateLimits(
        client, prefix, settings.rate_limit_per_s, settings.rate_limit_burst, settings.max_concurrent, slot_ttl
    )
    recent = RedisRecentBatches(client, prefix, settings.recent_batches)
    for part in (jobs, continuity, rates, recent):
        part.close = shared.close  # type: ignore[method-assign]
    return State(jobs=jobs, continuity=continuity, rate_limits=rates, recent=recent, backend="redis")
