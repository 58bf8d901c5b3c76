"""On-demand reference registration of one area of the cache (``marloc cache register``, ``POST
/v1/admin/registration``): read the area's references, refine their poses from their mutual geometry
(:mod:`service.localization.registration`, the algorithm) and store each refined pose, its covariance and provenance
**beside** the stated pose (:meth:`ReferenceStore.put_refined`; the stated pose is never changed).

Frames: the algorithm works in ENU at the area's centre (x east, y north, z up); a refined ``world_from_cam`` is
stored as ``ecef_from_cam``, its (6, 6) covariance over [rotation vector (rad), camera centre (m)] rotated from the
area's ENU axes into the local ENU axes at the reference's stated camera centre (how every stored sigma is given).

References that state no sigma and whose source kind's default is exact (:mod:`service.localization.io.
reference_sigmas`) take part as near-fixed anchors (1 mm, 0.01 degree priors) and are not refined: by policy their
pose is exact. Every registration starts from the stated poses (a full registration, not an increment on earlier
refinements).
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from service import geodesy
from service.localization.io.reference_sigmas import ReferenceSigmaDefaults
from service.localization.registration import (
    BATCH_CONSTRAINT_VERSION,
    BatchConstraint,
    PriorModel,
    RegisteredReference,
    RegistrationConfig,
    RegistrationResult,
    register_incremental,
    register_references,
)
from service.localization.types import ReferenceView

from .errors import ReferenceValidationError
from .ingest import BackendLike, resolve_backends, to_reference_views
from .records import ReferenceRecord, RefinedPose, StoredBatchConstraint, validate_position
from .store import ReferenceStore

log = logging.getLogger("marloc.reference_cache.register")

MAX_REFERENCES = 500  # one on-demand registration: pairs and the bundle adjustment grow with the area
EXACT_PRIOR_POSITION_M = 1e-3  # what "exact" is worth as a prior (an anchor the solve does not move)
EXACT_PRIOR_ORIENTATION_DEG = 0.01


def exact_anchor_ids(views: Sequence[ReferenceView]) -> set[str]:
    """Ids of the references that state no pose sigma: exact anchors the solve does not move (their stated pose
    is kept; prior :data:`EXACT_PRIOR_POSITION_M` / :data:`EXACT_PRIOR_ORIENTATION_DEG`)."""
    return {v.ref_id for v in views if v.position_sigma_m is None and v.orientation_sigma_deg is None}


def _solve_summary(
    result: Any, exact: set[str], moves: Any, stored: Sequence[str], stale: Any, cons: Sequence[Any],
) -> dict[str, Any]:
    """The counts both registrations (on demand, incremental) report of one solve."""
    return {
        "exact_anchors": len(exact),
        "registered": len(moves),
        "stored": len(stored),
        "stale": stale,
        "unregistered": len(result.unregistered),
        "pairs_tried": len(result.pairs),
        "pairs_accepted": sum(1 for p in result.pairs if p.get("status") == "accepted"),
        "batch_constraints": len(cons),
        "version": result.version,
    }


def _json(obj: Any) -> Any:
    """``obj`` as plain JSON values (numpy scalars and arrays become floats and lists)."""

    def default(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(f"not JSON serialisable: {type(o).__name__}")

    return json.loads(json.dumps(obj, default=default, allow_nan=False))


def _blocks(M: np.ndarray) -> np.ndarray:
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = M
    return B


def stored_constraints(store: ReferenceStore, ref_ids: Sequence[str]) -> list[BatchConstraint]:
    """The stored batch constraints among ``ref_ids`` as the registration's :class:`BatchConstraint` s (a relative
    pose between two cameras: no frame to convert); their source names the stored row (``source#cid``)."""
    return [
        BatchConstraint(k.ref_a, k.ref_b, k.cam_a_from_cam_b, np.asarray(k.covariance, float), f"{k.source}#{k.cid}")
        for k in store.constraints_among(ref_ids)
    ]


def area_records(store: ReferenceStore, lat: float, lon: float, radius_m: float, limit: int) -> list[ReferenceRecord]:
    """Every reference within ``radius_m`` of (lat, lon), at most ``limit`` (refused beyond it)."""
    lat, lon, _ = validate_position(lat, lon, 0.0, "near")
    if not (math.isfinite(radius_m) and 0 < radius_m <= 5000):
        raise ReferenceValidationError("radius_m", f"must be in (0, 5000] m, got {radius_m!r}")
    page = store.query_radius(lat, lon, radius_m, limit=limit + 1)
    if page.total > limit:
        raise ReferenceValidationError(
            "radius_m", f"{page.total} references within {radius_m:g} m; register at most {limit} at once"
        )
    return page.records


def _store_results(
    store: ReferenceStore,
    result: RegistrationResult,
    records: Sequence[ReferenceRecord],
    views: Sequence[ReferenceView],
    exact: set[str],
    origin: tuple[float, float, float],
    area: dict[str, Any],
    dry_run: bool,
) -> tuple[list[str], list[str], list[dict[str, Any]]]:
    """Store every refined reference of ``result`` (work frame: ENU at ``origin``) beside its stated pose, except
    the exact anchors; returns (stored ids, stale ids, per-reference moves)."""
    ecef_from_world = geodesy.ecef_from_enu_transform(origin)
    by_id = {r.id: r for r in records}
    stated_by_id = {v.ref_id: v for v in views}
    stored: list[str] = []
    stale: list[str] = []
    moves: list[dict[str, Any]] = []
    for ref_id, reg in sorted(result.references.items()):
        rec = by_id[ref_id]
        if ref_id in exact:
            continue
        # covariance: area ENU axes -> local ENU at the stated camera centre (M maps local -> area)
        M = ecef_from_world.R.T @ geodesy.R_ecef_from_enu(rec.lat, rec.lon)
        B = _blocks(M)
        cov = B.T @ np.asarray(reg.covariance) @ B
        common = B.T @ np.asarray(reg.common_covariance) @ B if reg.common_covariance is not None else None
        cov, common = (cov + cov.T) / 2, None if common is None else (common + common.T) / 2
        ecef_from_cam = ecef_from_world @ reg.cam_from_world.inverse()
        provenance = _json(
            {
                **reg.provenance,
                "area": {**area, "references": len(records)},
                "stated_updated_at": rec.updated_at,
            }
        )
        refined = RefinedPose.from_pose(
            ecef_from_cam,
            covariance=cov,
            common_covariance=common,
            provenance=provenance,
            version=str(result.version),
            registered_at=time.time(),
        )
        stated_c = stated_by_id[ref_id].world_from_cam.t
        refined_c = reg.cam_from_world.inverse().t
        moves.append(
            {
                "ref_id": ref_id,
                "source_id": rec.source_id,
                "moved_m": round(float(np.linalg.norm(refined_c - stated_c)), 4),
                "position_sigma_m": [round(float(v), 4) for v in np.sqrt(np.clip(np.diag(cov)[3:], 0, None))],
            }
        )
        if dry_run:
            continue
        try:
            store.put_refined(ref_id, refined, updated_at=rec.updated_at)
            stored.append(ref_id)
        except ReferenceValidationError as exc:
            if exc.code != "stale_registration":
                raise
            stale.append(ref_id)
    return stored, stale, moves


def register_area(
    store: ReferenceStore,
    lat: float,
    lon: float,
    radius_m: float,
    *,
    backend: BackendLike = "sift",
    sigma_defaults: ReferenceSigmaDefaults | None = None,
    limit: int = MAX_REFERENCES,
    dry_run: bool = False,
) -> dict[str, Any]:
    """Register the references within ``radius_m`` of (lat, lon) and store their refined poses (unless
    ``dry_run``). Returns a JSON summary: counts, the refined references' moves and sigmas, the pairs' outcome,
    the variance components per capture, timings (``seconds_per_reference``), and references skipped because they
    changed while being registered."""
    t0 = time.perf_counter()
    records = area_records(store, lat, lon, radius_m, limit)
    if len(records) < 2:
        return {"references": len(records), "registered": 0, "note": "fewer than two references: nothing to pair"}
    records.sort(key=lambda r: (r.source, r.source_id))  # a canonical order (pairing, RANSAC seeds)
    h0 = float(np.mean([r.h for r in records]))
    origin = (lat, lon, h0)
    b = resolve_backends([backend])[0]
    defaults = sigma_defaults if sigma_defaults is not None else ReferenceSigmaDefaults()
    views = to_reference_views(
        store, records, origin, b, compute_missing=True, eager=False, sigma_defaults=defaults, use_refined=False
    )
    exact = exact_anchor_ids(views)
    prior = PriorModel(EXACT_PRIOR_POSITION_M, EXACT_PRIOR_ORIENTATION_DEG)
    cons = stored_constraints(store, [r.id for r in records])
    result = register_references(views, prior_model=prior, batch_constraints=cons, backend=b)
    stored, stale, moves = _store_results(
        store, result, records, views, exact, origin, {"lat": lat, "lon": lon, "radius_m": radius_m}, dry_run
    )
    seconds = time.perf_counter() - t0
    out = {
        "references": len(records),
        **_solve_summary(result, exact, moves, stored, stale, cons),
        "variance_components": _json(result.variance_components),
        "moves": moves,
        "timings": _json(result.timings),
        "seconds": round(seconds, 3),
        "seconds_per_reference": round(seconds / len(records), 4),
        "origin": list(origin),
        "dry_run": dry_run,
    }
    log.info(
        "registered area",
        extra={"event": "cache.register", "references": len(records), "stored": len(stored), "seconds": seconds},
    )
    return out


MAX_NEW_PER_CALL = 50  # one incremental registration: new references handled together (more: several calls)


def _neighbours(
    store: ReferenceStore, new_recs: Sequence[ReferenceRecord], conf: RegistrationConfig
) -> list[ReferenceRecord]:
    """The stored neighbours of the new references: per new one its ``conf.neighbours`` nearest (and the other new
    ones) within the pairing distance, in a canonical order (pairing, RANSAC seeds)."""
    new_set = {r.id for r in new_recs}
    old_by_id: dict[str, ReferenceRecord] = {}
    for rec in new_recs:  # nearest first, bounded
        page = store.query_radius(rec.lat, rec.lon, conf.max_distance_m, limit=conf.neighbours + len(new_set) + 1)
        for r in page.records:
            if r.id not in new_set:
                old_by_id.setdefault(r.id, r)
    return sorted(old_by_id.values(), key=lambda r: (r.source, r.source_id))


def _previous(olds: Sequence[ReferenceRecord], refined_views: Sequence[ReferenceView]) -> RegistrationResult:
    """The earlier registration of the neighbours as the stored refined poses give it (their covariance in the
    work frame, their capture's variance components from the provenance)."""
    previous: dict[str, RegisteredReference] = {}
    components: dict[str, dict[str, float]] = {}
    for rec, v in zip(olds, refined_views, strict=True):
        if rec.refined is None or v.pose_covariance is None:
            continue
        previous[rec.id] = RegisteredReference(rec.id, v.cam_from_world, v.pose_covariance, np.zeros((6, 6)), {})
        vc = rec.refined.provenance.get("variance_components")
        if isinstance(vc, dict) and {"position", "orientation"} <= set(vc):
            components.setdefault(v.capture_id or f"reference:{rec.id}", {k: float(x) for k, x in vc.items()})
    return RegistrationResult(previous, [], [], components, {})


def register_new(
    store: ReferenceStore,
    ref_ids: Sequence[str],
    *,
    backend: BackendLike = "sift",
    sigma_defaults: ReferenceSigmaDefaults | None = None,
    conf: RegistrationConfig | None = None,
    dry_run: bool = False,
) -> dict[str, Any]:
    """Incremental registration of references that arrived (bounded cost per new reference): each new reference is
    paired with its ``conf.neighbours`` nearest stored ones (within ``conf.max_distance_m``); those enter at their
    refined pose and covariance where they have one (their stated pose and sigmas otherwise) and are not stored
    again; only pairs touching a new reference are matched (:func:`~service.localization.registration.
    register_incremental`). The capture's variance components come from the neighbours' stored provenance where
    they have them. The new references' refined poses are stored beside their stated poses.

    Returns a JSON summary as :func:`register_area`'s, with ``new`` (how many new references took part) and
    ``seconds_per_new_reference`` / ``cpu_seconds_per_new_reference`` (wall and process CPU time).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    conf = conf or RegistrationConfig()
    ids = list(dict.fromkeys(ref_ids))
    if len(ids) > MAX_NEW_PER_CALL:
        raise ReferenceValidationError("ref_ids", f"{len(ids)} new references; at most {MAX_NEW_PER_CALL} per call")
    new_recs = [r for r in (store.get(i) for i in ids) if r is not None]
    if not new_recs:
        return {"new": 0, "registered": 0, "stored": 0, "note": "none of the references exists"}
    olds = _neighbours(store, new_recs, conf)
    new_recs.sort(key=lambda r: (r.source, r.source_id))
    origin = (
        float(np.mean([r.lat for r in new_recs])),
        float(np.mean([r.lon for r in new_recs])),
        float(np.mean([r.h for r in new_recs])),
    )
    b = resolve_backends([backend])[0]
    defaults = sigma_defaults if sigma_defaults is not None else ReferenceSigmaDefaults()

    def views_of(recs: list[ReferenceRecord], refined: bool) -> list[ReferenceView]:
        return to_reference_views(store, recs, origin, b, compute_missing=True, eager=False,
                                  sigma_defaults=defaults, use_refined=refined)  # fmt: skip

    new_views = views_of(new_recs, False)
    old_stated = views_of(olds, False)
    prev = _previous(olds, views_of(olds, True))
    exact = exact_anchor_ids(new_views)
    prior = PriorModel(EXACT_PRIOR_POSITION_M, EXACT_PRIOR_ORIENTATION_DEG)
    cons = stored_constraints(store, [r.id for r in new_recs + olds])
    result = register_incremental(new_views, old_stated, prev, conf, prior_model=prior, batch_constraints=cons,
                                  backend=b)  # fmt: skip
    stored, stale, moves = _store_results(
        store, result, new_recs + olds, new_views, exact, origin, {"incremental": True, "new": len(new_recs)},
        dry_run,
    )
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {
        "new": len(new_recs),
        "neighbours": len(olds),
        "neighbours_refined": len(prev.references),
        **_solve_summary(result, exact, moves, stored, stale, cons),
        "moves": moves,
        "timings": _json(result.timings),
        "seconds": round(seconds, 3),
        "seconds_per_new_reference": round(seconds / len(new_recs), 4),
        "cpu_seconds_per_new_reference": round(cpu / len(new_recs), 4),
        "origin": list(origin),
        "dry_run": dry_run,
    }
    log.info(
        "registered new references",
        extra={"event": "cache.register_new", "new": len(new_recs), "stored": len(stored), "seconds": seconds},
    )
    return out


class IngestRegistrar:
    """Registers references as they arrive, off the request path (registration grows with use).

    One daemon thread takes the ids that :meth:`submit` queued (an upload, a batch upload) and runs
    :func:`register_new` on them, at most ``chunk`` per call, one call at a time, so the cost per new reference
    stays bounded (its pairs with its nearest neighbours and a small solve) and the service never runs more than
    one registration at once. At most ``max_pending`` ids wait; more are dropped (counted, logged): an
    on-demand :func:`register_area` covers them. A failing registration is logged and counted, never raised.

    Args:
        store: the reference store (thread-safe).
        backend: the feature backend (or a zero-argument callable that returns it, resolved on the thread).
        sigma_defaults: per-source defaults of references that state no sigma.
    """

    def __init__(
        self,
        store: ReferenceStore,
        *,
        backend: BackendLike | Any = "sift",
        sigma_defaults: ReferenceSigmaDefaults | None = None,
        conf: RegistrationConfig | None = None,
        max_pending: int = 1000,
        chunk: int = 10,
    ) -> None:
        self.store = store
        self._backend = backend
        self.sigma_defaults = sigma_defaults
        self.conf = conf
        self.max_pending = int(max_pending)
        self.chunk = max(1, min(int(chunk), MAX_NEW_PER_CALL))
        self._q: queue.Queue[tuple[str, list[Any]] | None] = queue.Queue()
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._pending = 0
        self._busy = False
        self.counts = {"submitted": 0, "dropped": 0, "registered": 0, "stored": 0, "failed_calls": 0,
                       "constraints_stored": 0, "constraints_dropped": 0}  # fmt: skip
        self.last: dict[str, Any] | None = None
        self._thread = threading.Thread(target=self._run, name="marloc-registrar", daemon=True)
        self._thread.start()

    def submit(self, ref_ids: Sequence[str]) -> int:
        """Queue ``ref_ids`` for registration; returns how many were accepted (the rest dropped: queue full)."""
        ids = [str(i) for i in ref_ids]
        with self._lock:
            room = max(self.max_pending - self._pending, 0)
            take, drop = ids[:room], len(ids) - min(room, len(ids))
            self._pending += len(take)
            self.counts["submitted"] += len(take)
            self.counts["dropped"] += drop
        if drop:
            log.warning("registration queue full", extra={"event": "cache.register_dropped", "dropped": drop})
        for k in range(0, len(take), self.chunk):
            self._q.put(("references", take[k : k + self.chunk]))
        return len(take)

    def submit_constraints(self, constraints: Sequence[BatchConstraint]) -> int:
        """Queue a served batch's reference constraints (``BatchResult.reference_constraints``) to be stored
        (:meth:`ReferenceStore.put_constraints`) by the thread; returns how many were accepted (the rest dropped:
        queue full). Later registrations of their area use them."""
        cons = list(constraints)
        with self._lock:
            if self._pending + len(cons) > self.max_pending:
                self.counts["constraints_dropped"] += len(cons)
                return 0
            self._pending += len(cons)
        if cons:
            self._q.put(("constraints", cons))
        return len(cons)

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            kind, items = item
            with self._lock:
                self._busy = True
            try:
                if kind == "constraints":
                    now = time.time()
                    n = self.store.put_constraints([
                        StoredBatchConstraint.from_pose(
                            c.ref_a, c.ref_b, c.cam_a_from_cam_b, covariance=np.asarray(c.covariance, float),
                            source=c.source, version=BATCH_CONSTRAINT_VERSION, created_at=now,
                        ) for c in items
                    ])  # fmt: skip
                    with self._lock:
                        self.counts["constraints_stored"] += n
                else:
                    backend = self._backend() if callable(self._backend) else self._backend
                    out = register_new(self.store, items, backend=backend, sigma_defaults=self.sigma_defaults,
                                       conf=self.conf)  # fmt: skip
                    with self._lock:
                        self.counts["registered"] += int(out.get("registered", 0))
                        self.counts["stored"] += int(out.get("stored", 0))
                        self.last = {k: out[k] for k in out if k != "moves"}
            except Exception:  # a failure must not stop the thread (a reference deleted meanwhile): logged, counted
                log.exception("background registration step failed", extra={"event": "cache.register_failed"})
                with self._lock:
                    self.counts["failed_calls"] += 1
            finally:
                with self._lock:
                    self._pending -= len(items)
                    self._busy = False
                    self._idle.notify_all()

    def stats(self) -> dict[str, Any]:
        """Counts (submitted, dropped, registered, stored, failed calls), ids pending, the last call's summary."""
        with self._lock:
            return {**self.counts, "pending": self._pending, "last": self.last}

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Block until nothing is pending (True) or ``timeout_s`` passed (False)."""
        with self._lock:
            return self._idle.wait_for(lambda: self._pending == 0 and not self._busy, timeout=timeout_s)

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the thread after the call in progress (pending ids are dropped)."""
        self._q.put(None)
        self._thread.join(timeout_s)


__all__ = [
    "MAX_NEW_PER_CALL", "MAX_REFERENCES", "IngestRegistrar", "area_records", "register_area", "register_new",
    "stored_constraints",
]
