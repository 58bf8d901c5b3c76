"""The job queue interface and what every backend shares: the payload of a queued localize job and how a
job's state moves (``queued`` -> ``running`` -> ``succeeded`` | ``failed``) while it runs."""

from __future__ import annotations

import abc
import asyncio
import base64
import logging
import time
from typing import Any

from ..admission import batch_outcome, job_finished
from ..localize_flow import finish
from ..problems import Problem
from ..state import Job

log = logging.getLogger("marloc.api.queue")

PAYLOAD_VERSION = 1


class JobQueue(abc.ABC):
    """Where ``POST /v1/localize/jobs`` puts a prepared batch. Started and closed in the app's lifespan."""

    backend: str

    async def start(self) -> None:  # noqa: B027 - optional hook
        """Connect and start consuming (backends that consume)."""

    @abc.abstractmethod
    async def submit_localize(self, prep: Any) -> Job:
        """Accept a prepared batch (:class:`~service.api.localize_flow.Prepared`) as a new ``queued`` job owned
        by ``prep.owner``; raise :class:`Problem` (503) when it cannot be accepted now."""

    async def close(self) -> None:  # noqa: B027 - optional hook
        """Stop consuming; a job running here is left for another replica (backends that can)."""


def job_payload(prep: Any) -> dict[str, Any]:
    """What a queued job carries so that any replica can run it: the owner, the validated request as JSON with
    every image moved to ``parts`` as bytes (base64 frames decoded once, here), and the acceptance time
    (wall-clock seconds, for the job's deadline)."""
    parts: dict[str, bytes] = dict(prep.parts or {})
    frames = []
    for i, f in enumerate(prep.req.frames):
        if f.image_base64 is not None:
            name = f"_b64_{i}"
            while name in parts:
                name += "_"
            parts[name] = base64.b64decode(f.image_base64)
            f = f.model_copy(update={"image_base64": None, "image_part": name})
        frames.append(f)
    req = prep.req.model_copy(update={"frames": frames})
    used = {f.image_part for f in frames}
    return {
        "v": PAYLOAD_VERSION,
        "owner": prep.owner,
        "request": req.model_dump_json(),
        "parts": {k: v for k, v in parts.items() if k in used},
        "accepted_at": time.time(),
        "slot": prep.slot,
    }


async def run_job(svc: Any, job_id: str, prep: Any, fut: asyncio.Future | None) -> None:
    """Wait for a submitted batch and record the outcome on the job (never raises: a failure is recorded)."""
    jobs = svc.state.jobs
    outcome = "internal-error"
    jobs.update(job_id, status="running")
    try:
        res = await finish(svc, prep, fut)
        jobs.update(job_id, status="succeeded", result=res.model_dump(mode="json"))
        outcome = batch_outcome(res)
    except Problem as p:  # the owner reads it: the public document (no paths, no exception text)
        jobs.update(job_id, status="failed", error=p.to_dict())
        outcome = p.slug
    except Exception:  # recorded on the job, never lost
        log.exception("job failed", extra={"job_id": job_id})
        jobs.update(job_id, status="failed", error=Problem("internal-error", "the job failed (logged)").to_dict())
    finally:  # the owner's concurrency slot, held since the batch was admitted
        await job_finished(svc, prep.owner, outcome, prep.slot)
