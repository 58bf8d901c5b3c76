"""Helpers of the tests that need real infrastructure (Redis, HAProxy): find it, or skip with the reason on a
laptop and fail under ``CI=true``; own Redis key prefixes, removed afterwards."""

from __future__ import annotations

import os
import secrets
import shutil

import pytest

REDIS_URL = os.environ.get("MARLOC_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def absent(what: str) -> None:
    """Skip (laptop) or fail (CI) because ``what`` is missing."""
    if in_ci():
        pytest.fail(f"CI=true but {what}", pytrace=False)
    pytest.skip(what)


def redis_url() -> str:
    """The test Redis server's URL (skip/fail when it does not answer PING)."""
    try:
        import redis
    except ImportError:
        absent("redis-py is not installed")
    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=1).ping()
    except Exception as exc:
        absent(f"no Redis server at {REDIS_URL} ({type(exc).__name__})")
    return REDIS_URL


def new_prefix() -> str:
    """A key prefix of one test (``marloc_test_<random>:``)."""
    return f"marloc_test_{secrets.token_hex(6)}:"


def drop_prefix(url: str, prefix: str) -> int:
    """Delete every key under ``prefix``; the number deleted."""
    import redis

    r = redis.Redis.from_url(url)
    n = 0
    try:
        for key in r.scan_iter(match=prefix + "*", count=500):
            n += r.delete(key)
    finally:
        r.close()
    return n


def haproxy_bin() -> str:
    """The haproxy executable (skip/fail when absent)."""
    path = shutil.which("haproxy") or ("/usr/sbin/haproxy" if os.path.exists("/usr/sbin/haproxy") else None)
    if path is None:
        absent("haproxy is not installed (apt-get install haproxy)")
    return path  # type: ignore[return-value]
