"""Shared fixtures and marks: ``store_spec`` -- the store contract suite's backends (see tests/_store_backends.py);
``default_runs`` -- the default config's run of each dev scene, shared by the session;
``@pytest.mark.shared_data[(scene, ...)]`` -- the test needs ``../shared/data`` (skip on a laptop, fail in CI:
tests/_infra.py).

Under pytest-xdist (``bash scripts/dev test`` runs ``-n auto``) tests are scheduled in units of what they share
(:func:`scheduling_group`): a module's tests stay on one worker (its module-scoped servers, replicas and browsers
start once), the modules that read the session's default scene runs share one worker (no scene benched twice),
and a few heavy tests that share nothing are units of their own. The default runs' unit is handed out first (it
is the longest), then the units of their own and the heavy modules, the short modules last (:func:`_rank`)."""

import ast
import importlib.util
import sys
import threading

import pytest
from _infra import shared_data
from _store_backends import store_spec  # noqa: F401

if sys.version_info < (3, 11, 8) and not getattr(ast.parse, "_marloc_serialized", False):
    # CPython 3.11.0-3.11.7 keeps the AST constructor's recursion counter in interpreter-global state; a thread
    # switch inside ast.parse (the GIL is released when a collection runs during it) lets a second thread's
    # ast.parse corrupt the first one's count, which then fails with ``SystemError: AST constructor recursion
    # depth mismatch`` (python/cpython#106905, fixed in 3.11.8 by #113035). Here the threads that parse are
    # pytest rendering a failure (it parses the test's source) and a live server's threads logging a
    # traceback (3.11's traceback module parses each line for its carets): the race crashed a CI run with an
    # INTERNALERROR instead of reporting the failing test. One lock around ast.parse serialises them; it does
    # not change what any parse returns. (Re-entrant: a parse may run inside another on the same thread.)
    _parse, _parse_lock = ast.parse, threading.RLock()

    def _serialized_parse(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        with _parse_lock:
            return _parse(*args, **kwargs)

    _serialized_parse._marloc_serialized = True  # type: ignore[attr-defined]
    ast.parse = _serialized_parse


@pytest.fixture(scope="session")
def default_runs(tmp_path_factory):
    """The default config's run of each dev scene, once per session (tests/_scene_runs.py)."""
    from _scene_runs import DefaultRuns  # the pipeline is imported only by the sessions that use it

    return DefaultRuns(tmp_path_factory)


DEFAULT_RUNS_GROUP = "default-runs"
# The modules that read the session's default runs (tests/test_infra.py checks this is every one of them).
DEFAULT_RUNS_MODULES = frozenset({"tests/test_real_scenes.py", "tests/test_api_e2e.py"})
# Heavy tests that share no module fixture: each one a scheduling unit of its own (node id prefixes).
OWN_UNITS = ("tests/test_real_scenes.py::test_named_configs_no_confident_wrong_pose",)
# The modules with the suite's longest tests after the units above (CI durations of main 038692f: test_scale's
# replica kill 36 s, test_planar_gate's xfeat batches 29 s, test_single_image's real scenes 26 s, test_registration's
# synthetic streets 24 s, test_cache_crash's kill loop), longest first: handed out before the short modules, so
# the units that end a run are short ones (the last worker to finish decides the wall time; a long module that the
# shuffle drew last kept one worker busy alone).
HEAVY_MODULES = (
    "tests/test_scale.py",
    "tests/test_planar_gate.py",
    "tests/test_single_image.py",
    "tests/test_registration.py",
    "tests/test_cache_crash.py",
)


def scheduling_group(nodeid: str) -> str:
    """The xdist scheduling unit of a test: its own node id (:data:`OWN_UNITS`), the default runs' group
    (:data:`DEFAULT_RUNS_MODULES`), else its module."""
    if nodeid.startswith(OWN_UNITS):
        return nodeid
    module = nodeid.split("::", 1)[0]
    return DEFAULT_RUNS_GROUP if module in DEFAULT_RUNS_MODULES else module


def _rank(nodeid: str) -> int:
    """Hand-out order: the default runs, the units of their own, :data:`HEAVY_MODULES` in order, the rest."""
    group = scheduling_group(nodeid)
    if group == DEFAULT_RUNS_GROUP:
        return 0
    if group == nodeid:
        return 1
    return 2 + HEAVY_MODULES.index(group) if group in HEAVY_MODULES else 2 + len(HEAVY_MODULES)


if importlib.util.find_spec("xdist") is not None:  # the hook exists only with pytest-xdist installed

    def pytest_xdist_make_scheduler(config: pytest.Config, log: object) -> object:
        """Units by :func:`scheduling_group`, handed out in the order the workers collected them (below)."""
        from xdist.scheduler import LoadScopeScheduling

        class GroupScheduling(LoadScopeScheduling):
            def _split_scope(self, nodeid: str) -> str:
                return scheduling_group(nodeid)

        config.option.loadscopereorder = False  # keep the order below, not "most tests first"
        return GroupScheduling(config, log)


@pytest.hookimpl(tryfirst=True)  # after pytest-random-order's shuffle, before xdist sends the collected ids
def pytest_collection_finish(session: pytest.Session) -> None:
    """Under xdist: the longest unit (the default runs) first, then the units of their own, the heavy modules,
    then the other modules as shuffled (a stable sort keeps each unit's own order)."""
    if hasattr(session.config, "workerinput"):
        session.items.sort(key=lambda item: _rank(item.nodeid))


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("shared_data"):
        shared_data(*mark.args)
