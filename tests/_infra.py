"""The one guard of the tests that need something outside the repository (a service: Redis, PostgreSQL; a binary:
haproxy, chromium, an installed console script; a test dependency; ``../shared/data``): find it, or skip with the
reason on a laptop and **fail** under ``CI=true`` (``.ci/run`` exports it). Also: own Redis key prefixes, removed
afterwards.

Tests that need ``../shared/data`` carry ``@pytest.mark.shared_data`` (optionally naming scenes:
``@pytest.mark.shared_data("kitti00")``); ``tests/conftest.py`` turns the mark into :func:`shared_data`."""

from __future__ import annotations

import importlib
import os
import secrets
import shutil
import sys
from pathlib import Path
from types import ModuleType

import pytest

REDIS_URL = os.environ.get("MARLOC_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SHARED_DATA = SHARED / "data"


def in_ci() -> bool:
    """True under CI (``CI`` = 1 / true / yes, any case): the only place the tests read it."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def absent(what: str) -> None:
    """Skip (laptop) or fail (CI) because ``what`` is missing."""
    if in_ci():
        pytest.fail(f"CI=true but {what}", pytrace=False)
    pytest.skip(what, allow_module_level=True)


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
    return binary("haproxy", "/usr/sbin/haproxy", hint="apt-get install haproxy")


def shared_data(*scenes: str) -> Path:
    """``../shared/data`` (skip/fail when it, or one of ``scenes``, is absent)."""
    if not SHARED_DATA.is_dir():
        absent(f"{SHARED_DATA} is absent (a fresh checkout without ../shared)")
    for scene in scenes:
        if not (SHARED_DATA / scene).is_dir():
            absent(f"{SHARED_DATA / scene} is absent")
    return SHARED_DATA


def shared_file(path: Path) -> Path:
    """A file of the ``../shared`` checkout (skip/fail when absent)."""
    if not path.exists():
        absent(f"{path} is absent (a fresh checkout without ../shared)")
    return path


def module(name: str, why: str) -> ModuleType:
    """Import test dependency ``name`` (skip/fail when it is not installed; ``why`` says what needs it)."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        absent(f"{name} is not installed ({why}): {exc}")
        raise  # unreachable: absent() raises


def console_script(name: str) -> str:
    """Path of a console script of this environment (``marloc``, ``marloc-client``); skip/fail when absent."""
    p = Path(sys.executable).parent / name
    if not p.exists():
        absent(f"{name} is not installed in {p.parent} (pip install -e . -e clients/python)")
    return str(p)


def binary(name: str, *fallbacks: str, hint: str = "") -> str:
    """An executable on PATH (or at one of ``fallbacks``); skip/fail when absent."""
    path = shutil.which(name) or next((f for f in fallbacks if os.access(f, os.X_OK)), None)
    if path is None:
        absent(f"{name} is not installed{f' ({hint})' if hint else ''}")
    return path  # type: ignore[return-value]
