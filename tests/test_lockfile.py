"""The hash-locked dependency files agree with the pins they were compiled from.

- ``requirements.lock``: the service's run-time closure (pyproject ``[project].dependencies`` + the client
  library's), installed by ``docker/Dockerfile`` with ``pip install --require-hashes``;
- ``requirements-test.lock``: the same plus the ``[test]`` extra, compiled with ``requirements.lock`` as
  constraints, installed by ``scripts/dev`` (and so ``.ci/run``).

Regenerate both after changing a pin (commands in docs/security.md, section "Deployment: balancer, TLS, compose,
lock files").
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import tomllib
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
RUNTIME_LOCK = REPO / "requirements.lock"
TEST_LOCK = REPO / "requirements-test.lock"
_ENTRY = re.compile(r"^(?P<name>[A-Za-z0-9][A-Za-z0-9._-]*)==(?P<version>[^\s;\\]+)(?P<marker>\s*;[^\\]*)?\s*\\?$")
_HASH = re.compile(r"^\s+--hash=sha256:(?P<hex>[0-9a-f]+)\s*\\?$")


def _read_lock(path: Path) -> dict[str, tuple[str, list[str]]]:
    """``{canonical name: (version, [sha256 hex, ...])}`` of the entries whose environment marker holds for this
    interpreter (the locks are universal: e.g. contourpy has one pin below Python 3.12 and another from 3.12);
    fails on any line that is not an exact pin, a hash, a comment or blank (no ranges, no URLs, no editable or
    unhashed entries), and on a package pinned twice for one environment."""
    out: dict[str, tuple[str, list[str]]] = {}
    hashes: list[str] = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        m = _ENTRY.match(line)
        if m:
            name = canonicalize_name(m["name"])
            hashes = []
            marker = m["marker"]
            if marker is None or Marker(marker.strip().lstrip(";").strip()).evaluate():
                assert name not in out, f"{path.name}:{n}: {name} pinned twice for this environment"
                out[name] = (m["version"], hashes)
            continue
        h = _HASH.match(line)
        assert h is not None, f"{path.name}:{n}: not a pinned, hashed entry: {line!r}"
        assert len(h["hex"]) == 64, f"{path.name}:{n}: not a sha256"
        hashes.append(h["hex"])
    return out


def _pyproject(path: Path) -> dict:
    return tomllib.loads(path.read_text())


@pytest.fixture(scope="module")
def locks() -> tuple[dict, dict]:
    return _read_lock(RUNTIME_LOCK), _read_lock(TEST_LOCK)


def _check(reqs: list[str], lock: dict, where: str) -> None:
    for spec in reqs:
        r = Requirement(spec)
        name = canonicalize_name(r.name)
        assert name in lock, f"{where}: {r.name} is not in the lock"
        version = lock[name][0]
        assert r.specifier.contains(Version(version), prereleases=True), (
            f"{where}: {spec!r} but the lock has {r.name}=={version}: re-run the lock commands"
        )
        for extra in r.extras:  # e.g. psycopg[binary] -> psycopg-binary, which the extra pins to the same version
            if canonicalize_name(f"{r.name}-{extra}") in lock:
                assert lock[canonicalize_name(f"{r.name}-{extra}")][0] == version


def test_every_entry_is_an_exact_pin_with_hashes(locks):
    for lock, path in zip(locks, (RUNTIME_LOCK, TEST_LOCK), strict=True):
        assert lock, f"{path.name} is empty"
        for name, (_version, hashes) in lock.items():
            assert hashes, f"{path.name}: {name} has no --hash"


def test_the_locks_hold_pyprojects_pins(locks):
    runtime, test = locks
    project = _pyproject(REPO / "pyproject.toml")["project"]
    client = _pyproject(REPO / "clients" / "python" / "pyproject.toml")["project"]
    deps = project["dependencies"]
    # every run-time dependency of the service is pinned exactly in pyproject (the lock adds the closure)
    for spec in deps:
        assert [s.operator for s in Requirement(spec).specifier] == ["=="], f"pyproject: {spec!r} is not pinned"
    _check(deps, runtime, "pyproject dependencies / requirements.lock")
    _check(client["dependencies"], runtime, "clients/python dependencies / requirements.lock")
    _check(deps + project["optional-dependencies"]["test"], test, "pyproject [test] / requirements-test.lock")


def test_the_test_lock_extends_the_runtime_lock_unchanged(locks):
    """What the image runs is what the tests ran: every run-time package has the same version and hashes in both."""
    runtime, test = locks
    for name, (version, hashes) in runtime.items():
        assert name in test, f"{name} is in requirements.lock but not requirements-test.lock"
        assert test[name] == (version, hashes), f"{name}: {runtime[name][0]} vs {test[name][0]}"


def test_the_installers_use_the_locks():
    dev = (REPO / "scripts" / "dev").read_text()
    assert "--require-hashes -r requirements-test.lock" in dev
    assert "--no-deps -e ." in dev
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    assert "--require-hashes -r requirements.lock" in dockerfile
    assert re.search(r"pip install[^\n]*--no-deps", dockerfile)
