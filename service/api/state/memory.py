"""The embedded default state backend: everything in this process's memory (lost on restart).

Thread-safe; bounded (oldest finished jobs, least recently updated devices and oldest batches go first).
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from collections import OrderedDict, deque
from typing import Any

from .base import (
    FINISHED_STATES,
    DeviceContinuity,
    DeviceState,
    Job,
    Jobs,
    RateDecision,
    RateLimits,
    RecentBatches,
)


class MemoryJobs(Jobs):
    """Jobs in a dict, finished ones expiring ``ttl_s`` after they finished; at most ``max_jobs``."""

    def __init__(self, ttl_s: float = 3600.0, max_jobs: int = 10_000) -> None:
        self.ttl_s = ttl_s
        self.max_jobs = max_jobs
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()

    def create(self, kind: str, owner: str) -> Job:
        job = Job(job_id=secrets.token_urlsafe(12), kind=kind, owner=owner, created_at=time.time())
        with self._lock:
            self._purge_locked()
            self._jobs[job.job_id] = job
        return Job.from_dict(job.to_dict())

    def get(self, job_id: str, owner: str | None = None, kind: str | None = None) -> Job | None:
        with self._lock:
            self._purge_locked()
            job = self._jobs.get(job_id)
            if job is None or (kind is not None and job.kind != kind) or (owner is not None and job.owner != owner):
                return None
            return Job.from_dict(job.to_dict())

    def update(self, job_id: str, **changes: Any) -> None:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None or job.status in FINISHED_STATES:
                return
            for k, v in changes.items():
                setattr(job, k, v)
            if job.status in FINISHED_STATES and job.finished_at is None:
                job.finished_at = time.time()

    def list(self, kind: str | None = None, limit: int = 100) -> list[Job]:
        with self._lock:
            self._purge_locked()
            jobs = [j for j in self._jobs.values() if kind is None or j.kind == kind]
        jobs.sort(key=lambda j: j.created_at, reverse=True)
        return [Job.from_dict(j.to_dict()) for j in jobs[:limit]]

    def count(self) -> int:
        return len(self._jobs)

    def _purge_locked(self) -> None:
        now = time.time()
        dead = [k for k, j in self._jobs.items() if j.finished_at is not None and now > j.finished_at + self.ttl_s]
        for k in dead:
            del self._jobs[k]
        if len(self._jobs) >= self.max_jobs:
            finished = sorted((j.finished_at, k) for k, j in self._jobs.items() if j.finished_at is not None)
            for _, k in finished[: len(self._jobs) - self.max_jobs + 1]:
                del self._jobs[k]


class MemoryContinuity(DeviceContinuity):
    """Device states keyed by (owner, device_id), expiring after ``ttl_s``; at most ``max_devices`` in all and
    at most ``max_per_owner`` per owner (key identity).

    A new device of an owner at its quota evicts that owner's least recently used device, never another
    owner's: one key sending many ``device_id`` s only forgets its own devices. The global bound evicts the least
    recently used device of all (it only acts when many identities each hold many devices).
    """

    def __init__(self, ttl_s: float = 600.0, max_devices: int = 10_000, max_per_owner: int = 1_000) -> None:
        self.ttl_s = ttl_s
        self.max_devices = max_devices
        self.max_per_owner = max(1, int(max_per_owner))
        self._states: OrderedDict[tuple[str, str], DeviceState] = OrderedDict()
        self._by_owner: dict[str, OrderedDict[str, None]] = {}  # owner -> its device ids, least recent first
        self._lock = threading.Lock()

    def _drop_locked(self, owner: str, device_id: str) -> None:
        self._states.pop((owner, device_id), None)
        mine = self._by_owner.get(owner)
        if mine is not None:
            mine.pop(device_id, None)
            if not mine:
                del self._by_owner[owner]

    def get(self, owner: str, device_id: str) -> DeviceState | None:
        with self._lock:
            st = self._states.get((owner, device_id))
            if st is not None and time.time() - st.updated_at > self.ttl_s:
                self._drop_locked(owner, device_id)
                return None
            return st

    def put(self, owner: str, device_id: str, state: DeviceState) -> None:
        with self._lock:
            self._states[(owner, device_id)] = state
            self._states.move_to_end((owner, device_id))
            mine = self._by_owner.setdefault(owner, OrderedDict())
            mine[device_id] = None
            mine.move_to_end(device_id)
            while len(mine) > self.max_per_owner:  # over its quota: the owner's own oldest device goes
                self._drop_locked(owner, next(iter(mine)))
            while len(self._states) > self.max_devices:
                (o, d), _ = next(iter(self._states.items()))
                self._drop_locked(o, d)


class MemoryRateLimits(RateLimits):
    """Token bucket + concurrency count per identity, in memory."""

    def __init__(self, rate_per_s: float, burst: int, max_concurrent: int, max_identities: int = 100_000) -> None:
        self.rate_per_s = float(rate_per_s)
        self.burst = int(burst)
        self.max_concurrent = int(max_concurrent)
        self.max_identities = max_identities
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # identity -> (tokens, at)
        self._inflight: dict[str, int] = {}
        self._strikes: dict[str, tuple[int, float]] = {}  # identity -> (consecutive strikes, forget at)
        self._penalty_until: dict[str, float] = {}
        self._lock = threading.Lock()

    def acquire(self, identity: str) -> RateDecision:
        now = time.monotonic()
        with self._lock:
            until = self._penalty_until.get(identity)
            if until is not None:
                if now < until:
                    return RateDecision(False, max(1, math.ceil(until - now)), "penalty")
                del self._penalty_until[identity]
            tokens, at = self._buckets.get(identity, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - at) * self.rate_per_s)
            if self._inflight.get(identity, 0) >= self.max_concurrent:
                self._buckets[identity] = (tokens, now)
                return RateDecision(False, 1, "concurrency")
            if tokens < 1.0:
                self._buckets[identity] = (tokens, now)
                wait = (1.0 - tokens) / self.rate_per_s if self.rate_per_s > 0 else 60.0
                return RateDecision(False, max(1, math.ceil(wait)), "rate")
            self._buckets[identity] = (tokens - 1.0, now)
            self._buckets.move_to_end(identity)
            while len(self._buckets) > self.max_identities:
                self._buckets.popitem(last=False)
            self._inflight[identity] = self._inflight.get(identity, 0) + 1
            return RateDecision(True)

    def release(self, identity: str, slot: str = "") -> None:
        with self._lock:  # slots are a count here (one process): any of the identity's
            n = self._inflight.get(identity, 0) - 1
            if n > 0:
                self._inflight[identity] = n
            else:
                self._inflight.pop(identity, None)

    def penalize(self, identity: str, base_s: float, max_s: float) -> float:
        now = time.monotonic()
        with self._lock:
            n, forget_at = self._strikes.get(identity, (0, now))
            n = n + 1 if now < forget_at else 1
            seconds = 0.0 if n == 1 else min(float(max_s), float(base_s) * 2.0 ** (n - 2))
            self._strikes[identity] = (n, now + float(max_s))
            self._penalty_until[identity] = max(self._penalty_until.get(identity, now), now + seconds)
            if len(self._strikes) > self.max_identities:  # bounded: drop the strikes already forgotten
                self._strikes = {k: v for k, v in self._strikes.items() if v[1] > now}
            return seconds

    def forgive(self, identity: str) -> None:
        with self._lock:
            self._strikes.pop(identity, None)


class MemoryRecentBatches(RecentBatches):
    """A deque of the last ``maxlen`` batch entries."""

    def __init__(self, maxlen: int = 500) -> None:
        self.maxlen = maxlen
        self._items: deque[dict[str, Any]] = deque(maxlen=maxlen)
        self._lock = threading.Lock()

    def append(self, entry: dict[str, Any]) -> None:
        if "batch_id" not in entry:
            raise ValueError("a recent-batch entry needs a batch_id")
        with self._lock:
            self._items.append(dict(entry))

    def list(self, limit: int = 100) -> list[dict[str, Any]]:
        with self._lock:
            items = list(self._items)
        return [dict(e) for e in reversed(items[-limit:])] if limit > 0 else []

    def get(self, batch_id: str) -> dict[str, Any] | None:
        with self._lock:
            for e in reversed(self._items):
                if e.get("batch_id") == batch_id:
                    return dict(e)
        return None
