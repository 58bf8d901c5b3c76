"""Schema-driven fuzzing (schemathesis) of every endpoint of ``openapi.yaml`` against the live server: no 5xx,
every answer conforms to the contract (status codes, content types, response schemas), 503 answers included.

The server's cache holds references (a small synthetic scene), so a well-formed localize request -- the
contract's own example, which schemathesis sends in its explicit-examples phase -- reaches the workers. Every
test passes alone and in any order: none reads what another one recorded.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from _infra import module

schemathesis = module("schemathesis", "schemathesis drives the fuzzing")

import requests  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from schemathesis import checks as st_checks  # noqa: E402
from schemathesis.specs.openapi import checks as oa_checks  # noqa: E402

from evaluation.synthetic import SyntheticConfig, write_scene  # noqa: E402
from service.api.schemas import LOCALIZE_EXAMPLE  # noqa: E402
from tests._api_server import auth, live_server  # noqa: E402
from tests.test_api_contract import ref_uploads  # noqa: E402

ADMIN = "fuzz-admin-key-0001"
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
        client_keys=frozenset({"fuzz-client-key-0001"}),
        deadline_s=30,
        # the fuzzer sends far more than a headset: per-identity rate limits would answer most of it 429 before
        # the handlers (tests/test_api_isolation.py attacks them)
        rate_limit_per_s=1000.0,
        rate_limit_burst=1000,
        max_concurrent=16,
    ) as srv:
        scene = tmp_path_factory.mktemp("fuzz-scene")
        write_scene(scene, SyntheticConfig(num_references=3, num_sequences=1, frames_per_sequence=2, seed=5))
        r = requests.post(
            srv.url + "/v1/admin/references/batch",
            json={"references": ref_uploads(scene)},
            headers=auth(ADMIN),
            timeout=120,
        )
        assert r.status_code == 200 and r.json()["accepted"] == 3, r.text
        yield srv


def _header(response, name: str) -> str:
    """A header of a schemathesis response (its values are lists)."""
    values = {k.lower(): v for k, v in response.headers.items()}.get(name, [""])
    return values[0] if isinstance(values, list) else str(values)


def _check(case, response) -> None:
    """The contract checks, for every answer. A 503 (the pool saturated by the fuzzer's own jobs, a deadline) is
    no server error but must still be a documented problem answer, with Retry-After where the type promises it."""
    checks = CHECKS
    if response.status_code == 503:
        checks = [c for c in CHECKS if c is not st_checks.not_a_server_error]
        assert _header(response, "content-type").startswith("application/problem+json"), response.text
        if response.json().get("type", "").endswith(("/overloaded", "/deadline-exceeded", "/worker-crashed")):
            assert _header(response, "retry-after"), response.headers
    case.validate_response(response, checks=checks)


@SCHEMA.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_fuzz_every_endpoint(case, server):
    """Authenticated as admin (every route reachable); the server must never answer 5xx to any input."""
    response = case.call(base_url=server.url, headers=auth(ADMIN), timeout=60)
    _check(case, response)
    if case.path == "/v1/localize" and case.method == "POST" and response.status_code == 200:
        body = case.body if isinstance(case.body, dict) else {}
        if body.get("prior") is None and not body.get("device_id"):  # no prior: every reference is a candidate
            assert response.json()["status"] != "no_references", response.text[:300]  # it reached the workers


def test_fuzzing_reaches_the_handlers(server):
    """A fuzzing pass of its own (a few cases per operation, derandomized): it gets past validation somewhere
    (2xx answers), is refused elsewhere (4xx answers), never gets a 5xx, and covers the operations."""
    seen: Counter = Counter()
    for result in SCHEMA.get_all_operations():
        op = result.ok()

        @given(case=op.as_strategy())
        @settings(
            max_examples=4, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True, database=None
        )
        def one(case) -> None:
            response = case.call(base_url=server.url, headers=auth(ADMIN), timeout=60)
            seen[(case.method, case.path, response.status_code)] += 1
            _check(case, response)

        one()
    codes = Counter(code // 100 for (_, _, code), n in seen.items() for _ in range(n))
    assert codes[2] > 0 and codes[4] > 0 and codes[5] == 0, dict(seen)
    paths = {p for (_, p, _) in seen}
    assert len(paths) >= 11, paths


def test_the_contract_example_reaches_the_workers(server):
    """The example schemathesis sends first for localize is answered by a worker (with references in the
    cache), not short-cut: the answer carries the pipeline's timings and config."""
    r = requests.post(server.url + "/v1/localize", json=LOCALIZE_EXAMPLE, headers=auth(ADMIN), timeout=120)
    assert r.status_code == 200, r.text[:300]
    body = r.json()
    assert body["status"] != "no_references" and body["config_hash"] and "pipeline" in body["timings"], body
