"""What runs inside each worker process: the pipeline (models loaded once) and a read handle on the cache.

The parent sends a :class:`LocalizeTask` (decoded frames, the chosen reference records, the work ENU origin);
the worker builds :class:`ReferenceView`s in that ENU frame, runs :meth:`Localizer.localize` and returns the
:class:`BatchResult` (poses in the work ENU frame). Reference features are read lazily (through the worker's
feature LRU) only for the references the pipeline uses; those missing from the cache are computed once and
persisted to the cache.
"""

from __future__ import annotations

import logging
import os
import platform
from dataclasses import dataclass
from importlib.metadata import version
from typing import Any

import cv2
import numpy

from reference_cache import ingest
from reference_cache.errors import ReferenceNotFoundError, StoreUnavailableError
from reference_cache.feature_lru import FeatureLRU
from service.localization.io.reference_sigmas import ReferenceSigmaDefaults
from service.localization.types import BatchResult, FrameResult, FrameStatus, QueryBatch

from .logs import setup_logging
from .references import open_store

log = logging.getLogger("marloc.api.worker")


@dataclass
class LocalizeTask:
    """One batch for a worker.

    Attributes:
        batch: decoded frames; ``batch.prior`` (if any) is in the work ENU frame.
        records: the candidate :class:`~reference_cache.records.ReferenceRecord` s.
        work_origin: [lat_deg, lon_deg, h_m] of the work ENU frame.
    """

    batch: QueryBatch
    records: list[Any]
    work_origin: tuple[float, float, float]


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "numpy": numpy.__version__, "opencv": cv2.__version__}
    for mod in ("pycolmap", "gtsam", "onnxruntime"):
        try:
            out[mod] = str(__import__(mod).__version__)
        except Exception:  # optional or without __version__
            pass
    try:
        out["marloc"] = version("marloc")
    except Exception:
        out["marloc"] = "0+unknown"
    return out


class LocalizeHandler:
    """The worker-side handler (built once per worker process by :func:`make_handler`)."""

    def __init__(
        self,
        store_url: str,
        pipeline_config: str | None,
        pipeline_overrides: dict[str, Any] | None,
        cv_threads: int = 1,
        feature_cache_mb: int = 256,
        blobs_dir: str | None = None,
        reference_sigma_defaults: str | None = None,
        use_refined_poses: bool = True,
    ) -> None:
        from service.localization.pipeline import Localizer, load_config  # lazy: the pipeline (~1 s): workers

        cv2.setNumThreads(max(1, cv_threads))
        self.config = load_config(pipeline_config, pipeline_overrides)
        self.localizer = Localizer(self.config)
        self.store = open_store(store_url, blobs_dir)  # each worker opens the store from its URL
        # Reference features stay warm here between requests (never re-read or re-extracted per batch).
        self.feature_cache = FeatureLRU(max(0, feature_cache_mb) * 2**20)
        # What a reference that states no pose sigma takes, per source kind (Settings.reference_sigma_defaults).
        self.sigma_defaults = ReferenceSigmaDefaults.parse(reference_sigma_defaults)
        # Registered poses where they exist unless the operator turned them off (Settings.use_refined_poses).
        self.use_refined_poses = bool(use_refined_poses)
        self._versions = _versions()

    def info(self) -> dict[str, Any]:
        return {
            "pid": os.getpid(),
            "feature_key": self.localizer.feature_key,
            "config": self.config.to_dict(),
            "config_hash": self.config.config_hash(),
            "versions": self._versions,
        }

    def __call__(self, task: LocalizeTask) -> BatchResult:
        try:
            return self._run(task)
        except StoreUnavailableError:  # a connection the database dropped is re-opened by the next read: once more
            return self._run(task)

    def _run(self, task: LocalizeTask) -> BatchResult:
        """Localize the batch against its references. A reference deleted or re-ingested while the batch runs
        (the store says so when it is read, or it is no longer the version the batch was given) is skipped:
        the batch runs again without it (at most :data:`MAX_SKIP_ROUNDS` times) and the answer says so in
        ``diagnostics["skipped_references"]``."""
        # A canonical reference order (by source id, whatever order the cache query returned): RANSAC sampling and
        # the retrieval vocabulary depend on it, and `marloc bench` uses the same order (sorted names), so the API
        # and the bench give the same answers.
        records = sorted(task.records, key=lambda r: (r.source, r.source_id))
        skipped: dict[str, str] = {}
        h0, m0 = self.feature_cache.hits, self.feature_cache.misses
        for _ in range(MAX_SKIP_ROUNDS):
            live = [r for r in records if r.id not in skipped]
            if not live:
                return _no_references(task, skipped, self.config)
            gone: set[str] = set()
            try:
                result = self._localize(task, live, gone)
            except Exception:
                gone |= self._changed(live) if not gone else set()
                if not gone:
                    raise
                result = None
            if result is not None:
                used = set(result.references_used)
                gone |= self._changed([r for r in live if r.id in used])
            if not gone:
                assert result is not None
                # this batch's reference-feature LRU lookups (metrics: marloc_feature_cache_lookups_total)
                result.diagnostics["feature_cache"] = {
                    "hits": self.feature_cache.hits - h0,
                    "misses": self.feature_cache.misses - m0,
                }
                if skipped:
                    result.diagnostics["skipped_references"] = [
                        {"ref_id": k, "reason": v} for k, v in sorted(skipped.items())
                    ]
                return result
            for rid in gone:
                skipped[rid] = "deleted or re-ingested while this batch ran"
            log.info("references changed while a batch ran; skipping them", extra={"ref_ids": sorted(gone)})
        raise RuntimeError("the references kept changing while the batch ran")

    def _localize(self, task: LocalizeTask, records: list[Any], gone: set[str]) -> BatchResult:
        # Lazy views: the pipeline reads a reference's features (the LRU, else the store; missing ones are
        # extracted once and persisted, compute_missing) only when it needs them: every area reference's once
        # when the retrieval index of this reference set is built, afterwards only the candidates'.
        views = ingest.to_reference_views(
            self.store,
            records,
            task.work_origin,
            self.localizer.backend,
            compute_missing=True,
            feature_cache=self.feature_cache,
            eager=False,
            sigma_defaults=self.sigma_defaults,
            use_refined=self.use_refined_poses,
        )
        # The pipeline keeps per-reference-set state (vocabulary, index with camera centres) keyed by ref_id:
        # version the ids by the record's last update, so a re-ingested reference (new pose or image) is never
        # served from stale state; the versions are stripped from the result.
        for view, rec in zip(views, records, strict=True):
            view.ref_id = f"{rec.id}{_VERSION_SEP}{rec.updated_at!r}"
            view.load_features = _noting(view.load_features, rec.id, gone, ReferenceNotFoundError)
            view.load_image = _noting(view.load_image, rec.id, gone, ReferenceNotFoundError)
        result = self.localizer.localize(task.batch, views)
        if gone:  # the pipeline may have carried on without a reference that vanished: run again without it
            return None  # type: ignore[return-value]
        return _strip_versions(result)

    def _changed(self, records: list[Any]) -> set[str]:
        """Ids of ``records`` deleted or re-ingested since the batch got them."""
        out = set()
        for r in records:
            now = self.store.get(r.id)
            if now is None or now.updated_at != r.updated_at:
                out.add(r.id)
        return out


MAX_SKIP_ROUNDS = 3


def _noting(fn: Any, ref_id: str, gone: set[str], exc_type: type[Exception]) -> Any:
    """``fn`` that adds ``ref_id`` to ``gone`` when the store says the reference is no longer there."""

    def call(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except exc_type:
            gone.add(ref_id)
            raise

    return call


def _no_references(task: LocalizeTask, skipped: dict[str, str], config: Any) -> BatchResult:
    reason = "every candidate reference was deleted or re-ingested while this batch ran"
    return BatchResult(
        frames=[
            FrameResult(image_id=f.image_id, status=FrameStatus.NO_CANDIDATES, reason=reason)
            for f in task.batch.frames
        ],
        world_from_device=None,
        status="no_references",
        reason=reason,
        config=config.to_dict(),
        config_hash=config.config_hash(),
        diagnostics={"skipped_references": [{"ref_id": k, "reason": v} for k, v in sorted(skipped.items())]},
    )


_VERSION_SEP = "@v"


def _plain(ref_id: str) -> str:
    return ref_id.split(_VERSION_SEP, 1)[0]


def _strip_versions(result: BatchResult) -> BatchResult:
    result.references_used = {_plain(k): v for k, v in result.references_used.items()}
    for c in result.reference_constraints:
        c.ref_a, c.ref_b = _plain(c.ref_a), _plain(c.ref_b)
    for fr in result.frames:
        fr.reference_ids = [_plain(r) for r in fr.reference_ids]
    cands = result.diagnostics.get("candidates")
    if isinstance(cands, list):
        result.diagnostics["candidates"] = [[_plain(r) if isinstance(r, str) else r for r in c] for c in cands]
    return result


def make_handler(log_level: str = "INFO", **kwargs: Any) -> LocalizeHandler:
    """Factory named by the pool's :class:`~service.api.pool.WorkerSpec`
    (``service.api.worker:make_handler``); ``log_level`` is :attr:`~service.api.settings.Settings.log_level`."""
    setup_logging(log_level)
    return LocalizeHandler(**kwargs)
