"""Interfaces of the service's shared state: jobs, device continuity, rate limits, recent batches.

Everything that one ``marloc serve`` process used to keep in its own memory sits behind these interfaces, so
that several stateless replicas can share it (a Redis backend) while the embedded default keeps it in memory
(:mod:`service.api.state.memory`). Backends are chosen once, at start-up (:func:`service.api.state.open_state`);
code above never asks which one it has.

Values crossing these interfaces are plain JSON-able data (dicts, lists, numbers, strings) or the small frozen
dataclasses below, so that every backend can store them.

Ownership: jobs and device states belong to the key identity that created them (``owner``: the identity's
name, never the key). ``owner=None`` on a read means "any owner" (admin views).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")


class StateUnavailable(Exception):
    """The shared-state server cannot be reached (connection refused, dropped or timed out). The API answers
    503 ``state-unavailable`` with ``Retry-After``; the backend reconnects on the next call by itself."""

    retry_after_s: int = 1
FINISHED_STATES = frozenset({"succeeded", "failed", "cancelled"})


@dataclass
class Job:
    """One asynchronous job (a localization or an import).

    Attributes:
        job_id: unguessable id (URL-safe).
        kind: ``localize`` | ``mapillary-import``.
        owner: the key identity that created it.
        status: one of :data:`JOB_STATES`.
        created_at, finished_at: wall-clock seconds (``time.time()``), comparable across replicas.
        result: the answer as JSON-able data (``None`` until it succeeded).
        error: an RFC 9457 problem document (dict) when it failed.
        progress: free-form JSON-able progress (imports).
    """

    job_id: str
    kind: str
    owner: str = ""
    status: str = "queued"
    created_at: float = 0.0
    finished_at: float | None = None
    result: Any = None
    error: dict[str, Any] | None = None
    progress: dict[str, Any] = field(default_factory=dict)

    def expires_at(self, ttl_s: float) -> float | None:
        return None if self.finished_at is None else self.finished_at + ttl_s

    def to_dict(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "kind": self.kind,
            "owner": self.owner,
            "status": self.status,
            "created_at": self.created_at,
            "finished_at": self.finished_at,
            "result": self.result,
            "error": self.error,
            "progress": self.progress,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Job:
        return Job(**{k: d.get(k) for k in Job.__dataclass_fields__ if k in d})


class Jobs(abc.ABC):
    """Jobs by id; a finished job is kept ``ttl_s`` seconds after it finished, then forgotten."""

    ttl_s: float

    @abc.abstractmethod
    def create(self, kind: str, owner: str) -> Job:
        """A new ``queued`` job of ``kind`` owned by ``owner``."""

    @abc.abstractmethod
    def get(self, job_id: str, owner: str | None = None, kind: str | None = None) -> Job | None:
        """The job, or None when unknown, expired, of another kind, or owned by someone other than ``owner``
        (``owner=None``: any owner)."""

    @abc.abstractmethod
    def update(self, job_id: str, **changes: Any) -> None:
        """Set fields of a job (no-op for an unknown job). Moving to a finished state sets ``finished_at``.
        A job already finished is not changed any more (a cancelled job stays cancelled)."""

    @abc.abstractmethod
    def list(self, kind: str | None = None, limit: int = 100) -> list[Job]:
        """Jobs, newest first (admin views)."""

    @abc.abstractmethod
    def count(self) -> int:
        """Jobs currently held."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""


@dataclass(frozen=True)
class DeviceState:
    """A device's last answer.

    Attributes:
        ecef_from_device: the device's tracking frame -> ECEF, as ``[qw, qx, qy, qz, tx, ty, tz]``.
        updated_at: wall-clock seconds (``time.time()``) of the answer.
        first_cam_device: where the batch's first camera was in the device frame (metres), to size the next
            search radius by the distance travelled since.
    """

    ecef_from_device: tuple[float, float, float, float, float, float, float]
    updated_at: float
    first_cam_device: tuple[float, float, float] = (0.0, 0.0, 0.0)


class DeviceContinuity(abc.ABC):
    """What the service remembers of each (owner, device) last answer, for ``ttl_s`` seconds."""

    ttl_s: float

    @abc.abstractmethod
    def get(self, owner: str, device_id: str) -> DeviceState | None:
        """``owner``'s state for ``device_id`` (None when absent or expired). Another owner's device of the same
        id is a different device."""

    @abc.abstractmethod
    def put(self, owner: str, device_id: str, state: DeviceState) -> None:
        """Remember ``state`` for ``owner``'s ``device_id``."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""


@dataclass(frozen=True)
class RateDecision:
    """The answer of :meth:`RateLimits.acquire`.

    Attributes:
        allowed: the request may run (and then holds one concurrency slot until :meth:`RateLimits.release`).
        retry_after_s: when not allowed, seconds after which a retry may pass (>= 1).
        reason: ``rate`` (batches per second) | ``concurrency`` | ``penalty`` (backing off after strikes,
            :meth:`RateLimits.penalize`) | ``""``.
        slot: when allowed, the id of the slot taken, to give back with :meth:`RateLimits.release` (whichever
            replica ends the batch); ``""`` for backends whose slots are a plain count.
    """

    allowed: bool
    retry_after_s: int = 0
    reason: str = ""
    slot: str = ""


class RateLimits(abc.ABC):
    """Per-identity limits: a token bucket of ``rate_per_s`` batches per second (burst ``burst``), at most
    ``max_concurrent`` batches in flight, and a back-off after strikes (a batch that crashed its worker):
    :meth:`penalize` / :meth:`forgive`."""

    rate_per_s: float
    burst: int
    max_concurrent: int

    @abc.abstractmethod
    def acquire(self, identity: str) -> RateDecision:
        """Take one token and one concurrency slot for ``identity``, or say when to retry."""

    @abc.abstractmethod
    def release(self, identity: str, slot: str = "") -> None:
        """Give back the concurrency slot ``slot`` (:attr:`RateDecision.slot`) taken by an allowed
        :meth:`acquire`."""

    @abc.abstractmethod
    def penalize(self, identity: str, base_s: float, max_s: float) -> float:
        """Count one more consecutive strike against ``identity`` and return its penalty in seconds: 0 for the
        first strike (one crash may be the service's own fault), ``min(max_s, base_s * 2 ** (n - 2))`` for the
        n-th. Until the penalty runs out :meth:`acquire` refuses ``identity`` (reason ``penalty``,
        ``retry_after_s`` >= the time left). A new penalty never shortens a running one. Strikes are forgotten
        ``max_s`` seconds after the last one, or by :meth:`forgive`."""

    @abc.abstractmethod
    def forgive(self, identity: str) -> None:
        """Forget ``identity``'s strikes (one of its batches ran to completion); a running penalty still runs
        out."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""


class RecentBatches(abc.ABC):
    """A bounded ring buffer of the most recent batches' metadata (never images): at most ``maxlen``."""

    maxlen: int

    @abc.abstractmethod
    def append(self, entry: dict[str, Any]) -> None:
        """Add one batch's metadata (JSON-able; must carry ``batch_id``); the oldest beyond ``maxlen`` go."""

    @abc.abstractmethod
    def list(self, limit: int = 100) -> list[dict[str, Any]]:
        """The most recent entries, newest first."""

    @abc.abstractmethod
    def get(self, batch_id: str) -> dict[str, Any] | None:
        """One entry by ``batch_id`` (None when it has left the buffer)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""


@dataclass
class State:
    """The state backends one app uses, chosen once at start-up."""

    jobs: Jobs
    continuity: DeviceContinuity
    rate_limits: RateLimits
    recent: RecentBatches
    backend: str = "memory"

    def close(self) -> None:
        for part in (self.jobs, self.continuity, self.rate_limits, self.recent):
            part.close()
