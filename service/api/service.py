"""What the routes share: settings, the reference store, the worker pool, the state backends, metrics.

One :class:`Service` per app, built in the app's lifespan from :class:`~service.api.settings.Settings`; the
store and the state backends are chosen there, once.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from typing import Any

from reference_cache.errors import StoreUnavailableError
from service.localization.io.reference_sigmas import ReferenceSigmaDefaults

from .mapillary_adapter import ImportRunner
from .metrics import Metrics
from .pool import WorkerPool, WorkerSpec
from .queue import JobQueue, open_queue
from .references import open_store
from .settings import Settings
from .state import State, open_state


class Service:
    """Everything the routes share: settings, pool, reference store, state (jobs, continuity, rate limits,
    recent batches), metrics."""

    def __init__(self, settings: Settings, start_pool: bool = True) -> None:
        self.settings = settings
        self.metrics = Metrics()
        self.state: State = open_state(settings)
        self.store = open_store(settings.store_location, settings.blobs_dir)
        cv_threads = max(1, (os.cpu_count() or 1) // settings.workers)
        self.pool = WorkerPool(
            WorkerSpec(
                "service.api.worker:make_handler",
                {
                    "store_url": settings.store_location,
                    "blobs_dir": str(settings.blobs_dir) if settings.blobs_dir else None,
                    "pipeline_config": settings.pipeline_config,
                    "pipeline_overrides": settings.pipeline_overrides,
                    "cv_threads": cv_threads,
                    "feature_cache_mb": settings.worker_feature_cache_mb,
                    "reference_sigma_defaults": settings.reference_sigma_defaults,
                    "use_refined_poses": settings.use_refined_poses,
                    "log_level": settings.log_level,
                },
            ),
            n_workers=settings.workers,
            queue_size=int(settings.queue_size or 1),
        )
        m = self.metrics
        m.add_gauge("marloc_queue_depth", "Batches waiting for a worker", lambda: self.pool.queue_depth)
        m.add_gauge("marloc_workers_busy", "Workers running a batch", lambda: self.pool.busy)
        m.add_gauge("marloc_workers", "Worker processes configured", lambda: self.pool.n_workers)
        m.add_gauge("marloc_worker_restarts_total", "Workers replaced (crash or deadline)", lambda: self.pool.restarts)
        m.add_gauge("marloc_jobs", "Jobs held", lambda: self.state.jobs.count())
        m.add_gauge("marloc_imports_running", "Mapillary import jobs running", lambda: self.imports.running)
        self.imports = ImportRunner(self.state.jobs, settings.max_concurrent_imports)
        self.background_tasks: set[asyncio.Task] = set()

        self.queue: JobQueue = open_queue(self)  # started in the app's lifespan (needs the event loop)
        self._backend: Any = None
        self.registrar: Any = None  # registration of arriving references (Settings.register_on_ingest)
        if settings.register_on_ingest:
            from reference_cache.register import IngestRegistrar  # lazy: the matcher and solver only when asked

            self.registrar = IngestRegistrar(
                self.store, backend=self.feature_backend,
                sigma_defaults=ReferenceSigmaDefaults.parse(settings.reference_sigma_defaults),
            )  # fmt: skip
            m.add_gauge("marloc_registration_pending", "References waiting for incremental registration",
                        lambda: self.registrar.stats()["pending"])  # fmt: skip
        if start_pool:
            self.pool.start()

    @property
    def jobs(self) -> Any:
        """The jobs backend (``self.state.jobs``)."""
        return self.state.jobs

    def feature_backend(self) -> Any:
        """The pipeline's feature backend in this process (built on first use: uploads extract features)."""
        if self._backend is None:
            from service.localization.features.registry import get_backend  # lazy: only when a route ingests
            from service.localization.pipeline import load_config  # lazy: the pipeline (~1 s), as the line above

            cfg = load_config(self.settings.pipeline_config, self.settings.pipeline_overrides)
            self._backend = get_backend(cfg.features.backend, cfg.features.options)
        return self._backend

    @staticmethod
    def _read(fn: Any, *args: Any, **kwargs: Any) -> Any:
        """A read of the store, tried once more after ``StoreUnavailableError``: a connection the database
        dropped (restart, ``pg_terminate_backend``) fails once and is re-opened by the next call; a store that
        is really down fails again (503 ``store-unavailable``)."""
        try:
            return fn(*args, **kwargs)
        except StoreUnavailableError:
            return fn(*args, **kwargs)

    def store_count(self) -> int:
        return self._read(self.store.count)

    def store_near(self, lat: float, lon: float, radius_m: float) -> list[Any]:
        """References within ``radius_m`` of (lat, lon), nearest first, at most
        max_references_without_prior."""
        limit = self.settings.max_references_without_prior
        return self._read(self.store.query_radius, lat, lon, radius_m, limit=limit).records

    def store_all(self) -> list[Any]:
        return self._read(self.store.list, limit=self.settings.max_references_without_prior).records

    def worker_info(self) -> dict[str, Any]:
        """What a loaded worker reported (versions, feature key, config and its hash); {} before any loaded."""
        return self.pool.loaded_info()

    def register_arrived(self, ref_ids: list[str]) -> None:
        """Queue references that were just stored for incremental registration (when configured)."""
        if self.registrar is not None and ref_ids:
            self.registrar.submit(ref_ids)

    def batch_served(self, result: Any) -> None:
        """Hand a localized batch's reference constraints (metric relative poses of the references it matched) to
        the registrar, which stores them off the request path for later registrations (when configured)."""
        cons = getattr(result, "reference_constraints", None)
        if self.registrar is not None and cons and getattr(result, "status", "") == "localized":
            self.registrar.submit_constraints(cons)

    def close(self) -> None:
        if self.registrar is not None:
            self.registrar.close()
        self.imports.close()
        self.pool.close()
        with contextlib.suppress(Exception):
            self.store.close()
        with contextlib.suppress(Exception):
            self.state.close()
