"""In-memory job store with a time-to-live.

Jobs (asynchronous localizations, Mapillary imports) live in this process's memory: a finished job's result is
kept ``ttl_s`` seconds after it finished (default one hour), then forgotten (GET answers 404). Jobs do **not**
survive a restart of the service. The store is bounded: beyond ``max_jobs`` the oldest finished jobs go first.
"""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Job:
    job_id: str
    kind: str
    status: str = "queued"  # queued | running | succeeded | failed
    created_at: float = field(default_factory=time.time)
    finished_at: float | None = None
    result: Any = None
    error: dict[str, Any] | None = None
    progress: dict[str, Any] = field(default_factory=dict)

    def expires_at(self, ttl_s: float) -> float | None:
        return None if self.finished_at is None else self.finished_at + ttl_s


class JobStore:
    """Thread-safe jobs by id, with expiry of finished jobs after ``ttl_s``."""

    def __init__(self, ttl_s: float = 3600.0, max_jobs: int = 10_000) -> None:
        self.ttl_s = ttl_s
        self.max_jobs = max_jobs
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()

    def create(self, kind: str) -> Job:
        job = Job(job_id=secrets.token_urlsafe(12), kind=kind)
        with self._lock:
            self._purge_locked()
            self._jobs[job.job_id] = job
        return job

    def get(self, job_id: str, kind: str | None = None) -> Job | None:
        with self._lock:
            self._purge_locked()
            job = self._jobs.get(job_id)
        if job is None or (kind is not None and job.kind != kind):
            return None
        return job

    def update(self, job_id: str, **changes: Any) -> None:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                return
            for k, v in changes.items():
                setattr(job, k, v)
            if changes.get("status") in ("succeeded", "failed") and job.finished_at is None:
                job.finished_at = time.time()

    def __len__(self) -> int:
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
