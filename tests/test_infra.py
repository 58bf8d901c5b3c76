"""The tests' one guard (tests/_infra.py): under CI a missing service, binary, test dependency or ../shared/data
fails the test, elsewhere it skips with the reason; ``.ci/run`` sets CI itself; no other test reads CI."""

from __future__ import annotations

import re
from pathlib import Path

import _infra
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("value, ci", [("true", True), ("TRUE", True), ("1", True), ("yes", True), ("", False),
                                       ("false", False), ("0", False)])
def test_in_ci_reads_the_variable(monkeypatch, value, ci):
    monkeypatch.setenv("CI", value)
    assert _infra.in_ci() is ci


def test_absent_fails_in_ci_and_skips_elsewhere(monkeypatch):
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI=true but haproxy"):
        _infra.absent("haproxy is not installed")
    monkeypatch.setenv("CI", "")
    with pytest.raises(pytest.skip.Exception, match="haproxy"):
        _infra.absent("haproxy is not installed")


def test_each_guard_reports_what_is_missing(monkeypatch, tmp_path):
    monkeypatch.setenv("CI", "true")
    monkeypatch.setattr(_infra, "SHARED_DATA", tmp_path / "no-such-data")
    with pytest.raises(pytest.fail.Exception, match="no-such-data"):
        _infra.shared_data()
    monkeypatch.setattr(_infra, "SHARED_DATA", tmp_path)
    with pytest.raises(pytest.fail.Exception, match="kitti99"):
        _infra.shared_data("kitti99")
    with pytest.raises(pytest.fail.Exception, match="not_a_module_xyz"):
        _infra.module("not_a_module_xyz", "nothing")
    with pytest.raises(pytest.fail.Exception, match="no-such-binary-xyz"):
        _infra.binary("no-such-binary-xyz")
    with pytest.raises(pytest.fail.Exception, match="no-such-script-xyz"):
        _infra.console_script("no-such-script-xyz")


def test_ci_script_exports_ci_before_running_the_tests():
    text = (REPO / ".ci" / "run").read_text()
    assert re.search(r"^export CI=true$", text, re.M), ".ci/run must set CI=true itself"
    assert text.index("export CI=true") < text.index("scripts/dev test")


def test_no_other_test_reads_ci_or_skips_on_its_own():
    """One guard: no test module reads CI itself, and none skips on a missing ../shared/data with skipif."""
    for path in sorted((REPO / "tests").glob("*.py")):
        if path.name in ("_infra.py", Path(__file__).name):
            continue
        text = path.read_text()
        assert not re.search(r"environ(\.get)?\(?\[?[\"']CI[\"']", text), f"{path.name} reads CI itself"
        assert not re.search(r"skipif\([^)]*(DATA|shared)", text), f"{path.name} skips on shared data itself"


def test_xdist_units_cover_what_tests_share():
    """The scheduling units (conftest.py) keep sharing tests together: every module that reads the session's
    default runs is in the default runs' unit, and a test of its own reads no module- or session-wide state."""
    import conftest

    readers = {f"tests/{p.name}" for p in (REPO / "tests").glob("test_*.py")
               if re.search(r"^def \w+\([^)]*\bdefault_runs\b", p.read_text(), re.M)}
    assert readers == set(conftest.DEFAULT_RUNS_MODULES), readers
    for unit in conftest.OWN_UNITS:
        path, name = unit.split("::")
        src = (REPO / path).read_text()
        sig = re.search(rf"^def {name}\((.*?)\)", src, re.M | re.S)
        assert sig is not None and "default_runs" not in sig.group(1), unit
        assert conftest.scheduling_group(f"{unit}[xfeat]") == f"{unit}[xfeat]"
    assert conftest.scheduling_group("tests/test_api_e2e.py::test_x") == conftest.DEFAULT_RUNS_GROUP
    assert conftest.scheduling_group("tests/test_geodesy.py::test_x") == "tests/test_geodesy.py"
    for module in conftest.HEAVY_MODULES:  # a renamed module would silently drop back among the short ones
        assert (REPO / module).is_file(), module
    ranks = [conftest._rank(f"{m}::test_x") for m in (*conftest.HEAVY_MODULES, "tests/test_geodesy.py")]
    assert ranks == sorted(ranks) and len(set(ranks)) == len(ranks), ranks
    assert conftest._rank(f"{conftest.OWN_UNITS[0]}[xfeat]") < ranks[0]
    assert conftest._rank("tests/test_api_e2e.py::test_x") < conftest._rank(f"{conftest.OWN_UNITS[0]}[xfeat]")
