"""The embedded default queue: the accepting process submits the batch to its own worker pool at once and
records the outcome; jobs live as long as this process (and ``state``'s TTL)."""

from __future__ import annotations

import asyncio
from typing import Any

from ..localize_flow import submit
from ..state import Job
from .base import JobQueue, run_job


class InProcessQueue(JobQueue):
    """Runs each accepted job in this process (an asyncio task waiting for the pool)."""

    backend = "in-process"

    def __init__(self, svc: Any) -> None:
        self.svc = svc

    async def submit_localize(self, prep: Any) -> Job:
        fut = submit(self.svc, prep)  # 503 when saturated, before any job exists
        job = self.svc.state.jobs.create("localize", prep.owner)
        task = asyncio.get_running_loop().create_task(run_job(self.svc, job.job_id, prep, fut))
        self.svc.background_tasks.add(task)
        task.add_done_callback(self.svc.background_tasks.discard)
        return job
