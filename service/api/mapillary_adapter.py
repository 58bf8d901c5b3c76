"""The Mapillary import jobs of the admin API, on the cache's importer (:mod:`reference_cache.mapillary`).

:class:`ImportRunner` owns the import threads of one app: at most ``max_concurrent`` run at once (beyond it
:meth:`ImportRunner.start` raises a 503 ``imports-saturated`` problem), each can be cancelled
(:meth:`ImportRunner.cancel`: the job becomes ``cancelled`` at once, the importer stops between two images,
so nothing is half-stored), and :meth:`ImportRunner.close` (app shutdown) cancels the running ones and waits
for their threads.

A job cancelled from another replica (shared job state) is seen by the importer through the job's status,
which it re-reads after every image.

Where the importer may connect is operator configuration only (settings / ``MARLOC_MAPILLARY_*``): a request
body names the bbox, the limit, the thumbnail size and optionally a token, never a host. The access token is
used for its job only: it is never stored, logged or returned.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from reference_cache.errors import ReferenceValidationError
from reference_cache.mapillary import BBox, MapillaryConfig, MapillaryImporter, safe_reason

from . import schemas
from .problems import Problem

log = logging.getLogger("marloc.api.imports")

KIND = "mapillary-import"


def importer_config(settings: Any, req: schemas.MapillaryImportRequest) -> MapillaryConfig:
    """The importer's configuration: the operator's settings plus what a request may choose."""
    cfg: dict[str, Any] = {"thumbnail": f"thumb_{req.thumb_size}_url", "max_images": req.limit}
    if req.access_token:
        cfg["token"] = req.access_token
    elif getattr(settings, "mapillary_token", None) is not None:
        cfg["token"] = settings.mapillary_token.get_secret_value()
    for key in ("api_base", "image_hosts", "allow_http_loopback"):
        v = getattr(settings, f"mapillary_{key}", None)
        if v is not None:
            cfg["base_url" if key == "api_base" else key] = v
    return MapillaryConfig.model_validate(cfg)


class ImportRunner:
    """The import jobs of one app (threads, cancel flags, the concurrency cap).

    Args:
        jobs: the jobs backend (:class:`~service.api.state.base.Jobs`).
        max_concurrent: imports allowed to run at once in this process.
    """

    def __init__(self, jobs: Any, max_concurrent: int = 2) -> None:
        self.jobs = jobs
        self.max_concurrent = max(1, int(max_concurrent))
        self._lock = threading.Lock()
        self._running: dict[str, tuple[threading.Thread, threading.Event]] = {}
        self._closing = False

    @property
    def running(self) -> int:
        with self._lock:
            return len(self._running)

    def start(
        self,
        owner: str,
        req: schemas.MapillaryImportRequest,
        store: Any,
        backends: Callable[[], list[Any]],
        settings: Any,
    ) -> Any:
        """Create the job and start its thread; returns the job.

        Raises:
            Problem: 503 ``imports-saturated`` (with Retry-After) when ``max_concurrent`` imports run, or the
                service is shutting down; 422 when the configuration refuses the request (e.g. no token).
        """
        try:
            cfg = importer_config(settings, req)
            BBox(*req.bbox)
        except (ValueError, ReferenceValidationError) as exc:
            raise Problem("invalid-request", safe_reason(str(exc))) from None
        with self._lock:
            if self._closing:
                raise Problem("imports-saturated", "the service is shutting down", headers={"Retry-After": "5"})
            if len(self._running) >= self.max_concurrent:
                raise Problem(
                    "imports-saturated",
                    f"{len(self._running)} imports are running (at most {self.max_concurrent} at once)",
                    headers={"Retry-After": "30"},
                )
            job = self.jobs.create(KIND, owner)
            self.jobs.update(job.job_id, progress={"done": 0, "total": req.limit, "failed": 0, "message": "queued"})
            cancel = threading.Event()
            t = threading.Thread(
                target=self._run,
                args=(job.job_id, req, cfg, store, backends, cancel),
                name=f"marloc-import-{job.job_id[:6]}",
                daemon=True,
            )
            self._running[job.job_id] = (t, cancel)
        t.start()
        return job

    def cancel(self, job_id: str, reason: str = "cancelled by an admin") -> None:
        """Mark the job ``cancelled`` (at once) and ask its importer, if it runs here, to stop."""
        job = self.jobs.get(job_id, kind=KIND)
        if job is None:
            return
        prog = dict(job.progress or {})
        prog["message"] = reason
        self.jobs.update(job_id, status="cancelled", progress=prog)
        with self._lock:
            entry = self._running.get(job_id)
        if entry is not None:
            entry[1].set()

    def close(self, timeout_s: float = 10.0) -> None:
        """Shutdown: refuse new imports, cancel the running ones and wait (up to ``timeout_s``) for them."""
        with self._lock:
            self._closing = True
            entries = dict(self._running)
        for job_id in entries:
            self.cancel(job_id, "cancelled: the service shut down")
        end = time.monotonic() + timeout_s
        for t, _ in entries.values():
            t.join(max(0.0, end - time.monotonic()))

    def _run(
        self,
        job_id: str,
        req: schemas.MapillaryImportRequest,
        cfg: MapillaryConfig,
        store: Any,
        backends: Callable[[], list[Any]],
        cancel: threading.Event,
    ) -> None:
        jobs = self.jobs
        try:
            jobs.update(job_id, status="running")

            def on_progress(p: dict[str, Any]) -> None:
                jobs.update(
                    job_id,
                    progress={
                        "done": int(p.get("done", 0)),
                        "total": req.limit,
                        "failed": int(p.get("failed", 0)),
                        "message": f"skipped {p.get('skipped', 0)}, requests {p.get('requests', 0)}",
                    },
                )
                job = jobs.get(job_id)  # cancelled elsewhere (another replica, DELETE)?
                if job is None or job.status == "cancelled":
                    cancel.set()

            importer = MapillaryImporter(store, cfg, backends=backends(), cancel=cancel)
            report = importer.run(BBox(*req.bbox), on_progress=on_progress, cancel=cancel)
            d = report.to_dict()
            d.pop("imported_ids", None)
            final = {"done": d["done"], "total": req.limit, "failed": d["failed"], "message": "finished"}
            if report.cancelled:
                final["message"] = "cancelled"
                jobs.update(job_id, status="cancelled", progress=final, result=d)
            else:
                jobs.update(job_id, status="succeeded", progress=final, result=d)
        except Problem as p:
            jobs.update(job_id, status="failed", error=p.to_dict())
        except Exception as exc:  # recorded on the job with a short reason (never the token, never remote text)
            log.exception("mapillary import failed", extra={"job_id": job_id})
            jobs.update(
                job_id,
                status="failed",
                error=Problem("internal-error", f"import failed: {type(exc).__name__}").to_dict(),
            )
        finally:
            with self._lock:
                self._running.pop(job_id, None)
