"""Shared state of the service (jobs, device continuity, rate limits, recent batches) behind one interface.

:func:`open_state` picks the backend once, from the settings: in memory (the embedded default) unless a Redis
URL is configured (the scale-out deployment; :mod:`service.api.state.redis`).
"""

from __future__ import annotations

from typing import Any

from .base import (
    FINISHED_STATES,
    JOB_STATES,
    DeviceContinuity,
    DeviceState,
    Job,
    Jobs,
    RateDecision,
    RateLimits,
    RecentBatches,
    State,
    StateUnavailable,
)
from .memory import MemoryContinuity, MemoryJobs, MemoryRateLimits, MemoryRecentBatches

__all__ = [
    "FINISHED_STATES",
    "JOB_STATES",
    "DeviceContinuity",
    "DeviceState",
    "Job",
    "Jobs",
    "RateDecision",
    "RateLimits",
    "RecentBatches",
    "State",
    "StateUnavailable",
    "memory_state",
    "open_state",
]


def memory_state(settings: Any) -> State:
    """The in-memory backends sized from ``settings``."""
    return State(
        jobs=MemoryJobs(settings.job_ttl_s),
        continuity=MemoryContinuity(
            settings.continuity_ttl_s, max_per_owner=getattr(settings, "continuity_devices_per_identity", 1_000)
        ),
        rate_limits=MemoryRateLimits(settings.rate_limit_per_s, settings.rate_limit_burst, settings.max_concurrent),
        recent=MemoryRecentBatches(settings.recent_batches),
        backend="memory",
    )


def open_state(settings: Any) -> State:
    """The state backends for ``settings`` (memory unless ``settings.redis_url`` names a Redis server)."""
    url = getattr(settings, "redis_url", None)
    if url:
        from .redis import redis_state  # lazy: the Redis adapter (redis-py) only when redis_url is configured

        return redis_state(settings, url)
    return memory_state(settings)
