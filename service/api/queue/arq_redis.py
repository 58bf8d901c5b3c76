"""Async localize jobs on arq (https://github.com/python-arq/arq, pinned in ``pyproject.toml``) over Redis: the
only module that imports arq.

Every ``marloc serve --redis URL`` enqueues the jobs it accepts and also consumes the queue in its own event
loop (an arq ``Worker`` with ``max_jobs`` = its pool's workers). What arq gives us, unchanged:

- a job stays in the queue (a Redis sorted set) until a consumer **finished** it; while one runs it, an
  in-progress key with a lease of ``job_run_timeout_s + 10`` s keeps the others off. A replica killed mid-job
  leaves the job in the queue; when the lease expires another replica picks it up (acknowledged only when
  done). A replica shut down cleanly gives its running jobs back at once (arq re-queues cancelled jobs).
- ``Retry(defer=...)``: a consumer whose pool is saturated puts the job back for later.

Our job state (``queued | running | succeeded | failed``) is the shared :class:`~service.api.state.Jobs`, not
arq's result keys (``keep_result=0``): any replica answers ``GET /v1/localize/jobs/{id}``. A job's deadline is
``deadline_s`` from its **acceptance**, whichever replica runs it and however often; a try is bounded by
``job_run_timeout_s`` (the lease).

What arq writes to Redis (the job: function name, arguments with the payload of
:func:`~service.api.queue.base.job_payload`; a failed job's result) is **JSON**, not arq's default pickle
(:func:`dumps` / :func:`loads`; bytes travel as base64): whoever can write to Redis can make replicas run a
localization of their choosing, never code of their choosing. A job that is not such JSON fails to deserialize
and is dropped by arq (logged), nothing of it runs.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import time
from typing import Any

from arq import create_pool
from arq.connections import ArqRedis, RedisSettings
from arq.worker import Retry, Worker, func

from ..admission import job_finished
from ..decode import parse_localize_json
from ..localize_flow import prepare_parsed, submit
from ..problems import Problem
from ..state import Job, StateUnavailable
from .base import PAYLOAD_VERSION, JobQueue, job_payload, run_job

log = logging.getLogger("marloc.api.queue")

FUNCTION = "marloc_localize"
LEASE_EXTRA_S = 10.0  # arq: in-progress lease = the function's timeout + 10 s


_BYTES = "$bytes"


def _encode(obj: Any) -> Any:
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return {_BYTES: base64.b64encode(bytes(obj)).decode("ascii")}
    if isinstance(obj, BaseException):  # a failed job's result (arq stores it; we keep no results)
        return {"error": type(obj).__name__, "detail": str(obj)[:500]}
    return repr(obj)[:500]


def _decode(d: dict[str, Any]) -> Any:
    if len(d) == 1 and _BYTES in d:
        return base64.b64decode(d[_BYTES], validate=True)
    return d


def dumps(obj: Any) -> bytes:
    """arq's job serializer: JSON (bytes as ``{"$bytes": base64}``, exceptions as their name and text, anything
    else as its repr), never pickle."""
    return json.dumps(obj, default=_encode, separators=(",", ":")).encode()


def loads(data: bytes) -> Any:
    """arq's job deserializer: JSON only (a pickle or any other bytes raise, and arq drops the job)."""
    return json.loads(data, object_hook=_decode)


class ArqQueue(JobQueue):
    """arq over the Redis server of ``svc.settings.redis_url``, queue ``<redis_prefix>queue``."""

    backend = "arq"

    def __init__(self, svc: Any) -> None:
        self.svc = svc
        s = svc.settings
        self.queue_name = f"{s.redis_prefix}queue"
        self.redis_settings = RedisSettings.from_dsn(s.redis_url)
        self.redis_settings.conn_timeout = 2
        self.pool: ArqRedis | None = None
        self.worker: Worker | None = None
        self._task: asyncio.Task | None = None

    async def start(self) -> None:
        s = self.svc.settings
        self.pool = await create_pool(
            self.redis_settings, default_queue_name=self.queue_name, job_serializer=dumps, job_deserializer=loads
        )
        self.worker = Worker(
            functions=[func(self._run, name=FUNCTION, timeout=s.job_run_timeout_s, max_tries=1000)],
            queue_name=self.queue_name,
            redis_pool=self.pool,
            handle_signals=False,
            max_jobs=max(1, s.workers),
            keep_result=0,
            poll_delay=0.2,
            health_check_interval=30,
            health_check_key=f"{self.queue_name}:health-check",
            job_serializer=dumps,
            job_deserializer=loads,
        )
        self._task = asyncio.get_running_loop().create_task(self._consume())

    async def _consume(self) -> None:
        """The arq worker's loop; it is restarted after a lost Redis connection (recovery without restart)."""
        assert self.worker is not None
        while True:
            try:
                await self.worker.main()
                return
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # Redis gone: arq's loop ends; poll again once it is back
                log.warning("job queue consumer stopped; retrying", extra={"error": f"{type(exc).__name__}: {exc}"})
                await asyncio.sleep(1.0)

    async def submit_localize(self, prep: Any) -> Job:
        assert self.pool is not None, "ArqQueue.start() was not awaited"
        job = self.svc.state.jobs.create("localize", prep.owner)
        try:
            queued = await self.pool.enqueue_job(FUNCTION, job.job_id, job_payload(prep), _job_id=job.job_id)
        except Exception as exc:  # Redis gone between the two writes: the job cannot run, say so on it
            with contextlib.suppress(Exception):
                self.svc.state.jobs.update(
                    job.job_id, status="failed", error=Problem("state-unavailable", "not queued").to_dict()
                )
            raise StateUnavailable(f"job queue: {type(exc).__name__}: {exc}") from None
        if queued is None:  # arq refused a duplicate id: cannot happen with fresh random ids
            raise Problem("internal-error", "job id already queued")
        return job

    async def _run(self, ctx: dict[str, Any], job_id: str, payload: dict[str, Any]) -> None:
        """One try of a queued job on this replica (any replica: the payload carries everything)."""
        svc = self.svc
        s = svc.settings
        jobs = svc.state.jobs
        try:
            if payload.get("v") != PAYLOAD_VERSION:
                raise Problem("internal-error", f"job payload version {payload.get('v')!r} is not understood")
            age = max(0.0, time.time() - float(payload["accepted_at"]))
            if age > s.deadline_s:
                raise Problem("deadline-exceeded", f"the job was accepted {age:.0f} s ago (deadline {s.deadline_s} s)")
            t_arrival = time.monotonic() - age
            req = parse_localize_json(payload["request"].encode())
            prep = await prepare_parsed(svc, payload["owner"], req, payload["parts"], t_arrival, time.perf_counter())
            prep.slot = str(payload.get("slot", ""))
            # This try ends before its lease does (so the pool's deadline answers, not arq's cancellation).
            deadline = min(t_arrival + s.deadline_s, time.monotonic() + s.job_run_timeout_s - 1.0)
            try:
                fut = submit(svc, prep, deadline=deadline)
            except Problem as p:
                if p.slug == "overloaded":  # this replica's pool is full: back to the queue for any replica
                    jobs.update(job_id, status="queued")
                    raise Retry(defer=1.0) from None
                raise
        except Problem as p:
            jobs.update(job_id, status="failed", error=p.to_dict())

            # the slot held since admission
            await job_finished(svc, str(payload.get("owner", "")), p.slug, str(payload.get("slot", "")))
            return
        except StateUnavailable:
            raise Retry(defer=1.0) from None
        try:
            await run_job(svc, job_id, prep, fut)
        except StateUnavailable:
            raise Retry(defer=1.0) from None

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(BaseException):
                await self._task
        if self.worker is not None:
            for t in list(self.worker.tasks.values()):
                t.cancel()  # arq re-queues a cancelled job: another replica runs it at once
            with contextlib.suppress(BaseException):
                await asyncio.wait_for(asyncio.gather(*self.worker.tasks.values(), return_exceptions=True), 5)
        if self.pool is not None:
            with contextlib.suppress(Exception):
                await self.pool.aclose()
