"""Asynchronous localize jobs: accepted by one replica, run by a worker pool, their state in
:mod:`service.api.state`.

:func:`open_queue` picks the backend once, from the settings: in-process (the embedded default: the accepting
process runs the job) unless a Redis URL is configured, then the queue library arq over Redis
(:mod:`service.api.queue.arq_redis`): every replica consumes the queue, and a job whose replica dies is run by
another.
"""

from __future__ import annotations

from typing import Any

from .base import JobQueue, job_payload, run_job
from .inprocess import InProcessQueue

__all__ = ["JobQueue", "job_payload", "open_queue", "run_job"]


def open_queue(svc: Any) -> JobQueue:
    """The job queue of ``svc`` (in-process unless ``svc.settings.redis_url`` is set)."""
    if svc.settings.redis_url:
        from .arq_redis import ArqQueue  # lazy: arq (the queue library) only when redis_url is configured

        return ArqQueue(svc)

    return InProcessQueue(svc)
