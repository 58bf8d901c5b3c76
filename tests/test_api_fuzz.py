"""Schema-driven fuzzing (schemathesis) of every endpoint of ``openapi.yaml`` against the live server: no 5xx,
every answer conforms to the contract (status codes, content types, response schemas)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis (a test dependency) drives the fuzzing")

from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis import checks as st_checks  # noqa: E402
from schemathesis.specs.openapi import checks as oa_checks  # noqa: E402

from tests._api_server import auth, live_server  # noqa: E402

ADMIN = "fuzz-admin"
SEEN: Counter = Counter()
SCHEMA = schemathesis.openapi.from_path(str(Path(__file__).resolve().parents[1] / "openapi.yaml"))
CHECKS = [
    st_checks.not_a_server_error,
    oa_checks.status_code_conformance,
    oa_checks.content_type_conformance,
    oa_checks.response_schema_conformance,
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(
        cache_dir=tmp_path_factory.mktemp("cache"),
        workers=1,
        queue_size=2,
        admin_keys=frozenset({ADMIN}),
        client_keys=frozenset({"fuzz-client"}),
        deadline_s=30,
    ) as srv:
        yield srv


@SCHEMA.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_fuzz_every_endpoint(case, server):
    """Authenticated as admin (every route reachable); the server must never answer 5xx to any input."""
    response = case.call(base_url=server.url, headers=auth(ADMIN), timeout=60)
    SEEN[(case.method, case.path, response.status_code)] += 1
    if response.status_code == 503 and case.path.startswith("/v1/localize"):
        assert response.headers.get("retry-after")  # saturation is allowed, with Retry-After
        return
    case.validate_response(response, checks=CHECKS)


def test_fuzzing_reached_the_handlers():
    """The fuzzer got past validation somewhere (2xx answers) and was refused elsewhere (4xx answers)."""
    codes = Counter(code // 100 for (_, _, code), n in SEEN.items() for _ in range(n))
    assert codes[2] > 0 and codes[4] > 0 and codes[5] == 0, dict(SEEN)
    paths = {p for (_, p, _) in SEEN}
    assert len(paths) >= 11, paths
